//! The service's answers: the fleet report (memory and database, each flight once), the
//! rollout gate's query, the report read straight from the database, and the clients that
//! ask a running service.

use super::aggregator::unix_ms;
use super::aggregator::Aggregator;
use super::aggregator::ServiceState;
use super::history::History;
use super::lock;
use super::zerr;
use super::TelemetryError;
use crate::report::Dropped;
use crate::report::FleetReport;
use crate::report::FlightReport;
use crate::store::DbSpec;
use crate::store::FlightFilter;
use crate::store::Store;
use skylane_core::keys;
use skylane_core::rollout::GateFlightsReply;
use skylane_core::rollout::GateQuery;
use skylane_core::rollout::RolloutState;
use skylane_core::rollout::VersionFiguresReply;
use skylane_core::rollout::GATE_QUERY_VERSION;
use skylane_core::rollout::ROLLOUT_VERSION;
use skylane_core::wire::check_version;
use std::collections::BTreeMap;
use std::collections::HashSet;
use std::sync::Mutex;
use std::time::Duration;

/// Largest gate query accepted, bytes (a route, two sha256s and a canary's drones fit in a
/// few kB).
pub const MAX_GATE_QUERY_BYTES: usize = 64 * 1024;

/// The answer to a query on `keys::TELEMETRY_ROLLOUT`: without a payload, the live figures
/// per route and version ([`VersionFiguresReply`], as before); with one, a [`GateQuery`]
/// answered with the ended flights that match ([`GateFlightsReply`]). A payload that is not
/// a gate query of this format version is refused with the reason.
pub fn rollout_answer(agg: &Aggregator, payload: Option<&[u8]>) -> Result<String, String> {
    let payload = payload.filter(|p| !p.is_empty());
    let Some(p) = payload else {
        return serde_json::to_string(&agg.version_figures()).map_err(|e| e.to_string());
    };
    let q = parse_gate_query(p)?;
    serde_json::to_string(&agg.gate_flights(&q)).map_err(|e| e.to_string())
}

/// What `skylane fleet report` asks on `keys::TELEMETRY_REPORT` (JSON payload; none: every
/// flight, as before).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReportQuery {
    /// Which flights.
    #[serde(default)]
    pub filter: FlightFilter,
    /// Whether to add what the database holds.
    #[serde(default)]
    pub storage: bool,
}

/// Largest report query accepted, bytes.
pub const MAX_REPORT_QUERY_BYTES: usize = 16 * 1024;

/// The report for `q`: the flights in memory and those in the database that pass its
/// filter (each once), with the service's counters and the database's status.
pub(super) fn build_report(
    agg: &Mutex<Aggregator>,
    hist: Option<&History>,
    q: &ReportQuery,
) -> FleetReport {
    let (mut parts, memory_keys) = {
        let g = lock(agg);
        let mut parts = g.parts_matching(&q.filter);
        let keys: HashSet<(String, String)> = parts
            .flights
            .iter()
            .map(|f| (f.drone_id.clone(), f.flight_id.clone()))
            .collect();
        parts.in_memory = g.flights.len();
        parts.unwritten = g.unwritten();
        (parts, keys)
    };
    let mut truncated = false;
    let mut storage = None;
    let mut status = None;
    let mut shards = None;
    if let Some(h) = hist {
        let limit = crate::defaults::MAX_REPORT_FLIGHTS.saturating_sub(parts.flights.len());
        match h.read(|st| st.flights(&q.filter, limit, crate::defaults::MAX_REPORT_PATHS)) {
            Ok((rows, cut)) => {
                truncated = cut;
                // A flight still in memory shows the log its row has.
                let logs: std::collections::HashMap<(String, String), crate::report::UploadedLog> =
                    rows.iter()
                        .filter_map(|r| {
                            let l = r.log.clone()?;
                            Some(((r.drone_id.clone(), r.flight_id.clone()), l))
                        })
                        .collect();
                for f in parts.flights.iter_mut() {
                    if let Some(l) = logs.get(&(f.drone_id.clone(), f.flight_id.clone())) {
                        f.log = Some(l.clone());
                    }
                }
                let mut rows: Vec<FlightReport> = rows
                    .into_iter()
                    .filter(|r| !memory_keys.contains(&(r.drone_id.clone(), r.flight_id.clone())))
                    .map(|r| FlightReport {
                        alive: parts.alive.get(&r.drone_id).copied().unwrap_or(false),
                        ..r
                    })
                    .collect();
                rows.append(&mut parts.flights);
                parts.flights = rows;
            }
            Err(e) => tracing::error!("report: {e}"),
        }
        if q.storage {
            match h.read(|st| st.storage()) {
                Ok(s) => storage = Some(s),
                Err(e) => tracing::error!("report storage: {e}"),
            }
        }
        let mut s = h.status.lock().unwrap_or_else(|p| p.into_inner()).clone();
        s.in_memory = parts.in_memory;
        s.waiting = parts.unwritten;
        status = Some(s);
        // The other shards the database knows: their flights in progress are not here.
        let others = match h.read(|st| st.shard_names()) {
            Ok(names) => names.into_iter().filter(|n| n != &h.shard).collect(),
            Err(e) => {
                tracing::error!("report shards: {e}");
                Vec::new()
            }
        };
        shards = Some(crate::report::ShardCoverage {
            answered: vec![h.shard.clone()],
            not_answered: others,
        });
    }
    let mut r = parts.build();
    r.truncated = truncated;
    r.history = status;
    r.storage = storage;
    r.shards = shards;
    r
}

/// The gate's answer: the ended flights in memory and in the database that match (each
/// once; memory's figures win, they may have grown since written).
pub(super) fn gate_answer(
    agg: &Mutex<Aggregator>,
    hist: Option<&History>,
    q: &GateQuery,
) -> Result<GateFlightsReply, String> {
    let mut flights = lock(agg).gate_flights_in_memory(q);
    if let Some(h) = hist {
        let keys: HashSet<(String, String)> = flights
            .iter()
            .map(|f| (f.drone_id.clone(), f.flight_id.clone()))
            .collect();
        let rows = h.read(|st| st.gate(q)).map_err(|e| e.to_string())?;
        flights.extend(
            rows.into_iter()
                .filter(|f| !keys.contains(&(f.drone_id.clone(), f.flight_id.clone()))),
        );
    }
    Ok(crate::report::gate_reply(flights))
}

/// The answer on `keys::TELEMETRY_ROLLOUT` with the database (see [`rollout_answer`]).
pub(super) fn rollout_answer_db(
    agg: &Mutex<Aggregator>,
    hist: Option<&History>,
    payload: Option<&[u8]>,
) -> Result<String, String> {
    let payload = payload.filter(|p| !p.is_empty());
    let Some(p) = payload else {
        let rep = build_report(agg, hist, &ReportQuery::default());
        return serde_json::to_string(&VersionFiguresReply {
            format_version: ROLLOUT_VERSION,
            generated_unix_s: unix_ms() / 1000,
            versions: rep.versions,
        })
        .map_err(|e| e.to_string());
    };
    let q = parse_gate_query(p)?;
    serde_json::to_string(&gate_answer(agg, hist, &q)?).map_err(|e| e.to_string())
}

/// A gate query's payload, checked.
pub(super) fn parse_gate_query(p: &[u8]) -> Result<GateQuery, String> {
    if p.len() > MAX_GATE_QUERY_BYTES {
        return Err(format!(
            "gate query of {} bytes (the limit is {MAX_GATE_QUERY_BYTES})",
            p.len()
        ));
    }
    let q: GateQuery = serde_json::from_slice(p).map_err(|e| format!("not a gate query: {e}"))?;
    check_version("gate query", q.format_version, GATE_QUERY_VERSION).map_err(|e| e.to_string())?;
    Ok(q)
}

/// The fleet report read straight from the database, without a running service: every
/// shard's ended flights (and the flights in progress as last checkpointed) that pass
/// `filter`, and every shard's counters added up.
pub fn report_from_db(
    spec: &DbSpec,
    filter: &FlightFilter,
    storage: bool,
) -> Result<FleetReport, TelemetryError> {
    let mut st = Store::open(spec, false)?;
    let (mut flights, truncated) = st.flights(
        filter,
        crate::defaults::MAX_REPORT_FLIGHTS,
        crate::defaults::MAX_REPORT_PATHS,
    )?;
    let mut state = ServiceState::default();
    let mut rollouts: BTreeMap<String, RolloutState> = BTreeMap::new();
    let mut shards = Vec::new();
    for (shard, json) in st.service_states()? {
        match serde_json::from_str::<ServiceState>(&json) {
            Ok(s) => {
                state.rejected += s.rejected;
                state.dropped = add_dropped(state.dropped, s.dropped);
                for (d, n) in s.throttled {
                    *state.throttled.entry(d).or_default() += n;
                }
                for r in s.rollouts {
                    rollouts.insert(r.route.clone(), r);
                }
                state.drones.extend(s.drones);
                shards.push(shard);
            }
            Err(e) => tracing::warn!(
                shard,
                db = st.name(),
                "saved service state does not read: {e}"
            ),
        }
    }
    let keys: HashSet<(String, String)> = flights
        .iter()
        .map(|f| (f.drone_id.clone(), f.flight_id.clone()))
        .collect();
    for s in &shards {
        for f in st.in_progress(s)? {
            if !keys.contains(&(f.drone_id.clone(), f.flight_id.clone())) && filter.matches(&f) {
                let f = if filter.paths {
                    f
                } else {
                    FlightReport {
                        path: Vec::new(),
                        ..f
                    }
                };
                flights.push(f);
            }
        }
    }
    let alive: BTreeMap<String, bool> = state.drones.iter().map(|d| (d.clone(), false)).collect();
    let mut r = FleetReport::build(flights, &alive, state.rejected)
        .with_dropped(state.dropped)
        .with_rollouts(rollouts.into_values().collect());
    r.throttled = state.throttled;
    r.truncated = truncated;
    if storage {
        r.storage = Some(st.storage()?);
    }
    Ok(r)
}

pub(crate) fn add_dropped(a: Dropped, b: Dropped) -> Dropped {
    Dropped {
        oversized: a.oversized + b.oversized,
        unknown_drones: a.unknown_drones + b.unknown_drones,
        unknown_flights: a.unknown_flights + b.unknown_flights,
        over_budget: a.over_budget + b.over_budget,
        implausible_seq: a.implausible_seq + b.implausible_seq,
        not_finite: a.not_finite + b.not_finite,
        overload: a.overload + b.overload,
        throttled: a.throttled + b.throttled,
        after_end: a.after_end + b.after_end,
        db_backlog: a.db_backlog + b.db_backlog,
    }
}

/// Asks every running telemetry service (each shard of the fleet) for the report of the
/// flights `q` selects and merges their answers ([`crate::report::merge_shard_reports`]:
/// each flight once; `expected` names the shards fleet.toml lists, so one that did not
/// answer is named); `None` when none answered in `timeout`. When every service that
/// answered refused the query, the refusal is the error.
pub async fn query_report_with(
    session: &zenoh::Session,
    q: &ReportQuery,
    timeout: Duration,
    expected: &[String],
) -> Result<Option<FleetReport>, TelemetryError> {
    let body = serde_json::to_vec(q).map_err(zerr)?;
    let replies = session
        .get(keys::TELEMETRY_REPORT)
        .payload(body)
        // Every shard's queryable, and every answer kept (all come on one key).
        .target(zenoh::query::QueryTarget::All)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(zerr)?;
    let mut reports = Vec::new();
    let mut refused = None;
    while let Ok(r) = replies.recv_async().await {
        match r.into_result() {
            Ok(s) => match serde_json::from_slice::<FleetReport>(&s.payload().to_bytes()) {
                Ok(rep) => reports.push(rep),
                Err(e) => tracing::warn!("a telemetry service's report does not parse: {e}"),
            },
            Err(e) => refused = Some(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
        }
    }
    if reports.is_empty() {
        if let Some(e) = refused {
            return Err(TelemetryError::Zenoh(format!(
                "the telemetry service refused the report query: {e}"
            )));
        }
    }
    Ok(crate::report::merge_shard_reports(reports, expected))
}

/// Asks a running telemetry service for its report; `None` when none answered in `timeout`.
pub async fn query_report(
    session: &zenoh::Session,
    timeout: Duration,
) -> Result<Option<FleetReport>, TelemetryError> {
    let replies = session
        .get(keys::TELEMETRY_REPORT)
        .timeout(timeout)
        .await
        .map_err(zerr)?;
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.into_result() {
            let rep: FleetReport = serde_json::from_slice(&s.payload().to_bytes()).map_err(zerr)?;
            return Ok(Some(rep));
        }
    }
    Ok(None)
}

/// [`history_panel`] behind a cache shared by every dashboard: a reading younger than
/// [`crate::defaults::HISTORY_PANEL_FRESH`] is served again instead of reading the database.
pub(super) fn cached_history_panel(hist: std::sync::Arc<History>) -> crate::http::HistoryPanelFn {
    let last: std::sync::Mutex<Option<(std::time::Instant, crate::http::HistoryPanel)>> =
        std::sync::Mutex::new(None);
    std::sync::Arc::new(move || {
        let mut g = last.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((at, panel)) = g.as_ref() {
            if at.elapsed() < crate::defaults::HISTORY_PANEL_FRESH {
                return Ok(panel.clone());
            }
        }
        let panel = history_panel(&hist)?;
        *g = Some((std::time::Instant::now(), panel.clone()));
        Ok(panel)
    })
}

/// The dashboard's history panel from the database: the daily trend of the last
/// [`crate::defaults::HISTORY_PANEL_DAYS`] days (as `skylane fleet report --trend day`) and
/// the most recent ended flights.
pub(super) fn history_panel(hist: &History) -> Result<crate::http::HistoryPanel, String> {
    use crate::defaults::{HISTORY_PANEL_DAYS, HISTORY_PANEL_FLIGHTS, HISTORY_PANEL_RECENT};
    let since = unix_ms().saturating_sub(HISTORY_PANEL_DAYS * 86_400_000);
    let filter = FlightFilter {
        since_unix_ms: Some(since),
        ..Default::default()
    };
    let (flights, truncated) = hist
        .read(|st| st.flights(&filter, HISTORY_PANEL_FLIGHTS, 0))
        .map_err(|e| e.to_string())?;
    let trend = crate::query::trend(&flights, crate::query::Period::Day);
    let mut recent: Vec<FlightReport> = flights
        .iter()
        .filter(|f| f.ended_unix_ms.is_some())
        .cloned()
        .collect();
    recent.sort_by_key(|f| std::cmp::Reverse(f.ended_unix_ms));
    recent.truncate(HISTORY_PANEL_RECENT);
    Ok(crate::http::HistoryPanel {
        trend,
        recent,
        flights: flights.len(),
        truncated,
    })
}
