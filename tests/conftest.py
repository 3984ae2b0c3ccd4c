import importlib.util
import os
import pathlib

import pytest
import torch


def pytest_report_header(config):
    from volsplat_cl.runtime import default_backend, get_runtime
    try:
        dev = get_runtime().device_name
    except Exception as exc:  # noqa: BLE001 - only a header line
        dev = f"none ({exc})"
    return [f"volsplat-cl: backend default={default_backend()}, OpenCL device={dev}"]


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


# Tests that exercise the OpenCL path by name skip (with a reason) when no device is found,
# and when VOLSPLAT_BACKEND=torch asks for a run of the suite without OpenCL.
def _why_no_opencl():
    """None where the OpenCL cases can run, else why not (a refused device says why)."""
    from volsplat_cl.runtime import OpenCLUnavailable, get_runtime
    if os.environ.get("VOLSPLAT_BACKEND", "").lower() == "torch":
        return "VOLSPLAT_BACKEND=torch"
    try:
        get_runtime()
    except OpenCLUnavailable as exc:
        return f"no OpenCL device: {exc}"
    return None


_NO_OPENCL = _why_no_opencl()
requires_opencl = pytest.mark.skipif(_NO_OPENCL is not None, reason=str(_NO_OPENCL))


def requires_fp64():
    from volsplat_cl.runtime import get_runtime
    if not get_runtime().limits.fp64:
        pytest.skip("the OpenCL device has no fp64 (cl_khr_fp64)")


def load_tool(name: str):
    """tools/<name>.py as a module (the tools are scripts, not part of the package)."""
    path = pathlib.Path(__file__).resolve().parents[1] / "tools" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool
