# Modbus TCP register map between the gangue vision appliance (Modbus client) and the robot PLC
# (Modbus server). THE single source of truth: the appliance, the simulated PLC and the table in
# docs/integrator.md are all generated from / checked against this file. Give a copy to the PLC programmer.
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
# Commands: plc_command.enable = 0 holds delivery (the appliance keeps locating and queueing; queued
# targets that pass the robot meanwhile are dropped with appliance_faults.targets_dropped). A rising
# edge of plc_command.reset_faults clears the latched fault bits whose cause is gone.

version: 1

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
      The appliance polls it at encoder.poll_hz and timestamps each read.

# Registers 3 and 8..99 are reserved for later use; the PLC should keep them and read them as 0.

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
