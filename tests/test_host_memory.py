"""The commands' host allocator setting (volsplat_cl/host_memory.py): freed memory is reused
without new page faults, and the user's own allocator choices are left alone. Each case runs in
a fresh interpreter, since mallopt changes the whole process."""
import os
import platform
import subprocess
import sys

import pytest

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# 128 MiB touched and freed, then 64 MiB allocated and touched: the second allocation's minor
# page faults are what a fresh tensor costs (16,384 of 4 KiB pages where glibc unmapped the
# first block). The first block is larger so the second fits its hole wherever the heap's
# small allocations in between put it.
_PROBE = """
import resource, sys
import torch
from volsplat_cl.host_memory import retain_freed_host_memory
print(retain_freed_host_memory())
x = torch.ones(32 << 20)
del x
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
y = torch.ones(16 << 20)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _probe(**env):
    clean = {k: v for k, v in os.environ.items()
             if not k.startswith("MALLOC_") and k not in ("GLIBC_TUNABLES", "LD_PRELOAD",
                                                          "VOLSPLAT_HOST_MALLOC")}
    out = subprocess.run([sys.executable, "-c", _PROBE], env={**clean, **env},
                         capture_output=True, text=True, check=True).stdout.split()
    return out[0] == "True", int(out[1])


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_freed_memory_is_reused_without_page_faults():
    applied, faults = _probe()
    assert applied
    # reused heap pages fault no more; 256 leaves room for the interpreter's own small pages
    assert faults < 256, f"{faults} page faults for a reused 64 MiB block"


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_the_system_setting_and_the_users_own_choices_are_left_alone():
    for env in ({"VOLSPLAT_HOST_MALLOC": "system"}, {"MALLOC_ARENA_MAX": "2",
                                                     "MALLOC_MMAP_MAX_": "65536"},
                {"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=4096"}):
        applied, _ = _probe(**env)
        assert not applied, env


def test_a_bad_setting_is_one_clear_error():
    r = subprocess.run([sys.executable, "-m", "volsplat_cl.cli", "devices"],
                       env={**os.environ, "VOLSPLAT_HOST_MALLOC": "jemalloc"},
                       capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "VOLSPLAT_HOST_MALLOC" in lines[0] and "'jemalloc'" in lines[0]
