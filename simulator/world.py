"""The simulated sorter's world: rocks on the belt, their disturbance between the two cameras, and
the ground truth of every target.

Belt-fixed coordinates (u, v) move with the belt: world x = u + belt travel, y = v. The world frame
is the sorting camera's belt frame. The recognition line lies ``recognition_offset_mm`` upstream
(world x = -offset). Half-way between the cameras each rock slips, drifts and turns (the reason the
appliance exists), then lies still on the belt through the sorting view.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from calibration.belt_geometry import GraspPose, rect_pose
from simulator.belt import SimBelt
from simulator.scene import CameraModel, Pose2D, Rock, RockFactory

# (kind, rock_id, size_mm): what RockFactory(seed).make needs to build the same rock again (a camera
# process does, simulator/camera_hardware.py).
RockRecipe = tuple[str, int, float]


@dataclass(frozen=True)
class Disturbance:
    slip_mm: float = 15.0  # sigma along travel
    drift_mm: float = 10.0  # sigma across
    turn_deg: float = 25.0  # sigma of rotation
    clip_sigma: float = 2.5


@dataclass(frozen=True)
class SimRock:
    rock: Rock
    pre: Pose2D  # belt-fixed pose (u, v, theta) before the disturbance
    post: Pose2D  # after it
    target_id: str | None = None  # set for recognised targets

    @property
    def radius_mm(self) -> float:
        return float(np.linalg.norm(self.rock.outline_mm, axis=1).max())


class SimWorld:
    def __init__(
        self,
        belt: SimBelt,
        seed: int,
        recognition_offset_mm: float = 1500.0,
        disturbance: Disturbance | None = None,
        rock_pool: int = 0,
    ) -> None:
        """``rock_pool`` > 0 (soaks): make that many rocks of each kind once and reuse them in turn, so an
        endless belt load costs no rock generation (their poses still differ)."""
        self.belt = belt
        self.recognition_offset_mm = recognition_offset_mm
        self.disturbance = disturbance or Disturbance()
        self.rng = np.random.default_rng(seed)
        self._seed = seed
        self.factory = RockFactory(seed)
        self.rocks: list[SimRock] = []
        self.targets: dict[str, SimRock] = {}
        self._lock = threading.Lock()
        self._next_id = 0
        self.rock_pool = rock_pool
        self.last_group: list[SimRock] = []  # the rocks add_group placed last (target first)
        self._pool: dict[str, list[Rock]] = {}
        self._recipes: dict[int, RockRecipe] = {}

    # -- building the belt load -----------------------------------------------------------------
    def _disturb(self, pre: Pose2D) -> Pose2D:
        d, c = self.disturbance, self.disturbance.clip_sigma
        n = np.clip(self.rng.normal(size=3), -c, c)
        return Pose2D(pre.x_mm + d.slip_mm * n[0], pre.y_mm + d.drift_mm * n[1], pre.theta_deg + d.turn_deg * n[2])

    def _rock(self, kind: str, size: float) -> Rock:
        self._next_id += 1
        if self.rock_pool > 0:
            pool = self._pool.setdefault(kind, [])
            if len(pool) >= self.rock_pool:
                return pool[self._next_id % self.rock_pool]
            rock = self.factory.make(kind, self._next_id, size_mm=size)  # type: ignore[arg-type]
            pool.append(rock)
        else:
            rock = self.factory.make(kind, self._next_id, size_mm=size)  # type: ignore[arg-type]
        self._recipes[rock.rock_id] = (kind, rock.rock_id, size)
        return rock

    def fill_pool(self) -> list[RockRecipe]:
        """Build the whole rock pool now (``rock_pool`` > 0), before the belt starts: rocks built while it runs
        delay the recognition photographs behind them. Sizes as ``add_group`` draws them (a gangue rock is a
        target in about 45 % of the draws: one per group beside 1.2 gangue clutter rocks); returns every pool
        rock's recipe, for the camera processes to build too."""
        rng = np.random.default_rng([self._seed, 1])
        for kind in ("gangue", "coal"):
            while len(self._pool.get(kind, [])) < self.rock_pool:
                target = kind == "gangue" and rng.random() < 0.45
                self._rock(kind, float(rng.uniform(110, 190) if target else rng.uniform(60, 140)))
        return [self.recipe(rock) for pool in self._pool.values() for rock in pool]

    def recipe(self, rock: Rock) -> RockRecipe:
        """How to build ``rock`` again from the world's seed."""
        return self._recipes[rock.rock_id]

    def recipes(self, rocks: list[SimRock]) -> list[RockRecipe]:
        return [self.recipe(r.rock) for r in rocks]

    def forget_passed(self, travel_mm: float, beyond_x_mm: float) -> int:
        """Remove the rocks that lie beyond world x ``beyond_x_mm`` (they left the belt); targets keep
        their ground truth. Returns how many were removed."""
        with self._lock:
            keep = [r for r in self.rocks if r.pre.x_mm + travel_mm <= beyond_x_mm]
            removed = len(self.rocks) - len(keep)
            self.rocks = keep
        return removed

    def add_group(
        self, u_mm: float, target_id: str, v_mm: float | None = None, beside: list[SimRock] | None = None
    ) -> SimRock:
        """A gangue target at belt position ``u_mm`` with clutter around it, some of it touching.

        ``v_mm``: across the belt (default: random within +-110 mm). ``beside``: the rocks of a group
        next to this one (several targets side by side): clutter keeps clear of them, and their clutter
        that would lie under this target is taken away."""
        rng = self.rng
        target_rock = self._rock("gangue", float(rng.uniform(110, 190)))
        v = float(rng.uniform(-110, 110)) if v_mm is None else v_mm
        pre = Pose2D(u_mm, v, float(rng.uniform(-180, 180)))
        target = SimRock(target_rock, pre, self._disturb(pre), target_id)
        placed = [target]
        others = list(beside or [])
        if others:
            under = [o for o in others if o.target_id is None and math.hypot(o.pre.x_mm - u_mm, o.pre.y_mm - v)
                     < 1.1 * (o.radius_mm + target.radius_mm)]  # fmt: skip
            with self._lock:
                self.rocks = [r for r in self.rocks if all(r is not o for o in under)]
            others = [o for o in others if all(o is not x for x in under)]
        for _ in range(int(rng.integers(2, 5))):
            kind = "coal" if rng.random() < 0.6 else "gangue"
            rock = self._rock(kind, float(rng.uniform(60, 140)))
            r_c = float(np.linalg.norm(rock.outline_mm, axis=1).max())
            for _attempt in range(20):
                ang = rng.uniform(0, 2 * math.pi)
                dist = target.radius_mm + r_c + rng.uniform(-0.15, 0.4) * r_c  # some touch, a few nearly overlap
                c_pre = Pose2D(u_mm + dist * math.cos(ang), v + dist * math.sin(ang), float(rng.uniform(-180, 180)))
                if abs(c_pre.y_mm) > 420:
                    continue
                # Clutter may touch the target but not cover it: keep centres apart by the radii.
                if all(
                    math.hypot(c_pre.x_mm - o.pre.x_mm, c_pre.y_mm - o.pre.y_mm) > 0.9 * (r_c + o.radius_mm)
                    for o in placed + others
                ):
                    placed.append(SimRock(rock, c_pre, self._disturb(c_pre)))
                    break
        with self._lock:
            self.rocks.extend(placed)
            self.targets[target_id] = target
        self.last_group = placed
        return target

    # -- state at a time ----------------------------------------------------------------------------
    def belt_pose(self, rock: SimRock, travel_mm: float) -> Pose2D:
        """Belt-fixed pose in force when the belt has travelled ``travel_mm``."""
        x_pre = rock.pre.x_mm + travel_mm
        return rock.post if x_pre >= -self.recognition_offset_mm / 2 else rock.pre

    def world_pose(self, rock: SimRock, travel_mm: float) -> Pose2D:
        p = self.belt_pose(rock, travel_mm)
        return Pose2D(p.x_mm + travel_mm, p.y_mm, p.theta_deg)

    def visible(self, camera: CameraModel, travel_mm: float, margin_mm: float = 250.0) -> list[tuple[Rock, Pose2D]]:
        w, h = camera.image_size
        corners = camera.image_to_world(np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64))
        lo, hi = corners.min(axis=0) - margin_mm, corners.max(axis=0) + margin_mm
        out = []
        with self._lock:
            rocks = list(self.rocks)
        for r in rocks:
            p = self.world_pose(r, travel_mm)
            if lo[0] <= p.x_mm <= hi[0] and lo[1] <= p.y_mm <= hi[1]:
                out.append((r.rock, p))
        return out

    def neighbours(self, target: SimRock, travel_mm: float, radius_mm: float = 450.0) -> list[tuple[Rock, Pose2D]]:
        tp = self.world_pose(target, travel_mm)
        with self._lock:
            rocks = list(self.rocks)
        out = []
        for r in rocks:
            if r is target:
                continue
            p = self.world_pose(r, travel_mm)
            if math.hypot(p.x_mm - tp.x_mm, p.y_mm - tp.y_mm) < radius_mm:
                out.append((r.rock, p))
        return out

    def truth(self, target_id: str, raw_count: int, near_t: float) -> GraspPose:
        """Where the target really is (minimum-area rectangle, world mm) when the encoder showed ``raw_count``."""
        rock = self.targets[target_id]
        travel = self.belt.position_at_count(raw_count, near_t)
        pose = self.world_pose(rock, travel)
        return rect_pose(pose.transform(rock.rock.outline_mm))
