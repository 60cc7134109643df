"""The flight process's log: every input the decision core was given, what it decided, what was sent, and
what happened around it, in one MCAP file (`DIR/flight.mcap`), written as it happens so that a process
killed mid-flight leaves a readable log behind.

The file (mcap 1.6.0's writer; chunked, zstd; JSON message encoding with JSON Schemas, so that Foxglove
reads it as it is, without protobuf). The foxglove.* schemas are written out in flight/log/schemas.py and
checked field for field against foxglove-sdk's own message definitions (tests/test_foxglove.py); the SDK's
writer is not used: it writes protobuf and reads nothing back, while replay and the plots read this file,
and its wheel is not for a companion's flight install. A layout for it: docs/foxglove/dualtrack-flight.json.

- `/tf` (foxglove.FrameTransforms): once at the start, "enu" -> "ned", so that Foxglove shows NED upright;
  then every control tick, "ned" -> "base_link", the vehicle's estimate (position, body FRD attitude), so
  that a 3D panel follows the vehicle; and with the first cloud of each mounting, "base_link" -> "lidar";
- `/scene` (foxglove.SceneUpdate), once at the start: the reference as a line strip, the obstacles at t = 0
  (boxes as cubes, cylinders, spheres; hoops as thick line loops, meshes as triangle lists), the start
  and the goal; a moving obstacle in a frame of its own ("obstacle_i"), which /tf moves every tick;
- `/vehicle/pose` (foxglove.PoseInFrame), every control tick: the vehicle's estimate, position NED and
  body (FRD) to NED attitude, its `timestamp` (and that of the tick's "ned" -> "base_link") when PX4
  measured the position (as estimated: `px4_time_s.position` of /telemetry, below), on the log's clock;
- `/lidar/points` (foxglove.PointCloud), each new cloud once: the raw cloud in the "lidar" frame (float32
  x, y, z, base64 `data`), its `timestamp` the scan's capture time on the log's clock (the tick's log time
  less the cloud's age on the vehicle's clock), so that Foxglove places it with the transforms of the
  instant it was captured (the message's log time is when it was written);
- `/telemetry` (dualtrack.Telemetry), every tick: the observation's summary, phase, how the Brain was
  used ("step", "reset+step", "transit", "reset+transit" or null), the watchdog flags, the command sent,
  and `px4_time_s`: when PX4 measured what the tick used, on its boot clock (`attitude`, the
  ATTITUDE_QUATERNION's own stamp; `position`, the position's arrival through the vehicle's clock, as
  MAVSDK keeps no stamp of it);
- `/loop/timing` (dualtrack.LoopTiming), every tick: deadline, lateness, period, skipped ticks, work time;
- `/brain/input` (dualtrack.BrainInput), every Brain step: exactly what Brain.step got (below), and for
  a step on the way to the mission's start, `transit`: the point and the ground's z that `Brain.transit`
  was given (null for a `Brain.step`);
- `/brain/decision` (dualtrack.BrainDecision), every Brain step: velocity, yaw, acting policy, heuristic,
  reason, dropped points, cloud age, timings, whether the brake guard lowered the command;
- `/events` (dualtrack.Event), each event: phases, watchdog trips, PX4's STATUSTEXT, counters, the exit;
- `/log` (foxglove.Log), each event again as a line of Foxglove's Log panel, with a level (INFO; WARNING
  for watchdogs, failsafes, warnings; ERROR for errors, a failed outcome, a non-zero exit).

Clocks: every message's log time is the companion computer's clock (Unix ns); every /telemetry message
also has `t_s`, the vehicle's boot clock (MAVLink time_boot_ms, the clock of PX4's ULog). The metadata
record "clocks", written at close, holds `unix_minus_vehicle_boot_s`, the median of (log time - t_s) over
the last minute of ticks, and its spread: a ULog's timestamps plus that offset overlay this log in
Foxglove or PlotJuggler. Beside it, the link's own measures (flight.link.Link.clock_report): the vehicle's
boot clock against the companion's monotonic clock from the stamps and from TIMESYNC's two-way offset
(`unix_minus_vehicle_boot_timesync_s`, with its best round trip), and PX4's SYSTEM_TIME
(`px4_unix_minus_boot_s`, its GPS or real-time clock's Unix time less its boot clock; absent without one).

Frames: "ned" is PX4's local NED frame (x north, y east, z down, metres), the frame of every position in
this file; it is a right-handed frame like any other to Foxglove, and /tf places it under "enu" (x east,
y north, z up) so that a 3D panel with display frame "enu" shows the world the right way up. Under "ned",
/tf holds "base_link" (the vehicle), under it "lidar" (the sensor), and "obstacle_i" for each moving
obstacle (at most 100; their transforms at 5 Hz of the vehicle's clock, the scene's entities locked to
them).

The metadata record "dualtrack" holds the mission file's text, the model files' SHA-256 hashes, the
package versions, the git revision and the flight process's settings (`meta_json`); the model files
themselves are attachments (`models/trt.onnx`, `models/cva.onnx`), so that replay needs nothing but the log.
Both are what was validated and loaded (Mission.source_text, the text load_mission checked; PolicyModel's
model_bytes, what onnxruntime was given), never a file read again by its path, which may point elsewhere
by then. The file is created exclusively, mode 0640 (LOG_FILE_MODE, flight/log/writer.py), before anything
is written to it.

/brain/input is exact: floats are written with repr (which round-trips every double), non-finite values as
the strings "NaN", "Infinity" and "-Infinity" (strict JSON has no such numbers), and the cloud's points
as their float32 bytes, little-endian, base64 (`points_f32le_b64`). A cloud is used by several steps
(clouds come at the sensor's rate, steps at 25 Hz): its points are written with the first step that used
it, and the later steps carry `"points_f32le_b64": null, "same_points": true` (same scan id and capture
time). `reset_before` is true when the Brain was reset before the step (the start of tracking, or after a
hold the flight process imposed: the stale-telemetry watchdog); replay must do the same.

The package, by layer of use (each module imports only those above it in this list):

- flight/log/schemas.py: the names (file, metadata, frames, topics), the JSON Schemas of the channels, the
  Foxglove stamps and poses, and the JSON helpers (exact floats, non-finite values as strings);
- flight/log/scene.py: /scene, the mission drawn for Foxglove;
- flight/log/writer.py: FlightLog, the flight process's logger, and its provenance (crash safety, the
  interface);
- flight/log/reader.py: read_log, the strict reader that believes nothing a file says, and the readers built
  on it (read_events, read_ticks, steps_from_log, read_flight_log, read_clouds).

Nothing is re-exported here: import from the module that defines a name.
"""
