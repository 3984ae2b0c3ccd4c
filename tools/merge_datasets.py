"""Merge RealEstate10K-format dataset directories (chunks + index.json) into one.

    python tools/merge_datasets.py --out data/train data/seed7 data/seed8 data/seed9

Chunks are copied and renumbered (000000.torch, ...); scene keys must be unique across the
inputs. Evaluation indices and manifests of the inputs are not carried over (a merged training
set has none); the merged directory gets a manifest listing its sources.
"""
import argparse
import json
import pathlib
import shutil
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from volsplat_cl.data import read_index  # noqa: E402
from volsplat_cl.io import atomic_output, write_json  # noqa: E402


def merge(out: pathlib.Path, sources) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    if any(out.glob("*.torch")) or (out / "index.json").exists():
        raise ValueError(f"--out {out} already holds a dataset")
    index, n, manifests = {}, 0, []
    for src in map(pathlib.Path, sources):
        sub = read_index(src)
        renamed = {}
        for chunk in sorted({p.name for p in sub.values()}):
            renamed[chunk] = f"{n:06d}.torch"
            with atomic_output(str(out / renamed[chunk]), ".torch") as tmp:
                shutil.copyfile(src / chunk, tmp)
            n += 1
        for key, path in sub.items():
            if key in index:
                raise ValueError(f"scene {key!r} appears in more than one source ({src})")
            index[key] = renamed[path.name]
        man = src / "manifest.json"
        manifests.append({"source": str(src), "scenes": len(sub),
                          "manifest": json.loads(man.read_text()) if man.exists() else None})
    write_json(str(out / "index.json"), dict(sorted(index.items())))
    write_json(str(out / "manifest.json"), {"merged_from": manifests, "scenes": len(index)})
    return {"scenes": len(index), "chunks": n}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("sources", nargs="+")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    print(merge(pathlib.Path(args.out), args.sources))
    return 0


if __name__ == "__main__":
    sys.exit(main())
