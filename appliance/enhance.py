"""Improved MSRCR image enhancement (the seed's IMSRCR, section "Improved MSRCR algorithm").

Both recognition and sorting images are enhanced before keypoint detection. The pipeline:

1. MSRCR (Jobson et al. 1997, with the constants everybody uses):

   * multi-scale retinex ``R = sum_i w_i [log(I+1) - log(G_sigma_i * I + 1)]`` (natural log, per channel);
   * colour restoration ``C = beta_c [log(alpha (I+1)) - log(sum_channels (I+1))]``;
   * ``I_retinex = G (R C + b)``. For a grey image ``C`` is the constant ``beta_c log(alpha)``.

   The ``+1`` keeps every log finite on black pixels. ``G`` and ``b`` are an affine map, so they cancel
   exactly under the min-max normalisation of Eq. 1; they only show in the raw ``retinex()`` output and
   are kept for fidelity to the usual formulation.

2. ``msrcr()``, the plain baseline as usually implemented: per channel, clip the 1 % / 99 % tails of
   ``I_retinex`` and stretch the rest linearly to 0..255.

3. ``improved_msrcr()``, the seed's variant, on the whole image (all channels together, no tail clipping):

   * Eq. 1 ``Iout1 = (I_retinex - min) / (max - min) (Hclip - Lclip) + Lclip``;
   * Eq. 2 ``r^gamma``, applied to ``r = (Iout1 - Lclip) / (Hclip - Lclip)``, i.e. the Eq.-1-normalised
     retinex in [0, 1]. ``I_retinex`` itself is signed (``R`` is a log ratio, ``C`` can be negative), and a
     non-integer power of a negative number is undefined, so the power law can only act on a non-negative
     version of it; the normalised one is the one the paper already computes, and on [0, 1] the power law
     keeps 0 and 1 fixed, which is what the paper's description of gamma ("values more concentrated /
     dispersed") assumes;
   * Eq. 3 ``Iout2`` = Eq. 1 applied to ``r^gamma``. Because ``r`` spans exactly [0, 1], so does
     ``r^gamma``: Eq. 3 is then the identity up to scaling. It is computed anyway, not special-cased;
   * Eq. 4 ``Iout = a^beta`` with ``a = (Iout2 - Lclip) / (Hclip - Lclip)`` in [0, 1] and, per pixel and
     channel, ``beta = Iout1 / max(Iout1)``; the result in [0, 1] is mapped to ``[Lclip, Hclip]``.

   With the defaults (Lclip 0) this is the closed-form tone curve ``Iout = r^(gamma r)`` of the normalised
   retinex ``r``. Read literally, Eq. 4 is not monotonic: the curve falls from 1 at ``r = 0`` (``0^0 = 1``)
   to ``exp(-gamma / e)`` at ``r = 1/e`` and rises back to 1 at ``r = 1``. So the output never goes below
   ``255 exp(-gamma/e)`` (58 at gamma 4) and retinex tones below ``r = 1/e`` are inverted. On 10 of the 12
   scikit-image photos below that is under 15 % of the pixels (median r 0.58-0.87); on brick (54 %) and
   hubble_deep_field (86 %) it is most of the image. That is the paper's equation, implemented as written.

   ``improved_clip_percent`` (default 0, the paper) clips tails before Eq. 1 the way plain MSRCR does.

gamma defaults to 4, chosen by measurement on the scikit-image photos (astronaut, coffee, chelsea, rocket,
gravel, brick, camera, grass, retina, hubble_deep_field, coins, moon) at 455x360, gamma 1-6:

* mean SSIM against the original peaks at gamma 4.5 (0.775; 0.770 at 4; plain MSRCR 0.688);
* mean PSNR rises to gamma 5 (18.1 dB; 16.1 dB at 4; plain MSRCR 11.4 dB);
* ORB keypoints on each photo darkened to 0.3x plus a 0-40 grey-level ramp, against the raw darkened photo:
  median gain 4.2x at gamma 4, and 4 is the largest gamma at which no photo loses keypoints (the worst
  drops to 0.99x at 4.5, 0.84x at 6). Gamma 2 or less washes the image out (mean grey over 160) and loses
  keypoints.

With ``improved_clip_percent=1`` the keypoint gain at gamma 4 rises to a median 22x (worst 2.2x; plain MSRCR
7.1x, worst 1.3x) but SSIM falls to 0.68 and PSNR to 14.9 dB.

Speed: the large surrounds are blurred on a reduced copy (downscaled with INTER_AREA so the blur sigma is
at most ``max_blur_sigma`` px there, blurred, logged, accumulated coarse to fine and upscaled once with
INTER_LINEAR); everything is float32 and whole-array cv2/numpy, with no per-pixel Python.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from appliance.base.errors import GangueError
from appliance.base.settings import setting

_BORDER = cv2.BORDER_REFLECT  # the same edge rule at every scale, so the reduced blur matches the full one
# A retinex range below this many units of G beta_c (roughly units of R, a log ratio) is float32 rounding on
# a flat image (measured <= 3e-6), not content: a one-grey-level step (200 -> 201) already spans 2e-2.
# Stretching rounding noise to 0..255 would fabricate texture, so flat images come back unchanged.
_FLAT_R = 1e-4


@dataclass(frozen=True)
class MsrcrSettings:
    """Enhancement parameters. The defaults are the configuration the appliance runs with:

    MSRCR constants as in Jobson et al. and most implementations (surrounds 15/80/250 px for fine, medium
    and coarse detail, equal weights, G 5, b 25, alpha 125, beta 46, 1 %/99 % clip for the plain baseline),
    the seed's Lclip 0 / Hclip 255, and gamma 4 (measured, see the module doc).
    """

    # Multi-scale retinex: three surrounds, equally weighted.
    sigmas: tuple[float, ...] = setting((15.0, 80.0, 250.0), doc="Gaussian surround sigmas of the retinex scales, px")
    weights: tuple[float, ...] = setting((1 / 3, 1 / 3, 1 / 3), doc="Weight of each scale (one per sigma)")
    # G (R C + b): an affine map, so both cancel under Eq. 1; kept so retinex() is the textbook I_retinex.
    gain: float = setting(5.0, doc="G in G (R C + b); cancels under the Eq. 1 normalisation", min=1e-6)
    offset: float = setting(25.0, doc="b in G (R C + b); cancels under the Eq. 1 normalisation")
    # Colour restoration C = beta_c [log(alpha I) - log(sum_c I)].
    alpha: float = setting(125.0, doc="Colour restoration: alpha in log(alpha I) - log(sum_c I)", min=1e-6)
    beta_c: float = setting(46.0, doc="Colour restoration gain beta", min=1e-6)
    # The seed's improvement (Eqs. 1-4).
    gamma: float = setting(4.0, doc="Eq. 2 power-law exponent (chosen by measurement, see module doc)", min=1e-3)
    lclip: float = setting(0.0, doc="Eq. 1 lower grey limit Lclip (the seed uses 0)", min=0, max=255)
    hclip: float = setting(255.0, doc="Eq. 1 upper grey limit Hclip (the seed uses 255)", min=0, max=255)
    improved_clip_percent: float = setting(
        0.0, doc="Improved MSRCR: tail percent clipped before Eq. 1 (0 = the paper's raw min/max)", min=0, max=49
    )
    # Eq. 4 as written, out = r ** (gamma * r), falls and rises again below r = 1/e: the darkest tones
    # (coal!) would come out bright. Flooring beta at 1/e keeps the mapping monotonic; 0 = the paper as written.
    beta_floor: float = setting(
        1 / math.e, doc="Lower bound of the per-pixel exponent beta of Eq. 4 (0 = as written)", min=0, max=1
    )
    # Plain MSRCR baseline only.
    clip_percent: float = setting(1.0, doc="Plain MSRCR: tail percent clipped per channel at each end", min=0, max=49)
    # Speed: 'reduced' is ~70x faster than 'full' at 455x360 and within 1 grey level of it (tested).
    blur: Literal["reduced", "full"] = setting(
        "reduced", doc="Surround blur: on a reduced copy (fast) or at full resolution (reference, slow)"
    )
    max_blur_sigma: float = setting(
        5.0, doc="Reduced blur: downscale until the sigma is at most this many px (5: <1 grey level error)", min=1
    )

    def __post_init__(self) -> None:
        # Built directly (CLI, tests) as well as from YAML, so check what `settings.build` would.
        if not self.sigmas or len(self.sigmas) != len(self.weights):
            raise GangueError(f"MsrcrSettings: need one weight per sigma, got {self.sigmas} / {self.weights}")
        if min(self.sigmas) <= 0:
            raise GangueError(f"MsrcrSettings: sigmas must be > 0, got {self.sigmas}")
        if self.gamma <= 0:
            raise GangueError(f"MsrcrSettings: gamma must be > 0, got {self.gamma}")
        if not 0 <= self.lclip < self.hclip <= 255:
            raise GangueError(f"MsrcrSettings: need 0 <= lclip < hclip <= 255, got {self.lclip}, {self.hclip}")
        if self.gain <= 0 or self.alpha <= 0 or self.max_blur_sigma < 1:
            raise GangueError("MsrcrSettings: gain and alpha must be > 0 and max_blur_sigma >= 1")
        for name in ("clip_percent", "improved_clip_percent"):
            if not 0 <= getattr(self, name) <= 49:
                raise GangueError(f"MsrcrSettings: {name} must be in [0, 49], got {getattr(self, name)}")
        if self.blur not in ("reduced", "full"):
            raise GangueError(f"MsrcrSettings: blur must be 'reduced' or 'full', got {self.blur!r}")


DEFAULT_SETTINGS = MsrcrSettings()


# --- the seed's equations, as pure helpers on float arrays -------------------------------------------------
# ``out`` / ``overwrite_input`` let the pipeline run them in its own buffers; by default they allocate.


def normalise_eq1(
    values: np.ndarray, lclip: float = 0.0, hclip: float = 255.0, *, out: np.ndarray | None = None
) -> np.ndarray:
    """Eq. 1: map ``values`` linearly so that their min goes to ``lclip`` and their max to ``hclip`` (float32).

    A constant input has no range to stretch; it maps to ``lclip`` everywhere. ``out`` may be ``values``.
    """
    v = np.asarray(values, dtype=np.float32)
    dst = np.empty_like(v) if out is None else out
    lo, hi = float(v.min()), float(v.max())
    if not hi > lo:
        dst[...] = lclip
        return dst
    # (v - lo) first: the minimum lands on lclip exactly, so Eq. 4 never sees a base below 0.
    np.subtract(v, np.float32(lo), out=dst)
    dst *= np.float32((hclip - lclip) / (hi - lo))
    dst += np.float32(lclip)
    return dst


def power_law_eq2(unit: np.ndarray, gamma: float, *, out: np.ndarray | None = None) -> np.ndarray:
    """Eq. 2: ``unit ** gamma`` on values in [0, 1] (float32); 0 and 1 stay fixed. ``out`` may be ``unit``."""
    v = np.asarray(unit, dtype=np.float32)
    dst = np.empty_like(v) if out is None else out
    # cv2.pow is |v|^gamma (the input is >= 0 by contract) and ~6x faster than np.power on float32; it runs
    # on flat views so that any array shape works.
    if dst.flags.c_contiguous and dst.dtype == np.float32:
        flat = dst.reshape(-1)
        _into(cv2.pow(v.reshape(-1), float(gamma), dst=flat), flat)
    else:
        dst[...] = cv2.pow(v.reshape(-1), float(gamma)).reshape(v.shape)
    return dst


def brightness_eq4(
    iout2: np.ndarray,
    iout1: np.ndarray,
    lclip: float = 0.0,
    hclip: float = 255.0,
    *,
    beta_floor: float = 0.0,
    overwrite_input: bool = False,
) -> np.ndarray:
    """Eq. 4: ``a ** beta`` in [0, 1] (float32), ``a = (iout2 - lclip) / (hclip - lclip)``,
    ``beta = iout1 / max(iout1)`` per element. ``0 ** 0`` is 1, as in numpy.

    With ``overwrite_input`` (float32 inputs only) the result is written into ``iout2`` and ``iout1`` is left
    holding ``beta``: no allocation.
    """
    i2 = np.asarray(iout2, dtype=np.float32)
    i1 = np.asarray(iout1, dtype=np.float32)
    if i2.shape != i1.shape:
        raise GangueError(f"brightness_eq4: shapes differ: {i2.shape} vs {i1.shape}")
    if overwrite_input and (i2 is not iout2 or i1 is not iout1):
        raise GangueError("brightness_eq4: overwrite_input needs float32 arrays")
    beta = i1 if overwrite_input else i1.copy()
    peak = float(beta.max())
    if peak > 0:
        beta *= np.float32(1.0 / peak)
    else:
        beta[...] = 1.0
    if beta_floor > 0:
        np.maximum(beta, np.float32(beta_floor), out=beta)
    a = i2 if overwrite_input else i2.copy()
    a -= np.float32(lclip)
    a *= np.float32(1.0 / (hclip - lclip))
    np.maximum(a, np.float32(0.0), out=a)  # a negative base would give NaN; Eq. 3 output is >= lclip anyway
    # a ** beta as exp(beta log a) with OpenCV's vectorised log/exp: 5.6x faster than np.power with an array
    # exponent (0.8 against 4.6 ms for 375x375x3), within 1e-6 relative. log(0) is -inf, so zero bases are
    # lifted to the smallest normal float and then set exactly: 0 ** 0 = 1, 0 ** beta = 0.
    zero = a == 0
    np.maximum(a, np.float32(np.finfo(np.float32).tiny), out=a)
    work = a if a.flags.c_contiguous else np.ascontiguousarray(a)  # flat views need contiguous memory
    flat = work.reshape(-1)
    _into(cv2.log(flat, dst=flat), flat)
    flat *= beta.reshape(-1)
    _into(cv2.exp(flat, dst=flat), flat)
    if work is not a:
        a[...] = work
    if zero.any():
        a[zero] = beta[zero] == 0
    return a


# --- metrics (scikit-image is a dev dependency only, so these live here) --------------------------------


def psnr(reference: np.ndarray, test: np.ndarray, data_range: float = 255.0) -> float:
    """Peak signal-to-noise ratio in dB over all pixels and channels; inf for identical images."""
    _check_pair(reference, test)
    diff = reference.astype(np.float64) - test.astype(np.float64)
    mse = float(np.mean(diff * diff))
    return math.inf if mse == 0 else 10.0 * math.log10(data_range * data_range / mse)


def ssim(reference: np.ndarray, test: np.ndarray, data_range: float = 255.0) -> float:
    """Mean SSIM of Wang et al. 2004: Gaussian window sigma 1.5 (11 taps), K1 0.01, K2 0.03.

    Matches ``skimage.metrics.structural_similarity(..., gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False, data_range=255, channel_axis=-1)``: reflected borders, the 5 px rim left out
    of the mean, colour images averaged over channels.
    """
    _check_pair(reference, test)
    x = reference.astype(np.float64)
    y = test.astype(np.float64)
    if x.ndim == 2:
        x, y = x[..., None], y[..., None]
    c1 = (0.01 * data_range) ** 2
    c2 = (0.03 * data_range) ** 2
    pad = 5

    def win(a: np.ndarray) -> np.ndarray:
        out: np.ndarray = cv2.GaussianBlur(a, (2 * pad + 1, 2 * pad + 1), 1.5, borderType=cv2.BORDER_REFLECT)
        return out.reshape(a.shape)  # cv2 drops a trailing channel axis of 1

    scores = []
    for ch in range(x.shape[2]):
        a, b = x[..., ch], y[..., ch]
        ux, uy = win(a), win(b)
        vx = win(a * a) - ux * ux
        vy = win(b * b) - uy * uy
        vxy = win(a * b) - ux * uy
        s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
        scores.append(float(s[pad:-pad, pad:-pad].mean()))
    return float(np.mean(scores))


def _check_pair(reference: np.ndarray, test: np.ndarray) -> None:
    if reference.shape != test.shape:
        raise GangueError(f"image shapes differ: {reference.shape} vs {test.shape}")
    if min(reference.shape[:2]) < 11:
        raise GangueError(f"image too small for the 11x11 SSIM window: {reference.shape}")


# --- MSRCR ------------------------------------------------------------------------------------------------


def reduced_gaussian_blur(image: np.ndarray, sigma: float, max_sigma: float = 5.0) -> np.ndarray:
    """Gaussian blur of a float32 image, done on a copy reduced until ``sigma`` is at most ``max_sigma`` px.

    The INTER_AREA prefilter and the INTER_LINEAR upscale add a blur of variance about f^2/4 full-res px
    for a reduction by f, under 0.1 % of sigma^2 at the MSRCR scales, so it is left uncorrected.
    """
    h, w = image.shape[:2]
    size = _reduced_size(w, h, sigma, max_sigma)
    if size == (w, h):
        return _blur(image, sigma, sigma)
    small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    small = _blur(small, sigma * size[0] / w, sigma * size[1] / h)
    out: np.ndarray = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    return out.reshape(image.shape)


def _reduced_size(w: int, h: int, sigma: float, max_sigma: float) -> tuple[int, int]:
    factor = max(1.0, sigma / max_sigma)
    return max(1, round(w / factor)), max(1, round(h / factor))


def _blur(image: np.ndarray, sigma_x: float, sigma_y: float) -> np.ndarray:
    out: np.ndarray = cv2.GaussianBlur(image, (0, 0), sigma_x, sigmaY=sigma_y, borderType=_BORDER)
    return out


class _Buffers:
    """Full-size float32 scratch arrays, kept per thread for the last few image shapes.

    Fresh multi-megabyte arrays on every call cost more than the arithmetic: glibc hands them back to the
    OS when freed and page-faults them in again (measured: ~5500 faults and over half the time of a
    640x480 call). Reusing them keeps the pipeline at memory speed.
    """

    _local = threading.local()
    _KEEP = 2  # shapes per thread: the recognition and the sorting image

    @classmethod
    def get(cls, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        cache: OrderedDict[tuple[int, ...], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None
        cache = getattr(cls._local, "cache", None)
        if cache is None:
            cache = cls._local.cache = OrderedDict()
        bufs = cache.get(shape)
        if bufs is None:
            full = tuple(np.empty(shape, np.float32) for _ in range(3))
            bufs = (full[0], full[1], full[2], np.empty(shape[:2], np.float32))
            cache[shape] = bufs
            while len(cache) > cls._KEEP:
                cache.popitem(last=False)
        cache.move_to_end(shape)
        return bufs


def _log_surround(x: np.ndarray, s: MsrcrSettings, out: np.ndarray) -> np.ndarray:
    """``out`` = sum_i w_i log(G_sigma_i * x), x = I + 1 >= 1 (float32, same shape as x)."""
    h, w = x.shape[:2]
    if s.blur == "full":
        out[...] = 0.0
        for sigma, weight in zip(s.sigmas, s.weights, strict=True):
            out += np.float32(weight) * cv2.log(_blur(x, sigma, sigma)).reshape(x.shape)
        return out
    # Coarse to fine: the log of a surround is as smooth as the surround, so it can be summed at the coarse
    # scales and upscaled once to full resolution (one full-size resize instead of one per sigma).
    levels = sorted(
        (
            (_reduced_size(w, h, sigma, s.max_blur_sigma), sigma, weight)
            for sigma, weight in zip(s.sigmas, s.weights, strict=True)
        ),
        key=lambda lv: lv[0][0] * lv[0][1],
    )
    finest = levels[-1][0]
    base = x if finest == (w, h) else cv2.resize(x, finest, interpolation=cv2.INTER_AREA)
    acc: np.ndarray | None = None
    for size, sigma, weight in levels:
        small = base if size == finest else cv2.resize(base, size, interpolation=cv2.INTER_AREA)
        term: np.ndarray = cv2.log(_blur(small, sigma * size[0] / w, sigma * size[1] / h))
        term *= np.float32(weight)
        if acc is not None:
            term += cv2.resize(acc, size, interpolation=cv2.INTER_LINEAR)
        acc = term
    assert acc is not None
    if finest == (w, h):
        out[...] = acc
    else:
        _into(cv2.resize(acc, (w, h), dst=out, interpolation=cv2.INTER_LINEAR), out)
    return out


def _into(result: np.ndarray, out: np.ndarray) -> None:
    # cv2 writes into a matching ``dst`` and returns it; copy in the (unexpected) case it allocated anyway.
    if result is not out:
        out[...] = result


def _retinex_into(img: np.ndarray, s: MsrcrSettings) -> tuple[np.ndarray, np.ndarray]:
    """I_retinex of a checked image, in a reused buffer; returns it and a free buffer of the same shape."""
    x, log_x, msr, one = _Buffers.get(img.shape)
    np.add(img, np.float32(1.0), out=x)  # log(I + 1): black pixels stay finite
    _into(cv2.log(x, dst=log_x), log_x)
    # R = sum_i w_i log(x) - sum_i w_i log(G_i * x), written over the surround.
    _log_surround(x, s, msr)
    _into(cv2.addWeighted(log_x, float(sum(s.weights)), msr, -1.0, 0.0, dst=msr), msr)
    if img.ndim == 3:
        # C = beta_c [log(x) - (log sum_c x - log alpha)]; the single-channel part costs a third.
        _into(cv2.transform(x, np.ones((1, 3), np.float32), dst=one), one)
        _into(cv2.log(one, dst=one), one)
        one -= np.float32(math.log(s.alpha))
        np.subtract(log_x, one[..., None], out=log_x)
        _into(cv2.multiply(msr, log_x, dst=msr, scale=s.gain * s.beta_c), msr)  # G R C
    else:
        msr *= np.float32(s.gain * s.beta_c * math.log(s.alpha))  # grey: sum_c I = I, C is a constant
    msr += np.float32(s.gain * s.offset)
    return msr, x


def retinex(image: np.ndarray, settings: MsrcrSettings = DEFAULT_SETTINGS) -> np.ndarray:
    """I_retinex = G (R C + b) as a new float32 array, same shape as ``image`` (BGR or grey uint8)."""
    r, _ = _retinex_into(_check_image(image), settings)
    return r.reshape(image.shape).copy()


def msrcr(image: np.ndarray, settings: MsrcrSettings = DEFAULT_SETTINGS) -> np.ndarray:
    """Plain MSRCR (the baseline): per channel, clip the ``clip_percent`` tails and stretch to 0..255."""
    img = _check_image(image)
    r, _ = _retinex_into(img, settings)
    planes = r.reshape(img.shape[0], img.shape[1], -1)
    source = img.reshape(planes.shape)
    out = np.empty(planes.shape, np.uint8)
    q = settings.clip_percent
    for ch in range(planes.shape[2]):  # a loop over (at most 3) channels, not pixels
        if _is_flat(planes[..., ch], settings):
            out[..., ch] = source[..., ch]
            continue
        lo, hi = np.percentile(planes[..., ch], (q, 100.0 - q))
        plane = np.clip(planes[..., ch], lo, hi)
        out[..., ch] = cv2.convertScaleAbs(normalise_eq1(plane, 0.0, 255.0, out=plane))
    return out.reshape(image.shape)


def improved_msrcr(image: np.ndarray, settings: MsrcrSettings = DEFAULT_SETTINGS) -> np.ndarray:
    """The seed's improved MSRCR (Eqs. 1-4, see the module doc); same shape as ``image``, uint8."""
    s = settings
    img = _check_image(image)
    r, work = _retinex_into(img, s)
    if _is_flat(r, s):
        return image.copy()
    if s.improved_clip_percent > 0:
        lo, hi = np.percentile(r, (s.improved_clip_percent, 100.0 - s.improved_clip_percent))
        np.clip(r, lo, hi, out=r)
    span = s.hclip - s.lclip
    iout1 = normalise_eq1(r, s.lclip, s.hclip, out=r)  # Eq. 1
    np.subtract(iout1, np.float32(s.lclip), out=work)
    work *= np.float32(1.0 / span)  # Eq. 1 in [0, 1]: the base of the power law
    iout2 = normalise_eq1(power_law_eq2(work, s.gamma, out=work), s.lclip, s.hclip, out=work)  # Eqs. 2, 3
    out = brightness_eq4(iout2, iout1, s.lclip, s.hclip, beta_floor=s.beta_floor, overwrite_input=True)  # Eq. 4
    return cv2.convertScaleAbs(out, alpha=span, beta=s.lclip).reshape(image.shape)  # rounds and saturates


# --- comparison (the seed's Table 1: each enhanced image against the original) ---------------------------


@dataclass(frozen=True)
class MethodScore:
    name: str
    image: np.ndarray  # the enhanced image, same shape as the original
    psnr_db: float
    ssim: float


def compare(image: np.ndarray, settings: MsrcrSettings = DEFAULT_SETTINGS) -> tuple[MethodScore, MethodScore]:
    """Plain and improved MSRCR of ``image``, each scored against ``image`` (PSNR, SSIM)."""
    scores = []
    for name, fn in (("MSRCR", msrcr), ("improved MSRCR", improved_msrcr)):
        out = fn(image, settings)
        scores.append(MethodScore(name, out, psnr(image, out), ssim(image, out)))
    return scores[0], scores[1]


def format_table(scores: tuple[MethodScore, ...]) -> str:
    lines = [f"{'method':<16} {'PSNR dB':>8} {'SSIM':>7}"]
    lines += [f"{s.name:<16} {s.psnr_db:>8.2f} {s.ssim:>7.4f}" for s in scores]
    return "\n".join(lines)


def side_by_side(panels: list[tuple[str, np.ndarray]], gap: int = 4) -> np.ndarray:
    """The images left to right, each under a label, as one BGR uint8 image (grey panels turned BGR)."""
    h = max(img.shape[0] for _, img in panels)
    strip = 28
    tiles = []
    for label, img in panels:
        bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 or img.shape[2] == 1 else img
        tile = np.zeros((strip + h, bgr.shape[1], 3), np.uint8)
        tile[strip : strip + bgr.shape[0]] = bgr
        scale = 0.6
        # Shrink the label until it fits the panel: recognition crops can be narrow.
        while scale > 0.3 and cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > bgr.shape[1] - 8:
            scale -= 0.05
        cv2.putText(tile, label, (4, strip - 9), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
        tiles += [tile, np.zeros((strip + h, gap, 3), np.uint8)]
    return np.hstack(tiles[:-1])


def write_image(path: str | Path, image: np.ndarray) -> None:
    """cv2.imwrite that fails loudly (it returns False, or raises, depending on the cause)."""
    try:
        ok = cv2.imwrite(str(path), image)
    except cv2.error as exc:  # its text spans lines; .err is OpenCV's reason alone
        reason = getattr(exc, "err", "") or " ".join(str(exc).split())
        if "could not find a writer" in reason:
            reason = f"no image format for {Path(path).suffix or 'a name without an extension'!r} (use .png)"
        raise GangueError(f"{path}: cannot write image: {reason}") from exc
    if not ok:
        raise GangueError(f"{path}: cannot write image")


def _is_flat(r: np.ndarray, s: MsrcrSettings) -> bool:
    return float(r.max()) - float(r.min()) < _FLAT_R * s.gain * s.beta_c


def _check_image(image: np.ndarray) -> np.ndarray:
    """The image as HxW grey or HxWx3 BGR (an HxWx1 input is viewed as HxW)."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise GangueError(f"enhance: expected a uint8 image, got {getattr(image, 'dtype', type(image).__name__)}")
    if image.size == 0:
        raise GangueError(f"enhance: empty image, shape {image.shape}")
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3):
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return image[..., 0]
    raise GangueError(f"enhance: expected an HxW grey or HxWx3 BGR image, got shape {image.shape}")
