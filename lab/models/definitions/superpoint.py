# mypy: disable-error-code="import-not-found,import-untyped,misc,no-any-return"
"""SuperPoint (DeTone, Malisiewicz, Rabinovich, CVPRW 2018), written for ONNX export and for training.

Imported only by the export, conversion and training commands and the parity tests (needs torch).

Architecture as the paper: a VGG-style encoder (conv 3x3 + ReLU; widths 64-64-128-128 in pairs, a 2x2
max-pool after each of the first three pairs: 1/8 resolution), then two heads on the shared code:

- detector: conv 3x3 (c5) -> conv 1x1 to 65 channels = an 8x8 cell plus a "no keypoint" dustbin;
  softmax over the 65, dustbin dropped, depth-to-space back to full resolution;
- descriptor: conv 3x3 (c5) -> conv 1x1 to D (256), sampled bilinearly at each keypoint, L2-normalised.

The module and parameter names are the reference release's (``conv1a`` ... ``convDb``), so a licensed
``superpoint_v1.pth`` loads after :func:`lab.models.convert.superpoint_state_dict` has checked it.
The paper trains with batch normalisation after every 3x3 convolution; the released network has none (it
is folded into the convolutions). ``SuperPoint(batch_norm=True)`` is the training form (conv -> BN ->
ReLU); :meth:`SuperPoint.folded` turns it into the release form, which is what is saved and exported.

Made for export (:class:`SuperPointExtractor`): the image is cropped to the multiple of 8 below its size
(keypoints stay in input pixels), NMS is the reference's max-pool suppression, border keypoints are
removed, and a fixed top-K (padded, score -1) keeps only batch, height and width dynamic.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class SuperPointConfig:
    """Default configuration: the paper's (and the reference release's) values."""

    widths: tuple[int, int, int, int] = (64, 64, 128, 128)  # encoder conv pairs; max-pool after the first three
    head_width: int = 256  # c5: the 3x3 conv of each head
    descriptor_dim: int = 256  # D
    nms_radius: int = 4  # px; suppression window 2r+1
    keypoint_threshold: float = 0.005  # on the softmax probability
    remove_borders: int = 4  # px; keypoints closer to the image edge are dropped
    top_k: int = 1024  # keypoints per image in the exported graph (padded)

    def to_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["widths"] = list(self.widths)
        return d


PRESETS: dict[str, SuperPointConfig] = {
    # The paper's network (1.3 M parameters); what a converted reference checkpoint is.
    "full": SuperPointConfig(),
    # Half width, half descriptor: small enough for ``gangue train`` on a 2-core CPU (about 1/4 the compute).
    "small": SuperPointConfig(widths=(32, 32, 64, 64), head_width=128, descriptor_dim=128),
}


def superpoint_config(preset: str) -> SuperPointConfig:
    try:
        return PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown SuperPoint preset {preset!r}; valid: {', '.join(sorted(PRESETS))}") from None


class SuperPoint(nn.Module):
    """The dense network: (B, 1, H, W) grey in [0, 1], H and W multiples of 8 ->
    detector logits (B, 65, H/8, W/8) and raw descriptors (B, D, H/8, W/8)."""

    BN_CONVS = ("conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b", "convPa", "convDa")

    def __init__(self, config: SuperPointConfig | None = None, batch_norm: bool = False) -> None:
        super().__init__()
        self.config = c = config or SuperPointConfig()
        c1, c2, c3, c4 = c.widths
        c5 = c.head_width
        self.relu = nn.ReLU(inplace=True)
        self.pool = nn.MaxPool2d(kernel_size=2, stride=2)
        self.conv1a = nn.Conv2d(1, c1, 3, padding=1)
        self.conv1b = nn.Conv2d(c1, c1, 3, padding=1)
        self.conv2a = nn.Conv2d(c1, c2, 3, padding=1)
        self.conv2b = nn.Conv2d(c2, c2, 3, padding=1)
        self.conv3a = nn.Conv2d(c2, c3, 3, padding=1)
        self.conv3b = nn.Conv2d(c3, c3, 3, padding=1)
        self.conv4a = nn.Conv2d(c3, c4, 3, padding=1)
        self.conv4b = nn.Conv2d(c4, c4, 3, padding=1)
        self.convPa = nn.Conv2d(c4, c5, 3, padding=1)
        self.convPb = nn.Conv2d(c5, 65, 1)
        self.convDa = nn.Conv2d(c4, c5, 3, padding=1)
        self.convDb = nn.Conv2d(c5, c.descriptor_dim, 1)
        # Training form only: not in the release layout (see the module docstring).
        self.bn = (
            nn.ModuleDict({n: nn.BatchNorm2d(getattr(self, n).out_channels) for n in self.BN_CONVS})
            if batch_norm
            else None
        )

    def _block(self, name: str, x: torch.Tensor) -> torch.Tensor:
        y = getattr(self, name)(x)
        if self.bn is not None:
            y = self.bn[name](y)
        return self.relu(y)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self._block("conv1a", image)
        x = self.pool(self._block("conv1b", x))
        x = self._block("conv2a", x)
        x = self.pool(self._block("conv2b", x))
        x = self._block("conv3a", x)
        x = self.pool(self._block("conv3b", x))
        x = self._block("conv4a", x)
        x = self._block("conv4b", x)
        logits = self.convPb(self._block("convPa", x))
        desc = self.convDb(self._block("convDa", x))
        return logits, desc

    def folded(self) -> SuperPoint:
        """A copy in the release form: each batch normalisation (its running statistics) folded into the
        convolution before it. Equal to this network in eval mode; the copy itself is left in eval mode."""
        out = SuperPoint(self.config).eval()
        with torch.no_grad():
            for name, param in self.state_dict().items():
                if not name.startswith("bn."):
                    out.state_dict()[name].copy_(param)
            if self.bn is not None:
                for name in self.BN_CONVS:
                    bn, conv = self.bn[name], getattr(out, name)
                    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                    conv.weight.mul_(scale.reshape(-1, 1, 1, 1))
                    conv.bias.copy_((conv.bias - bn.running_mean) * scale + bn.bias)
        return out


def heatmap(logits: torch.Tensor) -> torch.Tensor:
    """(B, 65, h, w) logits -> (B, 1, 8h, 8w) keypoint probability (cell channel c = ky * 8 + kx)."""
    return F.pixel_shuffle(torch.softmax(logits, dim=1)[:, :64], 8)


def simple_nms(scores: torch.Tensor, radius: int) -> torch.Tensor:
    """The reference's NMS on (B, 1, H, W): keep local maxima in a (2r+1)^2 window, then twice re-admit
    maxima that no kept point suppresses. Suppressed pixels become 0."""

    def max_pool(x: torch.Tensor) -> torch.Tensor:
        return F.max_pool2d(x, kernel_size=radius * 2 + 1, stride=1, padding=radius)

    zeros = torch.zeros_like(scores)
    max_mask = scores == max_pool(scores)
    for _ in range(2):
        supp_mask = max_pool(max_mask.float()) > 0
        supp_scores = torch.where(supp_mask, zeros, scores)
        new_max_mask = supp_scores == max_pool(supp_scores)
        max_mask = max_mask | (new_max_mask & ~supp_mask)
    return torch.where(max_mask, scores, zeros)


def sample_descriptors(desc: torch.Tensor, kx: torch.Tensor, ky: torch.Tensor, s: int = 8) -> torch.Tensor:
    """Bilinear sampling of (B, D, h, w) ``desc`` at keypoints (B, K) in pixels, with the reference's
    normalisation (grid ``(k - s/2 + 0.5) / (w*s - s/2 - 0.5) * 2 - 1``, ``align_corners=True``, zero
    padding), written as four gathers (ONNX Runtime's GridSample is slow on CPU). Returns (B, K, D), not
    normalised."""
    b, d, h, w = desc.shape
    u = (kx - s / 2 + 0.5) / (w * s - s / 2 - 0.5) * (w - 1)
    v = (ky - s / 2 + 0.5) / (h * s - s / 2 - 0.5) * (h - 1)
    u0, v0 = torch.floor(u), torch.floor(v)
    fu, fv = u - u0, v - v0
    flat = desc.reshape(b, d, h * w).transpose(1, 2)  # (B, hw, D)
    out = torch.zeros(b, kx.shape[1], d, dtype=desc.dtype, device=desc.device)
    for dy, wy in ((0, 1.0 - fv), (1, fv)):
        yy = v0 + dy
        in_y = (yy >= 0) & (yy <= h - 1)
        for dx, wx in ((0, 1.0 - fu), (1, fu)):
            xx = u0 + dx
            inside = in_y & (xx >= 0) & (xx <= w - 1)
            index = (yy.clamp(0, h - 1) * w + xx.clamp(0, w - 1)).to(torch.int64)
            tap = torch.gather(flat, 1, index.unsqueeze(-1).expand(b, index.shape[1], d))
            out = out + tap * (wy * wx * inside.to(desc.dtype)).unsqueeze(-1)
    return out


class SuperPointExtractor(nn.Module):
    """Sparse SuperPoint for export. Input ``image`` (B, 1, H, W) float32 grey in [0, 1], H, W >= 16.
    Outputs, best first along K (``config.top_k``):

    - ``keypoints`` (B, K, 2) float32 (x, y) input pixels; 0 where padded;
    - ``scores`` (B, K) float32 detector probability in (threshold, 1]; -1 where padded;
    - ``descriptors`` (B, K, D) float32, L2-normalised; 0 where padded.
    """

    def __init__(self, config: SuperPointConfig | None = None, net: SuperPoint | None = None) -> None:
        super().__init__()
        self.net = net if net is not None else SuperPoint(config)
        self.config = self.net.config

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c = self.config
        b, _, h_in, w_in = image.shape
        h, w = (h_in // 8) * 8, (w_in // 8) * 8
        x = image[:, :, :h, :w]  # a crop, not a resize: the pixels keep their coordinates
        logits, desc = self.net(x)
        scores = simple_nms(heatmap(logits), c.nms_radius)
        ys = torch.arange(h, dtype=torch.float32, device=image.device).reshape(1, 1, h, 1)
        xs = torch.arange(w, dtype=torch.float32, device=image.device).reshape(1, 1, 1, w)
        r = float(c.remove_borders)
        inner = (ys >= r) & (ys < h - r) & (xs >= r) & (xs < w - r)
        keep = (scores > c.keypoint_threshold) & inner
        score_map = torch.where(keep, scores, torch.full_like(scores, -1.0))
        flat = torch.cat([score_map.reshape(b, h * w), torch.full((b, c.top_k), -1.0, device=image.device)], 1)
        top, idx = torch.topk(flat, c.top_k, dim=1, largest=True, sorted=True)
        valid = top > 0
        idx = torch.where(valid, idx, torch.zeros_like(idx))
        row = torch.div(idx, w, rounding_mode="floor")
        kx = (idx - row * w).to(torch.float32)
        ky = row.to(torch.float32)
        d = F.normalize(sample_descriptors(desc, kx, ky), dim=-1)
        validf = valid.to(torch.float32)
        keypoints = torch.stack([kx, ky], dim=-1) * validf.unsqueeze(-1)
        return keypoints, torch.where(valid, top, torch.full_like(top, -1.0)), d * validf.unsqueeze(-1)
