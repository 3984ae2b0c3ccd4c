"""The stress cases of ``volsplat-cl stress`` (volsplat_cl/stress.py) in the test suite.

Each case runs in fp32 on the OpenCL device (the torch backend where there is none) against the
fp64 torch reference, forward and backward; it must stay finite and within the tolerance the
case states (and justifies) in stress.py. The default run uses the "test" sizes (10^5 points
in one voxel, 10^4 overlapping Gaussians); the issue's full counts are marked slow.
"""
import pytest

from volsplat_cl import stress
from volsplat_cl.runtime import opencl_available

CASES = {f"{c.family}/{c.name}": c for c in stress.cases()}
LARGE = ("voxel/1e6 points in one voxel", "rasterize/1e5 overlapping Gaussians")


def _backend():
    return "opencl" if opencl_available() else "torch"


def _check(row):
    assert row.get("error") is None, row["error"]
    assert row["finite"], f"non-finite fp32 values: {row}"
    assert row["fwd_rel_err"] <= row["fwd_tol"], row
    assert row["bwd_rel_err"] <= row["bwd_tol"], row
    assert row["ok"]


# "voxel/4x fwd+bwd, upstream of sum()" found a real defect: the voxel backward read a freed
# temporary (a stride-0 upstream made contiguous); the runtime now keeps such tensors alive.
@pytest.mark.parametrize("name", sorted(CASES))
def test_stress_case(name):
    _check(stress.run_case(CASES[name], _backend(), scale="test"))


@pytest.mark.slow
@pytest.mark.parametrize("name", LARGE)
def test_stress_case_full_size(name):
    _check(stress.run_case(CASES[name], _backend(), scale="full"))


def test_stress_case_torch_backend_empty_and_extreme():
    # the torch backend (the CPU fallback) passes the same cases without OpenCL
    for name in ("cost_volume/features 1e20 x 1e-20", "voxel/empty", "sparse_conv/empty",
                 "rasterize/colours 1e-20"):
        _check(stress.run_case(CASES[name], "torch", scale="test"))


def test_stress_reports_a_failure():
    # a case whose fp32 result is wrong must fail (the suite is not vacuous)
    case = CASES["voxel/features 1e20"]

    def broken_run(inputs, backend):
        outs, grads = case.run(inputs, backend)
        if inputs[1].dtype.itemsize == 4:
            outs = [outs[0] * 1.001] + outs[1:]
        return outs, grads
    bad = stress.StressCase(case.family, case.name, case.definition, case.fwd_tol,
                            case.bwd_tol, case.why, case.make, broken_run)
    row = stress.run_case(bad, "torch", scale="test")
    assert not row["ok"] and row["fwd_rel_err"] > case.fwd_tol


def test_cli_stress_and_bench_parse():
    from volsplat_cl.cli import build_parser
    args = build_parser().parse_args(["stress", "--quick"])
    assert args.quick and args.func is stress.main_from_args
    args = build_parser().parse_args(["bench", "--ops", "voxel", "--quick", "--json", "x.json"])
    assert args.ops == "voxel" and args.json == "x.json"
