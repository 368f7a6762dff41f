//! The history in PostgreSQL (`database_url = "postgres://…"` in `clinic.toml`), shared by
//! every clinic service of a network, through `tokio-postgres`.
//!
//! The store is called from the dashboard's handlers as the SQLite file is: one call at a
//! time, waiting for its answer. So the connection lives on a runtime of its own (one worker
//! thread) and each call waits on its future with `futures`' executor, never with the
//! dashboard's runtime. A connection that broke (the server restarted) is opened again on the
//! next call. TLS to the server is an option (`database_ca_file`: the server is verified
//! against that CA, and its name against the URL's host).

use std::path::Path;
use std::sync::Arc;

use tokio_postgres::types::{ToSql, Type};

use super::sql::{Cell, Db, DbError, Param};

/// The advisory lock every service takes to migrate: two services opening a fresh database at
/// once migrate it one after the other (the second finds it done).
const MIGRATION_LOCK: i64 = 0x7265_6861_6273; // "rehabs"

/// The PostgreSQL backend: a connection driven on a runtime of its own, its calls awaited with
/// futures' executor (never on the dashboard's runtime), reopened after a broken connection.
pub struct Postgres {
    url: String,
    /// The URL without its password, for messages.
    pub shown: String,
    tls: Option<tokio_postgres_rustls::MakeRustlsConnect>,
    client: Option<tokio_postgres::Client>,
    runtime: Option<tokio::runtime::Runtime>,
    /// After a failed connection, the next is tried no sooner than this: while the server is
    /// away, a call is told so at once instead of waiting on a connection each time.
    retry_at: Option<std::time::Instant>,
}

/// How long a failed connection is not tried again.
const RETRY: std::time::Duration = std::time::Duration::from_secs(1);

impl Drop for Postgres {
    fn drop(&mut self) {
        // Dropping a runtime may block; the store is dropped inside the dashboard's runtime.
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}

/// `postgres://user:secret@host/db` → `postgres://user@host/db`.
pub fn without_password(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(scheme), Some(at)) if at > scheme => {
            let userinfo = &url[scheme + 3..at];
            let user = userinfo.split(':').next().unwrap_or("");
            format!("{}{user}{}", &url[..scheme + 3], &url[at..])
        }
        _ => url.to_string(),
    }
}

fn tls_config(ca_file: &Path) -> Result<tokio_postgres_rustls::MakeRustlsConnect, DbError> {
    use rustls_pki_types::pem::PemObject;
    use rustls_pki_types::CertificateDer;
    let mut roots = rustls::RootCertStore::empty();
    let certs = CertificateDer::pem_file_iter(ca_file)
        .map_err(|e| DbError::new(format!("database_ca_file {}: {e}", ca_file.display())))?;
    for c in certs {
        let c =
            c.map_err(|e| DbError::new(format!("database_ca_file {}: {e}", ca_file.display())))?;
        roots
            .add(c)
            .map_err(|e| DbError::new(format!("database_ca_file {}: {e}", ca_file.display())))?;
    }
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let config = rustls::ClientConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .map_err(|e| DbError::new(format!("TLS versions: {e}")))?
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok(tokio_postgres_rustls::MakeRustlsConnect::new(config))
}

impl Postgres {
    /// Connects (an unreachable server is an error naming it: the service needs its schema).
    pub fn connect(url: &str, ca_file: Option<&Path>) -> Result<Postgres, DbError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("clinic-postgres")
            .enable_all()
            .build()
            .map_err(|e| DbError::new(format!("cannot start the database's runtime: {e}")))?;
        let mut pg = Postgres {
            url: url.to_string(),
            shown: without_password(url),
            tls: ca_file.map(tls_config).transpose()?,
            client: None,
            runtime: Some(runtime),
            retry_at: None,
        };
        pg.client()?;
        Ok(pg)
    }

    /// The open connection, opening it again if it broke.
    fn client(&mut self) -> Result<&tokio_postgres::Client, DbError> {
        if self.client.as_ref().is_none_or(|c| c.is_closed()) {
            self.client = None;
            let now = std::time::Instant::now();
            if self.retry_at.is_some_and(|t| now < t) {
                return Err(DbError::away(format!("{} does not answer", self.shown)));
            }
            match self.open() {
                Ok(c) => {
                    self.client = Some(c);
                    self.retry_at = None;
                }
                Err(e) => {
                    self.retry_at = Some(now + RETRY);
                    return Err(e);
                }
            }
        }
        self.client
            .as_ref()
            .ok_or_else(|| DbError::away("no connection"))
    }

    fn open(&self) -> Result<tokio_postgres::Client, DbError> {
        let rt = self
            .runtime
            .as_ref()
            .ok_or_else(|| DbError::new("the database's runtime is gone"))?;
        let mut config: tokio_postgres::Config = self
            .url
            .parse()
            .map_err(|e| DbError::new(format!("{}: {e}", self.shown)))?;
        let tls = self.tls.clone();
        if tls.is_some() {
            // With a CA given, TLS or nothing: never the plaintext fallback of `prefer`.
            config.ssl_mode(tokio_postgres::config::SslMode::Require);
        }
        let connecting = rt.spawn(async move {
            match tls {
                Some(tls) => {
                    let (client, conn) = config.connect(tls).await?;
                    tokio::spawn(conn);
                    Ok(client)
                }
                None => {
                    let (client, conn) = config.connect(tokio_postgres::NoTls).await?;
                    tokio::spawn(conn);
                    Ok::<_, tokio_postgres::Error>(client)
                }
            }
        });
        let timeout = std::time::Duration::from_secs(10);
        let joined = futures::executor::block_on(async {
            tokio::select! {
                j = connecting => Some(j),
                _ = sleep(timeout) => None,
            }
        });
        match joined {
            Some(Ok(Ok(client))) => Ok(client),
            Some(Ok(Err(e))) => Err(classify(&e).with_text(format!(
                "cannot connect to {}: {}",
                self.shown,
                pg_error(&e)
            ))),
            Some(Err(e)) => Err(DbError::new(format!(
                "cannot connect to {}: {e}",
                self.shown
            ))),
            None => Err(DbError::away(format!(
                "cannot connect to {}: no answer within {} s",
                self.shown,
                timeout.as_secs()
            ))),
        }
    }
}

/// A timer that needs no runtime (the caller's thread is not the database runtime's).
async fn sleep(d: std::time::Duration) {
    let (tx, rx) = futures::channel::oneshot::channel::<()>();
    std::thread::spawn(move || {
        std::thread::sleep(d);
        let _ = tx.send(());
    });
    let _ = rx.await;
}

/// A failed call as the store sees it: the server away (the connection broke or was refused,
/// or the server is starting or shutting down: SQLSTATE classes 08 and 57), or the statement
/// failing.
fn classify(e: &tokio_postgres::Error) -> DbError {
    let away = e.is_closed()
        || e.as_db_error().is_none_or(|db| {
            let class = &db.code().code()[..2];
            class == "08" || class == "57"
        });
    DbError {
        text: pg_error(e),
        unavailable: away,
    }
}

impl DbError {
    fn with_text(mut self, text: String) -> DbError {
        self.text = text;
        self
    }
}

/// The server's own message, with its detail, where it gave one.
fn pg_error(e: &tokio_postgres::Error) -> String {
    match e.as_db_error() {
        Some(db) => format!("{} ({})", db.message(), db.code().code()),
        // The cause says what failed (a refused certificate, a refused connection).
        None => match std::error::Error::source(e) {
            Some(cause) => format!("{e}: {cause}"),
            None => e.to_string(),
        },
    }
}

fn params<'a>(params: &'a [Param<'a>]) -> Vec<&'a (dyn ToSql + Sync)> {
    params
        .iter()
        .map(|p| match p {
            Param::Int(v) => v as &(dyn ToSql + Sync),
            Param::Text(t) => t as &(dyn ToSql + Sync),
            Param::NullableText(t) => t as &(dyn ToSql + Sync),
        })
        .collect()
}

fn cell(row: &tokio_postgres::Row, i: usize) -> Result<Cell, DbError> {
    let bad = |e: tokio_postgres::Error| DbError::new(pg_error(&e));
    let ty = row.columns()[i].type_();
    Ok(if *ty == Type::INT8 {
        row.try_get::<_, Option<i64>>(i)
            .map_err(bad)?
            .map_or(Cell::Null, Cell::Int)
    } else if *ty == Type::INT4 {
        row.try_get::<_, Option<i32>>(i)
            .map_err(bad)?
            .map_or(Cell::Null, |v| Cell::Int(v.into()))
    } else if *ty == Type::BOOL {
        row.try_get::<_, Option<bool>>(i)
            .map_err(bad)?
            .map_or(Cell::Null, |v| Cell::Int(v.into()))
    } else {
        row.try_get::<_, Option<String>>(i)
            .map_err(|e| DbError::new(format!("column {i} of type {ty}: {}", pg_error(&e))))?
            .map_or(Cell::Null, Cell::Text)
    })
}

impl Db for Postgres {
    fn execute(&mut self, sql: &str, p: &[Param]) -> Result<u64, DbError> {
        let client = self.client()?;
        futures::executor::block_on(client.execute(sql, &params(p))).map_err(|e| classify(&e))
    }

    fn query(&mut self, sql: &str, p: &[Param]) -> Result<Vec<Vec<Cell>>, DbError> {
        let client = self.client()?;
        let rows =
            futures::executor::block_on(client.query(sql, &params(p))).map_err(|e| classify(&e))?;
        rows.iter()
            .map(|r| (0..r.len()).map(|i| cell(r, i)).collect())
            .collect()
    }

    fn batch(&mut self, sql: &str) -> Result<(), DbError> {
        let client = self.client()?;
        futures::executor::block_on(client.batch_execute(sql)).map_err(|e| classify(&e))
    }

    fn schema_version(&mut self) -> Result<usize, DbError> {
        let exists = self.query(
            "SELECT count(*) FROM information_schema.tables
             WHERE table_schema = current_schema() AND table_name = 'rehab_schema'",
            &[],
        )?;
        if exists.first().map_or(0, |r| r[0].int()) == 0 {
            self.batch("CREATE TABLE rehab_schema (version BIGINT NOT NULL)")?;
        }
        let rows = self.query("SELECT max(version) FROM rehab_schema", &[])?;
        Ok(rows.first().and_then(|r| r.first()).map_or(0, Cell::int) as usize)
    }

    fn set_schema_version(&mut self, version: usize) -> Result<(), DbError> {
        self.batch("DELETE FROM rehab_schema")?;
        self.execute(
            "INSERT INTO rehab_schema (version) VALUES ($1)",
            &[Param::Int(version as i64)],
        )?;
        Ok(())
    }

    fn lock_for_migration(&mut self) -> Result<(), DbError> {
        // A void result: a simple query, whose rows are not read.
        self.batch(&format!("SELECT pg_advisory_xact_lock({MIGRATION_LOCK})"))
    }

    fn lock_key(&mut self, key: &str) -> Result<(), DbError> {
        self.query(
            "SELECT 1 FROM (SELECT pg_advisory_xact_lock(hashtext($1))) AS locked",
            &[Param::Text(key)],
        )?;
        Ok(())
    }

    /// SQLite's `INTEGER` is 64-bit, PostgreSQL's is 32: `BIGINT`; its autoincrement key is
    /// an identity column.
    fn dialect(&self, sql: &str) -> String {
        sql.replace(
            "INTEGER PRIMARY KEY AUTOINCREMENT",
            "BIGINT GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY",
        )
        .replace("INTEGER", "BIGINT")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_url_is_shown_without_its_password_and_the_dialect_widens_integers() {
        assert_eq!(
            without_password("postgres://clinic:s3cret@db.example:5432/rehab"),
            "postgres://clinic@db.example:5432/rehab"
        );
        assert_eq!(
            without_password("postgres://db/rehab"),
            "postgres://db/rehab"
        );
        let sql = "id INTEGER PRIMARY KEY AUTOINCREMENT, at_ms INTEGER NOT NULL";
        let pg = Postgres {
            url: String::new(),
            shown: String::new(),
            tls: None,
            client: None,
            runtime: None,
            retry_at: None,
        };
        assert_eq!(
            pg.dialect(sql),
            "id BIGINT GENERATED BY DEFAULT AS IDENTITY PRIMARY KEY, at_ms BIGINT NOT NULL"
        );
    }
}
