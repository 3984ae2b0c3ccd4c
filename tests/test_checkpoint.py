"""Checkpoints are data: a pickled call is refused by every command that opens a checkpoint,
training checkpoints hold plain data only, checkpoints of earlier versions convert, and the
config tree is restored by its field types."""
import dataclasses
import json
import os
import random
from typing import Optional, Tuple

import numpy as np
import pytest
import torch

from volsplat_cl import config as config_module
from volsplat_cl.checkpoint import CheckpointError, convert_checkpoint, read_checkpoint
from volsplat_cl.cli import main
from volsplat_cl.config import ConfigError, restore
from volsplat_cl.inference import shipped_checkpoint
from volsplat_cl.model.volsplat import VolSplatConfig, load_model_config
from volsplat_cl.train import (TrainConfig, _resume, _rng_state, _set_rng_state, build_model,
                               export_checkpoint, make_optimizer, save_checkpoint)


class _RunsACommand:
    """Unpickling this runs ``touch MARKER``: what a hostile checkpoint would hold."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _one_line_error(argv, capsys) -> str:
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


def test_a_checkpoint_that_pickles_a_call_runs_nothing(tmp_path, capsys, trained):
    marker = tmp_path / "ran"
    evil = tmp_path / "evil.pt"
    torch.save({"model": {}, "model_config": _RunsACommand(str(marker)), "step": 1}, evil)
    (tmp_path / "run").mkdir()
    torch.save({"model": {}, "model_config": _RunsACommand(str(marker)), "optimizer": {},
                "scheduler": {}, "rng": {}, "step": 1}, tmp_path / "run" / "checkpoint.pt")
    for argv in (["eval", "--checkpoint", str(evil), "--quiet"],
                 ["demo", "--checkpoint", str(evil), "--out", str(tmp_path / "demo"), "--quiet"],
                 ["reconstruct", "--checkpoint", str(evil), "--images", "a.png", "b.png",
                  "--cameras", "c.json", "--out", str(tmp_path / "s.ply")],
                 ["convert-checkpoint", str(evil), str(tmp_path / "converted.pt")]):
        err = _one_line_error(argv, capsys)
        assert "evil.pt is refused" in err and "posix.system" in err, err
    with pytest.raises(CheckpointError, match="checkpoint.pt is refused"):
        _, model, opt, sched = trained
        _resume(str(tmp_path / "run" / "checkpoint.pt"), model, opt, sched)
    with pytest.raises(CheckpointError, match="evil.pt is refused"):
        export_checkpoint(str(evil), str(tmp_path / "slim.pt"))
    assert not marker.exists()
    assert not (tmp_path / "converted.pt").exists() and not (tmp_path / "demo").exists()


@pytest.fixture(scope="module")
def trained():
    """A config, model, optimizer and scheduler one step into a run."""
    cfg = TrainConfig(data="unused", image_size=(32, 32), steps=10)
    model = build_model(cfg)
    opt, sched = make_optimizer(cfg, model)
    sum(p.square().sum() for p in model.parameters()).backward()
    opt.step()
    sched.step()
    return cfg, model, opt, sched


def test_training_checkpoints_are_plain_data(tmp_path, trained):
    cfg, model, opt, sched = trained
    np.random.seed(5)
    np.random.standard_normal()  # a cached Gaussian in numpy's state
    save_checkpoint(str(tmp_path / "ckpt.pt"), model, opt, sched, 3, cfg)
    assert torch.serialization.get_unsafe_globals_in_checkpoint(str(tmp_path / "ckpt.pt")) == []
    state = read_checkpoint(str(tmp_path / "ckpt.pt"))
    expected = (np.random.random(4), random.random(), torch.rand(3))
    _set_rng_state(state["rng"])  # every RNG continues as it would have
    assert np.array_equal(np.random.random(4), expected[0])
    assert random.random() == expected[1] and torch.equal(torch.rand(3), expected[2])
    assert restore(TrainConfig, state["train_config"]) == cfg


def test_the_shipped_checkpoints_are_plain_data():
    """Every checkpoint in the package, and each one's head is the one its JSON card names."""
    paths = sorted(shipped_checkpoint().parent.glob("*.pt"))
    assert shipped_checkpoint() in paths and len(paths) >= 3
    for path in paths:
        assert torch.serialization.get_unsafe_globals_in_checkpoint(str(path)) == [], path
        state = read_checkpoint(str(path))
        card = json.loads(path.with_suffix(".json").read_text())
        assert (load_model_config(state["model_config"]).head.kind
                == card["train_config"]["head"]), path


def test_a_checkpoint_of_an_earlier_version_converts(tmp_path, capsys, trained):
    cfg, model, opt, sched = trained
    old = {"model": model.state_dict(), "optimizer": opt.state_dict(),
           "scheduler": sched.state_dict(), "step": 4,
           "rng": dict(_rng_state(), numpy=np.random.get_state()),  # as it was stored
           "train_config": dataclasses.asdict(cfg), "model_config": dataclasses.asdict(model.config)}
    torch.save(old, tmp_path / "old.pt")
    err = _one_line_error(["eval", "--checkpoint", str(tmp_path / "old.pt")], capsys)
    assert "numpy" in err and "volsplat-cl convert-checkpoint" in err, err
    assert main(["convert-checkpoint", str(tmp_path / "old.pt"), str(tmp_path / "new.pt")]) == 0
    out = capsys.readouterr().out
    assert "trusted in" in out and "numpy arrays of numbers" in out and "rng.numpy" in out
    new = read_checkpoint(str(tmp_path / "new.pt"))
    expected = np.random.get_state()
    np.random.seed(0)
    _set_rng_state(new["rng"])
    state = np.random.get_state()
    assert state[0] == old["rng"]["numpy"][0] and np.array_equal(state[1], old["rng"]["numpy"][1])
    np.random.set_state(expected)
    for k, v in old["model"].items():
        assert torch.equal(new["model"][k], v)
    # an object array would need more than numpy's array globals: refused, nothing written
    torch.save({"x": np.array([object()], dtype=object)}, tmp_path / "objects.pt")
    with pytest.raises(CheckpointError, match="objects.pt is refused"):
        convert_checkpoint(str(tmp_path / "objects.pt"), str(tmp_path / "objects_new.pt"))
    assert not (tmp_path / "objects_new.pt").exists()


# ------------------------------------------------------------------------------ config restore

@dataclasses.dataclass
class _Inner:
    width: int = 8
    scale: float = 1.0
    name: Optional[str] = None


@dataclasses.dataclass
class _Outer:
    inner: _Inner = dataclasses.field(default_factory=_Inner)
    sizes: Tuple[int, ...] = (1, 2)
    pair: Tuple[int, float] = (1, 2.0)
    flag: bool = False


def test_restore_rebuilds_nested_dataclasses_by_their_field_types():
    got = restore(_Outer, {"inner": {"width": 3, "scale": 2}, "sizes": [4, 5, 6], "pair": [7, 8]})
    assert got == _Outer(_Inner(3, 2.0), (4, 5, 6), (7, 8.0))
    assert isinstance(got.inner.scale, float) and isinstance(got.sizes, tuple)
    # keys a checkpoint predates take their defaults
    assert restore(_Outer, {"inner": {}}) == _Outer()
    # a known legacy key is dropped, any other unknown key refused by its path
    assert restore(_Outer, {"inner": {"backend": "opencl"}, "backend": None}) == _Outer()
    assert "backend" in config_module.LEGACY_KEYS
    with pytest.raises(ConfigError, match=r"^cfg\.inner\.colour: _Inner has no field 'colour'$"):
        restore(_Outer, {"inner": {"colour": 1}}, "cfg")
    for bad, where in (({"inner": {"width": "8"}}, r"cfg\.inner\.width: expected int"),
                       ({"inner": {"width": True}}, r"cfg\.inner\.width: expected int"),
                       ({"sizes": [1, 2.5]}, r"cfg\.sizes\[1\]: expected int"),
                       ({"pair": [1]}, r"cfg\.pair: expected 2 values"),
                       ({"flag": 1}, r"cfg\.flag: expected bool"),
                       ({"inner": [1]}, r"cfg\.inner: expected _Inner"),
                       ({"inner": {"name": 3}}, r"cfg\.inner\.name: expected str")):
        with pytest.raises(ConfigError, match=where):
            restore(_Outer, bad, "cfg")


def test_stored_model_configs_restore_and_keep_loading():
    stored = read_checkpoint(str(shipped_checkpoint()))["model_config"]
    cfg = load_model_config(stored)
    assert isinstance(cfg, VolSplatConfig)

    def same(d, obj):  # every stored value comes back (fields added since keep their defaults)
        for k, v in d.items():
            if not hasattr(obj, k):
                assert k in config_module.LEGACY_KEYS, k
            elif isinstance(v, dict):
                same(v, getattr(obj, k))
            else:
                assert getattr(obj, k) == (tuple(v) if isinstance(v, list) else v), k
    same(stored, cfg)
    trimmed = {k: v for k, v in stored.items() if k != "head"}
    trimmed["depth"] = {k: v for k, v in stored["depth"].items() if k != "cnn_blocks"}
    cfg = load_model_config(trimmed)
    assert cfg.head == VolSplatConfig().head and cfg.depth.cnn_blocks == VolSplatConfig().depth.cnn_blocks
    with pytest.raises(ConfigError, match=r"model_config\.head: head kind must be one of"):
        load_model_config(dict(stored, head={"kind": "nope"}))
