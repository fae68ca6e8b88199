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
//!
//! ## Who may connect
//!
//! A WebSocket is not bound by the browser's same-origin rule: any page the operator opens
//! could read the fleet from `ws://127.0.0.1:8765`. So the feed's address is a **door**
//! ([`FeedConfig`]) in front of the SDK's server:
//! - loopback by default; any other address needs a token (`--foxglove-token-file`, the
//!   dashboard's rule), presented as `Authorization: Bearer TOKEN` or `?token=TOKEN` in the
//!   URL (what Foxglove's "Open connection" dialog can carry); without a token the request
//!   must name a loopback `Host` (no DNS rebinding);
//! - the upgrade's `Origin` must be absent (a native client) or one of an allow-list
//!   ([`defaults::FOXGLOVE_ORIGINS`], `--foxglove-origin`): a page elsewhere gets 403;
//! - at most [`defaults::FOXGLOVE_MAX_CLIENTS`] clients (503 past it), each upgrade request
//!   read within [`defaults::FOXGLOVE_HANDSHAKE_TIMEOUT`] and
//!   [`defaults::FOXGLOVE_MAX_REQUEST_HEAD`] bytes; each client's backlog is bounded by the
//!   SDK ([`defaults::FOXGLOVE_BACKLOG`]).
//!
//! Why a door in front and not a check inside: the `foxglove` SDK (0.30) binds its own
//! listener and completes the WebSocket handshake itself (`websocket/handshake.rs` looks at
//! `sec-websocket-protocol` only); it offers no hook on the upgrade request — its
//! `ServerListener` hears of a client only after the handshake and cannot refuse it, and its
//! channel filters do not know the client. So the door reads the upgrade request, decides,
//! and only then passes the connection, bytes untouched, to the SDK's server. That server
//! listens on loopback with TLS under a certificate made at start and known only to the door
//! (the door trusts exactly that certificate): a page that finds its port cannot complete a
//! TLS handshake a browser would accept, so the door is the only way in.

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
use std::net::{Ipv4Addr, SocketAddr};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use subtle::ConstantTimeEq;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::Semaphore;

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

/// Where the feed listens and whom it lets in.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FeedConfig {
    /// Address (port 0: any free port).
    pub addr: SocketAddr,
    /// The token every client must present, if any (required off loopback).
    pub token: Option<String>,
    /// Origins (`scheme://host[:port]`, lower case) whose pages may connect; a request
    /// without `Origin` (a native client) always may.
    pub origins: Vec<String>,
    /// Most clients at once.
    pub max_clients: usize,
}

impl FeedConfig {
    /// The feed on `addr` with the token in `token_file` (read as the dashboard reads its
    /// own: [`crate::http::read_token`]), the default origins plus `extra_origins`, and at
    /// most `max_clients` clients. A non-loopback address needs a token.
    pub fn new(
        addr: SocketAddr,
        token_file: Option<&std::path::Path>,
        extra_origins: &[String],
        max_clients: usize,
    ) -> Result<Self, FeedError> {
        let bad = |message: String| FeedError { addr, message };
        let token = token_file
            .map(crate::http::read_token)
            .transpose()
            .map_err(|e| bad(e.to_string()))?;
        if token.is_none() && !addr.ip().is_loopback() {
            return Err(bad("reachable from other machines: give it a token with --foxglove-token-file (or bind it to 127.0.0.1)".into()));
        }
        if max_clients == 0 {
            return Err(bad("--foxglove-max-clients must be at least 1".into()));
        }
        let mut origins: Vec<String> = defaults::FOXGLOVE_ORIGINS
            .iter()
            .map(|o| o.to_string())
            .collect();
        for o in extra_origins {
            let norm = o.trim().trim_end_matches('/').to_ascii_lowercase();
            if !(norm.starts_with("https://")
                || norm.starts_with("http://")
                || norm.starts_with("file://"))
                || norm.contains(char::is_whitespace)
            {
                return Err(bad(format!(
                    "--foxglove-origin {o:?}: expected an origin like https://host[:port]"
                )));
            }
            origins.push(norm);
        }
        Ok(Self {
            addr,
            token,
            origins,
            max_clients,
        })
    }

    /// The feed on loopback `addr` with the defaults (no token, the default origins,
    /// [`defaults::FOXGLOVE_MAX_CLIENTS`]).
    pub fn loopback(addr: SocketAddr) -> Result<Self, FeedError> {
        Self::new(addr, None, &[], defaults::FOXGLOVE_MAX_CLIENTS)
    }
}

/// Why the door refused an upgrade request (the HTTP answer it got).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    /// Not an HTTP request, or too long.
    #[error("400 not a WebSocket upgrade request")]
    BadRequest,
    /// A page of an origin not on the allow-list.
    #[error("403 origin {0:?} may not open the feed")]
    Origin(String),
    /// No token, or the wrong one.
    #[error("401 token required or refused")]
    Token,
    /// Without a token, a `Host` that is not loopback (DNS rebinding).
    #[error("421 the feed answers requests to a loopback address only")]
    Host,
    /// The feed has its most clients.
    #[error("503 too many Foxglove clients")]
    Full,
}

impl Refusal {
    /// The HTTP response sent before closing.
    pub fn response(&self) -> String {
        let (code, reason, body) = match self {
            Refusal::BadRequest => (
                400,
                "Bad Request",
                "not a WebSocket upgrade request".to_string(),
            ),
            Refusal::Origin(o) => (
                403,
                "Forbidden",
                format!("pages of {o} may not open this feed"),
            ),
            Refusal::Token => (
                401,
                "Unauthorized",
                "token required: connect to ws://HOST:PORT/?token=TOKEN".to_string(),
            ),
            Refusal::Host => (
                421,
                "Misdirected Request",
                "this feed answers requests to a loopback address only".to_string(),
            ),
            Refusal::Full => (
                503,
                "Service Unavailable",
                "too many Foxglove clients".to_string(),
            ),
        };
        format!(
            "HTTP/1.1 {code} {reason}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        )
    }
}

/// The request line's target and the headers the door looks at.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct UpgradeRequest {
    /// The request target (`/?token=…`).
    pub target: String,
    /// `Origin`, if sent.
    pub origin: Option<String>,
    /// `Host`.
    pub host: String,
    /// `Authorization`, if sent.
    pub authorization: Option<String>,
}

/// Parses a complete request head (ending with an empty line). `None`: not HTTP.
pub fn parse_upgrade(head: &[u8]) -> Option<UpgradeRequest> {
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut req = httparse::Request::new(&mut headers);
    match req.parse(head) {
        Ok(httparse::Status::Complete(_)) => {}
        _ => return None,
    }
    if req.method != Some("GET") {
        return None;
    }
    let mut out = UpgradeRequest {
        target: req.path?.to_string(),
        ..Default::default()
    };
    for h in req.headers.iter() {
        let v = std::str::from_utf8(h.value).ok()?.trim().to_string();
        if h.name.eq_ignore_ascii_case("origin") {
            // Two Origin headers: a request no browser sends.
            if out.origin.replace(v).is_some() {
                return None;
            }
        } else if h.name.eq_ignore_ascii_case("host") {
            out.host = v;
        } else if h.name.eq_ignore_ascii_case("authorization") {
            out.authorization = Some(v);
        }
    }
    Some(out)
}

/// Whether `req` may pass the door of `cfg` (the client cap is counted by the door).
pub fn admit(req: &UpgradeRequest, cfg: &FeedConfig) -> Result<(), Refusal> {
    if let Some(o) = &req.origin {
        let norm = o.trim_end_matches('/').to_ascii_lowercase();
        if !cfg.origins.contains(&norm) {
            return Err(Refusal::Origin(o.clone()));
        }
    }
    match &cfg.token {
        None => {
            if !crate::http::loopback_host(&req.host) {
                return Err(Refusal::Host);
            }
        }
        Some(want) => {
            let bearer = req
                .authorization
                .as_deref()
                .and_then(|a| a.strip_prefix("Bearer "))
                .map(str::trim);
            let query = req
                .target
                .split_once('?')
                .and_then(|(_, q)| q.split('&').find_map(|p| p.strip_prefix("token=")));
            let ok = bearer
                .or(query)
                .is_some_and(|t| bool::from(t.as_bytes().ct_eq(want.as_bytes())));
            if !ok {
                return Err(Refusal::Token);
            }
        }
    }
    Ok(())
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
    door: Option<tokio::task::JoinHandle<()>>,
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

/// The SDK server's TLS identity (a fresh self-signed certificate for `localhost`) and the
/// door's client configuration that trusts exactly it.
fn inner_tls(
    addr: SocketAddr,
) -> Result<(foxglove::websocket::TlsIdentity, rustls::ClientConfig), FeedError> {
    let bad = |m: String| FeedError { addr, message: m };
    let key = rcgen::KeyPair::generate_for(&rcgen::PKCS_ECDSA_P256_SHA256)
        .map_err(|e| bad(format!("inner certificate: {e}")))?;
    let params = rcgen::CertificateParams::new(vec!["localhost".to_string()])
        .map_err(|e| bad(format!("inner certificate: {e}")))?;
    let cert = params
        .self_signed(&key)
        .map_err(|e| bad(format!("inner certificate: {e}")))?;
    let mut roots = rustls::RootCertStore::empty();
    roots
        .add(cert.der().clone())
        .map_err(|e| bad(format!("inner certificate: {e}")))?;
    let client = rustls::ClientConfig::builder_with_provider(crate::http::crypto_provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| bad(format!("inner TLS: {e}")))?
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok((
        foxglove::websocket::TlsIdentity {
            cert: cert.pem().into_bytes(),
            key: key.serialize_pem().into_bytes(),
        },
        client,
    ))
}

/// What every door task shares.
struct Door {
    cfg: FeedConfig,
    inner: SocketAddr,
    tls: tokio_rustls::TlsConnector,
    clients: Arc<Semaphore>,
    pending: Arc<Semaphore>,
}

/// Reads a request head: up to the empty line, at most
/// [`defaults::FOXGLOVE_MAX_REQUEST_HEAD`] bytes. Returns the bytes read (the head and
/// anything after it) and the head's length.
async fn read_head(s: &mut tokio::net::TcpStream) -> Option<(Vec<u8>, usize)> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let n = s.read(&mut chunk).await.ok()?;
        if n == 0 {
            return None;
        }
        let from = buf.len().saturating_sub(3);
        buf.extend_from_slice(chunk.get(..n)?);
        if let Some(i) = buf.get(from..)?.windows(4).position(|w| w == b"\r\n\r\n") {
            return Some((buf, from + i + 4));
        }
        if buf.len() > defaults::FOXGLOVE_MAX_REQUEST_HEAD {
            return None;
        }
    }
}

async fn refuse(mut s: tokio::net::TcpStream, why: &Refusal, peer: SocketAddr) {
    tracing::info!(%peer, "Foxglove feed refused a client: {why}");
    let _ = s.write_all(why.response().as_bytes()).await;
    let _ = s.shutdown().await;
}

impl Door {
    async fn serve(self: Arc<Self>, listener: tokio::net::TcpListener) {
        loop {
            let (stream, peer) = match listener.accept().await {
                Ok(x) => x,
                Err(e) => {
                    // Out of file descriptors and the like: wait rather than spin.
                    tracing::warn!("Foxglove feed: accept: {e}");
                    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
                    continue;
                }
            };
            let Ok(pending) = self.pending.clone().try_acquire_owned() else {
                drop(stream);
                continue;
            };
            let door = self.clone();
            tokio::spawn(async move {
                door.one(stream, peer, pending).await;
            });
        }
    }

    async fn one(
        &self,
        mut stream: tokio::net::TcpStream,
        peer: SocketAddr,
        pending: tokio::sync::OwnedSemaphorePermit,
    ) {
        let head =
            tokio::time::timeout(defaults::FOXGLOVE_HANDSHAKE_TIMEOUT, read_head(&mut stream))
                .await
                .ok()
                .flatten();
        drop(pending);
        let Some((bytes, head_len)) = head else {
            return refuse(stream, &Refusal::BadRequest, peer).await;
        };
        let Some(req) = bytes.get(..head_len).and_then(parse_upgrade) else {
            return refuse(stream, &Refusal::BadRequest, peer).await;
        };
        if let Err(why) = admit(&req, &self.cfg) {
            return refuse(stream, &why, peer).await;
        }
        let Ok(_client) = self.clients.clone().try_acquire_owned() else {
            return refuse(stream, &Refusal::Full, peer).await;
        };
        let inner = async {
            let tcp = tokio::net::TcpStream::connect(self.inner).await.ok()?;
            let name = rustls::pki_types::ServerName::try_from("localhost").ok()?;
            self.tls.connect(name, tcp).await.ok()
        };
        let Some(mut inner) = tokio::time::timeout(defaults::FOXGLOVE_HANDSHAKE_TIMEOUT, inner)
            .await
            .ok()
            .flatten()
        else {
            tracing::warn!("Foxglove feed: the inner server did not answer");
            return refuse(stream, &Refusal::Full, peer).await;
        };
        if inner.write_all(&bytes).await.is_err() {
            return;
        }
        tracing::debug!(%peer, origin = ?req.origin, "Foxglove client admitted");
        let _ = tokio::io::copy_bidirectional(&mut stream, &mut inner).await;
    }
}

impl FoxgloveFeed {
    /// Starts the feed as `cfg` says: the door on `cfg.addr` (port 0: any free port) in
    /// front of the SDK's WebSocket server.
    pub async fn start(cfg: &FeedConfig) -> Result<Self, FeedError> {
        let addr = cfg.addr;
        let ctx = Context::new();
        let resend = Arc::new(AtomicBool::new(true));
        let (identity, client_tls) = inner_tls(addr)?;
        let handle = WebSocketServer::new()
            .context(&ctx)
            .name("skylane fleet")
            .bind(Ipv4Addr::LOCALHOST.to_string(), 0)
            .tls(identity)
            .message_backlog_size(defaults::FOXGLOVE_BACKLOG)
            .listener(Arc::new(Listener(resend.clone())))
            .start()
            .await
            .map_err(|e| FeedError {
                addr,
                message: e.to_string(),
            })?;
        let inner = SocketAddr::new(Ipv4Addr::LOCALHOST.into(), handle.port());
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|e| FeedError {
                addr,
                message: format!(
                    "cannot listen: {e} (choose another with --foxglove ADDR, or --foxglove off)"
                ),
            })?;
        let bound = listener.local_addr().map_err(|e| FeedError {
            addr,
            message: e.to_string(),
        })?;
        let door = Arc::new(Door {
            cfg: cfg.clone(),
            inner,
            tls: tokio_rustls::TlsConnector::from(Arc::new(client_tls)),
            clients: Arc::new(Semaphore::new(cfg.max_clients)),
            pending: Arc::new(Semaphore::new(defaults::FOXGLOVE_MAX_PENDING)),
        });
        let door = tokio::spawn(door.serve(listener));
        Ok(Self {
            routes: ctx.channel_builder(TOPIC_ROUTES).build(),
            fleet: ctx.channel_builder(TOPIC_FLEET).build(),
            ctx,
            handle: Some(handle),
            door: Some(door),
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
        if let Some(d) = self.door.take() {
            d.abort();
        }
        if let Some(h) = self.handle.take() {
            drop(h.stop());
        }
    }
}

impl Drop for FoxgloveFeed {
    fn drop(&mut self) {
        if let Some(d) = self.door.take() {
            d.abort();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(origin: Option<&str>, host: &str, target: &str, auth: Option<&str>) -> UpgradeRequest {
        UpgradeRequest {
            target: target.into(),
            origin: origin.map(Into::into),
            host: host.into(),
            authorization: auth.map(Into::into),
        }
    }

    #[test]
    fn the_door_checks_origin_host_and_token() {
        let lo: SocketAddr = "127.0.0.1:8765".parse().expect("addr");
        let cfg = FeedConfig::loopback(lo).expect("cfg");
        assert_eq!(admit(&req(None, "127.0.0.1:8765", "/", None), &cfg), Ok(()));
        assert_eq!(
            admit(
                &req(
                    Some("https://app.foxglove.dev"),
                    "localhost:8765",
                    "/",
                    None
                ),
                &cfg
            ),
            Ok(())
        );
        assert_eq!(
            admit(
                &req(Some("https://evil.example"), "127.0.0.1:8765", "/", None),
                &cfg
            ),
            Err(Refusal::Origin("https://evil.example".into()))
        );
        // A look-alike is not the app.
        assert!(admit(
            &req(
                Some("https://app.foxglove.dev.evil.example"),
                "127.0.0.1",
                "/",
                None
            ),
            &cfg
        )
        .is_err());
        assert!(admit(&req(Some("null"), "127.0.0.1", "/", None), &cfg).is_err());
        // DNS rebinding: a page of evil.example resolving to 127.0.0.1 names its own host.
        assert_eq!(
            admit(&req(None, "evil.example:8765", "/", None), &cfg),
            Err(Refusal::Host)
        );

        let tmp = tempfile::tempdir().expect("tmp");
        let any: SocketAddr = "0.0.0.0:8765".parse().expect("addr");
        assert!(
            FeedConfig::new(any, None, &[], 4).is_err(),
            "no token off loopback"
        );
        let tf = tmp.path().join("t");
        std::fs::write(&tf, "feed-token-0123456789\n").expect("write");
        let cfg =
            FeedConfig::new(any, Some(&tf), &["https://my.app:8443/".into()], 4).expect("cfg");
        assert_eq!(
            admit(&req(None, "10.0.0.1:8765", "/", None), &cfg),
            Err(Refusal::Token)
        );
        assert_eq!(
            admit(
                &req(None, "10.0.0.1:8765", "/?token=wrong-token-000000", None),
                &cfg
            ),
            Err(Refusal::Token)
        );
        assert_eq!(
            admit(
                &req(None, "10.0.0.1", "/?x=1&token=feed-token-0123456789", None),
                &cfg
            ),
            Ok(())
        );
        assert_eq!(
            admit(
                &req(
                    Some("https://my.app:8443"),
                    "h",
                    "/",
                    Some("Bearer feed-token-0123456789")
                ),
                &cfg
            ),
            Ok(())
        );
        assert!(FeedConfig::new(any, Some(&tf), &["javascript:alert(1)".into()], 4).is_err());
        assert!(FeedConfig::new(lo, None, &[], 0).is_err());
    }

    #[test]
    fn upgrade_requests_are_parsed_strictly() {
        let r = parse_upgrade(b"GET /?token=a HTTP/1.1\r\nHost: 127.0.0.1:1\r\nOrigin: https://x.example\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n")
            .expect("parsed");
        assert_eq!(r.target, "/?token=a");
        assert_eq!(r.origin.as_deref(), Some("https://x.example"));
        assert_eq!(r.host, "127.0.0.1:1");
        assert!(parse_upgrade(b"POST / HTTP/1.1\r\nHost: a\r\n\r\n").is_none());
        assert!(parse_upgrade(b"GET / HTTP/1.1\r\nOrigin: a\r\nOrigin: b\r\n\r\n").is_none());
        assert!(parse_upgrade(b"\x16\x03\x01garbage").is_none());
        assert!(Refusal::Full.response().starts_with("HTTP/1.1 503 "));
    }
}
