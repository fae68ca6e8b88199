//! `skylane fleet report`: the fleet accuracy report, from the running telemetry service,
//! a saved state or the flight history database.

use crate::cmd_client::{client_settings, load_fleet, open_client, runtime, target, SERVICE_WAIT};
use anyhow::{Context, Result};
use skylane_registry::fleet::FleetConfig;
use skylane_zenoh::{wait_for_peers, ZenohArgs};
use std::path::{Path, PathBuf};

/// What `skylane fleet report` prints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ReportFormat {
    /// Text tables (and the JSON, Markdown and plot files).
    Text,
    /// The report as JSON.
    Json,
    /// The report as Markdown.
    Markdown,
    /// One row per flight (or per trend row).
    Csv,
}

/// `skylane fleet report`'s arguments past fleet.toml and Zenoh.
pub(crate) struct ReportArgs {
    pub(crate) state: Option<PathBuf>,
    pub(crate) db: Option<String>,
    pub(crate) out: Option<PathBuf>,
    pub(crate) filter: skylane_telemetry::store::FlightFilter,
    pub(crate) format: ReportFormat,
    pub(crate) trend: Option<skylane_telemetry::query::Period>,
    pub(crate) storage: bool,
}

pub(crate) fn report(fleet: Option<&Path>, zenoh: &ZenohArgs, a: ReportArgs) -> Result<()> {
    use skylane_telemetry::service::ReportQuery;
    let f = load_fleet(fleet);
    let routes_dir = f
        .as_ref()
        .map(|f| f.telemetry.routes_dir.clone())
        .unwrap_or_else(|_| skylane_core::default_routes_dir());
    let query = ReportQuery {
        filter: a.filter.clone(),
        storage: a.storage,
    };
    let rep = fetch_report(zenoh, &a, &f, &query)?;
    let out_dir = match (&a.out, &f) {
        (Some(o), _) => o.clone(),
        (None, Ok(f)) => f.telemetry.state_dir.join("report"),
        (None, Err(_)) => PathBuf::from("fleet-report"),
    };
    if a.storage {
        let s = rep
            .storage
            .as_ref()
            .context("the telemetry service has no flight history database (memory only)")?;
        print_storage(s, a.format)?;
        return Ok(());
    }
    if let Some(period) = a.trend {
        let rows = skylane_telemetry::query::trend(&rep.flights, period);
        let table = |format: &str| skylane_telemetry::query::trend_table(&rows, format);
        match a.format {
            ReportFormat::Json => println!("{}", serde_json::to_string_pretty(&rows)?),
            ReportFormat::Csv => print!("{}", table("csv")),
            ReportFormat::Markdown => print!("{}", table("markdown")),
            ReportFormat::Text => print!("{}", table("text")),
        }
        std::fs::create_dir_all(&out_dir)
            .with_context(|| format!("creating {}", out_dir.display()))?;
        let png = out_dir.join("trend-mctd.png");
        skylane_telemetry::query::plot_trend(&rows, &png)?;
        eprintln!("plot of MCTD over time per route: {}", png.display());
        return Ok(());
    }
    match a.format {
        ReportFormat::Json => println!("{}", serde_json::to_string_pretty(&rep)?),
        ReportFormat::Csv => print!("{}", skylane_telemetry::query::flights_csv(&rep)),
        ReportFormat::Markdown => print!("{}", rep.to_markdown(&[])),
        ReportFormat::Text => {
            print!("{}", rep.to_text());
            if rep.truncated {
                println!("(more flights matched than one report carries: the newest {} are shown; narrow it with --since, --route, ...)", rep.flights.len());
            }
            let w = skylane_telemetry::report::write_report(&rep, &out_dir, &routes_dir)?;
            println!("wrote {} and {}", w.json.display(), w.markdown.display());
            for (route, p) in &w.plots {
                println!("plot of route {route}: {}", p.display());
            }
        }
    }
    if a.format != ReportFormat::Text && a.out.is_some() {
        let w = skylane_telemetry::report::write_report(&rep, &out_dir, &routes_dir)?;
        eprintln!("wrote {} and {}", w.json.display(), w.markdown.display());
    }
    Ok(())
}

/// The report: from a state file (`--state`), a database (`--db`), or the telemetry
/// service(s) over Zenoh, falling back to the database fleet.toml names when none answers.
fn fetch_report(
    zenoh: &ZenohArgs,
    a: &ReportArgs,
    f: &Result<FleetConfig>,
    query: &skylane_telemetry::service::ReportQuery,
) -> Result<skylane_telemetry::FleetReport> {
    use skylane_telemetry::service::{fleet_db, report_from_db_apart, report_from_state};
    use skylane_telemetry::store::DbSpec;
    Ok(if let Some(s) = &a.state {
        report_from_state(s, &a.filter)?
    } else if let Some(d) = &a.db {
        let spec = DbSpec::parse(d);
        report_from_db_apart(&spec, &a.filter, a.storage)
            .with_context(|| format!("reading the flight history {}", spec.describe()))?
    } else {
        let client = client_settings(zenoh, f)?;
        let ep = target(&client);
        // Every shard fleet.toml names answers (or is named as not answering).
        let shards: Vec<String> = f
            .as_ref()
            .map(|f| f.telemetry.shards.iter().map(|s| s.name.clone()).collect())
            .unwrap_or_default();
        let got = runtime()?.block_on(async {
            let session = open_client(&client).await?;
            let r = if wait_for_peers(&session, 1, SERVICE_WAIT).await {
                // Several endpoints (one per shard, no router between): give each a
                // moment to connect too, so that every shard is asked.
                if client.connect.len() > 1 {
                    wait_for_peers(&session, client.connect.len(), SERVICE_WAIT).await;
                }
                skylane_telemetry::service::query_report_with(
                    &session,
                    query,
                    SERVICE_WAIT,
                    &shards,
                )
                .await?
            } else {
                None
            };
            let _ = session.close().await;
            anyhow::Ok(r)
        })?;
        match got {
            Some(r) => r,
            None => {
                // Read the database the service writes.
                let spec = f
                    .as_ref()
                    .ok()
                    .map(|f| fleet_db(f.telemetry.db.as_deref(), &f.telemetry.state_dir))
                    .with_context(|| format!("no telemetry service answered at {ep}, and no fleet.toml names its database (--db)"))?;
                eprintln!(
                    "no telemetry service answered at {ep}; reading its database {}",
                    spec.describe()
                );
                report_from_db_apart(&spec, &a.filter, a.storage).with_context(|| {
                    format!(
                        "no telemetry service answered at {ep}, and its database {} does not read",
                        spec.describe()
                    )
                })?
            }
        }
    })
}

/// `--storage`: the flight history database's figures.
fn print_storage(s: &skylane_telemetry::store::StorageStats, format: ReportFormat) -> Result<()> {
    if format == ReportFormat::Json {
        println!("{}", serde_json::to_string_pretty(s)?);
    } else {
        let when = |v: Option<u64>| v.map_or("-".to_string(), skylane_telemetry::query::date_of);
        println!(
            "database: {} ({}, schema {})",
            s.db, s.engine, s.schema_version
        );
        println!("flights (rows): {}", s.flights);
        println!(
            "paths kept: {} ({} bytes compressed), oldest from {}",
            s.paths,
            s.path_bytes,
            when(s.oldest_path_unix_ms)
        );
        println!("flights in progress checkpointed: {}", s.in_progress);
        println!("bytes on disk: {}", s.bytes);
        println!("oldest flight: {}", when(s.oldest_flight_unix_ms));
        println!("paths are kept {} days", s.path_retention_s / 86_400);
    }
    Ok(())
}
