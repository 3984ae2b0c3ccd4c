"""Sparse 3D convolution as gather-GEMM-scatter (docs/design.md, kernel family 3).

``sparse_conv3d`` builds (or reuses) a :class:`KernelMap` -- per kernel offset the (input row,
output row) pairs -- and runs cl/sparse_conv.cl: a fused gather-GEMM-scatter, one launch per
non-empty offset or (CPU drivers, maps built in query order) one launch walking all offsets per
part of the outputs; no float atomics either way (within an offset an output row appears once).
The input gradient is the same kernel on the adjoint map (for a submanifold map of an odd
kernel: the map itself with flipped weights), the weight gradient a tiled reduction over the
pairs. ``sparse_conv3d_reference`` (index_select + mm + index_add_ per offset) and
``build_kernel_map_reference`` (torch.sort + searchsorted) are the torch backend and the tests'
oracle. Both backends give the same pairs per offset (grouped by offset; the reference sorts
them by output row, the device map by the outputs' (b, i, j, k) order -- the same order when the
coords are sorted, as voxel_scatter_mean returns them). Maps are cached per coords object
(:data:`kernel_map_cache`), so every layer at one resolution reuses one map and the transposed
decoder reuses the encoder's strided maps. Output channels are padded internally to whole
native vectors (e.g. 164 -> 176) and sliced back.

Offsets: with r = (kernel_size - 1) // 2, delta in {-r, ..., kernel_size - 1 - r}^3, index k
row-major over (dx, dy, dz); weight[k] is [Cin, Cout].
* stride 1, not transposed: submanifold, outputs on the input sites.
* stride s: outputs at unique(floor(coords / s)) sorted by (b, i, j, k) (or at ``out_coords``),
  out[o] = sum_delta W[delta] x[s*o + delta].
* transposed: onto ``out_coords`` (fine), out[f] = sum over (o, delta) with s*o + delta = f of
  x[o] W[delta]: the strided map read backwards (reused from the cache when that map exists).
"""
from __future__ import annotations

import collections
import dataclasses
import weakref
from typing import Dict, List, Optional, Tuple

import numpy as np
import torch

from ..runtime import DeviceArray, get_runtime, resolve_backend
from .checks import FLOAT_DTYPES, check_tensor
from .primitives import bits_needed, exclusive_scan, launch_chunks, radix_sort_pairs

_PROGRAM = "sparse_conv"
# Queries per work-item of the merge-join map query (one binary search, then galloping).
_QUERY_CHUNK = 128
_MAX_SORTED_KS = 8  # MAX_KS in cl/sparse_conv.cl
# The merge-join query reads an occupancy bitmap of the searched set's box (with a rank per
# 32-bit word) instead of searching its sorted keys when the box has at most this many cells per
# site, and at most _DENSE_MAX_CELLS (32 MiB of bits and 32 MiB of ranks, within OpenCL's
# smallest guaranteed allocation of 128 MiB). The bitmap costs its zero fill, a bit per cell;
# the search a gallop per site and offset. On 100k surface sites (2-core Xeon, PoCL 3.1) the
# bitmap took half the search's time up to 500 cells per site and broke even near 4,000; 6
# views of 256² at 0.01 voxels have 417 and 70 at the U-Net's two finest levels.
_DENSE_CELLS_PER_SITE = 2048
_DENSE_MAX_CELLS = 1 << 28
# The searched set's keys are packed in its box widened by this many sites along i, j and k, so
# that a submanifold map finds the neighbour at offset delta by adding delta's key shift
# (kmap_shift_count / kmap_shift_emit): every offset of a kernel up to _MAX_SORTED_KS.
_KEY_PAD = _MAX_SORTED_KS // 2
_KEY_LIMIT = 2 ** 63
_COORD_LIMIT = 2 ** 30


# --------------------------------------------------------------------------------------------
# Kernel map


@dataclasses.dataclass
class KernelMap:
    """Per offset k, the pairs pair_in[offsets[k]:offsets[k+1]] -> pair_out[...] (int32 rows).

    ``out_coords`` are the output sites (the input coords object itself for a submanifold map).
    ``dev_in`` / ``dev_out`` / ``dev_offsets`` are the same arrays on the OpenCL device.
    """

    kernel_size: int
    stride: int
    transposed: bool
    n_in: int
    n_out: int
    out_coords: torch.Tensor
    pair_in: torch.Tensor
    pair_out: torch.Tensor
    offsets: List[int]
    dev_in: Optional[DeviceArray] = None
    dev_out: Optional[DeviceArray] = None
    dev_offsets: Optional[DeviceArray] = None
    # device maps built in query order: the pairs of offset k for the outputs of part p start
    # at part_slots[k * nparts + p] (each part owns its output rows), see sconv_gemm_parts
    part_slots: Optional[DeviceArray] = None
    nparts: int = 0
    submanifold: bool = False  # stride 1 onto the input sites themselves

    @property
    def kernel_volume(self) -> int:
        return self.kernel_size ** 3

    @property
    def num_pairs(self) -> int:
        return self.offsets[-1]

    def pairs_per_offset(self) -> List[int]:
        return [b - a for a, b in zip(self.offsets[:-1], self.offsets[1:])]

    def swapped(self) -> "KernelMap":
        """The adjoint map (inputs and outputs exchanged), for input gradients and the
        transposed convolution; the pairs of an offset are then sorted by input row."""
        return KernelMap(self.kernel_size, self.stride, not self.transposed, self.n_out,
                         self.n_in, self.out_coords, self.pair_out, self.pair_in, self.offsets,
                         self.dev_out, self.dev_in, self.dev_offsets)

    @property
    def outputs_once(self) -> bool:
        """Every output row has exactly one pair: a transposed map whose kernel equals its stride
        (an output's one input is its parent site) that covers all its outputs."""
        return (self.transposed and self.kernel_size == self.stride
                and self.num_pairs == self.n_out)

    @property
    def symmetric(self) -> bool:
        """A submanifold map of an odd kernel: its adjoint is itself with offset k read as
        kvol - 1 - k (delta -> -delta), so input gradients run on the same map."""
        return self.submanifold and self.kernel_size % 2 == 1

    def device_arrays(self, rt) -> Tuple[DeviceArray, DeviceArray, DeviceArray]:
        if self.dev_in is None:
            self.dev_in = rt.upload(self.pair_in)
            self.dev_out = rt.upload(self.pair_out)
            self.dev_offsets = rt.upload(torch.tensor(self.offsets, dtype=torch.int32))
        return self.dev_in, self.dev_out, self.dev_offsets


def kernel_offsets(kernel_size: int) -> torch.Tensor:
    """[k^3, 3] int64 offsets delta, row-major over (dx, dy, dz)."""
    r = (kernel_size - 1) // 2
    rng = torch.arange(kernel_size, dtype=torch.int64) - r
    return torch.cartesian_prod(rng, rng, rng).reshape(-1, 3)


def _box(coords: torch.Tensor, name: str = "coords") -> Tuple[List[int], List[int]]:
    """Per-column minima and maxima; refuses sites beyond +-2^30 (offsets must not overflow)."""
    # numpy: torch's min over a dim would wake its OpenMP workers (see ops/voxel.py); column
    # by column: numpy's min over axis 0 of [50k, 4] took 3 ms, four column minima 0.17
    c = coords.numpy()
    cols = range(c.shape[1])
    lo = [int(c[:, j].min()) for j in cols] if c.shape[0] else [0] * c.shape[1]
    hi = [int(c[:, j].max()) for j in cols] if c.shape[0] else [0] * c.shape[1]
    if min(lo) <= -_COORD_LIMIT or max(hi) >= _COORD_LIMIT:
        raise ValueError(f"{name} must lie within +-2^30, got range [{min(lo)}, {max(hi)}]")
    return lo, hi


def _spans(lo, hi) -> List[int]:
    spans = [int(h) - int(l) + 1 for l, h in zip(lo, hi)]
    total = 1
    for s in spans:
        total *= s
    if total > _KEY_LIMIT:
        raise ValueError(f"coords span {spans} sites along (b, i, j, k): {total} keys do not fit "
                         "in 63 bits")
    return spans


def _check_coords(name: str, coords) -> torch.Tensor:
    """Shape and dtype (cheap, on every call); the range is checked where a map is built."""
    check_tensor(name, coords, (None, 4), (torch.int32,))
    return coords.contiguous()


def _duplicate_error(name: str) -> ValueError:
    return ValueError(f"{name} must hold unique (b, i, j, k) rows, got duplicate coordinates")


def _floor_coords(coords: torch.Tensor, stride: int) -> torch.Tensor:
    out = coords.to(torch.int64).clone()
    out[:, 1:] = torch.div(out[:, 1:], stride, rounding_mode="floor")
    return out


def _pack(c: torch.Tensor, lo, spans) -> torch.Tensor:
    rel = c - torch.tensor(lo, dtype=torch.int64)
    return ((rel[:, 0] * spans[1] + rel[:, 1]) * spans[2] + rel[:, 2]) * spans[3] + rel[:, 3]


def build_kernel_map_reference(coords: torch.Tensor, kernel_size: int = 3, stride: int = 1,
                               transposed: bool = False,
                               out_coords: Optional[torch.Tensor] = None) -> KernelMap:
    """The kernel map in torch ops (sort + searchsorted): the torch backend and the oracle."""
    coords = _check_coords("coords", coords)
    n_in = coords.shape[0]
    src = coords.to(torch.int64)
    if out_coords is None:
        if transposed and stride > 1:
            raise ValueError("out_coords is required for a transposed convolution with stride > 1")
        if stride > 1:
            out_coords = torch.unique(_floor_coords(coords, stride), dim=0).to(torch.int32) \
                if n_in else coords.new_zeros(0, 4)
        else:
            out_coords = coords
    else:
        out_coords = _check_coords("out_coords", out_coords)
    kvol = kernel_size ** 3
    if n_in == 0 or out_coords.shape[0] == 0:
        empty = torch.zeros(0, dtype=torch.int32)
        return KernelMap(kernel_size, stride, transposed, n_in, out_coords.shape[0], out_coords,
                         empty, empty.clone(), [0] * (kvol + 1))
    lo, hi = _box(src)
    spans = _spans(lo, hi)
    keys = _pack(src, lo, spans)
    skeys, perm = torch.sort(keys)
    if bool((skeys[1:] == skeys[:-1]).any()):
        raise _duplicate_error("coords")
    q = out_coords.to(torch.int64)
    lo_t, hi_t = torch.tensor(lo), torch.tensor(hi)
    ins, outs, offsets = [], [], [0]
    for delta in kernel_offsets(kernel_size):
        full = torch.cat([torch.zeros(1, dtype=torch.int64), delta])
        if transposed:
            num = q - full
            ok = (torch.remainder(num[:, 1:], stride) == 0).all(1)
            target = torch.cat([num[:, :1], torch.div(num[:, 1:], stride, rounding_mode="floor")],
                               1)
        else:
            target = torch.cat([q[:, :1], q[:, 1:] * stride], 1) + full
            ok = torch.ones(q.shape[0], dtype=torch.bool)
        ok &= ((target >= lo_t) & (target <= hi_t)).all(1)
        key = _pack(torch.where(ok[:, None], target, lo_t), lo, spans)
        pos = torch.searchsorted(skeys, key).clamp_(max=n_in - 1)
        ok &= skeys[pos] == key
        rows = torch.nonzero(ok).flatten()
        ins.append(perm[pos[rows]].to(torch.int32))
        outs.append(rows.to(torch.int32))
        offsets.append(offsets[-1] + rows.numel())
    return KernelMap(kernel_size, stride, transposed, n_in, out_coords.shape[0], out_coords,
                     torch.cat(ins), torch.cat(outs), offsets,
                     submanifold=out_coords is coords and stride == 1 and not transposed)


@dataclasses.dataclass
class _SortedIndex:
    """The searched set of a coords tensor on the device: box, spans, sorted keys, argsort."""

    lo: List[int]
    hi: List[int]
    spans: List[int]
    keys: DeviceArray
    perm: DeviceArray
    coords: DeviceArray
    duplicates: DeviceArray  # [1] int32, non-zero when coords has duplicate rows
    perm_identity: bool = False  # coords arrived in key order: perm[i] = i

    def check_unique(self) -> None:
        if self.duplicates is not None:
            if int(self.duplicates.torch()[0]):
                raise _duplicate_error("coords")
            self.duplicates = None  # checked once


def _launch(rt, kernel, global_size, *args) -> None:
    """Launch with a fixed local size: PoCL compiles a kernel once per local size, so letting the
    driver choose one per global size would recompile for every new number of sites."""
    local = [1] * len(global_size)
    local[0] = rt.local_size(kernel, cpu=64, gpu=128)
    rt.launch(kernel, global_size, local, *args)


def _sort_coords(rt, coords: torch.Tensor, div: int, dev_coords: DeviceArray = None,
                 pad: int = 0):
    """Sorted keys of (b, floor(c / div)) and their argsort, on the device, and whether the
    keys arrived sorted (the argsort is then the identity); the keys' box is the sites' box
    widened by ``pad`` along i, j and k."""
    src = _floor_coords(coords, div) if div > 1 else coords
    lo, hi = _box(src)
    lo = lo[:1] + [int(x) - pad for x in lo[1:]]
    hi = hi[:1] + [int(x) + pad for x in hi[1:]]
    spans = _spans(lo, hi)
    n = coords.shape[0]
    dev = dev_coords if dev_coords is not None else rt.upload(coords)
    keys = rt.scratch((n,), torch.int64)
    # our own identity values (radix_sort_pairs' default launches with a driver-chosen local
    # size, which PoCL recompiles for every new n)
    rows = rt.scratch((n,), torch.int32)
    _launch(rt, rt.kernel(_PROGRAM, "kmap_pack_keys"), (n,), dev, n, lo,
            spans[1], spans[2], spans[3], div, keys, rows)
    unsorted = rt.zeros((1,), torch.int32)
    _launch(rt, rt.kernel(_PROGRAM, "kmap_check_order"), (n,), keys, n, unsorted)
    if not int(unsorted.torch()[0]):  # already in key order: a stable sort is the identity
        return lo, hi, spans, keys, rows, dev, True
    key_bits = bits_needed(int(np.prod(spans, dtype=object)) - 1)
    skeys, perm = radix_sort_pairs(rt, keys, n, key_bits, rows)
    return lo, hi, spans, skeys, perm, dev, False


def _sorted_index_opencl(rt, coords: torch.Tensor) -> _SortedIndex:
    lo, hi, spans, skeys, perm, dev, identity = _sort_coords(rt, coords, 1, pad=_KEY_PAD)
    n = coords.shape[0]
    err = rt.zeros((1,), torch.int32)
    _launch(rt, rt.kernel(_PROGRAM, "kmap_check_unique"), (n,), skeys, n,
            err)
    # read with the map's offsets (no extra synchronisation here); checked before any use
    return _SortedIndex(lo, hi, spans, skeys, perm, dev, err, identity)


def _strided_out_coords_opencl(rt, coords: torch.Tensor, stride: int,
                               dev_coords: DeviceArray) -> torch.Tensor:
    """unique(floor(coords / stride)) sorted by (b, i, j, k), on the device."""
    lo, _, spans, skeys, _, _, _ = _sort_coords(rt, coords, stride, dev_coords)
    n = coords.shape[0]
    heads = rt.scratch((n,), torch.int32)
    rank = rt.scratch((n,), torch.int32)
    _launch(rt, rt.kernel(_PROGRAM, "kmap_heads"), (n,), skeys, n, heads)
    m = exclusive_scan(rt, heads, n, out=rank)
    out = rt.empty((m, 4), torch.int32)
    _launch(rt, rt.kernel(_PROGRAM, "kmap_write_unique"), (n,), skeys, heads, rank,
              n, lo, spans[1], spans[2], spans[3], out)
    return out.torch()


def build_kernel_map_opencl(coords: torch.Tensor, kernel_size: int = 3, stride: int = 1,
                            transposed: bool = False, out_coords: Optional[torch.Tensor] = None,
                            index: Optional[_SortedIndex] = None) -> KernelMap:
    """The kernel map built on the OpenCL device (radix sort + binary search + scan)."""
    coords = _check_coords("coords", coords)
    rt = get_runtime()
    n_in = coords.shape[0]
    kvol = kernel_size ** 3
    if out_coords is not None:
        out_coords = _check_coords("out_coords", out_coords)
    elif transposed and stride > 1:
        raise ValueError("out_coords is required for a transposed convolution with stride > 1")
    if n_in == 0:
        out_coords = coords.new_zeros(0, 4) if out_coords is None else out_coords
        empty = torch.zeros(0, dtype=torch.int32)
        return KernelMap(kernel_size, stride, transposed, 0, out_coords.shape[0], out_coords,
                         empty, empty.clone(), [0] * (kvol + 1))
    index = index or _sorted_index_opencl(rt, coords)
    # Queries visited in (b, i, j, k) order allow the merge joins: the submanifold queries are
    # the searched set itself, strided outputs come out sorted.
    sorted_queries = False
    if out_coords is None:
        if stride > 1:
            out_coords = _strided_out_coords_opencl(rt, coords, stride, index.coords)
            dev_q = rt.upload(out_coords)
        else:
            out_coords = coords
            dev_q = index.coords
        sorted_queries = not transposed and kernel_size <= _MAX_SORTED_KS
    else:
        dev_q = rt.upload(out_coords)
    nq = out_coords.shape[0]
    total_entries = kvol * nq
    if total_entries >= 2 ** 32:
        raise ValueError(f"kernel map of {kvol} offsets x {nq} outputs exceeds 2^32 entries")
    box = (index.lo, index.hi, index.spans[1], index.spans[2],
           index.spans[3], kernel_size, stride)
    if nq == 0:
        index.check_unique()
        empty = torch.zeros(0, dtype=torch.int32)
        return KernelMap(kernel_size, stride, transposed, n_in, 0, out_coords, empty,
                         empty.clone(), [0] * (kvol + 1))
    offsets = rt.empty((kvol + 1,), torch.int32)
    part_slots, nparts = None, 0
    if sorted_queries:
        chunk = _QUERY_CHUNK
        nparts = -(-nq // chunk)
        counts = rt.scratch((kvol * nparts,), torch.int32)
        slots = rt.scratch((kvol * nparts,), torch.int32)
        cells = int(np.prod(index.spans, dtype=object))
        dense = cells <= min(_DENSE_CELLS_PER_SITE * n_in, _DENSE_MAX_CELLS)
        # one word past the box: the submanifold kernels read a site's word and the next
        occ = rt.zeros((-(-cells // 32) + 1 if dense else 1, 2), torch.int32)
        if dense:
            _launch(rt, rt.kernel(_PROGRAM, "kmap_bits_sorted"), (n_in,), index.keys, n_in, occ)
        lookup = (occ, int(dense))
    if sorted_queries and stride == 1:
        # submanifold: the sorted keys joined with themselves shifted by each offset's key
        # shift, per (offset, chunk of queries) counts -> scan -> pairs written in place
        keys = (index.keys, index.perm, n_in, int(index.perm_identity))
        spans = (index.spans[2], index.spans[3])
        join = (*keys, *lookup, chunk, kernel_size, *spans)
        _launch(rt, rt.kernel(_PROGRAM, "kmap_shift_count"), (nparts, kernel_size ** 2),
                *join, counts)
        npairs = exclusive_scan(rt, counts, kvol * nparts, out=slots)
        pair_in = rt.empty((npairs,), torch.int32)
        pair_out = rt.empty((npairs,), torch.int32)
        _launch(rt, rt.kernel(_PROGRAM, "kmap_offsets"), (kvol + 1,), slots, counts,
                nparts, kvol, offsets)
        if kernel_size == 3 and dense:
            # the offsets up to the centre, then the rest as their mirror images (delta ->
            # -delta: the same pairs exchanged): 5 of the 9 (dx, dy) columns searched
            sink = rt.scratch((nparts * 5, 2), torch.int32)
            _launch(rt, rt.kernel(_PROGRAM, "kmap_shift_emit3"), (nparts, 5), *keys, occ,
                    chunk, *spans, counts, slots, sink, pair_in, pair_out)
            items, per_item, local = launch_chunks(rt, (npairs - n_in) // 2)
            rt.launch(rt.kernel(_PROGRAM, "kmap_mirror_pairs"), (items,), (local,), offsets,
                      kvol, per_item, pair_in, pair_out)
        else:
            _launch(rt, rt.kernel(_PROGRAM, "kmap_shift_emit"), (nparts, kvol), *join, counts,
                    slots, pair_in, pair_out)
        part_slots = slots
    elif sorted_queries:
        # strided: a merge join of the sorted coarse queries' input sites with the sorted keys,
        # per (offset, chunk of queries) counts -> scan -> pairs written in place
        nbr = rt.scratch((total_entries,), torch.int32)
        _launch(rt, rt.kernel(_PROGRAM, "kmap_query_sorted"), (nparts, kernel_size ** 2),
                dev_q, nq, chunk, index.keys, index.perm, n_in, *lookup, *box, nbr, counts)
        npairs = exclusive_scan(rt, counts, kvol * nparts, out=slots)
        pair_in = rt.empty((npairs,), torch.int32)
        pair_out = rt.empty((npairs,), torch.int32)
        _launch(rt, rt.kernel(_PROGRAM, "kmap_emit_sorted"), (nparts, kernel_size ** 2),
                nbr, nq, chunk, kernel_size, slots, pair_in, pair_out)
        _launch(rt, rt.kernel(_PROGRAM, "kmap_offsets"), (kvol + 1,), slots, counts,
                nparts, kvol, offsets)
        part_slots = slots
    else:
        # binary search per query, 0/1 flags -> scan -> compaction (pairs by output row)
        nbr = rt.scratch((total_entries,), torch.int32)
        flags = rt.scratch((total_entries,), torch.int32)
        _launch(rt, rt.kernel(_PROGRAM, "kmap_query"), (nq, kernel_size * kernel_size),
                dev_q, nq, index.keys, index.perm, n_in, *box,
                bool(transposed), nbr, flags)
        scan = rt.scratch((total_entries,), torch.int32)
        npairs = exclusive_scan(rt, flags, total_entries, out=scan)
        pair_in = rt.empty((npairs,), torch.int32)
        pair_out = rt.empty((npairs,), torch.int32)
        _launch(rt, rt.kernel(_PROGRAM, "kmap_compact"), (total_entries,), nbr, scan,
                total_entries, pair_in, pair_out, nq)
        _launch(rt, rt.kernel(_PROGRAM, "kmap_offsets"), (kvol + 1,), scan, flags,
                nq, kvol, offsets)
    offs = offsets.torch().tolist()
    index.check_unique()
    return KernelMap(kernel_size, stride, transposed, n_in, nq, out_coords, pair_in.torch(),
                     pair_out.torch(), offs, pair_in, pair_out, offsets, part_slots, nparts,
                     submanifold=out_coords is coords and stride == 1 and not transposed)


class KernelMapCache:
    """Maps keyed by the identity and version of the coords tensors, so that every layer at one
    resolution reuses them. A tensor modified in place (new version) or freed (its id reused)
    never matches an old entry; least recently used entries beyond ``size`` are dropped."""

    def __init__(self, size: int = 64):
        self.size = size
        self._maps: "collections.OrderedDict[tuple, tuple]" = collections.OrderedDict()
        self._indexes: "collections.OrderedDict[tuple, tuple]" = collections.OrderedDict()
        self.hits = 0
        self.misses = 0

    @staticmethod
    def _token(t: Optional[torch.Tensor]):
        if t is None:
            return None
        return (id(t), t.data_ptr(), t._version, tuple(t.shape))

    def _get(self, table, key, refs):
        entry = table.get(key)
        if entry is None:
            return None
        value, weak = entry
        if any(w() is not r for w, r in zip(weak, refs)):
            del table[key]
            return None
        table.move_to_end(key)
        return value

    def _put(self, table, key, refs, value):
        table[key] = (value, tuple(weakref.ref(r) for r in refs))
        while len(table) > self.size:
            table.popitem(last=False)

    def get_map(self, backend, coords, kernel_size, stride, transposed, out_coords):
        refs = [t for t in (coords, out_coords) if t is not None]
        key = (backend, self._token(coords), kernel_size, stride, transposed,
               self._token(out_coords))
        found = self._get(self._maps, key, refs)
        if found is None and transposed and out_coords is not None:
            # the adjoint of the strided map from out_coords onto coords
            fwd_key = (backend, self._token(out_coords), kernel_size, stride, False, None)
            fwd = self._get(self._maps, fwd_key, [out_coords])
            if fwd is not None and fwd.out_coords is coords:
                found = fwd.swapped()
                found.out_coords = out_coords
        if found is not None:
            self.hits += 1
            return found
        self.misses += 1
        if backend == "opencl":
            index = None
            if coords.shape[0]:
                ikey = self._token(coords)
                index = self._get(self._indexes, ikey, [coords])
                if index is None:
                    index = _sorted_index_opencl(get_runtime(), _check_coords("coords", coords))
                    self._put(self._indexes, ikey, [coords], index)
            kmap = build_kernel_map_opencl(coords, kernel_size, stride, transposed, out_coords,
                                           index)
        else:
            kmap = build_kernel_map_reference(coords, kernel_size, stride, transposed, out_coords)
        self._put(self._maps, key, refs, kmap)
        return kmap

    def clear(self) -> None:
        self._maps.clear()
        self._indexes.clear()


kernel_map_cache = KernelMapCache(size=32)


def build_kernel_map(coords: torch.Tensor, kernel_size: int = 3, stride: int = 1,
                     transposed: bool = False, out_coords: Optional[torch.Tensor] = None,
                     backend: Optional[str] = None, use_cache: bool = True) -> KernelMap:
    """The kernel map of a convolution (from the cache when the same coords were seen)."""
    _check_geometry(kernel_size, stride)
    which = resolve_backend(backend, tensors=[t for t in (coords, out_coords)
                                              if isinstance(t, torch.Tensor)])
    coords = _check_coords("coords", coords)
    if out_coords is not None:
        out_coords = _check_coords("out_coords", out_coords)
    if use_cache:
        return kernel_map_cache.get_map(which, coords, kernel_size, stride, bool(transposed),
                                        out_coords)
    if which == "opencl":
        return build_kernel_map_opencl(coords, kernel_size, stride, transposed, out_coords)
    return build_kernel_map_reference(coords, kernel_size, stride, transposed, out_coords)


def _check_geometry(kernel_size, stride) -> None:
    if not isinstance(kernel_size, int) or kernel_size < 1:
        raise ValueError(f"kernel_size must be a positive int, got {kernel_size!r}")
    if not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride must be a positive int, got {stride!r}")


# --------------------------------------------------------------------------------------------
# torch reference


def sparse_conv3d_reference(feats: torch.Tensor, kmap: KernelMap, weight: torch.Tensor,
                            bias: Optional[torch.Tensor] = None) -> torch.Tensor:
    """index_select + mm + index_add_ per offset (differentiable through torch)."""
    out = feats.new_zeros(kmap.n_out, weight.shape[2])
    if bias is not None:
        out = out + bias
    for k, (a, b) in enumerate(zip(kmap.offsets[:-1], kmap.offsets[1:])):
        if b == a:
            continue
        src = kmap.pair_in[a:b].long()
        dst = kmap.pair_out[a:b].long()
        out = out.index_add(0, dst, feats.index_select(0, src) @ weight[k])
    return out


# --------------------------------------------------------------------------------------------
# OpenCL


@dataclasses.dataclass(frozen=True)
class GemmConfig:
    """Launch shape of the GEMM kernels (see cl/sparse_conv.cl)."""

    ct: int        # output channels per tile
    vw: int        # vector width (divides ct and cout)
    rows: int      # pairs per register block
    blocks: int    # register blocks per work-item (when the input channels fit one tile)
    tk: int        # input channels per local-memory tile
    local: int     # work-items per group
    ri: int        # input channels per work-item in the weight gradient
    pch: int       # pairs per local-memory chunk in the weight gradient
    fused: bool    # gather inside the GEMM tile (else gather into a buffer first)


# Chosen by measurement (volsplat_cl/bench/sparse_conv.py, 50k surface sites, PoCL on 2 EPYC cores):
# gathering inside the tile beats a gathered copy + the same GEMM by 2x (64->64 subm: 83 vs
# 165 ms, 164->64: 106 vs 237 ms, stride 2: 6 vs 16 ms).
FUSED_GATHER = True
# Pairs per split of the CPU weight gradient (sconv_weight_grad_chunked): enough work-items
# for the cores to share evenly, few partial sums to reduce.
WGRAD_SPLIT_PAIRS = 8192
# Bytes of input and gradient rows one chunk of that kernel gathers: within any CPU's L1.
WGRAD_CHUNK_BYTES = 32768
# Parts of a query-ordered map per work-item of sconv_weight_grad_parts, and at most this many
# work-items (each holds kvol x Cin x Cout partial sums, which the reduction then reads): enough
# items for the cores to share evenly, few sums to reduce (64->64 at 50k sites, 2 Xeon cores,
# weight and bias gradient: 16 items 20.1 ms, 32 items 21.4 ms, 8 items 20.2 ms, the 25th
# percentile of 40 calls); fixed numbers, so the sums' order does not depend on the thread count.
WGRAD_PARTS_PER_ITEM = 16
WGRAD_MAX_ITEMS = 16
# Rows per partial sum of the bias gradient (the partial sums are added in order).
BIAS_GRAD_ROWS = 1024


def gemm_config(rt, cin: int, cout: int, dtype: torch.dtype, fused: Optional[bool] = None
                ) -> GemmConfig:
    """Tile shapes from the device's limits: CPU drivers get wide vectors and many pairs per
    work-item, GPUs narrow vectors and many work-items; local tiles fit half the local memory."""
    elem = 8 if dtype == torch.float64 else 4
    if rt.limits.is_cpu:
        # R pairs (RI input channels in the weight gradient) x CT channels of accumulators
        # stay in registers: with 512-bit vectors (32 registers) 4 x 64; with 256-bit ones (16
        # registers: AVX2, as on AMD Zen 3) 2 x 32, half as many (4 x 64 spilled there: 64->64
        # forward 81 -> 45 ms, fwd+bwd 248 -> 160 ms, 50k sites, pip PoCL 3.0 on 2 EPYC
        # cores); vectors no wider than the device's compiler takes (see runtime)
        vw_max = rt.vector_width(dtype)
        wide = vw_max * elem >= 64
        ct_max, rows, ri = (64, 4, 4) if wide else (4 * vw_max, 2, 2)
        blocks, local = 16, 8
    else:
        ct_max, vw_max, rows, blocks, local, ri = 32, 4, 4, 1, 64, 4
    # as few tiles as the widest allows (each tile gathers the input rows again), and of
    # those the narrowest that covers cout (96 channels: two tiles of 48, not 64 and a
    # half-empty 64)
    step = min(vw_max, ct_max)
    widths = [t for t in range(step, ct_max + 1, step) if t < cout] + [min(ct_max, cout)]
    ct = min(widths, key=lambda t: (-(-cout // t), -(-cout // t) * t))
    vw = 1
    while vw * 2 <= vw_max and ct % (vw * 2) == 0 and cout % (vw * 2) == 0:
        vw *= 2
    budget = rt.limits.local_mem_size // 2
    tk = cin if cin * ct * elem <= budget else max(1, budget // (ct * elem))
    local = max(1, min(local, rt.limits.max_work_group_size))
    if tk < cin:
        blocks = 1
    if rt.limits.is_cpu:
        pch = max(1, WGRAD_CHUNK_BYTES // ((cin + cout) * elem))
    else:
        pch = max(1, min(64, budget // (ct * elem)))
    return GemmConfig(ct, vw, rows, blocks, tk, local, ri, pch,
                      FUSED_GATHER if fused is None else fused)


def _defines(rt, dtype, cin, cout, cfg: GemmConfig, gathered: bool = False) -> Dict[str, object]:
    d = rt.defines(dtype, CIN=cin, COUT=cout, CT=cfg.ct, VW=cfg.vw, R=cfg.rows,
             TK=cfg.tk, RI=cfg.ri, PCH=cfg.pch)
    if gathered:
        d["GATHERED"] = 1
    return d


def _padded_channels(rt, channels: int, dtype: torch.dtype) -> int:
    """Output channels rounded up so that whole native vectors cover them (164 -> 176 rather
    than 4-wide vectors for all of them); small counts go to the next power of two."""
    cap = rt.vector_width(dtype) if rt.limits.is_cpu else 4
    if channels == 0 or channels % cap == 0:
        return channels
    if channels >= cap:
        return -(-channels // cap) * cap
    return 1 << (channels - 1).bit_length()


def _centre_offset(kmap: KernelMap) -> Optional[int]:
    """An offset whose pairs cover every output row once (a submanifold map's centre; an output
    has at most one pair per offset, so a count of n_out is that), else None."""
    return next((k for k, c in enumerate(kmap.pairs_per_offset()) if c == kmap.n_out), None)


def conv_opencl(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor],
                kmap: KernelMap, fused: Optional[bool] = None,
                cfg: Optional[GemmConfig] = None, parts: Optional[bool] = None) -> torch.Tensor:
    """out[n_out, Cout] = bias + sum_k scatter(gather(x, pair_in_k) . W_k, pair_out_k).

    parts: all offsets in one launch over the map's parts (default on CPU drivers when the map
    has them), else one launch per non-empty offset."""
    rt = get_runtime()
    cout = weight.shape[2]
    padded = _padded_channels(rt, cout, x.dtype) if cfg is None else cout
    if padded != cout:
        weight = torch.nn.functional.pad(weight, (0, padded - cout))
        bias = None if bias is None else torch.nn.functional.pad(bias, (0, padded - cout))
        return conv_opencl(x, weight, bias, kmap, fused, parts=parts)[:, :cout].contiguous()
    dtype = x.dtype
    cin, cout = weight.shape[1], weight.shape[2]
    n_out = kmap.n_out
    out = rt.empty((n_out, cout), dtype)
    if n_out == 0 or cout == 0:
        return out.torch()
    cfg = cfg or gemm_config(rt, cin, cout, dtype, fused)
    d_in, d_out, _ = kmap.device_arrays(rt)
    dx = rt.upload(x)
    dw = rt.upload(weight)
    has_bias = bias is not None
    dbias = rt.upload(bias) if bias is not None else None
    counts = kmap.pairs_per_offset()
    if parts is None:
        parts = rt.limits.is_cpu and cfg.fused
    parts = parts and kmap.part_slots is not None and cfg.tk >= cin
    # An offset that covers every output row exactly once (the centre of a submanifold map) is
    # processed first and stores (with the bias) instead of accumulating: no fill pass needed.
    # Where every output row has one pair in all (outputs_once), every offset stores.
    first = _centre_offset(kmap)
    store_all = kmap.outputs_once and not parts
    if (first is None and not store_all) or cin == 0:
        fill = rt.kernel(_PROGRAM, "sconv_fill_bias", _defines(rt, dtype, cin, cout, cfg))
        _launch(rt, fill, (n_out * cout,), out, n_out, dbias, has_bias)
    if cin == 0:
        return out.torch()
    if parts:
        # one launch for all offsets (CPU drivers: saves a launch and a wake-up per offset)
        kern = rt.kernel(_PROGRAM, "sconv_gemm_parts", _defines(rt, dtype, cin, cout, cfg))
        local = rt.local_size(kern, cfg.local, cfg.local)
        rt.launch(kern, (kmap.nparts, -(-cout // cfg.ct)), (local, 1), dx, dw,
                  d_in, d_out, kmap.part_slots, kmap.nparts,
                  len(counts), kmap.num_pairs,
                  -1 if first is None else first, out, dbias, has_bias)
        return out.torch()
    order = ([first] if first is not None else []) + [k for k in range(len(counts))
                                                      if k != first and counts[k]]
    gemm = rt.kernel(_PROGRAM, "sconv_gemm", _defines(rt, dtype, cin, cout, cfg, not cfg.fused))
    local = rt.local_size(gemm, cfg.local, cfg.local)
    tiles = -(-cout // cfg.ct)
    blocks = cfg.blocks if cfg.tk >= cin else 1  # the kernel's multi-tile path takes one block
    if not cfg.fused:
        gather = rt.kernel(_PROGRAM, "sconv_gather_rows", _defines(rt, dtype, cin, cout, cfg))
        xg = rt.scratch((max(counts), cin), dtype)
    for k in order:
        p0, np_k = kmap.offsets[k], counts[k]
        src = dx
        if not cfg.fused:
            _launch(rt, gather, (cin, np_k), dx, d_in, p0, np_k, xg)
            src = xg
        rt.launch(gemm, (-(-np_k // (cfg.rows * blocks)), tiles), (local, 1), src, dw,
                  k * cin * cout, d_in, d_out, p0, np_k, blocks,
                  out, k != first and not store_all, dbias, has_bias)
    return out.torch()


def _weight_grad_opencl(x: torch.Tensor, grad_out: torch.Tensor, kmap: KernelMap,
                        cfg: Optional[GemmConfig] = None, with_bias: bool = False
                        ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    """(grad_w [kvol, Cin, Cout], grad_b [Cout] or None). With ``with_bias``, CPU drivers give
    the bias gradient from the same pass over the gradient rows where the map has a centre
    offset (:func:`_centre_offset`); None otherwise (:func:`_bias_grad_opencl` then)."""
    rt = get_runtime()
    dtype = x.dtype
    cin, cout = x.shape[1], grad_out.shape[1]
    padded = _padded_channels(rt, cout, dtype) if cfg is None else cout
    if padded != cout:
        grad_out = torch.nn.functional.pad(grad_out, (0, padded - cout))
        grad_w, grad_b = _weight_grad_opencl(x, grad_out, kmap, with_bias=with_bias)
        return (grad_w[:, :, :cout].contiguous(),
                None if grad_b is None else grad_b[:cout].contiguous())
    kvol = kmap.kernel_volume
    grad_w = rt.empty((kvol, cin, cout), dtype)
    if kmap.num_pairs == 0 or cin == 0 or cout == 0:
        return grad_w.torch().zero_(), None
    cfg = cfg or gemm_config(rt, cin, cout, dtype)
    defines = _defines(rt, dtype, cin, cout, cfg)
    d_in, d_out, d_offs = kmap.device_arrays(rt)
    if rt.limits.is_cpu and kmap.part_slots is not None:
        nitems = min(WGRAD_MAX_ITEMS, -(-kmap.nparts // WGRAD_PARTS_PER_ITEM))
        per_item = -(-kmap.nparts // nitems)
        nitems = -(-kmap.nparts // per_item)
        part = grad_w if nitems == 1 else rt.scratch((kvol * nitems, cin, cout), dtype)
        first = _centre_offset(kmap) if with_bias else None
        grad_b = None if first is None else rt.empty((cout,), dtype)
        bias_part = (grad_b if nitems == 1 or grad_b is None
                     else rt.scratch((nitems, cout), dtype))
        rt.launch(rt.kernel(_PROGRAM, "sconv_weight_grad_parts", defines), (nitems,), (1,),
                  rt.upload(x), rt.upload(grad_out), d_in, d_out, kmap.part_slots, kmap.nparts,
                  kvol, kmap.num_pairs, per_item, nitems, part,
                  -1 if first is None else first, part if bias_part is None else bias_part,
                  first is not None)
        if nitems > 1:
            _launch(rt, rt.kernel(_PROGRAM, "sconv_reduce_splits", defines),
                    (kvol * cin * cout,), part, kvol, nitems, grad_w)
            if grad_b is not None:
                reduce_bias = rt.kernel(_PROGRAM, "sconv_reduce_splits",
                                        _bias_defines(rt, cout, dtype))
                _launch(rt, reduce_bias, (cout,), bias_part, 1, nitems, grad_b)
        return grad_w.torch(), None if grad_b is None else grad_b.torch()
    per_offset = max(1, max(kmap.pairs_per_offset()))
    # The partial sums of the splits of each offset are reduced in a fixed order, so the result
    # does not depend on the split.
    if rt.limits.is_cpu:
        kern = rt.kernel(_PROGRAM, "sconv_weight_grad_chunked", defines)
        nsplit = -(-per_offset // WGRAD_SPLIT_PAIRS)
        shape, local = (kvol * nsplit,), (1,)
    else:
        # enough work-items for the device
        kern = rt.kernel(_PROGRAM, "sconv_weight_grad", defines)
        ci_tiles, ct_tiles = -(-cin // cfg.ri), -(-cout // cfg.ct)
        want = 64 * rt.limits.compute_units * 4
        nsplit = int(max(1, min(-(-want // (kvol * ci_tiles * ct_tiles)),
                                per_offset // 256 or 1)))
        shape = (ci_tiles, ct_tiles, kvol * nsplit)
        local = (min(rt.local_size(kern, 256, 256), 1 << (ci_tiles - 1).bit_length()), 1, 1)
    part = grad_w if nsplit == 1 else rt.scratch((kvol * nsplit, cin, cout), dtype)
    rt.launch(kern, shape, local, rt.upload(x), rt.upload(grad_out), d_in, d_out, d_offs, kvol,
              nsplit, part)
    if nsplit > 1:
        _launch(rt, rt.kernel(_PROGRAM, "sconv_reduce_splits", defines), (kvol * cin * cout,),
                  part, kvol, nsplit, grad_w)
    return grad_w.torch(), None


def _bias_defines(rt, cout: int, dtype: torch.dtype) -> Dict[str, object]:
    """The program of the bias-gradient kernels: one input channel (their reduction adds rows
    of COUT)."""
    return _defines(rt, dtype, 1, cout, gemm_config(rt, 1, cout, dtype))


def _bias_grad_opencl(grad_out: torch.Tensor) -> torch.Tensor:
    rt = get_runtime()
    m, cout = grad_out.shape
    out = rt.empty((cout,), grad_out.dtype)
    if m == 0 or cout == 0:
        return out.torch().zero_()
    cfg = gemm_config(rt, 1, cout, grad_out.dtype)
    defines = _bias_defines(rt, cout, grad_out.dtype)
    chunks = -(-m // BIAS_GRAD_ROWS)
    part = out if chunks == 1 else rt.scratch((chunks, cout), grad_out.dtype)
    _launch(rt, rt.kernel(_PROGRAM, "sconv_bias_grad", defines), (-(-cout // cfg.vw), chunks),
            rt.upload(grad_out), m, BIAS_GRAD_ROWS, chunks, part)
    if chunks > 1:
        _launch(rt, rt.kernel(_PROGRAM, "sconv_reduce_splits", defines), (cout,), part, 1,
                chunks, out)
    return out.torch()


class _SparseConv3dOpenCL(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats, weight, bias, kmap):
        ctx.kmap = kmap
        ctx.has_bias = bias is not None
        ctx.save_for_backward(feats, weight)
        return conv_opencl(feats.contiguous(), weight.contiguous(),
                            None if bias is None else bias.contiguous(), kmap)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        kmap = ctx.kmap
        grad_out = grad_out.contiguous()
        grad_feats = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            if kmap.symmetric:
                # the adjoint of a submanifold map is the map itself with delta -> -delta
                grad_feats = conv_opencl(grad_out, weight.flip(0).transpose(1, 2).contiguous(),
                                          None, kmap)
            else:
                grad_feats = conv_opencl(grad_out, weight.transpose(1, 2).contiguous(), None,
                                          kmap.swapped())
        want_bias = ctx.has_bias and ctx.needs_input_grad[2]
        if ctx.needs_input_grad[1]:
            grad_weight, grad_bias = _weight_grad_opencl(feats.contiguous(), grad_out, kmap,
                                                         with_bias=want_bias)
        if want_bias and grad_bias is None:
            grad_bias = _bias_grad_opencl(grad_out)
        return grad_feats, grad_weight, grad_bias, None


def sparse_conv3d(feats: torch.Tensor, coords: torch.Tensor, weight: torch.Tensor,
                  bias: Optional[torch.Tensor] = None, kernel_size: int = 3, stride: int = 1,
                  transposed: bool = False, out_coords: Optional[torch.Tensor] = None,
                  backend: Optional[str] = None, kernel_map: Optional[KernelMap] = None
                  ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Sparse 3D convolution; returns (out_feats [N, Cout], out_coords [N, 4] int32).

    feats [M, Cin] float32/float64, coords [M, 4] int32 (b, i, j, k) unique, weight
    [kernel_size^3, Cin, Cout] (same dtype), bias [Cout]. See the module docstring for the
    offsets and the three modes. The kernel map comes from ``kernel_map`` or the cache.
    """
    _check_geometry(kernel_size, stride)
    sizes = {}
    check_tensor("feats", feats, ("M", "Cin"), FLOAT_DTYPES, sizes)
    check_tensor("coords", coords, ("M", 4), (torch.int32,), sizes)
    kvol = kernel_size ** 3
    check_tensor("weight", weight, (kvol, "Cin", "Cout"), (feats.dtype,), sizes)
    if bias is not None:
        check_tensor("bias", bias, ("Cout",), (feats.dtype,), sizes)
    if out_coords is not None:
        check_tensor("out_coords", out_coords, (None, 4), (torch.int32,))
    tensors = [t for t in (feats, coords, weight, bias, out_coords) if t is not None]
    which = resolve_backend(backend, dtype=feats.dtype, tensors=tensors)
    if kernel_size == 1 and stride == 1 and not transposed and out_coords is None \
            and kernel_map is None:
        # a 1x1x1 submanifold map pairs every row with itself: a dense linear layer, with no
        # map to build and nothing to gather (the U-Net's head: 18 -> 3 ms at 374k x 32 -> 36)
        out = feats @ weight[0] if bias is None else torch.addmm(bias, feats, weight[0])
        return out, coords
    if kernel_map is None:
        kernel_map = build_kernel_map(coords, kernel_size, stride, transposed, out_coords,
                                      backend=which)
    elif (kernel_map.kernel_size, kernel_map.stride, kernel_map.transposed, kernel_map.n_in) != \
            (kernel_size, stride, bool(transposed), coords.shape[0]):
        raise ValueError("kernel_map was built for another kernel_size/stride/transposed/coords")
    if which == "torch":
        out = sparse_conv3d_reference(feats, kernel_map, weight, bias)
    else:
        out = _SparseConv3dOpenCL.apply(feats, weight, bias, kernel_map)
    return out, kernel_map.out_coords
