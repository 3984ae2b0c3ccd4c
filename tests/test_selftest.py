"""The device self-test and the default-device choice built on it.

The choice tests give every device a verdict in a private cache (VOLSPLAT_CACHE), so they test
the policy (which device, which reason, refusal, fallback) without running a self-test; the
self-test itself runs for real on the chosen device."""
import collections
import json
import os
import subprocess
import sys

import pytest
import torch

from conftest import requires_opencl
from volsplat_cl import device_choice, runtime, selftest, stress

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(args, env_extra):
    env = {k: v for k, v in os.environ.items()
           if k not in ("VOLSPLAT_CL_DEVICE", "VOLSPLAT_CL_SKIP_SELFTEST")}
    env.update(env_extra)
    return subprocess.run([sys.executable, "-m", "volsplat_cl.cli", *args], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=600)


def _write_verdicts(cache, verdicts):
    """verdicts: {device index: (trusted, calibration speedup)} for every non-simulator device."""
    cl_dir = runtime.find_cl_dir()
    devices = {d.index: d for d in runtime.list_devices()}
    for index, (trusted, speedup) in verdicts.items():
        d = devices[index]
        key = device_choice.fingerprint(d, cl_dir)
        path = cache / "devices" / device_choice._verdict_path(key).name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"fingerprint": key, "trusted": trusted, "speedup": speedup,
                                    "reason": "all checks passed" if trusted else "planted failure",
                                    "cases": []}))


def _real_devices():
    return [d for d in runtime.list_devices() if not runtime._is_simulator(d)]


@requires_opencl
def test_loop_probe_passes_on_the_chosen_device():
    assert selftest.loop_probe(runtime.get_runtime()) is None


@requires_opencl
def test_self_test_flags_wrong_gradients(monkeypatch):
    # A voxel backward off by 1e-3 relative (as from a sum cut short) must fail its cases.
    exact = stress._vox_run

    def skewed(inputs, backend, upstream=None):
        outs, grads = exact(inputs, backend, upstream)
        return outs, [g * (1 + 1e-3) for g in grads] if backend == "opencl" else grads
    monkeypatch.setattr(stress, "_vox_run", skewed)
    voxel_cases = [c for c in selftest.cases() if c.family == "voxel"]
    monkeypatch.setattr(selftest, "cases", lambda: voxel_cases)
    report = selftest.check_current_device()
    failed = {(r["family"], r["case"]) for r in report["cases"] if not r["ok"]}
    assert failed == {("voxel", "2000 points"), ("voxel", "1e5 points in one voxel")}
    assert not report["trusted"] and "voxel" in report["reason"]


def test_ranking_is_by_speedup_not_by_time(monkeypatch):
    # Device 0 was calibrated on a busy machine (both of its times are long), device 1 on an
    # idle one: device 0 is the faster of the two relative to the same reference, and is chosen.
    # A device without a calibration ranks last; an untrusted one is never chosen.
    Candidate = collections.namedtuple("Candidate", "index label")
    verdicts = {0: {"trusted": True, "calibration_ms": 40.0, "reference_ms": 200.0, "speedup": 5.0},
                1: {"trusted": True, "calibration_ms": 20.0, "reference_ms": 60.0, "speedup": 3.0},
                2: {"trusted": True, "reason": "passed"},
                3: {"trusted": False, "reason": "planted failure", "speedup": 50.0}}
    monkeypatch.setattr(device_choice, "verdict", lambda c, cl_dir: verdicts[c.index])
    candidates = [Candidate(i, f"device {i}") for i in (2, 1, 0, 3)]
    best, why = device_choice.choose_default(candidates, runtime.find_cl_dir())
    assert best.index == 0
    assert "[0] 5.00x (40.0 ms)" in why and "[1] 3.00x" in why and "planted failure" in why


def test_a_verdict_calibrated_on_a_busy_machine_is_retaken_when_quiet(tmp_path, monkeypatch):
    # Kept while the machine is still busy (a re-take would be no better), dropped once it is
    # quiet; a quiet verdict is kept whatever the load now. The listing shows it either way.
    monkeypatch.setenv("VOLSPLAT_CACHE", str(tmp_path))
    Info = collections.namedtuple("Info", "platform name version driver")
    cl_dir = runtime.find_cl_dir()
    verdicts = {"busy": Info("p", "busy device", "OpenCL 3.0", "1"),
                "quiet": Info("p", "quiet device", "OpenCL 3.0", "1")}
    for what, info in verdicts.items():
        key = device_choice.fingerprint(info, cl_dir)
        path = device_choice._verdict_path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        load = 2 * device_choice.BUSY_LOAD_PER_CPU if what == "busy" else 0.1
        path.write_text(json.dumps({"fingerprint": key, "trusted": True, "speedup": 2.0,
                                    "load_per_cpu": load}))
    for now, kept in ((3.0, True), (0.2, False), (None, True)):
        monkeypatch.setattr(device_choice, "load_per_cpu", lambda now=now: now)
        assert (device_choice.cached_verdict(verdicts["busy"], cl_dir) is not None) == kept
        assert device_choice.cached_verdict(verdicts["quiet"], cl_dir) is not None
        assert device_choice.cached_verdict(verdicts["busy"], cl_dir, retake_busy=False)
    assert device_choice.calibrated_busy({"load_per_cpu": 1.0})
    assert not device_choice.calibrated_busy({"load_per_cpu": 0.3})
    assert not device_choice.calibrated_busy({})  # verdicts from before the load was recorded


@pytest.fixture
def planted_cache(tmp_path, monkeypatch):
    """A private verdict cache for this process; the process's runtime is chosen afresh after."""
    monkeypatch.setenv("VOLSPLAT_CACHE", str(tmp_path))
    monkeypatch.delenv("VOLSPLAT_CL_DEVICE", raising=False)
    monkeypatch.delenv("VOLSPLAT_CL_SKIP_SELFTEST", raising=False)
    runtime.reset_runtime()
    yield tmp_path
    monkeypatch.undo()
    runtime.reset_runtime()


@requires_opencl
def test_default_is_the_fastest_trusted_device(planted_cache):
    real = _real_devices()
    _write_verdicts(planted_cache, {d.index: (True, 1.0 + d.index) for d in real})
    info, _, why = runtime._choose_trusted(runtime._enumerate(), None)
    assert info.index == real[-1].index
    assert ("fastest" if len(real) > 1 else "only device") in why


@requires_opencl
def test_untrusted_devices_are_never_chosen(planted_cache, monkeypatch):
    real = _real_devices()
    # every device but the slowest fails: the slowest is the default
    first = real[0].index
    _write_verdicts(planted_cache, {d.index: (d.index == first, 0.5 if d.index == first else 9.0)
                                    for d in real})
    info, _, why = runtime._choose_trusted(runtime._enumerate(), None)
    assert info.index == first and ("planted failure" in why) == (len(real) > 1)
    # none trusted: "auto" falls back to torch with one warning; named, a device is refused
    _write_verdicts(planted_cache, {d.index: (False, None) for d in real})
    with pytest.warns(RuntimeWarning, match="planted failure.*using the torch backend") as caught:
        for _ in range(3):
            assert runtime.resolve_backend("auto", torch.float32) == "torch"
    assert len([w for w in caught if str(w.message).startswith("volsplat-cl")]) == 1
    with pytest.raises(runtime.OpenCLUnavailable, match="VOLSPLAT_CL_DEVICE=.*planted failure"):
        runtime._choose_trusted(runtime._enumerate(), str(first))
    # the escape hatch
    monkeypatch.setenv("VOLSPLAT_CL_SKIP_SELFTEST", "1")
    _, _, why = runtime._choose_trusted(runtime._enumerate(), str(first))
    assert "VOLSPLAT_CL_SKIP_SELFTEST" in why


@requires_opencl
def test_devices_check_reports_errors(tmp_path, monkeypatch):
    index = runtime.get_runtime().info.index
    out = _cli(["--device", str(index), "devices", "--check"], {"VOLSPLAT_CACHE": str(tmp_path)})
    assert out.returncode == 0, out.stdout + out.stderr
    assert "-> trustworthy" in out.stdout
    for family in ("cost_volume", "voxel", "sparse_conv", "rasterize"):
        assert f"ok   {family}/" in out.stdout
    assert "values " in out.stdout and "gradients " in out.stdout
    assert f"chosen: [{index}]" in out.stdout and "passed the self-test" in out.stdout
    # the verdict it wrote is the one the next process start reads
    monkeypatch.setenv("VOLSPLAT_CACHE", str(tmp_path))
    d = runtime.list_devices()[index]
    verdict = device_choice.cached_verdict(d, runtime.find_cl_dir())
    assert verdict["trusted"] is True and verdict["calibration_ms"] > 0
    assert verdict["reference_ms"] > 0
    # the geometric mean of the two workloads' speedups over the torch reference
    sc, cv = verdict["sparse_conv_speedup"], verdict["cost_volume_speedup"]
    assert sc > 0 and cv > 0 and verdict["speedup"] == pytest.approx((sc * cv) ** 0.5)
    rows = [r for r in verdict["cases"] if "fwd_rel_err" in r]
    assert {r["family"] for r in rows} == {"cost_volume", "voxel", "sparse_conv", "rasterize"}
    for r in rows:
        assert r["ok"] and r["fwd_rel_err"] <= r["fwd_tol"] and r["bwd_rel_err"] <= r["bwd_tol"]
