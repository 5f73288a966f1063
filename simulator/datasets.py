"""Benchmark pairs like the seed's: a recognition image and a sorting image of one target, with ground truth.

Datasets (named after the seed's, Section "Experiment"; each level is one test condition):

- GD-OT, object distance: the eye-in-hand sorting camera 80 / 70 / 60 / 50 cm above the belt (scale alpha, 0 deg).
- GD-ST, scale: 0.3 / 0.5 / 0.7 / 0.9 alpha at 50 cm, 0 deg.
- GD-RT, rotation: the target turned by an extra -90 / -45 / 0 / +45 / +90 deg between the cameras at 50 cm and
  alpha; plus "full", a turn drawn uniformly from 0..360 deg (a rock can land any way up).
- GD-CX, complex belt at 50 cm, alpha, 0 deg: "water" (glossy stains, wet rocks), "slag" (coal fines and lumps
  on the belt and stuck to the rocks), "foreign" (wood, rubber, metal, plastic, some touching the target), and
  "mixed": all three, with harsher lighting, blur and JPEG, at a distance, scale and turn drawn per pair
  (50-80 cm, 0.7-1 alpha, -90..90 deg), as the seed's complex-belt figures mix those conditions.
  The seed sets 50 cm / alpha / 0 deg for its scale and rotation sets, and those defaults hold here wherever a
  dataset does not vary a condition.
- GD-PH, held-out validation (VALIDATION_DATASETS, not in DATASETS: no training data generator renders it):
  every rock dressed in a real photograph that no simulated texture and no fine-tuning used
  (simulator.photos: Debian's opencv-doc images, other scikit-image photos), at "plain" (50 cm, 0 deg),
  "turned" (0..360 deg), "scaled" (50-80 cm, 0.5-0.9 alpha drawn) and "mixed" (GD-CX mixed's conditions).
  It checks that a matcher tuned on the simulator's rocks is not merely tuned to their textures.
- The harder levels (CHALLENGE_DATASETS, not in DATASETS; simulator.hard_scenes has their pieces), each ending
  with "absent": its hardest level's scene without the target in the sorting image (picked or fell off):
  GD-SL large slip (the rock 0.22-0.3 m / 0.3-1 m from its prediction, outside the search box, the camera at
  80 cm zoomed out just enough to hold it); GD-OC rocks lying on the target, hiding 10-30 % / 30-60 % of it;
  GD-LA 2-4 look-alikes (kind, size, elongation) within two rock widths / touching; GD-DU dust coat and haze,
  water film, motion blur of a 2-4 m/s belt over a 1/4000-1/250 s exposure, and all three. Each has a
  held-out twin NAME-HO (Dataset.held_out: the same levels from its own random streams) nothing is tuned on.

Cameras and conventions (world = the sorting camera's belt frame, mm, x along travel, y across, as in scene.py):

- Recognition camera: 455 x 360 px at 0.8 mm/px (as simulator.recognition), a crop holding the whole target but
  not centred on it.
- Sorting camera: 1440 x 1080 px, pinhole looking down, small random tilt (perspective). Object distance d sets
  the scale: mm_per_px = 0.5 * d / 60 cm (focal length 1200 px: 0.417 mm/px at 50 cm, 0.667 at 80 cm). Scale
  a (GD-ST) zooms the view out: mm_per_px = mm_per_px(50 cm) / a, so the target covers a times as many pixels
  along each axis (a^2 the area) as at nominal alpha = 1; the image stays 1440 x 1080 and shows more belt.
  Eye-in-hand: the robot brings the camera over the position the tracker predicts (+- 10 mm).
- Rotation: Pose2D theta turns from +x towards +y; with image x = world x and image y = world y (y down), a
  positive turn is clockwise on screen, the seed's positive direction.
- Between the cameras every target is disturbed (slip 15 mm, drift 10 mm, turn 4 deg: sigmas, clipped at 2.5
  sigma); the slip includes the rock lagging or leading at belt speed changes. The tracker does not know it:
  the predicted position is the recognised centre (+- 3 mm recognition noise), and the search box is built
  from it exactly as the service does (BeltGeometry.search_box, size_mm from the recognition, the default
  margin of 90 mm).
- Clutter: 1-3 rocks touching the target in both views (jostled between them), more rocks scattered over the
  belt (about 22 % cover), each with its own smaller disturbance. The target is never covered.
- Lighting differs between the cameras (gain, gamma, offset, gradient and vignetting, highlights), both get
  sensor noise, motion blur along travel, and JPEG half of the time.

Ground truth per pair: H (recognition px -> sorting px, exact for points on the target: both cameras see the
belt plane), the outline in both images, the sorting CameraModel, the true GraspPose (rect_pose of the outline
in belt mm) and the tracker's prediction with its search box.

Determinism: pair (dataset, level, index, seed) -> the same images bit for bit. Levels of one dataset share
the scene of an index (target, clutter, disturbance, lighting): they differ only in the condition varied.
Per-process caches (belt texture, rock pools, targets) make a pair cost about 0.1-0.3 s.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np

from appliance.tracker import TrackingSettings
from calibration.belt_geometry import BeltGeometry, GraspPose, rect_pose
from calibration.model import SortingCalibration
from simulator.hard_scenes import add_haze, dust_coat, log_uniform, motion_blur_px, place_occluders
from simulator.photos import clear_cache as clear_photo_cache
from simulator.photos import validation_photos
from simulator.recognition import RECOGNITION_MM_PER_PX, RECOGNITION_SIZE
from simulator.scene import (
    FOREIGN_MATERIALS,
    BeltContamination,
    BeltTexture,
    CameraModel,
    Float32Array,
    FloatArray,
    Image,
    Lighting,
    Pose2D,
    Rock,
    RockFactory,
    RockKind,
    SceneRenderer,
    apply_lighting,
    dusted,
    make_foreign_object,
    outline_rect,
    photographed,
    place_touching,
    polygons_overlap,
    random_slag,
    random_water_stains,
    wetted,
)

Box = tuple[int, int, int, int]

SORTING_SIZE = (1440, 1080)
REFERENCE_DISTANCE_CM = 60.0
REFERENCE_MM_PER_PX = 0.5  # at REFERENCE_DISTANCE_CM: a 1200 px focal length
DEFAULT_DISTANCE_CM = 50.0  # the seed's GD-ST and GD-RT conditions
SEARCH_MARGIN_MM: float = TrackingSettings().search_margin_mm  # what the service uses by default
QUICK_PAIRS = 3
FULL_PAIRS = 200

SLIP_MM, DRIFT_MM, TURN_DEG, CLIP_SIGMA = 15.0, 10.0, 4.0, 2.5
RECOGNITION_NOISE_MM = 3.0
ROBOT_POSITION_MM = 10.0
BELT_COVER = 0.22
HIDDEN_MARGIN = 0.02  # GD-OC aims this far inside its level's range: the placement lands within 1 % of the aim


def sorting_mm_per_px(distance_cm: float, alpha: float = 1.0) -> float:
    """Pinhole scale of the sorting camera: proportional to the object distance, divided by the scale alpha."""
    if distance_cm <= 0 or alpha <= 0:
        raise ValueError("distance_cm and alpha must be positive")
    return REFERENCE_MM_PER_PX * distance_cm / REFERENCE_DISTANCE_CM / alpha


# --------------------------------------------------------------------------------------------------
# Dataset definitions
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Level:
    """One condition. A tuple of several values is drawn from per pair; rotation is uniform in [lo, hi]."""

    name: str
    distances_cm: tuple[float, ...] = (DEFAULT_DISTANCE_CM,)
    alphas: tuple[float, ...] = (1.0,)
    rotation_deg: tuple[float, float] = (0.0, 0.0)
    water: bool = False
    slag: bool = False
    foreign: bool = False
    harsh: bool = False  # harsher lighting, blur and JPEG
    photo: bool = False  # every rock dressed in a real photograph (simulator.photos), the GD-PH validation set
    absent: bool = False  # the target is not in the sorting image (picked or fell off): the right answer is none
    slip_mm: tuple[float, float] | None = None  # GD-SL: the rock this far from its prediction (uniform)
    hidden: tuple[float, float] | None = None  # GD-OC: fraction of the target under rocks lying on it (uniform)
    look_alike_gap: tuple[float, float] | None = None  # GD-LA: look-alikes this many rock widths off the target
    dust: bool = False  # GD-DU: dust coat on the rocks, more at the sorting camera, and dust haze in its image
    water_film: bool = False  # GD-DU: the target and its neighbours wet at the sorting camera (dust sprays)
    speed_mps: tuple[float, float] | None = None  # GD-DU: belt speed (uniform) ...
    exposure_s: tuple[float, float] | None = None  # ... and exposure (log-uniform): blur = speed x exposure

    def describe(self) -> str:
        def vals(v: tuple[float, ...], unit: str) -> str:
            return f"{v[0]:g}{unit}" if len(v) == 1 else "/".join(f"{x:g}" for x in v) + unit + " (drawn)"

        lo, hi = self.rotation_deg
        rot = f"{lo:+g} deg" if lo == hi else f"{lo:g}..{hi:g} deg (uniform)"
        extra = [n for n, on in (("water", self.water), ("slag", self.slag), ("foreign", self.foreign)) if on]
        if self.harsh:
            extra.append("harsh light/blur/JPEG")
        if self.photo:
            extra.append("photographed surfaces")
        if self.slip_mm is not None:
            lo, hi = self.slip_mm
            extra.append(f"rock {lo / 1000:g}-{hi / 1000:g} m from its prediction")
        if self.hidden is not None:
            extra.append(f"{100 * self.hidden[0]:g}-{100 * self.hidden[1]:g} % of the target under rocks on it")
        if self.look_alike_gap is not None:
            lo, hi = self.look_alike_gap
            gap = "touching" if hi == 0 else f"{lo:g}-{hi:g} rock widths off"
            extra.append(f"2-4 look-alikes (same kind, size, texture family) {gap}")
        if self.dust:
            extra.append("dust coat and haze")
        if self.water_film:
            extra.append("water film")
        if self.speed_mps is not None and self.exposure_s is not None:
            extra.append(
                f"motion blur {self.speed_mps[0]:g}-{self.speed_mps[1]:g} m/s x "
                f"1/{1 / self.exposure_s[0]:.0f}-1/{1 / self.exposure_s[1]:.0f} s"
            )
        if self.absent:
            extra.append("target absent from the sorting image")
        alphas = vals(self.alphas, " alpha")
        if self.slip_mm is not None and len(self.alphas) > 1:  # GD-SL fits the zoom, it does not draw it
            alphas = "/".join(f"{x:g}" for x in self.alphas) + " alpha (the first that holds the rock)"
        return ", ".join([vals(self.distances_cm, " cm"), alphas, rot, *extra])


@dataclass(frozen=True)
class Dataset:
    name: str
    title: str
    code: int  # part of every random stream: datasets do not share scenes
    levels: tuple[Level, ...]
    held_out: bool = False  # a split that nothing is tuned or trained on (reported, never optimised against)

    def level(self, name: str) -> Level:
        for lv in self.levels:
            if lv.name == name:
                return lv
        raise KeyError(f"{self.name} has no level {name!r}; valid levels: {', '.join(self.level_names)}")

    @property
    def level_names(self) -> list[str]:
        return [lv.name for lv in self.levels]

    def level_index(self, name: str) -> int:
        return self.level_names.index(self.level(name).name)


DATASETS: dict[str, Dataset] = {
    d.name: d
    for d in (
        Dataset(
            "GD-OT", "object distance", 1, tuple(Level(f"{d}cm", distances_cm=(float(d),)) for d in (80, 70, 60, 50))
        ),
        Dataset("GD-ST", "scale", 2, tuple(Level(f"{a}alpha", alphas=(a,)) for a in (0.3, 0.5, 0.7, 0.9))),
        Dataset(
            "GD-RT",
            "rotation",
            3,
            (
                *(
                    Level(f"{r:+d}deg" if r else "0deg", rotation_deg=(float(r), float(r)))
                    for r in (-90, -45, 0, 45, 90)
                ),
                Level("full", rotation_deg=(0.0, 360.0)),
            ),
        ),
        Dataset(
            "GD-CX",
            "complex belt",
            4,
            (
                Level("water", water=True),
                Level("slag", slag=True),
                Level("foreign", foreign=True),
                Level(
                    "mixed",
                    distances_cm=(50.0, 60.0, 70.0, 80.0),
                    alphas=(0.7, 0.9, 1.0),
                    rotation_deg=(-90.0, 90.0),
                    water=True,
                    slag=True,
                    foreign=True,
                    harsh=True,
                ),
            ),
        ),
    )
}


# Held out: not in DATASETS, so neither the default benchmark nor any training data generator
# (lab.models.training iterates DATASETS) ever renders it; `gangue bench --datasets GD-PH` does.
VALIDATION_DATASETS: dict[str, Dataset] = {
    d.name: d
    for d in (
        Dataset(
            "GD-PH",
            "photographed surfaces (held out)",
            5,
            held_out=True,
            levels=(
                Level("plain", photo=True),
                Level("turned", rotation_deg=(0.0, 360.0), photo=True),
                Level("scaled", distances_cm=(50.0, 60.0, 70.0, 80.0), alphas=(0.5, 0.7, 0.9), photo=True),
                dataclasses.replace(DATASETS["GD-CX"].level("mixed"), photo=True),  # GD-CX mixed's conditions
            ),
        ),
    )
}


SLIP_ALPHAS = (1.0, 0.9, 0.7, 0.5, 0.4)  # GD-SL zooms out only as far as holding the rock needs (0.4: 1 m off)
SLIP_SPREAD_DEG = 25.0  # a large slip runs along travel, leading or lagging, within this of the belt's axis
SLIP_DISTANCE_CM = 80.0  # the sorting camera's highest, widest view
DU_SPEED_MPS = (2.0, 4.0)
DU_EXPOSURE_S = (1 / 4000, 1 / 250)


def _challenge_levels(family: str) -> tuple[Level, ...]:
    """The levels of one harder dataset; each ends with its absent-target variant."""
    if family == "GD-SL":
        far = Level("far", distances_cm=(SLIP_DISTANCE_CM,), alphas=SLIP_ALPHAS, slip_mm=(300.0, 1000.0))
        return (
            # 220 mm within 25 deg of travel puts the centre beyond the search box's half-size (95 + 90 mm at most).
            Level("outside", distances_cm=(SLIP_DISTANCE_CM,), alphas=SLIP_ALPHAS, slip_mm=(220.0, 300.0)),
            far,
            dataclasses.replace(far, name="absent", absent=True),
        )
    if family == "GD-OC":
        stacked = Level("stacked", hidden=(0.30, 0.60))
        return (
            Level("overlap", hidden=(0.10, 0.30)),
            stacked,
            dataclasses.replace(stacked, name="absent", absent=True),
        )
    if family == "GD-LA":
        near = Level("near", look_alike_gap=(0.0, 2.0))
        return (
            near,
            Level("touching", look_alike_gap=(0.0, 0.0)),
            dataclasses.replace(near, name="absent", absent=True),
        )
    if family == "GD-DU":
        mixed = Level("mixed", dust=True, water_film=True, speed_mps=DU_SPEED_MPS, exposure_s=DU_EXPOSURE_S)
        return (
            Level("dust", dust=True),
            Level("water-film", water_film=True),
            Level("blur", speed_mps=DU_SPEED_MPS, exposure_s=DU_EXPOSURE_S),
            mixed,
            dataclasses.replace(mixed, name="absent", absent=True),
        )
    raise KeyError(family)


_CHALLENGES = (
    ("GD-SL", "large slip and drift", 6),
    ("GD-OC", "occluded: touching, overlapping and stacked rocks", 7),
    ("GD-LA", "look-alike neighbours", 8),
    ("GD-DU", "dust, water film and motion blur", 9),
)
HELD_OUT_SUFFIX = "-HO"
HELD_OUT_CODE_OFFSET = 10  # the held-out split's own random streams: other scenes, the same conditions

# The harder levels: selectable by name (gangue bench --datasets GD-SL ...), not in the default run, and no
# training data generator renders them (that iterates DATASETS). Each has a held-out twin, NAME-HO: the same
# levels drawn from other random streams, which nothing is tuned on.
CHALLENGE_DATASETS: dict[str, Dataset] = {
    d.name: d
    for d in (
        *(Dataset(name, title, code, _challenge_levels(name)) for name, title, code in _CHALLENGES),
        *(
            Dataset(
                name + HELD_OUT_SUFFIX,
                f"{title} (held out)",
                code + HELD_OUT_CODE_OFFSET,
                _challenge_levels(name),
                held_out=True,
            )
            for name, title, code in _CHALLENGES
        ),
    )
}


def all_datasets() -> dict[str, Dataset]:
    """Every dataset by name: the seed's four, the validation set, the harder levels and their held-out splits."""
    return {**DATASETS, **VALIDATION_DATASETS, **CHALLENGE_DATASETS}


def held_out_datasets() -> list[str]:
    """The datasets nothing is tuned or trained on."""
    return [name for name, ds in all_datasets().items() if ds.held_out]


def get_dataset(name: str) -> Dataset:
    """A dataset by name (case-insensitive), the seed's, a validation set or a harder one; the error lists the
    valid names."""
    for key, ds in all_datasets().items():
        if key.lower() == name.strip().lower():
            return ds
    valid = ", ".join(all_datasets())
    raise KeyError(f"unknown dataset {name!r}; valid datasets: {valid}")


def pairs_per_level(quick: bool) -> int:
    return QUICK_PAIRS if quick else FULL_PAIRS


# --------------------------------------------------------------------------------------------------
# Scenes and pairs
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Conditions:
    distance_cm: float
    alpha: float
    rotation_deg: float  # extra turn of the target between the cameras, clockwise on screen positive
    mm_per_px: float  # sorting camera, at the image centre


@dataclass(frozen=True, eq=False)
class PairScene:
    """Everything a pair is rendered from (geometry, surfaces, lighting), before any pixel is drawn."""

    dataset: str
    level: str
    index: int
    seed: int
    conditions: Conditions
    recognition_camera: CameraModel
    sorting_camera: CameraModel
    target_kind: RockKind
    target_recognition: Rock  # the target's surface in each view (slag fines differ a little)
    target_sorting: Rock
    recognition_pose: Pose2D
    sorting_pose: Pose2D
    recognition_clutter: tuple[tuple[Rock, Pose2D], ...]
    sorting_clutter: tuple[tuple[Rock, Pose2D], ...]
    recognition_lighting: Lighting
    sorting_lighting: Lighting
    belt_offset_mm: float
    contamination: BeltContamination | None
    predicted_mm: tuple[float, float]  # where the tracker expects the target centre (sorting belt frame)
    size_mm: tuple[float, float]  # recognised length, width (what the recognition JSON carries)
    disturbance: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0))  # slip mm, drift mm, turn deg
    target_absent: bool = False  # the target is not drawn in the sorting view (picked or fell off)
    sorting_over: tuple[tuple[Rock, Pose2D], ...] = ()  # rocks lying on the target, drawn after it (GD-OC)
    hidden_fraction: float = 0.0  # of the target's belt area, under sorting_over
    look_alikes: tuple[tuple[Rock, Pose2D], ...] = ()  # GD-LA's look-alikes in the sorting view (also in clutter)
    haze: float = 0.0  # mean dust veil over the sorting image (GD-DU)
    speed_mps: float | None = None  # GD-DU's belt speed and exposure: sorting_lighting.blur_px is their blur
    exposure_s: float | None = None

    @property
    def homography(self) -> FloatArray:
        """True recognition px -> sorting px for points on the target (both cameras see the belt plane)."""
        h = (
            self.sorting_camera.homography_img_from_world
            @ self.sorting_pose.matrix()
            @ np.linalg.inv(self.recognition_pose.matrix())
            @ self.recognition_camera.homography_world_from_img
        )
        return np.asarray(h / h[2, 2], dtype=np.float64)

    @property
    def render_streams(self) -> tuple[np.random.Generator, np.random.Generator]:
        base = _stream_base(self.seed, get_dataset(self.dataset), self.index)
        li = get_dataset(self.dataset).level_index(self.level)
        return np.random.default_rng([*base, 7, li]), np.random.default_rng([*base, 8, li])

    @property
    def haze_stream(self) -> np.random.Generator:
        base = _stream_base(self.seed, get_dataset(self.dataset), self.index)
        return np.random.default_rng([*base, 9, get_dataset(self.dataset).level_index(self.level)])


@dataclass(frozen=True, eq=False)
class Pair:
    """One benchmark pair, as the service would see it, with its ground truth."""

    scene: PairScene
    recognition: Image  # 455 x 360 BGR
    recognition_outline: Float32Array  # (N, 2) target outline, recognition px
    sorting: Image  # 1440 x 1080 BGR
    homography: FloatArray  # true recognition px -> sorting px
    sorting_outline: FloatArray  # (N, 2) target outline, sorting px
    truth: GraspPose  # minimum-area rectangle of the target on the belt, mm
    search_box: Box  # sorting px, as the service builds it

    @property
    def key(self) -> str:
        return f"{self.scene.dataset}/{self.scene.level}/{self.scene.index:04d}"

    @property
    def target_absent(self) -> bool:
        """The target is not in the sorting image: the truth fields say where it would have been; a method must
        report it not found."""
        return self.scene.target_absent

    @property
    def sorting_camera(self) -> CameraModel:
        return self.scene.sorting_camera

    @property
    def geometry(self) -> BeltGeometry:
        return belt_geometry(self.scene.sorting_camera)

    @property
    def scale_hint(self) -> float:
        """Expected sorting px per recognition px at the prediction, computed as the service does."""
        return RECOGNITION_MM_PER_PX / self.geometry.mm_per_px_at(self.scene.predicted_mm)


def belt_geometry(camera: CameraModel) -> BeltGeometry:
    """The service's pixel <-> belt mapping for a simulated sorting camera (no lens distortion)."""
    calib = SortingCalibration(
        image_size=camera.image_size,
        homography=np.array(camera.homography_world_from_img),
        counts_per_mm=1.0,
        recognition_offset_mm=0.0,
        recognition_mm_per_px=RECOGNITION_MM_PER_PX,
        metadata={"source": "simulator.datasets"},
    )
    return BeltGeometry(calib)


def _stream_base(seed: int, ds: Dataset, index: int) -> list[int]:
    if seed < 0 or index < 0:
        raise ValueError("seed and index must be >= 0")
    return [int(seed), 0x6A7D, ds.code, int(index)]


# --------------------------------------------------------------------------------------------------
# Per-process assets
# --------------------------------------------------------------------------------------------------

_POOL_SIZE = 96
_FOREIGN_POOL = 48


class _Assets:
    """Belt, renderer and rock pools of one seed; rocks are made on first use and kept."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.belt = BeltTexture(seed, px_per_mm=2.5, period_mm=2400.0, width_mm=1800.0)
        self.renderer = SceneRenderer(self.belt)
        self.factory = RockFactory(seed)
        sizes = np.random.default_rng([seed, 0xC1]).uniform(45.0, 140.0, _POOL_SIZE)
        self.pool_sizes = [float(s) for s in sizes]
        self._pool: dict[int, Rock] = {}
        self._foreign: dict[int, Rock] = {}
        self._targets: dict[tuple[RockKind, int, float, float], Rock] = {}
        self._photographed: dict[int, Rock] = {}

    def photographed(self, rock: Rock) -> Rock:
        """``rock`` dressed in one of the validation photos, chosen and placed by (seed, rock id): target and
        clutter ids never collide (see build_scene and clutter)."""
        key = rock.rock_id
        out = self._photographed.get(key)
        if out is None:
            if len(self._photographed) >= 2 * _POOL_SIZE:
                self._photographed.pop(next(iter(self._photographed)))
            photos = validation_photos()
            rng = np.random.default_rng([self.seed, 0x9407, rock.rock_id])
            _, photo = photos[int(rng.integers(0, len(photos)))]
            out = photographed(rock, photo, rng)
            self._photographed[key] = out
        return out

    def clutter(self, i: int) -> Rock:
        rock = self._pool.get(i)
        if rock is None:
            kind: RockKind = "coal" if i % 5 < 3 else "gangue"  # 60 % coal, as on the simulated belt
            rock = self.factory.make(kind, 10_000 + i, size_mm=self.pool_sizes[i])
            self._pool[i] = rock
        return rock

    def foreign(self, i: int) -> Rock:
        obj = self._foreign.get(i)
        if obj is None:
            obj = make_foreign_object(self.seed, FOREIGN_MATERIALS[i % len(FOREIGN_MATERIALS)], i)
            self._foreign[i] = obj
        return obj

    def target(self, kind: RockKind, rock_id: int, size_mm: float, aspect: float) -> Rock:
        key = (kind, rock_id, size_mm, aspect)
        rock = self._targets.get(key)
        if rock is None:
            if len(self._targets) >= 16:  # the levels of one index come together: its target and look-alikes
                self._targets.pop(next(iter(self._targets)))
            rock = self.factory.make(kind, rock_id, size_mm=size_mm, aspect=aspect)
            self._targets[key] = rock
        return rock


@functools.lru_cache(maxsize=2)
def _assets(seed: int) -> _Assets:
    return _Assets(seed)


def belt_texture(seed: int = 0) -> BeltTexture:
    """The belt every pair of this seed lies on (shared, read-only)."""
    return _assets(seed).belt


def clear_caches() -> None:
    """Forget the per-process belt, rocks, targets and photos (rebuilt, identical, on the next pair)."""
    _assets.cache_clear()
    clear_photo_cache()


# --------------------------------------------------------------------------------------------------
# Building a scene
# --------------------------------------------------------------------------------------------------


def _clipped_normal(rng: np.random.Generator, sigma: float) -> float:
    return float(np.clip(rng.normal(), -CLIP_SIGMA, CLIP_SIGMA) * sigma)


def _lighting(rng: np.random.Generator, sorting: bool, harsh: bool) -> Lighting:
    """Lighting of one camera. The draws are the same whatever the level (levels stay paired); harsh maps
    them onto wider ranges."""
    u = rng.random(10)
    z = np.clip(rng.standard_normal(2), -2.5, 2.5)

    def lerp(x: float, lo: float, hi: float) -> float:
        return lo + (hi - lo) * float(x)

    if not sorting:
        g_mu, g_sd, gm_mu, gm_sd = (0.1, 0.2, -0.1, 0.12) if harsh else (0.05, 0.08, -0.05, 0.06)
        grad = (0.1, 0.4) if harsh else (0.0, 0.15)
        noise, spec, blur = ((2.0, 4.0), (0.2, 0.6), (0.5, 2.0)) if harsh else ((1.0, 2.5), (0.05, 0.3), (0.0, 1.0))
        jpeg = (60, 80) if harsh else (85, 95)
        offset = 10.0 if harsh else 4.0
    else:
        g_mu, g_sd, gm_mu, gm_sd = (-0.3, 0.2, 0.25, 0.12) if harsh else (-0.15, 0.1, 0.12, 0.06)
        grad = (0.3, 0.6) if harsh else (0.1, 0.35)
        noise, spec, blur = ((3.0, 6.0), (0.4, 0.9), (1.5, 4.0)) if harsh else ((2.0, 4.0), (0.1, 0.5), (0.5, 2.5))
        jpeg = (55, 80) if harsh else (85, 95)
        offset = 10.0 if harsh else 6.0
    use_jpeg = harsh or u[9] < 0.5
    return Lighting(
        gain=float(math.exp(g_mu + g_sd * z[0])),
        gamma=float(math.exp(gm_mu + gm_sd * z[1])),
        offset=lerp(u[2], -offset, offset),
        gradient=lerp(u[3], *grad),
        gradient_angle_deg=lerp(u[4], 0.0, 360.0),
        noise_sigma=lerp(u[5], *noise),
        specular=lerp(u[6], *spec),
        blur_px=lerp(u[7], *blur),
        jpeg_quality=round(lerp(u[8], *jpeg)) if use_jpeg else None,
    )


def _recognition_camera(rng: np.random.Generator, outline_world: FloatArray) -> CameraModel:
    """The recognition crop: not centred on the target, but always holding all of it (as simulator.recognition)."""
    (cx, cy), _, _ = outline_rect(outline_world)
    w, h = RECOGNITION_SIZE
    jitter = rng.normal(scale=20.0, size=2)
    for scale in (1.0, 0.5, 0.0):
        cam = CameraModel.looking_down(
            RECOGNITION_SIZE, (cx + scale * float(jitter[0]), cy + scale * float(jitter[1])), RECOGNITION_MM_PER_PX
        )
        px = cam.world_to_image(outline_world)
        if px.min() >= 1 and px[:, 0].max() <= w - 2 and px[:, 1].max() <= h - 2:
            break
    return cam


def _region_half_size(ds: Dataset) -> tuple[float, float]:
    """Half-size (mm) of the belt area clutter is scattered over: the largest sorting footprint of the dataset."""
    mpp = max(sorting_mm_per_px(d, a) for lv in ds.levels for d in lv.distances_cm for a in lv.alphas)
    w, h = SORTING_SIZE
    return w * mpp / 2.0 + 120.0, h * mpp / 2.0 + 120.0


def _in_view(cam: CameraModel, outline_world: FloatArray, margin_px: float) -> bool:
    px = cam.world_to_image(outline_world)
    w, h = cam.image_size
    return bool(px.min() >= margin_px and px[:, 0].max() <= w - 1 - margin_px and px[:, 1].max() <= h - 1 - margin_px)


def _footprint_box(cam: CameraModel, margin_mm: float) -> tuple[FloatArray, FloatArray]:
    fp = cam.footprint_world()
    return fp.min(axis=0) - margin_mm, fp.max(axis=0) + margin_mm


def _near(box: tuple[FloatArray, FloatArray], x: float, y: float, r: float) -> bool:
    lo, hi = box
    return bool(lo[0] - r <= x <= hi[0] + r and lo[1] - r <= y <= hi[1] + r)


def _touching_in_both(
    anchors: tuple[FloatArray, FloatArray],
    rec_pose: Pose2D,
    rock: Rock,
    rngs: tuple[np.random.Generator, np.random.Generator],
    jostle: tuple[float, float],
    gap_mm: float,
    avoid: tuple[list[FloatArray], list[FloatArray]],
) -> tuple[Pose2D, Pose2D]:
    """A rock against the target (within gap_mm) in the recognition view, then in the sorting view on the
    same side with its own turn and direction jostled (sigmas, deg); rngs: the scene's and the sorting view's
    draws. RuntimeError when there is no room."""
    rng, rng_sort = rngs
    p_rec = place_touching(anchors[0], rock, rng, gap_mm=gap_mm, avoid=avoid[0])
    direction = math.degrees(math.atan2(p_rec.y_mm - rec_pose.y_mm, p_rec.x_mm - rec_pose.x_mm))
    p_sort = place_touching(
        anchors[1],
        rock,
        rng_sort,
        theta_deg=p_rec.theta_deg + float(rng.normal(0.0, jostle[0])),
        direction_deg=direction + float(rng.normal(0.0, jostle[1])),
        gap_mm=gap_mm,
        avoid=avoid[1],
    )
    return p_rec, p_sort


def build_scene(dataset: str, level: str, index: int, seed: int = 0) -> PairScene:
    """The scene of pair (dataset, level, index, seed); deterministic."""
    ds = get_dataset(dataset)
    lv = ds.level(level)
    li = ds.level_index(level)
    assets = _assets(seed)
    base = _stream_base(seed, ds, index)
    r_scene = np.random.default_rng([*base, 1])
    r_cond = np.random.default_rng([*base, 2, li])
    r_cam = np.random.default_rng([*base, 3])
    r_light = np.random.default_rng([*base, 4])
    r_touch = np.random.default_rng([*base, 5, li])

    # Condition of this pair (drawn only where the level lists several values).
    distance = float(lv.distances_cm[int(r_cond.integers(0, len(lv.distances_cm)))])
    alpha = float(lv.alphas[int(r_cond.integers(0, len(lv.alphas)))])
    rotation = (
        float(r_cond.uniform(*lv.rotation_deg)) if lv.rotation_deg[0] != lv.rotation_deg[1] else lv.rotation_deg[0]
    )
    mpp = sorting_mm_per_px(distance, alpha)
    conditions = Conditions(distance, alpha, rotation, mpp)

    # The target: half gangue, half coal (the seed's 500 + 500 images), elongated enough for a grasp angle.
    kind: RockKind = "gangue" if index % 2 == 0 else "coal"
    size = float(r_scene.uniform(110.0, 190.0))
    aspect = float(r_scene.uniform(1.15, 1.8))

    def dress(rock: Rock) -> Rock:  # GD-PH: every rock in a real photograph, same outline and id
        return assets.photographed(rock) if lv.photo else rock

    target = dress(assets.target(kind, 1_000_000 + ds.code * 100_000 + index, size, aspect))
    rec_pose = Pose2D(
        float(r_scene.uniform(-20.0, 20.0)),
        float(r_scene.uniform(-150.0, 150.0)),
        float(r_scene.uniform(-180.0, 180.0)),
    )
    slip, drift, turn = (_clipped_normal(r_scene, s) for s in (SLIP_MM, DRIFT_MM, TURN_DEG))
    if lv.slip_mm is not None:  # GD-SL: a slip the tracker did not see, along travel, leading or lagging
        r_sl = np.random.default_rng([*base, 20, li])
        far = float(r_sl.uniform(*lv.slip_mm))
        heading = math.radians(float(r_sl.uniform(-SLIP_SPREAD_DEG, SLIP_SPREAD_DEG)))
        if r_sl.random() < 0.5:
            heading += math.pi
        slip += far * math.cos(heading)
        drift += far * math.sin(heading)
    sort_pose = rec_pose.moved(slip, drift, turn + rotation)
    t_rec = target.outline_world(rec_pose)
    t_sort = target.outline_world(sort_pose)
    (rcx, rcy), (length, width), _ = outline_rect(t_rec)
    noise = r_scene.normal(0.0, RECOGNITION_NOISE_MM, 2)
    predicted = (rcx + float(noise[0]), rcy + float(noise[1]))
    size_mm = (round(length, 1), round(width, 1))
    belt_offset = float(r_scene.uniform(0.0, assets.belt.period_mm))

    # Cameras: the recognition crop, and the eye-in-hand sorting camera over the prediction.
    rec_cam = _recognition_camera(r_cam, t_rec)
    at = np.asarray(predicted) + r_cam.normal(0.0, ROBOT_POSITION_MM, 2)
    tilt = (float(np.clip(r_cam.normal(0.0, 1.0), -2.5, 2.5)), float(np.clip(r_cam.normal(0.0, 1.0), -2.5, 2.5)))
    sort_cam = CameraModel.looking_down(
        SORTING_SIZE, (float(at[0]), float(at[1])), mpp, tilt_deg=tilt, distance_mm=distance * 10.0
    )
    if lv.slip_mm is not None:  # zoomed out only as far as holding the whole rock needs
        for alpha in sorted(lv.alphas, reverse=True):
            mpp = sorting_mm_per_px(distance, alpha)
            sort_cam = CameraModel.looking_down(
                SORTING_SIZE, (float(at[0]), float(at[1])), mpp, tilt_deg=tilt, distance_mm=distance * 10.0
            )
            if _in_view(sort_cam, t_sort, 20.0):
                break
        conditions = Conditions(distance, alpha, rotation, mpp)

    # Rocks touching the target in both views, jostled in between: same side, own small turn.
    rec_group: list[tuple[Rock, Pose2D]] = []
    sort_group: list[tuple[Rock, Pose2D]] = []
    for _ in range(int(r_scene.integers(1, 4))):
        rock = dress(assets.clutter(int(r_scene.integers(0, _POOL_SIZE))))
        p_rec = place_touching(t_rec, rock, r_scene, avoid=[r.outline_world(p) for r, p in rec_group])
        direction = math.degrees(math.atan2(p_rec.y_mm - rec_pose.y_mm, p_rec.x_mm - rec_pose.x_mm))
        own_turn, own_dir = float(r_scene.normal(0.0, 6.0)), float(r_scene.normal(0.0, 10.0))
        try:
            p_sort = place_touching(
                t_sort,
                rock,
                r_touch,
                theta_deg=p_rec.theta_deg + own_turn,
                direction_deg=direction + own_dir,
                avoid=[r.outline_world(p) for r, p in sort_group],
            )
        except RuntimeError:
            continue  # no room in the sorting view: it rolled away
        rec_group.append((rock, p_rec))
        sort_group.append((rock, p_sort))

    # Contamination and foreign objects (own streams: a level without them leaves the rest unchanged).
    contamination: BeltContamination | None = None
    t_rec_surface = t_sort_surface = target
    region = _region_half_size(ds)
    if lv.water:
        r_w = np.random.default_rng([*base, 10])
        contamination = random_water_stains(r_w, (rcx, rcy), 160.0, int(r_w.integers(2, 6)))
        contamination += random_water_stains(r_w, (rcx, rcy), 30.0, 1)  # one under the target, showing around it
        if r_w.random() < 0.5:  # a wet target, and wet neighbours
            t_rec_surface = t_sort_surface = wetted(target, float(r_w.uniform(0.65, 0.85)))
            rec_group = [(wetted(r), p) for r, p in rec_group]
            sort_group = [(wetted(r), p) for r, p in sort_group]
    if lv.slag:
        r_s = np.random.default_rng([*base, 11])
        slag = random_slag(r_s, (rcx, rcy), 150.0, region, int(r_s.integers(2, 5)))
        contamination = slag if contamination is None else contamination + slag
        # Fines stuck to the target: most stay put, some fall off or land between the cameras.
        density = float(r_s.uniform(0.05, 0.15))
        shared = dusted(t_rec_surface, r_s, density)
        t_rec_surface = dusted(shared, np.random.default_rng([*base, 12, 0]), 0.3 * density)
        t_sort_surface = dusted(shared, np.random.default_rng([*base, 12, 1]), 0.3 * density)
    if lv.foreign:
        r_f = np.random.default_rng([*base, 13])
        r_ft = np.random.default_rng([*base, 14, li])
        n_obj = int(r_f.integers(4, 10))
        touching = int(r_f.integers(1, 3))
        for k in range(n_obj):
            obj = assets.foreign(int(r_f.integers(0, _FOREIGN_POOL)))
            others_rec = [r.outline_world(p) for r, p in rec_group]
            others_sort = [r.outline_world(p) for r, p in sort_group]
            try:
                if k < touching:
                    p_rec, p_sort = _touching_in_both(
                        (t_rec, t_sort), rec_pose, obj, (r_f, r_ft), (8.0, 10.0), 0.0, (others_rec, others_sort)
                    )
                else:
                    d = float(r_f.uniform(140.0, 380.0))
                    a = float(r_f.uniform(0.0, 2.0 * math.pi))
                    p_rec = Pose2D(rcx + d * math.cos(a), rcy + d * math.sin(a), float(r_f.uniform(-180.0, 180.0)))
                    p_sort = p_rec.moved(
                        _clipped_normal(r_f, 8.0), _clipped_normal(r_f, 6.0), _clipped_normal(r_f, 6.0)
                    )
                    o_rec, o_sort = obj.outline_world(p_rec), obj.outline_world(p_sort)
                    if any(polygons_overlap(o_rec, o, 1.0) for o in [t_rec, *others_rec]) or any(
                        polygons_overlap(o_sort, o, 1.0) for o in [t_sort, *others_sort]
                    ):
                        continue
            except RuntimeError:
                continue
            rec_group.append((obj, p_rec))
            sort_group.append((obj, p_sort))

    # GD-LA: rocks of the target's kind, size and elongation (its texture family) close by, in both views,
    # jostled between them like the touching rocks.
    look_alikes: list[tuple[Rock, Pose2D]] = []
    if lv.look_alike_gap is not None:
        r_la = np.random.default_rng([*base, 21, li])
        r_lat = np.random.default_rng([*base, 22, li])
        for k in range(int(r_la.integers(2, 5))):
            twin = assets.target(kind, 10_000_000 + ds.code * 1_000_000 + index * 8 + k, size, aspect)
            gap = float(r_la.uniform(*lv.look_alike_gap)) * width
            avoid = ([r.outline_world(p) for r, p in rec_group], [r.outline_world(p) for r, p in sort_group])
            try:
                p_rec, p_sort = _touching_in_both(
                    (t_rec, t_sort), rec_pose, twin, (r_la, r_lat), (6.0, 10.0), gap, avoid
                )
            except RuntimeError:
                continue
            rec_group.append((twin, p_rec))
            sort_group.append((twin, p_sort))
            look_alikes.append((twin, p_sort))

    # GD-OC: rocks that rolled onto the target between the cameras, hiding a drawn fraction of it; the
    # truth outline stays the whole rock.
    over: list[tuple[Rock, Pose2D]] = []
    hidden = 0.0
    if lv.hidden is not None:
        r_oc = np.random.default_rng([*base, 23, li])
        goal = float(r_oc.uniform(lv.hidden[0] + HIDDEN_MARGIN, lv.hidden[1] - HIDDEN_MARGIN))
        fits = [i for i, s in enumerate(assets.pool_sizes) if 0.6 * size <= s <= 1.1 * size]
        fits = fits or sorted(range(_POOL_SIZE), key=lambda i: -assets.pool_sizes[i])[:8]
        rocks = [assets.clutter(fits[int(r_oc.integers(0, len(fits)))]) for _ in range(int(r_oc.integers(1, 3)))]
        over, hidden = place_occluders(t_sort, rocks, r_oc, goal)

    # GD-DU: dust on the rocks (shared, and more by the sorting camera), sprays wetting them there.
    haze = 0.0
    speed: float | None = None
    exposure: float | None = None
    if lv.dust or lv.water_film or lv.speed_mps is not None:
        r_du = np.random.default_rng([*base, 24, li])
        if lv.dust:
            t_rec_surface = dust_coat(t_rec_surface, r_du, float(r_du.uniform(0.05, 0.2)))
            t_sort_surface = dust_coat(t_rec_surface, r_du, float(r_du.uniform(0.15, 0.35)))
            haze = float(r_du.uniform(0.08, 0.25))
        if lv.water_film:
            t_sort_surface = wetted(t_sort_surface, float(r_du.uniform(0.6, 0.8)))
            sort_group = [(wetted(r), p) for r, p in sort_group]
        if lv.speed_mps is not None and lv.exposure_s is not None:
            speed = float(r_du.uniform(*lv.speed_mps))
            exposure = log_uniform(r_du, *lv.exposure_s)

    # Scattered clutter over the belt: circles keep rocks mostly apart (a few overlap, as on a loaded belt);
    # exact outlines keep them off the target and its group in both views.
    rec_box = _footprint_box(rec_cam, 0.0)
    sort_box = _footprint_box(sort_cam, 0.0)
    hx, hy = region
    area = 4.0 * hx * hy
    mean_area = float(np.mean([0.4 * s * s for s in assets.pool_sizes]))
    n_scatter = int(BELT_COVER * area / mean_area)
    centres = np.zeros((0, 2))
    radii = np.zeros(0)
    group_rec = [t_rec, *(r.outline_world(p) for r, p in rec_group)]
    group_sort = [t_sort, *(r.outline_world(p) for r, p in sort_group)]
    reach = float(np.linalg.norm(t_rec - (rcx, rcy), axis=1).max()) + 140.0
    rec_clutter = list(rec_group)
    sort_clutter = list(sort_group)
    for _ in range(n_scatter):
        i = int(r_scene.integers(0, _POOL_SIZE))
        r = 0.55 * assets.pool_sizes[i]
        for _try in range(6):
            c = np.array([rcx + r_scene.uniform(-hx, hx), rcy + r_scene.uniform(-hy, hy)])
            if not len(radii) or np.all(np.hypot(*(centres - c).T) > 0.8 * (radii + r)):
                break
        else:
            continue
        theta = float(r_scene.uniform(-180.0, 180.0))
        own = (_clipped_normal(r_scene, 8.0), _clipped_normal(r_scene, 6.0), _clipped_normal(r_scene, 5.0))
        centres = np.vstack([centres, c])
        radii = np.append(radii, r)
        p_rec = Pose2D(float(c[0]), float(c[1]), theta)
        p_sort = p_rec.moved(*own)
        in_rec = _near(rec_box, p_rec.x_mm, p_rec.y_mm, r)
        in_sort = _near(sort_box, p_sort.x_mm, p_sort.y_mm, r)
        if not (in_rec or in_sort):
            continue  # never seen: no need to make the rock
        if math.hypot(c[0] - rcx, c[1] - rcy) < reach + r + abs(slip) + abs(drift):
            rock = assets.clutter(i)  # the outline is all the check needs
            o_rec, o_sort = rock.outline_world(p_rec), rock.outline_world(p_sort)
            if any(polygons_overlap(o_rec, o, 1.0) for o in group_rec) or any(
                polygons_overlap(o_sort, o, 1.0) for o in group_sort
            ):
                continue
        rock = dress(assets.clutter(i))
        # Scattered rocks go under the target's group: drawn first.
        if in_rec:
            rec_clutter.insert(0, (rock, p_rec))
        if in_sort:
            sort_clutter.insert(0, (rock, p_sort))

    recognition_lighting = _lighting(r_light, sorting=False, harsh=lv.harsh)
    sorting_lighting = _lighting(r_light, sorting=True, harsh=lv.harsh)
    if speed is not None and exposure is not None:  # the belt's travel during the exposure, along image x
        sorting_lighting = dataclasses.replace(sorting_lighting, blur_px=motion_blur_px(speed, exposure, mpp))
    return PairScene(
        dataset=ds.name,
        level=lv.name,
        index=index,
        seed=seed,
        conditions=conditions,
        recognition_camera=rec_cam,
        sorting_camera=sort_cam,
        target_kind=kind,
        target_recognition=t_rec_surface,
        target_sorting=t_sort_surface,
        recognition_pose=rec_pose,
        sorting_pose=sort_pose,
        recognition_clutter=tuple(rec_clutter),
        sorting_clutter=tuple(sort_clutter),
        recognition_lighting=recognition_lighting,
        sorting_lighting=sorting_lighting,
        belt_offset_mm=belt_offset,
        contamination=contamination,
        predicted_mm=predicted,
        size_mm=size_mm,
        disturbance=(slip, drift, turn),
        target_absent=lv.absent,
        sorting_over=tuple(over),
        hidden_fraction=hidden,
        look_alikes=tuple(look_alikes),
        haze=haze,
        speed_mps=speed,
        exposure_s=exposure,
    )


def render_scene(scene: PairScene, renderer: SceneRenderer | None = None) -> Pair:
    """Draw both images of a scene and compute the ground truth; the target is drawn last in each view."""
    renderer = renderer or _assets(scene.seed).renderer
    r_rec, r_sort = scene.render_streams
    rec = renderer.render(
        scene.recognition_camera,
        [*scene.recognition_clutter, (scene.target_recognition, scene.recognition_pose)],
        scene.belt_offset_mm,
        scene.recognition_lighting,
        r_rec,
        scene.contamination,
    )
    target = [] if scene.target_absent else [(scene.target_sorting, scene.sorting_pose)]
    lighting = scene.sorting_lighting
    if scene.haze > 0.0:  # the dust veils the scene before the camera compresses it
        lighting = dataclasses.replace(lighting, jpeg_quality=None)
    sort = renderer.render(
        scene.sorting_camera,
        [*scene.sorting_clutter, *target, *scene.sorting_over],
        scene.belt_offset_mm,
        lighting,
        r_sort,
        scene.contamination,
    )
    if scene.haze > 0.0:
        sort = add_haze(sort, scene.haze_stream, scene.haze)
        if scene.sorting_lighting.jpeg_quality is not None:
            sort = apply_lighting(
                sort, Lighting(noise_sigma=0.0, jpeg_quality=scene.sorting_lighting.jpeg_quality), r_sort
            )
    outline_mm = scene.target_sorting.outline_mm
    rec_outline = scene.recognition_camera.world_to_image(scene.recognition_pose.transform(outline_mm))
    sort_world = scene.sorting_pose.transform(outline_mm)
    geometry = belt_geometry(scene.sorting_camera)
    box = geometry.search_box(scene.predicted_mm, max(scene.size_mm), SEARCH_MARGIN_MM, scene.sorting_camera.image_size)
    return Pair(
        scene=scene,
        recognition=rec,
        recognition_outline=rec_outline.astype(np.float32),
        sorting=sort,
        homography=scene.homography,
        sorting_outline=scene.sorting_camera.world_to_image(sort_world),
        truth=rect_pose(sort_world),
        search_box=box,
    )


def make_pair(dataset: str, level: str, index: int, seed: int = 0) -> Pair:
    """Pair (dataset, level, index, seed): the same images bit for bit on every call, on any machine."""
    with one_opencv_thread():
        return render_scene(build_scene(dataset, level, index, seed))


@contextlib.contextmanager
def one_opencv_thread() -> Iterator[None]:
    """OpenCV on one thread for the block, then as it was. Its blurs and warps round differently when split
    across threads (a grey level here and there): a pair rendered with the machine's core count, or with the
    appliance's locator.opencv_threads set by a locator opened before, would be another pair."""
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def iter_pairs(dataset: str, pairs: int, seed: int = 0, levels: list[str] | None = None) -> Iterator[Pair]:
    """Index by index, every level of that index in turn (the levels of one index share a scene)."""
    ds = get_dataset(dataset)
    names = ds.level_names if levels is None else [ds.level(n).name for n in levels]
    for index in range(pairs):
        for name in names:
            yield make_pair(ds.name, name, index, seed)
