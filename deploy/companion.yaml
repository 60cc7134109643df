# dualtrack flight process on a companion computer (Raspberry Pi 5, Jetson):
#     /opt/dualtrack/.venv/bin/python -m flight --config /opt/dualtrack/deploy/companion.yaml
# (or the systemd unit deploy/dualtrack-flight.service). Every key is optional; options on the command
# line win over this file. Relative paths are relative to this file's folder. The keys are those of
# flight/main.py's config loader (see its docstring); an unknown key is refused with exit status 2.

# The mission to fly (the reference, the goal, the vehicle limits; its obstacles are what the SITL
# simulates: on a real vehicle the LiDAR sees the real ones).
mission: ../missions/five_obstacles.yaml

# The link to PX4, as MAVSDK writes addresses. A serial port: the flight controller's TELEM2 wired to
# the companion's UART (Raspberry Pi 5: /dev/ttyAMA0 on GPIO 14/15 with `dtparam=uart0=on`; a USB-serial
# adapter: /dev/ttyUSB0; Jetson Orin: /dev/ttyTHS1). The baud rate must equal PX4's SER_TEL2_BAUD.
mavlink: serial:///dev/ttyAMA0:921600
# A flight controller on Ethernet (Pixhawk 6X, ...) with a MAVLink instance sending to this computer: listen
# on the interface it is wired to only (never 0.0.0.0 on a network others share), and firewall the port
# (docs/companion.md, Security). Over UDP the flight process's gate believes only the autopilot below, from
# the endpoint it first heard it on; with a key, only validly signed MAVLink 2.
# mavlink: udpin://10.41.10.2:14540
# ... and name the flight controller's own address and port: the gate then believes that endpoint alone.
# autopilot_endpoint: 10.41.10.1:14580
# The autopilot the gate believes (PX4: MAV_SYS_ID, and component 1).
autopilot_system_id: 1
autopilot_component_id: 1
# MAVLink 2 signing (UDP only; the same key in PX4, a build with message signing): a file only the service's
# user can read, made with `dualtrack keygen /etc/dualtrack/mavlink.key`.
# mavlink_key_file: /etc/dualtrack/mavlink.key

# Where the LiDAR bridge (deploy/cloud_sender_example.py, or your driver's) sends the cloud stream
# (docs/cloud-stream.md). Loopback: the bridge runs on this computer.
cloud: udpin://127.0.0.1:15000
# The cloud stream's key (required): the bridge signs every datagram with it (its --key-file). Make it once
# with `dualtrack keygen /etc/dualtrack/cloud.key`, owned by the service's user, mode 600.
cloud_key_file: /etc/dualtrack/cloud.key

# One folder per flight: flight.mcap (Foxglove opens it; `dualtrack replay` checks it).
log: /var/lib/dualtrack/flights/{timestamp}

# trt.onnx and cva.onnx; leave out for the shipped ones (policies/models).
models: ../policies/models

# Seconds to wait for: the autopilot's first heartbeat, its health (local position, home: GPS or an
# external position source must be good), the first LiDAR cloud, the landing and disarm.
connect_timeout_s: 20
ready_timeout_s: 60
cloud_timeout_s: 10
land_timeout_s: 90

# The farthest the mission's start may be from the vehicle when it is about to arm, metres (PX4's local
# frame; docs/companion.md, "The mission's origin"). Farther: not arming, exit status 2.
max_start_distance_m: 5.0

# The watchdogs (flight/loop.py LoopLimits; DESIGN.md's safety behaviour). Keep stall_s well under
# PX4's COM_OF_LOSS_T, so that PX4's offboard-loss failsafe is what takes over from a stalled loop.
limits:
  stall_s: 0.2               # no completed control tick for this long: the setpoint stream is cut
  telemetry_stale_s: 0.5     # no position for this long: command zero velocity (brake and hover)
  link_lost_s: 3.0           # no telemetry at all for this long: the flight ends, nothing more is sent
  offboard_loss_wait_s: 3.0  # after a cut, PX4 should have left OFFBOARD by now; else HOLD is commanded
  goal_hold_s: 1.0           # hold at the goal this long before landing
