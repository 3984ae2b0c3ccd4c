"""Entry point: the sparse_conv benchmark lives in the package (volsplat_cl/bench/sparse_conv.py).
Run: python bench/bench_sparse_conv.py [--quick]   (or: python -m volsplat_cl.bench.sparse_conv)"""
from volsplat_cl.bench.sparse_conv import main

if __name__ == "__main__":
    main()
