# Gangue sorter vision appliance - example configuration (/etc/gangue/appliance.yaml).
#
# Every key the appliance knows is listed here with its default; unknown keys are refused at start,
# and every error names this file, the key path and what is wrong. Relative paths are resolved
# against the directory of this file. Units are in the key names (_s seconds, _mm millimetres).

# --- Recognition source: the spool the upstream recognition system writes into ----------------
spool:
  # Where <id>.png and then <id>.json are dropped. claimed/, done/ and failed/ are made inside.
  directory: /var/lib/gangue/spool
  # How often the spool is scanned for new pairs.
  poll_interval_s: 0.02
  # Larger recognition JSON files are refused (moved to failed/ with a reason).
  max_json_bytes: 1000000
  # A JSON whose image has not appeared after this long fails as "missing image".
  image_wait_s: 2.0

# --- Calibration -----------------------------------------------------------------------------------
calibration:
  # Sorting calibration: belt homography, optional intrinsics, encoder counts/mm, camera offset.
  # The appliance refuses to start when it is missing or invalid.
  file: /etc/gangue/calibration/sorting.yaml

# --- Tracker ---------------------------------------------------------------------------------------
tracking:
  # Belt x (sorting frame, mm) at which a target's predicted centre triggers the sorting camera.
  trigger_line_mm: 0.0
  # Width of the encoder counter; counts wrap modulo 2**bits.
  encoder_bits: 32
  # Time window of encoder samples used for the belt speed estimate.
  speed_window_s: 0.5
  # Belt speeds below this count as a stopped belt.
  stopped_below_mm_s: 2.0
  # No encoder sample for this long means the encoder link is dead (not a stopped belt).
  encoder_stale_s: 0.5
  # Target size assumed when the recognition JSON gives no size_mm.
  default_target_size_mm: 220.0
  # A target that has not reached the trigger line after this long fails as "expired".
  max_target_age_s: 120.0
  # Margin (mm) around the predicted target searched in the sorting image: covers slip and drift.
  search_margin_mm: 90.0

# --- Encoder source --------------------------------------------------------------------------------
encoder:
  # Backend: modbus (a counter register of the PLC, polled) or can (an encoder that is a CAN node and
  # sends ENCODER_COUNT frames, see config/gangue.dbc).
  backend: modbus
  # Polling rate; each sample is stamped with the midpoint of its request.
  poll_hz: 200.0
  # Samples whose round trip / 2 exceeds this are not used: their timestamp is too uncertain.
  max_sample_uncertainty_s: 0.0025
  modbus:
    # PLC address and Modbus TCP port.
    host: 192.0.2.10
    port: 502
    # Modbus unit / device id.
    device_id: 1
    # Timeout of one Modbus request.
    timeout_s: 0.5
    # Order of the two 16-bit words of 32-bit values: ABCD (high word first) or CDAB.
    word_order: ABCD
    # Register map shared with the PLC program (default: config/modbus_map.yaml of this release).
    register_map: modbus_map.yaml
  can:
    # python-can interface (socketcan in production; virtual, in-process only, in tests) and channel.
    interface: socketcan
    channel: can0
    # Bit rate handed to the interface; 0 leaves it as configured (socketcan: `ip link set can0 type
    # can bitrate 500000 restart-ms 100`).
    bitrate: 0
    # DBC file describing the frames (default: config/gangue.dbc of this release).
    dbc: gangue.dbc
    # After bus-off or a failed open the bus is re-opened with exponential backoff up to the cap.
    reopen_delay_s: 0.2
    reopen_delay_max_s: 5.0
    # No ENCODER_COUNT frame for this long: the encoder link is dead ("stale", not a stopped belt).
    timeout_s: 0.2

# --- Sorting camera --------------------------------------------------------------------------------
camera:
  # Backend: aravis (GenICam: GigE Vision / USB3 Vision cameras, through Aravis), v4l2 (USB/UVC
  # cameras through OpenCV), files (images from disk, for commissioning and replay). Check a camera
  # with `gangue camera list` and `gangue camera grab --config FILE --out frame.png`.
  backend: files
  # Longest wait for a triggered frame.
  grab_timeout_s: 1.0
  # software: the appliance triggers the camera when a target reaches the trigger line (encoder
  # tick); hardware: the camera's trigger input is wired to the encoder (aravis only; the line is
  # camera.aravis.trigger_line).
  trigger: software
  # Exposure time in microseconds; null = leave the camera's setting (V4L2: manual exposure is
  # switched on and the value sent in the driver's 100 us units).
  exposure_us: null
  # Gain (GenICam Gain, usually dB; V4L2: the driver's raw value); null = leave the camera's.
  gain: null
  # GenICam PixelFormat: Mono8, Mono16, RGB8, BGR8, BayerRG8/GR8/GB8/BG8; empty = the camera's.
  # Frames are handed to the locator as 8-bit BGR whatever the camera sends. (V4L2: camera.v4l2.fourcc.)
  pixel_format: ""
  # Region of interest in sensor pixels; width = height = 0 leaves the camera's region (offsets 0).
  width: 0
  height: 0
  offset_x: 0
  offset_y: 0
  # A camera that stops answering mid-run (cable pulled, power cut) is reopened on the next
  # trigger after this wait, doubled after each failed attempt up to the cap. Meanwhile triggers
  # fail at once with a "disconnected" error (the targets fail, the service keeps running).
  reconnect_delay_s: 0.5
  reconnect_delay_max_s: 10.0
  files:
    # Folder, or glob, of image files served in sorted order, one per trigger.
    pattern: /var/lib/gangue/replay/*.png
    # Start again at the first file after the last.
    loop: true
  aravis:
    # Camera to open: Aravis device id (Vendor-Model-Serial, as `gangue camera list` prints it),
    # serial number, IP address or MAC; empty = the first camera found.
    device: ""
    # TriggerSource used when trigger is hardware.
    trigger_line: Line0
    # Stream buffers queued to the camera.
    buffers: 4
    # GigE Vision packet size in bytes; 0 = negotiate the largest the network carries (jumbo frames).
    packet_size: 0
  v4l2:
    # Device path; /dev/v4l/by-id/... names the same camera after re-plugging.
    device: /dev/video0
    # Pixel format requested from the driver (MJPG, YUYV, ...); empty = the driver's default.
    fourcc: MJPG
    # Frame rate requested from the driver; 0 = leave the driver's.
    fps: 0.0

# --- Locator (matching) ----------------------------------------------------------------------------
locator:
  # Backend: imssp (improved MSRCR + XFeat + LighterGlue in ONNX Runtime), superpoint+superglue (the
  # same pipeline with the seed's networks) or classical (ORB/AKAZE/SIFT);
  # delayed (tests and soaks only): the `inner` backend plus a fixed extra time per target.
  backend: imssp
  imssp:
    # Improved MSRCR on both images before feature extraction (the seed's step 1).
    enhance: true
    # Recognition features are also computed turned by these angles (degrees, clockwise): a rock can
    # land any way up and learned descriptors tolerate only about +-25 degrees.
    rotations_deg: [0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0]
    # Turned copies tried with the matcher, the one nearest the turn estimated from descriptors first; the
    # next only while one homography explains fewer than 2 x geometry.min_inliers of the matches so far.
    rotation_candidates: 2
    # Give the matcher only this many sorting keypoints, those most similar to a recognition descriptor
    # (0: all of them). 256 against all 512, 108 bench pairs (6 a level): P 99.5 / R 93.0 against
    # 98.7 / 93.3, every pair localized by both, sorting-time matching 15-25 ms faster.
    sorting_preselect: 256
    # When the turn estimate's similarity fit explains at least preselect_min_evidence descriptor pairs,
    # the sorting keypoints within this many network pixels of a recognition keypoint placed by that fit
    # are pre-selected first, the most similar of the rest fill the budget (0: by similarity alone).
    # 280 bench pairs (GD-RT, GD-CX, GD-ST, 20 a level): R 94.2 -> 95.4 % (GD-RT full 92.5 -> 96.9,
    # GD-CX mixed 80.0 -> 82.7), P 99.6 % both, every pair localized (README, 'Matching: IMSSP').
    preselect_radius_px: 12.0
    preselect_min_evidence: 10
    # Resample the sorting crop to the recognition image's scale before matching.
    rescale: true
    # Longest side of the (rescaled) sorting crop given to the network.
    max_crop_side_px: 960
    # Matches below this matcher confidence take no part in the robust fit (samples or votes); the refit
    # takes in those the fitted homography agrees with (within geometry.weak_match_threshold_px). The
    # matcher outputs down to onnx.match_threshold (0.02 then, 0 now): all voting, its least confident
    # wrong matches carried wrong fits under harsh conditions (GD-CX mixed precision 98.37 -> 97.84 % over
    # 200 pairs at 0.02; with this floor 98.17 %). 0: every match fits.
    fit_min_confidence: 0.05
    # Both images reach the networks at this fraction of the recognition scale: fewer pixels, faster
    # extraction, coarser keypoints (the refinement still works at full sorting resolution). 0.8 against 1.0,
    # 180 bench pairs: sorting-time p50 -20 %, P 99.5 -> 99.1 %, R 96.9 -> 95.2 % (README, 'IMSSP speed').
    network_scale: 1.0
    # Where the sorting camera resolves the rock more coarsely than the recognition image (scale hint < 1), the
    # recognition image is reduced to that resolution and enlarged back before its features are extracted,
    # so that both images carry the same detail (GD-ST 0.3 alpha, 20 pairs: R 84.8 -> 88.7 %).
    recognition_lowpass: true
    # Mirror-pad images to the network's multiple of 32 px instead of letting it shrink them (a scale
    # change of up to 31 px per side).
    pad: false
    # Recognition features are extracted on the target's bounding box grown by this much (px), not on
    # the whole frame (eight turned copies of it cost 3x more); 0 = the whole recognition image.
    recognition_context_px: 0
    # When the networks' matches give no verified target, match the same search region again with this
    # classical detector (the classical section's budget and ratio test, the same geometry checks) and
    # take its result if it passes them: sift (default), akaze, orb, or "" for none. It finds rocks that
    # harsh light, gloss and dust hide from the networks (README, 'Second opinion and appearance
    # check').
    second_opinion: sift
    onnx:
      # Folder with manifest.json, xfeat.onnx, lighterglue.onnx (default: models/ of this release).
      models_dir: ../models
      # ONNX Runtime intra-op threads per session (0: all cores).
      threads: 2
      # Execution providers in order of preference: cpu, cuda, tensorrt (one the build lacks is an error).
      providers: [cpu]
      # Matcher model: lighterglue-belt-d4 (default), LighterGlue stopped after 4 layers and fine-tuned
      # on simulated belt scenes and real photo warps (gangue models finetune; README, 'Held-out
      # check'). Or lighterglue, the published network (all 6 layers), or lighterglue-d4 /
      # lighterglue-d3, the published network stopped after 4 / 3 layers (README, 'IMSSP speed').
      matcher: lighterglue-belt-d4
      # A deeper matcher run on the same turned copy when one homography explains fewer than
      # 2 x geometry.min_inliers of the first matcher's matches: the published network where the
      # fine-tuned one is weakly supported (empty: none; fastest, a few more rocks missed).
      fallback_matcher: lighterglue
      # Keypoint budget of the recognition image (extracted before the rock reaches the camera; the
      # matcher's attention, on the time-critical path, grows with it). 384 against 512 (README, 'IMSSP
      # speed'): p50 -5 %, the same precision and localization on GD-CX mixed at 200 pairs.
      top_k_recognition: 384
      # Keypoint budget of the sorting crop (on the time-critical path).
      top_k_sorting: 512
      # Matches with a lower confidence are dropped (upstream 0.1). The fine-tuned matcher is less sure of
      # right matches than the published one: 0.05 -> 0.02, with imssp.fit_min_confidence keeping the ones
      # below 0.05 out of the fit, raised recall on all 18 levels over the full datasets (R 97.2 -> 97.6 %;
      # P 99.5 % both, GD-CX mixed 98.37 -> 98.17 %); GD-PH (80 pairs) R 86.3 -> 86.7 %. Since session 21
      # 0: every mutual match, those below 0.05 joining the fit within geometry.weak_match_threshold_px
      # (360 bench pairs: R 98.1 -> 98.4 %, GD-ST 0.3 alpha 90.7 -> 93.9 %, GD-CX mixed P 98.25 -> 98.37 %).
      match_threshold: 0.0
      # ONNX Runtime worker threads busy-wait for work while a run is in progress (a run is about a
      # thousand small operators: waking a sleeping thread for each costs more).
      allow_spinning: true
      # ... and after it returns (off: they stop then; on, on 2 cores the two sessions' threads and
      # the numpy/OpenCV work between runs take the CPU from each other).
      spin_between_runs: false
      # numpy's BLAS threads, process-wide, set when the models load (0: leave them).
      blas_threads: 1
    msrcr:
      # Gaussian surround sigmas of the retinex scales (px) and the weight of each scale.
      sigmas: [15.0, 80.0, 250.0]
      weights: [0.3333333333333333, 0.3333333333333333, 0.3333333333333333]
      # G and b in G (R C + b); they cancel under the Eq. 1 normalisation.
      gain: 5.0
      offset: 25.0
      # Colour restoration: alpha in log(alpha I) - log(sum_c I), and its gain beta.
      alpha: 125.0
      beta_c: 46.0
      # Eq. 2 power-law exponent.
      gamma: 4.0
      # Eq. 1 grey limits Lclip and Hclip (the seed uses 0 and 255).
      lclip: 0.0
      hclip: 255.0
      # Tail percent clipped before Eq. 1 (0 = the paper's raw min/max).
      improved_clip_percent: 0.0
      # Lower bound of Eq. 4's per-pixel exponent beta (0 = as written; 1/e keeps dark tones dark).
      beta_floor: 0.36787944117144233
      # Plain MSRCR (comparison only): tail percent clipped per channel.
      clip_percent: 1.0
      # Large blurs on a reduced copy (fast) or at full size.
      blur: reduced
      # Largest blur sigma applied at the reduced size.
      max_blur_sigma: 5.0
    refine:
      # Sub-pixel refinement of the inliers at the sorting camera's full resolution (normalised
      # cross-correlation), then a least-squares refit: the network's keypoints are whole pixels of
      # the crop resampled to the recognition scale (~2 sorting pixels each).
      enabled: true
      # Side of the patch searched for, in sorting pixels (odd).
      patch_px: 15
      # Search radius around the fitted position, in sorting pixels.
      search_px: 4
      # Weaker correlation peaks keep the match unrefined.
      min_ncc: 0.6
    guided:
      # After the fit is verified, the recognition keypoints in no inlier are looked for where the
      # homography puts them; a sorting keypoint there, in no inlier, whose descriptor is the mutual
      # best joins the result (never evidence for the fit: it runs after the verification).
      enabled: true
      # How near the homography's prediction a sorting keypoint must lie, in sorting pixels. Tighter
      # than the fit's 3 px: these matches exist only because the fit predicts them (3 px cost the held-out
      # photographs precision).
      radius_px: 2.5
      # Lowest cosine similarity of the two descriptors (L2-normalised, 1 = the same).
      min_similarity: 0.5
  classical:
    # Keypoint detector/descriptor: orb, akaze or sift.
    detector: orb
    # Keypoint budget per image.
    max_features: 3000
    # Shrink the sorting crop to the recognition image's scale when it is finer (never enlarged): the
    # detectors are multi-scale, and a quarter of the pixels is about three times faster.
    rescale: true
    # Lowe ratio test threshold.
    ratio: 0.85
    # ORB: FAST corner threshold (lower finds more corners).
    fast_threshold: 10
    # AKAZE: detector response threshold.
    akaze_threshold: 0.0008
  superpoint_superglue:
    # The superpoint+superglue backend (the seed's networks, weights trained in this project by
    # gangue train) runs the imssp pipeline above (MSRCR, turns, crop, refinement) with these models.
    onnx:
      # Folder with manifest.json, superpoint.onnx, superglue.onnx (gangue models convert writes one
      # for licensed reference weights).
      models_dir: ../models/superpoint-superglue
      threads: 2
      providers: [cpu]
      matcher: superglue
      fallback_matcher: ""
      top_k_recognition: 512
      top_k_sorting: 512
      # SuperGlue matches with a lower probability are dropped. The paper's 0.2 suits its full-size
      # weights; the small ones trained here are less confident (0.05 measured best on held-out photos).
      match_threshold: 0.05
      allow_spinning: true
      spin_between_runs: false
      blas_threads: 1
  delayed:
    # Backend that does the matching behind the delay: classical or imssp.
    inner: classical
    # Extra time spent on each delayed target before matching (a huge value hangs the pipeline: the
    # systemd watchdog test uses that).
    delay_s: 0.0
    # Delay every Nth target only (1: every target).
    every: 1
  geometry:
    # Robust homography estimator: prosac (matches sorted best-first), ransac, magsac.
    method: prosac
    # Inlier threshold in sorting pixels.
    reproj_threshold_px: 3.0
    # Stopping confidence of the robust fit. PROSAC draws from the most confident matches first; where
    # confident 3-5 px near-misses support a wrong model, 0.999 stopped before it drew the right one (GD-PH
    # plain pair 5: 6 px off at the outline); 0.9999999 costs no measurable time (geometry p50 0.8 ms).
    confidence: 0.9999999
    # Most samples the robust fit draws.
    max_iters: 5000
    # Inlier threshold for the matches outside the robust fit's sample (imssp: below fit_min_confidence),
    # which join a fit only this close to it; 0: reproj_threshold_px. 3 since session 23 (2.5 before, when
    # the recognition mask reached onto the belt and their near-misses cost GD-CX mixed precision): with
    # the outline alone GD-ST 0.3 alpha recall +2 points, GD-CX mixed precision 99.7 -> 99.6 %.
    weak_match_threshold_px: 3.0
    # Least-squares refit on the robust estimator's inliers, then re-select the inliers.
    refine: true
    # Fewer inliers: the target counts as not found (reason few_inliers).
    min_inliers: 12
    # Lower inlier ratio: not found.
    min_inlier_ratio: 0.2
    # Allowed linear scale recognition -> sorting pixels.
    scale_range: [0.25, 6.0]
    # Largest ratio of the homogeneous scale w across the target outline (1 = affine). Cameras looking
    # down on a flat belt give nearly 1; a camera tilted towards the belt needs more.
    max_perspective_ratio: 1.1
    # Largest ratio of the singular values of the linear part (shear/stretch).
    max_anisotropy: 1.6
    # Target outline grown by this many pixels before recognition keypoints are taken. 0: the
    # outline as drawn (the belt and the neighbours around it do not move with the rock).
    mask_dilate_px: 0
    # A homography refused for its shape (perspective, anisotropic) is replaced by a robust similarity
    # (rotation, scale, shift) when that passes every check: a few clustered inliers can tilt a full
    # homography. The result's "model" says which one located the target.
    similarity_fallback: true
    # Lowest band-passed texture correlation between the target in the recognition image and the found
    # place in the sorting image (reason "appearance"; 0: not checked). Found targets agree 0.58-1.00,
    # other rocks that a few matches agreed on 0.01-0.21 (README, 'Second opinion and appearance check').
    min_appearance: 0.5

# --- PLC link --------------------------------------------------------------------------------------
plc:
  # Backend: modbus (Modbus TCP mailbox, config/modbus_map.yaml) or can (frames of config/gangue.dbc).
  backend: modbus
  # Targets queued for the PLC; beyond this the oldest is dropped (alarm + counter, never silent).
  outbox_limit: 256
  # A queued target older than this (since its sorting image) has passed the robot: it is dropped
  # with the targets_dropped fault bit and a counter, never silently. Set it to the belt travel time
  # from the sorting camera to the end of the robot's reach.
  max_target_age_s: 5.0
  # Journal targets the PLC has not acknowledged under state_dir (JSON lines, fsync'ed) and replay
  # them after a restart, without duplicates.
  journal: true
  modbus:
    host: 192.0.2.10
    port: 502
    device_id: 1
    timeout_s: 0.5
    word_order: ABCD
    register_map: modbus_map.yaml
    # Retries of one request before the link counts as down.
    retries: 2
    # Reconnect with exponential backoff from this delay up to the cap.
    reconnect_delay_s: 0.2
    reconnect_delay_max_s: 5.0
    # Heartbeat register increment period.
    heartbeat_period_s: 0.5
    # How often mailbox acknowledgements are read.
    ack_poll_s: 0.01
  can:
    interface: socketcan
    channel: can0
    bitrate: 0
    dbc: gangue.dbc
    reopen_delay_s: 0.2
    reopen_delay_max_s: 5.0
    # Targets sent and not yet acknowledged at a time (the CAN analogue of the mailbox slots).
    window: 4
    # A target not acknowledged after this long is sent again with the same seq.
    ack_timeout_s: 0.25
    # Period of the APPLIANCE_HEARTBEAT frame (status and fault bits).
    heartbeat_period_s: 0.1
    # No PLC_HEARTBEAT frame for this long: the link counts as down and nothing new is sent.
    plc_timeout_s: 1.0

# --- Service: systemd watchdog, health and metrics, graceful stop --------------------------------------
service:
  http:
    # Serve GET /metrics (Prometheus text format) and GET /health (JSON document) over HTTP.
    enabled: true
    # Address to bind: loopback by default; the plant network only on purpose (no authentication).
    host: 127.0.0.1
    # Port (0: any free port; the one chosen is logged and shown in the systemd STATUS line).
    port: 9310
  # A pipeline thread (encoder, control, locate, prepare, status) that has not come round its loop
  # for this long counts as hung: WATCHDOG=1 pings stop and systemd (WatchdogSec) restarts the service.
  watchdog_stall_s: 10.0
  # At start, wait up to this long for the PLC link before READY=1; READY=1 then comes anyway, with a
  # STATUS line saying what is degraded.
  ready_timeout_s: 10.0
  # On SIGTERM: stop claiming, finish the targets in flight and flush the PLC outbox for up to this long;
  # what is left stays journalled (and claimed in the spool) and the next start resumes it. Keep it
  # below the unit's TimeoutStopSec.
  drain_timeout_s: 10.0

# --- Persistent state ------------------------------------------------------------------------------
# The PLC delivery journal lives here (plc-<backend>-journal.jsonl); the directory must be writable
# and survive reboots. A journal that cannot be written raises the journal fault bit but does not
# stop sorting.
state_dir: /var/lib/gangue/state

# --- Class codes written to the PLC ----------------------------------------------------------------
classes:
  gangue: 1
  coal: 2

# Log level: DEBUG, INFO, WARNING, ERROR.
log_level: INFO
