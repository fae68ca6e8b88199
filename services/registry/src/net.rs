//! Zenoh session settings shared by the registry, its client and the CLI: peer mode,
//! explicit TCP endpoints (no multicast scouting), fast reconnection.

use std::path::Path;
use std::time::Duration;

/// How often a peer retries a `connect` endpoint that is down, at first (then doubling up
/// to [`CONNECT_RETRY_MAX`]); short so a restarted registry is found again within seconds.
pub const CONNECT_RETRY_INIT: Duration = Duration::from_millis(250);
/// Longest wait between two connection attempts.
pub const CONNECT_RETRY_MAX: Duration = Duration::from_millis(2000);

/// A Zenoh setting was refused.
#[derive(Debug, thiserror::Error)]
#[error("zenoh config {key}: {message}")]
pub struct ZenohConfigError {
    /// The setting.
    pub key: String,
    /// Zenoh's message.
    pub message: String,
}

/// Where a session listens and what it connects to.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Endpoints {
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
}

fn set(cfg: &mut zenoh::Config, key: &str, value: &str) -> Result<(), ZenohConfigError> {
    cfg.insert_json5(key, value).map_err(|e| ZenohConfigError {
        key: key.into(),
        message: e.to_string(),
    })
}

/// Builds a peer config: from `file` (a json5 Zenoh config) when given, else Zenoh's
/// defaults; then multicast scouting off, the endpoints in `ep` (when non-empty they replace
/// the file's), and short connect retries.
pub fn peer_config(file: Option<&Path>, ep: &Endpoints) -> Result<zenoh::Config, ZenohConfigError> {
    let mut cfg = match file {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| ZenohConfigError {
            key: p.display().to_string(),
            message: e.to_string(),
        })?,
        None => {
            let mut c = zenoh::Config::default();
            // Zenoh's default peer listens on every interface; listen only where asked.
            set(&mut c, "listen/endpoints", "[]")?;
            c
        }
    };
    set(&mut cfg, "mode", "\"peer\"")?;
    set(&mut cfg, "scouting/multicast/enabled", "false")?;
    let json = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
    if !ep.listen.is_empty() {
        set(&mut cfg, "listen/endpoints", &json(&ep.listen))?;
    }
    if !ep.connect.is_empty() {
        set(&mut cfg, "connect/endpoints", &json(&ep.connect))?;
    }
    let retry = format!(
        "{{\"period_init_ms\": {}, \"period_max_ms\": {}, \"period_increase_factor\": 2.0}}",
        CONNECT_RETRY_INIT.as_millis(),
        CONNECT_RETRY_MAX.as_millis()
    );
    set(&mut cfg, "connect/retry", &retry)?;
    Ok(cfg)
}

/// Waits until `session` has at least `n` Zenoh peers or routers connected, or `timeout`
/// passes; true when reached. (A peer's `connect` runs in the background: a query sent
/// before the link is up finds no one.)
pub async fn wait_for_peers(session: &zenoh::Session, n: usize, timeout: Duration) -> bool {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let peers =
            session.info().peers_zid().await.count() + session.info().routers_zid().await.count();
        if peers >= n {
            return true;
        }
        if tokio::time::Instant::now() >= deadline {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_build_and_repository_files_parse() {
        let ep = Endpoints {
            listen: vec!["tcp/127.0.0.1:0".into()],
            connect: vec!["tcp/127.0.0.1:1".into()],
        };
        peer_config(None, &ep).expect("default");
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        for f in [
            "fleet-config/zenoh/registry.json5",
            "fleet-config/zenoh/telemetry.json5",
            "fleet-config/zenoh/drone.json5",
        ] {
            peer_config(Some(&root.join(f)), &ep).unwrap_or_else(|e| panic!("{f}: {e}"));
        }
        zenoh::Config::from_file(root.join("deploy/zenohd/router.json5")).expect("router config");
    }
}
