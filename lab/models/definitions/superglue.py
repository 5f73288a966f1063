# mypy: disable-error-code="import-not-found,import-untyped,misc,no-any-return"
"""SuperGlue (Sarlin, DeTone, Malisiewicz, Rabinovich, CVPR 2020), written for ONNX export and training.

Imported only by the export, conversion and training commands and the parity tests (needs torch).

Architecture as the paper and the reference code:

- keypoint encoder: an MLP on the normalised (x, y, score), 3 -> 32 -> 64 -> 128 -> 256 -> D (Conv1d + BN +
  ReLU, last bias 0), added to the descriptor; keypoints normalised as (k - size/2) / (0.7 max(W, H));
- attentional GNN: alternating self/cross layers, 4 heads, message MLP [2D, 2D, D] with residual update;
- final projection D -> D; scores = <f0, f1> / sqrt(D); one learnable dustbin score (init 1.0);
- log-domain Sinkhorn over the dustbin-augmented score matrix, then mutual nearest neighbours.

Module and parameter names are the reference release's (``kenc.encoder.*``, ``gnn.layers.N.attn.*``,
``final_proj``, ``bin_score``), so a licensed ``superglue_*.pth`` loads after
:func:`lab.models.convert.superglue_state_dict` has checked it. The head split follows the
reference (``view(B, D/heads, heads, N)``: channel = dim * heads + head), which the weights depend on.

Made for export: keypoint counts are dynamic on both sides (no padding, no mask); the Sinkhorn loop is
unrolled (``sinkhorn_iterations`` fixed at export); the graph outputs the mutual matches with their
scores and leaves the threshold (0.2 in the paper) to the runtime, so it can change without re-export.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field

import torch
from torch import nn


@dataclass(frozen=True)
class SuperGlueConfig:
    """Default configuration: the paper's (outdoor/indoor reference) values."""

    descriptor_dim: int = 256  # D: must equal the extractor's descriptor size
    keypoint_encoder: tuple[int, ...] = (32, 64, 128, 256)  # hidden widths of the (x, y, score) MLP
    gnn_layers: int = 9  # self/cross pairs (the paper: 9; the seed reports L = 7)
    num_heads: int = 4
    sinkhorn_iterations: int = 100  # unrolled into the exported graph (20 in the reference demos)
    match_threshold: float = 0.2  # applied by the runtime on mscores0
    layer_names: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "layer_names", ("self", "cross") * self.gnn_layers)

    def to_dict(self) -> dict[str, object]:
        d = asdict(self)
        d.pop("layer_names")
        d["keypoint_encoder"] = list(self.keypoint_encoder)
        return d


PRESETS: dict[str, SuperGlueConfig] = {
    "full": SuperGlueConfig(),  # the paper's: 9 self/cross pairs on 256-D descriptors (12 M parameters)
    "seed": SuperGlueConfig(gnn_layers=7),  # the seed paper's L = 7
    # For the "small" SuperPoint (128-D): 3 pairs, 20 Sinkhorn steps; small enough for gangue train on 2 cores.
    "small": SuperGlueConfig(descriptor_dim=128, keypoint_encoder=(32, 64, 128), gnn_layers=3, sinkhorn_iterations=20),
}


def superglue_config(preset: str) -> SuperGlueConfig:
    try:
        return PRESETS[preset]
    except KeyError:
        raise ValueError(f"unknown SuperGlue preset {preset!r}; valid: {', '.join(sorted(PRESETS))}") from None


def MLP(channels: list[int], do_bn: bool = True) -> nn.Sequential:  # the reference's name
    n = len(channels)
    layers: list[nn.Module] = []
    for i in range(1, n):
        layers.append(nn.Conv1d(channels[i - 1], channels[i], kernel_size=1, bias=True))
        if i < n - 1:
            if do_bn:
                layers.append(nn.BatchNorm1d(channels[i]))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def normalize_keypoints(kpts: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """(B, N, 2) pixels, (B, 2) image (W, H) -> (k - size/2) / (0.7 max(W, H))."""
    center = size.unsqueeze(1) / 2
    scaling = size.max(dim=1, keepdim=True).values.unsqueeze(1) * 0.7
    return (kpts - center) / scaling


class KeypointEncoder(nn.Module):
    def __init__(self, feature_dim: int, layers: list[int]) -> None:
        super().__init__()
        self.encoder = MLP([3, *layers, feature_dim])
        nn.init.constant_(self.encoder[-1].bias, 0.0)

    def forward(self, kpts: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        return self.encoder(torch.cat([kpts.transpose(1, 2), scores.unsqueeze(1)], dim=1))


def attention(query: torch.Tensor, key: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """(B, d, h, N) each -> (B, d, h, N); plain MatMul/Softmax (exports with dynamic N)."""
    dim = query.shape[1]
    q = query.permute(0, 2, 3, 1)  # (B, h, N, d)
    k = key.permute(0, 2, 1, 3)  # (B, h, d, M)
    scores = torch.matmul(q, k) / dim**0.5  # (B, h, N, M)
    prob = torch.softmax(scores, dim=-1)
    v = value.permute(0, 2, 3, 1)  # (B, h, M, d)
    return torch.matmul(prob, v).permute(0, 3, 1, 2)  # (B, d, h, N)


class MultiHeadedAttention(nn.Module):
    def __init__(self, num_heads: int, d_model: int) -> None:
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"descriptor_dim {d_model} is not a multiple of num_heads {num_heads}")
        self.dim = d_model // num_heads
        self.num_heads = num_heads
        self.merge = nn.Conv1d(d_model, d_model, kernel_size=1)
        self.proj = nn.ModuleList([copy.deepcopy(self.merge) for _ in range(3)])

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        b = query.shape[0]
        q, k, v = (
            layer(x).reshape(b, self.dim, self.num_heads, -1)
            for layer, x in zip(self.proj, (query, key, value), strict=True)
        )
        x = attention(q, k, v)
        return self.merge(x.reshape(b, self.dim * self.num_heads, -1))


class AttentionalPropagation(nn.Module):
    def __init__(self, feature_dim: int, num_heads: int) -> None:
        super().__init__()
        self.attn = MultiHeadedAttention(num_heads, feature_dim)
        self.mlp = MLP([feature_dim * 2, feature_dim * 2, feature_dim])
        nn.init.constant_(self.mlp[-1].bias, 0.0)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([x, self.attn(x, source, source)], dim=1))


class AttentionalGNN(nn.Module):
    def __init__(self, feature_dim: int, layer_names: tuple[str, ...], num_heads: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList([AttentionalPropagation(feature_dim, num_heads) for _ in layer_names])
        self.names = layer_names

    def forward(self, desc0: torch.Tensor, desc1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for layer, name in zip(self.layers, self.names, strict=True):
            src0, src1 = (desc1, desc0) if name == "cross" else (desc0, desc1)
            delta0, delta1 = layer(desc0, src0), layer(desc1, src1)
            desc0, desc1 = desc0 + delta0, desc1 + delta1
        return desc0, desc1


def log_optimal_transport(scores: torch.Tensor, alpha: torch.Tensor, iters: int) -> torch.Tensor:
    """The reference's dustbin-augmented log-domain Sinkhorn: (B, M, N) -> (B, M+1, N+1) log assignment,
    scaled so that a confident match scores about log(1) = 0."""
    b, m, n = scores.shape
    ms = torch.ones((), dtype=scores.dtype, device=scores.device) * m
    ns = torch.ones((), dtype=scores.dtype, device=scores.device) * n
    bins0 = alpha.expand(b, m, 1)
    bins1 = alpha.expand(b, 1, n)
    corner = alpha.expand(b, 1, 1)
    couplings = torch.cat([torch.cat([scores, bins0], -1), torch.cat([bins1, corner], -1)], 1)
    norm = -(ms + ns).log()
    log_mu = torch.cat([norm.expand(m), (ns.log() + norm).reshape(1)])
    log_nu = torch.cat([norm.expand(n), (ms.log() + norm).reshape(1)])
    log_mu, log_nu = log_mu[None].expand(b, -1), log_nu[None].expand(b, -1)
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(couplings + v.unsqueeze(1), dim=2)
        v = log_nu - torch.logsumexp(couplings + u.unsqueeze(2), dim=1)
    return couplings + u.unsqueeze(2) + v.unsqueeze(1) - norm


class SuperGlue(nn.Module):
    """Graph inputs: ``kpts0`` (B, M, 2), ``kpts1`` (B, N, 2) pixels; ``desc0`` (B, M, D), ``desc1`` (B, N, D)
    L2-normalised; ``size0``, ``size1`` (B, 2) image (W, H); ``scores0`` (B, M), ``scores1`` (B, N) detector
    scores. Outputs ``matches0`` (B, M) int64 index of the mutual match in image 1 or -1, and ``mscores0``
    (B, M) its probability (0 without a mutual match)."""

    def __init__(self, config: SuperGlueConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or SuperGlueConfig()
        self.kenc = KeypointEncoder(c.descriptor_dim, list(c.keypoint_encoder))
        self.gnn = AttentionalGNN(c.descriptor_dim, c.layer_names, c.num_heads)
        self.final_proj = nn.Conv1d(c.descriptor_dim, c.descriptor_dim, kernel_size=1, bias=True)
        self.register_parameter("bin_score", nn.Parameter(torch.tensor(1.0)))

    def log_assignment(
        self,
        kpts0: torch.Tensor,
        kpts1: torch.Tensor,
        desc0: torch.Tensor,
        desc1: torch.Tensor,
        size0: torch.Tensor,
        size1: torch.Tensor,
        scores0: torch.Tensor,
        scores1: torch.Tensor,
    ) -> torch.Tensor:
        """(B, M+1, N+1) log assignment including the dustbins (what the training loss reads)."""
        d0 = desc0.transpose(1, 2) + self.kenc(normalize_keypoints(kpts0, size0), scores0)
        d1 = desc1.transpose(1, 2) + self.kenc(normalize_keypoints(kpts1, size1), scores1)
        d0, d1 = self.gnn(d0, d1)
        m0, m1 = self.final_proj(d0), self.final_proj(d1)
        scores = torch.matmul(m0.transpose(1, 2), m1) / self.config.descriptor_dim**0.5
        return log_optimal_transport(scores, self.bin_score, self.config.sinkhorn_iterations)

    def forward(
        self,
        kpts0: torch.Tensor,
        kpts1: torch.Tensor,
        desc0: torch.Tensor,
        desc1: torch.Tensor,
        size0: torch.Tensor,
        size1: torch.Tensor,
        scores0: torch.Tensor,
        scores1: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.log_assignment(kpts0, kpts1, desc0, desc1, size0, size1, scores0, scores1)[:, :-1, :-1]
        max0, idx0 = z.max(dim=2)
        idx1 = z.max(dim=1).indices
        arange0 = torch.arange(z.shape[1], device=z.device).unsqueeze(0)
        mutual0 = arange0 == torch.gather(idx1, 1, idx0)
        mscores0 = torch.where(mutual0, max0.exp(), torch.zeros_like(max0))
        matches0 = torch.where(mutual0, idx0, torch.full_like(idx0, -1))
        return matches0, mscores0
