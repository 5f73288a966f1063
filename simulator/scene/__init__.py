"""Synthetic scenes of coal and gangue rocks on the sorting belt, seen by both cameras.

Conventions
- World (belt) frame of the SORTING camera, millimetres: x along travel (rocks move towards +x), y across
  the belt, z = x cross y pointing down into the belt, belt surface at z = 0. Rocks are flat-ish rigid
  bodies lying on the belt with a :class:`Pose2D` in this frame; theta turns from +x towards +y.
- Rock local frame, millimetres: the outline is centred near 0, long axis roughly along local x.
- Pixels follow OpenCV: the centre of pixel (row i, column j) is at image point (x=j, y=i).
- Every random draw comes from a numpy Generator seeded by the caller: same seeds, same pixels.

Modules, each building on those before it: common (array and kind types), geometry (poses, polygons,
rectangles), camera_model, lighting (and the sensor), textures (synthesis helpers), rocks, belt_texture,
contamination (and the foreign objects of complex-belt scenes), renderer, views (and placement). The
benchmark pairs (simulator/datasets.py) are built from these pieces; this package exports what they use.
"""

from __future__ import annotations

from simulator.scene.belt_texture import BeltTexture
from simulator.scene.camera_model import CameraModel
from simulator.scene.common import Float32Array, FloatArray, Image, ObjectKind, RockKind, RotatedRect
from simulator.scene.contamination import (
    FOREIGN_MATERIALS,
    BeltContamination,
    ForeignMaterial,
    Particles,
    Stain,
    dusted,
    make_foreign_object,
    random_slag,
    random_water_stains,
    wetted,
)
from simulator.scene.geometry import Pose2D, outline_rect, polygons_overlap
from simulator.scene.lighting import Lighting, NoiseBank, apply_lighting
from simulator.scene.renderer import SceneRenderer
from simulator.scene.rocks import Rock, RockFactory
from simulator.scene.views import (
    PHOTO_DETAIL_FLOOR,
    PHOTO_PLACEMENT_TRIES,
    photographed,
    place_touching,
    recognition_view,
    scatter_rocks,
)

__all__ = [
    "FOREIGN_MATERIALS",
    "PHOTO_DETAIL_FLOOR",
    "PHOTO_PLACEMENT_TRIES",
    "BeltContamination",
    "BeltTexture",
    "CameraModel",
    "Float32Array",
    "FloatArray",
    "ForeignMaterial",
    "Image",
    "Lighting",
    "NoiseBank",
    "ObjectKind",
    "Particles",
    "Pose2D",
    "Rock",
    "RockFactory",
    "RockKind",
    "RotatedRect",
    "SceneRenderer",
    "Stain",
    "apply_lighting",
    "dusted",
    "make_foreign_object",
    "outline_rect",
    "photographed",
    "place_touching",
    "polygons_overlap",
    "random_slag",
    "random_water_stains",
    "recognition_view",
    "scatter_rocks",
    "wetted",
]
