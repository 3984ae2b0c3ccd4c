"""A non-editable wheel install finds the .cl sources (headers included), runs an op and the
rasterizer, and carries the benchmark harness with its cases (``volsplat-cl bench``)."""
import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_wheel_install_finds_kernels(tmp_path):
    wheel_dir, target = tmp_path / "wheel", tmp_path / "site"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                            str(wheel_dir), REPO], capture_output=True, text=True, timeout=600)
    if build.returncode != 0 and "No matching distribution" in build.stderr:
        pytest.skip(f"the build backend cannot be installed here: {build.stderr[-300:]}")
    assert build.returncode == 0, build.stderr
    wheels = list(wheel_dir.glob("volsplat_cl-*.whl"))
    assert len(wheels) == 1
    inst = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                           str(target), str(wheels[0])], capture_output=True, text=True,
                          timeout=600)
    assert inst.returncode == 0, inst.stderr
    code = (
        "import os, torch, volsplat_cl\n"
        "from volsplat_cl import runtime\n"
        f"assert volsplat_cl.__file__.startswith({str(target)!r}), volsplat_cl.__file__\n"
        "d = runtime.find_cl_dir()\n"
        f"assert str(d).startswith({str(target)!r}), d\n"
        "assert (d / 'voxel.cl').is_file() and (d / 'common.h').is_file()\n"
        "assert (d / 'rasterize.h').is_file()\n"
        "backend = runtime.resolve_backend(None)\n"
        "g = volsplat_cl.voxel_scatter_mean(torch.rand(100, 3), torch.rand(100, 4), 0.2,"
        " backend=backend)\n"
        "img = volsplat_cl.rasterization(torch.zeros(1, 3) + torch.tensor([0, 0, 2.0]),"
        " torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.1), torch.ones(1) * 0.9,"
        " torch.ones(1, 3), torch.eye(4)[None], torch.tensor([[[8.0, 0, 4], [0, 8, 4],"
        " [0, 0, 1]]]), 8, 8, backend=backend)[0]\n"
        "assert float(img.max()) > 0.5\n"
        "from volsplat_cl import bench\n"
        "assert all(f(True) for f in (bench.cost_volume_cases, bench.voxel_cases,"
        " bench.sparse_conv_cases, bench.rasterize_cases))\n"
        "print('ok', backend, g.num_voxels)\n")
    env = dict(os.environ, PYTHONPATH=str(target))
    run = subprocess.run([sys.executable, "-c", code], cwd=str(tmp_path), env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("ok")
