"""Turn on the VGG16 matching prior (``depth.vgg_prior``) in a trained checkpoint, as the start
of a further training stage: the same numbers until training moves the new weights.

    python tools/add_vgg_prior.py runs/s6/checkpoint.pt runs/s6_vgg_init.pt
    volsplat-cl train --init-from runs/s6_vgg_init.pt --model-overrides depth.vgg_prior=true ...
"""
import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from volsplat_cl.checkpoint import CheckpointError, read_checkpoint  # noqa: E402
from volsplat_cl.io import atomic_output  # noqa: E402
from volsplat_cl.model.depth import add_vgg_prior  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("src", help="a checkpoint of `volsplat-cl train` or a shipped one")
    p.add_argument("dst", help="output .pt, for `volsplat-cl train --init-from`")
    args = p.parse_args(argv)
    try:
        state = read_checkpoint(args.src)
        if not isinstance(state.get("model"), dict) or not isinstance(state.get("model_config"), dict):
            raise ValueError(f"{args.src}: not a volsplat-cl checkpoint (no model weights and config)")
        depth = state["model_config"].get("depth", {})
        if depth.get("vgg_prior"):
            raise ValueError(f"{args.src}: depth.vgg_prior is on already")
        config = dict(state["model_config"], depth=dict(depth, vgg_prior=True))
        out = {"model": add_vgg_prior(state["model"]), "model_config": config,
               "train_config": state.get("train_config"), "step": state.get("step", 0)}
    except (ValueError, CheckpointError) as e:  # one line, exit status 2
        print(f"add_vgg_prior: error: {e}", file=sys.stderr)
        return 2
    with atomic_output(args.dst, ".pt") as tmp:
        torch.save(out, tmp)
    print(f"{args.dst}: depth.vgg_prior=true, {sum(v.numel() for v in out['model'].values())} "
          "parameters")
    return 0


if __name__ == "__main__":
    sys.exit(main())
