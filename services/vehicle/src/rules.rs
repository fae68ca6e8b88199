//! ArduCopter's GUIDED rules over the simulator's world: what the vehicle accepts, what it
//! refuses and with which MAV_RESULT, and how it moves.
//!
//! Checked against ArduPilot's source and wiki (the search tool's copies of
//! `ArduPilot/ardupilot` and `ArduPilot/ardupilot_wiki`):
//!
//! | Input | ArduCopter | Here |
//! |---|---|---|
//! | SET_MODE / MAV_CMD_DO_SET_MODE | `GCS_MAVLINK::handle_set_mode` → `_set_mode_common`: custom modes only (`MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`, else UNSUPPORTED); a mode that cannot be entered → FAILED; ack with command 11 (the message id) | same; modes STABILIZE 0, GUIDED 4, LOITER 5, LAND 9 |
//! | ARM (param1 1) | `handle_command_component_arm_disarm`: already armed → ACCEPTED; arming checks fail → FAILED with a "PreArm: …" STATUSTEXT; LAND "Arm: Mode not armable" | same |
//! | DISARM (param1 0) | not armed → ACCEPTED; in the air without the force magic 21196 → FAILED | same |
//! | MAV_CMD_NAV_TAKEOFF | `Mode::do_user_takeoff`: not armed → FAILED; not landed ("can't takeoff again!") → FAILED; mode without user take-off → FAILED; altitude at or below the current one → FAILED | same; GUIDED takes off |
//! | MAV_CMD_NAV_LAND | sets LAND → ACCEPTED | same |
//! | SET_POSITION_TARGET_LOCAL_NED | `GCS_MAVLINK_Copter::handle_message`: "exit if vehicle is not in Guided mode" (dropped without an answer: it is not a command); disarmed or landed, GUIDED does not move | dropped and counted unless GUIDED, armed and airborne; a setpoint during the take-off ends the climb (the guided sub-mode changes) |
//! | velocity setpoint age | "the vehicle will stop after 3 seconds if no command is received" | [`defaults::SETPOINT_TIMEOUT_S`] |
//! | LAND | descends, disarms once landed | descends at the simulator's landing speed, disarms on the ground |
//! | a collision | crash check: "Crash: Disarming" | the body is swept against the world; a contact disarms with that STATUSTEXT |
//!
//! Type masks follow MAVLink's POSITION_TARGET_TYPEMASK (bits set are ignored): position,
//! velocity (or both), yaw or yaw rate, in MAV_FRAME_LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED
//! and BODY_OFFSET_NED. Acceleration-only setpoints are dropped (counted).

use crate::defaults;
use mavlink::dialects::ardupilotmega::{MavCmd, MavResult, MavSeverity};
use nalgebra::{Point3, Vector3};
use skylane_core::{params, wrap_angle};
use skylane_sim::Collider;

/// ArduCopter flight modes the vehicle knows (custom mode numbers).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// 0: manual; the simulated vehicle holds where it is.
    Stabilize,
    /// 4: commanded by MAVLink setpoints.
    Guided,
    /// 5: holds position.
    Loiter,
    /// 9: descends and disarms once landed.
    Land,
}

impl Mode {
    /// From ArduCopter's custom mode number.
    pub fn from_custom(n: u32) -> Option<Self> {
        match n {
            0 => Some(Mode::Stabilize),
            4 => Some(Mode::Guided),
            5 => Some(Mode::Loiter),
            9 => Some(Mode::Land),
            _ => None,
        }
    }
    /// ArduCopter's custom mode number.
    pub fn custom(self) -> u32 {
        match self {
            Mode::Stabilize => 0,
            Mode::Guided => 4,
            Mode::Loiter => 5,
            Mode::Land => 9,
        }
    }
    /// MAVProxy's name for it.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Stabilize => "STABILIZE",
            Mode::Guided => "GUIDED",
            Mode::Loiter => "LOITER",
            Mode::Land => "LAND",
        }
    }
}

/// Something the vehicle says back.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    /// A COMMAND_ACK.
    Ack {
        /// The command answered.
        command: AckFor,
        /// The result.
        result: MavResult,
    },
    /// A STATUSTEXT.
    Text {
        /// Its severity.
        severity: MavSeverity,
        /// The text.
        text: String,
    },
}

/// What a COMMAND_ACK answers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AckFor {
    /// A COMMAND_LONG / COMMAND_INT.
    Command(MavCmd),
    /// A SET_MODE message: ArduPilot acks it with command 11, the message's id.
    SetMode,
}

fn ack(command: MavCmd, result: MavResult) -> Reply {
    Reply::Ack {
        command: AckFor::Command(command),
        result,
    }
}

/// The vehicle's start and what it refuses.
#[derive(Debug, Clone)]
pub struct CopterConfig {
    /// Where it stands at boot (route frame, x east, y north).
    pub x: f64,
    /// North, metres.
    pub y: f64,
    /// The ground's height there, metres.
    pub ground_z: f64,
    /// Heading, radians clockwise from north.
    pub yaw: f64,
    /// Largest yaw rate, rad/s.
    pub max_yaw_rate_rad_s: f64,
    /// A pre-arm check that fails (every arming is refused with "PreArm: <this>").
    pub refuse_arming: Option<String>,
}

/// A setpoint as the vehicle keeps it.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    /// Velocity, route frame (east, north, up), m/s.
    Velocity(Vector3<f64>),
    /// Position, route frame, metres.
    Position(Point3<f64>),
}

/// A SET_POSITION_TARGET_LOCAL_NED's fields, NED, as sent.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Setpoint {
    /// MAV_FRAME number.
    pub frame: u8,
    /// POSITION_TARGET_TYPEMASK (bits set: ignored).
    pub type_mask: u16,
    /// Position north, east, down.
    pub pos: [f32; 3],
    /// Velocity north, east, down.
    pub vel: [f32; 3],
    /// Yaw, radians.
    pub yaw: f32,
    /// Yaw rate, rad/s.
    pub yaw_rate: f32,
}

/// The simulated ArduCopter.
#[derive(Debug, Clone)]
pub struct Copter {
    cfg: CopterConfig,
    collider: Option<Collider>,
    mode: Mode,
    armed: bool,
    on_ground: bool,
    pos: Point3<f64>,
    vel: Vector3<f64>,
    yaw: f64,
    yaw_target: Option<f64>,
    yaw_rate: Option<f64>,
    target: Option<(Target, f64)>,
    takeoff_to: Option<f64>,
    home_z: f64,
    t: f64,
    crashed: Option<String>,
    /// Setpoints dropped (not GUIDED, not armed, on the ground, unsupported mask).
    pub setpoints_dropped: u64,
    /// Setpoints taken.
    pub setpoints_taken: u64,
}

const IGNORE_POS: u16 = 0x007;
const IGNORE_VEL: u16 = 0x038;
const IGNORE_YAW: u16 = 0x400;
const IGNORE_YAW_RATE: u16 = 0x800;
/// MAV_FRAME numbers.
const FRAME_LOCAL_NED: u8 = 1;
const FRAME_LOCAL_OFFSET_NED: u8 = 7;
const FRAME_BODY_NED: u8 = 8;
const FRAME_BODY_OFFSET_NED: u8 = 9;

impl Copter {
    /// A disarmed vehicle on the ground at the start, in STABILIZE; `collider` tests its
    /// motion against the world (none: flat ground at `ground_z`, nothing to hit).
    pub fn new(cfg: CopterConfig, collider: Option<Collider>) -> Self {
        let pos = Point3::new(cfg.x, cfg.y, cfg.ground_z);
        Self {
            yaw: wrap_angle(cfg.yaw),
            home_z: cfg.ground_z,
            cfg,
            collider,
            mode: Mode::Stabilize,
            armed: false,
            on_ground: true,
            pos,
            vel: Vector3::zeros(),
            yaw_target: None,
            yaw_rate: None,
            target: None,
            takeoff_to: None,
            t: 0.0,
            crashed: None,
            setpoints_dropped: 0,
            setpoints_taken: 0,
        }
    }

    /// Flight mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }
    /// Armed.
    pub fn armed(&self) -> bool {
        self.armed
    }
    /// On the ground (landed or not yet taken off).
    pub fn on_ground(&self) -> bool {
        self.on_ground
    }
    /// Position, route frame, metres.
    pub fn position(&self) -> Point3<f64> {
        self.pos
    }
    /// Velocity, route frame (east, north, up), m/s.
    pub fn velocity(&self) -> Vector3<f64> {
        self.vel
    }
    /// Heading, radians clockwise from north.
    pub fn yaw(&self) -> f64 {
        self.yaw
    }
    /// Height above home (where it was armed), metres.
    pub fn relative_alt(&self) -> f64 {
        self.pos.z - self.home_z
    }
    /// What it hit, if it crashed.
    pub fn crashed(&self) -> Option<&str> {
        self.crashed.as_deref()
    }
    /// Simulated time of the last advance, seconds since boot.
    pub fn time_s(&self) -> f64 {
        self.t
    }

    fn enter(&mut self, mode: Mode) -> bool {
        if mode == Mode::Guided && self.mode != Mode::Guided {
            // GUIDED starts by holding where it is.
            self.target = None;
            self.takeoff_to = None;
        }
        if mode == Mode::Land {
            self.target = None;
            self.takeoff_to = None;
        }
        self.mode = mode;
        true
    }

    /// SET_MODE (`custom_enabled`: its base mode has MAV_MODE_FLAG_CUSTOM_MODE_ENABLED).
    pub fn set_mode(&mut self, custom_enabled: bool, custom_mode: u32) -> MavResult {
        if !custom_enabled {
            return MavResult::MAV_RESULT_UNSUPPORTED;
        }
        match Mode::from_custom(custom_mode) {
            Some(m) if self.enter(m) => MavResult::MAV_RESULT_ACCEPTED,
            _ => MavResult::MAV_RESULT_FAILED,
        }
    }

    /// A COMMAND_LONG at time `t`; the replies (its COMMAND_ACK last).
    pub fn command(&mut self, t: f64, command: MavCmd, p: [f32; 7]) -> Vec<Reply> {
        self.advance(t);
        let mut out = Vec::new();
        let result = match command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM if p[0] == 1.0 => self.arm(&mut out),
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM if p[0] == 0.0 => {
                if !self.armed {
                    MavResult::MAV_RESULT_ACCEPTED
                } else if !self.on_ground && p[1] != defaults::FORCE_DISARM_MAGIC {
                    MavResult::MAV_RESULT_FAILED
                } else {
                    self.disarm();
                    MavResult::MAV_RESULT_ACCEPTED
                }
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => MavResult::MAV_RESULT_UNSUPPORTED,
            MavCmd::MAV_CMD_NAV_TAKEOFF => self.takeoff(f64::from(p[6])),
            MavCmd::MAV_CMD_NAV_LAND => {
                self.enter(Mode::Land);
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let base = p[0] as u32;
                self.set_mode(base & 1 != 0, p[1] as u32)
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        };
        out.push(ack(command, result));
        out
    }

    fn arm(&mut self, out: &mut Vec<Reply>) -> MavResult {
        if self.armed {
            return MavResult::MAV_RESULT_ACCEPTED;
        }
        if let Some(why) = &self.cfg.refuse_arming {
            out.push(Reply::Text {
                severity: MavSeverity::MAV_SEVERITY_CRITICAL,
                text: format!("PreArm: {why}"),
            });
            return MavResult::MAV_RESULT_FAILED;
        }
        if self.mode == Mode::Land {
            out.push(Reply::Text {
                severity: MavSeverity::MAV_SEVERITY_CRITICAL,
                text: "Arm: Mode not armable".into(),
            });
            return MavResult::MAV_RESULT_FAILED;
        }
        self.armed = true;
        self.home_z = self.pos.z;
        self.crashed = None;
        MavResult::MAV_RESULT_ACCEPTED
    }

    fn disarm(&mut self) {
        self.armed = false;
        self.vel = Vector3::zeros();
        self.target = None;
        self.takeoff_to = None;
    }

    fn takeoff(&mut self, alt_above_home: f64) -> MavResult {
        if !self.armed || !self.on_ground || self.mode != Mode::Guided {
            return MavResult::MAV_RESULT_FAILED;
        }
        if !(alt_above_home.is_finite() && alt_above_home > self.relative_alt()) {
            return MavResult::MAV_RESULT_FAILED;
        }
        self.takeoff_to = Some(self.home_z + alt_above_home);
        self.on_ground = false;
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// A SET_POSITION_TARGET_LOCAL_NED at time `t`: taken (true) or dropped.
    pub fn setpoint(&mut self, t: f64, s: &Setpoint) -> bool {
        self.advance(t);
        if self.mode != Mode::Guided || !self.armed || self.on_ground {
            self.setpoints_dropped += 1;
            return false;
        }
        let m = s.type_mask;
        let use_pos = m & IGNORE_POS != IGNORE_POS;
        let use_vel = m & IGNORE_VEL != IGNORE_VEL;
        if !use_pos && !use_vel {
            self.setpoints_dropped += 1;
            return false;
        }
        let body = matches!(s.frame, FRAME_BODY_NED | FRAME_BODY_OFFSET_NED);
        let offset = matches!(s.frame, FRAME_LOCAL_OFFSET_NED | FRAME_BODY_OFFSET_NED);
        if !matches!(
            s.frame,
            FRAME_LOCAL_NED | FRAME_LOCAL_OFFSET_NED | FRAME_BODY_NED | FRAME_BODY_OFFSET_NED
        ) {
            self.setpoints_dropped += 1;
            return false;
        }
        // NED (or forward/right/down) to the route's east/north/up.
        let turn = |f: f64, r: f64| -> (f64, f64) {
            if body {
                let (s, c) = self.yaw.sin_cos();
                (f * s + r * c, f * c - r * s)
            } else {
                (r, f)
            }
        };
        if !(s.pos.iter().chain(&s.vel).all(|v| v.is_finite())) {
            self.setpoints_dropped += 1;
            return false;
        }
        self.target = Some((
            if use_pos {
                let (e, n) = turn(f64::from(s.pos[0]), f64::from(s.pos[1]));
                let up = -f64::from(s.pos[2]);
                Target::Position(if offset {
                    Point3::new(self.pos.x + e, self.pos.y + n, self.pos.z + up)
                } else {
                    Point3::new(e, n, up)
                })
            } else {
                let (e, n) = turn(f64::from(s.vel[0]), f64::from(s.vel[1]));
                Target::Velocity(Vector3::new(e, n, -f64::from(s.vel[2])))
            },
            t,
        ));
        // A setpoint during the take-off takes over (the guided sub-mode changes).
        self.takeoff_to = None;
        self.yaw_rate = None;
        if m & IGNORE_YAW == 0 && s.yaw.is_finite() {
            let y = f64::from(s.yaw);
            self.yaw_target = Some(wrap_angle(if body { self.yaw + y } else { y }));
        } else if m & IGNORE_YAW_RATE == 0 && s.yaw_rate.is_finite() {
            self.yaw_target = None;
            self.yaw_rate = Some(f64::from(s.yaw_rate));
        }
        self.setpoints_taken += 1;
        true
    }

    /// The velocity the vehicle flies at for the next `dt` seconds.
    fn commanded_velocity(&self, dt: f64) -> Vector3<f64> {
        if !self.armed || self.on_ground {
            return Vector3::zeros();
        }
        if self.mode == Mode::Land {
            return Vector3::new(0.0, 0.0, -params::LANDING_DESCENT_MPS);
        }
        if let Some(z) = self.takeoff_to {
            let left = (z - self.pos.z).max(0.0);
            return Vector3::new(0.0, 0.0, defaults::TAKEOFF_CLIMB_MPS.min(left / dt));
        }
        if self.mode != Mode::Guided {
            return Vector3::zeros();
        }
        match self.target {
            Some((_, at)) if self.t - at > defaults::SETPOINT_TIMEOUT_S => Vector3::zeros(),
            Some((Target::Velocity(v), _)) => v,
            // Straight at the target at the vehicle's largest speeds, arriving exactly.
            Some((Target::Position(p), _)) => (p - self.pos) / dt,
            None => Vector3::zeros(),
        }
    }

    /// Flies from the last time to `t` (seconds since boot).
    pub fn advance(&mut self, t: f64) {
        while self.t < t {
            let dt = (t - self.t).min(defaults::SUBSTEP_S);
            self.substep(dt);
            self.t += dt;
        }
    }

    fn substep(&mut self, dt: f64) {
        let v = self.commanded_velocity(dt);
        let h = Vector3::new(v.x, v.y, 0.0).cap_magnitude(defaults::MAX_HORIZONTAL_MPS);
        let v = Vector3::new(
            h.x,
            h.y,
            v.z.clamp(-defaults::MAX_VERTICAL_MPS, defaults::MAX_VERTICAL_MPS),
        );
        // Yaw: toward the target at the yaw rate limit, or at the commanded rate.
        let max = self.cfg.max_yaw_rate_rad_s * dt;
        if self.armed && !self.on_ground {
            if let Some(y) = self.yaw_target {
                self.yaw = wrap_angle(self.yaw + wrap_angle(y - self.yaw).clamp(-max, max));
            } else if let Some(r) = self.yaw_rate {
                self.yaw = wrap_angle(self.yaw + (r * dt).clamp(-max, max));
            }
        }
        self.vel = v;
        if v == Vector3::zeros() {
            return;
        }
        let to = self.pos + v * dt;
        if let Some(z) = self.takeoff_to {
            // The take-off climbs from the ground it stands on: nothing to sweep.
            self.pos = to;
            if self.pos.z >= z - 1e-9 {
                self.pos.z = z;
                self.takeoff_to = None;
                self.target = None;
            }
            return;
        }
        let hit = self.collider.as_ref().and_then(|c| c.sweep(&self.pos, &to));
        if self.mode == Mode::Land {
            match hit {
                Some(h) => self.touch_down(h.position.z),
                None if self.collider.is_none() && to.z <= self.cfg.ground_z => {
                    self.touch_down(self.cfg.ground_z)
                }
                None => self.pos = to,
            }
            return;
        }
        match hit {
            Some(h) => {
                self.pos = h.position;
                self.crashed = Some(h.object());
                self.disarm();
            }
            None => self.pos = to,
        }
    }

    fn touch_down(&mut self, z: f64) {
        self.pos.z = z;
        self.on_ground = true;
        // ArduCopter's LAND disarms once it has landed.
        self.disarm();
    }

    /// A STATUSTEXT to say once after a crash (then cleared).
    pub fn take_crash_text(&mut self) -> Option<String> {
        self.crashed
            .as_ref()
            .filter(|_| !self.armed)
            .map(|o| format!("Crash: Disarming ({o})"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn copter() -> Copter {
        Copter::new(
            CopterConfig {
                x: 0.0,
                y: 0.0,
                ground_z: 0.0,
                yaw: 0.0,
                max_yaw_rate_rad_s: params::MAX_YAW_RATE_RAD_S,
                refuse_arming: None,
            },
            None,
        )
    }

    fn result(r: &[Reply]) -> MavResult {
        match r.last() {
            Some(Reply::Ack { result, .. }) => *result,
            other => panic!("no ack: {other:?}"),
        }
    }

    const ARM: [f32; 7] = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];

    fn takeoff(alt: f32) -> [f32; 7] {
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt]
    }

    fn velocity(n: f32, e: f32, yaw: f32) -> Setpoint {
        Setpoint {
            frame: FRAME_LOCAL_NED,
            type_mask: 0x09C7,
            vel: [n, e, 0.0],
            yaw,
            ..Default::default()
        }
    }

    fn airborne(alt: f32) -> Copter {
        let mut c = copter();
        assert_eq!(c.set_mode(true, 4), MavResult::MAV_RESULT_ACCEPTED);
        assert_eq!(
            result(&c.command(0.0, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM)),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(
            result(&c.command(0.0, MavCmd::MAV_CMD_NAV_TAKEOFF, takeoff(alt))),
            MavResult::MAV_RESULT_ACCEPTED
        );
        c.advance(30.0);
        assert!(
            (c.position().z - f64::from(alt)).abs() < 1e-9,
            "{:?}",
            c.position()
        );
        c
    }

    #[test]
    fn setpoints_before_guided_and_armed_are_dropped() {
        let mut c = copter();
        assert!(!c.setpoint(0.1, &velocity(1.0, 0.0, 0.0)));
        c.set_mode(true, 4);
        assert!(
            !c.setpoint(0.2, &velocity(1.0, 0.0, 0.0)),
            "GUIDED but disarmed"
        );
        c.command(0.3, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
        assert!(
            !c.setpoint(0.4, &velocity(1.0, 0.0, 0.0)),
            "armed on the ground"
        );
        c.advance(5.0);
        assert_eq!(c.position(), Point3::new(0.0, 0.0, 0.0));
        assert_eq!(c.setpoints_dropped, 3);
    }

    #[test]
    fn arming_twice_is_accepted_as_ardupilot_does() {
        let mut c = copter();
        c.set_mode(true, 4);
        for _ in 0..2 {
            assert_eq!(
                result(&c.command(0.0, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM)),
                MavResult::MAV_RESULT_ACCEPTED
            );
        }
        assert!(c.armed());
    }

    #[test]
    fn a_takeoff_while_flying_or_disarmed_fails() {
        let mut c = copter();
        c.set_mode(true, 4);
        assert_eq!(
            result(&c.command(0.0, MavCmd::MAV_CMD_NAV_TAKEOFF, takeoff(10.0))),
            MavResult::MAV_RESULT_FAILED
        );
        let mut c = airborne(10.0);
        assert_eq!(
            result(&c.command(31.0, MavCmd::MAV_CMD_NAV_TAKEOFF, takeoff(20.0))),
            MavResult::MAV_RESULT_FAILED
        );
    }

    #[test]
    fn a_failing_pre_arm_check_refuses_with_its_text() {
        let mut c = copter();
        c.cfg.refuse_arming = Some("Compass not calibrated".into());
        let r = c.command(0.0, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
        assert_eq!(result(&r), MavResult::MAV_RESULT_FAILED);
        assert!(
            matches!(&r[0], Reply::Text { text, .. } if text == "PreArm: Compass not calibrated")
        );
        assert!(!c.armed());
    }

    #[test]
    fn modes_need_the_custom_flag_and_a_known_number() {
        let mut c = copter();
        assert_eq!(c.set_mode(false, 4), MavResult::MAV_RESULT_UNSUPPORTED);
        assert_eq!(c.set_mode(true, 99), MavResult::MAV_RESULT_FAILED);
        assert_eq!(c.set_mode(true, 9), MavResult::MAV_RESULT_ACCEPTED);
        let r = c.command(0.0, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
        assert_eq!(
            result(&r),
            MavResult::MAV_RESULT_FAILED,
            "LAND is not armable"
        );
    }

    #[test]
    fn velocity_flies_exactly_and_stops_after_three_seconds() {
        let mut c = airborne(10.0);
        let t0 = c.time_s();
        assert!(c.setpoint(t0, &velocity(2.0, 0.0, 0.0)));
        c.advance(t0 + 1.0);
        assert!((c.position().y - 2.0).abs() < 1e-9, "{:?}", c.position());
        c.advance(t0 + 10.0);
        // Stopped 3 s after the setpoint (to a sub-step of the integration).
        assert!(
            (c.position().y - 6.0).abs() <= 2.0 * 2.0 * defaults::SUBSTEP_S + 1e-9,
            "{:?}",
            c.position()
        );
        assert!((c.position().z - 10.0).abs() < 1e-9);
    }

    #[test]
    fn yaw_slews_at_the_rate_limit() {
        let mut c = airborne(10.0);
        let t0 = c.time_s();
        c.setpoint(t0, &velocity(0.0, 0.0, 1.0));
        c.advance(t0 + 0.1);
        let want = params::MAX_YAW_RATE_RAD_S * 0.1;
        assert!((c.yaw() - want.min(1.0)).abs() < 1e-9, "{}", c.yaw());
        c.advance(t0 + 20.0);
        assert!((c.yaw() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn land_descends_and_disarms() {
        let mut c = airborne(5.0);
        let t0 = c.time_s();
        assert_eq!(
            result(&c.command(t0, MavCmd::MAV_CMD_NAV_LAND, [0.0; 7])),
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert_eq!(c.mode(), Mode::Land);
        c.advance(t0 + 5.0 / params::LANDING_DESCENT_MPS + 1.0);
        assert!(c.on_ground() && !c.armed(), "{:?}", c.position());
        assert!(c.position().z.abs() < 1e-9);
    }

    #[test]
    fn disarm_in_flight_needs_the_force_magic() {
        let mut c = airborne(5.0);
        let t = c.time_s();
        let r = c.command(t, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [0.0; 7]);
        assert_eq!(result(&r), MavResult::MAV_RESULT_FAILED);
        let r = c.command(
            t,
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [0.0, defaults::FORCE_DISARM_MAGIC, 0.0, 0.0, 0.0, 0.0, 0.0],
        );
        assert_eq!(result(&r), MavResult::MAV_RESULT_ACCEPTED);
    }
}
