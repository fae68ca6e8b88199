//! Every number that defines the simulated vehicle's behaviour, in one place.

use std::time::Duration;

/// Velocity setpoints older than this stop the vehicle: ArduCopter's GUIDED velocity
/// timeout (`GUIDED_POSVEL_TIMEOUT_MS`, 3 s; the wiki: "the vehicle will stop after 3
/// seconds if no command is received").
pub const SETPOINT_TIMEOUT_S: f64 = 3.0;
/// Take-off climb rate, m/s (ArduCopter's `PILOT_TKOFF_SPD`-era default of 2.5 m/s is
/// rounded to the simulator's scale: 2 m/s).
pub const TAKEOFF_CLIMB_MPS: f64 = 2.0;
/// The vehicle's largest vertical speed while following velocity setpoints, m/s.
pub const MAX_VERTICAL_MPS: f64 = 2.5;
/// The vehicle's largest horizontal speed, m/s (ArduCopter's `WPNAV_SPEED` default 10 m/s):
/// faster setpoints are clamped.
pub const MAX_HORIZONTAL_MPS: f64 = 10.0;
/// Integration sub-step, seconds: collisions are swept and the yaw slews at least this
/// finely (the motion itself is integrated exactly between messages).
pub const SUBSTEP_S: f64 = 0.01;
/// Telemetry rate (LOCAL_POSITION_NED, ATTITUDE, GLOBAL_POSITION_INT), Hz.
pub const TELEMETRY_HZ: f64 = 25.0;
/// HEARTBEAT and SYS_STATUS period.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_secs(1);
/// Camera frames rendered and streamed per second.
pub const CAMERA_HZ: f64 = 10.0;
/// The vehicle's MAVLink system id (ArduPilot's `SYSID_THISMAV` default).
pub const SYSTEM_ID: u8 = 1;
/// Its component id: MAV_COMP_ID_AUTOPILOT1.
pub const COMPONENT_ID: u8 = 1;
/// A client's socket write waits at most this long (a stopped client must not stall the
/// vehicle).
pub const WRITE_TIMEOUT: Duration = Duration::from_millis(200);
/// The geodetic origin of the route's frame, for GLOBAL_POSITION_INT, unless told:
/// ArduPilot SITL's default home (CMAC, Canberra: -35.363261, 149.165230, 584 m).
pub const DEFAULT_ORIGIN: &str = "-35.363261,149.165230,584";
/// Magic `param2` of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in flight
/// (ArduPilot's `magic_force_arm_disarm_value`).
pub const FORCE_DISARM_MAGIC: f32 = 21196.0;
/// How far below the flight height the ground is looked for under the start, metres.
pub const GROUND_PROBE_M: f64 = 1000.0;
/// A gap in the vehicle's own loop longer than this (the process was stopped with SIGSTOP,
/// or starved) is not simulated time: the loop runs at least at the telemetry rate, so a
/// gap this long is a freeze, not flight.
pub const MAX_LOOP_GAP: Duration = Duration::from_millis(500);
