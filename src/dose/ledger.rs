//! The light-dose ledger: every frame's dose on every artwork (by accession number),
//! across sessions and daemon restarts, in SQLite (bundled: no system package), in WAL
//! mode with `synchronous = FULL`, each frame committed in its own transaction as it
//! accrues, so a crash or a SIGKILL loses at most the frame whose light was still on.
//!
//! Tables: `frames` (one row per bracket that lit the artwork, retakes included: the
//! light fell on it whether or not the frame was kept) and `sessions` (each session's
//! artwork, budget and end). The rolling twelve-month total is the sum of an artwork's
//! frames of the last 365 days.

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use rusqlite::{Connection, OptionalExtension, params};

use super::FrameDose;

/// The window of the rolling total: twelve months, as 365 days, in seconds.
pub const YEAR_S: f64 = 365.0 * 24.0 * 3600.0;

#[derive(Debug, thiserror::Error)]
pub enum LedgerError {
    #[error(
        "the light-dose ledger {}: {error}; check that its folder exists and is writable, or set [dose] database in the configuration",
        path.display()
    )]
    Open {
        path: PathBuf,
        error: rusqlite::Error,
    },
    #[error(
        "the light-dose ledger {} is of schema version {found}, newer than this reflectd's {SCHEMA_VERSION}: it was written by a newer reflectd; run that one, or set [dose] database to another file (this one is left as it is)",
        path.display()
    )]
    NewerSchema { path: PathBuf, found: i64 },
    #[error("the light-dose ledger {}: {error}", path.display())]
    Sql {
        path: PathBuf,
        error: rusqlite::Error,
    },
}

/// An artwork's account in the ledger.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct ArtworkDose {
    pub accession_number: String,
    /// Every frame's dose of the last twelve months (365 days), lx·h.
    pub last_12_months_lx_h: f64,
    /// Every frame's dose ever recorded, lx·h.
    pub total_lx_h: f64,
    /// Frames (brackets that lit it) recorded.
    pub frames: u64,
    /// Sessions that lit it.
    pub sessions: u64,
}

/// The ledger, open.
pub struct Ledger {
    path: PathBuf,
    conn: Connection,
}

/// The ledger's layout, in SQLite's `user_version`: a later reflectd that changes the
/// tables raises it and migrates older files in [`Ledger::open`]; this one refuses a file
/// of a later version rather than write into tables it does not know. (0, a file from
/// before the version was kept, has the same tables as 1.)
pub const SCHEMA_VERSION: i64 = 1;

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS sessions (
    session TEXT PRIMARY KEY,
    accession_number TEXT NOT NULL,
    started_unix_s REAL NOT NULL,
    budget_lx_h REAL,
    ended_unix_s REAL,
    outcome TEXT
);
CREATE TABLE IF NOT EXISTS frames (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    session TEXT NOT NULL,
    accession_number TEXT NOT NULL,
    light INTEGER NOT NULL,
    at_unix_s REAL NOT NULL,
    lux REAL NOT NULL,
    on_s REAL NOT NULL,
    lux_s REAL NOT NULL,
    controller_clock INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS frames_by_artwork ON frames (accession_number, at_unix_s);
CREATE INDEX IF NOT EXISTS frames_by_session ON frames (session);
";

fn now_unix_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl Ledger {
    /// Open (or create) the ledger at `path`, in WAL mode.
    pub fn open(path: &Path) -> Result<Ledger, LedgerError> {
        let open_error = |error| LedgerError::Open {
            path: path.to_owned(),
            error,
        };
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            // A missing folder is said by the open below.
            let _ = std::fs::create_dir_all(parent);
        }
        let conn = Connection::open(path).map_err(open_error)?;
        conn.busy_timeout(std::time::Duration::from_secs(5))
            .map_err(open_error)?;
        let mode: String = conn
            .query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))
            .map_err(open_error)?;
        if !mode.eq_ignore_ascii_case("wal") {
            tracing::warn!(path = %path.display(), mode, "the ledger is not in WAL mode");
        }
        // Every commit reaches the disk before the frame goes on.
        conn.execute_batch("PRAGMA synchronous = FULL;")
            .map_err(open_error)?;
        let found: i64 = conn
            .query_row("PRAGMA user_version", [], |r| r.get(0))
            .map_err(open_error)?;
        if found > SCHEMA_VERSION {
            return Err(LedgerError::NewerSchema {
                path: path.to_owned(),
                found,
            });
        }
        // The tables and the version in one transaction: a crash leaves neither half.
        conn.execute_batch(&format!(
            "BEGIN IMMEDIATE; {SCHEMA} PRAGMA user_version = {SCHEMA_VERSION}; COMMIT;"
        ))
        .map_err(open_error)?;
        Ok(Ledger {
            path: path.to_owned(),
            conn,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn sql(&self) -> impl Fn(rusqlite::Error) -> LedgerError + '_ {
        |error| LedgerError::Sql {
            path: self.path.clone(),
            error,
        }
    }

    /// A session begins lighting `accession_number` with `budget_lx_h` (None: unlimited).
    /// A session resumed keeps its first start.
    pub fn begin_session(
        &mut self,
        session: &str,
        accession_number: &str,
        budget_lx_h: Option<f64>,
    ) -> Result<(), LedgerError> {
        self.conn
            .execute(
                "INSERT INTO sessions (session, accession_number, started_unix_s, budget_lx_h)
                 VALUES (?1, ?2, ?3, ?4)
                 ON CONFLICT (session) DO UPDATE SET budget_lx_h = excluded.budget_lx_h,
                     ended_unix_s = NULL, outcome = NULL",
                params![session, accession_number, now_unix_s(), budget_lx_h],
            )
            .map_err(self.sql())?;
        Ok(())
    }

    /// One frame's dose, committed (its own transaction) before this returns.
    pub fn record(
        &mut self,
        session: &str,
        accession_number: &str,
        dose: &FrameDose,
    ) -> Result<(), LedgerError> {
        let path = self.path.clone();
        let sql = move |error| LedgerError::Sql {
            path: path.clone(),
            error,
        };
        let tx = self.conn.transaction().map_err(&sql)?;
        tx.execute(
            "INSERT INTO frames (session, accession_number, light, at_unix_s, lux, on_s, lux_s, controller_clock)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
            params![
                session,
                accession_number,
                dose.light as i64,
                now_unix_s(),
                dose.lux,
                dose.on_s,
                dose.lux_s,
                dose.controller_clock
            ],
        )
        .map_err(&sql)?;
        tx.commit().map_err(&sql)
    }

    /// A session ended (`outcome`: its state's name).
    pub fn end_session(&mut self, session: &str, outcome: &str) -> Result<(), LedgerError> {
        self.conn
            .execute(
                "UPDATE sessions SET ended_unix_s = ?2, outcome = ?3 WHERE session = ?1",
                params![session, now_unix_s(), outcome],
            )
            .map_err(self.sql())?;
        Ok(())
    }

    /// An artwork's doses: the last twelve months' and all of them.
    pub fn artwork(&self, accession_number: &str) -> Result<ArtworkDose, LedgerError> {
        let since = now_unix_s() - YEAR_S;
        let (year, all, frames): (f64, f64, i64) = self
            .conn
            .query_row(
                "SELECT COALESCE(SUM(CASE WHEN at_unix_s >= ?2 THEN lux_s ELSE 0 END), 0),
                        COALESCE(SUM(lux_s), 0), COUNT(*)
                 FROM frames WHERE accession_number = ?1",
                params![accession_number, since],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
            )
            .map_err(self.sql())?;
        let sessions: i64 = self
            .conn
            .query_row(
                "SELECT COUNT(DISTINCT session) FROM frames WHERE accession_number = ?1",
                params![accession_number],
                |r| r.get(0),
            )
            .map_err(self.sql())?;
        Ok(ArtworkDose {
            accession_number: accession_number.to_string(),
            last_12_months_lx_h: year / super::LUX_S_PER_LUX_H,
            total_lx_h: all / super::LUX_S_PER_LUX_H,
            frames: frames.max(0) as u64,
            sessions: sessions.max(0) as u64,
        })
    }

    /// A session's dose so far, lx·s, and its frames.
    pub fn session_lux_s(&self, session: &str) -> Result<(f64, u64), LedgerError> {
        let (sum, n): (f64, i64) = self
            .conn
            .query_row(
                "SELECT COALESCE(SUM(lux_s), 0), COUNT(*) FROM frames WHERE session = ?1",
                params![session],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .map_err(self.sql())?;
        Ok((sum, n.max(0) as u64))
    }

    /// The budget a session was begun with, where it was recorded.
    pub fn session_budget(&self, session: &str) -> Result<Option<f64>, LedgerError> {
        let budget: Option<Option<f64>> = self
            .conn
            .query_row(
                "SELECT budget_lx_h FROM sessions WHERE session = ?1",
                params![session],
                |r| r.get(0),
            )
            .optional()
            .map_err(self.sql())?;
        Ok(budget.flatten())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dose(lux_s: f64) -> FrameDose {
        FrameDose {
            light: 1,
            lux: 1000.0,
            on_s: lux_s / 1000.0,
            lux_s,
            controller_clock: true,
        }
    }

    #[test]
    fn frames_add_up_per_artwork_and_survive_reopening() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("dose.sqlite");
        {
            let mut l = Ledger::open(&path).unwrap();
            l.begin_session("s1", "1987.12.3", Some(15_000.0)).unwrap();
            l.record("s1", "1987.12.3", &dose(3600.0)).unwrap();
            l.record("s1", "1987.12.3", &dose(1800.0)).unwrap();
            l.begin_session("s2", "other", None).unwrap();
            l.record("s2", "other", &dose(7200.0)).unwrap();
        }
        let l = Ledger::open(&path).unwrap();
        let a = l.artwork("1987.12.3").unwrap();
        assert_eq!(a.frames, 2);
        assert!((a.last_12_months_lx_h - 1.5).abs() < 1e-12);
        assert!((a.total_lx_h - 1.5).abs() < 1e-12);
        assert_eq!(l.session_lux_s("s2").unwrap(), (7200.0, 1));
        assert_eq!(l.session_budget("s1").unwrap(), Some(15_000.0));
        assert_eq!(l.artwork("nothing").unwrap().frames, 0);
    }

    #[test]
    fn a_ledger_of_a_newer_schema_is_refused_and_left_as_it_is() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("dose.sqlite");
        drop(Ledger::open(&path).unwrap());
        let version = |path: &Path| -> i64 {
            Connection::open(path)
                .unwrap()
                .query_row("PRAGMA user_version", [], |r| r.get(0))
                .unwrap()
        };
        assert_eq!(version(&path), SCHEMA_VERSION);
        // As a later reflectd would leave it.
        Connection::open(&path)
            .unwrap()
            .execute_batch("PRAGMA user_version = 7; CREATE TABLE later (x);")
            .unwrap();
        let before = std::fs::read(&path).unwrap();
        let Err(e) = Ledger::open(&path) else {
            panic!("a version-7 ledger was opened");
        };
        let said = e.to_string();
        assert!(
            said.contains("schema version 7, newer than this reflectd's 1"),
            "{said}"
        );
        assert_eq!(version(&path), 7);
        assert_eq!(std::fs::read(&path).unwrap(), before);
    }
}
