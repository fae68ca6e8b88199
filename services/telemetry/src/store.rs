//! Flight history in a database: every ended flight a row of `flights` (its figures as the
//! ground judged them, and the whole [`FlightReport`] without its path as JSON, so a report
//! rebuilt from the row is the one the service made), its flown path beside it in
//! `flight_paths` (zlib-compressed `f64` triples), the flights in progress checkpointed in
//! `in_progress` / `in_progress_paths` (their new samples in chunks), and each shard's
//! counters in `service_state`. The schema and example queries are in
//! `docs/flight-history.md`; the migrations are `services/telemetry/migrations/`.
//!
//! ## Two engines, one layer
//! The embedded default is SQLite in WAL mode, one file in the telemetry state folder
//! ([`crate::defaults::DB_FILE`]); a fleet that outgrows one machine points every telemetry
//! shard at one PostgreSQL (`--db postgres://...`). Both run behind one small trait,
//! [`Sql`] (execute, query rows, run a script, bytes used), and every statement the service
//! runs is written once, in the SQL both engines speak (`$1` parameters, `ON CONFLICT ...
//! DO UPDATE`, `BIGINT`/`TEXT`/`DOUBLE PRECISION` values); [`Store`] holds the logic.
//!
//! Crates: `rusqlite` with `bundled` (SQLite compiled in: nothing to install, the same
//! SQLite everywhere) and the synchronous `postgres` client. Both are plain blocking
//! clients, which is what the service needs: one writer thread, and queries on Tokio's
//! blocking pool. `sqlx` would bring its macros, its async pools and every driver's
//! dependencies to compile (minutes more on the 2-core CI), for no gain here.
//!
//! ## Faults
//! Every error names the database ([`StoreError`]): a file that is not a database (it is
//! never replaced: the service refuses to start and says so), a lock held too long
//! ([`crate::defaults::DB_BUSY_TIMEOUT`]), a read-only or full disk, a PostgreSQL that does
//! not answer, a schema newer than this binary knows.

use crate::report::FlightReport;
use crate::report::UploadedLog;
use serde::{Deserialize, Serialize};
use skylane_core::rollout::{GateFlight, GateQuery};
use std::io::{Read, Write};
use std::path::PathBuf;

mod check;
mod sql;
pub use check::checkpoint_batch_round_trip;
use sql::{Postgres, Sqlite};
pub use sql::{RowGet, Sql, Val};

/// The PostgreSQL advisory lock the migrations hold (any number unique to skylane).
const PG_MIGRATION_LOCK: i64 = 0x736b_796c_616e;

/// Schema version this binary writes (the newest migration).
pub const SCHEMA_VERSION: i64 = 2;

/// The migrations, oldest first: (version, SQLite script, PostgreSQL script).
const MIGRATIONS: &[(i64, &str, &str)] = &[
    (
        1,
        include_str!("../migrations/sqlite/0001_flight_history.sql"),
        include_str!("../migrations/postgres/0001_flight_history.sql"),
    ),
    (
        2,
        include_str!("../migrations/sqlite/0002_flight_logs.sql"),
        include_str!("../migrations/postgres/0002_flight_logs.sql"),
    ),
];

/// Errors of the flight history database; each names the database.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database failed (cannot open, locked, disk full or read-only, gone away, a
    /// statement failed).
    #[error("database {db}: {message}")]
    Db {
        /// Which database (a file, or a PostgreSQL URL without its password).
        db: String,
        /// What failed.
        message: String,
    },
    /// The database's schema is newer than this binary.
    #[error("database {db}: its schema is version {found}, newer than this binary's {supported}: run a newer skylane (nothing was changed)")]
    TooNew {
        /// Which database.
        db: String,
        /// Its schema version.
        found: i64,
        /// This binary's.
        supported: i64,
    },
    /// A row that does not read back.
    #[error("database {db}: flight {drone}/{flight}: {message}")]
    BadRow {
        /// Which database.
        db: String,
        /// Drone.
        drone: String,
        /// Flight.
        flight: String,
        /// What is wrong.
        message: String,
    },
}

impl StoreError {
    fn db(db: &str, e: impl std::fmt::Display) -> Self {
        StoreError::Db {
            db: db.to_string(),
            message: e.to_string(),
        }
    }
}

/// Which database: the SQLite file, or a PostgreSQL connection URL.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DbSpec {
    /// An SQLite file.
    Sqlite(PathBuf),
    /// A PostgreSQL URL (`postgres://user@host:port/db`).
    Postgres(String),
}

impl DbSpec {
    /// `postgres://...` or `postgresql://...` is PostgreSQL; anything else is an SQLite
    /// file path.
    pub fn parse(s: &str) -> Self {
        if s.starts_with("postgres://") || s.starts_with("postgresql://") {
            DbSpec::Postgres(s.to_string())
        } else {
            DbSpec::Sqlite(PathBuf::from(s))
        }
    }

    /// The database's name for messages: the file, or the URL with any password masked.
    pub fn describe(&self) -> String {
        match self {
            DbSpec::Sqlite(p) => p.display().to_string(),
            DbSpec::Postgres(u) => mask_password(u),
        }
    }

    /// The engine's name (`sqlite`, `postgres`).
    pub fn engine(&self) -> &'static str {
        match self {
            DbSpec::Sqlite(_) => "sqlite",
            DbSpec::Postgres(_) => "postgres",
        }
    }
}

/// `postgres://user:secret@host/db` as `postgres://user:***@host/db`.
fn mask_password(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let Some((auth, host)) = rest.split_once('@') else {
        return url.to_string();
    };
    match auth.split_once(':') {
        Some((user, _)) => format!("{scheme}://{user}:***@{host}"),
        None => url.to_string(),
    }
}

// ---- paths ----------------------------------------------------------------------------------

/// A path as stored: zlib of its little-endian `f64` triples.
pub fn encode_path(path: &[[f64; 3]]) -> Vec<u8> {
    let mut raw = Vec::with_capacity(path.len() * 24);
    for p in path {
        for v in p {
            raw.extend_from_slice(&v.to_le_bytes());
        }
    }
    let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
    // Writing into a Vec cannot fail.
    let _ = z.write_all(&raw);
    z.finish().unwrap_or_default()
}

/// A stored path back; an error when it is not one.
pub fn decode_path(blob: &[u8]) -> Result<Vec<[f64; 3]>, String> {
    let mut raw = Vec::new();
    flate2::read::ZlibDecoder::new(blob)
        .read_to_end(&mut raw)
        .map_err(|e| format!("path does not decompress: {e}"))?;
    if raw.len() % 24 != 0 {
        return Err(format!("path of {} bytes is not whole triples", raw.len()));
    }
    Ok(raw
        .chunks_exact(24)
        .map(|c| {
            let f = |i: usize| {
                let mut b = [0u8; 8];
                b.copy_from_slice(&c[i * 8..i * 8 + 8]);
                f64::from_le_bytes(b)
            };
            [f(0), f(1), f(2)]
        })
        .collect())
}

// ---- the store -------------------------------------------------------------------------------

/// Which flights a report asks for (every field optional: none is everything).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FlightFilter {
    /// Ended at or after this, ms since the Unix epoch.
    #[serde(default)]
    pub since_unix_ms: Option<u64>,
    /// Ended before this, ms since the Unix epoch.
    #[serde(default)]
    pub until_unix_ms: Option<u64>,
    /// Route.
    #[serde(default)]
    pub route: Option<String>,
    /// Drone.
    #[serde(default)]
    pub drone: Option<String>,
    /// Model version the flight counts for.
    #[serde(default)]
    pub model_version: Option<u64>,
    /// Outcome (`completed`, `drifted`, ...).
    #[serde(default)]
    pub outcome: Option<String>,
    /// Whether the flights' paths come too (for the plots).
    #[serde(default)]
    pub paths: bool,
}

impl FlightFilter {
    /// Whether a flight (in memory, not yet written) passes the filter; a flight in
    /// progress passes the time bounds only when none is set.
    pub fn matches(&self, f: &FlightReport) -> bool {
        let end = f.ended_unix_ms;
        let timed = self.since_unix_ms.is_some() || self.until_unix_ms.is_some();
        (!timed
            || end.is_some_and(|e| {
                self.since_unix_ms.is_none_or(|s| e >= s)
                    && self.until_unix_ms.is_none_or(|u| e < u)
            }))
            && self.route.as_ref().is_none_or(|r| &f.route == r)
            && self.drone.as_ref().is_none_or(|d| &f.drone_id == d)
            && self
                .model_version
                .is_none_or(|v| f.counted_model().map(|(cv, _)| cv) == Some(v))
            && self
                .outcome
                .as_ref()
                .is_none_or(|o| f.outcome.as_deref() == Some(o.as_str()))
    }
}

/// What the database holds (`skylane fleet report --storage`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StorageStats {
    /// The database (file or URL).
    pub db: String,
    /// `sqlite` or `postgres`.
    pub engine: String,
    /// Its schema version.
    pub schema_version: i64,
    /// Ended flights (rows of `flights`).
    pub flights: u64,
    /// Paths kept (rows of `flight_paths`).
    pub paths: u64,
    /// Flights in progress checkpointed.
    pub in_progress: u64,
    /// Bytes on disk.
    pub bytes: u64,
    /// Bytes of the kept paths (compressed).
    pub path_bytes: u64,
    /// End of the oldest flight whose path is kept, ms since the Unix epoch.
    pub oldest_path_unix_ms: Option<u64>,
    /// End of the oldest flight, ms since the Unix epoch.
    pub oldest_flight_unix_ms: Option<u64>,
    /// How long paths are kept, seconds.
    pub path_retention_s: u64,
}

/// A flight in progress to checkpoint: its figures so far (no path) and the samples of its
/// path from `first` on that the last checkpoint did not have.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// The figures (path empty).
    pub report: FlightReport,
    /// Index of the first new path point.
    pub first: usize,
    /// The new path points.
    pub points: Vec<[f64; 3]>,
}

const FLIGHT_COLUMNS: &str =
    "drone_id, flight_id, route, route_known, model_version, model_sha256, \
    started_unix_ms, ended_unix_ms, outcome, outcome_detail, drone_outcome, mwmd_m, mctd_m, xtd_m, \
    max_cross_track_m, waypoints_passed, samples, missing, late, duplicates, shard, report";

/// The columns of a flight's uploaded log, beside a `flights` row (none: no log).
const LOG_COLUMNS: &str = "(SELECT l.file FROM flight_logs l WHERE l.drone_id = flights.drone_id AND l.flight_id = flights.flight_id), (SELECT l.bytes FROM flight_logs l WHERE l.drone_id = flights.drone_id AND l.flight_id = flights.flight_id), (SELECT l.sha256 FROM flight_logs l WHERE l.drone_id = flights.drone_id AND l.flight_id = flights.flight_id), (SELECT l.uploaded_unix_ms FROM flight_logs l WHERE l.drone_id = flights.drone_id AND l.flight_id = flights.flight_id)";

/// The uploaded log in columns `at..at+4` (file, bytes, sha256, uploaded_unix_ms).
fn log_of_row(r: &dyn RowGet, at: usize) -> Result<Option<UploadedLog>, String> {
    let Some(file) = r.text(at)? else {
        return Ok(None);
    };
    Ok(Some(UploadedLog {
        file,
        bytes: r.int(at + 1)?.unwrap_or(0).max(0) as u64,
        sha256: r.text(at + 2)?.unwrap_or_default(),
        uploaded_unix_ms: r.int(at + 3)?.unwrap_or(0).max(0) as u64,
    }))
}

fn i64_of(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

/// `($1, $2, ...), ($n+1, ...)`: `rows` tuples of `cols` numbered parameters.
fn values_list(rows: usize, cols: usize) -> String {
    (0..rows)
        .map(|r| {
            let ps: Vec<String> = (1..=cols).map(|c| format!("${}", r * cols + c)).collect();
            format!("({})", ps.join(", "))
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// The flight history: the logic over one [`Sql`] connection.
pub struct Store {
    sql: Box<dyn Sql>,
    spec: DbSpec,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Store({})", self.sql.name())
    }
}

impl Store {
    /// Opens the database, creating an SQLite file when `create`, and brings its schema up
    /// to [`SCHEMA_VERSION`] (refusing one that is newer).
    pub fn open(spec: &DbSpec, create: bool) -> Result<Self, StoreError> {
        let sql: Box<dyn Sql> = match spec {
            DbSpec::Sqlite(p) => Box::new(Sqlite::open(p, create)?),
            DbSpec::Postgres(u) => Box::new(Postgres::open(u)?),
        };
        let mut me = Self {
            sql,
            spec: spec.clone(),
        };
        me.migrate()?;
        Ok(me)
    }

    /// The database's name for messages.
    pub fn name(&self) -> &str {
        self.sql.name()
    }

    /// Which database.
    pub fn spec(&self) -> &DbSpec {
        &self.spec
    }

    /// Whether the connection is gone (reopen it).
    pub fn is_broken(&self) -> bool {
        self.sql.is_broken()
    }

    fn err(&self, e: impl std::fmt::Display) -> StoreError {
        StoreError::db(self.sql.name(), e)
    }

    /// The schema version of the database (0: none yet).
    pub fn schema_version(&mut self) -> Result<i64, StoreError> {
        let mut v = 0i64;
        self.sql
            .query(
                "SELECT CAST(COALESCE(MAX(version), 0) AS BIGINT) FROM skylane_schema",
                &[],
                &mut |r| {
                    v = r.int(0)?.unwrap_or(0);
                    Ok(())
                },
            )
            .map_err(|e| self.err(e))?;
        Ok(v)
    }

    fn migrate(&mut self) -> Result<(), StoreError> {
        let pg = self.sql.engine() == "postgres";
        if pg {
            // Shards starting together migrate one at a time.
            self.sql
                .script(&format!("SELECT pg_advisory_lock({PG_MIGRATION_LOCK})"))
                .map_err(|e| self.err(e))?;
        }
        let r = self.migrate_locked();
        if pg {
            let _ = self
                .sql
                .script(&format!("SELECT pg_advisory_unlock({PG_MIGRATION_LOCK})"));
        }
        r
    }

    fn migrate_locked(&mut self) -> Result<(), StoreError> {
        self.sql
            .script(
                "CREATE TABLE IF NOT EXISTS skylane_schema (version BIGINT NOT NULL PRIMARY KEY, applied_unix_ms BIGINT NOT NULL)",
            )
            .map_err(|e| self.err(e))?;
        let found = self.schema_version()?;
        if found > SCHEMA_VERSION {
            return Err(StoreError::TooNew {
                db: self.sql.name().to_string(),
                found,
                supported: SCHEMA_VERSION,
            });
        }
        let pg = self.sql.engine() == "postgres";
        for (v, lite, post) in MIGRATIONS {
            if *v <= found {
                continue;
            }
            let body = if pg { post } else { lite };
            // One transaction per migration: a failed one leaves the previous version.
            let script = format!(
                "BEGIN;\n{body}\nINSERT INTO skylane_schema (version, applied_unix_ms) VALUES ({v}, {});\nCOMMIT;",
                crate::service::unix_ms()
            );
            if let Err(e) = self.sql.script(&script) {
                let _ = self.sql.script("ROLLBACK");
                return Err(self.err(format!("migration {v}: {e}")));
            }
            tracing::info!(db = self.sql.name(), version = v, "schema migrated");
        }
        Ok(())
    }

    fn begin(&mut self) -> Result<(), StoreError> {
        self.sql.script("BEGIN").map_err(|e| self.err(e))
    }

    fn commit(&mut self) -> Result<(), StoreError> {
        self.sql.script("COMMIT").map_err(|e| self.err(e))
    }

    /// Runs `f` in one transaction (rolled back when it fails).
    fn tx<T>(
        &mut self,
        f: impl FnOnce(&mut Self) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        self.begin()?;
        match f(self) {
            Ok(v) => {
                self.commit()?;
                Ok(v)
            }
            Err(e) => {
                let _ = self.sql.script("ROLLBACK");
                Err(e)
            }
        }
    }

    /// Writes, in one transaction, the flights that ended (each a row and its path,
    /// replacing any row of the same drone and flight: a flight is never counted twice) and
    /// the checkpoints of the flights in progress, all of shard `shard`.
    pub fn write(
        &mut self,
        shard: &str,
        ended: &[FlightReport],
        checkpoints: &[Checkpoint],
    ) -> Result<(), StoreError> {
        self.tx(|me| {
            for f in ended {
                me.put_flight(shard, f)?;
            }
            me.put_checkpoints(shard, checkpoints)
        })
    }

    fn put_flight(&mut self, shard: &str, f: &FlightReport) -> Result<(), StoreError> {
        let counted = f.counted_model().map(|(v, m)| (v, m.sha256.clone()));
        let mut header = f.clone();
        header.path = Vec::new();
        let report = serde_json::to_string(&header).map_err(|e| self.err(e))?;
        let ended = f.ended_unix_ms.unwrap_or_else(crate::service::unix_ms);
        let started = f.started_unix_ms.unwrap_or(ended);
        let sql = format!(
            "INSERT INTO flights ({FLIGHT_COLUMNS}) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, $17, $18, $19, $20, $21, $22) \
             ON CONFLICT (drone_id, flight_id) DO UPDATE SET route = excluded.route, route_known = excluded.route_known, \
             model_version = excluded.model_version, model_sha256 = excluded.model_sha256, started_unix_ms = excluded.started_unix_ms, \
             ended_unix_ms = excluded.ended_unix_ms, outcome = excluded.outcome, outcome_detail = excluded.outcome_detail, \
             drone_outcome = excluded.drone_outcome, mwmd_m = excluded.mwmd_m, mctd_m = excluded.mctd_m, xtd_m = excluded.xtd_m, \
             max_cross_track_m = excluded.max_cross_track_m, waypoints_passed = excluded.waypoints_passed, samples = excluded.samples, \
             missing = excluded.missing, late = excluded.late, duplicates = excluded.duplicates, shard = excluded.shard, report = excluded.report"
        );
        let params = [
            Val::T(Some(f.drone_id.clone())),
            Val::T(Some(f.flight_id.clone())),
            Val::T(Some(f.route.clone())),
            Val::I(Some(f.route_known as i64)),
            Val::I(counted.as_ref().map(|(v, _)| i64_of(*v))),
            Val::T(counted.map(|(_, s)| s)),
            Val::I(Some(i64_of(started))),
            Val::I(Some(i64_of(ended))),
            Val::T(Some(
                f.outcome.clone().unwrap_or_else(|| "in_progress".into()),
            )),
            Val::T(f.completion.as_ref().map(|c| c.describe())),
            Val::T(f.drone_outcome.as_ref().map(|c| c.outcome().to_string())),
            Val::F(f.mwmd_m),
            Val::F(f.mctd_m),
            Val::F(f.xtd_m),
            Val::F(f.max_cross_track_m),
            Val::I(f.waypoints_passed.map(|w| w as i64)),
            Val::I(Some(i64_of(f.samples))),
            Val::I(Some(i64_of(f.missing_count))),
            Val::I(Some(i64_of(f.late))),
            Val::I(Some(i64_of(f.duplicates))),
            Val::T(Some(shard.to_string())),
            Val::T(Some(report)),
        ];
        self.sql.exec(&sql, &params).map_err(|e| self.err(e))?;
        // Its path: what was checkpointed while it flew, then the rest, as one blob.
        let key = [
            Val::T(Some(f.drone_id.clone())),
            Val::T(Some(f.flight_id.clone())),
        ];
        self.sql
            .exec(
                "INSERT INTO flight_paths (drone_id, flight_id, ended_unix_ms, points, path) VALUES ($1, $2, $3, $4, $5) \
                 ON CONFLICT (drone_id, flight_id) DO UPDATE SET ended_unix_ms = excluded.ended_unix_ms, points = excluded.points, path = excluded.path",
                &[
                    key[0].clone(),
                    key[1].clone(),
                    Val::I(Some(i64_of(ended))),
                    Val::I(Some(f.path.len() as i64)),
                    Val::B(Some(encode_path(&f.path))),
                ],
            )
            .map_err(|e| self.err(e))?;
        self.sql
            .exec(
                "DELETE FROM in_progress WHERE drone_id = $1 AND flight_id = $2",
                &key,
            )
            .map_err(|e| self.err(e))?;
        self.sql
            .exec(
                "DELETE FROM in_progress_paths WHERE drone_id = $1 AND flight_id = $2",
                &key,
            )
            .map_err(|e| self.err(e))?;
        Ok(())
    }

    /// The checkpoints of the flights in progress: a few multi-row statements for all of
    /// them (one `INSERT ... VALUES (...), (...) ON CONFLICT ... DO UPDATE` per
    /// [`crate::defaults::CHECKPOINT_ROWS_PER_STATEMENT`] rows into `in_progress`, the same
    /// into `in_progress_paths`), not a round trip per flight. A flight named twice keeps
    /// its last checkpoint (one statement may not update a row twice on PostgreSQL); SQLite
    /// and PostgreSQL run the same statements.
    fn put_checkpoints(&mut self, shard: &str, cps: &[Checkpoint]) -> Result<(), StoreError> {
        use crate::defaults::CHECKPOINT_ROWS_PER_STATEMENT as PER;
        use std::collections::HashMap;
        if cps.is_empty() {
            return Ok(());
        }
        let saved = i64_of(crate::service::unix_ms());
        // The last checkpoint of each flight, and of each (flight, chunk), in first-seen order.
        let mut rows: Vec<[Val; 5]> = Vec::new();
        let mut row_at: HashMap<(&str, &str), usize> = HashMap::new();
        let mut chunks: Vec<[Val; 5]> = Vec::new();
        let mut chunk_at: HashMap<(&str, &str, usize), usize> = HashMap::new();
        for c in cps {
            let (d, f) = (c.report.drone_id.as_str(), c.report.flight_id.as_str());
            let report = serde_json::to_string(&c.report).map_err(|e| self.err(e))?;
            let row = [
                Val::T(Some(d.to_string())),
                Val::T(Some(f.to_string())),
                Val::T(Some(shard.to_string())),
                Val::I(Some(saved)),
                Val::T(Some(report)),
            ];
            match row_at.get(&(d, f)) {
                Some(&i) => rows[i] = row,
                None => {
                    row_at.insert((d, f), rows.len());
                    rows.push(row);
                }
            }
            if c.points.is_empty() {
                continue;
            }
            let chunk = [
                Val::T(Some(d.to_string())),
                Val::T(Some(f.to_string())),
                Val::I(Some(c.first as i64)),
                Val::I(Some(c.points.len() as i64)),
                Val::B(Some(encode_path(&c.points))),
            ];
            match chunk_at.get(&(d, f, c.first)) {
                Some(&i) => chunks[i] = chunk,
                None => {
                    chunk_at.insert((d, f, c.first), chunks.len());
                    chunks.push(chunk);
                }
            }
        }
        for part in rows.chunks(PER) {
            let sql = format!(
                "INSERT INTO in_progress (drone_id, flight_id, shard, saved_unix_ms, report) VALUES {} \
                 ON CONFLICT (drone_id, flight_id) DO UPDATE SET shard = excluded.shard, saved_unix_ms = excluded.saved_unix_ms, report = excluded.report",
                values_list(part.len(), 5)
            );
            let params: Vec<Val> = part.iter().flatten().cloned().collect();
            self.sql.exec(&sql, &params).map_err(|e| self.err(e))?;
        }
        for part in chunks.chunks(PER) {
            let sql = format!(
                "INSERT INTO in_progress_paths (drone_id, flight_id, first, points, path) VALUES {} \
                 ON CONFLICT (drone_id, flight_id, first) DO UPDATE SET points = excluded.points, path = excluded.path",
                values_list(part.len(), 5)
            );
            let params: Vec<Val> = part.iter().flatten().cloned().collect();
            self.sql.exec(&sql, &params).map_err(|e| self.err(e))?;
        }
        Ok(())
    }

    /// The flights in progress shard `shard` checkpointed, each with its path as far as it
    /// was checkpointed.
    pub fn in_progress(&mut self, shard: &str) -> Result<Vec<FlightReport>, StoreError> {
        let mut out: Vec<FlightReport> = Vec::new();
        let db = self.sql.name().to_string();
        self.sql
            .query(
                "SELECT drone_id, flight_id, report FROM in_progress WHERE shard = $1 ORDER BY drone_id, flight_id",
                &[Val::T(Some(shard.to_string()))],
                &mut |r| {
                    let (d, f) = (r.text(0)?.unwrap_or_default(), r.text(1)?.unwrap_or_default());
                    match serde_json::from_str::<FlightReport>(&r.text(2)?.unwrap_or_default()) {
                        Ok(rep) => out.push(rep),
                        Err(e) => tracing::error!(db, drone = d, flight = f, "checkpoint does not read, skipped: {e}"),
                    }
                    Ok(())
                },
            )
            .map_err(|e| self.err(e))?;
        for rep in &mut out {
            let mut chunks: Vec<(i64, Vec<u8>)> = Vec::new();
            self.sql
                .query(
                    "SELECT first, path FROM in_progress_paths WHERE drone_id = $1 AND flight_id = $2 ORDER BY first",
                    &[Val::T(Some(rep.drone_id.clone())), Val::T(Some(rep.flight_id.clone()))],
                    &mut |r| {
                        chunks.push((r.int(0)?.unwrap_or(0), r.blob(1)?.unwrap_or_default()));
                        Ok(())
                    },
                )
                .map_err(|e| StoreError::db(&db, e))?;
            for (first, blob) in chunks {
                if first as usize != rep.path.len() {
                    // A chunk past a hole (a checkpoint lost): what follows cannot be
                    // placed; the drone's resend fills the rest.
                    break;
                }
                match decode_path(&blob) {
                    Ok(p) => rep.path.extend(p),
                    Err(e) => {
                        tracing::error!(db, drone = %rep.drone_id, flight = %rep.flight_id, "checkpointed path: {e}");
                        break;
                    }
                }
            }
        }
        Ok(out)
    }

    /// Whether flight `flight` of `drone` is in the database as ended.
    pub fn has_flight(&mut self, drone: &str, flight: &str) -> Result<bool, StoreError> {
        let mut found = false;
        self.sql
            .query(
                "SELECT 1 FROM flights WHERE drone_id = $1 AND flight_id = $2",
                &[Val::T(Some(drone.into())), Val::T(Some(flight.into()))],
                &mut |_| {
                    found = true;
                    Ok(())
                },
            )
            .map_err(|e| self.err(e))?;
        Ok(found)
    }

    /// The uploaded log of flight `flight` of `drone`, if any.
    pub fn flight_log(
        &mut self,
        drone: &str,
        flight: &str,
    ) -> Result<Option<UploadedLog>, StoreError> {
        let mut found = None;
        self.sql
            .query(
                "SELECT file, bytes, sha256, uploaded_unix_ms FROM flight_logs WHERE drone_id = $1 AND flight_id = $2",
                &[Val::T(Some(drone.into())), Val::T(Some(flight.into()))],
                &mut |r| {
                    found = log_of_row(r, 0)?;
                    Ok(())
                },
            )
            .map_err(|e| self.err(e))?;
        Ok(found)
    }

    /// Records `log` as the uploaded log of flight `flight` of `drone` (replacing one
    /// recorded before).
    pub fn record_flight_log(
        &mut self,
        drone: &str,
        flight: &str,
        log: &UploadedLog,
    ) -> Result<(), StoreError> {
        self.sql
            .exec(
                "INSERT INTO flight_logs (drone_id, flight_id, file, bytes, sha256, uploaded_unix_ms) VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (drone_id, flight_id) DO UPDATE SET file = excluded.file, bytes = excluded.bytes, sha256 = excluded.sha256, uploaded_unix_ms = excluded.uploaded_unix_ms",
                &[
                    Val::T(Some(drone.into())),
                    Val::T(Some(flight.into())),
                    Val::T(Some(log.file.clone())),
                    Val::I(Some(i64_of(log.bytes))),
                    Val::T(Some(log.sha256.clone())),
                    Val::I(Some(i64_of(log.uploaded_unix_ms))),
                ],
            )
            .map_err(|e| self.err(e))?;
        Ok(())
    }

    /// The ended flights that pass `filter`, oldest end first, at most `limit` (the newest
    /// kept: then the bool is true); their paths when the filter asks, for the newest
    /// `max_paths` of them.
    pub fn flights(
        &mut self,
        filter: &FlightFilter,
        limit: usize,
        max_paths: usize,
    ) -> Result<(Vec<FlightReport>, bool), StoreError> {
        let mut wh: Vec<String> = Vec::new();
        let mut params: Vec<Val> = Vec::new();
        let mut add = |cond: &str, v: Val, params: &mut Vec<Val>| {
            params.push(v);
            wh.push(cond.replace('?', &format!("${}", params.len())));
        };
        if let Some(s) = filter.since_unix_ms {
            add("ended_unix_ms >= ?", Val::I(Some(i64_of(s))), &mut params);
        }
        if let Some(u) = filter.until_unix_ms {
            add("ended_unix_ms < ?", Val::I(Some(i64_of(u))), &mut params);
        }
        if let Some(r) = &filter.route {
            add("route = ?", Val::T(Some(r.clone())), &mut params);
        }
        if let Some(d) = &filter.drone {
            add("drone_id = ?", Val::T(Some(d.clone())), &mut params);
        }
        if let Some(v) = filter.model_version {
            add("model_version = ?", Val::I(Some(i64_of(v))), &mut params);
        }
        if let Some(o) = &filter.outcome {
            add("outcome = ?", Val::T(Some(o.clone())), &mut params);
        }
        let cond = if wh.is_empty() {
            String::new()
        } else {
            format!("WHERE {}", wh.join(" AND "))
        };
        params.push(Val::I(Some(limit as i64 + 1)));
        let sql = format!(
            "SELECT drone_id, flight_id, report, ended_unix_ms, started_unix_ms, {LOG_COLUMNS} FROM flights {cond} ORDER BY ended_unix_ms DESC, drone_id DESC, flight_id DESC LIMIT ${}",
            params.len()
        );
        let db = self.sql.name().to_string();
        let mut out: Vec<FlightReport> = Vec::new();
        self.sql
            .query(&sql, &params, &mut |r| {
                let (d, f) = (
                    r.text(0)?.unwrap_or_default(),
                    r.text(1)?.unwrap_or_default(),
                );
                let mut rep: FlightReport =
                    serde_json::from_str(&r.text(2)?.unwrap_or_default())
                        .map_err(|e| format!("flight {d}/{f}: its report does not read: {e}"))?;
                rep.ended_unix_ms = r.int(3)?.map(|v| v.max(0) as u64);
                rep.started_unix_ms = r.int(4)?.map(|v| v.max(0) as u64);
                rep.log = log_of_row(r, 5)?;
                rep.alive = false;
                out.push(rep);
                Ok(())
            })
            .map_err(|e| StoreError::db(&db, e))?;
        let truncated = out.len() > limit;
        out.truncate(limit);
        if filter.paths {
            for rep in out.iter_mut().take(max_paths) {
                let mut blob = None;
                self.sql
                    .query(
                        "SELECT path FROM flight_paths WHERE drone_id = $1 AND flight_id = $2",
                        &[
                            Val::T(Some(rep.drone_id.clone())),
                            Val::T(Some(rep.flight_id.clone())),
                        ],
                        &mut |r| {
                            blob = r.blob(0)?;
                            Ok(())
                        },
                    )
                    .map_err(|e| StoreError::db(&db, e))?;
                if let Some(b) = blob {
                    rep.path = decode_path(&b).map_err(|message| StoreError::BadRow {
                        db: db.clone(),
                        drone: rep.drone_id.clone(),
                        flight: rep.flight_id.clone(),
                        message,
                    })?;
                }
            }
        }
        out.reverse();
        Ok((out, truncated))
    }

    /// The rollout gate's query over the ended flights: one route, the models asked for,
    /// the drones asked for (or all), ended at or after its time; oldest end first.
    pub fn gate(&mut self, q: &GateQuery) -> Result<Vec<GateFlight>, StoreError> {
        let mut out = Vec::new();
        if q.sha256s.is_empty() {
            return Ok(out);
        }
        let mut params = vec![
            Val::T(Some(q.route.clone())),
            Val::I(Some(i64_of(q.since_unix_s.saturating_mul(1000)))),
        ];
        let list = |vals: &[String], params: &mut Vec<Val>| {
            vals.iter()
                .map(|v| {
                    params.push(Val::T(Some(v.clone())));
                    format!("${}", params.len())
                })
                .collect::<Vec<_>>()
                .join(", ")
        };
        let shas = list(&q.sha256s, &mut params);
        let mut sql = format!(
            "SELECT drone_id, flight_id, route, model_version, model_sha256, outcome, drone_outcome, mwmd_m, mctd_m, max_cross_track_m, samples, ended_unix_ms \
             FROM flights WHERE route = $1 AND ended_unix_ms >= $2 AND outcome <> 'in_progress' AND model_version IS NOT NULL AND model_sha256 IN ({shas})"
        );
        if !q.drones.is_empty() {
            let drones = list(&q.drones, &mut params);
            sql.push_str(&format!(" AND drone_id IN ({drones})"));
        }
        sql.push_str(&format!(
            " ORDER BY ended_unix_ms, drone_id, flight_id LIMIT {}",
            skylane_core::rollout::MAX_GATE_FLIGHTS + 1
        ));
        self.sql
            .query(&sql, &params, &mut |r| {
                out.push(GateFlight {
                    drone_id: r.text(0)?.unwrap_or_default(),
                    flight_id: r.text(1)?.unwrap_or_default(),
                    route: r.text(2)?.unwrap_or_default(),
                    version: r.int(3)?.unwrap_or(0).max(0) as u64,
                    sha256: r.text(4)?.unwrap_or_default(),
                    outcome: r.text(5)?.unwrap_or_default(),
                    drone_outcome: r.text(6)?,
                    mwmd_m: r.float(7)?,
                    mctd_m: r.float(8)?,
                    max_cross_track_m: r.float(9)?,
                    samples: r.int(10)?.unwrap_or(0).max(0) as u64,
                    ended_unix_s: r.int(11)?.unwrap_or(0).max(0) as u64 / 1000,
                });
                Ok(())
            })
            .map_err(|e| self.err(e))?;
        Ok(out)
    }

    /// Shard `shard`'s saved counters and rollout states (JSON), if any.
    pub fn service_state(&mut self, shard: &str) -> Result<Option<String>, StoreError> {
        let mut out = None;
        self.sql
            .query(
                "SELECT state FROM service_state WHERE shard = $1",
                &[Val::T(Some(shard.into()))],
                &mut |r| {
                    out = r.text(0)?;
                    Ok(())
                },
            )
            .map_err(|e| self.err(e))?;
        Ok(out)
    }

    /// Every shard's saved state (JSON), by shard.
    pub fn service_states(&mut self) -> Result<Vec<(String, String)>, StoreError> {
        let mut out = Vec::new();
        self.sql
            .query(
                "SELECT shard, state FROM service_state ORDER BY shard",
                &[],
                &mut |r| {
                    out.push((
                        r.text(0)?.unwrap_or_default(),
                        r.text(1)?.unwrap_or_default(),
                    ));
                    Ok(())
                },
            )
            .map_err(|e| self.err(e))?;
        Ok(out)
    }

    /// The names of the shards that saved their counters here, sorted.
    pub fn shard_names(&mut self) -> Result<Vec<String>, StoreError> {
        let mut out = Vec::new();
        self.sql
            .query(
                "SELECT shard FROM service_state ORDER BY shard",
                &[],
                &mut |r| {
                    out.push(r.text(0)?.unwrap_or_default());
                    Ok(())
                },
            )
            .map_err(|e| self.err(e))?;
        Ok(out)
    }

    /// Saves shard `shard`'s counters and rollout states (JSON).
    pub fn set_service_state(&mut self, shard: &str, state: &str) -> Result<(), StoreError> {
        self.sql
            .exec(
                "INSERT INTO service_state (shard, state) VALUES ($1, $2) ON CONFLICT (shard) DO UPDATE SET state = excluded.state",
                &[Val::T(Some(shard.into())), Val::T(Some(state.into()))],
            )
            .map(|_| ())
            .map_err(|e| self.err(e))
    }

    /// Deletes the paths of flights that ended before `before_unix_ms` (their rows stay);
    /// how many.
    pub fn prune_paths(&mut self, before_unix_ms: u64) -> Result<u64, StoreError> {
        self.sql
            .exec(
                "DELETE FROM flight_paths WHERE ended_unix_ms < $1",
                &[Val::I(Some(i64_of(before_unix_ms)))],
            )
            .map_err(|e| self.err(e))
    }

    /// What the database holds.
    pub fn storage(&mut self) -> Result<StorageStats, StoreError> {
        let mut s = StorageStats {
            db: self.sql.name().to_string(),
            engine: self.sql.engine().to_string(),
            schema_version: self.schema_version()?,
            path_retention_s: crate::defaults::PATH_RETENTION.as_secs(),
            ..Default::default()
        };
        let db = self.sql.name().to_string();
        let one = |sql: &mut Box<dyn Sql>, q: &str| -> Result<Option<i64>, StoreError> {
            let mut v = None;
            sql.query(q, &[], &mut |r| {
                v = r.int(0)?;
                Ok(())
            })
            .map_err(|e| StoreError::db(&db, e))?;
            Ok(v)
        };
        let n = |v: Option<i64>| v.unwrap_or(0).max(0) as u64;
        s.flights = n(one(&mut self.sql, "SELECT COUNT(*) FROM flights")?);
        s.paths = n(one(&mut self.sql, "SELECT COUNT(*) FROM flight_paths")?);
        s.in_progress = n(one(&mut self.sql, "SELECT COUNT(*) FROM in_progress")?);
        s.oldest_path_unix_ms = one(&mut self.sql, "SELECT MIN(ended_unix_ms) FROM flight_paths")?
            .map(|v| v.max(0) as u64);
        s.oldest_flight_unix_ms =
            one(&mut self.sql, "SELECT MIN(ended_unix_ms) FROM flights")?.map(|v| v.max(0) as u64);
        let len = if self.sql.engine() == "postgres" {
            "octet_length"
        } else {
            "length"
        };
        s.path_bytes = n(one(
            &mut self.sql,
            &format!("SELECT CAST(COALESCE(SUM({len}(path)), 0) AS BIGINT) FROM flight_paths"),
        )?);
        s.bytes = self.sql.bytes().map_err(|e| StoreError::db(&db, e))?;
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use skylane_core::wire::FlightState;

    fn flight(drone: &str, id: &str, route: &str, ended_ms: u64, outcome: &str) -> FlightReport {
        FlightReport {
            drone_id: drone.into(),
            flight_id: id.into(),
            route: route.into(),
            route_known: true,
            samples: 3,
            next_seq: 3,
            last_seq: Some(2),
            missing: Vec::new(),
            missing_count: 0,
            duplicates: 1,
            late: 0,
            state: FlightState::Done,
            last_time_s: 0.5,
            mwmd_m: Some(0.25),
            mctd_m: Some(0.5),
            xtd_m: Some(0.5),
            max_cross_track_m: Some(1.0),
            waypoints_passed: Some(2),
            outcome: Some(outcome.into()),
            completion: None,
            drone_outcome: None,
            model_status: Default::default(),
            models: vec![crate::report::ModelSeen {
                sha256: "ab".repeat(32),
                version: Some(2),
                first_seq: 0,
                first_time_s: 0.0,
            }],
            alive: false,
            path: vec![[0.0, 0.0, 0.0], [0.1, 1.0, 0.25], [0.2, 2.0, 0.5]],
            ended_unix_ms: Some(ended_ms),
            started_unix_ms: Some(ended_ms.saturating_sub(500)),
            log: None,
        }
    }

    #[test]
    fn paths_round_trip_bit_for_bit() {
        let p = vec![[1.0, -2.5, 0.25], [f64::MIN_POSITIVE, 1e300, 3.0]];
        assert_eq!(decode_path(&encode_path(&p)).expect("decode"), p);
        assert!(decode_path(b"not zlib").is_err());
    }

    #[test]
    fn masks_the_password_of_a_postgres_url() {
        assert_eq!(
            DbSpec::parse("postgres://u:secret@h:5/db").describe(),
            "postgres://u:***@h:5/db"
        );
        assert_eq!(
            DbSpec::parse("/x/f.sqlite"),
            DbSpec::Sqlite("/x/f.sqlite".into())
        );
    }

    #[test]
    fn a_flight_row_knows_its_uploaded_log() {
        let tmp = tempfile::tempdir().expect("tmp");
        let spec = DbSpec::Sqlite(tmp.path().join("f.sqlite"));
        let mut s = Store::open(&spec, true).expect("open");
        let a = flight("d1", "f1", "r1", 10_000, "completed");
        let b = flight("d2", "f1", "r1", 20_000, "completed");
        s.write("main", &[a.clone(), b.clone()], &[])
            .expect("write");
        assert_eq!(s.flight_log("d1", "f1").expect("none yet"), None);
        let log = UploadedLog {
            file: "flight-logs/d1/f1.mcap".into(),
            bytes: 1234,
            sha256: "ab".repeat(32),
            uploaded_unix_ms: 30_000,
        };
        s.record_flight_log("d1", "f1", &log).expect("record");
        assert_eq!(s.flight_log("d1", "f1").expect("read"), Some(log.clone()));
        // The rows come back with it; a row rewritten later (late samples) keeps it.
        s.write("main", std::slice::from_ref(&a), &[])
            .expect("again");
        let (all, _) = s.flights(&FlightFilter::default(), 10, 0).expect("all");
        let logs: Vec<Option<&UploadedLog>> = all.iter().map(|f| f.log.as_ref()).collect();
        assert_eq!(logs, vec![Some(&log), None]);
        // Recording again replaces it (one log per flight).
        let newer = UploadedLog {
            bytes: 99,
            ..log.clone()
        };
        s.record_flight_log("d1", "f1", &newer).expect("replace");
        assert_eq!(s.flight_log("d1", "f1").expect("read"), Some(newer));
    }

    #[test]
    fn sqlite_rows_upsert_filter_gate_checkpoint_and_prune() {
        let tmp = tempfile::tempdir().expect("tmp");
        let spec = DbSpec::Sqlite(tmp.path().join("f.sqlite"));
        let mut s = Store::open(&spec, true).expect("open");
        assert_eq!(s.schema_version().expect("v"), SCHEMA_VERSION);
        let a = flight("d1", "f1", "r1", 10_000, "completed");
        let b = flight("d2", "f1", "r2", 20_000, "drifted");
        s.write("main", &[a.clone(), b.clone()], &[])
            .expect("write");
        // The same flight again replaces its row: never counted twice.
        s.write("main", std::slice::from_ref(&a), &[])
            .expect("again");
        let (all, cut) = s
            .flights(
                &FlightFilter {
                    paths: true,
                    ..Default::default()
                },
                10,
                10,
            )
            .expect("all");
        assert!(!cut);
        assert_eq!(all, vec![a.clone(), b.clone()]);
        fn s_flights(s: &mut Store, f: FlightFilter) -> Vec<String> {
            s.flights(&f, 10, 0)
                .expect("q")
                .0
                .into_iter()
                .map(|f| f.drone_id)
                .collect()
        }
        assert_eq!(
            s_flights(
                &mut s,
                FlightFilter {
                    route: Some("r2".into()),
                    ..Default::default()
                }
            ),
            ["d2"]
        );
        assert_eq!(
            s_flights(
                &mut s,
                FlightFilter {
                    since_unix_ms: Some(15_000),
                    ..Default::default()
                }
            ),
            ["d2"]
        );
        assert_eq!(
            s_flights(
                &mut s,
                FlightFilter {
                    until_unix_ms: Some(15_000),
                    ..Default::default()
                }
            ),
            ["d1"]
        );
        assert_eq!(
            s_flights(
                &mut s,
                FlightFilter {
                    outcome: Some("drifted".into()),
                    ..Default::default()
                }
            ),
            ["d2"]
        );
        assert_eq!(
            s_flights(
                &mut s,
                FlightFilter {
                    model_version: Some(3),
                    ..Default::default()
                }
            ),
            Vec::<String>::new()
        );
        // The newest kept past the limit.
        let (one, cut) = s.flights(&FlightFilter::default(), 1, 0).expect("one");
        assert!(cut && one[0].drone_id == "d2");
        // The gate's query.
        let q = GateQuery {
            format_version: 1,
            route: "r2".into(),
            sha256s: vec!["ab".repeat(32)],
            drones: vec!["d2".into()],
            since_unix_s: 20,
        };
        let g = s.gate(&q).expect("gate");
        assert_eq!(g.len(), 1);
        assert_eq!(
            (g[0].outcome.as_str(), g[0].version, g[0].ended_unix_s),
            ("drifted", 2, 20)
        );
        assert!(s
            .gate(&GateQuery {
                since_unix_s: 21,
                ..q.clone()
            })
            .expect("gate")
            .is_empty());
        // Checkpoints: chunks in order come back as one path.
        let mut c = flight("d3", "f9", "r1", 0, "in_progress");
        let path = std::mem::take(&mut c.path);
        c.ended_unix_ms = None;
        s.write(
            "main",
            &[],
            &[Checkpoint {
                report: c.clone(),
                first: 0,
                points: path[..2].to_vec(),
            }],
        )
        .expect("cp1");
        s.write(
            "main",
            &[],
            &[Checkpoint {
                report: c.clone(),
                first: 2,
                points: path[2..].to_vec(),
            }],
        )
        .expect("cp2");
        let back = s.in_progress("main").expect("in progress");
        assert_eq!(back.len(), 1);
        assert_eq!(back[0].path, path);
        assert!(s.in_progress("other").expect("none").is_empty());
        // It ends: its checkpoint goes.
        let mut ended = c.clone();
        ended.path = path;
        ended.ended_unix_ms = Some(30_000);
        s.write("main", &[ended], &[]).expect("end");
        assert!(s.in_progress("main").expect("none").is_empty());
        // Retention: old paths pruned, rows kept.
        assert_eq!(s.prune_paths(15_000).expect("prune"), 1);
        let st = s.storage().expect("storage");
        assert_eq!((st.flights, st.paths, st.in_progress), (3, 2, 0));
        assert_eq!(st.oldest_path_unix_ms, Some(20_000));
        assert!(st.bytes > 0);
    }

    /// Checkpoints of more flights than one statement carries, one flight named twice:
    /// every flight's last checkpoint comes back whole, the same on both engines
    /// (`tests/flight_history_pg.rs` runs [`checkpoint_batch_round_trip`] on PostgreSQL).
    #[test]
    fn sqlite_checkpoints_of_many_flights_in_one_write_come_back() {
        let tmp = tempfile::tempdir().expect("tmp");
        let spec = DbSpec::Sqlite(tmp.path().join("f.sqlite"));
        let n = crate::defaults::CHECKPOINT_ROWS_PER_STATEMENT * 2 + 7;
        checkpoint_batch_round_trip(&spec, n).expect("round trip");
    }

    #[test]
    fn a_corrupt_file_is_refused_and_left_alone_and_a_newer_schema_is_refused() {
        let tmp = tempfile::tempdir().expect("tmp");
        let p = tmp.path().join("f.sqlite");
        let junk = vec![b'x'; 8192];
        std::fs::write(&p, &junk).expect("junk");
        let e = Store::open(&DbSpec::Sqlite(p.clone()), true).expect_err("corrupt");
        assert!(e.to_string().contains("f.sqlite"), "{e}");
        assert_eq!(std::fs::read(&p).expect("still there"), junk);
        // A newer schema.
        let q = tmp.path().join("g.sqlite");
        let mut s = Store::open(&DbSpec::Sqlite(q.clone()), true).expect("open");
        s.sql
            .exec(
                "INSERT INTO skylane_schema (version, applied_unix_ms) VALUES (99, 0)",
                &[],
            )
            .expect("bump");
        drop(s);
        match Store::open(&DbSpec::Sqlite(q), true) {
            Err(StoreError::TooNew { found: 99, .. }) => {}
            other => panic!("{other:?}"),
        }
    }
}
