"""Fit a checkpoint's Gaussian scale multipliers per context-view count (``head.view_scales``)
to its own training loss on training examples.

A head trained on a mix of view counts (2 to 6 in the shipped recipe) sizes its Gaussians for
the mix: with 2 views, whose points cover a surface sparsely, larger Gaussians close the gaps;
with 6, the trained sizes fit. For each count V this encodes ``--examples`` training examples
with V context views (drawn as the training run drew them: its gaps, seed ``--seed``, no flips
or augmentation), renders their targets with every multiplier of ``--factors``, and takes the
one with the least loss (the run's MSE + lpips_weight x LPIPS). Nothing of an evaluation split
is read.

    python tools/calibrate_view_scales.py CKPT --data data/train128 --out runs/calib_sh38
    python tools/export_checkpoint.py CKPT CKPT --model-overrides head.view_scales=1.3:1.15:...

Writes OUT/calibration.json (the loss of every multiplier and count) and prints the override.
"""
import argparse
import dataclasses
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from volsplat_cl.checkpoint import CheckpointError, read_checkpoint  # noqa: E402
from volsplat_cl.config import restore  # noqa: E402
from volsplat_cl.host_memory import retain_freed_host_memory  # noqa: E402
from volsplat_cl.inference import load_model  # noqa: E402
from volsplat_cl.io import write_json  # noqa: E402
from volsplat_cl.model.heads import scale_gaussians  # noqa: E402
from volsplat_cl.train import StepExamples, TrainConfig, _collate, compute_loss  # noqa: E402


def factor_grid(text: str):
    """"lo:hi:step" -> [lo, lo + step, ..., hi]."""
    lo, hi, step = (float(x) for x in text.split(":"))
    if not (0 < lo <= hi and step > 0):
        raise ValueError(f"--factors must be lo:hi:step with 0 < lo <= hi, step > 0, got {text!r}")
    n = int(round((hi - lo) / step))
    return [round(lo + i * step, 6) for i in range(n + 1)]


def calibrate(ckpt: str, data: str, views, examples: int, factors, seed: int):
    loaded = load_model(ckpt, "head.view_scales=")  # the head's own sizes
    model = loaded.model.eval()
    train_cfg = restore(TrainConfig, read_checkpoint(ckpt)["train_config"], "train_config")
    table = {}
    for v in views:
        cfg = dataclasses.replace(train_cfg, data=data, context_views=v, context_views_max=0,
                                  depth_weight=0.0, seed=seed, near_far_jitter=1.0)
        ds = StepExamples(cfg, stage="val")
        losses = {f: 0.0 for f in factors}
        for e in range(examples):
            batch = _collate([ds[e]])
            ctx, tgt = batch["context"], batch["target"]
            with torch.no_grad():
                g = model(ctx["images"], ctx["Ks"], ctx["viewmats"], ctx["near"][:, 0],
                          ctx["far"][:, 0])
                h, w = tgt["images"].shape[-2:]
                fields = {k: getattr(g, k) for k in ("means", "opacities", "sh", "scales",
                                                     "quats", "covars") if getattr(g, k) is not None}
                for f in factors:
                    scaled = dataclasses.replace(g, **scale_gaussians(fields, f))
                    pred, _ = model.render(scaled, tgt["viewmats"], tgt["Ks"], h, w)
                    loss, _ = compute_loss(cfg, pred, batch, {})
                    losses[f] += float(loss) / examples
        best = min(losses, key=losses.get)
        table[v] = {"best": best, "loss": losses}
        print(f"V={v}: best x{best} (loss {losses[best]:.5f}; x1: {losses.get(1.0, float('nan')):.5f})",
              flush=True)
    return table


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--data", required=True, help="the training data (never an evaluation split)")
    p.add_argument("--out", required=True)
    p.add_argument("--views", type=int, nargs="+", default=[2, 3, 4, 5, 6])
    p.add_argument("--examples", type=int, default=16, help="training examples per view count")
    p.add_argument("--factors", default="0.5:2:0.05", help="lo:hi:step (default %(default)s)")
    p.add_argument("--seed", type=int, default=1000, help="the examples' draw (default %(default)s)")
    args = p.parse_args(argv)
    try:
        factors = factor_grid(args.factors)
        views = sorted(set(args.views))
        if views[0] < 2 or views != list(range(2, views[-1] + 1)):
            raise ValueError(f"--views must be 2, 3, ... without gaps, got {args.views}")
        if args.examples < 1:
            raise ValueError(f"--examples must be positive, got {args.examples}")
        retain_freed_host_memory()
        table = calibrate(args.checkpoint, args.data, views, args.examples, factors, args.seed)
    except (ValueError, CheckpointError, FileNotFoundError) as e:  # one line, exit status 2
        print(f"calibrate_view_scales: error: {e}", file=sys.stderr)
        return 2
    scales = [table[v]["best"] for v in views]
    override = "head.view_scales=" + ":".join(f"{f:g}" for f in scales)
    write_json(str(pathlib.Path(args.out) / "calibration.json"),
               {"checkpoint": args.checkpoint, "data": args.data, "examples": args.examples,
                "seed": args.seed, "factors": factors, "views": views,
                "view_scales": scales, "override": override,
                "loss": {str(v): {f"{f:g}": table[v]["loss"][f] for f in factors} for v in views}})
    print(override)
    return 0


if __name__ == "__main__":
    sys.exit(main())
