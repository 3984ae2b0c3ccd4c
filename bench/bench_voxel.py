"""Entry point: the voxel benchmark lives in the package (volsplat_cl/bench/voxel.py).
Run: python bench/bench_voxel.py [--quick]   (or: python -m volsplat_cl.bench.voxel)"""
from volsplat_cl.bench.voxel import main

if __name__ == "__main__":
    main()
