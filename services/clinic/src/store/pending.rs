//! The writes the shared database could not take while it was away: a local SQLite file
//! (`<data_dir>/pending.sqlite3`, WAL, `synchronous = FULL`: a queued write survives a crash
//! of the service), bounded, drained in order once the database answers again. Every write is
//! idempotent there (a session by its robot and id, an audit row by its `entry_id`), so a
//! crash between a write and its removal from the queue stores it once all the same.

use std::path::Path;

use rusqlite::{params, Connection};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::sql::DbError;

/// At most this many writes wait (an hour of a busy clinic's audit; the robots' summaries
/// are filled in from the robots themselves past it).
pub const MAX_PENDING: usize = 100_000;

/// A write to the history, as queued.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Write {
    /// A session's summary.
    Summary {
        /// The robot's id.
        robot: String,
        /// The session's id.
        session: String,
        /// The summary (`summary.json`'s content).
        summary: Value,
        /// `live` or `filled_in`.
        source: String,
    },
    /// A command audited.
    Command {
        /// When, ms since the Unix epoch.
        at_ms: i64,
        /// The entry's id (a write repeated after a crash is stored once).
        entry_id: String,
        /// Who sent it.
        user: String,
        /// Their role.
        role: String,
        /// The robot it was for.
        robot: String,
        /// The command.
        command: Value,
        /// Whether the robot took it.
        accepted: bool,
        /// The robot's answer (or why the clinic refused it).
        answer: Value,
    },
    /// A login attempt audited.
    Login {
        /// When, ms since the Unix epoch.
        at_ms: i64,
        /// The entry's id.
        entry_id: String,
        /// The user name given.
        user: String,
        /// The client's address.
        remote: String,
        /// How it ended (`ok`, `failed`, `rate_limited xN`).
        outcome: String,
    },
    /// A login made (by its token's hash).
    OpenLogin {
        /// The token's SHA-256, hex (the token itself stays in the cookie).
        token_hash: String,
        /// The user.
        user: String,
        /// When, ms since the Unix epoch.
        made_ms: i64,
        /// Its absolute lifetime, ms.
        max_age_ms: i64,
    },
    /// A logout.
    CloseLogin {
        /// The token's SHA-256, hex.
        token_hash: String,
        /// When, ms since the Unix epoch.
        at_ms: i64,
    },
}

/// The local queue of writes while PostgreSQL is away: a SQLite file in the data directory
/// (WAL, synchronous), drained in order when the database answers again.
pub struct Pending {
    db: Connection,
    len: usize,
}

impl Pending {
    /// Opens (or creates) the queue's file.
    pub fn open(path: &Path) -> anyhow::Result<Pending> {
        let db = super::sql::open_sqlite_file(path, "the local queue")?;
        db.pragma_update(None, "journal_mode", "WAL")?;
        db.pragma_update(None, "synchronous", "FULL")?;
        db.execute_batch(
            "CREATE TABLE IF NOT EXISTS pending (
                id INTEGER PRIMARY KEY AUTOINCREMENT,
                queued_ms INTEGER NOT NULL,
                write TEXT NOT NULL
            )",
        )?;
        let len: i64 = db.query_row("SELECT count(*) FROM pending", [], |r| r.get(0))?;
        Ok(Pending {
            db,
            len: len as usize,
        })
    }

    /// Writes waiting.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether none waits.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Queues a write (refused past [`MAX_PENDING`], naming the bound).
    pub fn push(&mut self, w: &Write) -> Result<(), DbError> {
        if self.len >= MAX_PENDING {
            return Err(DbError::new(format!(
                "the local queue holds {MAX_PENDING} writes already, its bound"
            )));
        }
        let text = serde_json::to_string(w).map_err(|e| DbError::new(e.to_string()))?;
        self.db.execute(
            "INSERT INTO pending (queued_ms, write) VALUES (?1, ?2)",
            params![super::now_ms(), text],
        )?;
        self.len += 1;
        Ok(())
    }

    /// The oldest `n` writes, oldest first, with their ids.
    pub fn oldest(&mut self, n: usize) -> Result<Vec<(i64, Write)>, DbError> {
        let mut q = self
            .db
            .prepare("SELECT id, write FROM pending ORDER BY id LIMIT ?1")?;
        let rows = q.query_map([n as i64], |r| {
            Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?))
        })?;
        let mut out = Vec::new();
        for row in rows {
            let (id, text) = row?;
            match serde_json::from_str(&text) {
                Ok(w) => out.push((id, w)),
                // A row this version cannot read: kept, and named, not dropped.
                Err(e) => return Err(DbError::new(format!("queued write {id} unreadable: {e}"))),
            }
        }
        Ok(out)
    }

    /// A write the database took: out of the queue.
    pub fn remove(&mut self, id: i64) -> Result<(), DbError> {
        let n = self.db.execute("DELETE FROM pending WHERE id = ?1", [id])?;
        self.len = self.len.saturating_sub(n);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn login(n: i64) -> Write {
        Write::Login {
            at_ms: n,
            entry_id: format!("e{n}"),
            user: "ana".into(),
            remote: "127.0.0.1".into(),
            outcome: "ok".into(),
        }
    }

    /// What was queued is there after the service stops (a new open of the file), oldest
    /// first; a removed write is gone.
    #[test]
    fn queued_writes_outlive_the_process_in_order() {
        let dir = std::env::temp_dir().join(format!("rehab-pending-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("pending.sqlite3");
        {
            let mut p = Pending::open(&path).unwrap();
            for n in 1..=3 {
                p.push(&login(n)).unwrap();
            }
        }
        let mut p = Pending::open(&path).unwrap();
        assert_eq!(p.len(), 3);
        let got = p.oldest(10).unwrap();
        assert_eq!(
            got.iter().map(|(_, w)| w.clone()).collect::<Vec<_>>(),
            [login(1), login(2), login(3)]
        );
        p.remove(got[0].0).unwrap();
        assert_eq!((p.len(), p.oldest(1).unwrap()[0].1.clone()), (2, login(2)));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
