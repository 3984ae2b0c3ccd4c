import os

import pytest
import torch

from volsplat_cl.runtime import opencl_available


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
requires_opencl = pytest.mark.skipif(
    os.environ.get("VOLSPLAT_BACKEND", "").lower() == "torch" or not opencl_available(),
    reason="no OpenCL device (or VOLSPLAT_BACKEND=torch)")


def requires_fp64():
    from volsplat_cl.runtime import get_runtime
    if not get_runtime().limits.fp64:
        pytest.skip("the OpenCL device has no fp64 (cl_khr_fp64)")
