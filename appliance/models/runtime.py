"""Run the shipped ONNX models with ONNX Runtime (numpy only; no torch at run time): an extractor (XFeat or
SuperPoint), optionally the same extractor with a smaller top-K for the sorting crop, and a matcher
(LighterGlue or SuperGlue), found by their role in a models folder's manifest.

Coordinates are pixels of the image given to :meth:`Extractor.extract`: x to the right, y down, the centre
of the top-left pixel at (0, 0). Image sizes are (width, height).

    models = load_models(settings=OnnxSettings())        # checks manifest + sha256 of each ONNX file
    models.warm_up()
    f0 = models.extractor.extract(recognition_bgr, top_k=settings.top_k_recognition, mask=target_mask)
    k = settings.top_k_sorting  # the smaller sorting graph when the folder has one (same keypoints, faster)
    f1 = models.extractor_for(k, masked=False).extract(sorting_crop_bgr, top_k=k)
    m = models.matcher.match_features(f0, f1)             # best first: PROSAC-ready
    src, dst = f0.keypoints[m.matches[:, 0]], f1.keypoints[m.matches[:, 1]]
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict

import cv2
import numpy as np

from appliance.base.errors import LocatorError
from appliance.base.files import sha256_file
from appliance.base.settings import setting
from appliance.models import (
    DEFAULT_MATCHER,
    DESCRIPTOR_DIM,
    EXTRACTOR_INPUTS,
    EXTRACTOR_NAME,
    EXTRACTOR_OUTPUTS,
    MANIFEST_FORMAT,
    MANIFEST_NAME,
    MATCHER_INPUTS,
    MATCHER_NAME,
    MATCHER_OUTPUTS,
    MATCHER_SCORE_INPUTS,
    MODELS_DIR,
    SORTING_EXTRACTOR_NAME,
)

# Short names accepted in ``OnnxSettings.providers``; full ONNX Runtime names are accepted too.
PROVIDER_ALIASES = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
}
MIN_IMAGE_SIDE = 32  # XFeat works on the multiple of 32 below the image size


@dataclass(frozen=True)
class OnnxSettings:
    """Settings of the ONNX models (wired into the appliance configuration by the locator integration)."""

    models_dir: Path = setting(MODELS_DIR, doc="Folder holding manifest.json, xfeat.onnx and lighterglue.onnx")
    # One: the service's prepare and locate threads each run on a core of their own, and a second thread per run
    # spends about a third more CPU (its hand-offs and spinning) for little less wall time on the small images.
    threads: int = setting(
        1, doc="ONNX Runtime intra-op threads per session (0: ONNX Runtime's default, all cores)", min=0, max=256
    )
    providers: tuple[str, ...] = setting(
        ("cpu",),
        doc="Execution providers in order of preference: cpu, cuda, tensorrt (or full ONNX Runtime names); "
        "one that the installed onnxruntime lacks is an error",
    )
    matcher: str = setting(
        DEFAULT_MATCHER,
        doc="Matcher model of the manifest: lighterglue-belt-d4 (LighterGlue stopped after 4 layers, fine-tuned on "
        "simulated belt scenes and real photo warps), lighterglue (the published "
        "network, all 6 layers), or lighterglue-d4 / lighterglue-d3, the published network stopped after 4 / 3 "
        "layers with its own trained head there (faster, fewer matches)",
    )
    fallback_matcher: str = setting(
        MATCHER_NAME,
        doc="A deeper matcher of the manifest run on the same turned copy when one homography explains fewer "
        "than 2 x geometry.min_inliers of the first matcher's matches (default: the published 6 layers behind "
        "the fine-tuned 4, so the published network still decides where the tuned one is weakly supported); "
        "empty: none",
    )
    top_k_recognition: int = setting(
        384,
        doc="Keypoint budget of the recognition image (extracted before the rock reaches the camera; the "
        "matcher's attention, on the time-critical path, grows with it)",
        min=8,
    )
    top_k_sorting: int = setting(512, doc="Keypoint budget of the sorting crop (on the time-critical path)", min=8)
    match_threshold: float = setting(
        0.0,
        doc="LighterGlue matches with a lower confidence are dropped (upstream default 0.1). The fine-tuned matcher "
        "is less sure of right matches, most of all where the sorting camera resolves the rock coarsely: at 0 "
        "every mutual match reaches the fit, where only those above locator.imssp.fit_min_confidence vote and "
        "the rest join within geometry.weak_match_threshold_px",
        min=0,
        max=1,
    )
    allow_spinning: bool = setting(
        True,
        doc="Let ONNX Runtime's worker threads busy-wait for work while a run is in progress (see "
        "spin_between_runs): a run is about a thousand small operators, and waking a sleeping thread for "
        "each costs more than the operator",
    )
    spin_between_runs: bool = setting(
        False,
        doc="With allow_spinning: keep spinning after a run returns (ONNX Runtime's default). Off: they stop "
        "when it returns (session.force_spinning_stop). On, the two sessions' pools and the numpy/OpenCV work "
        "between runs take the 2 cores from each other",
    )
    blas_threads: int = setting(
        1,
        doc="Threads of numpy's BLAS, process-wide, set when the models load (0: leave them). Its products "
        "here are small; more threads only spin against ONNX Runtime's",
        min=0,
        max=256,
    )


SPSG_MODELS_DIR = MODELS_DIR / "superpoint-superglue"


@dataclass(frozen=True)
class SpsgOnnxSettings(OnnxSettings):
    """The same settings for the ``superpoint+superglue`` backend; only the defaults differ."""

    models_dir: Path = setting(SPSG_MODELS_DIR, doc="Folder holding manifest.json, superpoint.onnx and superglue.onnx")
    matcher: str = setting("superglue", doc="Matcher model of the manifest (superglue)")
    fallback_matcher: str = setting("", doc="A second matcher model for weakly supported matches (empty: none)")
    top_k_recognition: int = setting(
        512, doc="Keypoint budget of the recognition image (the budget its benchmark rows were measured at)", min=8
    )
    match_threshold: float = setting(
        0.05,
        doc="SuperGlue matches with a lower probability are dropped (the paper's 0.2 suits its full-size "
        "weights; the small ones trained here are less confident: 0.05 measured best on held-out photos)",
        min=0,
        max=1,
    )


@dataclass(frozen=True)
class Features:
    """XFeat output for one image, best first. ``keypoints`` (N, 2) float32 (x, y) pixels; ``scores`` (N,)
    float32 in (0, 1], descending; ``descriptors`` (N, 64) float32, L2-normalised; ``image_size`` (w, h)."""

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


@dataclass(frozen=True)
class Matches:
    """LighterGlue output, best first. ``matches`` (M, 2) int64: rows (index in image 0, index in image 1);
    ``confidences`` (M,) float32 in (threshold, 1], descending."""

    matches: np.ndarray
    confidences: np.ndarray

    def __len__(self) -> int:
        return int(self.matches.shape[0])


def available_providers() -> list[str]:
    import onnxruntime as ort

    return list(ort.get_available_providers())


def resolve_providers(requested: tuple[str, ...] | list[str]) -> list[str]:
    """Map short names to ONNX Runtime provider names; raise LocatorError for one the build lacks."""
    available = available_providers()
    out: list[str] = []
    for name in requested:
        full = PROVIDER_ALIASES.get(name.lower(), name)
        if full not in available:
            raise LocatorError(
                f"ONNX execution provider {name!r} is not available in this onnxruntime build; "
                f"available: {', '.join(available)}"
            )
        if full not in out:
            out.append(full)
    if not out:
        raise LocatorError(f"no ONNX execution provider configured; available: {', '.join(available)}")
    return out


def _session(
    path: Path, threads: int, providers: list[str], spinning: bool = False, spin_between_runs: bool = False
) -> Any:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    # The memory-pattern planner keeps a plan for every input shape it has seen, and every crop has its own
    # shape: the process grew 134 -> 180 MB over 400 shapes with it, stayed at 136 MB without, at the same speed.
    so.enable_mem_pattern = False
    # Flush denormals to zero: attention softmaxes underflow into the denormal range, where the CPU is
    # several times slower (LighterGlue at 512 x 512 keypoints takes about 4 times as long without this).
    so.add_session_config_entry("session.set_denormal_as_zero", "1")
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    if spinning and not spin_between_runs:
        so.add_session_config_entry("session.force_spinning_stop", "1")
    try:
        return ort.InferenceSession(str(path), so, providers=providers)
    except Exception as exc:  # onnxruntime raises its own (untyped) exception classes
        raise LocatorError(f"{path}: cannot load ONNX model: {exc}") from exc


def _grey(image: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, C) uint8/uint16/float -> (1, 1, H, W) float32 in [0, 1]: the mean of the channels,
    as XFeat was trained (so BGR and RGB give the same result)."""
    if image.dtype == np.uint8:
        scale = 1.0 / 255.0
    elif image.dtype == np.uint16:
        scale = 1.0 / 65535.0
    elif np.issubdtype(image.dtype, np.floating):
        scale = 1.0
    else:
        raise ValueError(f"unsupported image dtype {image.dtype}")
    if image.ndim == 3:
        # One weighted sum per pixel (cv2.transform): numpy's mean over the last axis is a strided reduction,
        # about 25 times slower on a 576 x 576 colour image (9 ms, once per extraction).
        c = image.shape[2]
        img = cv2.transform(image.astype(np.float32, copy=False), np.full((1, c), scale / c, np.float32))
    elif image.ndim == 2:
        img = image.astype(np.float32)
        if scale != 1.0:
            img *= scale
    else:
        raise ValueError(f"expected an (H, W) or (H, W, C) image, got shape {image.shape}")
    return np.ascontiguousarray(img.reshape(img.shape[0], img.shape[1])[None, None])


class Extractor:
    """XFeat: image -> :class:`Features`. ``top_k_max`` is the keypoint count of the graph (from the manifest);
    ``extract`` keeps the best ``top_k <= top_k_max`` of them, after the optional mask."""

    def __init__(
        self,
        model_path: Path,
        *,
        top_k_max: int,
        default_top_k: int = 512,
        threads: int = 2,
        providers: tuple[str, ...] | list[str] = ("cpu",),
        spinning: bool = False,
        spin_between_runs: bool = False,
    ) -> None:
        if not 1 <= default_top_k <= top_k_max:
            raise LocatorError(f"{model_path}: top_k {default_top_k} outside [1, {top_k_max}] of the exported graph")
        self.model_path = Path(model_path)
        self.top_k_max = int(top_k_max)
        self.default_top_k = int(default_top_k)
        self.providers = resolve_providers(tuple(providers))
        self._session = _session(self.model_path, threads, self.providers, spinning, spin_between_runs)
        names = [i.name for i in self._session.get_inputs()], [o.name for o in self._session.get_outputs()]
        if tuple(names[0]) != EXTRACTOR_INPUTS or tuple(names[1]) != EXTRACTOR_OUTPUTS:
            raise LocatorError(f"{model_path}: unexpected graph inputs/outputs {names}")

    def extract(
        self, image: np.ndarray, top_k: int | None = None, mask: np.ndarray | None = None, pad: bool = False
    ) -> Features:
        """``image``: (H, W) grey or (H, W, C) colour (any channel order), uint8, uint16 or float in [0, 1];
        H, W >= 32. ``mask``: optional (H, W) array, keypoints where it is 0 are dropped (before the budget).
        ``pad``: mirror-pad to multiples of 32 instead of letting the graph shrink the image to them (which
        changes the scale by up to 31 px per side: 12 % on a 256 px crop); keypoints on the padding are dropped.
        Returns at most ``top_k`` (default: the constructor's) keypoints, best first."""
        k = self.default_top_k if top_k is None else int(top_k)
        if not 1 <= k <= self.top_k_max:
            raise ValueError(f"top_k must be in [1, {self.top_k_max}] (the exported graph's budget), got {k}")
        h, w = image.shape[:2]
        if h < MIN_IMAGE_SIDE or w < MIN_IMAGE_SIDE:
            raise ValueError(f"image {w}x{h} is smaller than {MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE}")
        if mask is not None and mask.shape[:2] != (h, w):
            raise ValueError(f"mask shape {mask.shape[:2]} differs from the image's {(h, w)}")
        if pad and (h % 32 or w % 32):
            ph, pw = -h % 32, -w % 32
            image = cv2.copyMakeBorder(image, 0, ph, 0, pw, cv2.BORDER_REFLECT_101)
            inner = np.zeros(image.shape[:2], np.uint8)
            inner[:h, :w] = 255 if mask is None else mask
            mask = inner
        x = _grey(image)
        kpts, scores, desc = self._session.run(None, {EXTRACTOR_INPUTS[0]: x})
        kpts, scores, desc = kpts[0], scores[0], desc[0]
        keep = scores > 0
        if mask is not None:
            mh, mw = mask.shape[:2]
            xi = np.clip(np.rint(kpts[:, 0]).astype(np.intp), 0, mw - 1)
            yi = np.clip(np.rint(kpts[:, 1]).astype(np.intp), 0, mh - 1)
            keep &= mask[yi, xi] != 0
        idx = np.flatnonzero(keep)[:k]
        return Features(
            keypoints=np.ascontiguousarray(kpts[idx], np.float32),
            scores=np.ascontiguousarray(scores[idx], np.float32),
            descriptors=np.ascontiguousarray(desc[idx], np.float32),
            image_size=(int(w), int(h)),
        )

    __call__ = extract

    def warm_up(self, size: tuple[int, int] = (640, 480)) -> None:
        """One run on a synthetic image of ``size`` (w, h), so the first real image pays no start-up cost."""
        rng = np.random.default_rng(0)
        self.extract(rng.integers(0, 255, (size[1], size[0]), dtype=np.uint8))


class Matcher:
    """LighterGlue or SuperGlue: two keypoint sets -> :class:`Matches` (mutual matches above ``threshold``, best
    first). The descriptor size and whether the graph takes keypoint scores are read from the graph."""

    def __init__(
        self,
        model_path: Path,
        *,
        threshold: float = 0.1,
        threads: int = 2,
        providers: tuple[str, ...] | list[str] = ("cpu",),
        spinning: bool = False,
        spin_between_runs: bool = False,
    ) -> None:
        self.model_path = Path(model_path)
        self.threshold = float(threshold)
        self.providers = resolve_providers(tuple(providers))
        self._session = _session(self.model_path, threads, self.providers, spinning, spin_between_runs)
        inputs = self._session.get_inputs()
        names = [i.name for i in inputs], [o.name for o in self._session.get_outputs()]
        self.takes_scores = tuple(names[0]) == (*MATCHER_INPUTS, *MATCHER_SCORE_INPUTS)
        if (tuple(names[0]) != MATCHER_INPUTS and not self.takes_scores) or tuple(names[1]) != MATCHER_OUTPUTS:
            raise LocatorError(f"{model_path}: unexpected graph inputs/outputs {names}")
        dim = inputs[MATCHER_INPUTS.index("desc0")].shape[-1]
        self.descriptor_dim = int(dim) if isinstance(dim, int) else DESCRIPTOR_DIM

    def match(
        self,
        kpts0: np.ndarray,
        desc0: np.ndarray,
        kpts1: np.ndarray,
        desc1: np.ndarray,
        size0: tuple[int, int],
        size1: tuple[int, int],
        threshold: float | None = None,
        scores0: np.ndarray | None = None,
        scores1: np.ndarray | None = None,
    ) -> Matches:
        """``kpts*`` (N, 2) (x, y) pixels inside their image, ``desc*`` (N, D), ``size*`` (width, height),
        ``scores*`` (N,) detector scores (SuperGlue's keypoint encoder reads them; 1 when not given).
        Returns the mutual matches with confidence > ``threshold`` (default: the constructor's), best first."""
        th = self.threshold if threshold is None else float(threshold)
        k0, k1 = _points(kpts0, "kpts0"), _points(kpts1, "kpts1")
        d0 = _descriptors(desc0, len(k0), self.descriptor_dim, "desc0")
        d1 = _descriptors(desc1, len(k1), self.descriptor_dim, "desc1")
        # SuperGlue's graph needs two keypoints a side (its Sinkhorn normalisation); fewer cannot make a fit.
        if len(k0) < 2 or len(k1) < 2:
            return Matches(np.zeros((0, 2), np.int64), np.zeros(0, np.float32))
        feed = {
            "kpts0": k0[None],
            "kpts1": k1[None],
            "desc0": d0[None],
            "desc1": d1[None],
            "size0": np.array([size0], np.float32),
            "size1": np.array([size1], np.float32),
        }
        if self.takes_scores:
            feed["scores0"] = _scores(scores0, len(k0), "scores0")[None]
            feed["scores1"] = _scores(scores1, len(k1), "scores1")[None]
        matches0, mscores0 = self._session.run(None, feed)
        m0, s0 = matches0[0], mscores0[0]
        i0 = np.flatnonzero((m0 >= 0) & (s0 > th))
        order = np.argsort(-s0[i0], kind="stable")
        i0 = i0[order]
        pairs = np.stack([i0, m0[i0]], axis=1).astype(np.int64) if len(i0) else np.zeros((0, 2), np.int64)
        return Matches(pairs, np.ascontiguousarray(s0[i0], np.float32))

    def match_features(self, f0: Features, f1: Features, threshold: float | None = None) -> Matches:
        return self.match(
            f0.keypoints,
            f0.descriptors,
            f1.keypoints,
            f1.descriptors,
            f0.image_size,
            f1.image_size,
            threshold,
            f0.scores,
            f1.scores,
        )

    __call__ = match

    def warm_up(self, count: int = 512) -> None:
        """One run on random points, so the first real pair pays no start-up cost."""
        rng = np.random.default_rng(0)
        k = rng.uniform(0, 400, (count, 2)).astype(np.float32)
        d = rng.standard_normal((count, self.descriptor_dim)).astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        self.match(k, d, k, d, (400, 400), (400, 400))


def _points(k: np.ndarray, name: str) -> np.ndarray:
    a = np.ascontiguousarray(k, np.float32)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must be (N, 2), got {k.shape}")
    return a


def _descriptors(d: np.ndarray, n: int, dim: int, name: str) -> np.ndarray:
    a = np.ascontiguousarray(d, np.float32)
    if a.shape != (n, dim):
        raise ValueError(f"{name} must be ({n}, {dim}), got {d.shape}")
    return a


def _scores(s: np.ndarray | None, n: int, name: str) -> np.ndarray:
    if s is None:
        return np.ones(n, np.float32)
    a = np.ascontiguousarray(s, np.float32)
    if a.shape != (n,):
        raise ValueError(f"{name} must be ({n},), got {s.shape}")
    return a


@dataclass(frozen=True)
class Models:
    extractor: Extractor
    matcher: Matcher
    settings: OnnxSettings
    manifest: dict[str, Any] = field(repr=False)
    load_ms: float = 0.0
    # The same network exported with a smaller top-K (None when the folder has none): it gives exactly the
    # extractor's best keypoints, sampling descriptors for fewer of them.
    sorting_extractor: Extractor | None = None
    fallback_matcher: Matcher | None = None  # OnnxSettings.fallback_matcher, None when not set

    def extractor_for(self, top_k: int, masked: bool) -> Extractor:
        """The extractor to give ``top_k`` keypoints: the smaller graph when its top-K covers them and no mask
        (or padding, which masks) drops keypoints after the graph's top-K."""
        small = self.sorting_extractor
        if small is not None and not masked and top_k <= small.top_k_max:
            return small
        return self.extractor

    def warm_up(self) -> None:
        self.extractor.warm_up()
        if self.sorting_extractor is not None:
            self.sorting_extractor.warm_up()
        self.matcher.warm_up(self.settings.top_k_sorting)
        if self.fallback_matcher is not None:
            self.fallback_matcher.warm_up(self.settings.top_k_sorting)


def read_manifest(models_dir: Path) -> dict[str, Any]:
    path = Path(models_dir) / MANIFEST_NAME
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise LocatorError(f"{path}: model manifest is missing (run gangue models export)") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LocatorError(f"{path}: model manifest is unreadable: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT or not isinstance(doc.get("models"), dict):
        raise LocatorError(f"{path}: not a model manifest of format {MANIFEST_FORMAT}")
    return doc


def verify_model(models_dir: Path, manifest: dict[str, Any], name: str) -> tuple[Path, dict[str, Any]]:
    """Path and manifest entry of model ``name``; LocatorError naming the file if missing or if its sha256 differs."""
    entry = manifest["models"].get(name)
    manifest_path = Path(models_dir) / MANIFEST_NAME
    if not isinstance(entry, dict) or not isinstance(entry.get("file"), str) or not entry.get("sha256"):
        raise LocatorError(f"{manifest_path}: no entry for model {name!r}")
    path = Path(models_dir) / entry["file"]
    if not path.is_file():
        raise LocatorError(f"{path}: model file is missing (listed in {manifest_path})")
    digest = sha256_file(path)
    if digest != entry["sha256"]:
        raise LocatorError(
            f"{path}: sha256 {digest} does not match the manifest ({entry['sha256']}): corrupt or replaced model file"
        )
    return path, entry


def model_for_role(models_dir: Path, manifest: dict[str, Any], role: str, default: str) -> str:
    """Name of the manifest's model with ``role`` (extractor/matcher); ``default`` in an old manifest."""
    names = [n for n, e in manifest["models"].items() if isinstance(e, dict) and e.get("role") == role]
    if len(names) > 1:
        raise LocatorError(f"{Path(models_dir) / MANIFEST_NAME}: {len(names)} models with role {role!r}: {names}")
    return names[0] if names else default


def matcher_name(models_dir: Path, manifest: dict[str, Any], wanted: str | None) -> str:
    """``wanted`` when the manifest lists it as a matcher; with ``wanted`` None, the manifest's only matcher
    (or ``lighterglue`` among several); otherwise LocatorError listing the matchers."""
    names = [n for n, e in manifest["models"].items() if isinstance(e, dict) and e.get("role") == "matcher"]
    if wanted is None:
        wanted = names[0] if len(names) == 1 else MATCHER_NAME
    if wanted in names:
        return wanted
    raise LocatorError(
        f"{Path(models_dir) / MANIFEST_NAME}: no matcher model {wanted!r}; valid matchers: {', '.join(names) or 'none'}"
    )


def limit_blas_threads(threads: int) -> None:
    """Cap numpy's BLAS thread pool, process-wide (0: leave it). The products the locators make (descriptor
    similarities of a few hundred keypoints) take a millisecond on one thread, and idle BLAS threads
    busy-wait against ONNX Runtime's on a 2-core sorter."""
    if threads > 0:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=threads, user_api="blas")


class _SessionOptions(TypedDict):
    threads: int
    providers: tuple[str, ...]
    spinning: bool
    spin_between_runs: bool


def load_models(models_dir: str | Path | None = None, settings: OnnxSettings | None = None) -> Models:
    """Verify the manifest and both ONNX files in ``models_dir`` (default ``settings.models_dir``) and build
    the sessions once. Without ``settings``: the folder's matcher alone (its only one, or lighterglue). Raises
    LocatorError naming the file on a missing or altered file."""
    t0 = time.perf_counter()
    wanted_matcher = settings.matcher if settings is not None else None  # None: the folder's matcher
    fallback_name = settings.fallback_matcher if settings is not None else ""  # and without settings, alone
    settings = settings or OnnxSettings()
    root = Path(models_dir) if models_dir is not None else settings.models_dir
    manifest = read_manifest(root)
    xname = model_for_role(root, manifest, "extractor", EXTRACTOR_NAME)
    xpath, xentry = verify_model(root, manifest, xname)
    mpath, _ = verify_model(root, manifest, matcher_name(root, manifest, wanted_matcher))
    top_k_max = _exported_top_k(root, xname, xentry)
    sname = model_for_role(root, manifest, "sorting_extractor", SORTING_EXTRACTOR_NAME)
    for key in ("top_k_recognition", "top_k_sorting"):
        if getattr(settings, key) > top_k_max:
            raise LocatorError(f"{xpath}: {key} {getattr(settings, key)} exceeds the exported top-K {top_k_max}")
    limit_blas_threads(settings.blas_threads)
    # Every session gets the same threads, providers and spinning.
    sessions: _SessionOptions = {
        "threads": settings.threads,
        "providers": settings.providers,
        "spinning": settings.allow_spinning,
        "spin_between_runs": settings.spin_between_runs,
    }
    extractor = Extractor(xpath, top_k_max=top_k_max, default_top_k=settings.top_k_sorting, **sessions)
    sorting_extractor = None
    if sname in manifest["models"]:
        spath, sentry = verify_model(root, manifest, sname)
        sorting_top_k = _exported_top_k(root, sname, sentry)
        sorting_extractor = Extractor(
            spath, top_k_max=sorting_top_k, default_top_k=min(settings.top_k_sorting, sorting_top_k), **sessions
        )
    fallback = None
    if fallback_name:
        try:
            fallback_model = matcher_name(root, manifest, fallback_name)
        except LocatorError as exc:  # say which setting names it: the default fallback is easily forgotten
            raise LocatorError(f'fallback_matcher: {exc} (fallback_matcher: "" runs none)') from None
        fpath, _ = verify_model(root, manifest, fallback_model)
        if fpath == mpath:
            raise LocatorError(f"{root / MANIFEST_NAME}: fallback_matcher is the matcher itself ({fpath.name})")
        fallback = Matcher(fpath, threshold=settings.match_threshold, **sessions)
    matcher = Matcher(mpath, threshold=settings.match_threshold, **sessions)
    load_ms = (time.perf_counter() - t0) * 1000.0
    return Models(extractor, matcher, settings, manifest, load_ms, sorting_extractor, fallback)


def _exported_top_k(root: Path, name: str, entry: dict[str, Any]) -> int:
    try:
        return int(entry["export"]["top_k"])
    except (KeyError, TypeError, ValueError) as exc:
        raise LocatorError(f"{root / MANIFEST_NAME}: {name}.export.top_k is missing") from exc
