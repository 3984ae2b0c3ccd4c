"""Plain-pyopencl reproducer of how Oclgrind's uninitialised-value checker (21.10) follows global
buffers; it is why volsplat_cl.runtime gives every buffer its own never-reused slot on Oclgrind
and zero-fills by a host write there (Runtime._allocate, Runtime.zeros).

    OCL_ICD_FILENAMES=/usr/lib/oclgrind/liboclgrind-rt-icd.so OCLGRIND_UNINITIALIZED=1 \\
        python tests/oclgrind_shadow_repro.py SCENARIO

Each scenario reads back, through a kernel that copies buffer `a` to `c`, memory that it has
fully written first, except the two controls. What the checker does (its shadow memory is keyed
by buffer slot): a store from the host side (clEnqueueWriteBuffer, clEnqueueCopyBuffer, and each
pattern element of clEnqueueFillBuffer) replaces the slot's whole shadow by a clean one exactly as
long as that store, and only if the store starts at offset 0; a kernel's stores past that length
are dropped, so the rest of the buffer reads as uninitialised for good. Releasing a buffer leaves
its shadow behind for the next buffer given the same slot. EXPECTED lists what 21.10 reports:
"reports" where all memory was initialised is a false positive, "clean" on the second control is
a false negative.
"""
import sys

import numpy as np
import pyopencl as cl
import pyopencl.tools as cl_tools

SOURCE = """
__kernel void set_iota(__global uint *a, const uint n) {
    const uint i = get_global_id(0);
    if (i < n) a[i] = i;
}
__kernel void copy(__global const uint *a, __global uint *c, const uint n) {
    const uint i = get_global_id(0);
    if (i < n) c[i] = a[i];
}
"""
N = 256  # uint elements per buffer: 1024 bytes


class Device:
    def __init__(self):
        platforms = [p for p in cl.get_platforms() if "oclgrind" in p.name.lower()]
        if not platforms:
            raise SystemExit("no Oclgrind platform: set OCL_ICD_FILENAMES to its ICD library")
        self.ctx = cl.Context([platforms[0].get_devices()[0]])
        self.queue = cl.CommandQueue(self.ctx)
        self.prog = cl.Program(self.ctx, SOURCE).build()

    def buffer(self, nbytes):
        return cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, nbytes)

    def set_iota(self, a):
        self.prog.set_iota(self.queue, (N,), None, a, np.uint32(N))
        self.queue.finish()

    def read_through_kernel(self, a):
        c = self.buffer(4 * N)
        self.prog.copy(self.queue, (N,), None, a, c, np.uint32(N))
        out = np.empty(N, np.uint32)
        cl.enqueue_copy(self.queue, out, c, is_blocking=True)
        return out


IOTA = np.arange(N, dtype=np.uint32)


def fill_1byte_pattern(d):
    a = d.buffer(4 * N)
    cl.enqueue_fill_buffer(d.queue, a, np.zeros(1, np.uint8), 0, 4 * N)
    assert (d.read_through_kernel(a) == 0).all()


def fill_4byte_pattern(d):
    a = d.buffer(4 * N)
    cl.enqueue_fill_buffer(d.queue, a, np.zeros(1, np.uint32), 0, 4 * N)
    assert (d.read_through_kernel(a) == 0).all()


def fill_then_kernel_writes_all(d):
    a = d.buffer(4 * N)
    cl.enqueue_fill_buffer(d.queue, a, np.zeros(1, np.uint8), 0, 4 * N)
    d.set_iota(a)
    assert (d.read_through_kernel(a) == IOTA).all()


def host_writes_half_then_kernel_writes_all(d):
    a = d.buffer(4 * N)
    cl.enqueue_copy(d.queue, a, np.ones(N // 2, np.uint32), is_blocking=True)
    d.set_iota(a)
    assert (d.read_through_kernel(a) == IOTA).all()


def device_copies_half_then_kernel_writes_all(d):
    src = d.buffer(4 * N)
    d.set_iota(src)
    a = d.buffer(4 * N)
    cl.enqueue_copy(d.queue, a, src, byte_count=2 * N)
    d.set_iota(a)
    assert (d.read_through_kernel(a) == IOTA).all()


def pooled_buffer_reused_after_short_upload(d):
    """The pattern of a memory pool: a buffer takes an upload shorter than itself, goes back to
    the pool and comes out again as scratch that a kernel writes completely."""
    pool = cl_tools.MemoryPool(cl_tools.ImmediateAllocator(d.queue))
    a = pool.allocate(4 * N)
    cl.enqueue_copy(d.queue, a, np.ones(N - 32, np.uint32), is_blocking=True)
    del a
    b = pool.allocate(4 * N)
    d.set_iota(b)
    assert (d.read_through_kernel(b) == IOTA).all()


def new_buffer_in_released_slot(d):
    a = d.buffer(64)
    cl.enqueue_copy(d.queue, a, np.ones(16, np.uint32), is_blocking=True)
    a.release()
    b = d.buffer(4 * N)
    d.set_iota(b)
    assert (d.read_through_kernel(b) == IOTA).all()


def host_writes_all_then_kernel_writes_all(d):
    a = d.buffer(4 * N)
    cl.enqueue_copy(d.queue, a, np.zeros(N, np.uint32), is_blocking=True)
    d.set_iota(a)
    assert (d.read_through_kernel(a) == IOTA).all()


def kernel_writes_all(d):
    a = d.buffer(4 * N)
    d.set_iota(a)
    assert (d.read_through_kernel(a) == IOTA).all()


def control_never_written(d):
    d.read_through_kernel(d.buffer(4 * N))


def control_never_written_in_released_slot(d):
    a = d.buffer(4 * N)
    d.set_iota(a)
    a.release()
    d.read_through_kernel(d.buffer(4 * N))


# What Oclgrind 21.10 prints for each scenario: "reports" (uninitialised-value reports) or "clean".
EXPECTED = {
    "fill_1byte_pattern": "reports",                         # false positive
    "fill_4byte_pattern": "reports",                         # false positive
    "fill_then_kernel_writes_all": "reports",                # false positive
    "host_writes_half_then_kernel_writes_all": "reports",    # false positive (second half)
    "device_copies_half_then_kernel_writes_all": "reports",  # false positive (second half)
    "pooled_buffer_reused_after_short_upload": "reports",    # false positive (last 32 elements)
    "new_buffer_in_released_slot": "reports",                # false positive (stale shadow)
    "host_writes_all_then_kernel_writes_all": "clean",       # what the runtime relies on
    "kernel_writes_all": "clean",                            # what the runtime relies on
    "control_never_written": "reports",                      # true positive
    "control_never_written_in_released_slot": "clean",       # false negative (stale shadow)
}


def main(argv):
    if len(argv) != 1 or argv[0] not in EXPECTED:
        raise SystemExit(f"usage: oclgrind_shadow_repro.py {{{','.join(EXPECTED)}}}")
    globals()[argv[0]](Device())
    print(f"{argv[0]}: ran", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
