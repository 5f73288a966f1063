"""The synthetic scene generator: conventions, determinism, and that a rock can be relocated by matching.

The relocation test is the acceptance check of the simulator: a target photographed by the recognition
camera is found again in the sorting image with AKAZE + ratio test + PROSAC, to within 3 mm and 2 deg.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from simulator.scene import (
    BeltTexture,
    CameraModel,
    Lighting,
    NoiseBank,
    Pose2D,
    Rock,
    RockFactory,
    RockKind,
    SceneRenderer,
    apply_lighting,
    outline_rect,
    place_touching,
    polygons_overlap,
    recognition_view,
    scatter_rocks,
)

SORT_CAM = CameraModel.looking_down((1440, 1080), (0.0, 0.0), 0.5, tilt_deg=(3.0, 2.0))
REC_CAM = CameraModel.looking_down((455, 360), (0.0, 0.0), 0.8)
REC_LIGHT = Lighting(gain=1.05, gamma=0.95, offset=2.0, noise_sigma=1.5, specular=0.15)
SORT_LIGHT = Lighting(gain=0.8, gamma=1.2, gradient=0.3, gradient_angle_deg=30.0, noise_sigma=3.0)
MOVE = (30.0, -15.0, 35.0)  # target displacement between the views: dx mm, dy mm, dtheta deg


@pytest.fixture(scope="module", params=[False, True], ids=["default", "fast"])
def renderer(request: pytest.FixtureRequest) -> SceneRenderer:
    """The benchmark datasets' renderer and the simulated cameras' (``fast``): a rock is found in both."""
    return SceneRenderer(BeltTexture(seed=11), fast=request.param)


@dataclass(frozen=True)
class Case:
    rec_image: np.ndarray
    rec_outline_px: np.ndarray
    sort_image: np.ndarray
    target: Rock
    rec_pose: Pose2D
    sort_pose: Pose2D
    render_s: float


def _angle_diff(a: float, b: float) -> float:
    """Difference of two rectangle directions, modulo 180 deg."""
    return abs((a - b + 90.0) % 180.0 - 90.0)


def build_case(renderer: SceneRenderer, seed: int, kind: RockKind) -> Case:
    factory = RockFactory(seed)
    rng = np.random.default_rng(seed)
    target = factory.make(kind, 0, size_mm=float(rng.uniform(130.0, 180.0)), aspect=float(rng.uniform(1.3, 1.6)))
    kinds: list[RockKind] = ["coal", "gangue", "gangue", "coal"]
    clutter = [factory.make(k, i, size_mm=float(rng.uniform(70.0, 120.0))) for i, k in enumerate(kinds, start=1)]
    rec_pose = Pose2D(float(rng.uniform(-20, 20)), float(rng.uniform(-15, 15)), float(rng.uniform(-180, 180)))

    # Recognition view: two neighbours touch the target, two more lie nearby.
    t_out = target.outline_world(rec_pose)
    p1 = place_touching(t_out, clutter[0], rng)
    p2 = place_touching(t_out, clutter[1], rng, avoid=[clutter[0].outline_world(p1)])
    occupied = [t_out, clutter[0].outline_world(p1), clutter[1].outline_world(p2)]
    near = scatter_rocks(clutter[2:], ((-180.0, -140.0), (180.0, 140.0)), rng, avoid=occupied)
    rec_clutter = [(clutter[0], p1), (clutter[1], p2), *near]
    rec_image, rec_outline = recognition_view(renderer, REC_CAM, target, rec_pose, rec_clutter, 500.0, REC_LIGHT, rng)

    # Sorting view: the target moved and turned; its neighbours came along but jostled, still touching;
    # the other clutter and more rocks lie elsewhere on the belt (12 rocks in all).
    sort_pose = rec_pose.moved(*MOVE)
    s_out = target.outline_world(sort_pose)
    q1 = place_touching(s_out, clutter[0], rng)
    q2 = place_touching(s_out, clutter[1], rng, avoid=[clutter[0].outline_world(q1)])
    occupied = [s_out, clutter[0].outline_world(q1), clutter[1].outline_world(q2)]
    extra = [factory.make("coal" if i % 2 else "gangue", 10 + i) for i in range(7)]
    others = scatter_rocks([*clutter[2:], *extra], ((-330.0, -240.0), (330.0, 240.0)), rng, avoid=occupied)
    scene = [(target, sort_pose), (clutter[0], q1), (clutter[1], q2), *others]
    t0 = time.perf_counter()
    sort_image = renderer.render(SORT_CAM, scene, 2030.0, SORT_LIGHT, rng)
    render_s = time.perf_counter() - t0
    return Case(rec_image, rec_outline, sort_image, target, rec_pose, sort_pose, render_s)


@dataclass(frozen=True)
class Relocation:
    inliers: int
    matches: int
    centre_error_mm: float
    angle_error_deg: float


def _detector() -> tuple[cv2.Feature2D, int, str]:
    """AKAZE where this OpenCV has it; OpenCV 5 moved AKAZE to contrib (opencv#25292), so SIFT otherwise."""
    create = getattr(cv2, "AKAZE_create", None) or getattr(getattr(cv2, "xfeatures2d", None), "AKAZE_create", None)
    if create is not None:
        return create(), cv2.NORM_HAMMING, "AKAZE"
    return cv2.SIFT.create(), cv2.NORM_L2, "SIFT"


def relocate(case: Case) -> Relocation:
    detector, norm, _ = _detector()
    rec_grey = cv2.cvtColor(case.rec_image, cv2.COLOR_BGR2GRAY)
    sort_grey = cv2.cvtColor(case.sort_image, cv2.COLOR_BGR2GRAY)
    mask = np.zeros(rec_grey.shape, dtype=np.uint8)
    cv2.fillPoly(mask, [np.round(case.rec_outline_px).astype(np.int32)], 255)
    kp1, d1 = detector.detectAndCompute(rec_grey, mask)
    kp2, d2 = detector.detectAndCompute(sort_grey, None)
    assert d1 is not None and d2 is not None and len(kp1) >= 30, f"too few recognition keypoints: {len(kp1)}"
    pairs = cv2.BFMatcher(norm).knnMatch(d1, d2, k=2)
    good = []
    for pair in pairs:
        if len(pair) == 2 and pair[0].distance < 0.85 * pair[1].distance:
            good.append((pair[0].distance / max(pair[1].distance, 1e-6), pair[0]))
    good.sort(key=lambda g: g[0])  # PROSAC wants the most confident matches first
    assert len(good) >= 10, f"too few ratio-test matches: {len(good)}"
    src = np.array([kp1[m.queryIdx].pt for _, m in good], dtype=np.float32)
    dst = np.array([kp2[m.trainIdx].pt for _, m in good], dtype=np.float32)
    h, inl = cv2.findHomography(src, dst, cv2.USAC_PROSAC, 3.0)
    assert h is not None
    mapped = cv2.perspectiveTransform(case.rec_outline_px.reshape(-1, 1, 2).astype(np.float64), h).reshape(-1, 2)
    est = outline_rect(SORT_CAM.image_to_world(mapped))
    truth = outline_rect(case.target.outline_world(case.sort_pose))
    return Relocation(
        inliers=int(inl.sum()),
        matches=len(good),
        centre_error_mm=math.dist(est[0], truth[0]),
        angle_error_deg=_angle_diff(est[2], truth[2]),
    )


@pytest.mark.parametrize("kind", ["gangue", "coal"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_target_is_relocated_by_feature_matching(renderer: SceneRenderer, seed: int, kind: RockKind) -> None:
    case = build_case(renderer, seed, kind)
    assert case.rec_image.shape == (360, 455, 3) and case.sort_image.shape == (1080, 1440, 3)
    r = relocate(case)
    print(
        f"{_detector()[2]} seed={seed} kind={kind}: inliers={r.inliers}/{r.matches} "
        f"centre_err={r.centre_error_mm:.2f} mm angle_err={r.angle_error_deg:.2f} deg "
        f"render={case.render_s * 1000:.0f} ms"
    )
    assert r.inliers >= 30
    assert r.centre_error_mm < 3.0
    assert r.angle_error_deg < 2.0


def test_rendering_is_deterministic() -> None:
    belt = BeltTexture(seed=5, period_mm=800.0, width_mm=600.0)
    renderer = SceneRenderer(belt)
    rocks = [RockFactory(4).make("gangue", 0), RockFactory(4).make("coal", 1)]
    again = [RockFactory(4).make("gangue", 0), RockFactory(4).make("coal", 1)]
    assert np.array_equal(rocks[0].texture, again[0].texture)
    assert np.array_equal(rocks[1].outline_mm, again[1].outline_mm)
    poses = [Pose2D(-60.0, 10.0, 30.0), Pose2D(90.0, -20.0, -75.0)]
    light = Lighting(gain=0.9, gamma=1.1, gradient=0.2, noise_sigma=2.5, specular=0.3, blur_px=1.5, jpeg_quality=90)
    cam = CameraModel.looking_down((640, 480), (0.0, 0.0), 0.6, tilt_deg=(2.0, -1.0))

    def frame(seed: int, scene: list[Rock]) -> np.ndarray:
        return renderer.render(cam, list(zip(scene, poses, strict=True)), 123.0, light, np.random.default_rng(seed))

    first = frame(9, rocks)
    assert np.array_equal(first, frame(9, again))
    assert np.array_equal(
        first,
        SceneRenderer(BeltTexture(seed=5, period_mm=800.0, width_mm=600.0)).render(
            cam, list(zip(again, poses, strict=True)), 123.0, light, np.random.default_rng(9)
        ),
    )
    assert not np.array_equal(first, frame(10, rocks))  # the noise follows the frame's generator
    other = RockFactory(5).make("gangue", 0).texture  # another factory seed, another rock
    assert other.shape != rocks[0].texture.shape or not np.array_equal(other, rocks[0].texture)


def test_belt_moves_with_offset_and_wraps() -> None:
    belt = BeltTexture(seed=2, period_mm=800.0, width_mm=600.0)
    cam = CameraModel.looking_down((400, 300), (0.0, 0.0), 0.5)  # 2 px/mm, no tilt: a pure shift
    a = belt.render(cam, 100.0)
    b = belt.render(cam, 110.0)  # belt travelled 10 mm = 20 px towards +x
    assert np.array_equal(a[:, :-20], b[:, 20:])
    assert np.array_equal(a, belt.render(cam, 100.0 + belt.period_mm))
    assert np.array_equal(a, belt.render(cam, 100.0 - 3 * belt.period_mm))


def test_fast_belt_is_the_belt_within_a_grey_level() -> None:
    """The simulated cameras' belt (a window of the tile, constant border) against the wrapping warp, at
    offsets whose view crosses the tile's seam and at one past a period."""
    belt = BeltTexture(seed=2, period_mm=800.0, width_mm=600.0)
    tilted = CameraModel.looking_down((480, 360), (0.0, 0.0), 0.75, tilt_deg=(3.0, 2.0))
    wide = CameraModel.looking_down((700, 500), (0.0, 0.0), 1.0)  # 700 mm of an 800 mm period
    for cam in (tilted, wide):
        for offset in (0.0, 123.4, 399.9, 799.9, 1333.3, -50.0):
            fast = belt.render(cam, offset, fast=True)
            diff = np.abs(fast.astype(int) - belt.render(cam, offset))
            assert diff.max() <= 1 and (diff > 0).mean() < 0.05, (offset, diff.max(), (diff > 0).mean())
        assert np.array_equal(belt.render(cam, 123.4, fast=True), belt.render(cam, 123.4 + belt.period_mm, fast=True))
    straight = CameraModel.looking_down((400, 300), (0.0, 0.0), 0.5)
    a, b = belt.render(straight, 100.0, fast=True), belt.render(straight, 110.0, fast=True)
    assert np.array_equal(a[:, :-20], b[:, 20:])  # 10 mm of travel, 20 px towards +x


def test_fast_renderer_draws_the_same_scene() -> None:
    """The simulated cameras' renderer (vectorised warps, 8-bit blends) against the default, with the same
    draws: within two grey levels, and rarely off by any."""
    belt = BeltTexture(seed=5, period_mm=800.0, width_mm=600.0)
    factory = RockFactory(4)
    rocks = [factory.make("gangue", 0), factory.make("coal", 1), factory.make("gangue", 2, size_mm=60.0)]
    poses = [Pose2D(-60.0, 10.0, 30.0), Pose2D(90.0, -20.0, -75.0), Pose2D(170.0, 120.0, 10.0)]  # one at the edge
    light = Lighting(gain=0.9, gamma=1.1, gradient=0.2, noise_sigma=0.0, specular=0.3)
    cam = CameraModel.looking_down((640, 480), (0.0, 0.0), 0.6, tilt_deg=(2.0, -1.0))
    scene = list(zip(rocks, poses, strict=True))
    default = SceneRenderer(belt).render(cam, scene, 123.0, light, np.random.default_rng(3))
    fast = SceneRenderer(belt, fast=True).render(cam, scene, 123.0, light, np.random.default_rng(3))
    diff = np.abs(fast.astype(int) - default)
    assert diff.max() <= 2 and (diff > 0).mean() < 0.05, (diff.max(), (diff > 0).mean())
    bare = SceneRenderer(belt, fast=True).render(cam, [], 123.0, light, np.random.default_rng(3))
    assert np.abs(fast.astype(int) - bare).max() > 50  # the rocks are there
    # A camera process renders on one OpenCV thread, the in-process render on the default pool: same pixels.
    threads = cv2.getNumThreads()
    try:
        for n in (1, 2, 3):
            cv2.setNumThreads(n)
            again = SceneRenderer(belt, fast=True).render(cam, scene, 123.0, light, np.random.default_rng(3))
            assert np.array_equal(again, fast), n
    finally:
        cv2.setNumThreads(threads)


def test_noise_bank_keeps_sigma_and_differs_per_exposure() -> None:
    flat = np.full((120, 160, 3), 100, dtype=np.uint8)
    light = Lighting(noise_sigma=3.0)
    bank = NoiseBank(np.random.default_rng(1), 4 * flat.size)
    rng = np.random.default_rng(2)
    frames = [apply_lighting(flat, light, rng, bank).astype(float) for _ in range(4)]
    for f in frames:
        assert abs(f.mean() - 100.0) < 0.2 and abs(f.std() - 3.0) < 0.2
    assert all(not np.array_equal(frames[i], frames[i + 1]) for i in range(3))
    # The whole-bank table kept for a repeated sigma reads the same samples as a fresh pass over the stretch.
    again = NoiseBank(np.random.default_rng(1), 4 * flat.size)
    rng_a, rng_b = np.random.default_rng(7), np.random.default_rng(7)
    for sigma in (2.0, 2.0, 2.0, 1.5, 2.0):
        first = bank.noise(rng_a, flat.shape, sigma)
        assert np.array_equal(first, NoiseBank(np.random.default_rng(1), bank.size).noise(rng_b, flat.shape, sigma))
        assert np.array_equal(
            again.noise(np.random.default_rng(0), flat.shape, sigma),
            again.noise(np.random.default_rng(0), flat.shape, sigma),
        )
    with pytest.raises(ValueError, match="cannot hold"):
        bank.noise(rng, (300, 300, 3), 3.0)
    with pytest.raises(ValueError, match="positive"):
        NoiseBank(rng, 0)


def test_outline_rect_convention() -> None:
    base = np.array([[-50.0, -20.0], [50.0, -20.0], [50.0, 20.0], [-50.0, 20.0]])
    for theta in (-135.0, -90.0, -60.0, -1.0, 0.0, 30.0, 45.0, 89.0, 90.0, 120.0, 179.0):
        (cx, cy), (length, width), angle = outline_rect(Pose2D(5.0, -7.0, theta).transform(base))
        expected = (theta + 90.0) % 180.0 - 90.0
        expected = 90.0 if expected == -90.0 else expected
        assert math.isclose(cx, 5.0, abs_tol=1e-3) and math.isclose(cy, -7.0, abs_tol=1e-3)
        assert math.isclose(length, 100.0, rel_tol=1e-4) and math.isclose(width, 40.0, rel_tol=1e-4)
        assert -90.0 < angle <= 90.0
        assert _angle_diff(angle, expected) < 1e-3, (theta, angle)
    factory = RockFactory(3)
    for i in range(6):
        rock = factory.make("coal" if i % 2 else "gangue", i)
        (_, _), (length, width), angle = outline_rect(rock.outline_mm)
        assert length >= width and -90.0 < angle <= 90.0


def test_rock_geometry() -> None:
    factory = RockFactory(8)
    for i in range(8):
        rock = factory.make("coal" if i % 2 else "gangue", i)
        pts = rock.outline_mm
        area = 0.5 * float(np.dot(pts[:, 0], np.roll(pts[:, 1], -1)) - np.dot(pts[:, 1], np.roll(pts[:, 0], -1)))
        assert area > 0  # counter-clockwise
        assert 60.0 <= rock.size_mm <= 220.0
        assert np.linalg.norm(pts.mean(axis=0)) < 0.1 * rock.size_mm
        h, w = rock.texture.shape[:2]
        ox, oy = rock.texture_origin_mm
        assert pts[:, 0].min() >= ox and pts[:, 1].min() >= oy
        assert pts[:, 0].max() <= ox + (w - 1) / rock.texture_px_per_mm
        assert pts[:, 1].max() <= oy + (h - 1) / rock.texture_px_per_mm
    assert RockFactory(8).make("coal", 3, size_mm=150.0).size_mm == pytest.approx(150.0, rel=1e-3)


def test_camera_model() -> None:
    cam = CameraModel.looking_down((1440, 1080), (100.0, -50.0), 0.5, tilt_deg=(3.0, 2.0))
    centre = cam.world_to_image([[100.0, -50.0]])[0]
    assert np.allclose(centre, (719.5, 539.5), atol=1e-6)
    assert cam.px_per_mm_at((100.0, -50.0)) == pytest.approx(2.0, rel=1e-6)
    pts = np.array([[0.0, 0.0], [250.0, -120.0], [-80.0, 200.0]])
    assert np.allclose(cam.image_to_world(cam.world_to_image(pts)), pts, atol=1e-6)
    # Image x follows world x (travel to the right), image y follows world y.
    a, b, c = cam.world_to_image([[100.0, -50.0], [110.0, -50.0], [100.0, -40.0]])
    assert b[0] > a[0] + 15 and abs(b[1] - a[1]) < 2 and c[1] > a[1] + 15 and abs(c[0] - a[0]) < 2
    # Tilt gives perspective: the scale varies across the view.
    corners = [cam.px_per_mm_at(tuple(p)) for p in cam.footprint_world()]
    assert max(corners) / min(corners) > 1.05
    turned = CameraModel.looking_down((640, 480), (0.0, 0.0), 1.0, yaw_deg=90.0)
    o, e = turned.world_to_image([[0.0, 0.0], [10.0, 0.0]])
    assert abs(e[0] - o[0]) < 1e-6 and e[1] < o[1] - 9.9  # the scene appears turned by -yaw


def test_placement_helpers() -> None:
    factory = RockFactory(6)
    a, b = factory.make("gangue", 0), factory.make("coal", 1)
    rng = np.random.default_rng(0)
    anchor = a.outline_world(Pose2D(0.0, 0.0, 10.0))
    for _ in range(5):
        pose = place_touching(anchor, b, rng)
        other = b.outline_world(pose)
        assert not polygons_overlap(anchor, other)
        assert polygons_overlap(anchor, other, clearance_mm=0.5)  # touching: within half a millimetre
    placed = scatter_rocks([factory.make("coal", i) for i in range(2, 8)], ((-300, -200), (300, 200)), rng)
    outlines = [r.outline_world(p) for r, p in placed]
    assert len(placed) >= 4
    for i in range(len(outlines)):
        for j in range(i + 1, len(outlines)):
            assert not polygons_overlap(outlines[i], outlines[j])


def test_rocks_outside_the_view_are_culled() -> None:
    belt = BeltTexture(seed=1, period_mm=800.0, width_mm=600.0)
    renderer = SceneRenderer(belt)
    cam = CameraModel.looking_down((320, 240), (0.0, 0.0), 0.5)
    rock = RockFactory(1).make("gangue", 0, size_mm=80.0)
    quiet = Lighting(noise_sigma=0.0)
    bare = renderer.render(cam, [], 0.0, quiet, np.random.default_rng(0))
    far = renderer.render(cam, [(rock, Pose2D(2000.0, 0.0, 0.0))], 0.0, quiet, np.random.default_rng(0))
    near = renderer.render(cam, [(rock, Pose2D(0.0, 0.0, 0.0))], 0.0, quiet, np.random.default_rng(0))
    assert np.array_equal(bare, far)
    assert not np.array_equal(bare, near)


def test_lighting_effects() -> None:
    flat = np.full((120, 160, 3), 100, dtype=np.uint8)
    rng = np.random.default_rng(0)
    assert np.array_equal(apply_lighting(flat, Lighting(noise_sigma=0.0), rng), flat)
    dim = apply_lighting(flat, Lighting(gain=0.8, noise_sigma=0.0), rng)
    assert np.all(np.abs(dim.astype(int) - 80) <= 1)
    dark = apply_lighting(flat, Lighting(gamma=1.2, noise_sigma=0.0), rng)
    assert np.all(np.abs(dark.astype(int) - round(255 * (100 / 255) ** 1.2)) <= 1)
    along_x = apply_lighting(flat, Lighting(gradient=0.4, gradient_angle_deg=0.0, noise_sigma=0.0), rng)
    assert along_x[60, 150, 1] > along_x[60, 80, 1] + 10 > along_x[60, 10, 1] + 20
    along_y = apply_lighting(flat, Lighting(gradient=0.4, gradient_angle_deg=90.0, noise_sigma=0.0), rng)
    assert along_y[110, 80, 1] > along_y[10, 80, 1] + 20 and abs(int(along_y[60, 10, 1]) - along_y[60, 150, 1]) <= 1
    noisy = apply_lighting(flat, Lighting(noise_sigma=3.0), rng).astype(float)
    assert abs(noisy.mean() - 100.0) < 0.2 and abs(noisy.std() - 3.0) < 0.2
    blurred = apply_lighting(
        np.tile(np.array([0, 255], np.uint8).repeat(4), (8, 10))[:, :, None].repeat(3, 2),
        Lighting(blur_px=4.0, noise_sigma=0.0),
        rng,
    )
    assert blurred[:, 2:-2].min() > 0 and blurred[:, 2:-2].max() < 255  # smeared along x
    jpeg = apply_lighting(flat, Lighting(noise_sigma=2.0, jpeg_quality=80), rng)
    assert jpeg.shape == flat.shape and jpeg.dtype == np.uint8
    a = Lighting.random(np.random.default_rng(3), strength=1.0)
    assert a == Lighting.random(np.random.default_rng(3), strength=1.0)
    assert Lighting.random(np.random.default_rng(3), strength=0.0).gain == 1.0
    with pytest.raises(ValueError):
        Lighting(gradient=1.5)


def test_recognition_view_outline() -> None:
    renderer = SceneRenderer(BeltTexture(seed=1, period_mm=800.0, width_mm=600.0))
    rock = RockFactory(2).make("gangue", 0, size_mm=120.0)
    pose = Pose2D(10.0, -5.0, 40.0)
    image, outline = recognition_view(renderer, REC_CAM, rock, pose, [], 0.0, Lighting(), np.random.default_rng(1))
    assert image.shape == (360, 455, 3) and image.dtype == np.uint8
    assert outline.dtype == np.float32 and outline.shape == rock.outline_mm.shape
    assert np.allclose(REC_CAM.image_to_world(outline), rock.outline_world(pose), atol=1e-3)
