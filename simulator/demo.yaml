# Embedded configuration of `gangue demo`: the simulated sorter on loopback.
# spool.directory, calibration.file and the Modbus ports are filled in by the demo at start.
spool:
  directory: spool
  poll_interval_s: 0.01
calibration:
  file: calibration.yaml
tracking:
  trigger_line_mm: 0.0
  search_margin_mm: 70.0
encoder:
  backend: modbus
  # 100 Hz: 16 mm of belt between samples at the soak's speed, interpolated to well under a millimetre.
  poll_hz: 100
  modbus:
    host: 127.0.0.1
    timeout_s: 0.5
camera:
  backend: sim
  grab_timeout_s: 1.0
locator:
  backend: imssp
plc:
  backend: modbus
  # The simulated robot has no reach limit; generous, so slow CPUs and the appliance-restart fault of
  # `gangue demo --faults` do not age targets out (a real sorter sets its camera-to-robot travel time).
  max_target_age_s: 15.0
  modbus:
    host: 127.0.0.1
    timeout_s: 0.5
    reconnect_delay_s: 0.05
    reconnect_delay_max_s: 1.0
service:
  http:
    # Any free port: the demo prints its live view's address, and never collides with a service on 9310.
    port: 0
log_level: WARNING
