"""The README's evaluation table: several checkpoints on the packaged test split (or --data) with
2 and 6 context views; PSNR, SSIM, LPIPS (VGG), the context views' depth AbsRel (where the data
has depth), Gaussians per scene, encode and render time.

    python tools/eval_table.py --out runs/eval_table \\
        seed18=runs/seed18/checkpoint.pt sh38=runs/sh38/checkpoint.pt \\
        pixel_aligned=runs/pixel_aligned/checkpoint.pt

Writes OUT/table.md and OUT/table.json (and each run's metrics under OUT/<label>_ctx<N>/).
"""
import argparse
import os
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from volsplat_cl.data import packaged_test_split  # noqa: E402
from volsplat_cl.host_memory import retain_freed_host_memory  # noqa: E402
from volsplat_cl.inference import evaluate, load_model, save_eval  # noqa: E402
from volsplat_cl.io import write_json, write_text  # noqa: E402
from volsplat_cl.runtime import BACKENDS  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoints", nargs="+", metavar="LABEL=PATH")
    p.add_argument("--data", default=None, help="default: the packaged test split")
    p.add_argument("--contexts", type=int, nargs="+", default=[2, 6])
    p.add_argument("--out", required=True)
    p.add_argument("--backend", default=None, choices=BACKENDS)
    p.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="image size (default: each checkpoint's training size)")
    p.add_argument("--near", type=float, default=None,
                   help="nearest depth of the cost volume (default: each checkpoint's)")
    p.add_argument("--far", type=float, default=None,
                   help="farthest depth of the cost volume (default: each checkpoint's)")
    p.add_argument("--model-overrides", default="",
                   help="model config fields to change for every checkpoint where the weights "
                   "keep their shapes, e.g. 'depth.ncc_stride=1'")
    args = p.parse_args(argv)
    retain_freed_host_memory()  # as the commands do (volsplat_cl/host_memory.py)
    data = args.data or str(packaged_test_split())
    rows = []
    for item in args.checkpoints:
        label, _, path = item.partition("=")
        if not path:
            p.error(f"expected LABEL=PATH, got {item!r}")
        loaded = load_model(path, args.model_overrides)
        for ctx in args.contexts:
            index = os.path.join(data, f"evaluation_index_ctx{ctx}.json")
            result = evaluate(loaded, data, index, image_size=args.size, near=args.near,
                              far=args.far, backend=args.backend, progress=False)
            save_eval(result, os.path.join(args.out, f"{label}_ctx{ctx}"))
            m = result["mean"]
            rows.append({"model": label, "head": loaded.model.config.head.kind,
                         "context_views": ctx, "scenes": len(result["scenes"]),
                         "step": loaded.step, **m})
            print(f"{label} ctx{ctx}: PSNR {m['psnr']:.2f} SSIM {m['ssim']:.4f} "
                  f"LPIPS {m['lpips']:.4f} Gaussians {m['gaussians']:.0f}", flush=True)
    head = ("| model | context views | PSNR ↑ | SSIM ↑ | LPIPS ↓ | depth AbsRel ↓ | "
            "Gaussians / scene | encode s | render ms / view |\n"
            "|---|---|---|---|---|---|---|---|---|\n")

    def depth(r):
        return "–" if r.get("depth_abs_rel") is None else f"{r['depth_abs_rel']:.3f}"
    body = "".join(
        f"| {r['model']} | {r['context_views']} | {r['psnr']:.2f} | {r['ssim']:.4f} | "
        f"{r['lpips']:.4f} | {depth(r)} | {r['gaussians']:.0f} | {r['encode_s']:.3f} | "
        f"{1e3 * r['render_s_per_view']:.1f} |\n" for r in rows)
    write_text(os.path.join(args.out, "table.md"), head + body)
    write_json(os.path.join(args.out, "table.json"), rows)
    print(head + body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
