"""Image quality metrics: PSNR, SSIM and LPIPS in plain torch (no torchvision), all differentiable.

Images are (..., H, W, 3) float tensors in [0, 1]; a batch gives one value per image (shape ``...``).

- ``psnr``: on images clamped to [0, 1], peak 1.
- ``ssim``: 11-tap Gaussian window, sigma 1.5, population (co)variances, C1 = 0.01², C2 = 0.03², the
  mean over the positions where the window fits inside the image and over the channels: exactly
  ``skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=1)``.
- ``lpips``: LPIPS v0.1 (Zhang et al. 2018) with the VGG16 (evaluation) or AlexNet (cheap training
  loss) backbone, the same function as the official ``lpips`` package with ``normalize=True``. The
  weights are obtained once at install time (``python -m volsplat_cl.lpips_weights``).
"""
from __future__ import annotations

import threading
from typing import Dict, Optional, Tuple

import torch
import torch.nn.functional as F

from . import lpips_weights

__all__ = ["psnr", "ssim", "lpips", "LPIPSNetwork", "LPIPSWeightsMissing", "gaussian_window"]

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


def _check_pair(pred, gt, min_size: int = 1) -> Tuple[torch.Tensor, torch.Tensor]:
    for name, t in (("pred", pred), ("gt", gt)):
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape [..., H, W, 3], got {type(t).__name__}")
        if not t.is_floating_point():
            raise ValueError(f"{name} must be a float tensor with values in [0, 1], got dtype {t.dtype}")
        if t.dim() < 3 or t.shape[-1] != 3:
            raise ValueError(f"{name} must have shape [..., H, W, 3], got {list(t.shape)}")
        if t.shape[-3] < min_size or t.shape[-2] < min_size:
            raise ValueError(f"{name} must be at least {min_size}x{min_size} pixels for this metric, "
                             f"got H={t.shape[-3]}, W={t.shape[-2]}")
        if t.numel() and not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite, got {int((~torch.isfinite(t)).sum())} NaN/inf value(s)")
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must have the same shape, got {list(pred.shape)} and {list(gt.shape)}")
    if pred.device != gt.device:
        raise ValueError(f"pred and gt must be on the same device, got {pred.device} and {gt.device}")
    dtype = torch.promote_types(pred.dtype, gt.dtype)
    return pred.to(dtype), gt.to(dtype)


def psnr(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB (peak 1) of images clamped to [0, 1]; +inf where equal."""
    pred, gt = _check_pair(pred, gt)
    mse = (pred.clamp(0, 1) - gt.clamp(0, 1)).square().mean(dim=(-3, -2, -1))
    return -10.0 * torch.log10(mse)


def gaussian_window(size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA, dtype=torch.float64) -> torch.Tensor:
    """1D normalised Gaussian taps at offsets -(size//2) .. size//2 (scipy.ndimage's weights)."""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    w = torch.exp(-0.5 * (x / sigma) ** 2)
    return (w / w.sum()).to(dtype)


def ssim(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Structural similarity (mean SSIM over valid window positions and channels), one per image."""
    pred, gt = _check_pair(pred, gt, min_size=SSIM_WINDOW)
    batch_shape = pred.shape[:-3]
    h, w, c = pred.shape[-3:]
    # [N*C, 1, H, W]: each channel filtered on its own by the separable window.
    x = pred.reshape(-1, h, w, c).permute(0, 3, 1, 2).reshape(-1, 1, h, w)
    y = gt.reshape(-1, h, w, c).permute(0, 3, 1, 2).reshape(-1, 1, h, w)
    g = gaussian_window(dtype=pred.dtype).to(pred.device)
    # (Co)variances are shift-invariant: filtering values centred on a per-image shift keeps
    # E[x²] - E[x]² from cancelling in fp32 (the shift is added back to the means).
    shift = (0.5 * (x.mean(dim=(-2, -1), keepdim=True) + y.mean(dim=(-2, -1), keepdim=True))).detach()
    x = x - shift
    y = y - shift
    stack = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # [M, 5, H, W]
    m5 = stack.shape[1]
    stack = F.conv2d(stack, g.view(1, 1, 1, -1).expand(m5, 1, 1, -1), groups=m5)  # 'valid' in W
    stack = F.conv2d(stack, g.view(1, 1, -1, 1).expand(m5, 1, -1, 1), groups=m5)  # 'valid' in H
    mu_x, mu_y, e_xx, e_yy, e_xy = stack.unbind(1)
    var_x = e_xx - mu_x * mu_x
    var_y = e_yy - mu_y * mu_y
    cov = e_xy - mu_x * mu_y
    shift = shift[:, 0]
    mu_x = mu_x + shift
    mu_y = mu_y + shift
    s = ((2 * mu_x * mu_y + SSIM_C1) * (2 * cov + SSIM_C2)) / (
        (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (var_x + var_y + SSIM_C2))
    per_channel = s.mean(dim=(-2, -1)).reshape(-1, c)
    return per_channel.mean(dim=-1).reshape(batch_shape)


class LPIPSWeightsMissing(FileNotFoundError):
    pass


def _backbone_layers(net: str):
    """torchvision's ``features`` layout (indices match the converted state dict) and the indices
    of the ReLUs whose outputs LPIPS compares (relu1..relu5 / relu1_2, relu2_2, relu3_3, relu4_3, relu5_3)."""
    nn = torch.nn
    if net == "alex":
        layers = [nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(), nn.MaxPool2d(3, 2),
                  nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(), nn.MaxPool2d(3, 2),
                  nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(),
                  nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(),
                  nn.Conv2d(256, 256, 3, padding=1), nn.ReLU()]
        return layers, (1, 4, 7, 9, 11)
    if net == "vgg":
        cfg = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]
        layers, taps, cin = [], [], 3
        for v in cfg:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(cin, v, 3, padding=1), nn.ReLU()]
                cin = v
                if len(layers) - 1 in (3, 8, 15, 22, 29):
                    taps.append(len(layers) - 1)
        return layers, tuple(taps)
    raise ValueError(f"net must be 'vgg' or 'alex', got {net!r}")


# Smallest side each backbone accepts: AlexNet's stride-4 conv and two 3x3/2 pools need 31 pixels.
LPIPS_MIN_SIZE = {"alex": 31, "vgg": 16}


class LPIPSNetwork(torch.nn.Module):
    """LPIPS v0.1: scaling layer, backbone, unit-normalised features, squared differences,
    1x1 linear layers, spatial mean, sum over the five taps. Inputs NCHW in [-1, 1]."""

    def __init__(self, net: str = "vgg"):
        super().__init__()
        layers, self.taps = _backbone_layers(net)
        self.net = net
        self.features = torch.nn.Sequential(*layers)
        channels = lpips_weights.LIN_CHANNELS[net]
        for k, ch in enumerate(channels):
            setattr(self, f"lin{k}", torch.nn.Parameter(torch.zeros(1, ch, 1, 1)))
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))

    def load_converted(self, state: Dict[str, torch.Tensor]) -> "LPIPSNetwork":
        own = {f"features.{k}": v for k, v in self.features.state_dict().items()}
        missing = sorted(set(own) - set(state)) + sorted(
            f"lin{k}.weight" for k in range(5) if f"lin{k}.weight" not in state)
        if missing:
            raise ValueError(f"LPIPS {self.net} weights lack {missing}")
        self.features.load_state_dict({k[len("features."):]: state[k] for k in own})
        with torch.no_grad():
            for k in range(5):
                getattr(self, f"lin{k}").copy_(state[f"lin{k}.weight"])
        return self

    def tap_features(self, x: torch.Tensor, taps: Optional[int] = None):
        """The outputs of the first ``taps`` taps (default all) of inputs in [-1, 1]; the
        layers past the last of them do not run."""
        want = len(self.taps) if taps is None else taps
        x = (x - self.shift) / self.scale
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in self.taps:
                out.append(x)
                if len(out) == want:
                    break
        return out

    def forward(self, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        n = x0.shape[0]
        if torch.is_grad_enabled() and x1.requires_grad != x0.requires_grad:
            # a loss against fixed targets: the side without gradients runs apart, without
            # autograd; one batch of both would back-propagate through its half too (twice
            # the network's backward in training)
            with torch.no_grad():
                fixed = self.tap_features(x1 if x0.requires_grad else x0)
            moving = self.tap_features(x0 if x0.requires_grad else x1)
            pairs = list(zip(moving, fixed))
        else:
            pairs = [(f[:n], f[n:]) for f in self.tap_features(torch.cat([x0, x1], dim=0))]
        total = 0
        for k, (f0, f1) in enumerate(pairs):
            d = (unit_channels(f0) - unit_channels(f1)).square()
            total = total + F.conv2d(d, getattr(self, f"lin{k}")).mean(dim=(1, 2, 3))
        return total


def unit_channels(f: torch.Tensor) -> torch.Tensor:
    """Features divided by their norm over channels (LPIPS's normalisation)."""
    return f / (torch.sqrt(f.square().sum(dim=1, keepdim=True)) + 1e-10)


_NETWORKS: Dict[Tuple[str, torch.device, torch.dtype], LPIPSNetwork] = {}
_NETWORKS_LOCK = threading.Lock()


def lpips_network(net: str, device: torch.device, dtype: torch.dtype) -> LPIPSNetwork:
    """The LPIPS network ``net`` with its installed weights, frozen, one per device and dtype
    (shared: the loss, the metric and the depth's VGG prior use the same one)."""
    key = (net, device, dtype)
    with _NETWORKS_LOCK:
        if key not in _NETWORKS:
            path = lpips_weights.weights_path(net)
            if not path.exists():
                raise LPIPSWeightsMissing(
                    f"LPIPS {net} weights not found at {path}. Run once: {lpips_weights.FETCH_COMMAND}")
            blob = torch.load(path, map_location="cpu", weights_only=True)
            module = LPIPSNetwork(net).load_converted(blob["state_dict"]).to(device=device, dtype=dtype)
            module.eval().requires_grad_(False)
            _NETWORKS[key] = module
        return _NETWORKS[key]


def lpips(pred: torch.Tensor, gt: torch.Tensor, net: str = "vgg") -> torch.Tensor:
    """LPIPS v0.1 distance (lower is more similar), one per image; differentiable in pred and gt."""
    if net not in lpips_weights.NETS:
        raise ValueError(f"net must be 'vgg' or 'alex', got {net!r}")
    pred, gt = _check_pair(pred, gt, min_size=LPIPS_MIN_SIZE[net])
    batch_shape = pred.shape[:-3]
    h, w = pred.shape[-3:-1]
    module = lpips_network(net, pred.device, pred.dtype)
    x0 = pred.reshape(-1, h, w, 3).permute(0, 3, 1, 2) * 2 - 1
    x1 = gt.reshape(-1, h, w, 3).permute(0, 3, 1, 2) * 2 - 1
    if x0.shape[0] == 0:
        return pred.new_zeros(batch_shape)
    return module(x0, x1).reshape(batch_shape)


def depth_metrics(pred: torch.Tensor, gt: torch.Tensor) -> Dict[str, float]:
    """AbsRel (mean |pred - gt| / gt), δ<1.25 (share of pixels within 25%), RMSE (metres) and
    the median of pred / gt (the scale bias: > 1 too far) over pixels with known ground truth
    (gt > 0) and a positive, finite prediction."""
    valid = (gt > 0) & torch.isfinite(pred) & (pred > 0)
    p, g = pred[valid].double(), gt[valid].double()
    ratio = torch.maximum(p / g, g / p)
    return {"abs_rel": float(((p - g).abs() / g).mean()),
            "delta_1.25": float((ratio < 1.25).double().mean()),
            "rmse": float(((p - g) ** 2).mean().sqrt()),
            "median_ratio": float((p / g).median()),
            "valid_pixels": int(valid.sum())}
