# mypy: disable-error-code="import-not-found,import-untyped,misc,no-any-return"
"""Self-supervised SuperPoint training (DeTone et al. 2018): MagicPoint, homographic adaptation, joint training.

- ``magicpoint``: the detector alone on synthetic shapes (:mod:`.shapes`) with their known corners;
  labels are one class per 8 x 8 cell (the corner's position in the cell, a random one when a cell holds
  several) or 64 = "no corner" (the dustbin); loss: cross-entropy over the 65 classes.
- ``adaptation``: homographic adaptation on real images: the detector's heatmap averaged over N random
  homographies (warp, detect, warp back; the identity included), then NMS and the top keypoints become
  pseudo ground truth.
- ``joint``: pairs (image, image warped by a random homography, each with photometric noise): detector
  cross-entropy on both against the (warped) pseudo labels plus the paper's dense descriptor hinge loss over
  all cell pairs: cells correspond when the warped cell centre lies within 8 px; positive margin 1, negative
  margin 0.2, positive weight lambda_d = 250; descriptors L2-normalised.

The descriptor loss is the paper's mean over all (Hc Wc)^2 cell pairs. With that normalisation the paper's
weight lambda = 1e-4 leaves the descriptor term some 1e-5 of the detector term, so the encoder would learn
nothing for the descriptor; this recipe weighs it 1 (``lambda_loss``), as public re-implementations do.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from lab.models.definitions.superpoint import SuperPoint, heatmap, simple_nms
from lab.models.training.data import ImagePool
from lab.models.training.homography import (
    ADAPTATION,
    PAIRS,
    HomographyConfig,
    inside,
    photometric,
    sample_homography,
    warp_image,
    warp_points,
)
from lab.models.training.loop import LogFn, LossTrace, optimiser_step
from lab.models.training.shapes import render_shapes

F64 = np.ndarray


@dataclass(frozen=True)
class DescriptorLossConfig:
    positive_margin: float = 1.0
    negative_margin: float = 0.2
    lambda_d: float = 250.0
    lambda_loss: float = 1.0  # weight of the descriptor term (see the module docstring)
    radius: float = 8.0  # px: cells correspond when the warped centre is this close


def keypoints_to_labels(
    keypoints: Sequence[np.ndarray], shape: tuple[int, int], rng: np.random.Generator
) -> torch.Tensor:
    """Per image (N, 2) keypoints (x, y) px -> (B, H/8, W/8) int64 cell labels (0..63 position, 64 none)."""
    h, w = shape
    hc, wc = h // 8, w // 8
    labels = np.full((len(keypoints), hc, wc), 64, np.int64)
    for b, kp in enumerate(keypoints):
        if len(kp) == 0:
            continue
        p = np.round(np.asarray(kp, np.float64)).astype(np.int64)
        p = p[(p[:, 0] >= 0) & (p[:, 0] < wc * 8) & (p[:, 1] >= 0) & (p[:, 1] < hc * 8)]
        p = p[rng.permutation(len(p))]  # the last write wins: a random keypoint per cell
        labels[b, p[:, 1] // 8, p[:, 0] // 8] = (p[:, 1] % 8) * 8 + (p[:, 0] % 8)
    return torch.from_numpy(labels)


def detector_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    return F.cross_entropy(logits, labels)


def cell_centres(hc: int, wc: int) -> np.ndarray:
    ys, xs = np.mgrid[0:hc, 0:wc]
    return np.stack([xs * 8 + 3.5, ys * 8 + 3.5], -1).reshape(-1, 2).astype(np.float64)


def correspondence(homographies: Sequence[np.ndarray], hc: int, wc: int, radius: float = 8.0) -> torch.Tensor:
    """(B, Hc Wc, Hc Wc) float 1 where cell i of image 0, warped, lands within ``radius`` of cell j of image 1."""
    c = cell_centres(hc, wc)
    out = []
    for hom in homographies:
        w0 = warp_points(c, hom)
        d = np.linalg.norm(w0[:, None, :] - c[None, :, :], axis=-1)
        out.append(d <= radius)
    return torch.from_numpy(np.stack(out).astype(np.float32))


def descriptor_loss(
    desc0: torch.Tensor, desc1: torch.Tensor, s: torch.Tensor, cfg: DescriptorLossConfig = DescriptorLossConfig()
) -> torch.Tensor:
    """The paper's hinge loss. ``desc0``, ``desc1`` (B, D, Hc, Wc) raw; ``s`` (B, HcWc, HcWc) correspondence."""
    d0 = F.normalize(desc0.flatten(2), dim=1)
    d1 = F.normalize(desc1.flatten(2), dim=1)
    dot = torch.matmul(d0.transpose(1, 2), d1)  # (B, HcWc, HcWc)
    pos = cfg.lambda_d * s * torch.clamp(cfg.positive_margin - dot, min=0)
    neg = (1 - s) * torch.clamp(dot - cfg.negative_margin, min=0)
    return (pos + neg).mean()


def _to_tensor(images: Sequence[np.ndarray]) -> torch.Tensor:
    return torch.from_numpy(np.stack(images)[:, None].astype(np.float32))


# --------------------------------------------------------------------------------------------------
# MagicPoint
# --------------------------------------------------------------------------------------------------


def shapes_batch(
    rng: np.random.Generator, batch: int, shape: tuple[int, int], augment: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of synthetic images (B, 1, H, W) and their cell labels; half warped by a random homography
    and every image photometrically augmented when ``augment``."""
    images, kps = [], []
    for _ in range(batch):
        img, pts = render_shapes(rng, shape)
        if augment and rng.random() < 0.5:
            hom = sample_homography(rng, shape, PAIRS)
            img = warp_image(img, hom)
            pts = warp_points(pts, hom)  # type: ignore[assignment]  # cv2/numpy stubs
            pts = pts[inside(pts, shape)]
        if augment:
            img = photometric(rng, img)
        images.append(img)
        kps.append(pts)
    return _to_tensor(images), keypoints_to_labels(kps, shape, rng)


def train_magicpoint(
    net: SuperPoint,
    rng: np.random.Generator,
    *,
    steps: int,
    batch: int = 16,
    shape: tuple[int, int] = (128, 160),
    lr: float = 1e-3,
    log: LogFn | None = None,
    log_every: int = 25,
) -> dict[str, float]:
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    t0 = time.monotonic()
    trace = LossTrace()
    for step in range(1, steps + 1):
        x, y = shapes_batch(rng, batch, shape)
        logits, _ = net(x)
        loss_v = optimiser_step(opt, detector_loss(logits, y))
        ema = trace.add(loss_v)
        if log is not None and (step % log_every == 0 or step == steps):
            log(
                {
                    "stage": "magicpoint",
                    "step": step,
                    "loss": loss_v,
                    "loss_ema": ema,
                    "elapsed_s": time.monotonic() - t0,
                }
            )
    return trace.summary(time.monotonic() - t0)


# --------------------------------------------------------------------------------------------------
# Homographic adaptation
# --------------------------------------------------------------------------------------------------


@torch.no_grad()
def adapted_heatmap(
    net: SuperPoint,
    image: np.ndarray,
    rng: np.random.Generator,
    num_homographies: int = 32,
    config: HomographyConfig = ADAPTATION,
    chunk: int = 16,
) -> np.ndarray:
    """The detector's probability map of ``image`` (H, W) averaged over ``num_homographies`` views
    (the first is the identity)."""
    net.eval()
    h, w = image.shape
    homs = [np.eye(3)] + [sample_homography(rng, (h, w), config) for _ in range(num_homographies - 1)]
    warped = [image if i == 0 else warp_image(image, hm) for i, hm in enumerate(homs)]
    probs: list[np.ndarray] = []
    for i in range(0, len(warped), chunk):
        logits, _ = net(_to_tensor(warped[i : i + chunk]))
        probs.extend(heatmap(logits)[:, 0].numpy())
    total = np.zeros((h, w), np.float32)
    count = np.zeros((h, w), np.float32)
    ones = np.ones((h, w), np.float32)
    for hm, prob in zip(homs, probs, strict=True):
        inv = np.linalg.inv(hm)
        back = cv2.warpPerspective(prob, inv, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
        # the valid area, eroded a little: warped borders hold no real detections
        cover = cv2.warpPerspective(ones, inv, (w, h), flags=cv2.INTER_NEAREST, borderValue=0)
        cover = cv2.erode(cover, np.ones((5, 5), np.uint8)) if hm is not homs[0] else cover
        total += back * cover
        count += cover
    return total / np.maximum(count, 1.0)


def heatmap_keypoints(
    prob: np.ndarray, *, nms_radius: int = 4, threshold: float = 0.015, top_k: int = 300, border: int = 4
) -> np.ndarray:
    """(H, W) probability -> (K, 2) float (x, y) keypoints: NMS, threshold, border removal, best ``top_k``."""
    t = torch.from_numpy(np.ascontiguousarray(prob, dtype=np.float32))[None, None]
    s = simple_nms(t, nms_radius)[0, 0].numpy()
    h, w = s.shape
    s[:border] = 0
    s[h - border :] = 0
    s[:, :border] = 0
    s[:, w - border :] = 0
    ys, xs = np.nonzero(s > threshold)
    vals = s[ys, xs]
    order = np.lexsort((xs, ys, -vals))[:top_k]  # best first; ties by position (deterministic)
    return np.stack([xs[order], ys[order]], 1).astype(np.float32)


def homographic_adaptation(
    net: SuperPoint,
    pool: ImagePool,
    rng: np.random.Generator,
    *,
    images: int,
    shape: tuple[int, int] = (240, 320),
    num_homographies: int = 32,
    threshold: float = 0.015,
    top_k: int = 300,
    log: LogFn | None = None,
    log_every: int = 20,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``images`` random crops of ``pool`` with their pseudo-ground-truth keypoints."""
    out = []
    t0 = time.monotonic()
    for i in range(1, images + 1):
        crop = pool.crop(rng, shape)
        prob = adapted_heatmap(net, crop, rng, num_homographies)
        kps = heatmap_keypoints(prob, threshold=threshold, top_k=top_k)
        out.append((crop, kps))
        if log is not None and (i % log_every == 0 or i == images):
            mean_k = float(np.mean([len(k) for _, k in out]))
            log({"stage": "adaptation", "step": i, "keypoints_mean": mean_k, "elapsed_s": time.monotonic() - t0})
    return out


# --------------------------------------------------------------------------------------------------
# Joint training
# --------------------------------------------------------------------------------------------------


def pair_batch(
    rng: np.random.Generator, labelled: Sequence[tuple[np.ndarray, np.ndarray]], batch: int, augment: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, list[np.ndarray]]:
    """(x0, x1, labels0, labels1, homographies) for ``batch`` random labelled images and their warps."""
    im0, im1, kp0, kp1, homs = [], [], [], [], []
    shape = labelled[0][0].shape
    for _ in range(batch):
        img, kps = labelled[int(rng.integers(0, len(labelled)))]
        hom = sample_homography(rng, shape, PAIRS)
        warped = warp_image(img, hom)
        wk = warp_points(kps, hom)
        wk = wk[inside(wk, shape)]
        im0.append(photometric(rng, img) if augment else img)
        im1.append(photometric(rng, warped) if augment else warped)
        kp0.append(kps)
        kp1.append(wk)
        homs.append(hom)
    return (
        _to_tensor(im0),
        _to_tensor(im1),
        keypoints_to_labels(kp0, shape, rng),
        keypoints_to_labels(kp1, shape, rng),
        homs,
    )


def joint_loss(
    net: SuperPoint,
    batch: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, list[np.ndarray]],
    cfg: DescriptorLossConfig = DescriptorLossConfig(),
) -> tuple[torch.Tensor, dict[str, float]]:
    x0, x1, y0, y1, homs = batch
    logits0, desc0 = net(x0)
    logits1, desc1 = net(x1)
    det = detector_loss(logits0, y0) + detector_loss(logits1, y1)
    s = correspondence(homs, desc0.shape[2], desc0.shape[3], cfg.radius)
    desc = descriptor_loss(desc0, desc1, s, cfg)
    total = det + cfg.lambda_loss * desc
    return total, {"loss": float(total.detach()), "detector": float(det.detach()), "descriptor": float(desc.detach())}


def train_joint(
    net: SuperPoint,
    labelled: Sequence[tuple[np.ndarray, np.ndarray]],
    rng: np.random.Generator,
    *,
    steps: int,
    batch: int = 2,
    lr: float = 1e-3,
    cfg: DescriptorLossConfig = DescriptorLossConfig(),
    log: LogFn | None = None,
    log_every: int = 10,
) -> dict[str, float]:
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    t0 = time.monotonic()
    parts: dict[str, float] = {}
    for step in range(1, steps + 1):
        loss, parts = joint_loss(net, pair_batch(rng, labelled, batch), cfg)
        optimiser_step(opt, loss)
        if log is not None and (step % log_every == 0 or step == steps):
            log({"stage": "joint", "step": step, **parts, "elapsed_s": time.monotonic() - t0})
    return {**parts, "seconds": time.monotonic() - t0}
