//! What every ground command of the CLI shares: fleet.toml, a Tokio runtime, the Zenoh
//! client (from the Zenoh flags when given, else as fleet.toml's operator: its config, the
//! router, the operator's certificate, all from the one builder of `skylane-zenoh`), and
//! the registry's rescan announcement.

use anyhow::{bail, Context, Result};
use skylane_registry::fleet::{default_fleet_file, FleetConfig};
use skylane_zenoh::defaults::OPERATOR_ID;
use skylane_zenoh::{wait_for_peers, ZenohArgs};
use std::path::Path;
use std::time::Duration;

/// How long the CLI waits to reach a ground service.
pub(crate) const SERVICE_WAIT: Duration = Duration::from_secs(3);

pub(crate) fn load_fleet(p: Option<&Path>) -> Result<FleetConfig> {
    let path = p.map(Path::to_path_buf).unwrap_or_else(default_fleet_file);
    FleetConfig::load(&path).with_context(|| format!("fleet config {}", path.display()))
}

pub(crate) fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("tokio runtime")
}

pub(crate) fn unix_date(t: u64) -> String {
    humantime::format_rfc3339_seconds(std::time::UNIX_EPOCH + Duration::from_secs(t)).to_string()
}

pub(crate) fn report_skipped(skipped: &[skylane_registry::store::Skipped]) {
    for s in skipped {
        eprintln!("skipped {}: {}", s.path.display(), s.why);
    }
}

/// The Zenoh settings of a command-line client: the flags when any is given, else fleet
/// `f`'s operator.
pub fn client_settings(
    flags: &ZenohArgs,
    f: &Result<FleetConfig>,
) -> Result<skylane_zenoh::ZenohSettings> {
    if flags.zenoh_config.is_some() || !flags.connect.is_empty() {
        return Ok(flags.settings(OPERATOR_ID));
    }
    match f {
        Ok(f) => Ok(f.operator_args().settings(OPERATOR_ID)),
        Err(e) => bail!("no --connect or --zenoh-config, and no fleet config: {e:#}"),
    }
}

/// A Zenoh session of a command-line client.
pub async fn open_client(s: &skylane_zenoh::ZenohSettings) -> Result<zenoh::Session> {
    let cfg = s.build()?;
    zenoh::open(cfg)
        .await
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))
}

/// Where a client connects, for messages.
pub(crate) fn target(s: &skylane_zenoh::ZenohSettings) -> String {
    if s.connect.is_empty() {
        "the configured router".to_string()
    } else {
        s.connect.join(", ")
    }
}

pub(crate) fn notify_registry(s: &skylane_zenoh::ZenohSettings) -> Result<bool> {
    runtime()?.block_on(async {
        let session = open_client(s).await?;
        let reached = wait_for_peers(&session, 1, SERVICE_WAIT).await;
        let answered = if reached {
            skylane_registry::service::request_rescan(&session, SERVICE_WAIT)
                .await?
                .is_some()
        } else {
            false
        };
        let _ = session.close().await;
        Ok(answered)
    })
}
