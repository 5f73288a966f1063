# Modbus TCP register map between the gangue vision appliance and the robot PLC. THE single source of truth: the appliance, the simulated PLC and the table in
# docs/integrator.md are all generated from / checked against this file. Give a copy to the PLC programmer.
#
# Either side may host the registers: the robot PLC as the Modbus server and the appliance as its client
# (plc.modbus.role: client, the default), or the appliance as the server and the PLC as its client
# (plc.modbus.role: server, for PLCs without a Modbus server). The registers, their writers and the
# handshake are the same both ways: "writes" below means "writes the register", whoever hosts it.
#
# Conventions
# - Holding registers only (function codes 3 read, 6 / 16 write), 0-based PROTOCOL addresses as sent
#   on the wire. PLCs that number holding registers 4x00001.. use address + 40001 (address 100 is 40101).
# - Types: u16, i16 (two's complement), u32, i32. A 32-bit value spans two registers at address and
#   address + 1; the order of the two words is set in the appliance configuration (word_order):
#   ABCD = high word first (at the lower address), CDAB = low word first.
# - Physical value = register value * scale, in unit. The appliance rounds to the nearest step.
# - writer: who writes the register. Each register has exactly one writer; the other side only reads.
#
# Grasp mailbox handshake (per slot)
#   Appliance:  waits until the slot is free (seq == 0 or ack == seq, and nothing of its own pending),
#               writes seq + payload in ONE write-multiple-registers request, then writes valid = 1
#               in a separate request (data-valid last).
#   PLC:        when valid == 1 and seq != ack: latch the payload, then write ack = seq.
#               The PLC must treat a seq it has already consumed as a duplicate and only re-ack it
#               (after a reconnect the appliance rewrites an unacknowledged slot with the SAME seq).
#   Appliance:  sees ack == seq, writes valid = 0; the slot is free again.
#   seq runs 1..65535 and wraps past 0 (0 = slot never used). Consume slots in increasing seq order
#   (mind the wrap) if the order matters to the robot program.
#   Keep the last consumed seq of every slot in retentive memory: after an appliance restart the
#   appliance replays unacknowledged targets from its journal into the SAME slot with the SAME seq.
#
# Protocol version: the PLC program holds protocol_version = the version of this file (below). The
# appliance reads it at every connect and with every heartbeat, and writes no target while it differs
# from its own map's version: it raises appliance_faults.protocol, writes appliance_error =
# fault_protocol, logs both versions, and delivers as soon as they agree. The version changes when a
# register is added, moves or changes its type, scaling or a code's meaning; a new code or a new bit in
# unused bits keeps it (docs/integrator.md, "Protocol version").
#
# Commands: plc_command.enable = 0 holds delivery (the appliance keeps locating and queueing; queued
# targets that pass the robot meanwhile are dropped with appliance_faults.targets_dropped). A rising
# edge of plc_command.reset_faults clears the latched fault bits whose cause is gone.

version: 2

registers:
  - name: appliance_heartbeat
    address: 0
    type: u16
    writer: appliance
    description: >-
      Incremented by the appliance every plc.modbus.heartbeat_period_s (wraps 65535 -> 0). A value that
      stops changing for several periods means the appliance or the link is down.

  - name: appliance_status
    address: 1
    type: u16
    writer: appliance
    description: Appliance status word (1 = true). Unlisted bits are reserved and read as 0.
    bits:
      - {bit: 0, name: running, description: "The appliance service is running and its PLC link is up"}
      - {bit: 1, name: ready, description: "Calibration and locator loaded; grasp targets can be produced"}
      - {bit: 2, name: encoder_ok, description: "Fresh encoder samples are arriving"}
      - {bit: 3, name: camera_ok, description: "The sorting camera answers"}
      - {bit: 4, name: fault, description: "At least one bit of appliance_faults is set"}
      - {bit: 5, name: belt_moving, description: "Encoder samples are fresh and the belt moves (encoder_ok = 1 with belt_moving = 0: a stopped belt, not a dead link)"}
      - {bit: 6, name: delivery_held, description: "plc_command.enable is 0: targets are still located and queued, but none is written until enable returns"}
      - {bit: 7, name: overload, description: "Within the last second targets were refused (reason overload) because the appliance could not locate them before they reach the robot; the robot gets no grasp for them"}

  - name: appliance_faults
    address: 2
    type: u16
    writer: appliance
    description: >-
      Latched fault bits (1 = fault). Cleared by the appliance after the PLC raises plc_command.reset_faults
      and the cause is gone. Unlisted bits are reserved and read as 0.
    bits:
      - {bit: 0, name: config, description: "Configuration or calibration file invalid"}
      - {bit: 1, name: camera, description: "Sorting camera missing, timed out or disconnected"}
      - {bit: 2, name: encoder, description: "Encoder link dead (no fresh samples)"}
      - {bit: 3, name: locator, description: "Matching backend failed (not a per-target miss)"}
      - {bit: 4, name: targets_dropped, description: "Grasp targets were dropped: the outbox overflowed, or they had passed the robot (older than plc.max_target_age_s) before they could be written"}
      - {bit: 5, name: spool, description: "Recognition spool unreadable"}
      - {bit: 6, name: journal, description: "The delivery journal under state_dir cannot be written, or held corrupt lines at start"}
      - {bit: 7, name: can_bus, description: "CAN bus error frames or bus-off (CAN link or CAN encoder)"}
      - {bit: 8, name: disk, description: "Free space on the spool's or the journal's file system is below spool.min_free_mb (no new recognition target is claimed meanwhile), or a spool file could not be written"}
      - {bit: 9, name: stalled, description: "A service thread (pipeline or PLC link) has died or made no progress for service.watchdog_stall_s; the systemd watchdog restarts the service"}
      - {bit: 10, name: protocol, description: "protocol_version does not hold the appliance's register map version: no target is written until it does"}

  - name: protocol_version
    address: 3
    type: u16
    writer: plc
    description: >-
      The version of the register map the PLC program was written for (the map's version). The appliance
      reads it at every connect and with every heartbeat, and writes no target while it differs from its own
      map's version (fault bit protocol, appliance_error fault_protocol). 0 reads as a PLC program without it.

  - name: plc_heartbeat
    address: 4
    type: u16
    writer: plc
    description: Incremented by the PLC about once a second (wraps 65535 -> 0).

  - name: plc_command
    address: 5
    type: u16
    writer: plc
    description: Command bits from the PLC (1 = active). Unlisted bits are reserved; write them as 0.
    bits:
      - {bit: 0, name: enable, description: "The sorting line runs; the appliance may deliver grasp targets"}
      - {bit: 1, name: reset_faults, description: "Rising edge clears the appliance's latched fault bits"}

  - name: encoder_count
    address: 6
    type: u32
    writer: plc
    description: >-
      Raw belt encoder counter (registers 6 and 7), updated by the PLC at least every scan. Wraps modulo 2**32.
      The appliance polls it at encoder.poll_hz and timestamps each read; as the server (plc.modbus.role server) it
      stamps each write of both registers in one request at its arrival, and refuses a write of one alone.

  - name: appliance_error
    address: 8
    type: u16
    writer: appliance
    description: >-
      Why the appliance last refused, did not find or dropped a target, or which fault bit it raised last, as a
      code below (0 = nothing since the start or the last reset). A rising edge of plc_command.reset_faults sets
      it to 0, or to the code of a fault bit still latched.
    codes:
      - {code: 0, name: none, description: "Nothing since the start or the last reset_faults edge"}
      - {code: 1, name: overload, description: "A target refused: it could not be located before it reaches the robot"}
      - {code: 2, name: stale_encoder, description: "A target refused: its frame's encoder count was not known closely enough"}
      - {code: 3, name: camera, description: "A target failed: the sorting camera gave no frame"}
      - {code: 4, name: expired, description: "A target failed: it never reached the trigger line within tracking.max_target_age_s"}
      - {code: 5, name: bad_input, description: "A recognition target refused by the spool (malformed files or values)"}
      - {code: 6, name: internal, description: "A target failed on an internal error of the appliance (its log says which)"}
      - {code: 7, name: duplicate_id, description: "A recognition target whose id was seen before"}
      - {code: 10, name: not_found, description: "The locator did not find a target (a reason without a code of its own)"}
      - {code: 11, name: far_from_prediction, description: "Not found: the match lay farther from the tracked position than tracking.search_margin_mm"}
      - {code: 12, name: few_matches, description: "Not found: too few feature matches"}
      - {code: 13, name: few_inliers, description: "Not found: too few matches agree on one position"}
      - {code: 14, name: empty_search_region, description: "Not found: the search region lies outside the sorting image, or too little of it inside"}
      - {code: 15, name: occluded, description: "Not found: the rock lies mostly under others, too little of it visible to trust the grasp (locator.geometry.min_visible_fraction)"}
      - {code: 20, name: outbox_full, description: "A located target dropped: the outbox overflowed (fault bit targets_dropped)"}
      - {code: 21, name: too_old, description: "A located target dropped: it had passed the robot before it could be written (fault bit targets_dropped)"}
      - {code: 100, name: fault_config, description: "Fault bit config raised"}
      - {code: 101, name: fault_camera, description: "Fault bit camera raised"}
      - {code: 102, name: fault_encoder, description: "Fault bit encoder raised"}
      - {code: 103, name: fault_locator, description: "Fault bit locator raised"}
      - {code: 104, name: fault_targets_dropped, description: "Fault bit targets_dropped raised"}
      - {code: 105, name: fault_spool, description: "Fault bit spool raised"}
      - {code: 106, name: fault_journal, description: "Fault bit journal raised"}
      - {code: 107, name: fault_can_bus, description: "Fault bit can_bus raised"}
      - {code: 108, name: fault_disk, description: "Fault bit disk raised"}
      - {code: 109, name: fault_stalled, description: "Fault bit stalled raised"}
      - {code: 110, name: fault_protocol, description: "Fault bit protocol raised: protocol_version does not hold this map's version"}

  # Target counters, written by the appliance: each counts since the appliance's start and wraps modulo 2**32.
  - {name: count_claimed, address: 10, type: u32, writer: appliance, description: "Recognition targets taken from the spool."}
  - {name: count_located, address: 12, type: u32, writer: appliance, description: "Targets found and verified in the sorting image."}
  - {name: count_not_found, address: 14, type: u32, writer: appliance, description: "Targets the locator did not find (any reason)."}
  - {name: count_acked, address: 16, type: u32, writer: appliance, description: "Targets acknowledged by the PLC."}
  - {name: count_dropped, address: 18, type: u32, writer: appliance, description: "Located targets dropped by the outbox rules (outbox full, or passed the robot)."}
  - {name: count_refused_overload, address: 20, type: u32, writer: appliance, description: "Targets refused as overload."}
  - {name: count_refused_stale_encoder, address: 22, type: u32, writer: appliance, description: "Targets refused as stale_encoder."}
  - {name: count_not_found_far_from_prediction, address: 24, type: u32, writer: appliance, description: "Of count_not_found: found too far from the tracked position."}
  - {name: count_failed_camera, address: 26, type: u32, writer: appliance, description: "Targets failed because the camera gave no frame."}
  - {name: count_failed_expired, address: 28, type: u32, writer: appliance, description: "Targets that never reached the trigger line in time."}
  - {name: count_failed_bad_input, address: 30, type: u32, writer: appliance, description: "Recognition targets the spool refused."}

# Registers 9 and 32..99 are reserved for later use; the PLC should keep them and read them as 0.

mailbox:
  slots: 4
  base_address: 100      # slot k starts at base_address + k * stride
  stride: 16
  reserved: [11, 12, 15]  # spare slot offsets for later fields
  fields:
    - name: seq
      offset: 0
      type: u16
      writer: appliance
      description: Sequence number of the target in this slot, 1..65535 wrapping past 0; 0 = never used.
    - name: x
      offset: 1
      type: i32
      scale: 0.1
      unit: mm
      writer: appliance
      description: Target centre along the belt, sorting camera belt frame (offsets 1-2).
    - name: y
      offset: 3
      type: i32
      scale: 0.1
      unit: mm
      writer: appliance
      description: Target centre across the belt, sorting camera belt frame (offsets 3-4).
    - name: angle
      offset: 5
      type: i16
      scale: 0.01
      unit: deg
      writer: appliance
      description: Direction of the rock's long axis against the belt x axis, -90 < angle <= 90 (a rectangle repeats every 180 deg).
    - name: length
      offset: 6
      type: u16
      scale: 0.1
      unit: mm
      writer: appliance
      description: Length of the rock along its long axis.
    - name: width
      offset: 7
      type: u16
      scale: 0.1
      unit: mm
      writer: appliance
      description: Width of the rock across its long axis.
    - name: class_code
      offset: 8
      type: u16
      writer: appliance
      description: Class of the rock (configuration 'classes', e.g. 1 = gangue, 2 = coal).
    - name: encoder_count
      offset: 9
      type: u32
      writer: appliance
      description: Raw encoder counter at the sorting image capture (offsets 9-10); track the target from here.
    - name: valid
      offset: 13
      type: u16
      writer: appliance
      description: Data-valid flag, written LAST (after seq and payload); 1 = new target, 0 = slot released.
    - name: ack
      offset: 14
      type: u16
      writer: plc
      description: The PLC writes here the seq it has consumed (latched) from this slot.
