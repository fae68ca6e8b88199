//! The fleet's router as a router-mode Zenoh session (`skylane router --config FILE`): the
//! same configuration file the real `zenohd` runs (`zenohd -c FILE`), with the same kind of
//! overrides (`--listen`, `--cfg KEY:VALUE`), and `--certs DIR` to point the file's TLS
//! paths at a certificate folder elsewhere than the deployed `/etc/skylane/tls`.
//!
//! Access control and TLS are Zenoh's own (its routing layer enforces them in any router
//! session, plugins or not), so what a test runs with this is what `zenohd` enforces.

use crate::config::{parse_override, Mode, TlsIdentity, ZenohConfigError, ZenohSettings};
use std::path::PathBuf;

/// Errors of the router.
#[derive(Debug, thiserror::Error)]
pub enum RouterError {
    /// Its configuration.
    #[error(transparent)]
    Config(#[from] ZenohConfigError),
    /// Zenoh did not start it.
    #[error("zenoh router: {0}")]
    Zenoh(String),
}

/// `skylane router` flags (those of `zenohd` that skylane uses).
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct RouterArgs {
    /// The router's json5 configuration (deploy/zenohd/router.json5, generated from
    /// fleet.toml by `skylane certs init`).
    #[arg(long, short = 'c', value_name = "FILE")]
    pub config: PathBuf,
    /// Endpoint to listen on instead of the file's (repeatable), e.g. tls/127.0.0.1:7447.
    #[arg(long, short = 'l', value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// A certificate folder made by `skylane certs init`: its ca.pem and the certificate of
    /// --identity replace the file's TLS paths.
    #[arg(long, value_name = "DIR")]
    pub certs: Option<PathBuf>,
    /// The router's certificate in --certs.
    #[arg(long, value_name = "NAME", default_value = crate::defaults::ROUTER_ID)]
    pub identity: String,
    /// Any other change, as KEY:VALUE with a json5 value (as `zenohd --cfg`), e.g.
    /// 'transport/link/tx/lease:4000' (repeatable).
    #[arg(long, value_name = "KEY:VALUE")]
    pub cfg: Vec<String>,
}

impl RouterArgs {
    /// The router's settings: the file, in router mode, with the overrides.
    pub fn settings(&self) -> Result<ZenohSettings, ZenohConfigError> {
        let overrides = self
            .cfg
            .iter()
            .map(|c| parse_override(c))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(ZenohSettings {
            file: Some(self.config.clone()),
            mode: Some(Mode::Router),
            connect: Vec::new(),
            listen: self.listen.clone(),
            tls: self
                .certs
                .as_ref()
                .map(|d| TlsIdentity::in_folder(d, &self.identity)),
            overrides,
        })
    }
}

/// A running router.
pub struct Router {
    session: zenoh::Session,
    listening: Vec<String>,
}

impl std::fmt::Debug for Router {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Router")
            .field("zid", &self.session.zid())
            .field("listening", &self.listening)
            .finish()
    }
}

impl Router {
    /// Starts the router of `settings` (its mode is forced to router).
    pub async fn start(settings: &ZenohSettings) -> Result<Self, RouterError> {
        let mut s = settings.clone();
        s.mode = Some(Mode::Router);
        let cfg = s.build()?;
        let listening = cfg
            .get_json("listen/endpoints")
            .ok()
            .and_then(|j| serde_json::from_str::<serde_json::Value>(&j).ok())
            .map(|v| {
                let mut out = Vec::new();
                collect(&v, &mut out);
                out
            })
            .unwrap_or_default();
        let session = zenoh::open(cfg)
            .await
            .map_err(|e| RouterError::Zenoh(e.to_string()))?;
        Ok(Self { session, listening })
    }

    /// The endpoints it was told to listen on.
    pub fn listening(&self) -> &[String] {
        &self.listening
    }

    /// Its Zenoh id.
    pub fn zid(&self) -> String {
        self.session.zid().to_string()
    }

    /// Stops it (every link closes).
    pub async fn close(self) -> Result<(), RouterError> {
        self.session
            .close()
            .await
            .map_err(|e| RouterError::Zenoh(e.to_string()))
    }
}

/// Runs the router of `settings` until `shutdown`, reloading it when its configuration file
/// changes: every [`ROUTER_RELOAD_CHECK`](crate::defaults::ROUTER_RELOAD_CHECK) the file is
/// read; new text that builds a valid configuration closes the router and opens it again
/// with it (how a revoked certificate's access ends: [`crate::certs::revoke`]); text that
/// does not is logged and the running router kept. `on_start` hears each start.
pub async fn run_reloading(
    settings: &ZenohSettings,
    shutdown: impl std::future::Future<Output = ()>,
    mut on_start: impl FnMut(&Router),
) -> Result<(), RouterError> {
    use crate::defaults::{ROUTER_RELOAD_CHECK, ROUTER_REOPEN_WITHIN};
    let read = |p: &Option<PathBuf>| p.as_ref().and_then(|p| std::fs::read(p).ok());
    let mut loaded = read(&settings.file);
    let mut router = Router::start(settings).await?;
    on_start(&router);
    tokio::pin!(shutdown);
    let mut tick = tokio::time::interval(ROUTER_RELOAD_CHECK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            () = &mut shutdown => break,
            _ = tick.tick() => {}
        }
        let now = read(&settings.file);
        if now.is_none() || now == loaded {
            continue;
        }
        loaded = now;
        if let Err(e) = settings.build() {
            tracing::error!(
                "router configuration changed but is not valid; keeping the running one: {e}"
            );
            continue;
        }
        tracing::info!("router configuration changed: reloading");
        router.close().await?;
        let deadline = tokio::time::Instant::now() + ROUTER_REOPEN_WITHIN;
        router = loop {
            match Router::start(settings).await {
                Ok(r) => break r,
                Err(e) if tokio::time::Instant::now() < deadline => {
                    tracing::debug!("router reopening: {e}");
                    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
                }
                Err(e) => return Err(e),
            }
        };
        on_start(&router);
    }
    router.close().await
}

fn collect(v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::String(s) => out.push(s.clone()),
        serde_json::Value::Array(a) => a.iter().for_each(|x| collect(x, out)),
        serde_json::Value::Object(o) => o.values().for_each(|x| collect(x, out)),
        _ => {}
    }
}
