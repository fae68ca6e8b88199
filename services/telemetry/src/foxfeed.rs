//! The Foxglove live feed: the fleet over the Foxglove WebSocket protocol, served by the
//! official `foxglove` SDK (`ws://HOST:8765` by default; open it in Foxglove with "Open
//! connection" → "Foxglove WebSocket").
//!
//! | topic | schema | what |
//! |---|---|---|
//! | `/routes` | `foxglove.SceneUpdate` | every route: its legs as a line, its waypoints as spheres, its name, the world's outline |
//! | `/fleet` | `foxglove.SceneUpdate` | every drone as an arrow along its heading, coloured by state, with its id |
//! | `/drone/<id>/pose` | `foxglove.PoseInFrame` (frame `world`) | the drone's latest pose, each tick it changed |
//! | `/drone/<id>/camera` | `foxglove.CompressedImage` (JPEG) | the drone's camera thumbnail (about 1 Hz) |
//! | `/drone/<id>/cross_track` | `skylane.CrossTrack` (JSON) | `cross_track_m` now, `mctd_m`, `mwmd_m`, `time_s`: plot `/drone/<id>/cross_track.cross_track_m` |
//!
//! Fed from the same ticks as the dashboard ([`crate::live::Delta`]); a channel only costs
//! anything while a Foxglove client subscribes to it.

use crate::defaults;
use crate::live::{Delta, LiveFlight, LiveModel, RouteShape};
use crate::thumbs::Thumbnails;
use foxglove::messages::{
    ArrowPrimitive, Color, CompressedImage, LinePrimitive, Point3, Pose, PoseInFrame, Quaternion,
    SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp, Vector3,
};
use foxglove::{Channel, Context, RawChannel, Schema, WebSocketServer, WebSocketServerHandle};
use skylane_dataset::msgs::{CAMERA_FRAME, WORLD_FRAME};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Topic of the routes' scene.
pub const TOPIC_ROUTES: &str = "/routes";
/// Topic of the fleet's scene (every drone as an arrow).
pub const TOPIC_FLEET: &str = "/fleet";

/// Topic of a drone's pose.
pub fn topic_pose(drone_id: &str) -> String {
    format!("/drone/{drone_id}/pose")
}
/// Topic of a drone's camera thumbnail.
pub fn topic_camera(drone_id: &str) -> String {
    format!("/drone/{drone_id}/camera")
}
/// Topic of a drone's cross-track number series.
pub fn topic_cross_track(drone_id: &str) -> String {
    format!("/drone/{drone_id}/cross_track")
}

const CROSS_TRACK_SCHEMA: &str = r#"{"title":"skylane.CrossTrack","type":"object","properties":{"drone_id":{"type":"string"},"flight_id":{"type":"string"},"time_s":{"type":"number"},"cross_track_m":{"type":"number"},"mctd_m":{"type":"number"},"mwmd_m":{"type":"number"},"state":{"type":"string"}}}"#;

/// Errors starting the feed.
#[derive(Debug, thiserror::Error)]
#[error("Foxglove feed on {addr}: {message}")]
pub struct FeedError {
    /// The address.
    pub addr: SocketAddr,
    /// What failed.
    pub message: String,
}

struct DroneChannels {
    pose: Channel<PoseInFrame>,
    camera: Channel<CompressedImage>,
    cross_track: Arc<RawChannel>,
}

/// Marks the routes' scene for sending when a client subscribes to it.
struct Listener(Arc<AtomicBool>);

impl foxglove::websocket::ServerListener for Listener {
    fn on_subscribe(
        &self,
        _client: foxglove::websocket::Client,
        channel: foxglove::websocket::ChannelView,
    ) {
        if channel.topic() == TOPIC_ROUTES || channel.topic() == TOPIC_FLEET {
            self.0.store(true, Ordering::Relaxed);
        }
    }
}

/// The running feed.
pub struct FoxgloveFeed {
    ctx: Arc<Context>,
    handle: Option<WebSocketServerHandle>,
    addr: SocketAddr,
    routes: Channel<SceneUpdate>,
    fleet: Channel<SceneUpdate>,
    drones: Mutex<HashMap<String, DroneChannels>>,
    resend: Arc<AtomicBool>,
    last_scene: Mutex<Option<Instant>>,
}

impl std::fmt::Debug for FoxgloveFeed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FoxgloveFeed")
            .field("addr", &self.addr)
            .finish_non_exhaustive()
    }
}

fn fox_time(unix_ms: u64) -> Timestamp {
    Timestamp::new(
        (unix_ms / 1000) as u32,
        ((unix_ms % 1000) * 1_000_000) as u32,
    )
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

/// The colour of a state, as on the dashboard.
pub fn state_color(state: &str) -> Color {
    match state {
        "flying" => rgba(0.13, 0.59, 0.95, 1.0),
        "failsafe" | "landing" => rgba(1.0, 0.6, 0.0, 1.0),
        "landed_failsafe" => rgba(0.55, 0.35, 0.1, 1.0),
        "crashed" => rgba(0.9, 0.1, 0.1, 1.0),
        "done" => rgba(0.2, 0.7, 0.3, 1.0),
        _ => rgba(0.5, 0.5, 0.5, 1.0),
    }
}

/// A drone pose (x east, y north, yaw clockwise from +y) as a Foxglove pose.
fn fox_pose(x: f64, y: f64, z: f64, yaw: f64) -> Pose {
    let q = skylane_core::Pose::new(x, y, z, yaw).orientation();
    Pose {
        position: Some(Vector3 { x, y, z }),
        orientation: Some(Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }),
    }
}

fn point(x: f64, y: f64, z: f64) -> Point3 {
    Point3 { x, y, z }
}

/// The scene entity of one route.
pub fn route_entity(r: &RouteShape, now_ms: u64) -> SceneEntity {
    let z = skylane_core::params::ALTITUDE_M;
    let [[x0, y0], [x1, y1]] = r.world_bounds;
    let mut lines = vec![LinePrimitive {
        r#type: foxglove::messages::line_primitive::Type::LineStrip as i32,
        thickness: 3.0,
        scale_invariant: true,
        points: r.waypoints.iter().map(|w| point(w[0], w[1], z)).collect(),
        color: Some(rgba(0.9, 0.2, 0.2, 1.0)),
        ..Default::default()
    }];
    if r.known {
        lines.push(LinePrimitive {
            r#type: foxglove::messages::line_primitive::Type::LineLoop as i32,
            thickness: 1.0,
            scale_invariant: true,
            points: vec![
                point(x0, y0, 0.0),
                point(x1, y0, 0.0),
                point(x1, y1, 0.0),
                point(x0, y1, 0.0),
            ],
            color: Some(rgba(0.6, 0.6, 0.6, 1.0)),
            ..Default::default()
        });
    }
    SceneEntity {
        timestamp: Some(fox_time(now_ms)),
        frame_id: WORLD_FRAME.to_string(),
        id: format!("route/{}", r.name),
        lines,
        spheres: r
            .waypoints
            .iter()
            .map(|w| SpherePrimitive {
                pose: Some(fox_pose(w[0], w[1], z, 0.0)),
                size: Some(Vector3 {
                    x: 0.8,
                    y: 0.8,
                    z: 0.8,
                }),
                color: Some(rgba(0.9, 0.2, 0.2, 0.9)),
            })
            .collect(),
        texts: r
            .waypoints
            .first()
            .map(|w| TextPrimitive {
                pose: Some(fox_pose(w[0], w[1], z + 1.5, 0.0)),
                billboard: true,
                font_size: 14.0,
                scale_invariant: true,
                color: Some(rgba(1.0, 1.0, 1.0, 1.0)),
                text: format!("route {} ({} world, seed {})", r.name, r.world, r.seed),
            })
            .into_iter()
            .collect(),
        ..Default::default()
    }
}

/// The scene entity of one drone (an arrow along its heading and its id).
pub fn drone_entity(f: &LiveFlight, now_ms: u64) -> Option<SceneEntity> {
    let p = f.pose?;
    Some(SceneEntity {
        timestamp: Some(fox_time(now_ms)),
        frame_id: WORLD_FRAME.to_string(),
        id: format!("drone/{}", f.drone_id),
        arrows: vec![ArrowPrimitive {
            // The arrow points along the pose's +x; the drone's forward is its heading.
            pose: Some(fox_pose(
                p[0],
                p[1],
                p[2],
                p[3] - std::f64::consts::FRAC_PI_2,
            )),
            shaft_length: 1.2,
            shaft_diameter: 0.25,
            head_length: 0.6,
            head_diameter: 0.6,
            color: Some(state_color(f.state)),
        }],
        texts: vec![TextPrimitive {
            pose: Some(fox_pose(p[0], p[1], p[2] + 1.2, 0.0)),
            billboard: true,
            font_size: 12.0,
            scale_invariant: true,
            color: Some(state_color(f.state)),
            text: format!("{} {}", f.drone_id, f.state),
        }],
        ..Default::default()
    })
}

impl FoxgloveFeed {
    /// Starts the WebSocket server on `addr` (port 0: any free port).
    pub async fn start(addr: SocketAddr) -> Result<Self, FeedError> {
        let ctx = Context::new();
        let resend = Arc::new(AtomicBool::new(true));
        let handle = WebSocketServer::new()
            .context(&ctx)
            .name("skylane fleet")
            .bind(addr.ip().to_string(), addr.port())
            .message_backlog_size(defaults::FOXGLOVE_BACKLOG)
            .listener(Arc::new(Listener(resend.clone())))
            .start()
            .await
            .map_err(|e| FeedError {
                addr,
                message: e.to_string(),
            })?;
        let bound = SocketAddr::new(addr.ip(), handle.port());
        Ok(Self {
            routes: ctx.channel_builder(TOPIC_ROUTES).build(),
            fleet: ctx.channel_builder(TOPIC_FLEET).build(),
            ctx,
            handle: Some(handle),
            addr: bound,
            drones: Mutex::new(HashMap::new()),
            resend,
            last_scene: Mutex::new(None),
        })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `ws://HOST:PORT`.
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }

    fn with_drone<R>(&self, id: &str, f: impl FnOnce(&DroneChannels) -> R) -> Option<R> {
        let mut g = self.drones.lock().unwrap_or_else(|p| p.into_inner());
        if !g.contains_key(id) {
            let cross_track = self
                .ctx
                .channel_builder(topic_cross_track(id))
                .message_encoding("json")
                .schema(Schema::new(
                    "skylane.CrossTrack",
                    "jsonschema",
                    CROSS_TRACK_SCHEMA.as_bytes(),
                ))
                .build_raw()
                .map_err(|e| tracing::warn!(drone = id, "Foxglove channel: {e}"))
                .ok()?;
            g.insert(
                id.to_string(),
                DroneChannels {
                    pose: self.ctx.channel_builder(topic_pose(id)).build(),
                    camera: self.ctx.channel_builder(topic_camera(id)).build(),
                    cross_track,
                },
            );
        }
        g.get(id).map(f)
    }

    /// Logs one tick: the changed drones' poses, cross-track and scene, new thumbnails, and
    /// the routes' scene when it changed, was subscribed to, or every
    /// [`defaults::FOXGLOVE_SCENE_EVERY`].
    pub fn publish(&self, d: &Delta, model: &LiveModel, thumbs: &Thumbnails) {
        let now = d.now_ms;
        let resend = self.resend.swap(false, Ordering::Relaxed);
        for f in &d.flights {
            let Some(p) = f.pose else { continue };
            self.with_drone(&f.drone_id, |ch| {
                if ch.pose.has_sinks() {
                    ch.pose.log(&PoseInFrame {
                        timestamp: Some(fox_time(now)),
                        frame_id: WORLD_FRAME.to_string(),
                        pose: Some(fox_pose(p[0], p[1], p[2], p[3])),
                    });
                }
                if ch.cross_track.has_sinks() {
                    let v = serde_json::json!({
                        "drone_id": f.drone_id,
                        "flight_id": f.flight_id,
                        "time_s": f.time_s,
                        "cross_track_m": f.cross_track_m,
                        "mctd_m": f.mctd_m,
                        "mwmd_m": f.mwmd_m,
                        "state": f.state,
                    });
                    ch.cross_track.log(v.to_string().as_bytes());
                }
            });
        }
        if self.fleet.has_sinks() {
            let entities: Vec<SceneEntity> = if resend {
                model
                    .flights()
                    .filter_map(|f| drone_entity(f, now))
                    .collect()
            } else {
                d.flights
                    .iter()
                    .filter_map(|f| drone_entity(f, now))
                    .collect()
            };
            if !entities.is_empty() {
                self.fleet.log(&SceneUpdate {
                    deletions: vec![],
                    entities,
                });
            }
        }
        for drone in d.thumbnails.keys() {
            let Some(t) = thumbs.get(drone) else { continue };
            self.with_drone(drone, |ch| {
                if ch.camera.has_sinks() {
                    ch.camera.log(&CompressedImage {
                        timestamp: Some(fox_time(t.arrival_ms)),
                        frame_id: CAMERA_FRAME.to_string(),
                        data: foxglove::bytes::Bytes::copy_from_slice(&t.jpeg),
                        format: "jpeg".to_string(),
                    });
                }
            });
        }
        let mut last = self.last_scene.lock().unwrap_or_else(|p| p.into_inner());
        let due = last.is_none_or(|t| t.elapsed() >= defaults::FOXGLOVE_SCENE_EVERY);
        if self.routes.has_sinks() && (due || !d.routes.is_empty() || resend) {
            self.routes.log(&SceneUpdate {
                deletions: vec![],
                entities: model.routes().map(|r| route_entity(r, now)).collect(),
            });
            *last = Some(Instant::now());
        }
    }

    /// Stops the server.
    pub fn stop(mut self) {
        if let Some(h) = self.handle.take() {
            drop(h.stop());
        }
    }
}
