"""Entry point: the cost_volume benchmark lives in the package (volsplat_cl/bench/cost_volume.py).
Run: python bench/bench_cost_volume.py [--quick]   (or: python -m volsplat_cl.bench.cost_volume)"""
from volsplat_cl.bench.cost_volume import main

if __name__ == "__main__":
    main()
