"""Which OpenCL device to trust, and which is the default: the fastest that passes the self-test.

A device's verdict comes from :mod:`volsplat_cl.selftest` run in a process of its own (a driver
whose compiler crashes, as Intel's did on one kernel, takes only that process down, and the
device is then not trusted). Verdicts are cached as JSON under ``<cache dir>/devices/``, keyed by
the device, its OpenCL and driver versions, the package version and a hash of the kernel
sources: a process start reads one small file per device, and the self-test runs again only
when one of those changes. The self-test process sees the device as it is (no
VOLSPLAT_CL_LIMITS), so one verdict serves every process on that device.

Among trusted devices the default is the one with the largest calibration speedup (the
geometric mean of a sparse-convolution's and a plane sweep's forward+backward speedups, the
U-Net's and the depth stage's hot kernels, against the torch reference timed in the same
rounds), whatever its type or place in the platform list.

Other work on the machine changes that ranking (two trainings running once made pip's PoCL 3.0
outrank Debian's 3.1, which is 1.4x faster on a quiet machine), so a verdict records the load
it was calibrated under; one taken on a busy machine is re-taken by the first process that
finds the machine quiet.

This module takes the runtime's DeviceInfo records and imports nothing from the runtime.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import pathlib
import signal
import subprocess
import sys
from typing import Dict, List, Optional, Sequence, Tuple

from .io import atomic_output, cache_dir

# First self-test of a device: kernel builds dominate (a minute or two on a slow, busy CPU).
SELFTEST_TIMEOUT_S = 900
_MARK = "VOLSPLAT_SELFTEST "
# Variables that would make the self-test process test something else than the device as is.
_CHILD_UNSET = ("VOLSPLAT_CL_LIMITS", "VOLSPLAT_CL_SYNC", "VOLSPLAT_BACKEND")
# Busy: more than half the CPUs' worth of runnable work over the last minute. The calibration
# times the device and the torch reference on every core, so that much other work skews it.
BUSY_LOAD_PER_CPU = 0.5


def load_per_cpu() -> Optional[float]:
    """The 1-minute load average over the CPU count (None where the OS has no load average)."""
    try:
        return os.getloadavg()[0] / (os.cpu_count() or 1)
    except (AttributeError, OSError):
        return None


def calibrated_busy(verdict: Dict[str, object]) -> bool:
    load = verdict.get("load_per_cpu")
    return isinstance(load, (int, float)) and load > BUSY_LOAD_PER_CPU


def _sources_hash(cl_dir: pathlib.Path) -> str:
    """The kernels, their launches and the checks run on them: a change to any calls for a new
    verdict."""
    here = pathlib.Path(__file__).resolve().parent
    paths = [p for p in sorted(cl_dir.iterdir()) if p.suffix in (".cl", ".h")]
    digest = hashlib.sha256()
    # the ops modules choose each kernel's -D specialisation and launch shape: part of what ran
    ops = sorted((here / "ops").glob("*.py"))
    for path in paths + ops + [here / "selftest.py", here / "stress.py"]:
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


def fingerprint(info, cl_dir: pathlib.Path) -> str:
    from . import __version__
    return "|".join((info.platform, info.name, info.version, info.driver, __version__,
                     _sources_hash(cl_dir)))


def _verdict_path(key: str) -> pathlib.Path:
    return cache_dir() / "devices" / (hashlib.sha256(key.encode()).hexdigest()[:24] + ".json")


def cached_verdict(info, cl_dir: pathlib.Path, retake_busy: bool = True
                   ) -> Optional[Dict[str, object]]:
    """The stored verdict, or None when there is none for this fingerprint, or when it was
    calibrated on a busy machine that is quiet now (``retake_busy``: then it is worth re-taking)."""
    key = fingerprint(info, cl_dir)
    try:
        verdict = json.loads(_verdict_path(key).read_text())
    except (OSError, ValueError):
        return None
    if verdict.get("fingerprint") != key:
        return None
    if retake_busy and calibrated_busy(verdict):
        now = load_per_cpu()
        if now is not None and now <= BUSY_LOAD_PER_CPU:
            return None
    return verdict


def run_selftest(info, cl_dir: pathlib.Path) -> Dict[str, object]:
    """Self-test device ``info.index`` in a child process; the verdict is cached unless the child
    timed out (a busy machine is no evidence against the device)."""
    key = fingerprint(info, cl_dir)
    env = {k: v for k, v in os.environ.items() if k not in _CHILD_UNSET}
    env.update(VOLSPLAT_CL_DEVICE=str(info.index), VOLSPLAT_CL_SKIP_SELFTEST="1")
    cache = True
    load = load_per_cpu()  # the other work's: the child has not started yet
    try:
        out = subprocess.run([sys.executable, "-m", "volsplat_cl.selftest"], env=env,
                             capture_output=True, text=True, timeout=SELFTEST_TIMEOUT_S)
        lines = [ln for ln in out.stdout.splitlines() if ln.startswith(_MARK)]
        if out.returncode == 0 and lines:
            verdict = json.loads(lines[-1][len(_MARK):])
        else:
            verdict = {"trusted": False, "cases": [],
                       "reason": f"the self-test process {_exit_text(out.returncode)}: "
                                 f"{_last_line(out.stderr)}"}
    except subprocess.TimeoutExpired:
        verdict = {"trusted": False, "cases": [],
                   "reason": f"the self-test took over {SELFTEST_TIMEOUT_S} s"}
        cache = False
    verdict.update(fingerprint=key, label=info.label, load_per_cpu=load)
    if cache:
        try:
            path = _verdict_path(key)
            with atomic_output(str(path)) as tmp:
                pathlib.Path(tmp).write_text(json.dumps(verdict, indent=1))
        except OSError:  # a read-only cache only costs the next process the same self-test
            pass
    return verdict


def _exit_text(returncode: int) -> str:
    if returncode < 0:
        try:
            return f"died of {signal.Signals(-returncode).name}"
        except ValueError:
            return f"died of signal {-returncode}"
    return f"exited with status {returncode}"


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1][:300] if lines else "no output"


def verdict(info, cl_dir: pathlib.Path) -> Dict[str, object]:
    """The cached verdict for the device, or a fresh self-test's."""
    return cached_verdict(info, cl_dir) or run_selftest(info, cl_dir)


def _speedup(verdict: Dict[str, object]) -> float:
    """The calibration's speedup over the torch reference (0 for a verdict without one)."""
    value = verdict.get("speedup")
    return float(value) if isinstance(value, (int, float)) and value > 0 else 0.0


def choose_default(candidates: Sequence, cl_dir: pathlib.Path) -> Tuple[Optional[object], str]:
    """(the fastest trusted device or None, why): every candidate gets a verdict first."""
    verdicts: List[Tuple[object, Dict[str, object]]] = [(c, verdict(c, cl_dir))
                                                        for c in candidates]
    trusted = [(c, v) for c, v in verdicts if v.get("trusted")]
    refused = "; ".join(f"[{c.index}] {c.label}: {v.get('reason')}"
                        for c, v in verdicts if not v.get("trusted"))
    if not trusted:
        return None, f"no OpenCL device passed the self-test ({refused})"
    trusted.sort(key=lambda cv: -_speedup(cv[1]))
    best = trusted[0][0]
    timings = ", ".join(f"[{c.index}] {_speedup(v):.2f}x "
                        f"({float(v.get('calibration_ms', math.nan)):.1f} ms)" for c, v in trusted)
    if len(trusted) > 1:
        why = (f"passed the self-test and is the fastest of {len(trusted)} that did "
               f"(calibration: the geometric mean of the sparse-conv and cost-volume speedups "
               f"over the torch reference: {timings})")
    else:
        why = f"the only device that passed the self-test (calibration: {timings})"
    if refused:
        why += f"; not trusted: {refused}"
    return best, why
