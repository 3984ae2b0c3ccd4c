"""Entry point: the rasterize benchmark lives in the package (volsplat_cl/bench/rasterize.py).
Run: python bench/bench_rasterize.py [--quick]   (or: python -m volsplat_cl.bench.rasterize)"""
from volsplat_cl.bench.rasterize import main

if __name__ == "__main__":
    main()
