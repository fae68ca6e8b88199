//! The fleet report without a running service (`skylane fleet report --state/--db`, and
//! its fallback when no service answers): from a saved state file, or from the flight
//! history database, read on a thread of its own.

use super::answers::report_from_db;
use super::history::load_state;
use super::TelemetryError;
use crate::report::FleetReport;
use crate::store::{DbSpec, FlightFilter};
use std::path::Path;

/// The database a fleet's telemetry service writes: `db` (fleet.toml's `[telemetry] db`)
/// when given, else the embedded default `<state_dir>/flights.sqlite`.
pub fn fleet_db(db: Option<&str>, state_dir: &Path) -> DbSpec {
    match db {
        Some(d) => DbSpec::parse(d),
        None => DbSpec::Sqlite(state_dir.join(crate::defaults::DB_FILE)),
    }
}

/// The report saved in the state file `path` (an older service's, or a copy), its flights
/// narrowed to those `filter` passes.
pub fn report_from_state(
    path: &Path,
    filter: &FlightFilter,
) -> Result<FleetReport, TelemetryError> {
    let r = load_state(path)?.ok_or_else(|| TelemetryError::State {
        path: path.into(),
        message: "does not exist".into(),
    })?;
    let flights = r
        .flights
        .iter()
        .filter(|x| filter.matches(x))
        .cloned()
        .collect();
    Ok(FleetReport { flights, ..r })
}

/// [`report_from_db`] on a thread of its own: the PostgreSQL client runs its own runtime,
/// which cannot start inside a caller's Tokio runtime.
pub fn report_from_db_apart(
    spec: &DbSpec,
    filter: &FlightFilter,
    storage: bool,
) -> Result<FleetReport, TelemetryError> {
    let (spec, filter) = (spec.clone(), filter.clone());
    std::thread::spawn(move || report_from_db(&spec, &filter, storage))
        .join()
        .map_err(|_| TelemetryError::Task("the database reader panicked".into()))?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fleets_database_is_its_own_or_the_state_folders() {
        let d = fleet_db(None, Path::new("/var/t"));
        assert_eq!(
            d,
            DbSpec::Sqlite(Path::new("/var/t").join(crate::defaults::DB_FILE))
        );
        assert_eq!(
            fleet_db(Some("/x/h.sqlite"), Path::new("/var/t")),
            DbSpec::parse("/x/h.sqlite")
        );
    }

    #[test]
    fn a_missing_state_file_is_named() {
        let e = report_from_state(Path::new("/no/such/state.json"), &FlightFilter::default())
            .expect_err("missing");
        let msg = e.to_string();
        assert!(
            msg.contains("/no/such/state.json") && msg.contains("does not exist"),
            "{msg}"
        );
    }
}
