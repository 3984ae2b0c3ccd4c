"""Slim a training checkpoint for inference (weights + configs, no optimizer state) and record
how it was made in a JSON beside it:

    python tools/export_checkpoint.py runs/seed18/checkpoint.pt model.pt --command "volsplat-cl train ..."
"""
import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from volsplat_cl.train import export_checkpoint  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("src", help="checkpoint.pt of `volsplat-cl train`")
    p.add_argument("dst", help="output .pt (a .json with the same stem is written beside it)")
    p.add_argument("--command", default=None, help="the commands that made the run, verbatim")
    p.add_argument("--model-overrides", default="",
                   help="model config fields to change for inference, keeping the weights' "
                        "shapes, e.g. 'depth.ncc_stride=0'")
    args = p.parse_args(argv)
    try:
        record = export_checkpoint(args.src, args.dst, command=args.command,
                                   model_overrides=args.model_overrides)
    except ValueError as e:  # a bad checkpoint or override: one line, exit status 2
        print(f"export_checkpoint: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: record[k] for k in ("checkpoint", "step", "parameters")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
