"""The appliance's learned models as ONNX files: XFeat + LighterGlue (default, ``models/``) and SuperPoint +
SuperGlue (the seed's networks, weights trained here, ``models/superpoint-superglue/``).

- ``appliance.models.runtime``: run the shipped ONNX files with ONNX Runtime (numpy only; what the service uses);
- ``lab.models.export``: ``gangue models export`` and ``export-spsg`` (torch, export environment only);
- ``lab.models.definitions``: the PyTorch definitions the ONNX files are exported from (torch).

Importing this package imports neither torch nor onnxruntime.
"""

from __future__ import annotations

from appliance.base.paths import MODELS_DIR  # the shipped models (source tree or installed wheel)

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = 1
EXTRACTOR_NAME = "xfeat"
# The same network with a smaller top-K, for the sorting crop (no mask there): the graph samples
# descriptors for its top-K only, so a 512-keypoint graph skips three quarters of that work.
SORTING_EXTRACTOR_NAME = "xfeat-sorting"
MATCHER_NAME = "lighterglue"
# LighterGlue stopped after these many of its 6 layers, exported beside the full network (its own trained
# match heads there): about 2/3 and 1/2 of the arithmetic (docs/matching.md, "Speed").
MATCHER_DEPTHS = (4, 3)


def depth_name(depth: int) -> str:
    """Manifest name (and file stem) of LighterGlue stopped after ``depth`` layers."""
    return f"{MATCHER_NAME}-d{depth}"


# LighterGlue fine-tuned here on the pipeline's own matcher inputs (``gangue models finetune``): checkpoints
# in this folder (each with a .json summary) are exported as matchers of the same name.
FINETUNED_DIR = MODELS_DIR / "lighterglue-belt"
FINETUNED_PREFIX = f"{MATCHER_NAME}-belt-d"


def finetuned_name(depth: int) -> str:
    """Manifest name (file stem of the checkpoint and the graph) of LighterGlue fine-tuned at ``depth``."""
    return f"{FINETUNED_PREFIX}{depth}"


# The appliance's matcher unless configured otherwise, with the published network (MATCHER_NAME) as its
# fallback: the published network still decides where the tuned one is weakly supported.
DEFAULT_MATCHER = finetuned_name(4)


DESCRIPTOR_DIM = 64

# Graph input/output names (the manifest and the runtime rely on them).
EXTRACTOR_INPUTS = ("image",)
EXTRACTOR_OUTPUTS = ("keypoints", "scores", "descriptors")
MATCHER_INPUTS = ("kpts0", "kpts1", "desc0", "desc1", "size0", "size1")
MATCHER_OUTPUTS = ("matches0", "mscores0")
MATCHER_SCORE_INPUTS = ("scores0", "scores1")  # SuperGlue's graph takes the keypoint scores after MATCHER_INPUTS

__all__ = [
    "DEFAULT_MATCHER",
    "DESCRIPTOR_DIM",
    "EXTRACTOR_INPUTS",
    "EXTRACTOR_NAME",
    "EXTRACTOR_OUTPUTS",
    "FINETUNED_DIR",
    "FINETUNED_PREFIX",
    "MANIFEST_FORMAT",
    "MANIFEST_NAME",
    "MATCHER_DEPTHS",
    "MATCHER_INPUTS",
    "MATCHER_NAME",
    "MATCHER_OUTPUTS",
    "MATCHER_SCORE_INPUTS",
    "MODELS_DIR",
    "SORTING_EXTRACTOR_NAME",
    "depth_name",
    "finetuned_name",
]
