"""Plain-pyopencl reproducer of a compiler crash in Intel's CPU OpenCL runtime (PyPI
intel-opencl-rt 2026.2.0 and 2025.3.3, driver 2026.22.10.0): building this kernel with -DNVEC=1
kills the process with "Illegal instruction" in LLVM's SimplifyCFG pass. -DNVEC=2 builds.

    OCL_ICD_FILENAMES=<venv>/lib/libintelocl.so python tests/intel_ocl_nvec1_repro.py 1

The kernel is cl/cost_volume.cl's cost_volume_unpack reduced to VEC=4. Its `cb >= NVEC` test is
redundant there (dimension 1 is launched as exactly NVEC), so cl/cost_volume.cl leaves it out;
that is the workaround.
"""
import sys

import pyopencl as cl

SOURCE = r"""
__kernel void unpack(__global const float *rows, const uint images, const uint c_out,
                     const uint hw, __global float *out) {
    const uint pb = get_global_id(0), cb = get_global_id(1), img = get_global_id(2);
    if (pb * 4 >= hw || cb >= NVEC || img >= images) return;
    const uint c0 = cb * 4, p0 = pb * 4;
    float tile[4][4];
    for (uint pi = 0; pi < 4; ++pi) {
        float line[4];
        if (p0 + pi < hw) {
            vstore4(*(__global const float4 *)(rows + ((size_t)img * hw + p0 + pi) * 4 * NVEC + c0),
                    0, line);
        } else {
            for (uint ci = 0; ci < 4; ++ci) line[ci] = 0.0f;
        }
        for (uint ci = 0; ci < 4; ++ci) tile[ci][pi] = line[ci];
    }
    for (uint ci = 0; ci < 4 && c0 + ci < c_out; ++ci) {
        __global float *dst = out + ((size_t)img * c_out + c0 + ci) * hw + p0;
        for (uint pi = 0; pi < 4 && p0 + pi < hw; ++pi) dst[pi] = tile[ci][pi];
    }
}
"""


def main() -> None:
    nvec = sys.argv[1] if len(sys.argv) > 1 else "1"
    platforms = [p for p in cl.get_platforms() if "intel" in p.name.lower()]
    if not platforms:
        sys.exit("no Intel OpenCL platform (set OCL_ICD_FILENAMES=<venv>/lib/libintelocl.so)")
    device = platforms[0].get_devices()[0]
    print(f"{platforms[0].name} {device.driver_version}: building with -DNVEC={nvec}", flush=True)
    cl.Program(cl.Context([device]), SOURCE).build(options=[f"-DNVEC={nvec}"])
    print("built")


if __name__ == "__main__":
    main()
