"""The verification (inlier count and ratio, shape checks, the appearance check) on real photographs: the default
locator accepts the right place under relighting and refuses places where the target is not.

Scenes: a 455 x 360 crop of a GD-PH photo (simulator.photos: scikit-image's and Debian's opencv-doc photos) with a
rock-sized outline, seen in a 1024 x 768 sorting view through a known turn, scale (0.9-1.9) and mild perspective,
relit by gain/offset, gamma, a light gradient, noise or JPEG. The wrong places keep that geometry: another photo,
the same photo with the target's place filled from another photo, or filled from another patch of the same photo.
The real pairs: graf1 -> graf3 with its published homography (H1to3p.xml), box -> box_in_scene against an
independent SIFT fit. Without the photos these tests skip outside CI and fail in CI, as GD-PH's do.

``pytest -s`` prints the appearance scores of the right and wrong places.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

import cv2
import numpy as np
import pytest

from appliance.base.homography import project_points
from appliance.locator import LocateResult, Locator, open_locator
from appliance.locator.geometry import appearance_agreement
from appliance.locator.settings import LocatorSettings
from simulator.photos import OPENCV_DOC_DATA, OPENCV_DOC_ENV, PhotosMissing, validation_photos

REC_W, REC_H = 455, 360
SORT_W, SORT_H = 1024, 768
RADIUS_PX = 130  # the target outline's radius in recognition px: a rock filling most of the recognition crop
FILL_SHIFT_PX = 300  # a look-alike comes from this far along the photo: more than the outline's diameter
SEARCH_MARGIN_PX = 120  # the search box around the true place, as the tracker's prediction gives it
# A right place: the found centre this close to the true one (the grasp tolerance, 5 mm, is 7.5-12 sorting px at
# the simulator's 0.42-0.67 mm/px).
CENTRE_TOLERANCE_PX = 5.0
LIGHTS = ("gain", "gamma", "gradient", "noise", "jpeg", "all")
DEFAULTS = LocatorSettings()
MIN_APPEARANCE = DEFAULTS.geometry.min_appearance


def _fail_or_skip(reason: str) -> NoReturn:
    if os.environ.get("CI"):
        pytest.fail(f"{reason}: CI must have them (Makefile APT_PACKAGES, the dev extra)")
    pytest.skip(f"{reason} (in CI this fails instead of skipping)")


@pytest.fixture(scope="module")
def photos() -> dict[str, np.ndarray]:
    """GD-PH's photos by short name ('astronaut', 'graf1', ...), BGR uint8."""
    try:
        found = validation_photos()
    except PhotosMissing as exc:
        _fail_or_skip(str(exc))
    return {
        Path(name).stem: cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR) for name, img in found
    }


def _doc_folder() -> Path:
    return Path(os.environ.get(OPENCV_DOC_ENV) or OPENCV_DOC_DATA)


def _doc_image(name: str) -> np.ndarray:
    img = cv2.imread(str(_doc_folder() / name), cv2.IMREAD_COLOR)
    if img is None:
        _fail_or_skip(f"{name} not found under {_doc_folder()}: install the package opencv-doc")
    return np.ascontiguousarray(img)


@pytest.fixture(scope="module")
def locator() -> Locator:
    loc = open_locator(LocatorSettings())  # the defaults, every check on
    loc.warm_up()
    return loc


def relit(img: np.ndarray, rng: np.random.Generator, light: str) -> np.ndarray:
    """The sorting camera's light on ``img`` (BGR uint8): one of LIGHTS, 'all' for every one of them."""
    x = img.astype(np.float32) / 255.0
    h, w = x.shape[:2]
    if light in ("gamma", "all"):
        x = x ** rng.uniform(0.6, 1.6)
    if light in ("gain", "all"):
        x = x * rng.uniform(0.6, 1.4) + rng.uniform(-0.08, 0.08)
    if light in ("gradient", "all"):  # brighter on one side: 0.6x to 1.3x across the view
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        a = rng.uniform(0, 2 * np.pi)
        t = np.cos(a) * xx / w + np.sin(a) * yy / h
        x = x * (0.6 + 0.7 * (t - t.min()) / (t.max() - t.min()))[..., None]
    x = np.clip(x * 255.0, 0, 255)
    if light in ("noise", "all"):
        x = x + rng.normal(0, 6, x.shape)
    out = np.clip(x, 0, 255).astype(np.uint8)
    if light in ("jpeg", "all"):
        _, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 60))])
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


def _enlarged(photo: np.ndarray) -> np.ndarray:
    """The photo big enough that the recognition crop has surroundings and a look-alike patch beside it."""
    f = max(1.0, 2.2 * REC_W / photo.shape[1], 2.2 * REC_H / photo.shape[0])
    return cv2.resize(photo, None, fx=f, fy=f, interpolation=cv2.INTER_CUBIC)


def _translation(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class PhotoPair:
    recognition: np.ndarray
    outline: np.ndarray  # recognition px
    sorting: np.ndarray
    homography: np.ndarray  # recognition -> sorting px: where the target is (or, on a wrong pair, would be)
    scale: float  # sorting px per recognition px, as the calibrations tell the locator

    @property
    def centre(self) -> np.ndarray:
        return np.asarray(project_points(self.homography, self.outline).mean(axis=0))

    @property
    def search_box(self) -> tuple[int, int, int, int]:
        o = project_points(self.homography, self.outline)
        (x0, y0), (x1, y1) = o.min(axis=0) - SEARCH_MARGIN_PX, o.max(axis=0) + SEARCH_MARGIN_PX
        return int(max(0, x0)), int(max(0, y0)), int(min(SORT_W, x1)), int(min(SORT_H, y1))

    def located(self, locator: Locator) -> LocateResult:
        return locator.locate(self.recognition, self.outline, self.sorting, self.search_box, self.scale)

    def appearance(self, h: np.ndarray | None = None) -> float | None:
        grey = cv2.cvtColor(self.recognition, cv2.COLOR_BGR2GRAY).astype(np.float32)
        return appearance_agreement(grey, self.outline, self.sorting, self.homography if h is None else h)


@dataclass(frozen=True)
class Views:
    """One target and one view geometry, with the sorting image that holds the target and those that do not."""

    seed: int
    light: str
    big: np.ndarray
    crop: tuple[int, int]
    recognition: np.ndarray
    outline: np.ndarray
    homography: np.ndarray
    scale: float

    def _pair(self, source: np.ndarray) -> PhotoPair:
        view = cv2.warpPerspective(
            source,
            self.homography @ _translation(-self.crop[0], -self.crop[1]),
            (SORT_W, SORT_H),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT,
        )
        sorting = relit(view, np.random.default_rng([self.seed, 1]), self.light)  # the same light on every variant
        return PhotoPair(self.recognition, self.outline, sorting, self.homography, self.scale)

    def right(self) -> PhotoPair:
        return self._pair(self.big)

    def other_photo(self, other: np.ndarray) -> PhotoPair:
        """The view sees another photo (its middle, where the target's photo was cropped)."""
        return self._pair(_centred(_enlarged(other), self.big.shape[:2]))

    def filled(self, source: np.ndarray) -> PhotoPair:
        """The target's place (outline grown by 12 px, in the photo) filled from ``source`` (the photo's size)."""
        place = np.zeros(self.big.shape[:2], np.uint8)
        cv2.fillPoly(place, [np.round(self.outline + self.crop).astype(np.int32).reshape(-1, 1, 2)], 1)
        inside = cv2.dilate(place, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (25, 25))) > 0
        big = self.big.copy()
        big[inside] = source[inside]
        return self._pair(big)

    def cut_out(self, other: np.ndarray) -> PhotoPair:
        """The same photo, the target's place filled from another photo."""
        return self.filled(_centred(_enlarged(other), self.big.shape[:2]))

    def look_alike(self) -> PhotoPair:
        """The same photo, the target's place filled from the patch FILL_SHIFT_PX beside it (same texture family)."""
        cx = self.crop[0] + REC_W / 2
        dx = FILL_SHIFT_PX if cx + FILL_SHIFT_PX + RADIUS_PX + 12 < self.big.shape[1] else -FILL_SHIFT_PX
        shifted = cv2.warpAffine(
            self.big, _translation(-dx, 0)[:2], self.big.shape[1::-1], borderMode=cv2.BORDER_REFLECT
        )
        return self.filled(shifted)


def _centred(img: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``img`` cropped or mirror-padded about its middle to ``shape`` (h, w)."""
    h, w = shape[:2]
    ih, iw = img.shape[:2]
    py, px = max(0, h - ih), max(0, w - iw)
    img = cv2.copyMakeBorder(img, py // 2, py - py // 2, px // 2, px - px // 2, cv2.BORDER_REFLECT)
    y0, x0 = (img.shape[0] - h) // 2, (img.shape[1] - w) // 2
    return np.ascontiguousarray(img[y0 : y0 + h, x0 : x0 + w])


def views(photo: np.ndarray, seed: int, light: str) -> Views:
    """A recognition crop of ``photo`` with a rock-like outline, and the view geometry: any turn, scale 0.9-1.9,
    perspective up to 1e-4 (within max_perspective_ratio over the outline), somewhere in the sorting view."""
    rng = np.random.default_rng([seed, 0])
    big = _enlarged(photo)
    bh, bw = big.shape[:2]
    ox = (bw - REC_W) // 2 + int(rng.integers(-30, 31))
    oy = (bh - REC_H) // 2 + int(rng.integers(-30, 31))
    recognition = np.ascontiguousarray(big[oy : oy + REC_H, ox : ox + REC_W])
    angles = np.sort(rng.uniform(0, 2 * np.pi, 14))
    radii = RADIUS_PX * rng.uniform(0.75, 1.0, 14)
    outline = np.stack([REC_W / 2 + radii * np.cos(angles), REC_H / 2 + 0.8 * radii * np.sin(angles)], axis=1).astype(
        np.float32
    )
    a, s = rng.uniform(-np.pi, np.pi), rng.uniform(0.9, 1.9)
    turn = np.eye(3)
    turn[:2, :2] = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    tilt = np.eye(3)
    tilt[2, :2] = rng.uniform(-1e-4, 1e-4, 2)
    at = _translation(SORT_W / 2 + rng.uniform(-150, 150), SORT_H / 2 + rng.uniform(-100, 100))
    h = at @ turn @ tilt @ _translation(-REC_W / 2, -REC_H / 2)
    return Views(seed, light, big, (ox, oy), recognition, outline, h / h[2, 2], float(s))


def _assert_refused(result: LocateResult, what: str) -> None:
    where = None if result.polygon is None else np.round(result.polygon.mean(axis=0), 1).tolist()
    assert not result.found, f"{what}: found at {where} (appearance {result.appearance}, {result.summary()})"


# --- right places --------------------------------------------------------------------------------------------


RIGHT = [
    ("astronaut", "gain"),
    ("coffee", "gamma"),
    ("rocket", "gradient"),
    ("chelsea", "noise"),
    ("fruits", "jpeg"),
    ("starry_night", "all"),
    ("graf1", "all"),
    ("home", "all"),
]


@pytest.mark.parametrize(("name", "light"), RIGHT)
def test_the_right_place_is_found_under_relighting(
    photos: dict[str, np.ndarray], locator: Locator, name: str, light: str
) -> None:
    pair = views(photos[name], seed=list(photos).index(name), light=light).right()
    result = pair.located(locator)
    assert result.found and result.polygon is not None, result.summary()
    error = float(np.linalg.norm(result.polygon.mean(axis=0) - pair.centre))
    assert error <= CENTRE_TOLERANCE_PX, (error, result.summary())
    assert result.appearance is not None and result.appearance >= MIN_APPEARANCE


# --- wrong places ----------------------------------------------------------------------------------------------

WRONG: list[tuple[str, str, str]] = [
    ("other_photo", "astronaut", "rocket"),
    ("other_photo", "baboon", "starry_night"),
    ("other_photo", "graf1", "leuvenA"),
    ("cut_out", "coffee", "fruits"),
    ("cut_out", "home", "chelsea"),
    ("look_alike", "baboon", ""),
    ("look_alike", "starry_night", ""),
    ("look_alike", "fruits", ""),
    ("look_alike", "brick", ""),
]


def _wrong_pair(photos: dict[str, np.ndarray], kind: str, name: str, other: str) -> PhotoPair:
    v = views(photos[name], seed=100 + list(photos).index(name), light="all")
    make: dict[str, Callable[[], PhotoPair]] = {
        "other_photo": lambda: v.other_photo(photos[other]),
        "cut_out": lambda: v.cut_out(photos[other]),
        "look_alike": v.look_alike,
    }
    return make[kind]()


@pytest.mark.slow  # 2-5 s each: a refused target runs every fallback (turned copies, the second opinion)
@pytest.mark.parametrize(("kind", "name", "other"), WRONG)
def test_a_place_without_the_target_is_refused(
    photos: dict[str, np.ndarray], locator: Locator, kind: str, name: str, other: str
) -> None:
    pair = _wrong_pair(photos, kind, name, other)
    _assert_refused(pair.located(locator), f"{name} in {kind} {other}")


# A texture that repeats (rows of windows) has places that look like the target to every check: the matches agree
# on one transform there and the texture correlates above min_appearance (0.57 here, 307 px from the target's place).
@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="a repeat of a periodic texture passes every check (issue 35: GD-LA)")
def test_a_look_alike_in_a_repeating_texture_is_refused(photos: dict[str, np.ndarray], locator: Locator) -> None:
    pair = _wrong_pair(photos, "look_alike", "building", "")
    _assert_refused(pair.located(locator), "building look-alike")


# --- the appearance score: right and wrong places -----------------------------------------------------------------


def _turned(pair: PhotoPair, deg: float) -> np.ndarray:
    c = pair.centre
    return np.vstack([cv2.getRotationMatrix2D((float(c[0]), float(c[1])), deg, 1.0), [0, 0, 1]]) @ pair.homography


@pytest.mark.slow  # ~10 s: 126 views of 1024 x 768, relit
def test_appearance_separates_right_and_wrong_places_on_real_photos(photos: dict[str, np.ndarray]) -> None:
    """Every GD-PH photo under two lights each, the score under the true homography (right) and under the same
    homography where the target is not (wrong): another photo in its place, a patch of the same photo beside it,
    or the right view off by 30 px or turned 90 deg. The right places score far above min_appearance, the wrong
    ones far below it. Registration error costs score: a fit 2 px off keeps it above the threshold."""
    names = list(photos)
    right: dict[str, float] = {}
    wrong: dict[str, list[float]] = {"other photo": [], "look-alike": [], "30 px off": [], "turned 90": []}
    off: dict[float, list[float]] = {1.0: [], 2.0: [], 4.0: []}
    for i, name in enumerate(names):
        for k in range(2):
            light = LIGHTS[(2 * i + k) % len(LIGHTS)]
            v = views(photos[name], seed=1000 + 2 * i + k, light=light)
            pair = v.right()
            scores = {
                "other photo": v.cut_out(photos[names[(i + 1 + k) % len(names)]]).appearance(),
                "look-alike": v.look_alike().appearance(),
                "30 px off": pair.appearance(_translation(30.0, -20.0) @ pair.homography),
                "turned 90": pair.appearance(_turned(pair, 90.0)),
            }
            score = pair.appearance()
            assert score is not None and all(s is not None for s in scores.values()), (name, light)
            right[f"{name}/{light}"] = score
            for what, s in scores.items():
                wrong[what].append(float(s))  # type: ignore[arg-type]
            for px in off:
                s = pair.appearance(_translation(px * 0.6, px * 0.8) @ pair.homography)
                off[px].append(float(s))  # type: ignore[arg-type]
    r = np.array(list(right.values()))
    print(
        f"\nappearance, right places ({len(r)}): min {r.min():.3f} p5 {np.percentile(r, 5):.3f} "
        f"median {np.median(r):.3f}"
    )
    print("  lowest: " + ", ".join(f"{k} {s:.3f}" for k, s in sorted(right.items(), key=lambda kv: kv[1])[:4]))
    for what, values in wrong.items():
        w = np.array(values)
        print(
            f"appearance, {what} ({len(w)}): max {w.max():.3f} p95 {np.percentile(w, 95):.3f} median {np.median(w):.3f}"
        )
    for px, values in off.items():
        o = np.array(values)
        print(f"appearance, right place {px:.0f} px off ({len(o)}): min {o.min():.3f} median {np.median(o):.3f}")
    assert r.min() > MIN_APPEARANCE + 0.3, sorted(right.items(), key=lambda kv: kv[1])[:3]
    for what, values in wrong.items():
        assert max(values) < MIN_APPEARANCE - 0.2, (what, max(values))
    assert min(off[2.0]) > MIN_APPEARANCE, min(off[2.0])


# --- real pairs ----------------------------------------------------------------------------------------------------


def _ellipse(cx: float, cy: float, ax: float = 110.0, ay: float = 90.0) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    return np.stack([cx + ax * np.cos(a), cy + ay * np.sin(a)], axis=1).astype(np.float32)


def _graf_h13() -> np.ndarray:
    """graf1 -> graf3's published homography (H1to3p.xml: OpenCV 5 no longer reads that old XML layout)."""
    path = _doc_folder() / "H1to3p.xml"
    if not path.is_file():
        _fail_or_skip(f"{path} not found: install the package opencv-doc")
    data = re.search(r"<data>(.*?)</data>", path.read_text(), re.S)
    assert data is not None, path
    return np.array(data.group(1).split(), np.float64).reshape(3, 3)


@pytest.mark.parametrize(
    ("centre", "light", "expect"),
    [((400.0, 300.0), "", None), ((400.0, 300.0), "all", None), ((550.0, 350.0), "", "anisotropic")],
)
def test_graffiti_with_its_published_homography(
    locator: Locator, centre: tuple[float, float], light: str, expect: str | None
) -> None:
    """graf1 -> graf3, a real viewpoint change of about 40 degrees: where the published homography has a shape a
    flat rock seen from above can have, the target is found within the tolerance, relit or not; where it shears
    more than max_anisotropy allows, it is refused for its shape, never found somewhere else."""
    g1, g3, h13 = _doc_image("graf1.png"), _doc_image("graf3.png"), _graf_h13()
    sorting = g3 if not light else relit(g3, np.random.default_rng(7), light)
    outline = _ellipse(*centre)
    result = locator.locate(g1, outline, sorting, None, None)
    if expect is None:
        assert result.found and result.polygon is not None, result.summary()
        error = float(np.linalg.norm(result.polygon.mean(axis=0) - project_points(h13, outline).mean(axis=0)))
        assert error <= CENTRE_TOLERANCE_PX, (error, result.summary())
    else:
        assert not result.found and result.reason == expect, result.summary()


def _sift_reference(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, int]:
    sift = cv2.SIFT.create(nfeatures=4000)
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    good = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
    src = np.array([ka[m.queryIdx].pt for m in good], np.float32)
    dst = np.array([kb[m.trainIdx].pt for m in good], np.float32)
    h, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 1.5, confidence=0.9999, maxIters=20000)
    return h, int(mask.sum())


def test_box_in_a_cluttered_scene(locator: Locator) -> None:
    """box -> box_in_scene, a real tilted box among other objects (more perspective than max_perspective_ratio:
    only the similarity fallback can take it): found, it is where an independent SIFT fit puts it; against a
    scene without the box, refused."""
    box, scene = _doc_image("box.png"), _doc_image("box_in_scene.png")
    reference, support = _sift_reference(box, scene)
    assert support >= 50, support
    outline = np.array([[10, 10], [313, 10], [313, 212], [10, 212]], np.float32)
    found = locator.locate(box, outline, scene, None, None)
    if found.found:
        assert found.polygon is not None
        error = float(np.linalg.norm(found.polygon.mean(axis=0) - project_points(reference, outline).mean(axis=0)))
        assert error <= 5.0, (error, found.summary())
    _assert_refused(locator.locate(box, outline, _doc_image("graf3.png"), None, None), "box in graf3")
