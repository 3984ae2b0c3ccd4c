"""Every command ends bad input in one line on stderr and exit status 2, never a traceback;
every option of `train` and `make-data` has --help text."""
import argparse
import subprocess
import sys

import pytest

from volsplat_cl.cli import main
from volsplat_cl.data import packaged_test_split
from volsplat_cl.data.synthetic import make_data_parser
from volsplat_cl.train import build_parser as train_parser


def _exit_and_stderr(argv, capsys):
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    return rc, capsys.readouterr().err


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad_inputs")
    (root / "junk.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    (root / "junk.png").write_bytes(b"\x89PNG not really")
    (root / "cameras.json").write_text('[{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "viewmat": 7}]')
    (root / "empty").mkdir()
    return root


BAD_INPUTS = {
    "demo: missing checkpoint": ["demo", "--checkpoint", "{root}/none.pt", "--out", "{root}/d"],
    "demo: one video frame": ["demo", "--video-frames", "1", "--out", "{root}/d"],
    "demo: no such dataset": ["demo", "--data", "{root}/none", "--out", "{root}/d"],
    "eval: no such dataset": ["eval", "--data", "{root}/none"],
    "eval: bad size": ["eval", "--size", "0x3"],
    "eval: override of no field": ["eval", "--model-overrides", "depth.nope=1"],
    "eval: override that reshapes the weights": ["eval", "--model-overrides",
                                                 "depth.num_depths=32"],
    "stereo-eval: override not a number": ["stereo-eval", "--model-overrides",
                                           "depth.ncc_stride=fine"],
    "render: a size no memory holds": ["render", "{root}/junk.ply", "--cameras",
                                       "{root}/cameras.json", "--out", "{root}/r",
                                       "--size", "100000"],
    "render: missing PLY": ["render", "{root}/none.ply", "--cameras", "{root}/cameras.json",
                            "--out", "{root}/r"],
    "render: not a 3DGS PLY": ["render", "{root}/junk.ply", "--cameras", "{root}/cameras.json",
                               "--out", "{root}/r"],
    "reconstruct: undecodable image": ["reconstruct", "--images", "{root}/junk.png",
                                       "{root}/junk.png", "--cameras", "{root}/cameras.json",
                                       "--out", "{root}/s.ply"],
    "reconstruct: no --images": ["reconstruct", "--cameras", "{root}/cameras.json",
                                 "--out", "{root}/s.ply"],
    "reconstruct: negative NCC stride": ["reconstruct", "--images", "{root}/junk.png",
                                         "{root}/junk.png", "--cameras", "{root}/cameras.json",
                                         "--out", "{root}/s.ply", "--model-overrides",
                                         "depth.ncc_stride=-1"],
    "train: no such dataset": ["train", "--data", "/nonexistent"],
    "train: directory without index.json": ["train", "--data", "{root}/empty"],
    "train: zero steps": ["train", "--data", "{split}", "--steps", "0"],
    "train: image size not a multiple of 4": ["train", "--data", "{split}", "--image-size", "30", "30"],
    "train: near beyond far": ["train", "--data", "{split}", "--near", "5", "--far", "1"],
    "train: not a number": ["train", "--lr", "fast"],
    "train: unknown head": ["train", "--head", "nope"],
    "make-data: too few frames": ["make-data", "--frames", "4", "--out", "{root}/m"],
    "make-data: no scenes": ["make-data", "--scenes", "0", "--out", "{root}/m"],
    "make-data: tiny size": ["make-data", "--size", "4", "--out", "{root}/m"],
    "make-data: no --out": ["make-data"],
    "bench: unknown op": ["bench", "--ops", "nope"],
    "convert-checkpoint: missing file": ["convert-checkpoint", "{root}/none.pt", "{root}/new.pt"],
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_ends_in_one_line_and_status_2(case, files, capsys):
    argv = [a.format(root=files, split=packaged_test_split()) for a in BAD_INPUTS[case]]
    rc, err = _exit_and_stderr(argv, capsys)
    assert rc == 2, (case, err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, (case, err)
    assert err.startswith(f"volsplat-cl {argv[0]}: error: "), err
    for out in ("d", "r", "m", "s.ply", "new.pt"):  # nothing half-written
        assert not (files / out).exists(), (case, out)


def test_the_installed_command_fails_in_one_line():
    """The real entry point: its stderr and exit status (one process; torch's import is slow)."""
    proc = subprocess.run([sys.executable, "-m", "volsplat_cl.cli", "train", "--data", "/nonexistent"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == "volsplat-cl train: error: --data /nonexistent: no such dataset directory\n"


@pytest.mark.parametrize("parser", [train_parser, make_data_parser], ids=["train", "make-data"])
def test_every_option_has_help(parser):
    p = parser()
    undocumented = [a.option_strings for a in p._actions
                    if a.option_strings and not isinstance(a, argparse._HelpAction)
                    and not (a.help or "").strip()]
    assert not undocumented
    assert "--image-size" in p.format_help() or "--size" in p.format_help()
