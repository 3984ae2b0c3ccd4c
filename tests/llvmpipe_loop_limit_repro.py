"""Plain-pyopencl reproducer of silent early loop exits on Mesa's llvmpipe (rusticl 22.3.6 from
Debian 12's mesa-opencl-icd, "llvmpipe (LLVM 15.0.6, 256 bits)"): a work-item stops every loop
once its loops have taken 65535 back-edges in total, counting all its loops together (llvmpipe's
loop limiter, meant for graphics shaders). The kernel returns normally with short counts.

    RUSTICL_ENABLE=llvmpipe python tests/llvmpipe_loop_limit_repro.py

prints, on an OpenCL implementation that is correct, "40000 40000" and "300 90000"; rusticl
22.3.6 on llvmpipe prints "40000 25534" and "218 65101". Every volsplat-cl kernel family has loops
whose trip count grows with the input (points per voxel, Gaussians per pixel, pairs per site), so
the runtime checks for this with the same kernel (volsplat_cl.selftest.loop_probe) and never
uses a device that shows it.
"""
import sys

import numpy as np
import pyopencl as cl

SOURCE = r"""
__kernel void count_loops(const uint a, const uint b, __global uint *out) {
    uint first = 0, second = 0;
    for (uint i = 0; i < a; ++i) first += 1;
    for (uint i = 0; i < b; ++i) second += 1;
    out[0] = first;
    out[1] = second;
}
__kernel void count_nested(const uint a, const uint b, __global uint *out) {
    uint outer = 0, inner = 0;
    for (uint i = 0; i < a; ++i) {
        outer += 1;
        for (uint j = 0; j < b; ++j) inner += 1;
    }
    out[0] = outer;
    out[1] = inner;
}
"""


def main() -> None:
    wanted = sys.argv[1].lower() if len(sys.argv) > 1 else "rusticl"
    platforms = [p for p in cl.get_platforms() if wanted in p.name.lower() and p.get_devices()]
    if not platforms:
        sys.exit(f"no OpenCL platform named {wanted!r} with devices (RUSTICL_ENABLE=llvmpipe?)")
    device = platforms[0].get_devices()[0]
    print(f"{platforms[0].name}: {device.name}, driver {device.driver_version}")
    ctx = cl.Context([device])
    queue = cl.CommandQueue(ctx)
    prog = cl.Program(ctx, SOURCE).build()
    out = cl.Buffer(ctx, cl.mem_flags.WRITE_ONLY, 8)
    counts = np.empty(2, np.uint32)
    for kernel, a, b in ((prog.count_loops, 40000, 40000), (prog.count_nested, 300, 300)):
        kernel(queue, (1,), (1,), np.uint32(a), np.uint32(b), out)
        cl.enqueue_copy(queue, counts, out)
        print(*counts)


if __name__ == "__main__":
    main()
