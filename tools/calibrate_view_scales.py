"""Fit a checkpoint's Gaussian scale multipliers, opacity powers and colour residual weights per
context-view count (``head.view_scales``, ``head.view_opacities``,
``head.view_colour_residuals``) to its own training loss on training examples.

A head trained on a mix of view counts (2 to 6 in the shipped recipe) sizes its Gaussians and
sets their opacities for the mix: with 2 views, whose points cover a surface sparsely, larger and
more opaque Gaussians close the gaps; with 6, the trained ones fit. For each count V this encodes
``--examples`` training examples with V context views (drawn as the training run drew them: its
gaps, seed ``--seed``, no flips or augmentation) and renders their targets with multipliers of
``--factors``, powers of ``--powers`` (opacity o -> 1 - (1 - o)^p) and weights of
``--residuals`` (the DC colour as the input colour's plus w x the learned residual), each
triple's loss the run's MSE + lpips_weight x LPIPS. From the grid points nearest (1, 1, 1) it
descends along the residual weights, then the multipliers, then the powers, each at the others'
current values (a step to the lower-loss grid neighbour until neither is lower), for at most
``--rounds`` rounds or until a round moves nothing. The residual weight goes first: trained
with photometric augmentation of the context views alone, the residual learned to undo colour
jitter that clean inputs do not have, and that error is the largest. One round (the default);
more rounds slide along a valley where a smaller
multiplier and a larger power give nearly the same training loss (the 128² pair: within 0.5 %
over 0.2 of multiplier), which 24 examples do not pin down, and held up worse on the
validation split. Nothing of an evaluation split is read. ``--powers 1`` or ``--residuals 1``
leaves that one as trained.

    python tools/calibrate_view_scales.py CKPT --data data/train128 --out runs/calib_sh38
    python tools/export_checkpoint.py CKPT CKPT \
        --model-overrides head.view_scales=1.3:1.15:...,head.view_opacities=1.5:1.25:...,\
head.view_colour_residuals=0.25:0:...

Writes OUT/calibration.json (the loss of every triple tried, per count) and prints the override.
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
from volsplat_cl.model.heads import adjust_gaussians  # noqa: E402
from volsplat_cl.train import StepExamples, TrainConfig, _collate, compute_loss  # noqa: E402


def value_grid(text: str, flag: str, zero: bool = False):
    """"lo:hi:step" -> [lo, lo + step, ..., hi]; a single number -> [it]. lo > 0, or >= 0 with
    ``zero``."""
    parts = text.split(":")
    if len(parts) == 1:
        parts = [parts[0], parts[0], "1"]
    try:
        lo, hi, step = (float(x) for x in parts)
    except ValueError:
        raise ValueError(f"{flag} must be lo:hi:step or one number, got {text!r}") from None
    if not ((0 <= lo if zero else 0 < lo) and lo <= hi and step > 0):
        bound = "0 <= lo" if zero else "0 < lo"
        raise ValueError(f"{flag} must be lo:hi:step with {bound} <= hi, step > 0, got {text!r}")
    n = int(round((hi - lo) / step))
    return [round(lo + i * step, 6) for i in range(n + 1)]


def _encode(model, example):
    """The example's batch, its Gaussians and the head's own fields (before any adjustment)."""
    batch = _collate([example])
    ctx = batch["context"]
    with torch.no_grad():
        g, aux = model(ctx["images"], ctx["Ks"], ctx["viewmats"], ctx["near"][:, 0],
                       ctx["far"][:, 0], return_aux=True)
    return batch, g, aux["head_fields"]


# the head's own outputs: no view adjustment (each is applied per trial instead)
_IDENTITY = "head.view_scales=,head.view_opacities=,head.view_colour_residuals="


def _nearest(grid, value: float) -> float:
    return min(grid, key=lambda x: abs(x - value))


def _descend(grid, start: float, loss) -> float:
    """From ``start``, step to the grid neighbour of lower loss until neither is lower: a few
    evaluations instead of the grid, and the grid's minimum where the loss has one valley along
    it (every curve of the shipped pair's exhaustive fits had)."""
    i = grid.index(start)
    while True:
        lower = [j for j in (i - 1, i + 1) if 0 <= j < len(grid) and loss(grid[j]) < loss(grid[i])]
        if not lower:
            return grid[i]
        i = min(lower, key=lambda j: loss(grid[j]))


def calibrate(ckpt: str, data: str, views, examples: int, factors, powers, residuals, seed: int,
              rounds: int):
    loaded = load_model(ckpt, _IDENTITY)
    model = loaded.model.eval()
    train_cfg = restore(TrainConfig, read_checkpoint(ckpt)["train_config"], "train_config")
    table = {}
    for v in views:
        cfg = dataclasses.replace(train_cfg, data=data, context_views=v, context_views_max=0,
                                  depth_weight=0.0, seed=seed, near_far_jitter=1.0)
        ds = StepExamples(cfg, stage="val")
        encoded = [_encode(model, ds[e]) for e in range(examples)]
        losses = {}

        def loss_of(f, p, r):
            if (f, p, r) not in losses:
                total = 0.0
                for batch, g, fields in encoded:
                    tgt = batch["target"]
                    h, w = tgt["images"].shape[-2:]
                    with torch.no_grad():
                        adjusted = dataclasses.replace(g, **adjust_gaussians(fields, f, p, r))
                        pred, _ = model.render(adjusted, tgt["viewmats"], tgt["Ks"], h, w)
                        loss, _ = compute_loss(cfg, pred, batch, {})
                    total += float(loss)
                losses[(f, p, r)] = total / examples
            return losses[(f, p, r)]

        f, p, r = _nearest(factors, 1.0), _nearest(powers, 1.0), _nearest(residuals, 1.0)
        for _ in range(rounds):
            new_r = _descend(residuals, r, lambda x: loss_of(f, p, x))
            new_f = _descend(factors, f, lambda x: loss_of(x, p, new_r))
            new_p = _descend(powers, p, lambda x: loss_of(new_f, x, new_r))
            if (new_f, new_p, new_r) == (f, p, r):
                break
            f, p, r = new_f, new_p, new_r
        best = (f, p, r)
        table[v] = {"best": best, "loss": losses}
        print(f"V={v}: best x{best[0]:g}, power {best[1]:g}, residual {best[2]:g} "
              f"(loss {losses[best]:.5f}; as trained: "
              f"{losses.get((1.0, 1.0, 1.0), float('nan')):.5f})", flush=True)
    return table


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--data", required=True, help="the training data (never an evaluation split)")
    p.add_argument("--out", required=True)
    p.add_argument("--views", type=int, nargs="+", default=[2, 3, 4, 5, 6])
    p.add_argument("--examples", type=int, default=16, help="training examples per view count")
    p.add_argument("--factors", default="0.5:2:0.05",
                   help="scale multipliers, lo:hi:step (default %(default)s)")
    p.add_argument("--powers", default="0.5:2.5:0.25",
                   help="opacity powers, lo:hi:step or 1 for none (default %(default)s)")
    p.add_argument("--residuals", default="0:1.5:0.125",
                   help="colour residual weights, lo:hi:step from 0 or 1 for none "
                        "(default %(default)s)")
    p.add_argument("--rounds", type=int, default=1,
                   help="rounds of the search over the three grids (default %(default)s)")
    p.add_argument("--seed", type=int, default=1000, help="the examples' draw (default %(default)s)")
    args = p.parse_args(argv)
    try:
        factors = value_grid(args.factors, "--factors")
        powers = value_grid(args.powers, "--powers")
        residuals = value_grid(args.residuals, "--residuals", zero=True)
        views = sorted(set(args.views))
        if views[0] < 2 or views != list(range(2, views[-1] + 1)):
            raise ValueError(f"--views must be 2, 3, ... without gaps, got {args.views}")
        if args.examples < 1:
            raise ValueError(f"--examples must be positive, got {args.examples}")
        if args.rounds < 1:
            raise ValueError(f"--rounds must be positive, got {args.rounds}")
        retain_freed_host_memory()
        table = calibrate(args.checkpoint, args.data, views, args.examples, factors, powers,
                          residuals, args.seed, args.rounds)
    except (ValueError, CheckpointError, FileNotFoundError) as e:  # one line, exit status 2
        print(f"calibrate_view_scales: error: {e}", file=sys.stderr)
        return 2
    scales = [table[v]["best"][0] for v in views]
    opacities = [table[v]["best"][1] for v in views]
    colour = [table[v]["best"][2] for v in views]
    override = ("head.view_scales=" + ":".join(f"{f:g}" for f in scales)
                + ",head.view_opacities=" + ":".join(f"{p:g}" for p in opacities)
                + ",head.view_colour_residuals=" + ":".join(f"{r:g}" for r in colour))
    write_json(str(pathlib.Path(args.out) / "calibration.json"),
               {"checkpoint": args.checkpoint, "data": args.data, "examples": args.examples,
                "seed": args.seed, "factors": factors, "powers": powers,
                "residuals": residuals, "rounds": args.rounds, "views": views,
                "view_scales": scales, "view_opacities": opacities,
                "view_colour_residuals": colour, "override": override,
                "loss": {str(v): {f"{f:g}:{p:g}:{r:g}": loss
                                  for (f, p, r), loss in table[v]["loss"].items()}
                         for v in views}})
    print(override)
    return 0


if __name__ == "__main__":
    sys.exit(main())
