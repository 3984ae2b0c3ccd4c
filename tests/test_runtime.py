"""The runtime: device listing, backend switch and fallback, program cache, primitives."""
import os
import subprocess
import sys
import warnings

import pytest
import torch

from conftest import requires_opencl
from volsplat_cl import runtime
from volsplat_cl.ops import primitives, voxel_scatter_mean

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run_python(code, env_extra, cwd=REPO):
    env = dict(os.environ, **env_extra)
    return subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True,
                          text=True, timeout=300)


def test_backend_validation():
    with pytest.raises(ValueError, match="backend"):
        runtime.resolve_backend("cuda")
    with pytest.raises(ValueError, match="backend"):
        with runtime.use_backend("gpu"):
            pass
    assert runtime.resolve_backend("torch") == "torch"
    with runtime.use_backend("torch"):
        assert runtime.resolve_backend(None) == "torch"


def test_no_platform_falls_back_with_one_warning():
    # An ICD list naming a library that does not exist: pyopencl finds no platform.
    code = (
        "import warnings, torch\n"
        "from volsplat_cl import voxel_scatter_mean, runtime\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    for _ in range(3):\n"
        "        g = voxel_scatter_mean(torch.rand(50, 3), torch.rand(50, 2), 0.3)\n"
        "msgs = [str(x.message) for x in w if 'OpenCL' in str(x.message)]\n"
        "assert len(msgs) == 1, msgs\n"
        "print('fallback-ok', g.num_voxels > 0)\n"
        "try:\n"
        "    voxel_scatter_mean(torch.rand(5, 3), torch.rand(5, 2), 0.3, backend='opencl')\n"
        "except runtime.OpenCLUnavailable as e:\n"
        "    print('opencl-error', e)\n")
    out = _run_python(code, {"OCL_ICD_FILENAMES": "/nonexistent/libnothing.so",
                             "OCL_ICD_VENDORS": "/nonexistent", "VOLSPLAT_BACKEND": "auto"})
    assert out.returncode == 0, out.stderr
    assert "fallback-ok True" in out.stdout
    assert "opencl-error" in out.stdout


def test_bad_env_backend():
    out = _run_python("import torch, volsplat_cl as v; v.voxel_scatter_mean(torch.rand(3,3),"
                      " torch.rand(3,1), 0.1)", {"VOLSPLAT_BACKEND": "cuda"})
    assert out.returncode != 0 and "VOLSPLAT_BACKEND" in out.stderr


@requires_opencl
def test_devices_listing_and_choice():
    devs = runtime.list_devices()
    assert devs, "opencl_available() but no device listed"
    rt = runtime.get_runtime()
    assert rt.info.label in [d.label for d in devs]
    out = subprocess.run([sys.executable, "-m", "volsplat_cl.cli", "devices"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "chosen" in out.stdout and devs[0].name in out.stdout
    # choosing by a name substring and by an out-of-range index
    ok = _run_python("from volsplat_cl import runtime; print(runtime.get_runtime().info.name)",
                     {"VOLSPLAT_CL_DEVICE": devs[0].name[:6]})
    assert ok.returncode == 0 and devs[0].name in ok.stdout
    bad = _run_python("from volsplat_cl import runtime; runtime.get_runtime()",
                      {"VOLSPLAT_CL_DEVICE": "99"})
    assert bad.returncode != 0 and "VOLSPLAT_CL_DEVICE" in bad.stderr


@requires_opencl
def test_limit_overrides_only_narrow():
    base = runtime.get_runtime().info.limits
    narrowed = runtime._apply_limit_overrides(base, "max_work_group_size=64,local_mem_size=16384,"
                                                    "fp64=0,int64_atomics=0")
    assert narrowed.max_work_group_size == min(64, base.max_work_group_size)
    assert narrowed.local_mem_size == min(16384, base.local_mem_size)
    assert not narrowed.fp64 and not narrowed.int64_atomics
    widened = runtime._apply_limit_overrides(base, "max_work_group_size=1000000,fp64=1")
    assert widened.max_work_group_size == base.max_work_group_size
    assert widened.fp64 == base.fp64
    with pytest.raises(ValueError, match="VOLSPLAT_CL_LIMITS"):
        runtime._apply_limit_overrides(base, "warp_size=32")


@requires_opencl
def test_no_fp64_device_is_refused_or_falls_back():
    code = ("import torch, warnings\n"
            "from volsplat_cl import voxel_scatter_mean, DeviceFeatureError\n"
            "p = torch.rand(20, 3, dtype=torch.float64); f = torch.rand(20, 2, dtype=torch.float64)\n"
            "try:\n"
            "    voxel_scatter_mean(p, f, 0.2, backend='opencl')\n"
            "except DeviceFeatureError as e:\n"
            "    print('refused', 'fp64' in str(e))\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    g = voxel_scatter_mean(p, f, 0.2, backend='auto')\n"
            "print('auto', g.feats.dtype, len(w))\n"
            "g = voxel_scatter_mean(p.float(), f.float(), 0.2, backend='opencl')\n"
            "print('fp32', g.num_voxels > 0)\n")
    out = _run_python(code, {"VOLSPLAT_CL_LIMITS": "fp64=0,max_work_group_size=64"})
    assert out.returncode == 0, out.stderr
    assert "refused True" in out.stdout
    assert "auto torch.float64 1" in out.stdout
    assert "fp32 True" in out.stdout


@requires_opencl
def test_program_cache_and_build_error():
    rt = runtime.get_runtime()
    a = rt.program("scan_sort")
    assert rt.program("scan_sort") is a
    if rt.limits.fp64:  # the fp64 specialisation only builds where the device has cl_khr_fp64
        assert rt.program("scan_sort", {"REAL_IS_DOUBLE": 1}) is not a
    else:
        with pytest.raises(runtime.DeviceFeatureError, match="fp64"):
            rt.real_defines(torch.float64)
    with pytest.raises(FileNotFoundError):
        rt.program("no_such_family")
    # a specialisation that does not compile: the error carries the compiler's log
    with pytest.raises(runtime.KernelBuildError, match="voxel.cl"):
        rt.program("voxel", {"CHANNEL_VEC": "oops("})


@requires_opencl
@pytest.mark.parametrize("n", [1, 7, 4096, 100_003])
def test_exclusive_scan(n):
    rt = runtime.get_runtime()
    vals = torch.randint(0, 5, (n,), dtype=torch.int32)
    buf = rt.upload(vals.clone())
    out = rt.empty((n,), torch.int32)
    total = primitives.exclusive_scan(rt, buf, n, out=out)
    ref = primitives.exclusive_scan_reference(vals)
    assert total == int(vals.sum())
    assert torch.equal(out.torch().long(), ref)


def test_radix_passes_cover_the_key_with_bounded_digits():
    for items in (1, 8, 16, 64, 4096):
        for key_bits in range(1, 65):
            passes, bits = primitives.radix_passes(key_bits, items)
            assert passes * bits >= key_bits and (passes - 1) * bits < key_bits
            assert bits <= primitives.MAX_RADIX_BITS
            # the histogram stays small, and never narrower than 8-bit digits would allow
            assert (1 << bits) * items <= max(primitives.MAX_HISTOGRAM, 256 * items)
            assert passes <= -(-key_bits // primitives.RADIX_BITS)
    assert primitives.radix_passes(17, 16) == (2, 9)    # a CPU driver: 2 passes, not 3
    assert primitives.radix_passes(17, 4096) == (3, 6)  # a GPU: at most 8-bit digits
    assert primitives.radix_passes(0, 16)[0] == 0


@requires_opencl
@pytest.mark.parametrize("n,bits", [(1, 1), (1000, 3), (70_000, 17), (70_000, 22), (50_000, 31),
                                    (50_000, 64)])
def test_radix_sort_pairs_stable(n, bits):
    rt = runtime.get_runtime()
    if bits == 64:
        keys = torch.randint(-2 ** 62, 2 ** 62, (n,), dtype=torch.int64).abs()
        keys[::7] = keys[0]  # many duplicates: stability decides their order
    else:
        keys = torch.randint(0, 2 ** bits, (n,), dtype=torch.int64)
    sk, perm = primitives.radix_sort_pairs(rt, rt.upload(keys), n, 63 if bits == 64 else bits)
    ref_keys, ref_perm = primitives.radix_sort_pairs_reference(keys)
    host_keys = torch.empty(n, dtype=torch.int64)
    host_perm = torch.empty(n, dtype=torch.int32)
    rt.cl.enqueue_copy(rt.queue, host_keys.numpy(), sk.buf)
    rt.cl.enqueue_copy(rt.queue, host_perm.numpy(), perm.buf, is_blocking=True)
    assert torch.equal(host_keys, ref_keys)
    assert torch.equal(host_perm.long(), ref_perm)


@requires_opencl
def test_fallback_warning_is_not_raised_when_device_exists():
    # Only the fallback is under test: a driver may print a build log (Intel's is never empty),
    # which pyopencl passes on as a warning of its own.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert runtime.resolve_backend("auto", torch.float32) == "opencl"
        voxel_scatter_mean(torch.rand(20, 3), torch.rand(20, 2), 0.2, backend="auto")
    fallback = [str(w.message) for w in caught if str(w.message).startswith("volsplat-cl")]
    assert not fallback, fallback


def test_kernel_signatures_are_parsed_from_the_source():
    src = """/* a comment with __kernel void fake(int x) in it */
    __kernel void k(__global const real_t *a, const uint n, const int4 lo,
                    __global ulong *out) { }"""
    (name, params), = runtime.parse_kernel_signatures(src).items()
    assert name == "k"
    assert [(p.name, p.type, p.pointer, p.width) for p in params] == [
        ("a", "real_t", True, 1), ("n", "uint", False, 1), ("lo", "int", False, 4),
        ("out", "ulong", True, 1)]


@requires_opencl
def test_launch_checks_arguments_against_the_signature():
    rt = runtime.get_runtime()
    iota = rt.kernel("scan_sort", "iota_uint")  # (__global uint *vals, const uint n)
    vals = rt.empty((5,), torch.int32)
    rt.launch(iota, (5,), None, vals, 5)
    assert vals.torch().tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(runtime.KernelArgumentError, match="iota_uint takes 2 arguments"):
        rt.launch(iota, (5,), None, vals)
    with pytest.raises(runtime.KernelArgumentError, match=r"iota_uint, argument n .*outside"):
        rt.launch(iota, (5,), None, vals, -1)
    with pytest.raises(runtime.KernelArgumentError, match=r"iota_uint, argument n .*integer"):
        rt.launch(iota, (5,), None, vals, 2.5)
    with pytest.raises(runtime.KernelArgumentError, match=r"argument vals .*torch.int32 buffer"):
        rt.launch(iota, (5,), None, rt.empty((5,), torch.float32), 5)
    with pytest.raises(runtime.KernelArgumentError, match=r"argument vals .*DeviceArray"):
        rt.launch(iota, (5,), None, vals.buf, 5)


@requires_opencl
def test_includes_resolve_any_header_in_cl(tmp_path, monkeypatch):
    rt = runtime.get_runtime()
    for f in rt.cl_dir.iterdir():
        (tmp_path / f.name).write_text(f.read_text())
    (tmp_path / "twice.h").write_text('#include "common.h"\n#define TWICE(x) (2 * (x))\n')
    (tmp_path / "probe.cl").write_text(
        '#include "twice.h"\n#include "common.h"\n'
        "__kernel void probe(__global real_t *out) { out[0] = TWICE(REAL_C(1.5)); }\n")
    monkeypatch.setattr(rt, "cl_dir", tmp_path)
    source = rt._source("probe")
    assert source.count("VOLSPLAT_COMMON_H") == 2  # common.h inlined once (#ifndef + #define)
    out = rt.empty((1,), torch.float32)
    rt.launch(rt.kernel("probe", "probe"), (1,), (1,), out)
    assert out.torch().item() == 3.0
    (tmp_path / "broken.cl").write_text('#include "missing.h"\n')
    with pytest.raises(FileNotFoundError, match="missing.h"):
        rt.program("broken")


def test_venv_icd_libraries_repairs_placeholder_paths(tmp_path):
    # As intel-opencl-rt installs itself: an .icd naming a conda placeholder, the library in lib/.
    vendors = tmp_path / "etc" / "OpenCL" / "vendors"
    vendors.mkdir(parents=True)
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "libintelocl.so").write_bytes(b"\x7fELF")
    (vendors / "intel-cpu.icd").write_text("/opt/anaconda1anaconda2anaconda3/lib/libintelocl.so\n")
    # a driver whose library was not installed, an unreadable file, an empty one
    (vendors / "intel-fpga_emu.icd").write_text("/opt/anaconda1anaconda2anaconda3/lib/libemu.so")
    (vendors / "broken.icd").write_bytes(b"\xff\xfe\xfa")
    (vendors / "empty.icd").write_text("")
    assert runtime.venv_icd_libraries(str(tmp_path)) == [str(tmp_path / "lib" / "libintelocl.so")]
    assert runtime.venv_icd_libraries(str(tmp_path / "nowhere")) == []


def test_venv_drivers_leave_a_set_icd_list_alone(tmp_path, monkeypatch):
    vendors = tmp_path / "etc" / "OpenCL" / "vendors"
    vendors.mkdir(parents=True)
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "libx.so").write_bytes(b"\x7fELF")
    (vendors / "x.icd").write_text("/placeholder/libx.so")
    monkeypatch.setattr(runtime.sys, "prefix", str(tmp_path))
    monkeypatch.setenv("OCL_ICD_FILENAMES", "/usr/lib/oclgrind/liboclgrind-rt-icd.so")
    runtime._register_venv_drivers()
    assert os.environ["OCL_ICD_FILENAMES"] == "/usr/lib/oclgrind/liboclgrind-rt-icd.so"
    monkeypatch.delenv("OCL_ICD_FILENAMES")
    runtime._register_venv_drivers()
    assert os.environ["OCL_ICD_FILENAMES"] == str(tmp_path / "lib" / "libx.so")


def test_host_output_pool_reuses_only_free_blocks():
    pool = runtime.HostOutputPool(max_free_bytes=64 * 2 ** 20)
    shape = (300_000, 4)  # 4.8 MB: pooled
    a = pool.empty(shape, torch.float32)
    a.fill_(1.0)
    view = a[10:]
    ptr = a.data_ptr()
    del a
    b = pool.empty(shape, torch.float32)  # the first block is still used through the view
    assert b.data_ptr() != ptr and torch.all(view == 1.0)
    del view
    c = pool.empty((290_000, 4), torch.float32)  # free now, and the same size class
    assert c.data_ptr() == ptr and c.shape == (290_000, 4)
    d = pool.empty((3_000_000,), torch.float64)  # another class: a new block
    assert d.data_ptr() not in (ptr, b.data_ptr())
    small = pool.empty((100,), torch.float32)  # under MIN_BYTES: plain torch memory
    assert small.numel() == 100
    used, free = pool.held_bytes()
    assert free == 0 and used >= 3 * 4_800_000
    del b, c, d
    assert pool.held_bytes()[0] == 0
    pool.free_held()
    assert pool.held_bytes() == (0, 0)


def test_host_output_pool_keeps_at_most_its_free_limit():
    pool = runtime.HostOutputPool(max_free_bytes=3 * 2 ** 20)
    blocks = [pool.empty((2 ** 20,), torch.uint8) for _ in range(4)]  # 1 MiB each
    del blocks
    kept = pool.empty((2 ** 18,), torch.float64)  # a 2 MiB request: trims the free blocks
    used, free = pool.held_bytes()
    assert used >= 2 * 2 ** 20 and free <= 3 * 2 ** 20 and kept.numel() == 2 ** 18


@requires_opencl
def test_kernel_outputs_recycle_host_memory():
    rt = runtime.get_runtime()
    if not rt.limits.host_unified_memory:
        pytest.skip("outputs live in device memory")
    first = rt.empty((1 << 19,), torch.float32)
    ptr = first.torch().data_ptr()
    rt.finish()
    del first
    again = rt.empty((1 << 19,), torch.float32)
    assert again.torch().data_ptr() == ptr
