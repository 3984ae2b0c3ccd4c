"""Where a checkpoint's depth error is: per room of an evaluation split, the context views'
depth AbsRel and median(predicted / true) (the scale bias: > 1 too far) beside the span of the
context cameras (the largest distance between two of their centres), then the rooms split at
``--span`` metres. Narrow spans leave the cost volume little parallax to match. Each figure is
given for the depth stage's maps and for the Gaussians' own expected depth rendered into the
context views ("rendered").

    python tools/depth_by_room.py --data DATA --contexts 6 --out runs/depth_rooms \\
        --checkpoint volsplat_cl/assets/checkpoints/volsplat-cpu-small-128-sh38.pt

Writes OUT/depth_by_room.json and OUT/depth_by_room.md (default --data: the packaged test split).
"""
import argparse
import os
import pathlib
import statistics
import sys
from typing import Dict, List

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from volsplat_cl.data import packaged_test_split  # noqa: E402
from volsplat_cl.inference import (  # noqa: E402
    context_depth_metrics, evaluation_dataset, load_model, reconstruct)
from volsplat_cl.io import write_json, write_text  # noqa: E402
from volsplat_cl.model.geometry import camera_span  # noqa: E402
from volsplat_cl.runtime import BACKENDS  # noqa: E402


SOURCES = (("depth", "depth maps"), ("rendered", "rendered"))


def summarize(rows: List[Dict[str, object]], span: float, source: str) -> Dict[str, object]:
    """Rooms below / at or above ``span`` metres of camera span: count, mean and median AbsRel,
    the median of the rooms' median ratios; and over all rooms the mean AbsRel and the share of
    rooms whose median depth is too far; all of ``source`` ("depth" or "rendered")."""
    def group(rs):
        if not rs:
            return {"rooms": 0}
        return {"rooms": len(rs),
                "mean_abs_rel": statistics.mean(r[source]["abs_rel"] for r in rs),
                "median_abs_rel": statistics.median(r[source]["abs_rel"] for r in rs),
                "median_ratio": statistics.median(r[source]["median_ratio"] for r in rs)}
    too_far = sum(r[source]["median_ratio"] > 1 for r in rows)
    return {"span": span,
            "narrow": group([r for r in rows if r["camera_span"] < span]),
            "wide": group([r for r in rows if r["camera_span"] >= span]),
            "all": group(rows),
            "share_too_far": too_far / len(rows) if rows else 0.0}


def markdown(rows: List[Dict[str, object]], summaries: Dict[str, Dict[str, object]]) -> str:
    lines = ["| room | camera span (m) | AbsRel | median pred / true | rendered AbsRel | "
             "rendered median pred / true |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['scene']} | {r['camera_span']:.2f} | {r['depth']['abs_rel']:.3f} | "
              f"{r['depth']['median_ratio']:.2f} | {r['rendered']['abs_rel']:.3f} | "
              f"{r['rendered']['median_ratio']:.2f} |" for r in rows]
    lines += ["", "| depth | rooms | count | mean AbsRel | median AbsRel | "
              "median of median ratios |", "|---|---|---|---|---|---|"]
    for source, label in SOURCES:
        summary = summaries[source]
        for key, name in (("narrow", f"span < {summary['span']} m"),
                          ("wide", f"span >= {summary['span']} m"), ("all", "all")):
            g = summary[key]
            if g["rooms"]:
                lines.append(f"| {label} | {name} | {g['rooms']} | {g['mean_abs_rel']:.3f} | "
                             f"{g['median_abs_rel']:.3f} | {g['median_ratio']:.2f} |")
    lines.append("")
    lines += [f"rooms whose median depth is too far ({label}): "
              f"{summaries[source]['share_too_far']:.0%}" for source, label in SOURCES]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    p.add_argument("--data", default=None, help="default: the packaged test split")
    p.add_argument("--contexts", type=int, default=6, help="context views (its evaluation index)")
    p.add_argument("--span", type=float, default=0.6, help="camera span that splits the rooms (m)")
    p.add_argument("--scenes", type=int, default=0, help="only the first N rooms (0: all)")
    p.add_argument("--model-overrides", default="",
                   help="model config fields to change where the weights keep their shapes")
    p.add_argument("--backend", default=None, choices=BACKENDS)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    if not args.span > 0:
        p.error(f"--span: expected a positive distance in metres, got {args.span}")
    if args.scenes < 0:
        p.error(f"--scenes: expected 0 (all) or a positive count, got {args.scenes}")
    data = args.data or str(packaged_test_split())
    index = os.path.join(data, f"evaluation_index_ctx{args.contexts}.json")
    if not os.path.isfile(index):
        p.error(f"--contexts: expected a count with {index}, which does not exist")
    loaded = load_model(args.checkpoint, args.model_overrides)
    ds = evaluation_dataset(loaded, data, index)
    rows = []
    for i in range(min(len(ds), args.scenes) if args.scenes > 0 else len(ds)):
        ex = ds[i]
        ctx = ex["context"]
        g, aux = reconstruct(loaded.model, ctx["images"], ctx["Ks"], ctx["viewmats"],
                             float(ctx["near"][0]), float(ctx["far"][0]), backend=args.backend,
                             return_aux=True)
        m = context_depth_metrics(g, aux, ctx, args.backend)
        if m is None:
            p.error(f"--data: expected true depth maps in {data}, found none")
        rows.append({"scene": ex["scene"], "camera_span": float(camera_span(ctx["viewmats"].double())),
                     **{source: {k: m[source][k] for k in ("abs_rel", "median_ratio")}
                        for source, _ in SOURCES}})
    summaries = {source: summarize(rows, args.span, source) for source, _ in SOURCES}
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "depth_by_room.json"),
               {"checkpoint": args.checkpoint, "data": data, "context_views": args.contexts,
                "rooms": rows, "summary": summaries})
    text = markdown(rows, summaries)
    write_text(os.path.join(args.out, "depth_by_room.md"), text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
