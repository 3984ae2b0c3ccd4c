"""Turn on, in a trained checkpoint, a model option that adds weights, as the start of a further
training stage: the new weights start at zero, so the model gives the same numbers until
training moves them.

    python tools/grow_checkpoint.py runs/s6/checkpoint.pt runs/s6_vgg_init.pt --add depth.vgg_prior
    volsplat-cl train --init-from runs/s6_vgg_init.pt ...

Options: depth.vgg_prior (the VGG16 matching prior), head.density_inputs (the heads read the
number of context views and, voxel heads, each voxel's point count).
"""
import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from volsplat_cl.checkpoint import CheckpointError, read_checkpoint  # noqa: E402
from volsplat_cl.io import atomic_output  # noqa: E402
from volsplat_cl.model.depth import add_vgg_prior  # noqa: E402
from volsplat_cl.model.heads import add_density_inputs  # noqa: E402

# option -> its weights' transformation (given the stored model config)
GROWTHS = {
    "depth.vgg_prior": lambda w, cfg: add_vgg_prior(w),
    "head.density_inputs": lambda w, cfg: add_density_inputs(w, cfg["head"]["kind"]),
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("src", help="a checkpoint of `volsplat-cl train` or a shipped one")
    p.add_argument("dst", help="output .pt, for `volsplat-cl train --init-from`")
    p.add_argument("--add", action="append", required=True, choices=sorted(GROWTHS),
                   help="the option to turn on (repeatable)")
    args = p.parse_args(argv)
    try:
        state = read_checkpoint(args.src)
        if not isinstance(state.get("model"), dict) or not isinstance(state.get("model_config"), dict):
            raise ValueError(f"{args.src}: not a volsplat-cl checkpoint (no model weights and config)")
        weights, config = state["model"], dict(state["model_config"])
        for option in args.add:
            section, field = option.split(".")
            part = dict(config.get(section, {}))
            if part.get(field):
                raise ValueError(f"{args.src}: {option} is on already")
            weights = GROWTHS[option](weights, config)
            config[section] = dict(part, **{field: True})
        out = {"model": weights, "model_config": config,
               "train_config": state.get("train_config"), "step": state.get("step", 0)}
    except (ValueError, KeyError, CheckpointError) as e:  # one line, exit status 2
        print(f"grow_checkpoint: error: {e}", file=sys.stderr)
        return 2
    with atomic_output(args.dst, ".pt") as tmp:
        torch.save(out, tmp)
    print(f"{args.dst}: {', '.join(o + '=true' for o in args.add)}, "
          f"{sum(v.numel() for v in out['model'].values())} parameters")
    return 0


if __name__ == "__main__":
    sys.exit(main())
