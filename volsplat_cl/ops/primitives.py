"""Device-wide scan and sort (cl/scan_sort.cl), shared by the kernel families.

Both work on :class:`~volsplat_cl.runtime.DeviceArray` buffers so that callers can chain them
with their own kernels without a round trip through the host. ``*_reference`` functions are the
torch oracles the tests compare against.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np
import torch

from ..runtime import DeviceArray, Runtime

# Digits of 8 bits, widened up to 11 while the digit-major histogram (2^bits x items) stays
# within 2^15 counts: CPU drivers (16 items or fewer) then sort 17-22-bit keys in 2 passes
# instead of 3, each pass 5 launches; GPUs (thousands of items) keep 8.
RADIX_BITS, MAX_RADIX_BITS, MAX_HISTOGRAM = 8, 11, 1 << 15
_PROGRAM = "scan_sort"


def launch_chunks(rt: Runtime, n: int) -> Tuple[int, int, int]:
    """(items, chunk, local size) for a chunk-per-work-item pass over n elements.

    CPU drivers run each work-group on one thread, so one work-item per group and a few groups
    per core; GPUs want many work-items, bounded so the digit-major histogram stays small.
    """
    if rt.limits.is_cpu:
        local = 1
        cap = 8 * max(1, rt.limits.compute_units)
        min_chunk = 4096
    else:
        local = max(1, min(64, rt.limits.max_work_group_size))
        cap = 4096
        min_chunk = 256
    items = int(min(cap, max(1, -(-n // min_chunk))))
    items = -(-items // local) * local
    chunk = max(1, -(-n // items))
    return items, chunk, local


def exclusive_scan(rt: Runtime, values: DeviceArray, n: int, out: DeviceArray = None,
                   read_total: bool = True) -> int:
    """Exclusive prefix sum of ``values[:n]`` (uint32) into ``out`` (default: in place).

    Returns the total (0 without ``read_total``: then nothing waits for the device). The total
    must fit in uint32 (callers scan counts of at most 2^32 - 1).
    """
    out = values if out is None else out
    if n == 0:
        return 0
    items, chunk, local = launch_chunks(rt, n)
    sums = rt.scratch((items + 1,), torch.int32)
    rt.launch(rt.kernel(_PROGRAM, "scan_chunk_sums"), (items,), (local,),
              values, n, chunk, items, sums)
    rt.launch(rt.kernel(_PROGRAM, "scan_chunk_offsets"), (1,), (1,), sums, items)
    rt.launch(rt.kernel(_PROGRAM, "scan_chunk_write"), (items,), (local,),
              values, n, chunk, items, sums, out)
    if not read_total:
        return 0
    total = np.empty(1, np.uint32)
    rt.cl.enqueue_copy(rt.queue, total, sums.buf, src_offset=4 * items, is_blocking=True)
    return int(total[0])


def radix_sort_pairs(rt: Runtime, keys: DeviceArray, n: int, key_bits: int,
                     values: DeviceArray = None) -> Tuple[DeviceArray, DeviceArray]:
    """Stable sort of ``keys[:n]`` (uint64, only the low ``key_bits`` bits may be set).

    ``values`` (uint32) travel with the keys; by default the identity permutation, so the second
    result is the argsort. Returns (sorted keys, permuted values) as new scratch buffers; the
    inputs are left unchanged.
    """
    if not 0 <= key_bits <= 64:
        raise ValueError(f"key_bits must be in [0, 64], got {key_bits}")
    items, chunk, local = launch_chunks(rt, max(n, 1))
    keys_a = rt.scratch((max(n, 1),), torch.int64)
    vals_a = rt.scratch((max(n, 1),), torch.int32)
    keys_b = rt.scratch((max(n, 1),), torch.int64)
    vals_b = rt.scratch((max(n, 1),), torch.int32)
    if n == 0:
        return keys_a, vals_a
    rt.cl.enqueue_copy(rt.queue, keys_a.buf, keys.buf, byte_count=8 * n)
    if values is None:
        rt.launch(rt.kernel(_PROGRAM, "iota_uint"), (n,), None, vals_a, n)
    else:
        rt.cl.enqueue_copy(rt.queue, vals_a.buf, values.buf, byte_count=4 * n)
    passes, bits = radix_passes(key_bits, items)
    nh = (1 << bits) * items
    hist = rt.scratch((nh,), torch.int32)
    counts = rt.scratch((nh,), torch.int32)  # per-chunk counters, item-major
    hist_k = rt.kernel(_PROGRAM, "radix_histogram")
    scatter_k = rt.kernel(_PROGRAM, "radix_scatter")
    for p in range(passes):
        shift = p * bits
        rt.launch(hist_k, (items,), (local,), keys_a, n, chunk, items, shift, bits, counts, hist)
        exclusive_scan(rt, hist, nh, read_total=False)  # its total is n: no wait
        rt.launch(scatter_k, (items,), (local,), keys_a, vals_a, n, chunk, items,
                  shift, bits, hist, counts, keys_b, vals_b)
        keys_a, keys_b = keys_b, keys_a
        vals_a, vals_b = vals_b, vals_a
    return keys_a, vals_a


def radix_passes(key_bits: int, items: int) -> Tuple[int, int]:
    """(passes, digit bits) of a sort of ``key_bits``-bit keys in ``items`` chunks: as few
    passes as digits of at most MAX_RADIX_BITS allow, the digits as even as possible."""
    widest = RADIX_BITS
    while widest < MAX_RADIX_BITS and (2 << widest) * items <= MAX_HISTOGRAM:
        widest += 1
    passes = -(-key_bits // widest)
    return passes, (-(-key_bits // passes) if passes else RADIX_BITS)


def bits_needed(max_value: int) -> int:
    """Bits that hold every integer in [0, max_value]."""
    return max(1, int(max_value).bit_length())


def exclusive_scan_reference(values: torch.Tensor) -> torch.Tensor:
    return torch.cumsum(values.to(torch.int64), 0) - values.to(torch.int64)


def radix_sort_pairs_reference(keys: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    sorted_keys, order = torch.sort(keys, stable=True)
    return sorted_keys, order
