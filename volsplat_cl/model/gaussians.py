"""3D Gaussians as the heads produce them, and their INRIA 3DGS PLY form.

PLY layout (the one the INRIA 3DGS code and common viewers read): per vertex
``x y z nx ny nz f_dc_0..2 f_rest_0..(3*(K-1)-1) opacity scale_0..2 rot_0..3`` as float32,
binary little endian; ``f_rest`` is channel-major (all R coefficients, then G, then B), opacity
is the logit, scales are log scales, rot is the quaternion w x y z.
"""
from __future__ import annotations

import dataclasses
import os
import re
from typing import BinaryIO, List, Optional, Tuple

import numpy as np
import torch

from ..gaussian_math import quat_scale_to_covar, scale_rot_from_covariance
from ..io import atomic_output

@dataclasses.dataclass
class Gaussians:
    """A batch of Gaussian sets; row n belongs to scene ``batch_index[n]``.

    Either ``covars`` [N,3,3] or ``scales`` [N,3] + ``quats`` [N,4] (w x y z) give the shape;
    ``sh`` [N,K,3] the colour as spherical-harmonics coefficients (K = (degree+1)^2, gsplat's
    convention: rgb = 0.5 + Σ_k SH_k(dir) · sh_k), ``opacities`` [N] in [0, 1].
    """

    means: torch.Tensor
    opacities: torch.Tensor
    sh: torch.Tensor
    batch_index: torch.Tensor
    covars: Optional[torch.Tensor] = None
    scales: Optional[torch.Tensor] = None
    quats: Optional[torch.Tensor] = None
    batch_size: int = 1

    def __post_init__(self):
        if self.covars is None and (self.scales is None or self.quats is None):
            raise ValueError("Gaussians need covars or both scales and quats")

    @property
    def num(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round(self.sh.shape[1] ** 0.5)) - 1

    def counts(self) -> torch.Tensor:
        return torch.bincount(self.batch_index, minlength=self.batch_size)

    def covariances(self) -> torch.Tensor:
        if self.covars is not None:
            return self.covars
        return quat_scale_to_covar(self.quats, self.scales)

    def scene(self, b: int) -> "Gaussians":
        """The Gaussians of scene ``b`` alone."""
        sel = self.batch_index == b
        pick = lambda t: None if t is None else t[sel]  # noqa: E731
        return Gaussians(means=self.means[sel], opacities=self.opacities[sel], sh=self.sh[sel],
                         batch_index=torch.zeros(int(sel.sum()), dtype=torch.int64),
                         covars=pick(self.covars), scales=pick(self.scales),
                         quats=pick(self.quats), batch_size=1)

    def detach(self) -> "Gaussians":
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return Gaussians(**{k: v.detach() if isinstance(v, torch.Tensor) else v
                            for k, v in fields.items()})

    # ---- PLY -----------------------------------------------------------------------------
    def save_ply(self, path: str, scene: int = 0) -> None:
        """Write scene ``scene`` as an INRIA 3DGS PLY (atomically: temp file, then rename)."""
        g = self.scene(scene) if self.batch_size > 1 else self
        with torch.no_grad():
            if g.scales is not None and g.quats is not None:
                scales, quats = g.scales, g.quats / g.quats.norm(dim=-1, keepdim=True)
            else:
                scales, quats = scale_rot_from_covariance(g.covars)
            n, k = g.sh.shape[:2]
            sh = g.sh.float()
            cols = [g.means.float(), torch.zeros(n, 3), sh[:, 0, :],
                    sh[:, 1:, :].transpose(1, 2).reshape(n, 3 * (k - 1)),
                    torch.logit(g.opacities.float().clamp(1e-6, 1 - 1e-6))[:, None],
                    torch.log(scales.float().clamp_min(1e-30)), quats.float()]
            data = torch.cat(cols, 1).numpy().astype("<f4")
        names = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                 + [f"f_rest_{i}" for i in range(3 * (k - 1))] + ["opacity"]
                 + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])
        header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {n}\n"
        header += "".join(f"property float {name}\n" for name in names) + "end_header\n"
        with atomic_output(path, ".ply") as tmp, open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(np.ascontiguousarray(data).tobytes())

    @staticmethod
    def load_ply(path: str) -> "Gaussians":
        """Read an INRIA 3DGS PLY (binary little endian, float properties). A file that is not
        one, is cut short, or holds non-finite values or zero quaternions is a ValueError
        naming it; the vertex data is read only once the file's size shows it is there."""
        if not os.path.isfile(path):
            raise FileNotFoundError(f"PLY {path} does not exist")
        with open(path, "rb") as f:
            names, count = _read_ply_header(f, path)
            need = 4 * len(names) * count
            have = os.fstat(f.fileno()).st_size - f.tell()
            if have < need:
                raise ValueError(f"{path}: truncated PLY (the header claims {count} vertices of "
                                 f"{len(names)} floats, {need} bytes; {have} follow it)")
            raw = np.frombuffer(f.read(need), dtype="<f4")
        data = torch.from_numpy(raw.reshape(count, len(names)).copy())
        col = {name: i for i, name in enumerate(names)}
        get = lambda *ns: data[:, [col[n] for n in ns]]  # noqa: E731
        k = 1 + sum(n.startswith("f_rest_") for n in names) // 3
        sh = torch.empty(count, k, 3)
        sh[:, 0] = get("f_dc_0", "f_dc_1", "f_dc_2")
        if k > 1:
            sh[:, 1:] = get(*(f"f_rest_{i}" for i in range(3 * (k - 1)))).reshape(
                count, 3, k - 1).transpose(1, 2)
        means, scales = get("x", "y", "z"), torch.exp(get("scale_0", "scale_1", "scale_2"))
        quats, logit = get("rot_0", "rot_1", "rot_2", "rot_3"), data[:, col["opacity"]]
        bad = ~(torch.isfinite(means).all(1) & torch.isfinite(sh).flatten(1).all(1)
                & torch.isfinite(logit) & torch.isfinite(scales).all(1)
                & torch.isfinite(quats).all(1) & (quats.norm(dim=-1) > 0))
        if bool(bad.any()):
            raise ValueError(f"{path}: {int(bad.sum())} of {count} vertices hold non-finite values "
                             f"(position, colour, opacity or exp(scale)) or a zero quaternion, "
                             f"the first is vertex {int(bad.nonzero()[0, 0])}")
        return Gaussians(means=means, opacities=torch.sigmoid(logit),
                         sh=sh, batch_index=torch.zeros(count, dtype=torch.int64),
                         scales=scales, quats=quats / quats.norm(dim=-1, keepdim=True))


_PLY_NEEDED = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
               "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
_PLY_HEADER_MAX = 1 << 16   # bytes; a 3DGS header of degree-3 SH is ~1.5 KB
_PLY_MAX_VERTICES = 1 << 40


def _read_ply_header(f: BinaryIO, path: str) -> Tuple[List[str], int]:
    """The float property names and the vertex count of a 3DGS PLY header, checked; ``f`` is
    left at the first data byte."""
    def refuse(why: str) -> ValueError:
        return ValueError(f"{path}: not a 3DGS PLY ({why})")

    if f.readline(8).rstrip(b"\r\n") != b"ply":
        raise ValueError(f"{path}: not a PLY file")
    names: List[str] = []
    count, fmt = None, None
    while True:
        line = f.readline(_PLY_HEADER_MAX)
        if f.tell() > _PLY_HEADER_MAX:
            raise refuse(f"the header is longer than {_PLY_HEADER_MAX} bytes")
        if not line.endswith(b"\n"):
            raise refuse("the header has no end_header line")
        try:
            words = line.decode("ascii").split()
        except UnicodeDecodeError:
            raise refuse("the header is not ASCII") from None
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            if len(words) != 3 or fmt is not None:
                raise refuse(f"bad format line {' '.join(words)[:40]!r}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or words[1] != "vertex" or count is not None:
                raise refuse(f"only one 'element vertex N' is read, got {' '.join(words)[:40]!r}")
            if not re.fullmatch(r"[0-9]{1,13}", words[2]) or int(words[2]) > _PLY_MAX_VERTICES:
                raise refuse(f"the vertex count must be a non-negative integer, got {words[2][:20]!r}")
            count = int(words[2])
        elif words[0] == "property":
            if count is None:
                raise refuse("a property before 'element vertex'")
            if len(words) != 3 or words[1] not in ("float", "float32"):
                raise refuse(f"3DGS PLY properties are float, got {' '.join(words)[:40]!r}")
            if words[2] in names:
                raise refuse(f"property {words[2][:20]!r} appears twice")
            names.append(words[2])
        else:
            raise refuse(f"unexpected header line {' '.join(words)[:40]!r}")
    if fmt != "binary_little_endian":
        raise ValueError(f"{path}: expected binary_little_endian PLY, got {fmt}")
    missing = [n for n in _PLY_NEEDED if n not in names]
    if count is None or missing:
        raise refuse(f"missing {'element vertex' if count is None else missing}")
    rest = {n for n in names if n.startswith("f_rest_")}
    if len(rest) % 3 or rest != {f"f_rest_{i}" for i in range(len(rest))}:
        raise refuse(f"the f_rest_* properties must be f_rest_0 .. f_rest_{{3m-1}}, got "
                     f"{len(rest)} of them")
    return names, count
