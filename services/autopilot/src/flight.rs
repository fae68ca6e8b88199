//! The route flown over MAVLink: take-off in GUIDED, one velocity + yaw setpoint per step,
//! the failsafe's hold, and the landing.
//!
//! ## Setpoints
//! Each [`Motion::step`] turns the heading by the model's relative yaw (clamped to the
//! airframe's yaw rate times the step, as the simulator does) and sends
//! SET_POSITION_TARGET_LOCAL_NED in `MAV_FRAME_LOCAL_NED` with type mask
//! [`defaults::VELOCITY_YAW_MASK`]: velocity north/east at the route's speed along the new
//! heading, a vertical velocity that holds the route's altitude, and the heading as the yaw
//! target. ArduPilot stops a vehicle whose velocity setpoint is 3 s old, so the setpoint is
//! renewed every step, the failsafe's hold included.
//!
//! ## Pacing
//! - [`Pacing::RealTime`]: the controller's real-time clock already waits out each step;
//!   the setpoint goes out and the step returns the newest estimate at once.
//! - [`Pacing::StopAndGo`]: for the lock-step clock. A step is one position target instead
//!   of a velocity: one step's length (speed x step) ahead of the vehicle's estimate along
//!   the new heading, at the route's altitude, with the heading as the yaw target
//!   (`MAV_FRAME_LOCAL_OFFSET_NED`, type mask [`defaults::POSITION_YAW_MASK`]); the step
//!   returns once the estimate shows the vehicle there, facing the heading and holding. The
//!   vehicle waits at the target while the model answers the next frame. Every step is
//!   then the simulator's own step length whatever the delays on the way (a timed velocity
//!   followed by a hold gave steps of 0.224-0.2765 m for 0.25 m, as the hold reached the
//!   vehicle after a delay that varied); on a real airframe it is a slow, jerky flight,
//!   which is why real airframes fly the real-time clock.

use crate::defaults;
use crate::geo::{pose_from_global, pose_from_ned, PoseSource};
use crate::link::{Link, LinkState};
use crate::AutopilotError;
use mavlink::dialects::ardupilotmega as ap;
use skylane_core::{heading_vector, wrap_angle, Pose, Route};
use skylane_flight::{Contact, Motion, Moved, PlatformError};
use std::time::{Duration, Instant};

/// How a step uses wall time (see the module's documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// The controller paces; steps return at once.
    RealTime,
    /// Each step flies one step of wall time, then holds until the next.
    StopAndGo,
}

/// What is flown.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightSettings {
    /// Height in the route's frame, metres (the route's).
    pub altitude_m: f64,
    /// Forward speed, m/s (the route's).
    pub speed_mps: f64,
    /// Largest yaw rate, rad/s (the simulator's; a step's turn is clamped to it).
    pub max_yaw_rate_rad_s: f64,
    /// Where the pose comes from.
    pub pose: PoseSource,
    /// How steps use wall time.
    pub pacing: Pacing,
}

impl FlightSettings {
    /// The route's flight: its altitude and speed, the simulator's yaw rate limit.
    pub fn for_route(route: &Route, pose: PoseSource, pacing: Pacing) -> Self {
        Self {
            altitude_m: route.altitude_m,
            speed_mps: route.speed_mps,
            max_yaw_rate_rad_s: skylane_core::params::MAX_YAW_RATE_RAD_S,
            pose,
            pacing,
        }
    }
}

/// The airframe behind MAVLink, after take-off.
#[derive(Debug)]
pub struct MavlinkFlight {
    link: Link,
    cfg: FlightSettings,
    heading: f64,
    landing: bool,
    setpoints: u64,
    last_setpoint_at: Option<Instant>,
}

fn motion_err(e: impl std::fmt::Display) -> PlatformError {
    PlatformError::Motion(e.to_string())
}

/// The pose of the newest estimate in `st`, if there is one.
pub fn pose_of(st: &LinkState, source: &PoseSource) -> Option<Pose> {
    match source {
        PoseSource::LocalNed => {
            let l = st.local?;
            let yaw = st.yaw.map(|y| y.0)?;
            Some(pose_from_ned(l.ned[0], l.ned[1], l.ned[2], yaw))
        }
        PoseSource::Global(o) => {
            let g = st.global?;
            Some(pose_from_global(
                o, g.lat_e7, g.lon_e7, g.alt_mm, g.hdg_cdeg,
            ))
        }
    }
}

impl MavlinkFlight {
    /// Takes off: waits for the autopilot's HEARTBEAT and estimate, sets GUIDED, arms,
    /// sends MAV_CMD_NAV_TAKEOFF to the route's altitude (relative to where the vehicle
    /// stands) and waits until it is reached. A refusal (e.g. a pre-arm check) is an error
    /// naming the command, the MAV_RESULT and the autopilot's STATUSTEXT.
    pub fn take_off(link: Link, cfg: FlightSettings) -> Result<Self, AutopilotError> {
        link.wait_heartbeat(defaults::FIRST_HEARTBEAT_TIMEOUT)?;
        let start = link
            .wait_for(defaults::STATE_TIMEOUT, |st| pose_of(st, &cfg.pose))
            .ok_or_else(|| {
                AutopilotError::Timeout(format!(
                    "no position estimate ({}) from the autopilot within {:?}",
                    match cfg.pose {
                        PoseSource::LocalNed => "LOCAL_POSITION_NED + ATTITUDE",
                        PoseSource::Global(_) => "GLOBAL_POSITION_INT",
                    },
                    defaults::STATE_TIMEOUT
                ))
            })?;
        tracing::info!(
            x = start.x,
            y = start.y,
            z = start.z,
            yaw = start.yaw,
            "autopilot: vehicle found"
        );
        link.set_mode(defaults::COPTER_MODE_GUIDED, "GUIDED")?;
        link.command_accepted(
            "arming (MAV_CMD_COMPONENT_ARM_DISARM)",
            ap::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )?;
        link.wait_for(defaults::STATE_TIMEOUT, |st| st.armed.then_some(()))
            .ok_or_else(|| {
                AutopilotError::Timeout(
                    "the vehicle accepted arming but its HEARTBEAT does not show it armed".into(),
                )
            })?;
        let climb = cfg.altitude_m - start.z;
        if climb > defaults::TAKEOFF_TOLERANCE_M {
            link.command_accepted(
                "take-off (MAV_CMD_NAV_TAKEOFF)",
                ap::MavCmd::MAV_CMD_NAV_TAKEOFF,
                [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, climb as f32],
            )?;
            link.wait_for(defaults::TAKEOFF_TIMEOUT, |st| {
                pose_of(st, &cfg.pose)
                    .filter(|p| (p.z - cfg.altitude_m).abs() <= defaults::TAKEOFF_TOLERANCE_M)
            })
            .ok_or_else(|| {
                AutopilotError::Timeout(format!(
                    "take-off to {:.1} m not reached within {:?}",
                    cfg.altitude_m,
                    defaults::TAKEOFF_TIMEOUT
                ))
            })?;
        }
        let heading = start.yaw;
        tracing::info!(altitude_m = cfg.altitude_m, "autopilot: airborne in GUIDED");
        Ok(Self {
            link,
            cfg,
            heading,
            landing: false,
            setpoints: 0,
            last_setpoint_at: None,
        })
    }

    /// The link (its monitor, its state).
    pub fn link(&self) -> &Link {
        &self.link
    }

    /// The commanded heading, radians clockwise from north.
    pub fn heading(&self) -> f64 {
        self.heading
    }

    /// Setpoints sent so far.
    pub fn setpoints(&self) -> u64 {
        self.setpoints
    }

    /// When the last setpoint went out (the bench's frame → setpoint latency ends here).
    pub fn last_setpoint_at(&self) -> Option<Instant> {
        self.last_setpoint_at
    }

    fn estimate(&self) -> Option<Pose> {
        pose_of(&self.link.state(), &self.cfg.pose)
    }

    fn setpoint(&mut self, speed: f64) -> Result<(), PlatformError> {
        let st = self.link.state();
        let (sys, comp) = st.target.unwrap_or((1, 1));
        let up = pose_of(&st, &self.cfg.pose).map_or(self.cfg.altitude_m, |p| p.z);
        let climb = ((self.cfg.altitude_m - up) * defaults::ALTITUDE_GAIN_PER_S)
            .clamp(-defaults::MAX_CLIMB_MPS, defaults::MAX_CLIMB_MPS);
        let v = heading_vector(self.heading) * speed;
        let msg =
            ap::MavMessage::SET_POSITION_TARGET_LOCAL_NED(ap::SET_POSITION_TARGET_LOCAL_NED_DATA {
                time_boot_ms: 0,
                target_system: sys,
                target_component: comp,
                coordinate_frame: ap::MavFrame::MAV_FRAME_LOCAL_NED,
                type_mask: ap::PositionTargetTypemask::from_bits_truncate(
                    defaults::VELOCITY_YAW_MASK,
                ),
                // North, east, down.
                vx: v.y as f32,
                vy: v.x as f32,
                vz: -climb as f32,
                yaw: self.heading as f32,
                ..Default::default()
            });
        self.link
            .send("SET_POSITION_TARGET_LOCAL_NED", &msg)
            .map_err(motion_err)?;
        self.setpoints += 1;
        self.last_setpoint_at = Some(Instant::now());
        Ok(())
    }

    /// Stop-and-go: one position target a step's length ahead along the heading (see the
    /// module's documentation), then waits for an estimate that shows the vehicle there,
    /// facing the heading and holding.
    fn step_to(&mut self, dt_s: f64) -> Result<(), PlatformError> {
        let st = self.link.state();
        let (sys, comp) = st.target.unwrap_or((1, 1));
        let here = pose_of(&st, &self.cfg.pose)
            .ok_or_else(|| motion_err("no position estimate from the autopilot"))?;
        let d = heading_vector(self.heading) * (self.cfg.speed_mps * dt_s);
        let (tx, ty) = (here.x + d.x, here.y + d.y);
        let msg =
            ap::MavMessage::SET_POSITION_TARGET_LOCAL_NED(ap::SET_POSITION_TARGET_LOCAL_NED_DATA {
                time_boot_ms: 0,
                target_system: sys,
                target_component: comp,
                coordinate_frame: ap::MavFrame::MAV_FRAME_LOCAL_OFFSET_NED,
                type_mask: ap::PositionTargetTypemask::from_bits_truncate(
                    defaults::POSITION_YAW_MASK,
                ),
                // Offsets north, east, down from where the vehicle is.
                x: d.y as f32,
                y: d.x as f32,
                z: -(self.cfg.altitude_m - here.z) as f32,
                yaw: self.heading as f32,
                ..Default::default()
            });
        let sent = Instant::now();
        self.link
            .send("SET_POSITION_TARGET_LOCAL_NED", &msg)
            .map_err(motion_err)?;
        self.setpoints += 1;
        self.last_setpoint_at = Some(sent);
        let heading = self.heading;
        let source = self.cfg.pose;
        let wait = Duration::from_secs_f64(dt_s) + defaults::STEP_REACH_MARGIN;
        let there = self.link.wait_for(wait, |st| {
            let fresh = match source {
                PoseSource::LocalNed => st.local.is_some_and(|l| {
                    l.at > sent && l.vel[0].hypot(l.vel[1]) < defaults::HOLD_SPEED_MPS
                }),
                PoseSource::Global(_) => st.global.is_some_and(|g| g.at > sent),
            } && st.yaw.is_some_and(|y| y.1 > sent);
            pose_of(st, &source)
                .filter(|p| {
                    fresh
                        && (p.x - tx).hypot(p.y - ty) <= defaults::STEP_REACHED_M
                        && wrap_angle(p.yaw - heading).abs() <= defaults::STEP_YAW_REACHED_RAD
                })
                .map(|_| ())
        });
        if there.is_none() {
            tracing::debug!(
                "no estimate showing the step's target reached within {:?}",
                wait
            );
        }
        Ok(())
    }

    /// Where the vehicle is now, or a contact if it disarmed in flight (ArduPilot's crash
    /// check disarms a vehicle that hit something: "Crash: Disarming").
    fn moved(&self) -> Result<Moved, PlatformError> {
        let st = self.link.state();
        let pose = pose_of(&st, &self.cfg.pose)
            .ok_or_else(|| motion_err("no position estimate from the autopilot"))?;
        if !st.armed && !self.landing && self.link.monitor().fault().is_none() {
            let text = st.last_text().to_string();
            return Ok(Moved {
                pose,
                contact: Some(Contact {
                    object: if text.is_empty() {
                        "the vehicle disarmed in flight".into()
                    } else {
                        text
                    },
                    position: nalgebra::Point3::new(pose.x, pose.y, pose.z),
                    fraction: 1.0,
                }),
                landed: false,
            });
        }
        Ok(Moved::clear(pose))
    }

    fn wait_step(&self, since: Instant, dt_s: f64) {
        let until = since + Duration::from_secs_f64(dt_s);
        let left = until.saturating_duration_since(Instant::now());
        std::thread::sleep(left);
    }

    /// Lands (MAV_CMD_NAV_LAND) and waits until the vehicle is down and disarmed: the
    /// route's end.
    pub fn land(&mut self) -> Result<(), AutopilotError> {
        self.landing = true;
        self.link.command_accepted(
            "landing (MAV_CMD_NAV_LAND)",
            ap::MavCmd::MAV_CMD_NAV_LAND,
            [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, 0.0],
        )?;
        self.link
            .wait_for(defaults::LAND_TIMEOUT, |st| (!st.armed).then_some(()))
            .ok_or_else(|| {
                AutopilotError::Timeout(format!(
                    "the vehicle did not land and disarm within {:?}",
                    defaults::LAND_TIMEOUT
                ))
            })
    }
}

impl Motion for MavlinkFlight {
    fn pose(&self) -> Pose {
        self.estimate()
            .unwrap_or_else(|| Pose::new(f64::NAN, f64::NAN, self.cfg.altitude_m, self.heading))
    }

    fn step(&mut self, yaw_rad: f64, dt_s: f64) -> Result<Moved, PlatformError> {
        let max = self.cfg.max_yaw_rate_rad_s * dt_s;
        let turn = if yaw_rad.is_finite() {
            wrap_angle(yaw_rad).clamp(-max, max)
        } else {
            0.0
        };
        self.heading = wrap_angle(self.heading + turn);
        match self.cfg.pacing {
            Pacing::RealTime => self.setpoint(self.cfg.speed_mps)?,
            Pacing::StopAndGo => self.step_to(dt_s)?,
        }
        self.moved()
    }

    fn hover(&mut self, dt_s: f64) -> Result<Moved, PlatformError> {
        let t0 = Instant::now();
        // The hold is renewed each step; a lost link just drops it (the vehicle's own
        // failsafe takes over there).
        if let Err(e) = self.setpoint(0.0) {
            tracing::debug!(error = %e, "hold not sent");
        }
        if self.cfg.pacing == Pacing::StopAndGo {
            self.wait_step(t0, dt_s);
        }
        match self.moved() {
            Ok(m) => Ok(Moved { contact: None, ..m }),
            Err(e) => Err(e),
        }
    }

    fn descend(&mut self, dt_s: f64) -> Result<Moved, PlatformError> {
        let t0 = Instant::now();
        if !self.landing {
            self.landing = true;
            let (sys, comp) = self.link.state().target.unwrap_or((1, 1));
            // Fire and forget: the ack is not waited for inside a step (a lost link would
            // stall the loop); the HEARTBEAT's mode and armed state say what happened.
            self.link
                .send(
                    "COMMAND_LONG NAV_LAND",
                    &ap::MavMessage::COMMAND_LONG(ap::COMMAND_LONG_DATA {
                        param1: 0.0,
                        param2: 0.0,
                        param3: 0.0,
                        param4: f32::NAN,
                        param5: f32::NAN,
                        param6: f32::NAN,
                        param7: 0.0,
                        command: ap::MavCmd::MAV_CMD_NAV_LAND,
                        target_system: sys,
                        target_component: comp,
                        confirmation: 0,
                    }),
                )
                .map_err(motion_err)?;
            tracing::warn!("failsafe: MAV_CMD_NAV_LAND sent");
        } else if self.link.state().custom_mode != defaults::COPTER_MODE_LAND
            && self.link.monitor().fault().is_none()
        {
            // Sent while the link was down: send it again.
            self.landing = false;
            return self.descend(dt_s);
        }
        self.wait_step(t0, dt_s);
        let st = self.link.state();
        let pose = self.pose();
        Ok(Moved {
            pose,
            contact: None,
            landed: !st.armed && st.last_heartbeat.is_some_and(|t| t >= t0),
        })
    }
}
