//! The two engines behind one small trait, [`Sql`]: SQLite (`rusqlite`, bundled) and
//! PostgreSQL (the synchronous `postgres` client), with the value and row types both share.

use super::{mask_password, StoreError};
use crate::defaults::DB_BUSY_TIMEOUT;
use std::path::Path;

/// One parameter or column value, in the types both engines share.
#[derive(Debug, Clone, PartialEq)]
pub enum Val {
    /// `BIGINT` / `INTEGER`.
    I(Option<i64>),
    /// `DOUBLE PRECISION` / `REAL`.
    F(Option<f64>),
    /// `TEXT`.
    T(Option<String>),
    /// `BYTEA` / `BLOB`.
    B(Option<Vec<u8>>),
}

/// A row read back: its columns by index, typed.
pub trait RowGet {
    /// An integer column.
    fn int(&self, i: usize) -> Result<Option<i64>, String>;
    /// A floating-point column.
    fn float(&self, i: usize) -> Result<Option<f64>, String>;
    /// A text column.
    fn text(&self, i: usize) -> Result<Option<String>, String>;
    /// A blob column.
    fn blob(&self, i: usize) -> Result<Option<Vec<u8>>, String>;
}

/// The one data-access layer both engines implement.
pub trait Sql: Send {
    /// The database's name for messages.
    fn name(&self) -> &str;
    /// The engine (`sqlite`, `postgres`).
    fn engine(&self) -> &'static str;
    /// Runs one statement; the rows it changed.
    fn exec(&mut self, sql: &str, params: &[Val]) -> Result<u64, String>;
    /// Runs one query, calling `each` per row.
    fn query(
        &mut self,
        sql: &str,
        params: &[Val],
        each: &mut dyn FnMut(&dyn RowGet) -> Result<(), String>,
    ) -> Result<(), String>;
    /// Runs a script of several statements (migrations, `BEGIN`, `COMMIT`).
    fn script(&mut self, sql: &str) -> Result<(), String>;
    /// Bytes the database takes on disk.
    fn bytes(&mut self) -> Result<u64, String>;
    /// Whether the connection is gone (a reconnect is due).
    fn is_broken(&self) -> bool;
}

// ---- SQLite -------------------------------------------------------------------------------

pub(super) struct Sqlite {
    pub(super) name: String,
    pub(super) conn: rusqlite::Connection,
}

impl rusqlite::ToSql for Val {
    fn to_sql(&self) -> rusqlite::Result<rusqlite::types::ToSqlOutput<'_>> {
        use rusqlite::types::{ToSqlOutput, Value, ValueRef};
        Ok(match self {
            Val::I(Some(v)) => ToSqlOutput::Owned(Value::Integer(*v)),
            Val::F(Some(v)) => ToSqlOutput::Owned(Value::Real(*v)),
            Val::T(Some(v)) => ToSqlOutput::Borrowed(ValueRef::Text(v.as_bytes())),
            Val::B(Some(v)) => ToSqlOutput::Borrowed(ValueRef::Blob(v)),
            _ => ToSqlOutput::Owned(Value::Null),
        })
    }
}

impl RowGet for rusqlite::Row<'_> {
    fn int(&self, i: usize) -> Result<Option<i64>, String> {
        self.get(i).map_err(|e| e.to_string())
    }
    fn float(&self, i: usize) -> Result<Option<f64>, String> {
        self.get(i).map_err(|e| e.to_string())
    }
    fn text(&self, i: usize) -> Result<Option<String>, String> {
        self.get(i).map_err(|e| e.to_string())
    }
    fn blob(&self, i: usize) -> Result<Option<Vec<u8>>, String> {
        self.get(i).map_err(|e| e.to_string())
    }
}

impl Sqlite {
    /// Opens (`create`: creating) the file, in WAL mode, and checks it is a database.
    pub(super) fn open(path: &Path, create: bool) -> Result<Self, StoreError> {
        let name = path.display().to_string();
        use rusqlite::OpenFlags;
        let mut flags = OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX;
        if create {
            flags |= OpenFlags::SQLITE_OPEN_CREATE;
        } else if !path.is_file() {
            return Err(StoreError::db(&name, "no such file"));
        }
        let conn = rusqlite::Connection::open_with_flags(path, flags)
            .map_err(|e| StoreError::db(&name, e))?;
        conn.busy_timeout(DB_BUSY_TIMEOUT)
            .map_err(|e| StoreError::db(&name, e))?;
        // The first read of the file: a file that is not a database fails here, and is
        // left as it is.
        let mode: String = conn
            .query_row("PRAGMA journal_mode=WAL", [], |r| r.get(0))
            .map_err(|e| StoreError::db(&name, format!("{e} (the file is left untouched)")))?;
        if !mode.eq_ignore_ascii_case("wal") {
            return Err(StoreError::db(
                &name,
                format!("cannot switch to WAL mode (journal mode stays {mode})"),
            ));
        }
        // WAL with NORMAL: a commit survives the process being killed (SIGKILL), only a
        // power loss can take the newest commits back.
        conn.pragma_update(None, "synchronous", "NORMAL")
            .map_err(|e| StoreError::db(&name, e))?;
        Ok(Self { name, conn })
    }
}

impl Sql for Sqlite {
    fn name(&self) -> &str {
        &self.name
    }
    fn engine(&self) -> &'static str {
        "sqlite"
    }
    fn exec(&mut self, sql: &str, params: &[Val]) -> Result<u64, String> {
        let mut st = self.conn.prepare_cached(sql).map_err(|e| e.to_string())?;
        st.execute(rusqlite::params_from_iter(params.iter()))
            .map(|n| n as u64)
            .map_err(|e| e.to_string())
    }
    fn query(
        &mut self,
        sql: &str,
        params: &[Val],
        each: &mut dyn FnMut(&dyn RowGet) -> Result<(), String>,
    ) -> Result<(), String> {
        let mut st = self.conn.prepare_cached(sql).map_err(|e| e.to_string())?;
        let mut rows = st
            .query(rusqlite::params_from_iter(params.iter()))
            .map_err(|e| e.to_string())?;
        while let Some(r) = rows.next().map_err(|e| e.to_string())? {
            each(r)?;
        }
        Ok(())
    }
    fn script(&mut self, sql: &str) -> Result<(), String> {
        self.conn.execute_batch(sql).map_err(|e| e.to_string())
    }
    fn bytes(&mut self) -> Result<u64, String> {
        let pages: i64 = self
            .conn
            .query_row("PRAGMA page_count", [], |r| r.get(0))
            .map_err(|e| e.to_string())?;
        let size: i64 = self
            .conn
            .query_row("PRAGMA page_size", [], |r| r.get(0))
            .map_err(|e| e.to_string())?;
        Ok((pages.max(0) as u64) * (size.max(0) as u64))
    }
    fn is_broken(&self) -> bool {
        false
    }
}

// ---- PostgreSQL ---------------------------------------------------------------------------

pub(super) struct Postgres {
    pub(super) name: String,
    pub(super) client: postgres::Client,
}

impl Postgres {
    pub(super) fn open(url: &str) -> Result<Self, StoreError> {
        let name = mask_password(url);
        let mut cfg: postgres::Config = url.parse().map_err(|e| StoreError::db(&name, e))?;
        cfg.connect_timeout(crate::defaults::DB_BUSY_TIMEOUT);
        let client = cfg
            .connect(postgres::NoTls)
            .map_err(|e| StoreError::db(&name, format!("cannot connect: {}", pg_err(e))))?;
        Ok(Self { name, client })
    }

    fn params(params: &[Val]) -> Vec<Box<dyn postgres::types::ToSql + Sync>> {
        params
            .iter()
            .map(|v| -> Box<dyn postgres::types::ToSql + Sync> {
                match v {
                    Val::I(x) => Box::new(*x),
                    Val::F(x) => Box::new(*x),
                    Val::T(x) => Box::new(x.clone()),
                    Val::B(x) => Box::new(x.clone()),
                }
            })
            .collect()
    }
}

/// A PostgreSQL error with the server's message (its `Display` alone says only `db error`).
pub(super) fn pg_err(e: postgres::Error) -> String {
    match e.as_db_error() {
        Some(d) => format!(
            "{} ({}): {}",
            d.message(),
            d.code().code(),
            d.detail().unwrap_or("")
        ),
        None => match std::error::Error::source(&e) {
            Some(src) => format!("{e}: {src}"),
            None => e.to_string(),
        },
    }
}

impl RowGet for postgres::Row {
    fn int(&self, i: usize) -> Result<Option<i64>, String> {
        self.try_get(i).map_err(|e| e.to_string())
    }
    fn float(&self, i: usize) -> Result<Option<f64>, String> {
        self.try_get(i).map_err(|e| e.to_string())
    }
    fn text(&self, i: usize) -> Result<Option<String>, String> {
        self.try_get(i).map_err(|e| e.to_string())
    }
    fn blob(&self, i: usize) -> Result<Option<Vec<u8>>, String> {
        self.try_get(i).map_err(|e| e.to_string())
    }
}

impl Sql for Postgres {
    fn name(&self) -> &str {
        &self.name
    }
    fn engine(&self) -> &'static str {
        "postgres"
    }
    fn exec(&mut self, sql: &str, params: &[Val]) -> Result<u64, String> {
        let p = Self::params(params);
        let refs: Vec<&(dyn postgres::types::ToSql + Sync)> =
            p.iter().map(|b| b.as_ref()).collect();
        self.client.execute(sql, &refs).map_err(pg_err)
    }
    fn query(
        &mut self,
        sql: &str,
        params: &[Val],
        each: &mut dyn FnMut(&dyn RowGet) -> Result<(), String>,
    ) -> Result<(), String> {
        let p = Self::params(params);
        let refs: Vec<&(dyn postgres::types::ToSql + Sync)> =
            p.iter().map(|b| b.as_ref()).collect();
        for r in self.client.query(sql, &refs).map_err(pg_err)? {
            each(&r)?;
        }
        Ok(())
    }
    fn script(&mut self, sql: &str) -> Result<(), String> {
        self.client.batch_execute(sql).map_err(pg_err)
    }
    fn bytes(&mut self) -> Result<u64, String> {
        let mut n = 0i64;
        self.query(
            "SELECT CAST(COALESCE(SUM(pg_total_relation_size(c.oid)), 0) AS BIGINT) FROM pg_class c \
             WHERE c.relname IN ('flights', 'flight_paths', 'in_progress', 'in_progress_paths', 'service_state') \
             AND c.relkind = 'r' AND pg_table_is_visible(c.oid)",
            &[],
            &mut |r| {
                n = r.int(0)?.unwrap_or(0);
                Ok(())
            },
        )?;
        Ok(n.max(0) as u64)
    }
    fn is_broken(&self) -> bool {
        self.client.is_closed()
    }
}
