"""3D Gaussians as the heads produce them, and their INRIA 3DGS PLY form.

PLY layout (the one the INRIA 3DGS code and common viewers read): per vertex
``x y z nx ny nz f_dc_0..2 f_rest_0..(3*(K-1)-1) opacity scale_0..2 rot_0..3`` as float32,
binary little endian; ``f_rest`` is channel-major (all R coefficients, then G, then B), opacity
is the logit, scales are log scales, rot is the quaternion w x y z.
"""
from __future__ import annotations

import dataclasses
from typing import List, Optional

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
        """Read an INRIA 3DGS PLY (binary little endian, float properties)."""
        with open(path, "rb") as f:
            if f.readline().strip() != b"ply":
                raise ValueError(f"{path}: not a PLY file")
            names: List[str] = []
            count = None
            fmt = None
            while True:
                line = f.readline()
                if not line:
                    raise ValueError(f"{path}: PLY header has no end_header")
                words = line.decode("ascii", "replace").split()
                if not words:
                    continue
                if words[0] == "format":
                    fmt = words[1]
                elif words[0] == "element":
                    if words[1] != "vertex":
                        raise ValueError(f"{path}: unexpected PLY element {words[1]!r}")
                    count = int(words[2])
                elif words[0] == "property":
                    if words[1] != "float":
                        raise ValueError(f"{path}: 3DGS PLY properties are float, got {line!r}")
                    names.append(words[2])
                elif words[0] == "end_header":
                    break
            if fmt != "binary_little_endian":
                raise ValueError(f"{path}: expected binary_little_endian PLY, got {fmt}")
            need = {"x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0",
                    "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"}
            missing = need - set(names)
            if count is None or missing:
                raise ValueError(f"{path}: not a 3DGS PLY (missing {sorted(missing)})")
            raw = np.frombuffer(f.read(4 * len(names) * count), dtype="<f4")
        if raw.size != len(names) * count:
            raise ValueError(f"{path}: truncated PLY ({raw.size} of {len(names) * count} values)")
        data = torch.from_numpy(raw.reshape(count, len(names)).copy())
        col = {name: i for i, name in enumerate(names)}
        get = lambda *ns: data[:, [col[n] for n in ns]]  # noqa: E731
        rest = sorted((n for n in names if n.startswith("f_rest_")), key=lambda n: int(n[7:]))
        k = 1 + len(rest) // 3
        sh = torch.empty(count, k, 3)
        sh[:, 0] = get("f_dc_0", "f_dc_1", "f_dc_2")
        if rest:
            sh[:, 1:] = data[:, [col[n] for n in rest]].reshape(count, 3, k - 1).transpose(1, 2)
        quats = get("rot_0", "rot_1", "rot_2", "rot_3")
        return Gaussians(means=get("x", "y", "z"), opacities=torch.sigmoid(data[:, col["opacity"]]),
                         sh=sh, batch_index=torch.zeros(count, dtype=torch.int64),
                         scales=torch.exp(get("scale_0", "scale_1", "scale_2")),
                         quats=quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12))
