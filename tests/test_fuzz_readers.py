"""Every reader of a file a user may be sent, fuzzed: PLY, cameras.json, COLMAP text models,
RE10K chunks and index files, images, checkpoints and their metadata.

The contract each reader is held to (:func:`_holds_contract`):
- it returns valid data (checked per reader) or raises the project's error, a ValueError or
  OSError whose message is one line (the CLI prints it and exits 2);
- the Python/numpy memory it allocates (tracemalloc) stays within a small multiple of its input;
- it finishes within a time limit (no hang).

Budgets are fixed and derandomized so CI is reproducible; ``VOLSPLAT_FUZZ_SCALE=N`` multiplies
every ``max_examples`` by N and draws fresh random examples (a longer local hunt). Inputs the
fuzzers found crashing are kept in ``tests/fuzz_corpus/<reader>/`` and replayed by
``test_corpus_case``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import pathlib
import signal
import struct
import tracemalloc

import numpy as np
import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from volsplat_cl.checkpoint import read_checkpoint  # noqa: E402
from volsplat_cl.config import restore  # noqa: E402
from volsplat_cl.data import (encode_depth, encode_image, load_re10k_chunk, read_evaluation_index,  # noqa: E402
                              read_index)
from volsplat_cl.inference import load_model, shipped_checkpoint  # noqa: E402
from volsplat_cl.io import read_cameras_json, read_colmap_text, read_image  # noqa: E402
from volsplat_cl.model.gaussians import Gaussians  # noqa: E402
from volsplat_cl.model.volsplat import VolSplat, VolSplatConfig  # noqa: E402
from volsplat_cl.train import TrainConfig  # noqa: E402

CORPUS = pathlib.Path(__file__).parent / "fuzz_corpus"
SCALE = int(os.environ.get("VOLSPLAT_FUZZ_SCALE", "1"))
TIME_LIMIT_S = 20  # per example; generous for a loaded CI machine, far below a hang


def _budget(examples: int):
    return settings(max_examples=examples * SCALE, derandomize=SCALE == 1, deadline=None,
                    database=None, print_blob=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])


@contextlib.contextmanager
def _time_limit(seconds: int):
    def expired(signum, frame):
        raise TimeoutError(f"reader ran past {seconds} s")
    old = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _holds_contract(read, input_bytes: int, check=None, names: str = "", trace: bool = True):
    """Run ``read()``; returns its result (after ``check(result)``) or None when it refused the
    input with a one-line ValueError/OSError that contains ``names`` (the file). Fails on any
    other exception, a multi-line message, a time-out or, with ``trace``, a Python/numpy
    allocation beyond 16 bytes per input byte + 4 MiB (tracemalloc slows model building ~6x,
    so the checkpoint fuzzers leave it off: their allocation bound is the meta-device check)."""
    if trace:
        tracemalloc.start()
    try:
        with _time_limit(TIME_LIMIT_S):
            try:
                result = read()
            except TimeoutError:
                raise
            except (ValueError, OSError) as exc:
                message = str(exc)
                assert message and "\n" not in message.strip(), repr(message)
                assert names in message, (names, message)
                return None
        peak = tracemalloc.get_traced_memory()[1] if trace else 0
    finally:
        if trace:
            tracemalloc.stop()
    assert peak <= 16 * input_bytes + (4 << 20), (peak, input_bytes)
    if check is not None:
        check(result)
    return result


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def _finite(*tensors):
    for t in tensors:
        assert bool(torch.isfinite(t).all())


# ------------------------------------------------------------------------------ PLY

_PLY_NAMES = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
              + [f"f_rest_{i}" for i in range(9)]
              + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])


def _valid_ply(n: int = 3, seed: int = 0) -> bytes:
    g = torch.Generator().manual_seed(seed)
    data = torch.randn(n, len(_PLY_NAMES), generator=g).numpy().astype("<f4")
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
              + "".join(f"property float {p}\n" for p in _PLY_NAMES) + "end_header\n")
    return header.encode() + data.tobytes()


def _check_gaussians(g: Gaussians):
    n = g.num
    assert g.means.shape == (n, 3) and g.sh.shape[0] == n and g.sh.shape[2] == 3
    assert g.opacities.shape == (n,) and g.scales.shape == (n, 3) and g.quats.shape == (n, 4)
    _finite(g.means, g.sh, g.opacities, g.scales, g.quats)


_counts = st.one_of(st.integers(-3, 6), st.sampled_from(["1e11", "100000000000", "-1", "x", "",
                                                         "99999999999999999999999", "0x10"]))


@st.composite
def _ply_files(draw):
    if draw(st.integers(0, 4)) == 0:  # a valid file, then damaged
        raw = bytearray(_valid_ply(draw(st.integers(0, 4)), draw(st.integers(0, 3))))
        for _ in range(draw(st.integers(0, 4))):
            raw[draw(st.integers(0, len(raw) - 1))] = draw(st.integers(0, 255))
        return bytes(raw[:draw(st.integers(0, len(raw)))])
    lines = [draw(st.sampled_from(["ply", "ply", "PLY", "", "ply junk"]))]
    lines.append("format " + draw(st.sampled_from(
        ["binary_little_endian 1.0", "binary_big_endian 1.0", "ascii 1.0", "", "binary_little_endian"])))
    count = draw(_counts)
    lines.append(draw(st.sampled_from(["element vertex ", "element face ", "element ", "element vertex"]))
                 + str(count))
    names = draw(st.lists(st.sampled_from(_PLY_NAMES + ["f_rest_x", "f_rest_99", "f_rest_", "q"]),
                          max_size=30))
    if draw(st.booleans()):
        names = _PLY_NAMES[:draw(st.integers(0, len(_PLY_NAMES)))] + names
    for n in names:
        lines.append(draw(st.sampled_from(["property float ", "property double ", "property ",
                                           "property list uchar int "])) + n)
    if draw(st.booleans()):
        lines.append(draw(st.text(max_size=20)))
    if draw(st.integers(0, 5)):
        lines.append("end_header")
    header = "\n".join(lines).encode("utf-8", "surrogatepass") + b"\n"
    body = draw(st.sampled_from([b"", b"\x00" * 4 * len(names) * 3,
                                 struct.pack("<f", math.nan) * len(names) * 2,
                                 struct.pack("<f", math.inf) * len(names)]))
    return header + body + draw(st.binary(max_size=64))


@_budget(300)
@given(raw=_ply_files())
def test_fuzz_ply(scratch, raw):
    path = scratch / "f.ply"
    path.write_bytes(raw)
    _holds_contract(lambda: Gaussians.load_ply(str(path)), len(raw), _check_gaussians, path.name)


def test_ply_claiming_1e11_vertices_allocates_nothing(tmp_path):
    path = tmp_path / "huge.ply"
    path.write_bytes(_valid_ply(2).replace(b"element vertex 2", b"element vertex 100000000000"))
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match="huge.ply: truncated"):
            Gaussians.load_ply(str(path))
        assert tracemalloc.get_traced_memory()[1] < 1 << 20
    finally:
        tracemalloc.stop()


# ------------------------------------------------------------------------------ cameras.json

_json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                       st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
_json = st.recursive(_json_leaf, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=8), inner, max_size=5)),
    max_leaves=30)
_number = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10**6))


def _matrix(rows, cols):
    good = st.lists(st.lists(_number, min_size=cols, max_size=cols), min_size=rows, max_size=rows)
    return st.one_of(good, _json)


@st.composite
def _camera_files(draw):
    kind = draw(st.integers(0, 5))
    if kind == 0:
        return draw(st.binary(max_size=200))
    if kind == 1:
        return json.dumps(draw(_json)).encode()
    frames = []
    for _ in range(draw(st.integers(0, 3))):
        fr = {"K": draw(_matrix(3, 3)), "viewmat": draw(_matrix(4, 4))}
        if draw(st.booleans()):
            fr["K"] = [[50.0, 0, 16], [0, 50, 16], [0, 0, 1]]
            fr["viewmat"] = np.eye(4).tolist()
        for key in ("width", "height", "image"):
            if draw(st.booleans()):
                fr[key] = draw(_json_leaf)
        if draw(st.integers(0, 4)) == 0:
            del fr[draw(st.sampled_from(["K", "viewmat"]))]
        frames.append(fr)
    doc = {"frames": frames} if draw(st.booleans()) else frames
    return json.dumps(doc).encode()  # NaN/Infinity as Python's json writes them


def _check_cameras(cams):
    assert isinstance(cams, list) and cams
    for c in cams:
        assert c["K"].shape == (3, 3) and c["viewmat"].shape == (4, 4)
        _finite(c["K"], c["viewmat"])
        assert float(c["K"][0, 0]) > 0 and float(c["K"][1, 1]) > 0
        for key in ("width", "height"):
            if key in c:
                assert isinstance(c[key], int) and c[key] >= 1


@_budget(150)
@given(raw=_camera_files())
def test_fuzz_cameras_json(scratch, raw):
    path = scratch / "cameras.json"
    path.write_bytes(raw)
    _holds_contract(lambda: read_cameras_json(str(path)), len(raw), _check_cameras, path.name)


# ------------------------------------------------------------------------------ COLMAP text

_tokens = st.one_of(st.sampled_from(["1", "2", "0", "-1", "nan", "inf", "1e400", "x", "64", "0.5",
                                     "PINHOLE", "SIMPLE_PINHOLE", "OPENCV", "SIMPLE_RADIAL",
                                     "RADIAL", "FULL_OPENCV", "FISHEYE", "img.png", "99999999999999999999"]),
                    st.text(alphabet=st.characters(blacklist_categories=["Cs"]), max_size=4))


@st.composite
def _colmap_models(draw):
    def line(n_min, n_max):
        return " ".join(draw(st.lists(_tokens, min_size=n_min, max_size=n_max)))
    cams = []
    if draw(st.booleans()):
        cams.append(f"1 {draw(st.sampled_from(['PINHOLE', 'SIMPLE_PINHOLE', 'OPENCV']))} 64 48 "
                    + " ".join(draw(st.lists(_tokens, max_size=6))))
    cams += [line(0, 10) for _ in range(draw(st.integers(0, 3)))]
    images = []
    for _ in range(draw(st.integers(0, 3))):
        if draw(st.booleans()):
            q = draw(st.lists(st.sampled_from(["1", "0", "0.5", "-0.5", "nan"]), min_size=4, max_size=4))
            images.append(f"1 {' '.join(q)} 0.1 0.2 0.3 {draw(_tokens)} img{len(images)}.png")
        else:
            images.append(line(0, 12))
        images.append(draw(st.sampled_from(["", "1.0 2.0 -1", "x"])))
    sep = draw(st.sampled_from(["\n", "\r\n"]))
    return ("# c" + sep + sep.join(cams) + sep).encode(), ("# i" + sep + sep.join(images) + sep).encode()


def _check_colmap(cams):
    _check_cameras(cams)
    for c in cams:
        rot = c["viewmat"][:3, :3].double()
        assert torch.allclose(rot @ rot.T, torch.eye(3, dtype=torch.float64), atol=1e-4)


@_budget(150)
@given(model=_colmap_models())
def test_fuzz_colmap_text(scratch, model):
    (scratch / "cameras.txt").write_bytes(model[0])
    (scratch / "images.txt").write_bytes(model[1])
    _holds_contract(lambda: read_colmap_text(str(scratch)), len(model[0]) + len(model[1]),
                    _check_colmap, str(scratch))


# ------------------------------------------------------------------------------ images

def _png(h: int = 6, w: int = 5) -> bytes:
    return bytes(encode_image(np.full((h, w, 3), 127, np.uint8), "png").numpy())


def _jpeg(h: int = 8, w: int = 8) -> bytes:
    return bytes(encode_image(np.full((h, w, 3), 90, np.uint8), "jpeg").numpy())


@st.composite
def _image_files(draw):
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return draw(st.binary(max_size=100))
    raw = bytearray(_png() if kind == 1 else _jpeg())
    if kind == 1 and draw(st.booleans()):  # the IHDR claims another size (CRC left stale)
        raw[16:24] = struct.pack(">II", draw(st.sampled_from([0, 1, 1 << 16, 1 << 30, 1 << 31])),
                                 draw(st.sampled_from([0, 1, 1 << 16, 1 << 30])))
    if kind == 2 and draw(st.booleans()):  # a start-of-frame claiming another size
        sof = raw.find(b"\xff\xc0")
        if sof > 0:
            raw[sof + 5:sof + 9] = struct.pack(">HH", draw(st.sampled_from([0, 1, 65535])),
                                               draw(st.sampled_from([0, 1, 65535])))
    for _ in range(draw(st.integers(0, 3))):
        raw[draw(st.integers(0, len(raw) - 1))] = draw(st.integers(0, 255))
    return bytes(raw[:draw(st.integers(0, len(raw)))])


def _check_image(img):
    assert img.dim() == 3 and img.shape[0] == 3 and img.shape[1] >= 1 and img.shape[2] >= 1
    assert float(img.min()) >= 0 and float(img.max()) <= 1


@_budget(200)
@given(raw=_image_files())
def test_fuzz_image(scratch, raw):
    path = scratch / "image.png"
    path.write_bytes(raw)
    _holds_contract(lambda: read_image(str(path)), len(raw), _check_image, path.name)


def test_png_claiming_a_billion_pixels_is_refused_before_decoding(tmp_path):
    raw = bytearray(_png())
    raw[16:24] = struct.pack(">II", 1 << 15, 1 << 15)
    (tmp_path / "bomb.png").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="bomb.png"):
        read_image(str(tmp_path / "bomb.png"))


# ------------------------------------------------------------------------------ RE10K chunks

def _scene(t: int = 2, h: int = 8, w: int = 8) -> dict:
    return {"key": "s", "url": "u", "timestamps": torch.arange(t),
            "cameras": torch.tensor([[0.9, 0.9, 0.5, 0.5, 0, 0] + np.eye(4)[:3].reshape(-1).tolist()] * t),
            "images": [encode_image(np.full((h, w, 3), 60 * i, np.uint8), "png") for i in range(t)],
            "depths": [encode_depth(np.full((h, w), 2.0), 1000.0) for _ in range(t)],
            "depth_scale": 1000.0}


_plain_values = st.one_of(
    _json_leaf,
    st.builds(lambda shape, kind: torch.zeros(shape, dtype=kind),
              st.lists(st.integers(0, 20), max_size=3),
              st.sampled_from([torch.float32, torch.uint8, torch.int64, torch.float16, torch.bool])),
    st.builds(lambda v: torch.full((2, 18), v), st.floats(width=32, allow_nan=True, allow_infinity=True)),
    st.lists(st.one_of(st.binary(max_size=20).map(lambda b: torch.frombuffer(bytearray(b) or bytearray(1), dtype=torch.uint8)),
                       st.integers()), max_size=3))


@st.composite
def _chunks(draw):
    scenes = []
    for _ in range(draw(st.integers(0, 2))):
        s = _scene(draw(st.integers(1, 3)))
        for key in draw(st.lists(st.sampled_from(sorted(s) + ["extra"]), max_size=3)):
            if draw(st.booleans()):
                s[key] = draw(_plain_values)
            else:
                s.pop(key, None)
        scenes.append(s)
    return draw(st.sampled_from([scenes, scenes, {"not": "a list"}, [1, "x"], scenes[:1]]))


def _check_scenes(scenes):
    for sc in scenes:
        t = sc.num_frames
        assert sc.images.shape[0] == t and sc.images.shape[1] == 3
        assert sc.Ks.shape == (t, 3, 3) and sc.viewmats.shape == (t, 4, 4)
        assert sc.timestamps.shape == (t,)
        _finite(sc.Ks, sc.viewmats, sc.images)
        if sc.depths is not None:
            assert sc.depths.shape == (t,) + tuple(sc.images.shape[-2:])
            _finite(sc.depths)


@_budget(80)
@given(chunk=_chunks())
def test_fuzz_re10k_chunk(scratch, chunk):
    path = scratch / "chunk.torch"
    torch.save(chunk, path)
    _holds_contract(lambda: load_re10k_chunk(path), path.stat().st_size, _check_scenes, path.name)


@_budget(100)
@given(cut=st.integers(0, 10**6), flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)),
                                                  max_size=4))
def test_fuzz_re10k_chunk_bytes(scratch, cut, flips):
    good = scratch / "good.torch"
    if not good.exists():
        torch.save([_scene()], good)
    raw = bytearray(good.read_bytes())
    for pos, value in flips:
        raw[pos % len(raw)] = value
    raw = raw[:cut % (len(raw) + 1)]
    path = scratch / "damaged.torch"
    path.write_bytes(bytes(raw))
    _holds_contract(lambda: load_re10k_chunk(path), len(raw), _check_scenes, path.name)


@_budget(100)
@given(doc=st.one_of(_json, st.dictionaries(st.text(max_size=5), st.one_of(
    _json, st.fixed_dictionaries({"context": _json, "target": _json})), max_size=4)),
    raw=st.one_of(st.none(), st.binary(max_size=40)))
def test_fuzz_index_files(scratch, doc, raw):
    data = raw if raw is not None else json.dumps(doc).encode()
    (scratch / "index.json").write_bytes(data)
    (scratch / "evaluation_index.json").write_bytes(data)
    _holds_contract(lambda: read_index(scratch), len(data), names="index.json")
    _holds_contract(lambda: read_evaluation_index(scratch / "evaluation_index.json"), len(data),
                    names="evaluation_index.json")


# ------------------------------------------------------------------------------ checkpoints

@pytest.fixture(scope="module")
def shipped_state():
    return read_checkpoint(str(shipped_checkpoint()))


def _mutate_tree(draw, tree):
    """A copy of the nested dict ``tree`` with a few leaves replaced, keys removed or added."""
    tree = json.loads(json.dumps(tree))
    for _ in range(draw(st.integers(1, 4))):
        node = tree
        while True:
            key = draw(st.sampled_from(sorted(node) + ["new_key"]))
            if isinstance(node.get(key), dict) and draw(st.integers(0, 2)):
                node = node[key]
                continue
            action = draw(st.integers(0, 3))
            if action == 0:
                node.pop(key, None)
            else:
                node[key] = draw(_json)
            break
    return tree


@_budget(150)
@given(data=st.data())
def test_fuzz_config_restore(shipped_state, data):
    for cls, stored in ((VolSplatConfig, shipped_state["model_config"]),
                        (TrainConfig, shipped_state["train_config"])):
        tree = _mutate_tree(data.draw, stored)
        _holds_contract(lambda: restore(cls, tree, "model_config"), 1 << 16,
                        lambda c: isinstance(c, cls), "model_config", trace=False)


@pytest.fixture(scope="module")
def tiny_model_state(shipped_state):
    """A narrow one-layer model's config and weights (cheap to build on every example)."""
    config = VolSplatConfig.preset()
    config.backbone.stem_channels, config.backbone.stage_channels = 8, (8, 8)
    config.backbone.feature_channels, config.backbone.attention_layers = 8, 1
    config.depth.cnn_channels, config.depth.refine_channels, config.depth.num_depths = 8, 8, 4
    config.lift.channels, config.lift.hidden, config.head.hidden = 8, 8, 8
    config.unet_channels = (8, 8, 8, 8)
    return {"model_config": dataclasses.asdict(config),
            "model": VolSplat(config).state_dict(), "train_config": shipped_state["train_config"]}


@_budget(20)
@given(data=st.data())
def test_fuzz_checkpoint_metadata(tiny_model_state, scratch, data):
    state = {"model": tiny_model_state["model"],
             "model_config": _mutate_tree(data.draw, tiny_model_state["model_config"]),
             "train_config": _mutate_tree(data.draw, tiny_model_state["train_config"]),
             "step": data.draw(_json_leaf)}
    path = scratch / "meta.pt"
    torch.save(state, path)
    _holds_contract(lambda: load_model(str(path)), path.stat().st_size, names=path.name,
                    trace=False)


@_budget(60)
@given(cut=st.integers(0, 10**9), flips=st.lists(st.tuples(st.integers(0, 10**9), st.integers(0, 255)),
                                                  max_size=4))
def test_fuzz_checkpoint_bytes(scratch, cut, flips):
    good = scratch / "small.pt"
    if not good.exists():
        torch.save({"model": {"w": torch.ones(3, 4)}, "model_config": {"depth": {"num_depths": 4}},
                    "step": 3, "rng": {"torch": torch.get_rng_state()}}, good)
    raw = bytearray(good.read_bytes())
    for pos, value in flips:
        raw[pos % len(raw)] = value
    raw = raw[:cut % (len(raw) + 1)]
    path = scratch / "damaged.pt"
    path.write_bytes(bytes(raw))
    _holds_contract(lambda: read_checkpoint(str(path)), len(raw), names=path.name)


# ------------------------------------------------------------------------------ corpus replay

_READERS = {
    "ply": lambda p: Gaussians.load_ply(str(p)),
    "cameras_json": lambda p: read_cameras_json(str(p)),
    "colmap": lambda p: read_colmap_text(str(p)),
    "image": lambda p: read_image(str(p)),
    "chunk": lambda p: load_re10k_chunk(p),
    "checkpoint": lambda p: load_model(str(p)),
}
_CASES = sorted((reader, case.name) for reader in _READERS if (CORPUS / reader).is_dir()
                for case in (CORPUS / reader).iterdir())


def test_checkpoint_claiming_a_huge_model_stops_building(tiny_model_state, tmp_path):
    state = dict(tiny_model_state)
    state["model_config"] = json.loads(json.dumps(state["model_config"]))
    state["model_config"]["backbone"]["attention_layers"] = 10 ** 8
    torch.save(state, tmp_path / "huge.pt")
    with _time_limit(TIME_LIMIT_S), pytest.raises(ValueError, match="more parameters than"):
        load_model(str(tmp_path / "huge.pt"))


@pytest.mark.parametrize("reader,case", _CASES)
def test_corpus_case(reader, case):
    """Inputs the fuzzers found crashing a reader (see the README of tests/fuzz_corpus/)."""
    path = CORPUS / reader / case
    size = sum(f.stat().st_size for f in path.iterdir()) if path.is_dir() else path.stat().st_size
    _holds_contract(lambda: _READERS[reader](path), size, names=case)
