"""Command-line conventions shared by every ``volsplat-cl`` command: bad input ends in one line
on stderr and exit status 2, never a traceback."""
from __future__ import annotations

import argparse
import reprlib

# Errors that bad input raises (a missing or unreadable file, a value out of range); the CLI
# reports them in one line. Anything else is a bug and keeps its traceback.
USER_ERRORS = (OSError, ValueError)


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser with a one-line error (no usage block): ``PROG: error: MESSAGE``."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def image_size(text: str):
    """An ``--size`` value: N or HxW in pixels -> (h, w)."""
    from .io import MAX_IMAGE_SIDE
    parts = text.lower().replace("x", " ").split()
    try:
        size = tuple(int(v) for v in parts)
    except ValueError:
        size = ()
    if len(size) == 1:
        size = (size[0], size[0])
    if len(size) != 2 or min(size) < 1 or max(size) > MAX_IMAGE_SIDE:
        raise argparse.ArgumentTypeError(f"expected N or HxW (pixels, sides 1 to "
                                         f"{MAX_IMAGE_SIDE}), got {text!r}")
    return size


def short_repr(value) -> str:
    """``value`` as shown inside a one-line error: bounded in depth and length, no newlines
    (a file's content may be any plain structure, a tensor included)."""
    return " ".join(_SHORT.repr(value).split())


_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxstring, _SHORT.maxother = 3, 40, 40


def model_overrides_option(p: argparse.ArgumentParser) -> None:
    """``--model-overrides`` of the commands that load a checkpoint (volsplat_cl.config's
    apply_overrides)."""
    p.add_argument("--model-overrides", default="",
                   help="model config fields to change where the weights keep their shapes, "
                   "e.g. 'depth.ncc_stride=1' (as `train --model-overrides`)")
