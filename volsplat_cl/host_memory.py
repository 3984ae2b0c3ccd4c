"""Host allocator tuning for the commands: freed memory stays in the process for reuse.

glibc serves a large block with its own ``mmap`` and unmaps it on free (from 128 KiB, a limit
that rises as such blocks are freed, up to 32 MiB: every block of 32 MiB or more, always), and
it returns the top of its heap to the system once 128 KiB of it are free. At 256² most of this
model's tensors are that large (one [6, 32, 256, 256] fp32 map is 50 MB), so each new one pays a
page fault per 4 KiB on first touch, inside the torch op or kernel that writes it: on a 2-core
Xeon VM a ReLU of 292k x 32 floats took 57 ms into fresh memory and 8 ms into reused memory,
and 6 views at 256² took 7.07 s to reconstruct against 5.98 s with freed memory kept (README,
"Choosing a device and a backend"). Keeping freed blocks is what the allocators that PyTorch's
CPU tuning guide recommends (jemalloc, tcmalloc) do; here it is glibc's own ``mallopt``: no
``mmap`` for large blocks (``M_MMAP_MAX`` 0) and no trimming of the heap below 2 GiB free
(``M_TRIM_THRESHOLD``). The peak resident memory stays about that of the largest working set
(3-12 % more in those runs), and freed memory goes back to the system only when the process
ends, which suits a command: the command line calls this where work starts, and library users
may call it themselves.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

ENV = "VOLSPLAT_HOST_MALLOC"  # "system": leave the allocator as it is
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
# the user's own allocator choices, which this never overrides
_USER_SETTINGS = ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_",
                  "MALLOC_TOP_PAD_")


def _user_chose_allocator() -> bool:
    if any(k in os.environ for k in _USER_SETTINGS):
        return True
    if "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", ""):
        return True
    preload = os.environ.get("LD_PRELOAD", "")
    return any(name in preload for name in ("jemalloc", "tcmalloc", "mimalloc"))


def retain_freed_host_memory() -> bool:
    """Make glibc keep freed memory for reuse (see the module docstring). Returns True when it
    did; False off glibc, with ``VOLSPLAT_HOST_MALLOC=system``, or when the environment already
    chooses the allocator's behaviour (``MALLOC_*_`` variables, ``GLIBC_TUNABLES``, a
    preloaded jemalloc / tcmalloc / mimalloc)."""
    setting = os.environ.get(ENV, "retain")
    if setting not in ("retain", "system"):
        raise ValueError(f"{ENV} must be 'retain' or 'system', got {setting!r}")
    if setting == "system" or _user_chose_allocator():
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    # mallopt returns 1 on success; trimming off first, so no block is unmapped in between
    trim = libc.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(2 ** 31 - 1))
    mmap = libc.mallopt(_M_MMAP_MAX, ctypes.c_int(0))
    return bool(trim == 1 and mmap == 1)
