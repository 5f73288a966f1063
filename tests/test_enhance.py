"""Improved MSRCR (appliance/enhance.py): each equation by hand, the fast blur against the full one, the
metrics against scikit-image, the keypoint gain that motivates it, and the ``gangue enhance`` command."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage import data
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from appliance.base.errors import GangueError
from appliance.enhance import (
    MsrcrSettings,
    brightness_eq4,
    improved_msrcr,
    msrcr,
    normalise_eq1,
    power_law_eq2,
    psnr,
    reduced_gaussian_blur,
    retinex,
    ssim,
)

RECOGNITION = (455, 360)  # the seed's recognition image size (w, h)


def photo(name: str, size: tuple[int, int] = RECOGNITION) -> np.ndarray:
    """A scikit-image photo (shipped offline) as BGR or grey uint8 at ``size``."""
    img = getattr(data, name)()
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2BGR)
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def darkened(img: np.ndarray) -> np.ndarray:
    """Under-exposed and unevenly lit: 0.3x plus a 0..40 grey-level ramp left to right."""
    ramp = np.linspace(0, 40, img.shape[1], dtype=np.float32)[None, :]
    if img.ndim == 3:
        ramp = ramp[..., None]
    return np.clip(img.astype(np.float32) * 0.3 + ramp, 0, 255).astype(np.uint8)


# A 2x3 retinex output and the values each equation gives for it, worked by hand.
R = np.array([[-2.0, 0.0, 2.0], [4.0, 6.0, 8.0]], np.float32)
# Eq. 1, Lclip 0, Hclip 255: min -2, max 8, range 10, so (R + 2) / 10 * 255.
IOUT1 = np.array([[0.0, 51.0, 102.0], [153.0, 204.0, 255.0]])
# Eq. 1 in [0, 1] (what Eq. 2 acts on): (R + 2) / 10.
UNIT = np.array([[0.0, 0.2, 0.4], [0.6, 0.8, 1.0]])
# Eq. 2, gamma 2: UNIT^2.
POW2 = np.array([[0.0, 0.04, 0.16], [0.36, 0.64, 1.0]])
# Eq. 3 = Eq. 1 of POW2: min 0, max 1 already, so POW2 * 255.
IOUT2 = np.array([[0.0, 10.2, 40.8], [91.8, 163.2, 255.0]])
# Eq. 4: a = IOUT2 / 255 = POW2, beta = IOUT1 / 255 = UNIT, out = a^beta:
#   0^0 = 1, 0.04^0.2 = 0.2^0.4 = e^(0.4 ln 0.2) = e^-0.64378 = 0.525306, 0.16^0.4 = 0.4^0.8 = e^-0.73303 = 0.480450,
#   0.36^0.6 = 0.6^1.2 = e^-0.61299 = 0.541728, 0.64^0.8 = 0.8^1.6 = e^-0.35703 = 0.699752, 1^1 = 1.
OUT = np.array([[1.0, 0.525306, 0.480450], [0.541728, 0.699752, 1.0]])


def test_eq1_normalises_by_hand() -> None:
    np.testing.assert_allclose(normalise_eq1(R, 0.0, 255.0), IOUT1, atol=1e-4)
    # Other limits: (R + 2) / 10 * (210 - 10) + 10.
    np.testing.assert_allclose(normalise_eq1(R, 10.0, 210.0), [[10.0, 50.0, 90.0], [130.0, 170.0, 210.0]], atol=1e-4)
    assert normalise_eq1(R).dtype == np.float32
    # No range: everything to Lclip, no division by zero.
    np.testing.assert_array_equal(normalise_eq1(np.full((2, 3), 7.0), 5.0, 250.0), np.full((2, 3), 5.0))


def test_eq1_min_to_lclip_max_to_hclip_on_a_real_retinex() -> None:
    r = retinex(photo("coffee"))
    out = normalise_eq1(r, 0.0, 255.0)
    assert out.min() == 0.0  # exactly: Eq. 4 relies on no base below 0
    assert out.max() == pytest.approx(255.0, abs=1e-3)
    assert np.unravel_index(out.argmin(), out.shape) == np.unravel_index(r.argmin(), r.shape)
    assert np.unravel_index(out.argmax(), out.shape) == np.unravel_index(r.argmax(), r.shape)
    out = normalise_eq1(r, 20.0, 230.0)
    assert out.min() == 20.0 and out.max() == pytest.approx(230.0, abs=1e-3)


def test_eq2_power_law_by_hand() -> None:
    np.testing.assert_allclose(power_law_eq2(UNIT.astype(np.float32), 2.0), POW2, atol=1e-6)
    # gamma 0.5: square roots; 0 and 1 stay fixed for any gamma.
    np.testing.assert_allclose(power_law_eq2(POW2.astype(np.float32), 0.5), UNIT, atol=1e-6)
    ends = power_law_eq2(np.array([0.0, 1.0], np.float32), 3.7)
    np.testing.assert_array_equal(ends, [0.0, 1.0])


def test_eq3_is_eq1_of_the_power_law() -> None:
    np.testing.assert_allclose(normalise_eq1(power_law_eq2(UNIT.astype(np.float32), 2.0)), IOUT2, atol=1e-4)


def test_eq4_brightness_by_hand() -> None:
    out = brightness_eq4(IOUT2.astype(np.float32), IOUT1.astype(np.float32), 0.0, 255.0)
    np.testing.assert_allclose(out, OUT, atol=1e-5)
    assert out.dtype == np.float32
    # The tone curve r^(gamma r) this makes is not monotonic (see the module doc): 0.48 at r = 0.4 is below
    # 0.53 at r = 0.2, and r = 0 maps to 1.
    assert out[0, 2] < out[0, 1] < out[0, 0]
    # A zero base with a positive exponent is 0 (log 0 is -inf: the exp-log form must not give NaN or e^-87b).
    zero = brightness_eq4(np.array([0.0, 0.0, 255.0], np.float32), np.array([0.0, 100.0, 200.0], np.float32))
    np.testing.assert_array_equal(zero, [1.0, 0.0, 1.0])
    # A strided (transposed) view gives the same as the contiguous array.
    np.testing.assert_allclose(brightness_eq4(IOUT2.T.astype(np.float32), IOUT1.T.astype(np.float32)), OUT.T, atol=1e-5)


def test_eq4_beta_is_one_at_the_brightest_pixel() -> None:
    rng = np.random.default_rng(3)
    iout1 = rng.uniform(0, 200, (5, 7)).astype(np.float32)
    iout2 = rng.uniform(0, 255, (5, 7)).astype(np.float32)
    peak = np.unravel_index(iout1.argmax(), iout1.shape)
    out = brightness_eq4(iout2, iout1)
    assert out[peak] == pytest.approx(iout2[peak] / 255.0, rel=1e-6)  # a^1 = a
    # In place, iout1 is left holding beta: 1 at the peak, iout1 / max elsewhere.
    i1, i2 = iout1.copy(), iout2.copy()
    res = brightness_eq4(i2, i1, overwrite_input=True)
    assert res is i2
    assert i1[peak] == 1.0 and i1.max() == 1.0
    np.testing.assert_allclose(i1, iout1 / iout1.max(), rtol=1e-6)
    np.testing.assert_allclose(res, out, rtol=1e-6)


def test_improved_msrcr_as_written_is_the_closed_form_tone_curve() -> None:
    # Lclip 0, beta_floor 0 (the paper as written): Eqs. 1-4 reduce to 255 r^(gamma r), r the
    # min-max-normalised retinex (float64 here).
    img = photo("chelsea")
    r = retinex(img).astype(np.float64)
    r = (r - r.min()) / (r.max() - r.min())
    expected = 255.0 * np.power(r, 4.0 * r)
    got = improved_msrcr(img, MsrcrSettings(beta_floor=0.0))
    assert np.abs(got - expected).max() <= 0.51  # float32 pipeline vs float64, then rounding
    # The curve's minimum is exp(-gamma/e) at r = 1/e: nothing darker than that comes out.
    assert got.min() >= math.floor(255 * math.exp(-4.0 / math.e))


def test_default_beta_floor_keeps_the_tone_curve_monotonic() -> None:
    # With beta floored at 1/e: 255 r^(gamma max(r, 1/e)), which never decreases, so dark stays dark.
    img = photo("chelsea")
    r = retinex(img).astype(np.float64)
    r = (r - r.min()) / (r.max() - r.min())
    expected = 255.0 * np.power(r, 4.0 * np.maximum(r, 1 / math.e))
    got = improved_msrcr(img)
    assert np.abs(got - expected).max() <= 0.51
    order = np.argsort(r, axis=None)
    assert np.all(np.diff(got.reshape(-1)[order].astype(int)) >= 0)
    assert got.min() == 0


@pytest.mark.parametrize("name", ["astronaut", "camera"])
def test_dtype_and_shape_follow_the_input(name: str) -> None:
    img = photo(name)
    for fn in (msrcr, improved_msrcr):
        out = fn(img)
        assert out.dtype == np.uint8 and out.shape == img.shape
    if img.ndim == 2:
        one = improved_msrcr(img[..., None])
        assert one.shape == (*img.shape, 1)
        np.testing.assert_array_equal(one[..., 0], improved_msrcr(img))
    assert retinex(img).dtype == np.float32 and retinex(img).shape == img.shape


def test_bad_inputs_and_settings_raise() -> None:
    img = photo("camera", (64, 48))
    with pytest.raises(GangueError, match="uint8"):
        improved_msrcr(img.astype(np.float32))
    with pytest.raises(GangueError, match="shape"):
        improved_msrcr(np.zeros((10, 10, 4), np.uint8))
    with pytest.raises(GangueError, match="gamma"):
        MsrcrSettings(gamma=0.0)
    with pytest.raises(GangueError, match="weight"):
        MsrcrSettings(sigmas=(15.0, 80.0), weights=(1.0,))
    with pytest.raises(GangueError, match="lclip"):
        MsrcrSettings(lclip=200.0, hclip=100.0)


@pytest.mark.parametrize("shape", [(360, 455, 3), (360, 455), (3, 1)])
def test_flat_images_come_back_unchanged(shape: tuple[int, ...]) -> None:
    # A flat image's retinex is float32 rounding noise; Eq. 1 would stretch it into fake texture.
    for value in (0, 128, 255):
        img = np.full(shape, value, np.uint8)
        np.testing.assert_array_equal(improved_msrcr(img), img)
        np.testing.assert_array_equal(msrcr(img), img)
    # One or two grey levels of real content are not flat. (Three levels: with two, Eq. 4 sends the darker to
    # 0^0 = 1 and the brighter to 1^1 = 1, both white.)
    img = np.full(shape, 200, np.uint8)
    img[:1, :1] = 201
    img[-1:, -1:] = 202
    assert np.ptp(improved_msrcr(img)) > 0 and np.ptp(msrcr(img)) > 0


@pytest.mark.parametrize("sigma", [15.0, 80.0, 250.0])
def test_reduced_blur_matches_the_full_blur(sigma: float) -> None:
    # Measured on astronaut at 455x360: max |diff| 0.70 / 0.42 / 0.25 grey levels, mean 0.11 / 0.09 / 0.07.
    img = photo("astronaut").astype(np.float32)
    full = cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    fast = reduced_gaussian_blur(img, sigma, max_sigma=5.0)
    diff = np.abs(full - fast)
    assert diff.max() < 1.0 and diff.mean() < 0.15


def test_reduced_pipeline_matches_the_full_resolution_pipeline() -> None:
    # Whole pipeline, surrounds at full resolution vs reduced (measured: max 1 grey level, mean 0.05).
    img = photo("astronaut", (228, 180))
    full = improved_msrcr(img, MsrcrSettings(blur="full")).astype(int)
    fast = improved_msrcr(img).astype(int)
    assert np.abs(full - fast).max() <= 2 and np.abs(full - fast).mean() < 0.2
    r_full, r_fast = retinex(img, MsrcrSettings(blur="full")), retinex(img)
    assert np.abs(r_full - r_fast).max() < 3e-3 * float(r_full.max() - r_full.min())


def test_deterministic_across_calls_shapes_and_threads() -> None:
    a, b, c, d = photo("astronaut"), photo("coffee", (640, 480)), photo("camera"), photo("rocket", (300, 200))
    first = improved_msrcr(a)
    r_a = retinex(a)
    for other in (b, c, d):  # more shapes than the per-thread buffer cache keeps
        improved_msrcr(other)
        msrcr(other)
    np.testing.assert_array_equal(improved_msrcr(a), first)
    np.testing.assert_array_equal(retinex(a), r_a)  # returned arrays are not the reused buffers
    results: dict[int, np.ndarray] = {}

    def work(i: int) -> None:
        for _ in range(3):
            results[i] = improved_msrcr(a if i % 2 == 0 else b)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    np.testing.assert_array_equal(results[0], first)
    np.testing.assert_array_equal(results[2], first)
    np.testing.assert_array_equal(results[1], improved_msrcr(b))


@pytest.mark.parametrize("name", ["astronaut", "coffee", "camera"])
def test_psnr_and_ssim_agree_with_scikit_image(name: str) -> None:
    img = photo(name)
    channel_axis = -1 if img.ndim == 3 else None
    for test in (msrcr(img), improved_msrcr(img), darkened(img)):
        assert psnr(img, test) == pytest.approx(peak_signal_noise_ratio(img, test, data_range=255), abs=1e-6)
        ref = structural_similarity(
            img,
            test,
            gaussian_weights=True,
            sigma=1.5,
            use_sample_covariance=False,
            data_range=255,
            channel_axis=channel_axis,
        )
        assert ssim(img, test) == pytest.approx(ref, abs=1e-3)
    assert psnr(img, img) == math.inf and ssim(img, img) == pytest.approx(1.0)


def test_improved_msrcr_gives_orb_more_keypoints_on_a_dark_photo() -> None:
    # The seed's motivation. Measured (astronaut, 455x360, ORB 5000): raw 3123, darkened 460, improved 1138
    # (plain MSRCR 2579). Asserted: at least 2x the darkened photo's keypoints.
    dark = darkened(photo("astronaut"))
    orb = cv2.ORB_create(nfeatures=5000)

    def count(img: np.ndarray) -> int:
        return len(orb.detect(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), None))

    raw, enhanced = count(dark), count(improved_msrcr(dark))
    assert raw > 100  # the darkened photo is not empty of texture: the comparison means something
    assert enhanced >= 2 * raw, (raw, enhanced)


def gangue(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "appliance", *args], capture_output=True, text=True, timeout=120)


def test_cli_enhance_compare_writes_images_and_prints_both_scores(tmp_path: Path) -> None:
    img = photo("coffee")
    src = tmp_path / "coffee.png"
    cv2.imwrite(str(src), img)
    out = gangue("enhance", str(src), "--compare")
    assert out.returncode == 0, out.stderr
    enhanced = cv2.imread(str(tmp_path / "coffee_imsrcr.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(enhanced, improved_msrcr(img))
    sbs = cv2.imread(str(tmp_path / "coffee_imsrcr_compare.png"), cv2.IMREAD_UNCHANGED)
    assert sbs is not None and sbs.shape[1] > 3 * img.shape[1] and sbs.shape[0] > img.shape[0]
    # original | MSRCR | improved under a label strip: the right-hand panel is the improved image.
    np.testing.assert_array_equal(sbs[-img.shape[0] :, -img.shape[1] :], enhanced)
    rows = {
        m.group(1): (float(m.group(2)), float(m.group(3)))
        for m in re.finditer(r"^(MSRCR|improved MSRCR)\s+([\d.]+)\s+([\d.]+)$", out.stdout, re.M)
    }
    assert set(rows) == {"MSRCR", "improved MSRCR"}, out.stdout
    assert "PSNR" in out.stdout and "SSIM" in out.stdout
    plain = msrcr(img)
    assert rows["MSRCR"] == (pytest.approx(psnr(img, plain), abs=0.01), pytest.approx(ssim(img, plain), abs=1e-4))
    assert rows["improved MSRCR"][0] == pytest.approx(psnr(img, enhanced), abs=0.01)


def test_cli_enhance_out_gamma_and_errors(tmp_path: Path) -> None:
    img = photo("camera", (200, 150))
    src = tmp_path / "cam.png"
    cv2.imwrite(str(src), img)
    dst = tmp_path / "out.png"
    out = gangue("enhance", str(src), "--out", str(dst), "--gamma", "3")
    assert out.returncode == 0, out.stderr
    expected = improved_msrcr(img, MsrcrSettings(gamma=3.0))
    np.testing.assert_array_equal(cv2.imread(str(dst), cv2.IMREAD_UNCHANGED), expected)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    out = gangue("enhance", str(bad))
    assert out.returncode == 2 and "cannot read image" in out.stderr and str(bad) in out.stderr
