# mypy: disable-error-code="import-not-found,import-untyped,misc,no-any-return"
"""SuperGlue training on synthetic homography pairs (Sarlin et al. 2020, section 5.1), and the evaluation.

A frozen, trained SuperPoint (:class:`SuperPointExtractor`, fixed top-K) extracts keypoints from an image
crop and from the crop warped by a random homography (each with photometric noise). Ground truth:
keypoint i of image 0 matches j of image 1 when each is the other's nearest by reprojection error (image 0
keypoints projected into image 1) and that error is below 3 px; a keypoint whose nearest reprojection is
farther than 5 px, or that projects outside the other image, belongs to the dustbin; 3-5 px are ignored.
Loss: negative log-likelihood of the dustbin-augmented assignment, the mean over the ground-truth entries.
Batches hold pairs with equal keypoint counts (the smallest valid count of the batch; padding dropped).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import torch

from lab.models.definitions.superglue import SuperGlue
from lab.models.definitions.superpoint import SuperPointExtractor
from lab.models.training.data import ImagePool
from lab.models.training.homography import PAIRS, inside, photometric, sample_homography, warp_image, warp_points
from lab.models.training.loop import LogFn, LossTrace, optimiser_step

MATCH_PX = 3.0
UNMATCHED_PX = 5.0
IGNORE = -2  # neither matched nor dustbin
DUSTBIN = -1


def ground_truth(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    homography: np.ndarray,
    shape0: tuple[int, int],
    shape1: tuple[int, int],
    match_px: float = MATCH_PX,
    unmatched_px: float = UNMATCHED_PX,
) -> tuple[np.ndarray, np.ndarray]:
    """(M,) and (N,) int64: the index of the match in the other image, DUSTBIN (-1) or IGNORE (-2).
    ``homography`` maps image-0 pixels to image-1 pixels; shapes are (H, W)."""
    m, n = len(kpts0), len(kpts1)
    m0 = np.full(m, IGNORE, np.int64)
    m1 = np.full(n, IGNORE, np.int64)
    if m == 0 or n == 0:
        m0[:] = DUSTBIN
        m1[:] = DUSTBIN
        return m0, m1
    p01 = warp_points(kpts0, homography)
    p10 = warp_points(kpts1, np.linalg.inv(homography))
    err = np.linalg.norm(p01[:, None, :] - np.asarray(kpts1, np.float64)[None, :, :], axis=-1)  # (M, N) in image 1
    nn0 = err.argmin(1)
    nn1 = err.argmin(0)
    min0 = err[np.arange(m), nn0]
    min1 = err[nn1, np.arange(n)]
    mutual = nn1[nn0] == np.arange(m)
    matched = mutual & (min0 < match_px)
    m0[matched] = nn0[matched]
    m1[nn0[matched]] = np.nonzero(matched)[0]
    out0 = ~inside(p01, shape1)
    out1 = ~inside(p10, shape0)
    m0[(m0 == IGNORE) & ((min0 > unmatched_px) | out0)] = DUSTBIN
    m1[(m1 == IGNORE) & ((min1 > unmatched_px) | out1)] = DUSTBIN
    return m0, m1


def nll_loss(log_assignment: torch.Tensor, m0: torch.Tensor, m1: torch.Tensor) -> torch.Tensor:
    """Mean negative log-likelihood over the ground-truth entries. ``log_assignment`` (B, M+1, N+1);
    ``m0`` (B, M), ``m1`` (B, N) from :func:`ground_truth`."""
    b, mp1, np1 = log_assignment.shape
    m, n = mp1 - 1, np1 - 1
    terms = []
    rows = torch.arange(m).unsqueeze(0).expand(b, m)
    bidx = torch.arange(b).unsqueeze(1)
    match = m0 >= 0
    if bool(match.any()):
        terms.append(log_assignment[bidx.expand(b, m)[match], rows[match], m0[match]])
    bin0 = m0 == DUSTBIN
    if bool(bin0.any()):
        terms.append(log_assignment[bidx.expand(b, m)[bin0], rows[bin0], torch.full_like(rows[bin0], n)])
    cols = torch.arange(n).unsqueeze(0).expand(b, n)
    bin1 = m1 == DUSTBIN
    if bool(bin1.any()):
        terms.append(log_assignment[bidx.expand(b, n)[bin1], torch.full_like(cols[bin1], m), cols[bin1]])
    if not terms:
        return log_assignment.sum() * 0.0
    return -torch.cat(terms).mean()


@torch.no_grad()
def extract(
    extractor: SuperPointExtractor, images: Sequence[np.ndarray]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """Keypoints, scores, descriptors of ``images`` cut to the smallest valid keypoint count K of the batch."""
    extractor.eval()
    x = torch.from_numpy(np.stack(images)[:, None].astype(np.float32))
    kpts, scores, desc = extractor(x)
    k = int((scores > 0).sum(1).min())
    return kpts[:, :k], scores[:, :k], desc[:, :k], k


def sample_pairs(
    rng: np.random.Generator, pool: ImagePool, batch: int, shape: tuple[int, int], augment: bool = True
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    im0, im1, homs = [], [], []
    for _ in range(batch):
        crop = pool.crop(rng, shape)
        hom = sample_homography(rng, shape, PAIRS)
        warped = warp_image(crop, hom)
        im0.append(photometric(rng, crop) if augment else crop)
        im1.append(photometric(rng, warped) if augment else warped)
        homs.append(hom)
    return im0, im1, homs


def pair_inputs(
    extractor: SuperPointExtractor,
    im0: Sequence[np.ndarray],
    im1: Sequence[np.ndarray],
    homs: Sequence[np.ndarray],
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor] | None:
    """SuperGlue inputs and ground truth for a batch of pairs, or None when a pair has under 16 keypoints."""
    k0, s0, d0, n0 = extract(extractor, im0)
    k1, s1, d1, n1 = extract(extractor, im1)
    k = min(n0, n1)
    if k < 16:
        return None
    k0, s0, d0, k1, s1, d1 = k0[:, :k], s0[:, :k], d0[:, :k], k1[:, :k], s1[:, :k], d1[:, :k]
    h, w = im0[0].shape
    gts = [ground_truth(k0[i].numpy(), k1[i].numpy(), homs[i], (h, w), im1[i].shape[:2]) for i in range(len(homs))]
    m0 = torch.from_numpy(np.stack([g[0] for g in gts]))
    m1 = torch.from_numpy(np.stack([g[1] for g in gts]))
    size = torch.tensor([[w, h]] * len(homs), dtype=torch.float32)
    inputs = {
        "kpts0": k0, "kpts1": k1, "desc0": d0, "desc1": d1,
        "size0": size, "size1": size, "scores0": s0, "scores1": s1,
    }  # fmt: skip
    return inputs, m0, m1


def train_superglue(
    sg: SuperGlue,
    extractor: SuperPointExtractor,
    pool: ImagePool,
    rng: np.random.Generator,
    *,
    steps: int,
    batch: int = 1,
    shape: tuple[int, int] = (240, 320),
    lr: float = 1e-4,
    log: LogFn | None = None,
    log_every: int = 10,
) -> dict[str, float]:
    sg.train()
    for p in extractor.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(sg.parameters(), lr=lr)
    t0 = time.monotonic()
    trace = LossTrace()
    step = 0
    skipped = 0
    while step < steps:
        got = pair_inputs(extractor, *sample_pairs(rng, pool, batch, shape))
        if got is None:
            skipped += 1
            if skipped > 10 * steps + 100:
                raise RuntimeError("SuperGlue training: the extractor finds too few keypoints on the training crops")
            continue
        inputs, m0, m1 = got
        loss_v = optimiser_step(opt, nll_loss(sg.log_assignment(**inputs), m0, m1))
        step += 1
        ema = trace.add(loss_v)
        if log is not None and (step % log_every == 0 or step == steps):
            log({
                "stage": "superglue", "step": step, "loss": loss_v, "loss_ema": ema,
                "keypoints": int(inputs["kpts0"].shape[1]), "gt_matches": int((m0 >= 0).sum()),
                "elapsed_s": time.monotonic() - t0,
            })  # fmt: skip
    return trace.summary(time.monotonic() - t0)


@torch.no_grad()
def evaluate(
    extractor: SuperPointExtractor,
    sg: SuperGlue | None,
    pool: ImagePool,
    rng: np.random.Generator,
    *,
    pairs: int = 20,
    shape: tuple[int, int] = (240, 320),
    match_threshold: float = 0.2,
) -> dict[str, float]:
    """On ``pairs`` held-out homography pairs: detector repeatability at 3 px; SuperGlue (and, for reference,
    mutual-nearest-neighbour descriptor) match precision and recall against the ground truth."""
    rep_num = rep_den = 0.0
    tot = {"sg": [0, 0], "nn": [0, 0]}  # correct, predicted
    gt_total = 0
    kp_total = 0
    if sg is not None:
        sg.eval()
    for _ in range(pairs):
        im0, im1, homs = sample_pairs(rng, pool, 1, shape)
        got = pair_inputs(extractor, im0, im1, homs)
        if got is None:
            continue
        inputs, m0t, _ = got
        k0, k1 = inputs["kpts0"][0].numpy(), inputs["kpts1"][0].numpy()
        hom = homs[0]
        kp_total += len(k0)
        p01 = warp_points(k0, hom)
        p10 = warp_points(k1, np.linalg.inv(hom))
        in0, in1 = inside(p01, shape), inside(p10, shape)
        d01 = np.linalg.norm(p01[:, None] - k1[None], axis=-1)
        rep_num += float((d01.min(1)[in0] <= MATCH_PX).sum() + (d01.min(0)[in1] <= MATCH_PX).sum())
        rep_den += float(in0.sum() + in1.sum())
        m0 = m0t[0].numpy()
        gt_total += int((m0 >= 0).sum())

        def score(
            matches: np.ndarray, key: str, p01: np.ndarray = p01, k1: np.ndarray = k1, m0: np.ndarray = m0
        ) -> None:
            sel = np.nonzero(matches >= 0)[0]
            err = np.linalg.norm(p01[sel] - k1[matches[sel]], axis=-1)
            tot[key][0] += int((err < MATCH_PX).sum())
            tot[key][1] += len(sel)

        d0, d1 = inputs["desc0"][0], inputs["desc1"][0]
        sim = (d0 @ d1.T).numpy()
        nn01, nn10 = sim.argmax(1), sim.argmax(0)
        mutual = np.where(nn10[nn01] == np.arange(len(nn01)), nn01, -1)
        score(mutual, "nn")
        if sg is not None:
            matches0, mscores0 = sg(**inputs)
            mt = matches0[0].numpy().copy()
            mt[mscores0[0].numpy() < match_threshold] = -1
            score(mt, "sg")
    out = {
        "pairs": float(pairs),
        "keypoints_mean": kp_total / max(pairs, 1),
        "repeatability_3px": rep_num / max(rep_den, 1.0),
        "gt_matches_mean": gt_total / max(pairs, 1),
        "nn_precision": tot["nn"][0] / max(tot["nn"][1], 1),
        "nn_recall": tot["nn"][0] / max(gt_total, 1),
    }
    if sg is not None:
        out["superglue_precision"] = tot["sg"][0] / max(tot["sg"][1], 1)
        out["superglue_recall"] = tot["sg"][0] / max(gt_total, 1)
    return out
