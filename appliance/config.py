"""The appliance configuration: one frozen dataclass per section, loaded from YAML at one boundary.

``config/appliance.example.yaml`` documents every key; a test checks that each key here appears
there, so the two cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from appliance.enhance import MsrcrSettings
from appliance.errors import ConfigError
from appliance.models.runtime import OnnxSettings, SpsgOnnxSettings
from appliance.settings import build, setting

REPO_ROOT = Path(__file__).resolve().parents[1]
BUILTIN_REGISTER_MAP = REPO_ROOT / "config" / "modbus_map.yaml"
BUILTIN_DBC = REPO_ROOT / "config" / "gangue.dbc"
DEFAULT_STATE_DIR = Path("/var/lib/gangue/state")

WordOrder = Literal["ABCD", "CDAB"]


@dataclass(frozen=True)
class SpoolSettings:
    directory: Path = setting(doc="Spool directory the recognition system drops <id>.png then <id>.json into")
    poll_interval_s: float = setting(0.02, doc="How often the spool is scanned for new pairs", min=0.001, max=5)
    max_json_bytes: int = setting(1_000_000, doc="Larger recognition JSON files are refused", min=256)
    image_wait_s: float = setting(
        2.0, doc="A JSON whose image has not appeared after this long fails as 'missing image'", min=0
    )


@dataclass(frozen=True)
class CalibrationSettings:
    file: Path = setting(doc="Sorting calibration YAML (homography, intrinsics, encoder scale, camera offset)")


@dataclass(frozen=True)
class TrackingSettings:
    trigger_line_mm: float = setting(
        0.0, doc="Belt x (sorting frame, mm) at which the predicted target centre triggers the camera"
    )
    encoder_bits: int = setting(32, doc="Width of the encoder counter; counts wrap modulo 2**bits", min=8, max=64)
    speed_window_s: float = setting(0.5, doc="Time window of samples used for the belt speed estimate", min=0.01)
    stopped_below_mm_s: float = setting(2.0, doc="Belt speeds below this count as a stopped belt", min=0)
    encoder_stale_s: float = setting(
        0.5, doc="No encoder sample for this long means the encoder link is dead", min=0.01
    )
    default_target_size_mm: float = setting(
        220.0, doc="Target size assumed when the recognition JSON gives no size_mm", min=10
    )
    max_target_age_s: float = setting(
        120.0, doc="A target that has not reached the trigger line after this long fails as 'expired'", min=1
    )
    search_margin_mm: float = setting(
        90.0, doc="Margin around the predicted target box searched in the sorting image", min=0
    )


@dataclass(frozen=True)
class ModbusEndpoint:
    host: str = setting("127.0.0.1", doc="PLC address")
    port: int = setting(502, doc="Modbus TCP port", min=1, max=65535)
    device_id: int = setting(1, doc="Modbus unit / device id", min=0, max=255)
    timeout_s: float = setting(0.5, doc="Timeout of one Modbus request", min=0.01, max=30)
    word_order: WordOrder = setting("ABCD", doc="Order of the two 16-bit words of 32-bit values")
    register_map: Path = setting(BUILTIN_REGISTER_MAP, doc="Register map YAML shared with the PLC program")


@dataclass(frozen=True)
class CanBusSettings:
    interface: str = setting("socketcan", doc="python-can interface: socketcan in production, virtual in tests")
    channel: str = setting("can0", doc="CAN channel (socketcan: the network interface; virtual: any name)")
    bitrate: int = setting(
        0, doc="Bit rate passed to the interface; 0 = leave it as configured (socketcan: ip link)", min=0
    )
    dbc: Path = setting(BUILTIN_DBC, doc="DBC file describing the frames, shared with the PLC program")
    reopen_delay_s: float = setting(0.2, doc="First delay before re-opening the bus after bus-off", min=0.01)
    reopen_delay_max_s: float = setting(5.0, doc="Re-open delay cap (exponential backoff)", min=0.01)


@dataclass(frozen=True)
class CanEncoderSettings(CanBusSettings):
    timeout_s: float = setting(
        0.2, doc="No encoder frame for this long: read() raises 'stale' (link dead, not a stopped belt)", min=0.001
    )


@dataclass(frozen=True)
class EncoderSettings:
    backend: str = setting("modbus", doc="Encoder source backend: modbus (PLC register, polled) or can (CAN node)")
    poll_hz: float = setting(200.0, doc="Encoder polling rate", min=1, max=5000)
    max_sample_uncertainty_s: float = setting(
        0.0025, doc="Polled samples whose round trip / 2 exceeds this are not used (timestamp too uncertain)", min=0
    )
    modbus: ModbusEndpoint = field(default_factory=ModbusEndpoint)
    can: CanEncoderSettings = field(default_factory=CanEncoderSettings)


@dataclass(frozen=True)
class FileCameraSettings:
    pattern: str = setting(
        "", doc="Folder, or glob, of image files served in sorted order by the 'files' camera (one per trigger)"
    )
    loop: bool = setting(True, doc="Start again at the first file after the last")


@dataclass(frozen=True)
class AravisCameraSettings:
    device: str = setting(
        "", doc="GenICam camera to open: Aravis device id, serial number, IP address or MAC; empty = the first found"
    )
    trigger_line: str = setting("Line0", doc="TriggerSource used when camera.trigger is hardware (the encoder input)")
    buffers: int = setting(4, doc="Stream buffers queued to the camera", min=2, max=64)
    packet_size: int = setting(
        0, doc="GigE Vision stream packet size in bytes; 0 = negotiate the largest the network carries", min=0
    )


@dataclass(frozen=True)
class V4l2CameraSettings:
    device: str = setting("/dev/video0", doc="V4L2 device path (a /dev/v4l/by-id/ path survives re-plugging)")
    fourcc: str = setting("MJPG", doc="Pixel format fourcc asked of the driver (MJPG, YUYV, ...); empty = default")
    fps: float = setting(0.0, doc="Frame rate requested from the driver; 0 = leave the driver's", min=0, max=1000)


CameraTrigger = Literal["software", "hardware"]


@dataclass(frozen=True)
class CameraSettings:
    backend: str = setting(
        "files", doc="Camera backend: aravis (GenICam), v4l2 (USB/UVC), files (images from disk); sim: the demo's"
    )
    grab_timeout_s: float = setting(1.0, doc="Longest wait for a triggered frame", min=0.01, max=60)
    trigger: CameraTrigger = setting(
        "software",
        doc="software: the appliance triggers at the encoder tick; hardware: the camera's trigger line is wired "
        "to the encoder (aravis only)",
    )
    exposure_us: float | None = setting(None, doc="Exposure time in microseconds; null = leave the camera's", min=1)
    gain: float | None = setting(
        None, doc="Gain (GenICam: usually dB; V4L2: the driver's raw value); null = leave the camera's", min=0
    )
    pixel_format: str = setting("", doc="GenICam PixelFormat (Mono8, RGB8, BayerRG8, ...); empty = the camera's")
    width: int = setting(0, doc="Region of interest width in pixels; 0 = leave the camera's region", min=0)
    height: int = setting(0, doc="Region of interest height in pixels; 0 = leave the camera's region", min=0)
    offset_x: int = setting(0, doc="Region of interest left edge (needs width and height)", min=0)
    offset_y: int = setting(0, doc="Region of interest top edge (needs width and height)", min=0)
    reconnect_delay_s: float = setting(
        0.5, doc="After a lost camera, first wait before reopening it (doubles after each failure)", min=0.01
    )
    reconnect_delay_max_s: float = setting(10.0, doc="Reconnect wait cap (bounded exponential backoff)", min=0.01)
    files: FileCameraSettings = field(default_factory=FileCameraSettings)
    aravis: AravisCameraSettings = field(default_factory=AravisCameraSettings)
    v4l2: V4l2CameraSettings = field(default_factory=V4l2CameraSettings)


@dataclass(frozen=True)
class ClassicalLocatorSettings:
    # OpenCV 5 moved AKAZE to contrib's xfeatures2d (hence the contrib build in the dependencies).
    detector: Literal["orb", "akaze", "sift"] = setting("orb", doc="Keypoint detector/descriptor: orb, akaze or sift")
    max_features: int = setting(3000, doc="Keypoint budget per image", min=16)
    rescale: bool = setting(
        True,
        doc="Shrink the sorting crop to the recognition image's scale when the calibrations say it is finer "
        "(never enlarged): the detectors are multi-scale, and a crop of a quarter the pixels is detected about "
        "three times faster",
    )
    ratio: float = setting(0.85, doc="Lowe ratio test threshold", min=0.1, max=1.0)
    fast_threshold: int = setting(10, doc="ORB: FAST corner threshold (lower finds more corners)", min=1, max=100)
    akaze_threshold: float = setting(0.0008, doc="AKAZE: detector response threshold", min=0)


@dataclass(frozen=True)
class GeometrySettings:
    method: Literal["prosac", "ransac", "magsac"] = setting(
        "prosac", doc="Robust homography estimator; PROSAC needs matches sorted best-first"
    )
    reproj_threshold_px: float = setting(3.0, doc="Inlier threshold in sorting pixels", min=0.1)
    # A robust estimator stops when the best model so far would have been drawn with this confidence, an
    # estimate that assumes uniform samples; PROSAC draws from the best-ranked matches first, where a run of
    # confident near-misses (3-5 px off) can support a model 4-5 px wrong, so it stopped before drawing the
    # right one (README, "Matching: IMSSP", PROSAC).
    confidence: float = setting(
        0.9999999,
        doc="Stopping confidence of the robust fit (higher: more samples before it stops; OpenCV refuses 1)",
        min=0.5,
        max=0.999999999,
    )
    max_iters: int = setting(5000, doc="Most samples the robust fit draws", min=10)
    # 3.0, the confident matches' threshold, since session 23 (2.5 in session 22, session 21's answer to
    # near-misses under harsh light: GD-CX mixed P 97.99 -> 97.42 % at 3 px over 40 pairs). Those near-misses
    # came with the recognition mask grown onto the belt; with the outline alone the least confident matches
    # (imssp outputs all down to 0) at 2.5-3 px from the fit are right: full datasets GD-ST 0.3 alpha R 95.5 ->
    # 97.8 %, GD-CX mixed R 95.9 -> 96.9 %, P 98.9 -> 98.7 % (README, "The weak ones within 3 px again").
    weak_match_threshold_px: float = setting(
        3.0,
        doc="Inlier threshold in sorting pixels for the matches outside the robust fit's sample (below "
        "locator.imssp.fit_min_confidence): they join a fit only this close to it (0: reproj_threshold_px)",
        min=0,
    )
    refine: bool = setting(True, doc="Least-squares refit on the robust inliers, then re-select the inliers")
    min_inliers: int = setting(12, doc="Fewer inliers: not found (reason 'few_inliers')", min=4)
    min_inlier_ratio: float = setting(0.2, doc="Lower inlier ratio: not found", min=0, max=1)
    scale_range: tuple[float, float] = setting(
        (0.25, 6.0), doc="Allowed linear scale recognition -> sorting pixels, sqrt(det)"
    )
    # 1.1: both cameras look down on a flat belt, so the true ratio is near 1 (at most 1.017 on 320 bench
    # pairs of four levels); fits tilted up to 1.3 came from inliers on one part of the rock and put the
    # centre 5-8 mm off (GD-CX mixed pairs 62, 96), while the similarity that then replaces them localizes both.
    max_perspective_ratio: float = setting(
        1.1, doc="Largest ratio of the homogeneous scale w across the target outline (1 = affine)", min=1
    )
    max_anisotropy: float = setting(
        1.6, doc="Largest ratio of the singular values of the linear part (shear/stretch)", min=1
    )
    # 0 since session 22 (6 before): a keypoint outside the outline lies on the belt or on a neighbour, which do
    # not move with a rock that slides or turns; the fit took such points in as near-miss inliers (GD-CX mixed,
    # 20 pairs: P 98.4 -> 99.5 %, R 92.8 -> 93.7 %; README, "The target as drawn, and guided matching").
    mask_dilate_px: int = setting(0, doc="Target outline grown by this much before keypoints are taken", min=0)
    # 0.5: on the bench, 239 found targets agreed 0.58-1.00 (median 0.98-0.99; the 0.58 a GD-PH pair found but
    # not localized), while absent targets that a similarity through 14-20 clustered matches "found"
    # (recognition of one scene, sorting image of another) agreed 0.01-0.21 (README, "Second opinion and
    # appearance check").
    min_appearance: float = setting(
        0.5,
        doc="Lowest band-passed texture correlation between the target in the recognition image and the found "
        "place in the sorting image (reason 'appearance'); 0: not checked",
        min=0,
        max=1,
    )
    similarity_fallback: bool = setting(
        True,
        doc="A homography refused for its shape (perspective, anisotropic) is replaced by a robust similarity "
        "(rotation, scale, shift) when that passes every check: clustered inliers can tilt a full homography",
    )


@dataclass(frozen=True)
class MatchRefineSettings:
    # The network sees the sorting crop resampled to the recognition scale (about 2 sorting pixels per
    # pixel), so its keypoints are whole pixels there; refining the inliers at full resolution recovers
    # the sorting camera's precision before the final fit.
    enabled: bool = setting(True, doc="Sub-pixel refinement of the inliers by normalised cross-correlation")
    patch_px: int = setting(15, doc="Side of the patch searched for, in sorting pixels (odd)", min=5, max=63)
    search_px: int = setting(4, doc="Search radius around the fitted position, in sorting pixels", min=1, max=16)
    min_ncc: float = setting(0.6, doc="Weaker correlation peaks keep the match unrefined", min=-1, max=1)


@dataclass(frozen=True)
class GuidedMatchSettings:
    # After the fit is verified (never before: these matches exist because the fit predicts them), each
    # recognition keypoint in no inlier (unmatched, or in a match the fit rejected) is looked for where the
    # homography puts it; a sorting keypoint there, in no inlier, whose descriptor is the mutual best joins the
    # result (appliance.locator.guided). The radius is tighter than the refit's 3 px (which would keep a guided
    # match up to that far): these matches exist only because the fit predicts them; at 3 px the held-out
    # photographs lost precision (GD-PH, 80 pairs: P 93.2 -> 92.9 %; README, "The target as drawn, and guided
    # matching").
    enabled: bool = setting(True, doc="Add the keypoint pairs the verified homography and the descriptors agree on")
    radius_px: float = setting(
        2.5, doc="How near the homography's prediction a sorting keypoint must lie, in sorting pixels", min=0.5, max=8
    )
    min_similarity: float = setting(
        0.5, doc="Lowest cosine similarity of the two descriptors (L2-normalised, 1 = the same)", min=-1, max=1
    )


@dataclass(frozen=True)
class ImsspSettings:
    # Defaults chosen with `gangue bench` (see docs/bench-results.md).
    enhance: bool = setting(True, doc="Improved MSRCR on both images before feature extraction (the seed's step 1)")
    rotations_deg: tuple[float, ...] = setting(
        (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0),
        doc="Recognition features are also computed turned by these angles (degrees, clockwise): a rock can "
        "land any way up and the learned descriptors tolerate only about +-25 degrees",
    )
    rotation_candidates: int = setting(
        2,
        doc="Turned copies tried with the matcher, the one nearest the turn estimated from the descriptors "
        "first; the next only while one homography explains fewer than 2 x geometry.min_inliers of the "
        "matches so far",
        min=1,
        max=4,
    )
    sorting_preselect: int = setting(
        256,
        doc="Give the matcher only this many sorting keypoints, those most similar to a recognition "
        "descriptor (0: all of them)",
        min=0,
    )
    preselect_radius_px: float = setting(
        12.0,
        doc="When the turn estimate's similarity fit explains at least preselect_min_evidence pairs, the "
        "sorting keypoints within this many network pixels of a recognition keypoint placed by that fit are "
        "pre-selected first, the most similar of the rest fill sorting_preselect; 0: by similarity alone",
        min=0.0,
    )
    preselect_min_evidence: int = setting(
        10, doc="Pairs the turn estimate's fit needs before its placement orders the pre-selection", min=3
    )
    rescale: bool = setting(True, doc="Resample the sorting crop to the recognition image's scale before matching")
    network_scale: float = setting(
        1.0,
        doc="Both images reach the networks at this fraction of the recognition scale: fewer pixels, faster "
        "extraction, coarser keypoints (the refinement still works at the sorting camera's full resolution)",
        min=0.25,
        max=2.0,
    )
    recognition_lowpass: bool = setting(
        True,
        doc="Where the sorting camera resolves the target more coarsely than the recognition image (scale hint "
        "< 1), the recognition image is reduced to that resolution and enlarged back before its features are "
        "extracted, so that both images carry the same detail",
    )
    # The matcher's output threshold (onnx.match_threshold) is lower: its least confident right matches are
    # recall, but under harsh conditions its least confident wrong ones, voting in PROSAC, carried wrong models
    # (GD-CX mixed P 98.37 -> 97.84 % over 200 pairs at 0.02; 98.17 with this floor). They join the result only
    # where the model that the confident ones fitted agrees with them, within geometry.weak_match_threshold_px
    # (README, "Match threshold 0.02, fit floor 0.05" and "Every mutual match, the weak ones within 2.5 px").
    fit_min_confidence: float = setting(
        0.05,
        doc="Matches below this matcher confidence take no part in the robust fit (samples or votes); the "
        "fitted homography's refit then takes in every match it agrees with. 0: all matches fit",
        min=0,
        max=1,
    )
    max_crop_side_px: int = setting(
        960, doc="Longest side of the (rescaled) sorting crop given to the network", min=64, max=4096
    )
    pad: bool = setting(
        False,
        doc="Mirror-pad images to the network's multiple of 32 px instead of letting it shrink them "
        "(a scale change of up to 31 px per side)",
    )
    recognition_context_px: int = setting(
        0,
        doc="Recognition features are extracted on the target's bounding box grown by this much (px); "
        "0 = the whole recognition image",
        min=0,
    )
    second_opinion: Literal["", "sift", "akaze", "orb"] = setting(
        "sift",
        doc="When the networks' matches give no verified target, match the same search region again with this "
        "classical detector (locator.classical's budget and ratio test; the same geometry checks) and take its "
        "result if it passes them; its recognition features are detected when the target arrives. Empty: none "
        "(README, 'Second opinion and appearance check')",
    )
    onnx: OnnxSettings = field(default_factory=OnnxSettings)
    msrcr: MsrcrSettings = field(default_factory=MsrcrSettings)
    refine: MatchRefineSettings = field(default_factory=MatchRefineSettings)
    guided: GuidedMatchSettings = field(default_factory=GuidedMatchSettings)


@dataclass(frozen=True)
class SuperPointSuperGlueSettings:
    # The superpoint+superglue backend runs the imssp pipeline (locator.imssp: MSRCR, turns, crop,
    # refinement) with these models instead of XFeat + LighterGlue.
    onnx: SpsgOnnxSettings = field(default_factory=SpsgOnnxSettings)


@dataclass(frozen=True)
class DelayedLocatorSettings:
    # The 'delayed' backend: another backend plus a fixed extra time per target (soak tests, a hung matcher).
    inner: str = setting("classical", doc="Backend that does the matching behind the delay: classical or imssp")
    delay_s: float = setting(0.0, doc="Extra time spent on each delayed target before matching", min=0)
    every: int = setting(1, doc="Delay every Nth target only (1: every target)", min=1)


@dataclass(frozen=True)
class LocatorSettings:
    backend: str = setting(
        "imssp",
        doc="Matching backend: imssp (learned, default), superpoint+superglue (the seed's networks, weights "
        "trained here), classical, or delayed (tests: slow matching)",
    )
    classical: ClassicalLocatorSettings = field(default_factory=ClassicalLocatorSettings)
    imssp: ImsspSettings = field(default_factory=ImsspSettings)
    superpoint_superglue: SuperPointSuperGlueSettings = field(default_factory=SuperPointSuperGlueSettings)
    delayed: DelayedLocatorSettings = field(default_factory=DelayedLocatorSettings)
    geometry: GeometrySettings = field(default_factory=GeometrySettings)


@dataclass(frozen=True)
class ModbusPlcSettings(ModbusEndpoint):
    retries: int = setting(2, doc="Retries of one request before the link counts as down", min=0, max=20)
    reconnect_delay_s: float = setting(0.2, doc="First reconnect delay", min=0.01)
    reconnect_delay_max_s: float = setting(5.0, doc="Reconnect delay cap (exponential backoff)", min=0.01)
    heartbeat_period_s: float = setting(0.5, doc="Heartbeat register increment period", min=0.05, max=60)
    ack_poll_s: float = setting(0.01, doc="How often mailbox acknowledgements are read", min=0.001, max=5)


@dataclass(frozen=True)
class CanPlcSettings(CanBusSettings):
    window: int = setting(4, doc="Targets sent and not yet acknowledged at a time", min=1, max=64)
    ack_timeout_s: float = setting(0.25, doc="A target not acknowledged after this long is sent again", min=0.001)
    heartbeat_period_s: float = setting(0.1, doc="Appliance heartbeat frame period", min=0.01, max=60)
    plc_timeout_s: float = setting(
        1.0, doc="No PLC heartbeat frame for this long: the link counts as down", min=0.05, max=60
    )


@dataclass(frozen=True)
class PlcSettings:
    backend: str = setting("modbus", doc="PLC link backend: modbus (TCP mailbox) or can (DBC frames)")
    outbox_limit: int = setting(256, doc="Targets queued for the PLC; beyond this the oldest is dropped", min=1)
    max_target_age_s: float = setting(
        5.0,
        doc="A queued target older than this (since its sorting image) has passed the robot: dropped, with the "
        "targets_dropped fault bit and a counter",
        min=0.05,
    )
    journal: bool = setting(True, doc="Journal unacknowledged targets under state_dir and replay them after a restart")
    modbus: ModbusPlcSettings = field(default_factory=ModbusPlcSettings)
    can: CanPlcSettings = field(default_factory=CanPlcSettings)


@dataclass(frozen=True)
class HttpSettings:
    enabled: bool = setting(True, doc="Serve /metrics (Prometheus text) and /health (JSON) over HTTP")
    host: str = setting("127.0.0.1", doc="Address the health/metrics endpoint binds to (loopback by default)")
    port: int = setting(9310, doc="Port of the health/metrics endpoint (0: any free port, logged)", min=0, max=65535)


@dataclass(frozen=True)
class ServiceSettings:
    http: HttpSettings = field(default_factory=HttpSettings)
    watchdog_stall_s: float = setting(
        10.0,
        doc="A pipeline thread that has not come round its loop for this long counts as hung: the systemd "
        "watchdog pings stop (and systemd restarts the service)",
        min=0.1,
    )
    ready_timeout_s: float = setting(
        10.0,
        doc="At start, wait up to this long for the PLC link before READY=1 (STATUS then says what is degraded)",
        min=0,
    )
    drain_timeout_s: float = setting(
        10.0,
        doc="On SIGTERM: time to finish the targets in flight and flush the PLC outbox; what is left stays "
        "journalled and claimed for the next start",
        min=0,
    )


@dataclass(frozen=True)
class ApplianceConfig:
    spool: SpoolSettings
    calibration: CalibrationSettings
    tracking: TrackingSettings = field(default_factory=TrackingSettings)
    encoder: EncoderSettings = field(default_factory=EncoderSettings)
    camera: CameraSettings = field(default_factory=CameraSettings)
    locator: LocatorSettings = field(default_factory=LocatorSettings)
    plc: PlcSettings = field(default_factory=PlcSettings)
    service: ServiceSettings = field(default_factory=ServiceSettings)
    state_dir: Path = setting(
        DEFAULT_STATE_DIR, doc="Persistent state of the appliance (the PLC delivery journal); must be writable"
    )
    classes: dict[str, int] = setting(
        factory=lambda: {"gangue": 1, "coal": 2}, doc="Class name -> class code written to the PLC"
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = setting("INFO", doc="Log level")


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> ApplianceConfig:
    """Load and validate a configuration file. ``overrides`` is merged over the file (deep)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:  # a binary/corrupt file is unreadable too
        raise ConfigError(str(path), "", f"cannot read: {getattr(exc, 'strerror', None) or exc}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(str(path), "", f"not valid YAML: {exc}") from exc
    return config_from_dict(data, file=str(path), base_dir=path.parent, overrides=overrides)


def config_from_dict(
    data: Any, *, file: str, base_dir: Path | None = None, overrides: dict[str, Any] | None = None
) -> ApplianceConfig:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(file, "", f"top level must be a mapping, got {type(data).__name__}")
    if overrides:
        data = deep_merge(data, overrides)
    config = build(ApplianceConfig, data, file=file, base_dir=base_dir)
    _cross_check(config, file)
    return config


def check_camera_settings(camera: CameraSettings, file: str, key: str = "camera") -> None:
    """Relations between camera keys that single-key bounds cannot express (also used by `gangue camera`)."""
    if camera.reconnect_delay_max_s < camera.reconnect_delay_s:
        raise ConfigError(file, f"{key}.reconnect_delay_max_s", f"must be >= {key}.reconnect_delay_s")
    if (camera.width == 0) != (camera.height == 0):
        raise ConfigError(file, f"{key}.width", "set width and height together (both 0 = the camera's region)")
    if camera.width == 0 and (camera.offset_x or camera.offset_y):
        raise ConfigError(file, f"{key}.offset_x", "a region offset needs width and height")


def _cross_check(config: ApplianceConfig, file: str) -> None:
    check_camera_settings(config.camera, file)
    if config.plc.modbus.reconnect_delay_max_s < config.plc.modbus.reconnect_delay_s:
        raise ConfigError(file, "plc.modbus.reconnect_delay_max_s", "must be >= plc.modbus.reconnect_delay_s")
    for section, bus in (("plc.can", config.plc.can), ("encoder.can", config.encoder.can)):
        if bus.reopen_delay_max_s < bus.reopen_delay_s:
            raise ConfigError(file, f"{section}.reopen_delay_max_s", f"must be >= {section}.reopen_delay_s")
    lo, hi = config.locator.geometry.scale_range
    if not 0 < lo < hi:
        raise ConfigError(file, "locator.geometry.scale_range", f"need 0 < low < high, got [{lo}, {hi}]")
    for name, code in config.classes.items():
        if not 0 <= code <= 0xFFFF:
            raise ConfigError(file, f"classes.{name}", f"class code must fit 16 bits, got {code}")


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out
