//! The little SQL the store needs, over either backend: statements with `$1 …` placeholders
//! and three kinds of value (64-bit integers, texts, NULL), one transaction at a time, and the
//! schema's version number. [`Sqlite`] is the embedded default; the PostgreSQL backend is in
//! [`super::postgres`]. The store's queries and migrations are written once, against [`Db`].

use std::fmt;

use rusqlite::types::{ToSqlOutput, ValueRef};
use rusqlite::Connection;

/// A statement's parameter.
#[derive(Debug, Clone, Copy)]
pub enum Param<'a> {
    /// An integer.
    Int(i64),
    /// Text.
    Text(&'a str),
    /// Text, or NULL.
    NullableText(Option<&'a str>),
}

/// One value of a result row.
#[derive(Debug, Clone, PartialEq)]
pub enum Cell {
    /// An integer.
    Int(i64),
    /// Text.
    Text(String),
    /// NULL.
    Null,
}

impl Cell {
    /// The cell as an integer (0 for text or NULL).
    pub fn int(&self) -> i64 {
        match self {
            Cell::Int(v) => *v,
            Cell::Text(_) | Cell::Null => 0,
        }
    }
    /// The cell as text (empty for NULL).
    pub fn text(&self) -> String {
        match self {
            Cell::Text(t) => t.clone(),
            Cell::Int(v) => v.to_string(),
            Cell::Null => String::new(),
        }
    }
    /// The cell as text, `None` for NULL.
    pub fn nullable_text(&self) -> Option<String> {
        match self {
            Cell::Null => None,
            other => Some(other.text()),
        }
    }
}

/// What went wrong in the database, in words (the backend's own message), and whether it is
/// the database being away (unreachable, restarting) rather than the statement failing.
#[derive(Debug, Clone, PartialEq)]
pub struct DbError {
    /// The backend's message.
    pub text: String,
    /// Whether the database is away (unreachable, restarting), not the statement failing.
    pub unavailable: bool,
}

impl DbError {
    /// A statement's failure (not the database being away).
    pub fn new(text: impl Into<String>) -> DbError {
        DbError {
            text: text.into(),
            unavailable: false,
        }
    }
    /// The database does not answer: a write may wait in the local queue for it.
    pub fn away(text: impl Into<String>) -> DbError {
        DbError {
            text: text.into(),
            unavailable: true,
        }
    }
}

impl fmt::Display for DbError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.text)
    }
}

impl std::error::Error for DbError {}

impl From<rusqlite::Error> for DbError {
    fn from(e: rusqlite::Error) -> Self {
        DbError::new(e.to_string())
    }
}

/// A database the store can use.
pub trait Db: Send {
    /// Runs one statement; the rows it changed.
    fn execute(&mut self, sql: &str, params: &[Param]) -> Result<u64, DbError>;
    /// Runs one query; its rows.
    fn query(&mut self, sql: &str, params: &[Param]) -> Result<Vec<Vec<Cell>>, DbError>;
    /// Runs statements without parameters, `;`-separated (migrations, `BEGIN`, `COMMIT`).
    fn batch(&mut self, sql: &str) -> Result<(), DbError>;
    /// The schema version the database is at (0: empty).
    fn schema_version(&mut self) -> Result<usize, DbError>;
    /// Records the schema version, inside the migration's transaction.
    fn set_schema_version(&mut self, version: usize) -> Result<(), DbError>;
    /// Within a transaction: waits until no other service migrates the same database.
    fn lock_for_migration(&mut self) -> Result<(), DbError>;
    /// Within a transaction: waits until no other service holds this key (the login limit's
    /// counting).
    fn lock_key(&mut self, key: &str) -> Result<(), DbError>;
    /// How the migrations' SQL (written in SQLite's) reads for this database.
    fn dialect(&self, sql: &str) -> String;
}

/// Runs `f` in one transaction: committed when it succeeds, rolled back when it fails.
pub fn transaction<T>(
    db: &mut dyn Db,
    f: impl FnOnce(&mut dyn Db) -> Result<T, DbError>,
) -> Result<T, DbError> {
    db.batch("BEGIN")?;
    match f(db) {
        Ok(v) => {
            db.batch("COMMIT")?;
            Ok(v)
        }
        Err(e) => {
            let _ = db.batch("ROLLBACK");
            Err(e)
        }
    }
}

/// Opens (creating it and its folder) the SQLite file at `path`; an error names `what` it is
/// and the path.
pub fn open_sqlite_file(path: &std::path::Path, what: &str) -> anyhow::Result<Connection> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", dir.display()))?;
    }
    Connection::open(path).map_err(|e| anyhow::anyhow!("{what} {}: {e}", path.display()))
}

/// The embedded database: a SQLite file (WAL, `synchronous = FULL`).
pub struct Sqlite(pub Connection);

/// `$1` → `?1`: SQLite's numbered placeholders.
fn sqlite_placeholders(sql: &str) -> String {
    sql.replace('$', "?")
}

impl rusqlite::ToSql for Param<'_> {
    fn to_sql(&self) -> rusqlite::Result<ToSqlOutput<'_>> {
        Ok(match self {
            Param::Int(v) => ToSqlOutput::from(*v),
            Param::Text(t) => ToSqlOutput::from(*t),
            Param::NullableText(Some(t)) => ToSqlOutput::from(*t),
            Param::NullableText(None) => ToSqlOutput::from(rusqlite::types::Null),
        })
    }
}

fn sqlite_cell(v: ValueRef<'_>) -> Cell {
    match v {
        ValueRef::Integer(i) => Cell::Int(i),
        ValueRef::Text(t) => Cell::Text(String::from_utf8_lossy(t).into_owned()),
        ValueRef::Null => Cell::Null,
        ValueRef::Real(f) => Cell::Text(f.to_string()),
        ValueRef::Blob(b) => Cell::Text(String::from_utf8_lossy(b).into_owned()),
    }
}

impl Db for Sqlite {
    fn execute(&mut self, sql: &str, params: &[Param]) -> Result<u64, DbError> {
        let n = self.0.execute(
            &sqlite_placeholders(sql),
            rusqlite::params_from_iter(params.iter()),
        )?;
        Ok(n as u64)
    }

    fn query(&mut self, sql: &str, params: &[Param]) -> Result<Vec<Vec<Cell>>, DbError> {
        let mut q = self.0.prepare(&sqlite_placeholders(sql))?;
        let columns = q.column_count();
        let rows = q.query_map(rusqlite::params_from_iter(params.iter()), |r| {
            (0..columns)
                .map(|i| r.get_ref(i).map(sqlite_cell))
                .collect()
        })?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    fn batch(&mut self, sql: &str) -> Result<(), DbError> {
        Ok(self.0.execute_batch(sql)?)
    }

    fn schema_version(&mut self) -> Result<usize, DbError> {
        let v: i64 = self
            .0
            .pragma_query_value(None, "user_version", |r| r.get(0))?;
        Ok(v as usize)
    }

    fn set_schema_version(&mut self, version: usize) -> Result<(), DbError> {
        Ok(self.0.pragma_update(None, "user_version", version as i64)?)
    }

    /// One process has the file at a time within a transaction already.
    fn lock_for_migration(&mut self) -> Result<(), DbError> {
        Ok(())
    }

    /// One connection per process, one transaction at a time on it.
    fn lock_key(&mut self, _key: &str) -> Result<(), DbError> {
        Ok(())
    }

    fn dialect(&self, sql: &str) -> String {
        sql.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_transaction_leaves_nothing_and_values_round_trip() {
        let mut db = Sqlite(Connection::open_in_memory().unwrap());
        db.batch("CREATE TABLE t (a INTEGER NOT NULL, b TEXT, c TEXT)")
            .unwrap();
        let r: Result<(), DbError> = transaction(&mut db, |db| {
            db.execute(
                "INSERT INTO t VALUES ($1, $2, $3)",
                &[Param::Int(1), Param::Text("x"), Param::NullableText(None)],
            )?;
            Err(DbError::new("no"))
        });
        assert!(r.is_err());
        assert!(db.query("SELECT * FROM t", &[]).unwrap().is_empty());
        transaction(&mut db, |db| {
            db.execute(
                "INSERT INTO t VALUES ($1, $2, $3)",
                &[
                    Param::Int(i64::MIN),
                    Param::Text("é"),
                    Param::NullableText(Some("y")),
                ],
            )
        })
        .unwrap();
        assert_eq!(
            db.query(
                "SELECT a, b, c FROM t WHERE a = $1",
                &[Param::Int(i64::MIN)]
            )
            .unwrap(),
            [[
                Cell::Int(i64::MIN),
                Cell::Text("é".into()),
                Cell::Text("y".into())
            ]]
        );
    }
}
