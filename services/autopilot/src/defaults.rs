//! Every number that defines the MAVLink platform's behaviour, in one place.

use std::time::Duration;

/// `SET_POSITION_TARGET_LOCAL_NED.type_mask` for "velocity + yaw": bits set are ignored.
/// Position x/y/z ignored (bits 0-2, 0x007), velocity used (bits 3-5 clear), acceleration
/// ignored (bits 6-8, 0x1C0), yaw used (bit 10 clear), yaw rate ignored (bit 11, 0x800):
/// 0x9C7 = 2503, ArduPilot's documented "velocity + yaw" combination (Copter commands in
/// GUIDED mode: "turn to North-East (Yaw target + velocity of zero)" uses 2503); PX4's
/// offboard accepts the same mask.
pub const VELOCITY_YAW_MASK: u16 = 0x09C7;

/// ArduCopter's GUIDED custom mode number (`Mode::Number::GUIDED`).
pub const COPTER_MODE_GUIDED: u32 = 4;
/// ArduCopter's LAND custom mode number.
pub const COPTER_MODE_LAND: u32 = 9;

/// Our own HEARTBEAT period: MAVLink's recommended 1 Hz.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_secs(1);
/// No HEARTBEAT from the autopilot for this long: the link is lost (three missed 1 Hz
/// heartbeats, MAVLink's usual rule, plus a margin for a loaded companion computer).
pub const LINK_LOST_AFTER: Duration = Duration::from_millis(3500);
/// Wait for the first HEARTBEAT after opening the link.
pub const FIRST_HEARTBEAT_TIMEOUT: Duration = Duration::from_secs(30);
/// Wait for a COMMAND_ACK.
pub const ACK_TIMEOUT: Duration = Duration::from_secs(3);
/// Times a command is sent before it counts as unanswered (MAVLink's command protocol
/// resends with `confirmation` incremented).
pub const COMMAND_ATTEMPTS: u8 = 3;
/// Wait for the mode, or the armed state, to show in the HEARTBEAT.
pub const STATE_TIMEOUT: Duration = Duration::from_secs(5);
/// Wait for the take-off to reach the route's altitude.
pub const TAKEOFF_TIMEOUT: Duration = Duration::from_secs(60);
/// The take-off is done within this of the target altitude, metres (ArduCopter's own
/// take-off completes within a few centimetres; 0.1 m leaves room for estimator noise).
pub const TAKEOFF_TOLERANCE_M: f64 = 0.1;
/// Wait for the landing at the route's end (descent from the route's altitude at the
/// vehicle's land speed, plus margin).
pub const LAND_TIMEOUT: Duration = Duration::from_secs(90);
/// `SET_POSITION_TARGET_LOCAL_NED.type_mask` for "position + yaw" (the stop-and-go step):
/// position used (bits 0-2 clear), velocity ignored (bits 3-5, 0x038), acceleration ignored
/// (bits 6-8, 0x1C0), yaw used (bit 10 clear), yaw rate ignored (bit 11, 0x800): 0x9F8 =
/// 2552, ArduPilot's documented "position + yaw" combination for GUIDED.
pub const POSITION_YAW_MASK: u16 = 0x09F8;
/// Stop-and-go steps: a step's target counts as reached within this distance, metres (4 %
/// of the paper's 0.25 m step; ArduCopter's position controller settles to centimetres,
/// the simulator's vehicle arrives exactly).
pub const STEP_REACHED_M: f64 = 0.01;
/// ... and within this of the heading, radians (0.3 degrees).
pub const STEP_YAW_REACHED_RAD: f64 = 0.005;
/// Stop-and-go steps: the wait for the target beyond the step's own time (a real
/// airframe accelerates, flies and brakes; the simulator's vehicle arrives at once).
pub const STEP_REACH_MARGIN: Duration = Duration::from_millis(1500);
/// A reported horizontal speed below this, m/s, shows the vehicle holds.
pub const HOLD_SPEED_MPS: f64 = 0.01;
/// Altitude correction in the velocity setpoint: vertical speed per metre of altitude
/// error, 1/s (the velocity-only mask carries no position, so the platform holds the
/// route's altitude itself).
pub const ALTITUDE_GAIN_PER_S: f64 = 1.0;
/// The altitude correction's largest vertical speed, m/s.
pub const MAX_CLIMB_MPS: f64 = 1.0;
/// STATUSTEXT messages kept for error messages.
pub const STATUSTEXT_KEPT: usize = 16;
/// Our MAVLink system id (ground stations use 255; a companion computer conventionally
/// uses the autopilot's system id with its own component id).
pub const OUR_SYSTEM_ID: u8 = 1;
/// Our component id: MAV_COMP_ID_ONBOARD_COMPUTER.
pub const OUR_COMPONENT_ID: u8 = 191;
/// MAVLink 2 signing link id of the companion computer's link.
pub const SIGNING_LINK_ID: u8 = 1;
/// Reader thread: how long a blocked receive waits before checking for shutdown.
pub const READ_POLL: Duration = Duration::from_millis(100);
/// A closed outgoing TCP link (the autopilot, or a MAVLink router in between, restarted) is
/// opened again this often: fast enough to be back well inside [`LINK_LOST_AFTER`]'s
/// failsafe hold, slow enough not to spin on a peer that is down.
pub const RECONNECT_WAIT: Duration = Duration::from_millis(500);
