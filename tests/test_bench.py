"""volsplat-cl bench (volsplat_cl/bench/): the harness's error and pairing logic on tiny
cases. Timings are never asserted (speed is not tested); the full tool runs by hand."""
import math

import pytest
import torch

from volsplat_cl import bench
from volsplat_cl.testing import max_errors
from volsplat_cl.ops import voxel_scatter_mean
from volsplat_cl.runtime import opencl_available


def test_max_errors_is_relative_per_tensor():
    want = [torch.tensor([1.0, -2.0], dtype=torch.float64), torch.tensor([1e-3, 0.0])]
    got = [torch.tensor([1.0, -2.002]), torch.tensor([1e-3, 1e-5])]
    abs_err, rel_err = max_errors(got, want)
    assert abs_err == pytest.approx(0.002, rel=1e-3)
    # the second tensor's 1e-5 error against its scale 1e-3 dominates the relative error
    assert rel_err == pytest.approx(1e-2, rel=1e-3)


def _tiny_voxel_case():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(500, 3, generator=g, dtype=torch.float64)
    feats = torch.randn(500, 4, generator=g, dtype=torch.float64)

    def prepare(dtype):
        return pts.to(dtype), feats.to(dtype)

    def call(state, backend, backward):
        f = state[1].clone().requires_grad_(backward)
        with torch.set_grad_enabled(backward):
            grid = voxel_scatter_mean(state[0], f, 0.1, backend=backend)
            if not backward:
                return [grid.feats]
            # a materialised upstream: the stride-0 one of .sum() hits a voxel backward bug
            # that test_stress.py covers
            grid.feats.backward(torch.ones(grid.feats.shape, dtype=grid.feats.dtype))
        return [f.grad]
    return bench.Case("voxel", "tiny", prepare, call, 500.0, "Mpoints/s")


def test_bench_case_rows_and_fp32_vs_fp64():
    rows = bench.bench_case(_tiny_voxel_case(), repeats=1, opencl=opencl_available())
    per_mode = 3 if opencl_available() else 1
    assert len(rows) == 2 * per_mode
    for r in rows:
        assert r["min_ms"] <= r["median_ms"] <= r["max_ms"]
        # fp32 means of 500 values: ~1e-7; fp64 OpenCL against the fp64 reference: ~1e-16
        assert r["max_rel_err"] < (1e-12 if r["dtype"] == "float64" else 1e-5), r
        assert math.isfinite(r["throughput"]) and r["throughput"] > 0
    assert all(r["speedup_vs_torch"] == 1.0 for r in rows if r["backend"] == "torch")
    pairs = bench.fp32_vs_fp64(rows)
    assert len(pairs) == (2 if opencl_available() else 0)
    for p in pairs:
        assert p["fp64_rel_err"] < p["fp32_rel_err"] or p["fp32_rel_err"] == 0


def test_bench_case_without_fp64_has_no_fp64_rows():
    """A device without cl_khr_fp64 (rusticl, most phone GPUs) gets fp32 and torch rows only."""
    rows = bench.bench_case(_tiny_voxel_case(), repeats=1, opencl=opencl_available(), fp64=False)
    assert len(rows) == 2 * (2 if opencl_available() else 1)
    assert all(not (r["backend"] == "opencl" and r["dtype"] == "float64") for r in rows)
    assert bench.fp32_vs_fp64(rows) == []


def test_spconv_peer_rows_agree_with_the_reference():
    """With the optional extra ``bench`` (spconv), the sparse-conv case carries spconv's rows
    beside ours, against the same fp64 reference: fp32 sums over 27 x 32 products (~1e-6
    relative; forward and every gradient), so 1e-4 leaves room but catches a wrong weight
    layout or offset order (an O(1) error)."""
    pytest.importorskip("spconv.pytorch", reason="spconv missing: pip install 'volsplat-cl[bench]'")
    case = bench.sparse_conv_cases(quick=True)[0]
    assert list(case.peers) == ["spconv (1 thread)"]
    rows = bench.bench_case(case, repeats=1, opencl=opencl_available())
    peer = [r for r in rows if r["backend"] == "spconv (1 thread)"]
    assert [r["mode"] for r in peer] == ["fwd", "fwd+bwd"]
    for r in peer:
        assert r["max_rel_err"] < 1e-4 and r["median_ms"] > 0, r


def test_matmul_peak_is_a_rate():
    assert 0 < bench.matmul_peak_gflops(n=128, repeats=1) < 1e5


def test_cost_volume_depth_sweep_on_packaged_split():
    backend = "opencl" if opencl_available() else "torch"
    rows = bench.sweep_cost_volume_depths(quick=True, backend=backend)
    assert [r["D"] for r in rows] == [16, 32, 64, 128]
    # the quantisation error of the nearest candidate shrinks as D grows (uniform in 1/depth)
    quant = [r["quant_abs_rel"] for r in rows]
    assert quant == sorted(quant, reverse=True) and quant[-1] < 0.5 * quant[0]
    for r in rows:
        assert 0 <= r["wta_delta_1.25"] <= 1 and math.isfinite(r["wta_abs_rel_mean"])
        assert 0 <= r["skipped_samples"] <= 1


def test_plot_writes_a_figure_or_says_why(tmp_path):
    results = {"sweeps": {"cost_volume_D": [
        {"D": 16, "median_ms": 1.0, "wta_abs_rel_median": 0.3},
        {"D": 32, "median_ms": 2.0, "wta_abs_rel_median": 0.2}]}}
    path = tmp_path / "p.png"
    msg = bench.plot(results, str(path))
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        assert msg and "matplotlib" in msg
    else:
        assert msg is None and path.stat().st_size > 0


def test_pipeline_profile_training_size():
    # in the default run: it patches model internals by name, and a rename broke it unseen once
    p = bench.pipeline_profile(2, 64, None)
    stages = {r["stage"] for r in p["stages"]}
    assert {"backbone", "attention", "cost volume", "depth", "lifting", "U-Net", "head",
            "render"} <= stages
    assert sum(r["share"] for r in p["stages"]) == pytest.approx(1.0, abs=1e-6)
