# Gangue sorter vision appliance - example configuration (/etc/gangue/appliance.yaml).
#
# Every key the appliance knows is listed here with its default and, in one line, why that value; unknown
# keys are refused at start, and every error names this file, the key path and what is wrong. Relative
# paths are resolved against the directory of this file. Units are in the key names (_s seconds, _mm
# millimetres). docs/matching.md explains the locator's settings at length.

# --- Recognition source: the spool the upstream recognition system writes into ----------------
spool:
  # Where the recognition system drops <id>.png then <id>.json; claimed/, done/ and failed/ are made inside.
  directory: /var/lib/gangue/spool
  # 20 ms between scans: a new pair waits at most a fraction of the belt's travel to the sorting camera.
  poll_interval_s: 0.02
  # The image is written before its JSON; 2 s covers a slow network file system, then "missing image".
  image_wait_s: 2.0
  # A writer renames each file into place in milliseconds: a lone image or stray file a minute unchanged goes to failed/.
  orphan_after_s: 60.0
  # 8 per 20 ms poll is 400 pairs/s, far above any line rate; a backlog is taken a few images at a time.
  max_claims_per_poll: 8
  # 1 MB is far above any real recognition JSON: larger files are refused (failed/) rather than parsed.
  max_json_bytes: 1000000
  # The format needs 4 levels (target.polygon[i][j]); 16 leaves room for nested extra fields.
  max_json_depth: 16
  # A traced rock outline has a few hundred points; 4096 keeps the polygon checks in milliseconds.
  max_polygon_points: 4096
  # An uncompressed 8-bit BGR image of max_image_pixels is 60 MB: any honest image within the pixel cap fits.
  max_image_bytes: 67108864
  # 20 MP is a 5472 x 3648 camera's frame; decoded as BGR it is 60 MB. Checked from the header, before decoding.
  max_image_pixels: 20000000
  # A week of done/ pairs covers any audit of a shift (0: no age limit).
  done_max_age_days: 7.0
  # The cap that binds at line rate (a pair is a few hundred KB): the oldest outcomes are deleted first (0: no limit).
  done_max_mb: 2048.0
  # Refusals are what an integrator investigates: kept four times as long as done/ (0: no age limit).
  failed_max_age_days: 30.0
  # failed/ in half the space of done/, oldest first (0: no limit).
  failed_max_mb: 1024.0
  # Once a minute (and at start): a minute of line rate overshoots the size cap by little.
  prune_interval_s: 60.0
  # 256 MB is hours of journal and .reason files: below it the disk fault bit is set and no new pair is claimed.
  min_free_mb: 256.0
  storage:
    # os: the file system; faulty is fault injection for tests and drills (writes fail as on a full disk).
    backend: os
    # faulty only: writes fail once this many bytes went through (0: not by count).
    fail_after_bytes: 0
    # faulty only: writes fail while this file exists (null: not by file).
    fail_while: null
    # faulty only: the error a failing write raises (ENOSPC, EIO, EDQUOT or EROFS).
    errno: ENOSPC

# --- Calibration -----------------------------------------------------------------------------------
calibration:
  # The sorting calibration (belt homography, intrinsics, encoder scale, offset): without it the appliance refuses to start.
  file: /etc/gangue/calibration/sorting.yaml

# --- Tracker ---------------------------------------------------------------------------------------
tracking:
  # 0: the sorting frame's origin, which the calibration places in the camera's view; move it where a rock is fully seen.
  trigger_line_mm: 0.0
  # The PLC's encoder counter is 32 bits wide; counts wrap modulo 2**bits.
  encoder_bits: 32
  # 0.5 s of encoder samples averages out count jitter and still follows a belt speeding up or slowing down.
  speed_window_s: 0.5
  # Below 2 mm/s the belt is stopped: encoder jitter of a standing belt stays under it.
  stopped_below_mm_s: 2.0
  # 0.5 s without an encoder sample (100 polls at 200 Hz) means a dead encoder link, not a stopped belt.
  encoder_stale_s: 0.5
  # 220 mm: the size of a typical rock, used when the recognition JSON gives no size_mm.
  default_target_size_mm: 220.0
  # 120 s is longer than any belt travel from recognition to trigger line: an older target has been missed ("expired").
  max_target_age_s: 120.0
  # 90 mm around the predicted target covers belt slip and tracking drift between the two cameras; a match farther off is a neighbour.
  search_margin_mm: 90.0
  # 0.1 s: interpolating between samples this close stays within 1 mm even while the belt brakes to a stop in half a second.
  max_count_gap_s: 0.1

# --- Encoder source --------------------------------------------------------------------------------
encoder:
  # modbus: the PLC's counter register, polled; can: an encoder node sending ENCODER_COUNT frames (config/gangue.dbc);
  # plc_server: the count the PLC writes into the appliance's Modbus server (plc.modbus.role server; modbus there means it).
  backend: modbus
  # 200 Hz polling stamps each count to within a few milliseconds at belt speed.
  poll_hz: 200.0
  # Samples whose round trip / 2 exceeds 2.5 ms are dropped: their timestamp is too uncertain.
  max_sample_uncertainty_s: 0.0025
  # A frame's count is only as exact as its samples' timestamps: 2.5 mm of travel leaves half the 5 mm grasp budget.
  max_sample_uncertainty_mm: 2.5
  # plc_server: a write as quick as the others arrives within 2 ms of the PLC's reading (later ones are measured).
  plc_write_latency_s: 0.002
  # In the service's process: side by side, a process of its own acked no more targets a second (docs/operations.md).
  own_process: false
  modbus:
    # The PLC's address (a documentation address here: set the plant's).
    host: 192.0.2.10
    # The Modbus TCP standard port.
    port: 502
    # Unit id 1: the PLC answers as the first device on its Modbus server.
    device_id: 1
    # 0.5 s: a healthy PLC answers in milliseconds; longer means the link is down.
    timeout_s: 0.5
    # ABCD (high word first) matches the PLC program of config/modbus_map.yaml; CDAB for PLCs that swap.
    word_order: ABCD
    # The register map shared with the PLC program (config/modbus_map.yaml of this release).
    register_map: modbus_map.yaml
  can:
    # socketcan is Linux's CAN stack, used in production (virtual: in-process only, in tests).
    interface: socketcan
    # can0: the sorter's first (only) CAN interface.
    channel: can0
    # 0 leaves the bit rate as the interface is configured (`ip link set can0 type can bitrate 500000 restart-ms 100`).
    bitrate: 0
    # The frames' description shared with the PLC and encoder node (config/gangue.dbc of this release).
    dbc: gangue.dbc
    # After bus-off or a failed open, re-open after 0.2 s: a bus that recovers at once loses few frames.
    reopen_delay_s: 0.2
    # The re-open delay doubles up to 5 s, so a dead bus does not flood the log.
    reopen_delay_max_s: 5.0
    # 0.2 s without ENCODER_COUNT frames (the node sends many a second): the encoder link is dead ("stale").
    timeout_s: 0.2

# --- Sorting camera --------------------------------------------------------------------------------
camera:
  # files (images from disk) until a camera is configured; aravis for GenICam GigE/USB3 cameras, v4l2 for USB/UVC.
  backend: files
  # 1 s: a triggered frame arrives within one exposure and transfer; longer means the camera is gone.
  grab_timeout_s: 1.0
  # software: the appliance triggers at the trigger line; hardware: the encoder drives the camera's input (aravis).
  trigger: software
  # null leaves the camera's exposure, set once at commissioning (`gangue camera grab`).
  exposure_us: null
  # null leaves the camera's gain, set once at commissioning.
  gain: null
  # Empty keeps the camera's pixel format; frames reach the locator as 8-bit BGR whatever it is.
  pixel_format: ""
  # 0 (with height 0) keeps the camera's full region: the search box is cut from it in software.
  width: 0
  # 0 (with width 0) keeps the camera's full region.
  height: 0
  # 0: no offset, as the full region needs.
  offset_x: 0
  # 0: no offset, as the full region needs.
  offset_y: 0
  # A camera that stops answering is reopened on the next trigger after 0.5 s (targets fail meanwhile).
  reconnect_delay_s: 0.5
  # The reopen wait doubles up to 10 s, so an unplugged camera does not flood the log.
  reconnect_delay_max_s: 10.0
  files:
    # The folder, or glob, of images served in sorted order, one per trigger.
    pattern: /var/lib/gangue/replay/*.png
    # Start again at the first file after the last, so a replay runs as long as the service.
    loop: true
  aravis:
    # Empty opens the first camera found: a sorter has one (else the id `gangue camera list` prints).
    device: ""
    # Line0: the first opto-isolated input, where the encoder's trigger is wired when trigger is hardware.
    trigger_line: Line0
    # 4 stream buffers: one being filled, one being read, two spare.
    buffers: 4
    # 0 negotiates the largest GigE packet the network carries (jumbo frames where the switch allows).
    packet_size: 0
  v4l2:
    # /dev/video0: the first video device (/dev/v4l/by-id/... names the same camera after re-plugging).
    device: /dev/video0
    # MJPG lets USB 2 cameras deliver full resolution at full rate.
    fourcc: MJPG
    # 0 leaves the driver's frame rate: the appliance triggers single frames.
    fps: 0.0

# --- Locator (matching) ----------------------------------------------------------------------------
locator:
  # imssp (improved MSRCR + XFeat + LighterGlue, ONNX Runtime) locates the most targets (docs/matching.md: the others).
  backend: imssp
  # 1 OpenCV thread: prepare and locate run on a core each; a second thread per call spins against the other stage.
  opencv_threads: 1
  imssp:
    # The improved MSRCR evens out harsh light and dust before the networks see the images (the seed's step 1).
    enhance: true
    # Eight turns 45 degrees apart: a rock lands any way up and learned descriptors tolerate only about +-25 degrees.
    rotations_deg: [0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0]
    # 2: the turn nearest the descriptors' estimate, and the next only while its homography is weakly supported.
    rotation_candidates: 2
    # The 256 sorting keypoints most like a recognition descriptor go to the matcher: faster, every pair still localized.
    sorting_preselect: 256
    # Sorting keypoints within 12 network px of where the turn estimate places a recognition keypoint go first: more recall.
    preselect_radius_px: 12.0
    # 10 descriptor pairs make the turn estimate's fit trustworthy enough to place the pre-selection.
    preselect_min_evidence: 10
    # The sorting crop is resampled to the recognition image's scale: the networks then see one scale.
    rescale: true
    # 960 px bounds the crop the networks get, so a large search box cannot stall the pipeline.
    max_crop_side_px: 960
    # Matches below 0.05 confidence stay out of the robust fit (their wrong ones carry wrong fits); the refit may take them in.
    fit_min_confidence: 0.05
    # 1.0: the networks see full recognition scale; smaller is faster but loses recall.
    network_scale: 1.0
    # A coarser sorting view is met by a recognition image reduced to the same detail: recall rises on scale changes.
    recognition_lowpass: true
    # false: shrinking to the network's multiple of 32 px (at most 31 px a side) keeps its input smaller than padding.
    pad: false
    # 64 px of belt around each copy's outline: half an unturned image's pixels, a third of a turned one's; GD-PH holds.
    recognition_context_px: 64
    # 16 px around each turned outline for the probes: they only tell the turn, at a quarter the pixels.
    turn_probe_context_px: 16
    # Half-resolution probes of every turned copy tell the rock's turn; only the copies they choose are extracted in full.
    turn_probe_scale: 0.5
    # The unturned copy ahead: most rocks land about as recognised, and its fit then tells the turn without probes.
    expected_turn_ahead: true
    # false: probes only for the rocks the unturned copy cannot place (their sorting time pays, not every target's CPU).
    turn_probes_ahead: false
    # 128 keypoints a probe: a turn estimate needs a few dozen agreeing pairs.
    turn_probe_top_k: 128
    # true: when the probes' choice is weakly supported, every copy is judged in full (those targets only).
    turn_probe_fallback: true
    # 1 x min_inliers: chosen copies that support a verifiable fit need no fallback (it found no better copy on the bench).
    turn_fallback_support: 1.0
    # sift looks again where the networks find nothing (rocks hidden by harsh light, gloss and dust); "" for none.
    second_opinion: sift
    # false: SIFT detects the recognition image only for the few targets the networks miss, not for every one.
    second_opinion_ahead: false
    onnx:
      # The models shipped with this release (manifest.json, xfeat.onnx, the matchers).
      models_dir: ../models
      # 1 intra-op thread per session: prepare and locate run on a core each; a second thread per run costs a third more CPU.
      threads: 1
      # cpu: the sorter has no accelerator; cuda or tensorrt where the build and machine have one.
      providers: [cpu]
      # lighterglue-belt-d4: LighterGlue stopped after 4 layers and fine-tuned on belt scenes, fastest at equal accuracy.
      matcher: lighterglue-belt-d4
      # The published 6-layer LighterGlue re-matches where the fine-tuned one is weakly supported; empty: none.
      fallback_matcher: lighterglue
      # 384 recognition keypoints: the matcher's time grows with them, and 512 localize no more rocks.
      top_k_recognition: 384
      # 512 sorting keypoints: the pool from which imssp.sorting_preselect picks the matcher's 256.
      top_k_sorting: 512
      # 0: every mutual match is output; imssp.fit_min_confidence decides which take part in the fit.
      match_threshold: 0.0
      # Threads busy-wait during a run: waking a sleeping one for each of about a thousand small operators costs more.
      allow_spinning: true
      # No spinning between runs: on 2 cores the sessions' threads would take the CPU from the numpy/OpenCV work.
      spin_between_runs: false
      # 1 BLAS thread, process-wide: numpy's small products gain nothing from more and would compete with ONNX Runtime.
      blas_threads: 1
    msrcr:
      # Three retinex scales, small to large surround (px): local contrast, mid detail and overall light (the seed's).
      sigmas: [15.0, 80.0, 250.0]
      # Equal weights for the three scales (the seed's).
      weights: [0.3333333333333333, 0.3333333333333333, 0.3333333333333333]
      # G in G (R C + b): it cancels under the Eq. 1 normalisation, kept at the seed's value.
      gain: 5.0
      # b in G (R C + b): it cancels under the Eq. 1 normalisation, kept at the seed's value.
      offset: 25.0
      # alpha in log(alpha I) - log(sum_c I): the seed's colour-restoration strength.
      alpha: 125.0
      # The colour restoration's gain beta (the seed's).
      beta_c: 46.0
      # Eq. 2 power-law exponent 4 (the seed's), which keeps the enhanced image's contrast.
      gamma: 4.0
      # Eq. 1 lower grey limit Lclip 0, as the seed uses.
      lclip: 0.0
      # Eq. 1 upper grey limit Hclip 255, as the seed uses.
      hclip: 255.0
      # 0: the paper's raw min/max before Eq. 1, no tails clipped.
      improved_clip_percent: 0.0
      # 1/e floors Eq. 4's per-pixel exponent beta, so dark tones stay dark (0 = as written).
      beta_floor: 0.36787944117144233
      # 1 % per channel: plain MSRCR's usual clip (comparison only).
      clip_percent: 1.0
      # reduced: the large blurs on a reduced copy are several times faster and within a grey level of full size.
      blur: reduced
      # 5 px: the largest sigma blurred at the reduced size keeps the error under one grey level.
      max_blur_sigma: 5.0
    refine:
      # The network's keypoints are whole pixels of the resampled crop (~2 sorting pixels): refinement sharpens the fit.
      enabled: true
      # 15 px patches hold enough texture for a clear correlation peak.
      patch_px: 15
      # 4 px search radius covers the network's keypoint quantisation.
      search_px: 4
      # Correlation peaks below 0.6 are not trusted: the match stays unrefined.
      min_ncc: 0.6
      # The 48 best inliers fix the refit as well as all of them; refinement costs per match.
      max_matches: 48
    guided:
      # After verification, keypoint pairs the homography and the descriptors agree on join the result: more final matches.
      enabled: true
      # 2.5 px, tighter than the fit's 3 px: these matches exist only because the fit predicts them.
      radius_px: 2.5
      # 0.5 cosine similarity: the descriptors must still agree, not just the position.
      min_similarity: 0.5
  classical:
    # orb is the fastest classical detector.
    detector: orb
    # 3000 keypoints per image: enough for textured rocks at classical speed.
    max_features: 3000
    # The sorting crop shrinks to the recognition scale where finer: a quarter of the pixels is about three times faster.
    rescale: true
    # 0.85: a loose Lowe ratio keeps matches on repetitive rock texture for the robust fit to sort out.
    ratio: 0.85
    # 10, below OpenCV's 20: ORB's FAST detector finds corners on low-contrast rock.
    fast_threshold: 10
    # 0.0008, a little below OpenCV's 0.001: more AKAZE keypoints on low-contrast rock.
    akaze_threshold: 0.0008
  superpoint_superglue:
    # The seed's networks (weights trained here by gangue train) run the imssp pipeline above with these models.
    onnx:
      # The folder gangue models convert writes (manifest.json, superpoint.onnx, superglue.onnx).
      models_dir: ../models/superpoint-superglue
      # 1 thread per session, as for imssp.
      threads: 1
      # cpu, as for imssp.
      providers: [cpu]
      # superglue: the seed's matcher.
      matcher: superglue
      # Empty: SuperGlue has no deeper variant to fall back to.
      fallback_matcher: ""
      # 512 recognition keypoints: SuperPoint's budget as exported.
      top_k_recognition: 512
      # 512 sorting keypoints: SuperPoint's budget as exported.
      top_k_sorting: 512
      # 0.05: the small weights trained here are less confident than the paper's (0.2); best on held-out photos.
      match_threshold: 0.05
      # Busy-wait during a run, as for imssp.
      allow_spinning: true
      # No spinning between runs, as for imssp.
      spin_between_runs: false
      # 1 BLAS thread, as for imssp.
      blas_threads: 1
  delayed:
    # classical: the delayed backend (tests and soaks only) needs no models.
    inner: classical
    # 0: no extra time; tests set a delay (a huge one hangs the pipeline for the systemd watchdog test).
    delay_s: 0.0
    # 1: every target is delayed.
    every: 1
  geometry:
    # prosac draws from the most confident matches first: it finds the right model in fewer samples than ransac.
    method: prosac
    # 3 px: the metric's definition of a correct match, and the keypoints' accuracy after refinement.
    reproj_threshold_px: 3.0
    # 0.9999999: confident near-misses cannot stop PROSAC before it draws the right model; it costs no measurable time.
    confidence: 0.9999999
    # 5000 samples cap the fit's time on a hopeless match set.
    max_iters: 5000
    # 3 px for the matches outside the fit's sample (imssp: below fit_min_confidence), as for the rest (0: the same).
    weak_match_threshold_px: 3.0
    # The least-squares refit on the inliers, then re-selecting them, makes the homography more accurate than the sample's.
    refine: true
    # 12 inliers: fewer agree by chance too often on other rocks (reason few_inliers).
    min_inliers: 12
    # 0.2: below it the inliers are a chance agreement among mostly wrong matches.
    min_inlier_ratio: 0.2
    # 0.25-6: every scale between the two cameras the sorter's geometry allows.
    scale_range: [0.25, 6.0]
    # 1.1: cameras looking down on a flat belt give nearly affine homographies (a tilted camera needs more).
    max_perspective_ratio: 1.1
    # 1.6: a rock seen by two cameras is not sheared or stretched more than this.
    max_anisotropy: 1.6
    # 0: the outline as drawn: the belt and the neighbours around it do not move with the rock.
    mask_dilate_px: 0
    # A few clustered inliers can tilt a homography: one refused for its shape gives way to a similarity that passes.
    similarity_fallback: true
    # 0.5 texture correlation: found targets agree 0.58-1.00, other rocks that a few matches agree on 0.01-0.21.
    min_appearance: 0.5
    # A quarter: GD-OC's rocks under others (30-60 % hidden) show 0.3 and more, another rock's place under 0.1; rocks
    # showing a quarter or more of themselves gave grasps within 3 mm and 1.2 deg (reason occluded below it).
    min_visible_fraction: 0.25
  global_search:
    # A rock slipped out of its search box is looked for in the whole image (gangue match, bench); not by the service.
    enabled: true
    # 4 places: the coarse search's best guesses; a wrong place costs one copy's matching, the right one a locate.
    max_places: 4

# --- PLC link --------------------------------------------------------------------------------------
plc:
  # modbus (Modbus TCP mailbox, config/modbus_map.yaml), as the PLC program ships; can (config/gangue.dbc) otherwise.
  backend: modbus
  # 256 queued targets cover minutes of a link outage; beyond, the oldest is dropped (alarm + counter, never silent).
  outbox_limit: 256
  # 5 s: set it to the belt travel from the sorting camera to the end of the robot's reach; older targets are dropped.
  max_target_age_s: 5.0
  # Journal unacknowledged targets under state_dir, so a restart replays them without duplicates; a target is
  # written to the PLC only once its journal record is on disk.
  journal: true
  # A failed journal write is retried (reopened by a compaction) soon: a full disk is often freed in seconds.
  journal_retry_s: 0.1
  # ... then every 5 s at most, so a disk that stays full costs no more than one attempt per 5 s.
  journal_retry_max_s: 5.0
  journal_storage:
    # os: the file system; faulty is fault injection for tests and drills (writes fail as on a full disk).
    backend: os
    # faulty only: writes fail once this many bytes went through (0: not by count).
    fail_after_bytes: 0
    # faulty only: writes fail while this file exists (null: not by file).
    fail_while: null
    # faulty only: the error a failing write raises (ENOSPC, EIO, EDQUOT or EROFS).
    errno: ENOSPC
  modbus:
    # The PLC's address (a documentation address here: set the plant's).
    host: 192.0.2.10
    # The Modbus TCP standard port.
    port: 502
    # Unit id 1, as for the encoder.
    device_id: 1
    # 0.5 s: a healthy PLC answers in milliseconds.
    timeout_s: 0.5
    # ABCD, as the PLC program of config/modbus_map.yaml expects.
    word_order: ABCD
    # The register map shared with the PLC program.
    register_map: modbus_map.yaml
    # client: the PLC hosts the registers (its Modbus server); server: the appliance hosts them on host:port
    # (0.0.0.0: every interface) and the PLC polls them, for a PLC without a Modbus server (Rockwell Logix).
    role: client
    # Server only: a PLC that has written nothing for 1 s is away; no target is written meanwhile.
    plc_timeout_s: 1.0
    # Server only: encoder_count unwritten for 0.25 s, read alone, is a device failure (a dead link, not a stopped belt).
    encoder_timeout_s: 0.25
    # 2 retries ride out a lost packet before the link counts as down.
    retries: 2
    # Reconnect after 0.2 s: a PLC that restarts its server is back quickly.
    reconnect_delay_s: 0.2
    # The reconnect delay doubles up to 5 s, so a dead PLC does not flood the log.
    reconnect_delay_max_s: 5.0
    # 0.5 s heartbeat: the PLC program notices a dead appliance within a second.
    heartbeat_period_s: 0.5
    # Acknowledgements read every 10 ms: a mailbox slot is free again well before the next target.
    ack_poll_s: 0.01
  can:
    # socketcan, as for the encoder.
    interface: socketcan
    # can0, as for the encoder.
    channel: can0
    # 0 leaves the interface's bit rate, as for the encoder.
    bitrate: 0
    # The frames shared with the PLC (config/gangue.dbc of this release).
    dbc: gangue.dbc
    # Re-open after 0.2 s, as for the encoder.
    reopen_delay_s: 0.2
    # Up to 5 s, as for the encoder.
    reopen_delay_max_s: 5.0
    # 4 targets in flight at a time: the CAN analogue of the Modbus mailbox slots.
    window: 4
    # 0.25 s without acknowledgement: the target is sent again with the same seq (the PLC drops duplicates).
    ack_timeout_s: 0.25
    # 0.1 s APPLIANCE_HEARTBEAT: the PLC sees status and fault bits ten times a second.
    heartbeat_period_s: 0.1
    # 1 s without PLC_HEARTBEAT (ten missed frames): the link is down and nothing new is sent.
    plc_timeout_s: 1.0

# --- Service: systemd watchdog, health and metrics, graceful stop --------------------------------------
service:
  http:
    # GET /metrics (Prometheus), GET /health (JSON) and the live view (GET /) are how the plant watches the appliance.
    enabled: true
    # Loopback: the plant network reaches the endpoint only on purpose; any other address needs auth below.
    host: 127.0.0.1
    # 9310: a fixed port the monitoring can be pointed at (0: any free port, logged and in the systemd STATUS).
    port: 9310
    auth:
      # No token on loopback: only this machine's users reach it. For the plant network, a file (mode 0600) holding one.
      token_file: null
      # Basic authentication (a browser asks for it) only over TLS: the password travels as it is.
      basic_user: ""
      basic_password_file: null
    tls:
      # HTTP on loopback; for the plant network a certificate the browsers there trust.
      cert_file: null
      key_file: null
  live_view:
    # The page at / is how maintenance staff see what the camera saw.
    enabled: true
    # 20 targets: two seconds at 10 targets/s, enough to look at the last few refusals.
    targets: 20
    # 64 MB holds 20 demo frames (2 MB); a larger camera keeps fewer targets' crops rather than more memory.
    max_mb: 64.0
    # Nothing to disk by default: "failed" keeps the pictures of refused targets for later diagnosis.
    save_images: none
    # Beside the state: <state_dir>/images.
    save_dir: null
    # 500 MB: about 5000 targets' pictures, days of refusals, far below the spool's room.
    save_max_mb: 500.0
    # A week: long enough to look at last shift's refusals.
    save_max_age_days: 7.0
  # 10 s without a pipeline thread coming round its loop is a hang: watchdog pings stop, systemd restarts the service.
  watchdog_stall_s: 10.0
  # Wait up to 10 s for the PLC link before READY=1; then READY anyway, with a STATUS saying what is degraded.
  ready_timeout_s: 10.0
  # On SIGTERM, 10 s to finish the targets in flight and flush the outbox (below the unit's TimeoutStopSec).
  drain_timeout_s: 10.0
  # 4 captures (each a frame) is about 0.4 s of locating: enough for a burst, short enough that no target ages towards the robot.
  max_queued_captures: 4
  # 1 worker: on two cores a second starves the encoder and grab threads of the interpreter lock (stale_encoder).
  locate_workers: 1
  # The preparation thread's core helps the locate worker whenever captures wait: a capture is needed now.
  prepare_thread_locates: true
  # 1 ms: a thread busy in Python holds the encoder and grab threads off at most that long (the interpreter's default is 5).
  gil_switch_interval_ms: 1.0

# --- Telemetry: target events and status to the plant's MQTT broker (docs/integrator.md) ---------------
telemetry:
  mqtt:
    # Empty: no MQTT. The plant's broker, e.g. mqtts://broker.plant.example:8883 (TLS) or mqtt://HOST:1883.
    url: ""
    # Empty: the host name, so two sorters never share topics; a line name (sorter-3) reads better on a dashboard.
    appliance: ""
    # gangue/<appliance>/target, .../status, .../online: one namespace for every sorter of the plant.
    topic_prefix: gangue
    # Empty: gangue-<appliance>; fixed, so the broker finds this appliance's persistent session again.
    client_id: ""
    # MQTT 5 carries the session expiry; 3.1.1 for an older broker.
    protocol: "5"
    # Empty: a broker open to anonymous clients (set the plant's account, with mqtts://).
    username: ""
    # Empty: no password.
    password: ""
    # false: credentials never travel in plain text beyond loopback (mqtt:// to another host is refused).
    allow_plaintext_credentials: false
    tls:
      # Empty: the system's CA certificates; the plant's CA file if its broker's certificate is its own.
      ca_file: ""
      # Empty: no client certificate (the broker authenticates by username/password, if at all).
      cert_file: ""
      # Empty: the key is inside cert_file (or there is no client certificate).
      key_file: ""
    # A day: the broker keeps the session over a night's network work.
    session_expiry_s: 86400
    # 30 s: a dead connection is noticed within a minute, at one small packet per 30 s.
    keepalive_s: 30
    # 10000 events: about half an hour of a busy belt while the broker is away, a few MB of memory.
    buffer_size: 10000
    # 20 unacknowledged at a time, paho's default: enough to fill a plant network, little to resend.
    max_inflight: 20
    # A status every 5 s: a dashboard sees a stopped belt or a fault within seconds.
    status_period_s: 5.0
    # Reconnect after 1 s ...
    reconnect_delay_s: 1
    # ... doubling up to 30 s, so a broker that is down for long is not flooded.
    reconnect_delay_max_s: 30
    # 2 s at stop to hand over what is buffered (within service.drain_timeout_s's budget of the unit's stop).
    stop_flush_s: 2.0

# --- OPC UA: status, faults, counters and the last targets for SCADA, read-only (docs/integrator.md) -----
opcua:
  # Empty: no OPC UA server. opc.tcp://127.0.0.1:4840 for a client on this machine; an address of the plant
  # network (or 0.0.0.0) only with the certificate, key, user and password below.
  endpoint: ""
  # Null: no security, loopback only. The appliance's certificate (DER or PEM): Basic256Sha256 SignAndEncrypt.
  certificate_file: null
  # Null with certificate_file; a file (mode 0600) readable by the service's user.
  private_key_file: null
  # Empty: anonymous on loopback; beyond it the SCADA's account (a user name token, sent encrypted).
  user: ""
  # Null with user; a file (mode 0600) whose first line is the password.
  password_file: null
  # 10 targets: a SCADA faceplate's list of the latest picks, about a second of a busy belt.
  last_targets: 10
  # 0.5 s: a SCADA polls or samples at about 1 s; each update costs a few writes per changed value.
  update_period_s: 0.5

# --- Persistent state ------------------------------------------------------------------------------
# The PLC delivery journal (plc-<backend>-journal.jsonl) lives here: writable and surviving reboots.
state_dir: /var/lib/gangue/state

# --- Class codes written to the PLC ----------------------------------------------------------------
# The codes the PLC program expects for each class.
classes:
  gangue: 1
  coal: 2

# INFO logs each target's outcome without flooding the journal (DEBUG, INFO, WARNING, ERROR).
log_level: INFO
# auto: under systemd, journal entries with fields (journalctl -u gangue TARGET_ID=...), else lines on stderr.
log_target: auto
# journald's native socket; a journal namespace (systemd-journald@NS) has /run/systemd/journal.NS/socket.
log_journal_socket: /run/systemd/journal/socket
