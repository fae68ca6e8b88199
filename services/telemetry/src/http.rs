//! The operator's dashboard over HTTP (axum): one page, its script and style, all served by
//! this binary (no CDN, no build step), live over server-sent events.
//!
//! | path | what |
//! |---|---|
//! | `/` | the page (`assets/index.html`), `/app.js`, `/app.css`, `/favicon.svg` |
//! | `/api/events` | server-sent events: `snapshot` first (everything, [`crate::live::Snapshot`]), then one `delta` per tick ([`crate::live::Delta`]); a page that falls behind gets a fresh `snapshot` |
//! | `/api/live` | the snapshot as one JSON document |
//! | `/api/flights/{drone}/{flight}` | one flight's full flown path and figures (replay) |
//! | `/api/thumbnails/{drone}` | the drone's latest camera thumbnail (JPEG) |
//! | `/api/report` | the fleet report (JSON), as `skylane fleet report` gets it |
//! | `/api/rollouts` | each route's rollout (stable version, candidate, decisions) and the live figures per model version (JSON) |
//!
//! Read-only: every route answers GET (and HEAD) only; anything else is 405, unknown paths
//! 404, malformed ids 400. Bound to loopback by default; bound elsewhere it refuses to start
//! without a token (`--http-token-file`), and with a token every request must carry it — as
//! `Authorization: Bearer TOKEN`, the `skylane_token` cookie, or `?token=TOKEN` (which sets
//! the cookie and redirects to the same path without it). Without a token, requests must
//! name a loopback host (no DNS rebinding from a web page elsewhere).

use crate::defaults;
use crate::live::LiveModel;
use crate::service::Aggregator;
use crate::thumbs::Thumbnails;
use axum::extract::{Path as UrlPath, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use subtle::ConstantTimeEq;
use tokio::sync::broadcast;

/// Name of the cookie that carries the token.
pub const TOKEN_COOKIE: &str = "skylane_token";
/// Longest drone or flight id in a URL.
pub const MAX_ID_LEN: usize = 128;

const INDEX_HTML: &str = include_str!("../assets/index.html");
const APP_JS: &str = include_str!("../assets/app.js");
const APP_CSS: &str = include_str!("../assets/app.css");
const FAVICON_SVG: &str = include_str!("../assets/favicon.svg");
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// Errors of the dashboard's set-up.
#[derive(Debug, thiserror::Error)]
pub enum HttpError {
    /// Bound to a non-loopback address without a token.
    #[error("the dashboard on {0} is reachable from other machines: give it a token with --http-token-file (or bind it to 127.0.0.1)")]
    TokenRequired(SocketAddr),
    /// The token file could not be read or holds a bad token.
    #[error("token file {path}: {message}")]
    Token {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The address could not be bound.
    #[error("dashboard: cannot listen on {addr}: {source} (choose another with --http ADDR, or --http off)")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The cause.
        source: std::io::Error,
    },
}

/// Where and how the dashboard listens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HttpConfig {
    /// Address (port 0: any free port).
    pub addr: SocketAddr,
    /// The token every request must carry, if any.
    pub token: Option<String>,
}

impl HttpConfig {
    /// The dashboard on `addr`, with the token in `token_file` (trimmed; at least
    /// [`defaults::MIN_TOKEN_LEN`] visible ASCII characters). A non-loopback address needs
    /// one.
    pub fn new(addr: SocketAddr, token_file: Option<&Path>) -> Result<Self, HttpError> {
        let token = match token_file {
            Some(p) => Some(read_token(p)?),
            None => None,
        };
        if token.is_none() && !addr.ip().is_loopback() {
            return Err(HttpError::TokenRequired(addr));
        }
        Ok(Self { addr, token })
    }
}

/// Reads and checks a token file.
pub fn read_token(path: &Path) -> Result<String, HttpError> {
    let bad = |m: String| HttpError::Token {
        path: path.to_path_buf(),
        message: m,
    };
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    let t = text.trim();
    if t.len() < defaults::MIN_TOKEN_LEN {
        return Err(bad(format!(
            "the token must be at least {} characters",
            defaults::MIN_TOKEN_LEN
        )));
    }
    if !t
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b"-_.~+/=".contains(&b))
    {
        return Err(bad(
            "the token may hold letters, digits and - _ . ~ + / = only".into(),
        ));
    }
    Ok(t.to_string())
}

/// A delta as broadcast to pages: (tick, JSON).
pub type EventMsg = Arc<(u64, String)>;

/// What the dashboard serves from.
#[derive(Clone)]
pub struct Dashboard {
    /// The live view.
    pub model: Arc<RwLock<LiveModel>>,
    /// One message per tick.
    pub events: broadcast::Sender<EventMsg>,
    /// The service's state (replay and report).
    pub agg: Arc<Mutex<Aggregator>>,
    /// Latest thumbnails.
    pub thumbs: Arc<Thumbnails>,
}

#[derive(Clone)]
struct AppState {
    dash: Dashboard,
    clients: Arc<AtomicUsize>,
}

#[derive(Clone)]
struct Guard {
    token: Option<Arc<str>>,
}

/// The dashboard, listening.
pub struct HttpServer {
    listener: tokio::net::TcpListener,
    addr: SocketAddr,
    router: Router,
}

impl std::fmt::Debug for HttpServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HttpServer")
            .field("addr", &self.addr)
            .finish_non_exhaustive()
    }
}

impl HttpServer {
    /// Binds the dashboard's address.
    pub async fn bind(cfg: &HttpConfig, dash: Dashboard) -> Result<Self, HttpError> {
        let listener = tokio::net::TcpListener::bind(cfg.addr)
            .await
            .map_err(|source| HttpError::Bind {
                addr: cfg.addr,
                source,
            })?;
        let addr = listener.local_addr().map_err(|source| HttpError::Bind {
            addr: cfg.addr,
            source,
        })?;
        Ok(Self {
            listener,
            addr,
            router: router(
                dash,
                Guard {
                    token: cfg.token.as_deref().map(Arc::from),
                },
            ),
        })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `http://HOST:PORT/`.
    pub fn url(&self) -> String {
        format!("http://{}/", self.addr)
    }

    /// Serves until `shutdown` resolves.
    pub async fn serve(
        self,
        shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        axum::serve(self.listener, self.router)
            .with_graceful_shutdown(shutdown)
            .await
    }
}

fn router(dash: Dashboard, guard: Guard) -> Router {
    let state = AppState {
        dash,
        clients: Arc::new(AtomicUsize::new(0)),
    };
    Router::new()
        .route("/", get(index))
        .route(
            "/app.js",
            get(|| asset("text/javascript; charset=utf-8", APP_JS)),
        )
        .route(
            "/app.css",
            get(|| asset("text/css; charset=utf-8", APP_CSS)),
        )
        .route("/favicon.svg", get(|| asset("image/svg+xml", FAVICON_SVG)))
        .route("/api/events", get(events))
        .route("/api/live", get(live))
        .route("/api/flights/{drone}/{flight}", get(flight))
        .route("/api/thumbnails/{drone}", get(thumbnail))
        .route("/api/report", get(report))
        .route("/api/rollouts", get(rollouts))
        .fallback(|| async { plain(StatusCode::NOT_FOUND, "not found") })
        .with_state(state)
        .layer(middleware::from_fn_with_state(guard, check))
        .layer(middleware::map_response(security_headers))
}

async fn security_headers(mut r: Response) -> Response {
    let h = r.headers_mut();
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    r
}

fn plain(status: StatusCode, text: &'static str) -> Response {
    (
        status,
        [(header::CONTENT_TYPE, "text/plain; charset=utf-8")],
        text,
    )
        .into_response()
}

fn json(status: StatusCode, body: String) -> Response {
    (
        status,
        [
            (header::CONTENT_TYPE, "application/json"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        body,
    )
        .into_response()
}

async fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
        .into_response()
}

async fn index() -> Response {
    asset("text/html; charset=utf-8", INDEX_HTML).await
}

/// Whether the Host header names a loopback address (with any port) or `localhost`.
pub fn loopback_host(host: &str) -> bool {
    let name = if let Some(rest) = host.strip_prefix('[') {
        rest.split(']').next().unwrap_or_default()
    } else {
        host.rsplit_once(':').map_or(host, |(h, _)| h)
    };
    name.eq_ignore_ascii_case("localhost")
        || name
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// The token a request carries: Authorization header, cookie, or `token` query parameter
/// (the last says so: the page's URL had it).
fn presented_token(headers: &HeaderMap, query: Option<&str>) -> (Option<String>, bool) {
    if let Some(t) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
    {
        return (Some(t.trim().to_string()), false);
    }
    if let Some(q) = query {
        for pair in q.split('&') {
            if let Some(v) = pair.strip_prefix("token=") {
                return (Some(v.to_string()), true);
            }
        }
    }
    for c in headers.get_all(header::COOKIE) {
        let Ok(c) = c.to_str() else { continue };
        for part in c.split(';') {
            if let Some(v) = part.trim().strip_prefix(&format!("{TOKEN_COOKIE}=")) {
                return (Some(v.to_string()), false);
            }
        }
    }
    (None, false)
}

async fn check(State(g): State<Guard>, req: Request, next: Next) -> Response {
    match &g.token {
        None => {
            let host = req
                .headers()
                .get(header::HOST)
                .and_then(|h| h.to_str().ok())
                .unwrap_or_default();
            if !loopback_host(host) {
                return plain(
                    StatusCode::MISDIRECTED_REQUEST,
                    "this dashboard answers requests to a loopback address only",
                );
            }
            next.run(req).await
        }
        Some(want) => {
            let (got, in_query) = presented_token(req.headers(), req.uri().query());
            let ok = got
                .as_deref()
                .is_some_and(|t| bool::from(t.as_bytes().ct_eq(want.as_bytes())));
            if !ok {
                let body = if got.is_some() {
                    "token refused"
                } else {
                    "token required: open the dashboard as http://HOST:PORT/?token=TOKEN"
                };
                return (
                    StatusCode::UNAUTHORIZED,
                    [
                        (header::CONTENT_TYPE, "text/plain; charset=utf-8"),
                        (header::WWW_AUTHENTICATE, "Bearer"),
                    ],
                    body,
                )
                    .into_response();
            }
            if in_query {
                // Keep the token out of the address bar, history and screenshots.
                let cookie = format!("{TOKEN_COOKIE}={want}; HttpOnly; SameSite=Strict; Path=/");
                let to = req.uri().path().to_string();
                return (
                    StatusCode::SEE_OTHER,
                    [(header::SET_COOKIE, cookie), (header::LOCATION, to)],
                )
                    .into_response();
            }
            next.run(req).await
        }
    }
}

fn valid_id(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= MAX_ID_LEN
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b))
}

async fn snapshot_json(model: Arc<RwLock<LiveModel>>) -> (u64, String) {
    tokio::task::spawn_blocking(move || {
        let m = model.read().unwrap_or_else(|p| p.into_inner());
        (
            m.tick(),
            serde_json::to_string(&m.snapshot()).unwrap_or_else(|_| "{}".into()),
        )
    })
    .await
    .unwrap_or_else(|_| (0, "{}".into()))
}

async fn live(State(s): State<AppState>) -> Response {
    json(StatusCode::OK, snapshot_json(s.dash.model.clone()).await.1)
}

/// Counts a page's event stream while it lives.
struct Client(Arc<AtomicUsize>);

impl Drop for Client {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

struct Stream {
    rx: broadcast::Receiver<EventMsg>,
    model: Arc<RwLock<LiveModel>>,
    first: Option<(u64, String)>,
    last_tick: u64,
    _client: Client,
}

async fn events(State(s): State<AppState>) -> Response {
    if s.clients.fetch_add(1, Ordering::Relaxed) >= defaults::MAX_EVENT_CLIENTS {
        s.clients.fetch_sub(1, Ordering::Relaxed);
        return plain(StatusCode::SERVICE_UNAVAILABLE, "too many pages open");
    }
    let client = Client(s.clients.clone());
    // Subscribe first, then take the snapshot: no tick falls between the two.
    let rx = s.dash.events.subscribe();
    let first = snapshot_json(s.dash.model.clone()).await;
    let st = Stream {
        rx,
        model: s.dash.model.clone(),
        last_tick: first.0,
        first: Some(first),
        _client: client,
    };
    let stream = futures_util::stream::unfold(st, |mut st| async move {
        if let Some((_, body)) = st.first.take() {
            let ev = Event::default().event("snapshot").data(body);
            return Some((Ok::<_, std::convert::Infallible>(ev), st));
        }
        loop {
            match st.rx.recv().await {
                Ok(m) if m.0 > st.last_tick => {
                    st.last_tick = m.0;
                    let ev = Event::default().event("delta").data(m.1.as_str());
                    return Some((Ok(ev), st));
                }
                Ok(_) => continue,
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    tracing::debug!(skipped = n, "a page fell behind: sending a snapshot");
                    let (tick, body) = snapshot_json(st.model.clone()).await;
                    st.last_tick = tick;
                    let ev = Event::default().event("snapshot").data(body);
                    return Some((Ok(ev), st));
                }
                Err(broadcast::error::RecvError::Closed) => return None,
            }
        }
    });
    (
        [(header::CACHE_CONTROL, "no-store")],
        Sse::new(stream).keep_alive(KeepAlive::default()),
    )
        .into_response()
}

async fn flight(
    State(s): State<AppState>,
    UrlPath((drone, flight)): UrlPath<(String, String)>,
) -> Response {
    if !valid_id(&drone) || !valid_id(&flight) {
        return plain(StatusCode::BAD_REQUEST, "bad drone or flight id");
    }
    let agg = s.dash.agg.clone();
    let body = tokio::task::spawn_blocking(move || {
        let g = agg.lock().unwrap_or_else(|p| p.into_inner());
        let t = g.flight(&drone, &flight)?;
        let r = t.report(g.is_alive(&drone));
        let route = g.known_route(t.route()).map(|r| {
            r.waypoints
                .iter()
                .map(|w| [w.x, w.y])
                .collect::<Vec<_>>()
        });
        Some(
            serde_json::json!({
                "drone_id": r.drone_id,
                "flight_id": r.flight_id,
                "route": r.route,
                "waypoints": route,
                "state": crate::report::state_word(r.state),
                "outcome": r.outcome,
                "outcome_text": r.completion.as_ref().filter(|c| c.is_final()).map(|c| c.describe()),
                "mwmd_m": r.mwmd_m,
                "mctd_m": r.mctd_m,
                "xtd_m": r.xtd_m,
                "samples": r.samples,
                "missing": r.missing_count,
                "path": r.path,
            })
            .to_string(),
        )
    })
    .await
    .ok()
    .flatten();
    match body {
        Some(b) => json(StatusCode::OK, b),
        None => plain(StatusCode::NOT_FOUND, "no such flight"),
    }
}

async fn thumbnail(State(s): State<AppState>, UrlPath(drone): UrlPath<String>) -> Response {
    if !valid_id(&drone) {
        return plain(StatusCode::BAD_REQUEST, "bad drone id");
    }
    match s.dash.thumbs.get(&drone) {
        Some(t) => (
            [
                (header::CONTENT_TYPE, "image/jpeg"),
                (header::CACHE_CONTROL, "no-store"),
            ],
            t.jpeg.to_vec(),
        )
            .into_response(),
        None => plain(StatusCode::NOT_FOUND, "no thumbnail of this drone yet"),
    }
}

async fn report(State(s): State<AppState>) -> Response {
    let agg = s.dash.agg.clone();
    let body = tokio::task::spawn_blocking(move || {
        let r = agg.lock().unwrap_or_else(|p| p.into_inner()).report();
        serde_json::to_string(&r).unwrap_or_else(|_| "{}".into())
    })
    .await
    .unwrap_or_else(|_| "{}".into());
    json(StatusCode::OK, body)
}

/// Each route's rollout and the live figures per model version.
async fn rollouts(State(s): State<AppState>) -> Response {
    let agg = s.dash.agg.clone();
    let body = tokio::task::spawn_blocking(move || {
        let g = agg.lock().unwrap_or_else(|p| p.into_inner());
        serde_json::json!({ "rollouts": g.rollouts(), "versions": g.version_figures().versions })
            .to_string()
    })
    .await
    .unwrap_or_else(|_| "{}".into());
    json(StatusCode::OK, body)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_non_loopback_address_needs_a_good_token() {
        let tmp = tempfile::tempdir().expect("tmp");
        let any: SocketAddr = "0.0.0.0:8080".parse().expect("addr");
        assert!(matches!(
            HttpConfig::new(any, None),
            Err(HttpError::TokenRequired(_))
        ));
        let short = tmp.path().join("short");
        std::fs::write(&short, "abc\n").expect("write");
        assert!(matches!(
            HttpConfig::new(any, Some(&short)),
            Err(HttpError::Token { .. })
        ));
        let odd = tmp.path().join("odd");
        std::fs::write(&odd, "abcdefghijklmnop\"<>").expect("write");
        assert!(HttpConfig::new(any, Some(&odd)).is_err());
        let good = tmp.path().join("good");
        std::fs::write(&good, "  0123456789abcdefXYZ\n").expect("write");
        let c = HttpConfig::new(any, Some(&good)).expect("ok");
        assert_eq!(c.token.as_deref(), Some("0123456789abcdefXYZ"));
        let lo: SocketAddr = "127.0.0.1:0".parse().expect("addr");
        assert_eq!(HttpConfig::new(lo, None).expect("ok").token, None);
        assert!(HttpConfig::new(lo, Some(&tmp.path().join("missing"))).is_err());
    }

    #[test]
    fn hosts_and_tokens_are_read_strictly() {
        for h in [
            "127.0.0.1:8080",
            "localhost:1",
            "LOCALHOST",
            "[::1]:8080",
            "127.0.0.2",
        ] {
            assert!(loopback_host(h), "{h}");
        }
        for h in [
            "",
            "evil.example:8080",
            "10.0.0.1:8080",
            "[::2]:80",
            "localhost.evil",
        ] {
            assert!(!loopback_host(h), "{h}");
        }
        let mut h = HeaderMap::new();
        h.insert(
            header::COOKIE,
            HeaderValue::from_static("a=b; skylane_token=xyz"),
        );
        assert_eq!(presented_token(&h, None), (Some("xyz".into()), false));
        assert_eq!(
            presented_token(&h, Some("x=1&token=qq")),
            (Some("qq".into()), true)
        );
        h.insert(header::AUTHORIZATION, HeaderValue::from_static("Bearer tt"));
        assert_eq!(
            presented_token(&h, Some("token=qq")),
            (Some("tt".into()), false)
        );
        assert!(valid_id("drone-1.a_b") && !valid_id("") && !valid_id("a/b") && !valid_id("é"));
        assert!(!valid_id(&"a".repeat(MAX_ID_LEN + 1)));
    }
}
