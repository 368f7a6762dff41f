//! The clinic's database (SQLite, `<data_dir>/clinic.sqlite3`): every session the clinic saw
//! with its patient, plan, outcome and measures, and the audit trail of logins and commands.
//!
//! - The schema is versioned (SQLite: `PRAGMA user_version`); [`MIGRATIONS`] brings any older
//!   database up to date at open, in one transaction; a newer one is refused, naming both
//!   versions.
//! - A session is keyed by its robot and its id: stored from the robot's live summary or filled
//!   in from its `…/session/*/summary` queryable after the clinic was down, it appears once.
//!   The robot is the one the Zenoh key names (what the router's access control authorised),
//!   never the one a payload claims: a summary whose own ids disagree with its key is refused,
//!   and one robot cannot take another's session id, since ids are per robot.
//! - WAL journal with `synchronous = FULL`: a stored session survives a power cut.
//! - Or PostgreSQL (`database_url` in `clinic.toml`, [`postgres`]): one history for every
//!   clinic service of a network. The queries and the migrations are the same ([`sql::Db`]);
//!   the version is kept in a table, and the migration runs under an advisory lock.

use std::path::Path;

pub mod pending;
pub mod postgres;
pub mod sql;

use rusqlite::Connection;
use serde::Serialize;
use serde_json::Value;

use pending::{Pending, Write};
use sql::{Cell, Db, DbError, Param, Sqlite};

/// Schema steps; `MIGRATIONS[k]` takes the file from version k to k + 1.
pub const MIGRATIONS: &[&str] = &[
    // 1: sessions and the command audit.
    "CREATE TABLE sessions (
        session_id   TEXT PRIMARY KEY,
        robot_id     TEXT NOT NULL,
        patient_id   TEXT,
        exercise     TEXT NOT NULL,
        controller   TEXT NOT NULL,
        started_ms   INTEGER NOT NULL,
        ended_ms     INTEGER NOT NULL,
        outcome      TEXT NOT NULL,
        measures     TEXT NOT NULL,
        recording    TEXT,
        summary      TEXT NOT NULL,
        source       TEXT NOT NULL,
        stored_ms    INTEGER NOT NULL
    );
    CREATE INDEX sessions_by_patient ON sessions (patient_id, started_ms);
    CREATE TABLE command_audit (
        id          INTEGER PRIMARY KEY AUTOINCREMENT,
        at_ms       INTEGER NOT NULL,
        user_name   TEXT NOT NULL,
        role        TEXT NOT NULL,
        robot_id    TEXT NOT NULL,
        command     TEXT NOT NULL,
        accepted    INTEGER NOT NULL,
        answer      TEXT NOT NULL
    );",
    // 2: the plan each session ran, and the login audit.
    "ALTER TABLE sessions ADD COLUMN plan TEXT NOT NULL DEFAULT '{}';
    CREATE TABLE login_audit (
        id          INTEGER PRIMARY KEY AUTOINCREMENT,
        at_ms       INTEGER NOT NULL,
        user_name   TEXT NOT NULL,
        remote      TEXT NOT NULL,
        outcome     TEXT NOT NULL
    );",
    // 3: sessions keyed by (robot, id): a robot cannot pre-empt another robot's session id.
    "CREATE TABLE sessions_v3 (
        session_id   TEXT NOT NULL,
        robot_id     TEXT NOT NULL,
        patient_id   TEXT,
        exercise     TEXT NOT NULL,
        controller   TEXT NOT NULL,
        started_ms   INTEGER NOT NULL,
        ended_ms     INTEGER NOT NULL,
        outcome      TEXT NOT NULL,
        measures     TEXT NOT NULL,
        recording    TEXT,
        summary      TEXT NOT NULL,
        source       TEXT NOT NULL,
        stored_ms    INTEGER NOT NULL,
        plan         TEXT NOT NULL DEFAULT '{}',
        PRIMARY KEY (robot_id, session_id)
    );
    INSERT INTO sessions_v3 (session_id, robot_id, patient_id, exercise, controller, started_ms,
        ended_ms, outcome, measures, recording, summary, source, stored_ms, plan)
      SELECT session_id, robot_id, patient_id, exercise, controller, started_ms, ended_ms,
        outcome, measures, recording, summary, source, stored_ms, plan FROM sessions;
    DROP TABLE sessions;
    ALTER TABLE sessions_v3 RENAME TO sessions;
    CREATE INDEX sessions_by_patient ON sessions (patient_id, started_ms);
    CREATE INDEX sessions_by_id ON sessions (session_id);",
    // 4: logins and login attempts in the database: a restart keeps therapists logged in, and
    // services behind one name share logins, logouts and the login limit.
    "CREATE TABLE logins (
        token_hash   TEXT PRIMARY KEY,
        user_name    TEXT NOT NULL,
        made_ms      INTEGER NOT NULL,
        used_ms      INTEGER NOT NULL,
        revoked_ms   INTEGER
    );
    CREATE TABLE login_attempts (
        id           INTEGER PRIMARY KEY AUTOINCREMENT,
        limit_key    TEXT NOT NULL,
        at_ms        INTEGER NOT NULL
    );
    CREATE INDEX login_attempts_by_key ON login_attempts (limit_key, at_ms);",
    // 5: audit rows carry the id their service gave them: one queued while the database was
    // away and written twice (a crash between the write and its removal) is stored once.
    "ALTER TABLE command_audit ADD COLUMN entry_id TEXT;
    CREATE UNIQUE INDEX command_audit_by_entry ON command_audit (entry_id);
    ALTER TABLE login_audit ADD COLUMN entry_id TEXT;
    CREATE UNIQUE INDEX login_audit_by_entry ON login_audit (entry_id);",
];

/// Where a stored session came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The robot's summary as it was published.
    Live,
    /// The robot's summary asked for later (the clinic was down when it ended).
    FilledIn,
}

impl Source {
    fn name(self) -> &'static str {
        match self {
            Source::Live => "live",
            Source::FilledIn => "filled_in",
        }
    }
}

/// One stored session, as the API returns it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StoredSession {
    /// The session's id.
    pub session_id: String,
    /// The robot's id.
    pub robot_id: String,
    /// The pseudonymous patient, if any.
    pub patient_id: Option<String>,
    /// The session config's name (the exercise).
    pub exercise: String,
    /// The controller's name.
    pub controller: String,
    /// The therapy plan it ran with (JSON).
    pub plan: Value,
    /// Its start, ms since the Unix epoch.
    pub started_ms: i64,
    /// Its end, ms since the Unix epoch.
    pub ended_ms: i64,
    /// How it ended (the summary's outcome).
    pub outcome: String,
    /// The outcome measures (`OutcomeSummary`): per movement and for the session.
    pub measures: Value,
    /// The recording's file, if the robot named one.
    pub recording: Option<String>,
    /// `live` (published at its end) or `filled_in` (asked for later).
    pub source: String,
}

/// One audited command.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct AuditedCommand {
    /// When, ms since the Unix epoch.
    pub at_ms: i64,
    /// Who sent it.
    pub user: String,
    /// Their role.
    pub role: String,
    /// The robot it was for.
    pub robot_id: String,
    /// The command.
    pub command: Value,
    /// Whether the robot took it.
    pub accepted: bool,
    /// The robot's answer (or why the clinic refused it).
    pub answer: Value,
}

/// The clinic's history: the sessions and the audit trail, in SQLite or PostgreSQL (with
/// the local queue while PostgreSQL is away).
pub struct Store {
    db: Box<dyn Db>,
    /// PostgreSQL only: the writes waiting for it while it is away.
    pending: Option<Pending>,
    /// Why the database did not answer last (None: it did).
    away: Option<String>,
}

/// Whether the history answers, for the dashboard's page.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Availability {
    /// Whether the database answered last time.
    pub available: bool,
    /// Why not, when not.
    pub why: Option<String>,
    /// Writes waiting in the local queue.
    pub pending: usize,
}

/// Wall-clock time, ms since the epoch (what the database keeps: it outlives processes).
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// A session id as robots make them (`<session name>-<unix ms>`): up to 64 ASCII letters,
/// digits, `-` and `_`.
pub fn validate_session_id(id: &str) -> Result<(), String> {
    let ok = !id.is_empty()
        && id.len() <= 64
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    match ok {
        true => Ok(()),
        false => Err(format!(
            "session_id {:?} is not a session id",
            excerpt(id, 80)
        )),
    }
}

/// At most `max` characters of an untrusted text, for a log line or an error.
pub fn excerpt(text: &str, max: usize) -> String {
    match text.char_indices().nth(max) {
        Some((at, _)) => format!("{}…", &text[..at]),
        None => text.to_string(),
    }
}

/// The fields of a robot's summary (`LaunchReport` JSON) the history keeps, for the robot and
/// session its key named; an error names the field that is missing, malformed, or disagrees
/// with the key.
fn session_row(robot: &str, session: &str, summary: &Value) -> Result<StoredSession, String> {
    let text = |k: &str| {
        summary[k]
            .as_str()
            .map(String::from)
            .ok_or_else(|| format!("the summary has no `{k}`"))
    };
    rehab_wire::check::validate_identifier_str(robot)
        .map_err(|e| format!("the key's robot id {e}"))?;
    validate_session_id(session)?;
    let session_id = text("session_id")?;
    validate_session_id(&session_id)?;
    let robot_id = text("robot_id")?;
    if robot_id != robot || session_id != session {
        return Err(format!(
            "the summary says robot {:?} session {:?} but came from robot `{robot}` session \
             {session}: a robot files only its own sessions",
            excerpt(&robot_id, 40),
            excerpt(&session_id, 80)
        ));
    }
    let patient_id = match &summary["patient_id"] {
        Value::Null => None,
        Value::String(p) => {
            rehab_wire::check::validate_identifier_str(p).map_err(|e| format!("patient_id {e}"))?;
            Some(p.clone())
        }
        other => {
            return Err(format!(
                "patient_id is not a text: {}",
                excerpt(&other.to_string(), 40)
            ))
        }
    };
    let duration = summary["timing"]["ticks"].as_f64().unwrap_or(0.0)
        / summary["timing"]["rate_hz"]
            .as_f64()
            .unwrap_or(1.0)
            .max(1e-9);
    Ok(StoredSession {
        session_id,
        robot_id,
        patient_id,
        exercise: text("session")?,
        controller: text("controller")?,
        plan: serde_json::json!({
            "exercise": summary["session"],
            "controller": summary["controller"],
            "patient_id": summary["patient_id"],
            "duration_s": summary["duration_s"].as_f64().unwrap_or(duration),
        }),
        started_ms: summary["started_unix_ms"].as_i64().unwrap_or(0),
        ended_ms: summary["ended_unix_ms"].as_i64().unwrap_or(0),
        outcome: summary["outcome"]
            .as_str()
            .map(String::from)
            .unwrap_or_else(|| summary["outcome"].to_string()),
        measures: summary["outcomes"].clone(),
        recording: summary["recording"]["path"].as_str().map(String::from),
        source: String::new(),
    })
}

/// The SELECT list of a stored session, in [`session_of`]'s order.
const SESSION_COLUMNS: &str = "session_id, robot_id, patient_id, exercise, controller, plan, \
     started_ms, ended_ms, outcome, measures, recording, source";

fn session_of(r: &[Cell]) -> StoredSession {
    let json = |c: &Cell| serde_json::from_str(&c.text()).unwrap_or(Value::Null);
    StoredSession {
        session_id: r[0].text(),
        robot_id: r[1].text(),
        patient_id: r[2].nullable_text(),
        exercise: r[3].text(),
        controller: r[4].text(),
        plan: json(&r[5]),
        started_ms: r[6].int(),
        ended_ms: r[7].int(),
        outcome: r[8].text(),
        measures: json(&r[9]),
        recording: r[10].nullable_text(),
        source: r[11].text(),
    }
}

/// Where the history is: a SQLite file, or a PostgreSQL database.
#[derive(Debug, Clone, PartialEq)]
pub enum Location {
    /// The SQLite file (the embedded default).
    Sqlite(std::path::PathBuf),
    /// A PostgreSQL database shared by every clinic service of the network.
    Postgres {
        /// `postgres://user:password@host:port/database`.
        url: String,
        /// Verify the server's TLS certificate against this CA (absent: no TLS).
        ca_file: Option<std::path::PathBuf>,
        /// The local queue of writes while the database is away (absent: none; a write then
        /// fails while it is away).
        queue_file: Option<std::path::PathBuf>,
    },
}

impl Store {
    /// Opens (creating) the history where it is and migrates it to the current schema.
    pub fn open_at(at: &Location) -> anyhow::Result<Store> {
        match at {
            Location::Sqlite(path) => Store::open(path),
            Location::Postgres {
                url,
                ca_file,
                queue_file,
            } => {
                let pg = postgres::Postgres::connect(url, ca_file.as_deref())
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                let shown = pg.shown.clone();
                let mut store =
                    Store::migrated(Box::new(pg)).map_err(|e| anyhow::anyhow!("{shown}: {e}"))?;
                if let Some(q) = queue_file {
                    store.pending = Some(Pending::open(q)?);
                    store.drain();
                }
                Ok(store)
            }
        }
    }

    /// Opens (creating) a SQLite file and migrates it to the current schema.
    pub fn open(path: &Path) -> anyhow::Result<Store> {
        let db = sql::open_sqlite_file(path, "cannot open the database")?;
        Store::sqlite(db).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    /// A SQLite database in memory (tests).
    pub fn open_in_memory() -> anyhow::Result<Store> {
        Store::sqlite(Connection::open_in_memory()?)
    }

    fn sqlite(db: Connection) -> anyhow::Result<Store> {
        db.pragma_update(None, "journal_mode", "WAL")?;
        db.pragma_update(None, "synchronous", "FULL")?;
        db.busy_timeout(std::time::Duration::from_secs(5))?;
        Store::migrated(Box::new(Sqlite(db)))
    }

    /// Brings the database to the current schema: every missing step in one transaction,
    /// after the migration lock (two services opening one new database migrate it once).
    fn migrated(mut db: Box<dyn Db>) -> anyhow::Result<Store> {
        sql::transaction(db.as_mut(), |db| {
            db.lock_for_migration()?;
            let at = db.schema_version()?;
            if at > MIGRATIONS.len() {
                return Err(DbError::new(format!(
                    "the database is at schema version {at}, newer than this clinic service knows ({}): run a newer one",
                    MIGRATIONS.len()
                )));
            }
            for (k, step) in MIGRATIONS.iter().enumerate().skip(at) {
                db.batch(&db.dialect(step))
                    .map_err(|e| DbError::new(format!("migration to version {}: {e}", k + 1)))?;
            }
            db.set_schema_version(MIGRATIONS.len())
        })?;
        Ok(Store {
            db,
            pending: None,
            away: None,
        })
    }

    /// Asks the database whether it answers (and notes it); then writes what waits.
    pub fn probe_and_drain(&mut self) -> Availability {
        let r = self.db.query("SELECT 1", &[]);
        if self.noted(r).is_ok() {
            self.drain();
        }
        self.availability()
    }

    /// Whether the history answered last, and what waits for it.
    pub fn availability(&self) -> Availability {
        Availability {
            available: self.away.is_none(),
            why: self.away.clone(),
            pending: self.pending.as_ref().map_or(0, Pending::len),
        }
    }

    /// Notes how the database answered (a read, a write or the drain).
    fn noted<T>(&mut self, r: Result<T, DbError>) -> Result<T, DbError> {
        match &r {
            Err(e) if e.unavailable => {
                if self.away.is_none() {
                    tracing::warn!("the history is unavailable: {e}");
                }
                self.away = Some(e.text.clone());
            }
            _ => {
                if self.away.take().is_some() {
                    tracing::info!("the history answers again");
                }
            }
        }
        r
    }

    /// A write: to the database, or — while it is away, or while earlier writes still wait —
    /// to the end of the local queue (then `Ok(true)`: it will be stored).
    fn write(&mut self, w: Write) -> Result<bool, DbError> {
        if self.pending.as_ref().is_some_and(|p| !p.is_empty()) {
            self.queue(&w)?;
            self.drain();
            return Ok(true);
        }
        let r = self.apply(&w);
        match self.noted(r) {
            Err(e) if e.unavailable && self.pending.is_some() => {
                self.queue(&w)?;
                Ok(true)
            }
            r => r,
        }
    }

    fn queue(&mut self, w: &Write) -> Result<(), DbError> {
        match self.pending.as_mut() {
            Some(p) => p.push(w),
            None => Err(DbError::new("no local queue")),
        }
    }

    /// Writes what waits in the local queue, oldest first, until the database stops
    /// answering; returns how many it wrote. A write the database refuses (not away) is
    /// logged and dropped: it would be refused again.
    pub fn drain(&mut self) -> usize {
        let mut written = 0;
        loop {
            let Some(p) = self.pending.as_mut() else {
                return written;
            };
            let batch = match p.oldest(64) {
                Ok(b) if b.is_empty() => return written,
                Ok(b) => b,
                Err(e) => {
                    tracing::error!("the local queue: {e}");
                    return written;
                }
            };
            for (id, w) in batch {
                let r = self.apply(&w);
                match self.noted(r) {
                    Err(e) if e.unavailable => return written,
                    Err(e) => {
                        tracing::error!("a queued write refused by the database, dropped: {e}")
                    }
                    Ok(_) => written += 1,
                }
                if let Some(p) = self.pending.as_mut() {
                    if let Err(e) = p.remove(id) {
                        tracing::error!("the local queue: {e}");
                        return written;
                    }
                }
            }
        }
    }

    /// One write to the database itself.
    fn apply(&mut self, w: &Write) -> Result<bool, DbError> {
        match w {
            Write::Summary {
                robot,
                session,
                summary,
                source,
            } => {
                let s = session_row(robot, session, summary).map_err(DbError::new)?;
                self.insert_session(&s, summary, source)
            }
            Write::Command {
                at_ms,
                entry_id,
                user,
                role,
                robot,
                command,
                accepted,
                answer,
            } => self.db.execute(
                "INSERT INTO command_audit (at_ms, user_name, role, robot_id, command, accepted, answer, entry_id)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8) ON CONFLICT (entry_id) DO NOTHING",
                &[
                    Param::Int(*at_ms),
                    Param::Text(user),
                    Param::Text(role),
                    Param::Text(robot),
                    Param::Text(&command.to_string()),
                    Param::Int((*accepted).into()),
                    Param::Text(&answer.to_string()),
                    Param::Text(entry_id),
                ],
            ).map(|n| n == 1),
            Write::Login {
                at_ms,
                entry_id,
                user,
                remote,
                outcome,
            } => self.db.execute(
                "INSERT INTO login_audit (at_ms, user_name, remote, outcome, entry_id)
                 VALUES ($1, $2, $3, $4, $5) ON CONFLICT (entry_id) DO NOTHING",
                &[
                    Param::Int(*at_ms),
                    Param::Text(user),
                    Param::Text(remote),
                    Param::Text(outcome),
                    Param::Text(entry_id),
                ],
            ).map(|n| n == 1),
            Write::OpenLogin {
                token_hash,
                user,
                made_ms,
                max_age_ms,
            } => {
                self.db.execute(
                    "DELETE FROM logins WHERE made_ms <= $1",
                    &[Param::Int(now_ms() - max_age_ms)],
                )?;
                self.db.execute(
                    "INSERT INTO logins (token_hash, user_name, made_ms, used_ms) VALUES ($1, $2, $3, $3)
                     ON CONFLICT (token_hash) DO NOTHING",
                    &[Param::Text(token_hash), Param::Text(user), Param::Int(*made_ms)],
                ).map(|n| n == 1)
            }
            Write::CloseLogin { token_hash, at_ms } => self.db.execute(
                "UPDATE logins SET revoked_ms = $2 WHERE token_hash = $1 AND revoked_ms IS NULL",
                &[Param::Text(token_hash), Param::Int(*at_ms)],
            ).map(|n| n == 1),
        }
    }

    /// The schema's version (the migrations applied).
    pub fn schema_version(&mut self) -> Result<usize, DbError> {
        self.db.schema_version()
    }

    /// Stores a session of `robot` (the robot the Zenoh key named) from its summary unless it
    /// is stored already; returns whether it was new. A summary whose ids are not the key's,
    /// or whose ids are malformed, is refused, naming why. Two services storing the same
    /// session at once leave one row: the insert is keyed by (robot, id) and skips a conflict.
    pub fn store_summary(
        &mut self,
        robot: &str,
        session: &str,
        summary: &Value,
        source: Source,
    ) -> Result<bool, String> {
        session_row(robot, session, summary)?;
        self.write(Write::Summary {
            robot: robot.into(),
            session: session.into(),
            summary: summary.clone(),
            source: source.name().into(),
        })
        .map_err(|e| format!("cannot store session {session}: {e}"))
    }

    fn insert_session(
        &mut self,
        s: &StoredSession,
        summary: &Value,
        source: &str,
    ) -> Result<bool, DbError> {
        let (plan, measures, body) = (
            s.plan.to_string(),
            s.measures.to_string(),
            summary.to_string(),
        );
        let n = self.db.execute(
            "INSERT INTO sessions (session_id, robot_id, patient_id, exercise, controller, plan,
                 started_ms, ended_ms, outcome, measures, recording, summary, source, stored_ms)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14)
             ON CONFLICT (robot_id, session_id) DO NOTHING",
            &[
                Param::Text(&s.session_id),
                Param::Text(&s.robot_id),
                Param::NullableText(s.patient_id.as_deref()),
                Param::Text(&s.exercise),
                Param::Text(&s.controller),
                Param::Text(&plan),
                Param::Int(s.started_ms),
                Param::Int(s.ended_ms),
                Param::Text(&s.outcome),
                Param::Text(&measures),
                Param::NullableText(s.recording.as_deref()),
                Param::Text(&body),
                Param::Text(source),
                Param::Int(now_ms()),
            ],
        )?;
        Ok(n == 1)
    }

    fn sessions_where(&mut self, clause: &str, arg: &str) -> Result<Vec<StoredSession>, DbError> {
        let sql = format!(
            "SELECT {SESSION_COLUMNS} FROM sessions WHERE {clause} ORDER BY started_ms, session_id"
        );
        let r = self.db.query(&sql, &[Param::Text(arg)]);
        let rows = self.noted(r)?;
        Ok(rows.iter().map(|r| session_of(r)).collect())
    }

    /// A patient's sessions, oldest first.
    pub fn patient_sessions(&mut self, patient: &str) -> Result<Vec<StoredSession>, DbError> {
        self.sessions_where("patient_id = $1", patient)
    }

    /// A robot's stored sessions, in the order they started.
    pub fn robot_sessions(&mut self, robot: &str) -> Result<Vec<StoredSession>, DbError> {
        self.sessions_where("robot_id = $1", robot)
    }

    /// The sessions stored under this id (one per robot that ran a session of that id).
    pub fn sessions_with_id(&mut self, id: &str) -> Result<Vec<StoredSession>, DbError> {
        self.sessions_where("session_id = $1", id)
    }

    /// The robot's whole summary of one of its stored sessions.
    pub fn summary(&mut self, robot: &str, id: &str) -> Result<Option<Value>, DbError> {
        let r = self.db.query(
            "SELECT summary FROM sessions WHERE robot_id = $1 AND session_id = $2",
            &[Param::Text(robot), Param::Text(id)],
        );
        let rows = self.noted(r)?;
        Ok(rows
            .first()
            .and_then(|r| serde_json::from_str(&r[0].text()).ok()))
    }

    /// Patients with sessions on the given robots (`None`: every robot), with their session
    /// counts and last session time.
    pub fn patients(
        &mut self,
        robots: Option<&[String]>,
    ) -> Result<Vec<(String, i64, i64)>, DbError> {
        let r = self.db.query(
            "SELECT patient_id, robot_id, started_ms FROM sessions WHERE patient_id IS NOT NULL
             ORDER BY patient_id",
            &[],
        );
        let rows = self.noted(r)?;
        let mut out: Vec<(String, i64, i64)> = Vec::new();
        for row in rows {
            let (p, robot, at) = (row[0].text(), row[1].text(), row[2].int());
            if robots.is_some_and(|rs| !rs.contains(&robot)) {
                continue;
            }
            match out.last_mut() {
                Some(last) if last.0 == p => {
                    last.1 += 1;
                    last.2 = last.2.max(at);
                }
                _ => out.push((p, 1, at)),
            }
        }
        Ok(out)
    }

    /// Audits a command with the robot's answer.
    pub fn audit_command(
        &mut self,
        user: &str,
        role: &str,
        robot: &str,
        command: &Value,
        accepted: bool,
        answer: &Value,
    ) -> Result<(), DbError> {
        self.write(Write::Command {
            at_ms: now_ms(),
            entry_id: crate::auth::new_token(),
            user: user.into(),
            role: role.into(),
            robot: robot.into(),
            command: command.clone(),
            accepted,
            answer: answer.clone(),
        })
        .map(|_| ())
    }

    /// Audits a login attempt.
    pub fn audit_login(&mut self, user: &str, remote: &str, outcome: &str) -> Result<(), DbError> {
        self.audit_logins(&[(user.into(), remote.into(), outcome.into())])
    }

    /// Several login rows (user, remote, outcome).
    pub fn audit_logins(&mut self, rows: &[(String, String, String)]) -> Result<(), DbError> {
        for (user, remote, outcome) in rows {
            self.write(Write::Login {
                at_ms: now_ms(),
                entry_id: crate::auth::new_token(),
                user: user.clone(),
                remote: remote.clone(),
                outcome: outcome.clone(),
            })?;
        }
        Ok(())
    }

    /// The last `limit` audited commands, newest first.
    pub fn commands(&mut self, limit: u32) -> Result<Vec<AuditedCommand>, DbError> {
        let rows = self.db.query(
            "SELECT at_ms, user_name, role, robot_id, command, accepted, answer FROM command_audit
             ORDER BY id DESC LIMIT $1",
            &[Param::Int(limit.into())],
        )?;
        let json = |c: &Cell| {
            let t = c.text();
            serde_json::from_str(&t).unwrap_or(Value::String(t))
        };
        Ok(rows
            .iter()
            .map(|r| AuditedCommand {
                at_ms: r[0].int(),
                user: r[1].text(),
                role: r[2].text(),
                robot_id: r[3].text(),
                command: json(&r[4]),
                accepted: r[5].int() != 0,
                answer: json(&r[6]),
            })
            .collect())
    }

    /// Records a new login (its token's hash, never the token) and forgets the lapsed ones;
    /// queued while the database is away, as every write.
    pub fn open_login(
        &mut self,
        token_hash: &str,
        user: &str,
        max_age_ms: i64,
    ) -> Result<(), DbError> {
        self.write(Write::OpenLogin {
            token_hash: token_hash.into(),
            user: user.into(),
            made_ms: now_ms(),
            max_age_ms,
        })
        .map(|_| ())
    }

    /// The user of a login in force and when it was made (its idle time restarts); `None`
    /// when unknown, logged out, idle for `idle_ms` or older than `max_age_ms`.
    pub fn login_user(
        &mut self,
        token_hash: &str,
        idle_ms: i64,
        max_age_ms: i64,
    ) -> Result<Option<(String, i64)>, DbError> {
        if self.pending.as_ref().is_some_and(|p| !p.is_empty()) {
            // A login made while the database was away must be in it before it is asked.
            self.drain();
        }
        let now = now_ms();
        let r = self.db.query(
            "UPDATE logins SET used_ms = $2
             WHERE token_hash = $1 AND revoked_ms IS NULL AND used_ms > $3 AND made_ms > $4
             RETURNING user_name, made_ms",
            &[
                Param::Text(token_hash),
                Param::Int(now),
                Param::Int(now - idle_ms),
                Param::Int(now - max_age_ms),
            ],
        );
        let rows = self.noted(r)?;
        Ok(rows.first().map(|r| (r[0].text(), r[1].int())))
    }

    /// Ends a login (logout): no service honours it again.
    pub fn close_login(&mut self, token_hash: &str) -> Result<(), DbError> {
        self.write(Write::CloseLogin {
            token_hash: token_hash.into(),
            at_ms: now_ms(),
        })
        .map(|_| ())
    }

    /// A login attempt against each (key, limit) over the last `window_ms`, decided before its
    /// password is checked and counted as a failure from now on: the attempts' ids, or how
    /// long to wait when a key has used up its limit. Every service of the database counts
    /// into the same rows; each key is locked while it is counted.
    pub fn begin_attempt(
        &mut self,
        keys: &[(String, u32)],
        window_ms: i64,
    ) -> Result<Result<Vec<i64>, i64>, DbError> {
        let now = now_ms();
        let r = sql::transaction(self.db.as_mut(), |db| {
            db.execute(
                "DELETE FROM login_attempts WHERE at_ms <= $1",
                &[Param::Int(now - window_ms)],
            )?;
            let mut wait: Option<i64> = None;
            for (key, limit) in keys {
                db.lock_key(key)?;
                let r = db.query(
                    "SELECT count(*), min(at_ms) FROM login_attempts WHERE limit_key = $1",
                    &[Param::Text(key)],
                )?;
                let (n, oldest) = r.first().map_or((0, now), |r| (r[0].int(), r[1].int()));
                if n >= i64::from(*limit) {
                    let w = window_ms - (now - oldest);
                    wait = Some(wait.map_or(w, |x| x.max(w)));
                }
            }
            if let Some(w) = wait {
                return Ok(Err(w.max(1)));
            }
            let mut ids = Vec::with_capacity(keys.len());
            for (key, _) in keys {
                let r = db.query(
                    "INSERT INTO login_attempts (limit_key, at_ms) VALUES ($1, $2) RETURNING id",
                    &[Param::Text(key), Param::Int(now)],
                )?;
                ids.extend(r.first().map(|r| r[0].int()));
            }
            Ok(Ok(ids))
        });
        self.noted(r)
    }

    /// The attempt's password was right: it no longer counts.
    pub fn attempt_succeeded(&mut self, ids: &[i64]) -> Result<(), DbError> {
        for id in ids {
            self.db.execute(
                "DELETE FROM login_attempts WHERE id = $1",
                &[Param::Int(*id)],
            )?;
        }
        Ok(())
    }

    /// Logins audited (user, outcome), oldest first.
    pub fn logins(&mut self) -> Result<Vec<(String, String)>, DbError> {
        let rows = self.db.query(
            "SELECT user_name, outcome FROM login_audit ORDER BY id",
            &[],
        )?;
        Ok(rows.iter().map(|r| (r[0].text(), r[1].text())).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(id: &str, patient: Option<&str>, started: i64) -> Value {
        serde_json::json!({
            "session_id": id, "robot_id": "robot1", "patient_id": patient, "session": "case1",
            "controller": "HAIPC", "started_unix_ms": started, "ended_unix_ms": started + 30_000,
            "outcome": "Finished", "timing": {"ticks": 30000, "rate_hz": 1000.0},
            "outcomes": {"repetitions": 3, "session": {"sparc": -1.6}},
            "recording": {"path": format!("out/{id}.mcap")},
        })
    }

    #[test]
    fn a_session_is_stored_once_whether_live_or_filled_in() {
        let mut s = Store::open_in_memory().unwrap();
        let a = summary("case1-1000", Some("P-1"), 1000);
        assert_eq!(
            s.store_summary("robot1", "case1-1000", &a, Source::Live),
            Ok(true)
        );
        assert_eq!(
            s.store_summary("robot1", "case1-1000", &a, Source::FilledIn),
            Ok(false)
        );
        let b = summary("case1-900", Some("P-1"), 900);
        assert_eq!(
            s.store_summary("robot1", "case1-900", &b, Source::FilledIn),
            Ok(true)
        );
        let got = s.patient_sessions("P-1").unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].session_id, "case1-900", "oldest first");
        assert_eq!(
            (got[0].source.as_str(), got[1].source.as_str()),
            ("filled_in", "live")
        );
        assert_eq!(got[1].measures["session"]["sparc"], -1.6);
        assert_eq!(got[1].plan["duration_s"], 30.0);
        assert_eq!(got[1].recording.as_deref(), Some("out/case1-1000.mcap"));
        assert_eq!(
            s.summary("robot1", "case1-1000").unwrap().unwrap()["outcome"],
            "Finished"
        );
        assert_eq!(
            s.patients(None).unwrap(),
            vec![("P-1".to_string(), 2, 1000)]
        );
        assert!(s
            .patients(Some(&["robot2".to_string()]))
            .unwrap()
            .is_empty());
    }

    #[test]
    fn a_summary_without_its_ids_is_refused_naming_the_field() {
        let mut s = Store::open_in_memory().unwrap();
        let e = s
            .store_summary(
                "r",
                "x",
                &serde_json::json!({"robot_id": "r"}),
                Source::Live,
            )
            .unwrap_err();
        assert!(e.contains("session_id"), "{e}");
        let mut bad = summary("x", None, 0);
        bad["session_id"] = "../../etc".into();
        assert!(s
            .store_summary("robot1", "x", &bad, Source::Live)
            .unwrap_err()
            .contains("not a session id"));
        let mut bad = summary("x", None, 0);
        bad["patient_id"] = "P 1; DROP".into();
        assert!(s
            .store_summary("robot1", "x", &bad, Source::Live)
            .unwrap_err()
            .contains("patient_id"));
        assert!(s
            .store_summary("robot 1", "x", &summary("x", None, 0), Source::Live)
            .unwrap_err()
            .contains("robot id"));
    }

    #[test]
    fn a_robot_files_only_its_own_sessions_and_cannot_take_another_robots_id() {
        let mut s = Store::open_in_memory().unwrap();
        // robot2 publishes, under its own key, a summary claiming robot1 and robot1's patient.
        let forged = summary("case1-5", Some("P-1"), 5);
        let e = s
            .store_summary("robot2", "case1-5", &forged, Source::Live)
            .unwrap_err();
        assert!(e.contains("robot2") && e.contains("its own"), "{e}");
        // A summary whose session id is not its key's.
        let e = s
            .store_summary("robot1", "case1-6", &forged, Source::Live)
            .unwrap_err();
        assert!(e.contains("case1-6"), "{e}");
        assert!(s.patient_sessions("P-1").unwrap().is_empty());
        // robot2 stores its own session under robot1's coming id first: robot1's still lands.
        let mut own = summary("case1-7", Some("P-9"), 7);
        own["robot_id"] = "robot2".into();
        assert_eq!(
            s.store_summary("robot2", "case1-7", &own, Source::Live),
            Ok(true)
        );
        let real = summary("case1-7", Some("P-1"), 7);
        assert_eq!(
            s.store_summary("robot1", "case1-7", &real, Source::Live),
            Ok(true)
        );
        let got = s.patient_sessions("P-1").unwrap();
        assert_eq!((got.len(), got[0].robot_id.as_str()), (1, "robot1"));
        assert_eq!(s.sessions_with_id("case1-7").unwrap().len(), 2);
        assert_eq!(
            s.summary("robot2", "case1-7").unwrap().unwrap()["patient_id"],
            "P-9"
        );
    }

    #[test]
    fn an_older_database_is_migrated_and_keeps_its_rows_and_a_newer_one_is_refused() {
        let dir = std::env::temp_dir().join(format!("rehab-store-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("clinic.sqlite3");
        {
            // A version-1 file with one session, as the first release wrote it.
            std::fs::create_dir_all(&dir).unwrap();
            let db = Connection::open(&path).unwrap();
            db.execute_batch(MIGRATIONS[0]).unwrap();
            db.pragma_update(None, "user_version", 1).unwrap();
            db.execute(
                "INSERT INTO sessions VALUES ('case1-1', 'robot1', 'P-2', 'case1', 'HIPC', 1, 2,
                 'Finished', '{}', NULL, '{}', 'live', 3)",
                [],
            )
            .unwrap();
        }
        let mut s = Store::open(&path).unwrap();
        assert_eq!(s.schema_version().unwrap(), MIGRATIONS.len());
        let got = s.patient_sessions("P-2").unwrap();
        assert_eq!((got.len(), &got[0].plan), (1, &serde_json::json!({})));
        assert_eq!(got[0].robot_id, "robot1", "the row kept through every step");
        s.audit_login("ana", "127.0.0.1", "ok").unwrap();
        drop(s);
        let db = Connection::open(&path).unwrap();
        db.pragma_update(None, "user_version", 99).unwrap();
        drop(db);
        let e = Store::open(&path).err().unwrap().to_string();
        assert!(e.contains("version 99"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn commands_are_audited_with_who_what_and_the_answer() {
        let mut s = Store::open_in_memory().unwrap();
        let cmd = serde_json::json!({"command": "pause"});
        s.audit_command(
            "ana",
            "therapist",
            "robot1",
            &cmd,
            true,
            &serde_json::json!({"accepted": true}),
        )
        .unwrap();
        s.audit_command(
            "bo",
            "viewer",
            "robot1",
            &cmd,
            false,
            &serde_json::json!({"reason": "role"}),
        )
        .unwrap();
        let got = s.commands(10).unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!((got[0].user.as_str(), got[0].accepted), ("bo", false));
        assert_eq!(got[1].command, cmd);
    }
}
