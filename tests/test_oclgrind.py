"""Every kernel under the Oclgrind simulator: any report (invalid access, data race,
uninitialised value, API misuse) fails the test with the report in the message.

Target: `python -m pytest -m oclgrind` (excluded from the default run; .ci/run runs it).
Needs Debian's `oclgrind` package; the tests skip with a reason where it is not installed.
"""
import os
import re
import subprocess
import sys

import pytest

import oclgrind_cases
from volsplat_cl import runtime
import oclgrind_shadow_repro

HERE = os.path.dirname(os.path.abspath(__file__))
OCLGRIND_ICD = runtime.OCLGRIND_ICD

pytestmark = [
    pytest.mark.oclgrind,
    pytest.mark.skipif(not os.path.exists(OCLGRIND_ICD),
                       reason=f"Oclgrind not installed ({OCLGRIND_ICD}); apt-get install oclgrind"),
]

# Launch-shape variants: the device's own (Oclgrind reports a CPU-type device, so the CPU shapes),
# the shapes kernels use on GPUs, and a small device as phones have.
VARIANTS = {
    "native": "",
    "gpu-shapes": "is_cpu=0",
    "small-device": "is_cpu=0,max_work_group_size=64,local_mem_size=16384,int64_atomics=0",
}

# pyopencl asks every device for OpenCL 2.x/3.0 properties when it builds programs; Oclgrind
# (OpenCL 1.2) answers CL_INVALID_VALUE, which its API checker reports. That is the host
# library probing, not a kernel defect.
_BENIGN = re.compile(r"OpenCL runtime error detected\s+Function: clGetDeviceInfo\s+"
                     r"Error:\s+CL_INVALID_VALUE\s+For argument 'param_name'", re.S)
_REPORT_HEADER = re.compile(
    r"^(Invalid (read|write)|.*data race|Uninitiali[sz]ed value|Work-group divergence|"
    r"Oclgrind - |.*(out of bounds|barrier divergence))", re.I)


def oclgrind_reports(stderr: str):
    """The report blocks Oclgrind printed (blank-line separated), minus the benign ones."""
    reports = []
    for block in re.split(r"\n\s*\n", stderr):
        text = block.strip("\n")
        if not text or _BENIGN.search(text):
            continue
        first = text.lstrip().splitlines()[0]
        if _REPORT_HEADER.match(first) or "\tKernel:" in text:
            reports.append(text)
    return reports


def _oclgrind_env(**extra):
    env = dict(os.environ)
    env.update({"OCL_ICD_FILENAMES": OCLGRIND_ICD, "PYOPENCL_NO_CACHE": "1"}, **extra)
    return env


def _run_case(family: str, limits: str):
    env = _oclgrind_env(VOLSPLAT_CL_DEVICE="oclgrind", VOLSPLAT_BACKEND="opencl",
                        VOLSPLAT_CL_LIMITS=limits, OCLGRIND_CHECK_API="1",
                        OCLGRIND_DATA_RACES="1", OCLGRIND_UNINITIALIZED="1", VOLSPLAT_CL_SYNC="1")
    return subprocess.run([sys.executable, os.path.join(HERE, "oclgrind_cases.py"), family],
                          env=env, capture_output=True, text=True, timeout=900)


def test_report_parser_sees_real_reports():
    sample = ("\nInvalid write of size 4 at global memory address 0x10\n\tKernel: f\n"
              "\tEntity: Global(16,0,0)\n\n"
              "Oclgrind - OpenCL runtime error detected\n\tFunction: clGetDeviceInfo\n"
              "\tError:    CL_INVALID_VALUE\n\tFor argument 'param_name'\n\n"
              "Read-write data race at global memory address 0x20\n\tKernel: g\n")
    reports = oclgrind_reports(sample)
    assert len(reports) == 2 and reports[0].startswith("Invalid write")


@pytest.mark.parametrize("variant", sorted(VARIANTS))
@pytest.mark.parametrize("family", sorted(oclgrind_cases.CASES))
def test_family_is_clean_under_oclgrind(family, variant):
    out = _run_case(family, VARIANTS[variant])
    reports = oclgrind_reports(out.stderr)
    assert not reports, (f"Oclgrind reported {len(reports)} problem(s) in {family} "
                         f"[{variant}]:\n\n" + "\n\n".join(reports[:5]))
    assert out.returncode == 0, f"{family} [{variant}] failed:\n{out.stdout}\n{out.stderr[-4000:]}"
    assert f"{family}: ok" in out.stdout
    assert "Oclgrind" in out.stdout  # it really ran on the simulator


_UNINITIALIZED = re.compile(r"^(Uninitiali[sz]ed value|Controlflow depends on uninitiali[sz]ed|"
                            r"Instruction depends on an uninitiali[sz]ed)", re.M)


@pytest.mark.parametrize("scenario", sorted(oclgrind_shadow_repro.EXPECTED))
def test_oclgrind_shadow_tracking_is_as_the_runtime_assumes(scenario):
    """Pins the Oclgrind behaviour behind Runtime._allocate: if a scenario changes (a newer
    Oclgrind), revisit the runtime's Oclgrind buffer handling and oclgrind_shadow_repro.py."""
    out = subprocess.run([sys.executable, os.path.join(HERE, "oclgrind_shadow_repro.py"), scenario],
                         env=_oclgrind_env(OCLGRIND_UNINITIALIZED="1"), capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0 and f"{scenario}: ran" in out.stdout, out.stdout + out.stderr[-4000:]
    seen = "reports" if _UNINITIALIZED.search(out.stderr) else "clean"
    assert seen == oclgrind_shadow_repro.EXPECTED[scenario], out.stderr[-4000:]
