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
//! without a token (`--http-token-file`). With a token every request must carry it as
//! `Authorization: Bearer TOKEN` (scripts), or belong to a **session**: the page opened
//! once as `?token=TOKEN` gets a random session id ([`defaults::HTTP_SESSION_ID_BYTES`])
//! in the `skylane_session` cookie (`HttpOnly; SameSite=Strict`, `Secure` under TLS,
//! expiring after [`defaults::HTTP_SESSION_TTL`] or `--http-session-s`) and is redirected
//! to the same path without the token. The cookie is never the token: a copied cookie is
//! worth one session until it expires, and the token stays out of the browser's storage.
//! Without a token, requests must name a loopback host (no DNS rebinding from a web page
//! elsewhere).
//!
//! The server is axum's router on hyper connections this module accepts itself, so that it
//! can bound them: at most [`defaults::HTTP_MAX_CONNECTIONS`] open (one more is closed at
//! once), request headers within [`defaults::HTTP_HEADER_TIMEOUT`], and optionally TLS
//! (`--http-tls DIR`: `DIR/cert.pem` and `DIR/key.pem`, e.g. the `skylane-dashboard`
//! identity `skylane certs init` issues from the fleet's CA).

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
use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use subtle::ConstantTimeEq;
use tokio::sync::broadcast;

/// Name of the cookie that carries a dashboard session's id (never the token).
pub const SESSION_COOKIE: &str = "skylane_session";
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
    /// The TLS certificate or key of `--http-tls` could not be used.
    #[error("--http-tls {path}: {message}")]
    Tls {
        /// The file or folder.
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
    /// A folder with `cert.pem` (the chain) and `key.pem`: serve HTTPS.
    pub tls: Option<PathBuf>,
    /// How long a session lasts.
    pub session_ttl: std::time::Duration,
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
        Ok(Self {
            addr,
            token,
            tls: None,
            session_ttl: defaults::HTTP_SESSION_TTL,
        })
    }

    /// Serves HTTPS with the certificate and key in `dir` (checked when the server binds).
    pub fn with_tls(mut self, dir: Option<PathBuf>) -> Self {
        self.tls = dir;
        self
    }

    /// Sessions last `ttl` (at least one second).
    pub fn with_session_ttl(mut self, ttl: std::time::Duration) -> Self {
        self.session_ttl = ttl.max(std::time::Duration::from_secs(1));
        self
    }
}

/// The TLS crypto provider of the live view's doors: *ring*, the one Zenoh's TLS links
/// already build (the workspace builds no aws-lc-rs). rustls 0.23.48 deprecates it only
/// because it offers no post-quantum key exchange; the dashboard's HTTPS and the Foxglove
/// feed's loopback link do not need one.
pub(crate) fn crypto_provider() -> std::sync::Arc<rustls::crypto::CryptoProvider> {
    #[allow(deprecated)]
    std::sync::Arc::new(rustls::crypto::ring::default_provider())
}

/// The TLS acceptor of `dir` (`cert.pem`, `key.pem`; the key's permissions checked as every
/// skylane process checks its keys).
pub fn tls_acceptor(dir: &Path) -> Result<tokio_rustls::TlsAcceptor, HttpError> {
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};
    let cert_path = dir.join(skylane_zenoh::certs::CERT_FILE);
    let key_path = dir.join(skylane_zenoh::certs::KEY_FILE);
    let bad = |path: &Path, message: String| HttpError::Tls {
        path: path.to_path_buf(),
        message,
    };
    skylane_zenoh::check_private_key(&key_path).map_err(|e| bad(&key_path, e.to_string()))?;
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(&cert_path)
        .map_err(|e| bad(&cert_path, e.to_string()))?
        .collect::<Result<_, _>>()
        .map_err(|e| bad(&cert_path, e.to_string()))?;
    if certs.is_empty() {
        return Err(bad(&cert_path, "no certificate in it".into()));
    }
    let key = PrivateKeyDer::from_pem_file(&key_path).map_err(|e| bad(&key_path, e.to_string()))?;
    let mut cfg = rustls::ServerConfig::builder_with_provider(crypto_provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| bad(dir, e.to_string()))?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|e| bad(dir, e.to_string()))?;
    cfg.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(tokio_rustls::TlsAcceptor::from(std::sync::Arc::new(cfg)))
}

/// The dashboard's sessions: random ids, each with its expiry.
#[derive(Debug)]
pub struct Sessions {
    ttl: std::time::Duration,
    live: Mutex<HashMap<String, std::time::Instant>>,
}

impl Sessions {
    /// No sessions; each new one lasts `ttl`.
    pub fn new(ttl: std::time::Duration) -> Self {
        Self {
            ttl,
            live: Mutex::new(HashMap::new()),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, std::time::Instant>> {
        self.live.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A new session's id (hex of [`defaults::HTTP_SESSION_ID_BYTES`] random bytes from
    /// the operating system's generator, through `rand`'s thread generator). Past
    /// [`defaults::HTTP_MAX_SESSIONS`] the expired ones go first, then the oldest.
    pub fn open(&self) -> String {
        use rand::RngCore;
        let mut b = [0u8; defaults::HTTP_SESSION_ID_BYTES];
        rand::rng().fill_bytes(&mut b);
        let id: String = b.iter().map(|x| format!("{x:02x}")).collect();
        let now = std::time::Instant::now();
        let mut g = self.lock();
        if g.len() >= defaults::HTTP_MAX_SESSIONS {
            g.retain(|_, exp| *exp > now);
        }
        while g.len() >= defaults::HTTP_MAX_SESSIONS {
            let Some(oldest) = g.iter().min_by_key(|(_, e)| **e).map(|(k, _)| k.clone()) else {
                break;
            };
            g.remove(&oldest);
        }
        g.insert(id.clone(), now + self.ttl);
        id
    }

    /// Whether `id` is a session that has not expired (an expired one is forgotten).
    pub fn valid(&self, id: &str) -> bool {
        let now = std::time::Instant::now();
        let mut g = self.lock();
        match g.get(id) {
            Some(exp) if *exp > now => true,
            Some(_) => {
                g.remove(id);
                false
            }
            None => false,
        }
    }

    /// The `Set-Cookie` value of session `id` (`Secure` when served over TLS).
    pub fn cookie(&self, id: &str, secure: bool) -> String {
        format!(
            "{SESSION_COOKIE}={id}; HttpOnly; SameSite=Strict; Path=/; Max-Age={}{}",
            self.ttl.as_secs(),
            if secure { "; Secure" } else { "" }
        )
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
    /// The history panel's figures from the flight history database (none: memory only).
    pub history: Option<HistoryPanelFn>,
}

/// Reads the history panel's figures ([`HistoryPanel`]) from the database (a blocking call:
/// it runs on Tokio's blocking pool).
pub type HistoryPanelFn = Arc<dyn Fn() -> Result<HistoryPanel, String> + Send + Sync + 'static>;

/// The dashboard's history panel (`/api/history`): the daily trend per route and model
/// version over the last [`defaults::HISTORY_PANEL_DAYS`] days, the same figures as
/// `skylane fleet report --trend day`, and the most recent ended flights.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HistoryPanel {
    /// One row per route, model version and day, oldest day first.
    pub trend: Vec<crate::query::TrendRow>,
    /// The last [`defaults::HISTORY_PANEL_RECENT`] ended flights, newest first (no paths).
    pub recent: Vec<crate::report::FlightReport>,
    /// Ended flights the trend is made of (at most [`defaults::HISTORY_PANEL_FLIGHTS`]).
    pub flights: usize,
    /// Whether more flights ended in the period than the panel reads.
    pub truncated: bool,
}

#[derive(Clone)]
struct AppState {
    dash: Dashboard,
    clients: Arc<AtomicUsize>,
}

#[derive(Clone)]
struct Guard {
    token: Option<Arc<str>>,
    sessions: Arc<Sessions>,
    secure: bool,
}

/// The dashboard, listening.
pub struct HttpServer {
    listener: tokio::net::TcpListener,
    addr: SocketAddr,
    router: Router,
    tls: Option<tokio_rustls::TlsAcceptor>,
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
        let tls = cfg.tls.as_deref().map(tls_acceptor).transpose()?;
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
                    sessions: Arc::new(Sessions::new(cfg.session_ttl)),
                    secure: tls.is_some(),
                },
            ),
            tls,
        })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `http://HOST:PORT/` (`https://` under TLS).
    pub fn url(&self) -> String {
        let scheme = if self.tls.is_some() { "https" } else { "http" };
        format!("{scheme}://{}/", self.addr)
    }

    /// Serves until `shutdown` resolves (then the open connections are closed): at most
    /// [`defaults::HTTP_MAX_CONNECTIONS`] connections, each sending its request headers
    /// within [`defaults::HTTP_HEADER_TIMEOUT`].
    pub async fn serve(
        self,
        shutdown: impl std::future::Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        let Self {
            listener,
            router,
            tls,
            ..
        } = self;
        let slots = Arc::new(tokio::sync::Semaphore::new(defaults::HTTP_MAX_CONNECTIONS));
        let mut conns = tokio::task::JoinSet::new();
        tokio::pin!(shutdown);
        loop {
            let (stream, peer) = tokio::select! {
                () = &mut shutdown => break,
                a = listener.accept() => match a {
                    Ok(x) => x,
                    Err(e) => {
                        // Out of file descriptors and the like: wait rather than spin.
                        tracing::warn!("dashboard: accept: {e}");
                        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
                        continue;
                    }
                },
            };
            while conns.try_join_next().is_some() {}
            let Ok(slot) = slots.clone().try_acquire_owned() else {
                tracing::debug!(%peer, "dashboard: connection cap reached; closing");
                drop(stream);
                continue;
            };
            let svc = hyper_util::service::TowerToHyperService::new(router.clone());
            let tls = tls.clone();
            conns.spawn(async move {
                let _slot = slot;
                let mut http = hyper::server::conn::http1::Builder::new();
                http.timer(hyper_util::rt::TokioTimer::new())
                    .header_read_timeout(defaults::HTTP_HEADER_TIMEOUT);
                let done = match tls {
                    None => {
                        http.serve_connection(hyper_util::rt::TokioIo::new(stream), svc)
                            .await
                    }
                    Some(acc) => {
                        let Ok(Ok(s)) = tokio::time::timeout(
                            defaults::HTTP_TLS_HANDSHAKE_TIMEOUT,
                            acc.accept(stream),
                        )
                        .await
                        else {
                            tracing::debug!(%peer, "dashboard: TLS handshake failed");
                            return;
                        };
                        http.serve_connection(hyper_util::rt::TokioIo::new(s), svc)
                            .await
                    }
                };
                if let Err(e) = done {
                    tracing::debug!(%peer, "dashboard connection: {e}");
                }
            });
        }
        conns.shutdown().await;
        Ok(())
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
        .route("/api/history", get(history))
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

/// What a request presents: the token (Authorization header, or the `token` query
/// parameter: the page's URL had it) or a session id (the cookie).
#[derive(Debug, Clone, PartialEq, Eq)]
enum Presented {
    /// `Authorization: Bearer TOKEN`.
    Bearer(String),
    /// `?token=TOKEN`.
    Query(String),
    /// The session cookie.
    Session(String),
    /// Nothing.
    Nothing,
}

fn presented(headers: &HeaderMap, query: Option<&str>) -> Presented {
    if let Some(t) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
    {
        return Presented::Bearer(t.trim().to_string());
    }
    if let Some(q) = query {
        for pair in q.split('&') {
            if let Some(v) = pair.strip_prefix("token=") {
                return Presented::Query(v.to_string());
            }
        }
    }
    for c in headers.get_all(header::COOKIE) {
        let Ok(c) = c.to_str() else { continue };
        for part in c.split(';') {
            if let Some(v) = part.trim().strip_prefix(&format!("{SESSION_COOKIE}=")) {
                return Presented::Session(v.to_string());
            }
        }
    }
    Presented::Nothing
}

fn unauthorized(body: &'static str) -> Response {
    (
        StatusCode::UNAUTHORIZED,
        [
            (header::CONTENT_TYPE, "text/plain; charset=utf-8"),
            (header::WWW_AUTHENTICATE, "Bearer"),
        ],
        body,
    )
        .into_response()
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
            let is_token = |t: &str| bool::from(t.as_bytes().ct_eq(want.as_bytes()));
            match presented(req.headers(), req.uri().query()) {
                Presented::Bearer(t) if is_token(&t) => next.run(req).await,
                Presented::Query(t) if is_token(&t) => {
                    // A session for this page; the token leaves the address bar, history
                    // and screenshots, and never enters the browser's cookie jar.
                    let id = g.sessions.open();
                    let cookie = g.sessions.cookie(&id, g.secure);
                    let to = req.uri().path().to_string();
                    (
                        StatusCode::SEE_OTHER,
                        [
                            (header::SET_COOKIE, cookie),
                            (header::LOCATION, to),
                            (header::CACHE_CONTROL, "no-store".to_string()),
                        ],
                    )
                        .into_response()
                }
                Presented::Session(id) if g.sessions.valid(&id) => next.run(req).await,
                Presented::Session(_) => unauthorized(
                    "session expired: open the dashboard again as /?token=TOKEN (token required)",
                ),
                Presented::Bearer(_) | Presented::Query(_) => unauthorized("token refused"),
                Presented::Nothing => unauthorized(
                    "token required: open the dashboard as http://HOST:PORT/?token=TOKEN",
                ),
            }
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

/// The history panel's figures, from the database.
async fn history(State(s): State<AppState>) -> Response {
    let Some(read) = s.dash.history.clone() else {
        return plain(
            StatusCode::NOT_FOUND,
            "no flight history: the service keeps flights in memory only",
        );
    };
    match tokio::task::spawn_blocking(move || read()).await {
        Ok(Ok(panel)) => json(
            StatusCode::OK,
            serde_json::to_string(&panel).unwrap_or_else(|_| "{}".into()),
        ),
        Ok(Err(e)) => {
            tracing::warn!("history panel: {e}");
            plain(
                StatusCode::SERVICE_UNAVAILABLE,
                "the flight history database is away (see the service's log)",
            )
        }
        Err(_) => plain(
            StatusCode::INTERNAL_SERVER_ERROR,
            "history panel task failed",
        ),
    }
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
            HeaderValue::from_static("a=b; skylane_session=xyz"),
        );
        assert_eq!(presented(&h, None), Presented::Session("xyz".into()));
        assert_eq!(
            presented(&h, Some("x=1&token=qq")),
            Presented::Query("qq".into())
        );
        h.insert(header::AUTHORIZATION, HeaderValue::from_static("Bearer tt"));
        assert_eq!(
            presented(&h, Some("token=qq")),
            Presented::Bearer("tt".into())
        );
        // The old cookie that carried the token itself is no longer read.
        let mut old = HeaderMap::new();
        old.insert(
            header::COOKIE,
            HeaderValue::from_static("skylane_token=xyz"),
        );
        assert_eq!(presented(&old, None), Presented::Nothing);
        assert!(valid_id("drone-1.a_b") && !valid_id("") && !valid_id("a/b") && !valid_id("é"));
        assert!(!valid_id(&"a".repeat(MAX_ID_LEN + 1)));
    }

    #[test]
    fn sessions_are_random_bounded_and_expire() {
        let s = Sessions::new(std::time::Duration::from_millis(150));
        let a = s.open();
        let b = s.open();
        assert_ne!(a, b);
        assert_eq!(a.len(), 2 * defaults::HTTP_SESSION_ID_BYTES);
        assert!(s.valid(&a) && s.valid(&b) && !s.valid("0123"));
        let c = s.cookie(&a, true);
        assert!(
            c.contains("HttpOnly") && c.contains("SameSite=Strict") && c.ends_with("; Secure"),
            "{c}"
        );
        assert!(!s.cookie(&a, false).contains("Secure"));
        std::thread::sleep(std::time::Duration::from_millis(200));
        assert!(!s.valid(&a), "expired");
        let s = Sessions::new(std::time::Duration::from_secs(60));
        let first = s.open();
        for _ in 0..defaults::HTTP_MAX_SESSIONS {
            s.open();
        }
        assert!(!s.valid(&first), "the oldest goes past the cap");
        assert_eq!(s.lock().len(), defaults::HTTP_MAX_SESSIONS);
    }
}
