//! The clinic's history in PostgreSQL: a real server per test (`rehab_tests::postgres`), the
//! store's migrations and idempotent writes under concurrent services, and two clinic
//! services on one database.

use std::sync::{Arc, Barrier};
use std::time::Duration;

use rehab_clinic::store::{Location, Source, Store};
use rehab_tests::postgres::PgServer;
use rehab_tests::*;

fn at(pg: &PgServer) -> Location {
    Location::Postgres {
        url: pg.url(),
        ca_file: None,
        queue_file: None,
    }
}

fn summary(robot: &str, id: &str, patient: &str) -> serde_json::Value {
    serde_json::json!({
        "session_id": id, "robot_id": robot, "patient_id": patient, "session": "case1",
        "controller": "HAIPC", "started_unix_ms": 1_700_000_000_000i64, "ended_unix_ms": 1_700_000_030_000i64,
        "outcome": "Finished", "timing": {"ticks": 30000, "rate_hz": 1000.0},
        "outcomes": {"repetitions": 3}, "recording": {"path": format!("out/{id}.mcap")},
    })
}

/// Four services opening one empty database at once: each gets the current schema, which was
/// built once (the migration lock); a database newer than the service is refused, naming both
/// versions; a wrong password is refused without the password in the message.
#[test]
fn services_opening_one_new_database_at_once_migrate_it_once_and_a_newer_one_is_refused() {
    let pg = PgServer::start("migrate");
    let go = Arc::new(Barrier::new(4));
    let opened: Vec<_> = (0..4)
        .map(|_| {
            let (go, at) = (go.clone(), at(&pg));
            std::thread::spawn(move || {
                go.wait();
                Store::open_at(&at).map(|_| ()).map_err(|e| e.to_string())
            })
        })
        .collect();
    for o in opened {
        o.join().unwrap().expect("each service opens the database");
    }
    let migrations = rehab_clinic::store::MIGRATIONS.len();
    assert_eq!(
        pg.psql("SELECT version FROM rehab_schema"),
        migrations.to_string()
    );
    assert_eq!(
        pg.psql("SELECT count(*) FROM pg_indexes WHERE indexname = 'sessions_by_patient'"),
        "1"
    );

    pg.psql("UPDATE rehab_schema SET version = 99");
    let e = Store::open_at(&at(&pg)).err().expect("refused").to_string();
    assert!(
        e.contains("schema version 99") && e.contains(&format!("({migrations})")),
        "{e}"
    );

    let wrong = pg.url().replace("pw-", "not-the-pw-");
    let e = Store::open_at(&Location::Postgres {
        url: wrong,
        ca_file: None,
        queue_file: None,
    })
    .err()
    .expect("a wrong password is refused")
    .to_string();
    assert!(e.contains("password authentication failed"), "{e}");
    assert!(
        !e.contains("pw-migrate") && e.contains(&format!("127.0.0.1:{}", pg.port)),
        "{e}"
    );
}

/// Six services storing 20 sessions they all saw and 5 each saw alone, all at once, each on
/// its own connection: one row per session, and exactly one service was told it was new.
#[test]
fn concurrent_writers_leave_exactly_one_row_per_session() {
    const SERVICES: usize = 6;
    let pg = PgServer::start("writers");
    drop(Store::open_at(&at(&pg)).unwrap());
    let go = Arc::new(Barrier::new(SERVICES));
    let writers: Vec<_> = (0..SERVICES)
        .map(|w| {
            let (go, at) = (go.clone(), at(&pg));
            std::thread::spawn(move || {
                let mut store = Store::open_at(&at).unwrap();
                // Every service in its own order: the shared sessions collide in every way.
                let mut ids: Vec<(String, String)> = (0..20)
                    .map(|k| {
                        (
                            "robot1".to_string(),
                            format!("case1-{}", (k * 7 + w * 3) % 20),
                        )
                    })
                    .collect();
                ids.extend((0..5).map(|k| (format!("robot{}", w + 2), format!("case1-{k}"))));
                go.wait();
                ids.iter()
                    .filter(|(robot, id)| {
                        store
                            .store_summary(robot, id, &summary(robot, id, "P-1"), Source::Live)
                            .expect("stored")
                    })
                    .count()
            })
        })
        .collect();
    let new: usize = writers.into_iter().map(|w| w.join().unwrap()).sum();
    let sessions = 20 + SERVICES * 5;
    assert_eq!(new, sessions, "each session new to exactly one service");
    assert_eq!(
        pg.psql("SELECT count(*) || ' ' || count(DISTINCT (robot_id, session_id)) FROM sessions"),
        format!("{sessions} {sessions}")
    );
    let mut store = Store::open_at(&at(&pg)).unwrap();
    assert_eq!(store.patient_sessions("P-1").unwrap().len(), sessions);
}

/// Two clinic services on one PostgreSQL, each a peer the robot publishes to: the session is
/// stored once, both dashboards show it, and a service restarted with an empty data directory
/// still shows it (the history is the database's, not the service's).
#[test]
fn two_clinic_services_on_one_postgres_store_a_session_once_and_both_show_it() {
    let _one_at_a_time = realtime_lock();
    let pg = PgServer::start("clinics");
    let dir = OutDir::new("pg-clinics");
    let extra = format!("database_url = {:?}", pg.url());
    let config = clinic_config_with_users(&dir, &[("ana", "admin", &["*"])], &extra);
    let start = |tag: &str| {
        let data = Arc::new(OutDir::new(&format!("pg-clinic-{tag}")));
        let mut c = ClinicService::peer(&config, &data);
        assert_eq!(c.login("ana", &test_password("ana")), 200);
        c
    };
    let (a, b) = (start("a"), start("b"));
    let robot = format!("pgr{}", std::process::id());
    let patient = format!("P-pg{}", std::process::id());
    let (prefix, out) = (Prefix::new("pgc"), OutDir::new("pgc"));
    let mut args = telemetry_args("3", &robot, &a.locators[0]);
    args.extend(["--zenoh-connect".into(), b.locators[0].clone()]);
    args.extend(["--patient-id".into(), patient.clone()]);
    let o = run(launch_cmd(&session("case1"), &prefix, &out, &args));
    assert!(o.status.success(), "{}", stderr(&o));
    let id = out.summary()["session_id"].as_str().unwrap().to_string();
    let shown = |c: &ClinicService| {
        c.wait_for("the session in the history", Duration::from_secs(20), |c| {
            let s = c.get(&format!("/api/patients/{patient}/sessions"));
            (s.as_array().map(Vec::len) == Some(1)).then_some(s)
        })
    };
    assert_eq!(shown(&a)[0]["session_id"], id);
    assert_eq!(shown(&b)[0]["session_id"], id);
    assert_eq!(
        pg.psql(&format!(
            "SELECT count(*) FROM sessions WHERE session_id = '{id}'"
        )),
        "1"
    );
    drop(a);
    let a = start("a-again");
    assert_eq!(
        shown(&a)[0]["session_id"],
        id,
        "after a restart on an empty data directory"
    );
}

/// `POST /api/logout` with the service's login cookie.
fn logout(c: &ClinicService) -> u16 {
    let mut req = ureq::post(format!("{}/api/logout", c.http))
        .config()
        .http_status_as_error(false)
        .build()
        .header("content-type", "application/json");
    if let Some(k) = &c.cookie {
        req = req.header("cookie", k);
    }
    req.send("{}").expect("POST /api/logout").status().as_u16()
}

/// Two replicas on one PostgreSQL: a login made on one works on the other and survives a
/// restart of the service that made it; a logout on one ends it on both; and the login limit
/// counts both replicas' failures together.
#[test]
fn logins_survive_a_restart_are_shared_by_replicas_and_end_everywhere_on_logout() {
    let pg = PgServer::start("logins");
    let dir = OutDir::new("pg-logins");
    let extra = format!("database_url = {:?}", pg.url());
    let config = clinic_config_with_users(&dir, &[("ana", "therapist", &["*"])], &extra);
    let start = |tag: &str| {
        ClinicService::peer(&config, &Arc::new(OutDir::new(&format!("pg-login-{tag}"))))
    };
    let (mut a, mut b) = (start("a"), start("b"));
    assert_eq!(a.login("ana", &test_password("ana")), 200);
    assert_eq!(a.get_status("/api/me", &[]).0, 200);
    b.cookie = a.cookie.clone();
    assert_eq!(
        b.get_status("/api/me", &[]).0,
        200,
        "the other replica honours it"
    );

    drop(a);
    let mut a = start("a-again");
    a.cookie = b.cookie.clone();
    assert_eq!(a.get_status("/api/me", &[]).0, 200, "after a restart");
    assert_eq!(
        pg.psql("SELECT count(*) FROM logins WHERE revoked_ms IS NULL"),
        "1",
        "one login, stored by its hash"
    );
    let cookie = a.cookie.clone().unwrap();
    let token = cookie.split('=').nth(1).unwrap();
    assert_eq!(
        pg.psql(&format!(
            "SELECT count(*) FROM logins WHERE token_hash = '{token}'"
        )),
        "0",
        "the token itself is not in the database"
    );

    assert_eq!(logout(&b), 200);
    assert_eq!(
        a.get_status("/api/me", &[]).0,
        401,
        "logged out on the other replica"
    );

    // The limit is 5 failures a minute per address: 3 on one replica, 2 on the other, and
    // the next attempt is refused on either, even with the right password.
    for (c, n) in [(&mut a, 3), (&mut b, 2)] {
        for _ in 0..n {
            assert_eq!(c.login("ana", "wrong"), 401);
        }
    }
    assert_eq!(a.login("ana", &test_password("ana")), 429);
    assert_eq!(b.login("ana", &test_password("ana")), 429);
}

/// PostgreSQL killed while a session runs and started again a minute later. Meanwhile the
/// dashboard follows the session live and takes its commands, says the history is unavailable,
/// and keeps what it must write in its local queue. Afterwards the session's summary and every
/// audit row of that minute are in the database, once each, in order.
#[test]
fn postgres_away_for_a_minute_loses_nothing_stores_nothing_twice_and_the_live_view_goes_on() {
    let _one_at_a_time = realtime_lock();
    let mut pg = PgServer::start("away");
    let dir = OutDir::new("pg-away");
    let extra = format!("database_url = {:?}", pg.url());
    let config = clinic_config_with_users(&dir, &[("ana", "therapist", &["*"])], &extra);
    let robot = format!("pga{}", std::process::id());
    let patient = format!("P-pga{}", std::process::id());
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (prefix, out) = (Prefix::new("pga"), OutDir::new("pga"));
    let args = [
        "--zenoh-listen",
        &endpoint,
        "--robot-id",
        &robot,
        "--seconds",
        "3",
    ];
    let daemon = serve_cmd(
        "rehab",
        &config_dir().join("session"),
        &prefix,
        &out.0,
        &args,
    );
    let _daemon = KillOnDrop(Some(spawn(daemon)));
    let data = Arc::new(OutDir::new("pg-away-data"));
    let mut clinic = ClinicService::spawn(&config, &data, &["--connect", &endpoint]);
    assert_eq!(clinic.login("ana", &test_password("ana")), 200);
    clinic.wait_for("the robot online", Duration::from_secs(15), |c| {
        c.robot(&robot).filter(|r| r["online"] == true)
    });

    // 8 s: the pause, the resume and the two seconds of live view below all fall within the
    // session, however long the database's kill takes (with 3 s, a slow kill once left the
    // pause to an idle robot).
    let start = format!(
        r#"{{"command":"start","session":"case1","patient_id":"{patient}","duration_s":8}}"#
    );
    let (_, r) = clinic.command(&robot, &start);
    assert_eq!(r["accepted"], true, "{r}");
    clinic.wait_for("the session active", Duration::from_secs(10), |c| {
        c.robot(&robot).filter(|r| r["info"]["state"] == "active")
    });
    pg.kill();
    let killed = std::time::Instant::now();
    // Commands while the database is away: answered, and audited later.
    let (_, r) = clinic.command(&robot, r#"{"command":"pause"}"#);
    assert_eq!(r["accepted"], true, "a command needs no database: {r}");
    let (_, r) = clinic.command(&robot, r#"{"command":"resume"}"#);
    assert_eq!(r["accepted"], true, "{r}");
    // The live view goes on: the view's version keeps moving while the session runs.
    let view = |c: &ClinicService| c.get(&format!("/api/robots/{robot}/view?since=0"));
    let mut versions = Vec::new();
    for _ in 0..4 {
        std::thread::sleep(Duration::from_millis(500));
        versions.push(view(&clinic)["version"].as_u64().unwrap());
    }
    assert!(
        versions.windows(2).all(|w| w[1] > w[0]),
        "the live view moved: {versions:?}"
    );
    // A failed login and a good one, both audited, while the database is away.
    assert_eq!(clinic.login("ana", "wrong"), 401);
    assert_eq!(clinic.login("ana", &test_password("ana")), 200);
    let summary_file = out.0.join("run1/summary.json");
    let id = poll_until("the session's end", Duration::from_secs(30), || {
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&summary_file).ok()?).ok()?;
        s["session_id"].as_str().map(String::from)
    });
    let status = clinic.wait_for("the summary queued", Duration::from_secs(15), |c| {
        let s = c.get("/api/history/status");
        (s["pending"].as_u64() >= Some(5)).then_some(s)
    });
    assert_eq!(status["available"], false, "{status}");
    let (code, body) = clinic.get_status(&format!("/api/patients/{patient}/sessions"), &[]);
    assert_eq!(code, 503, "the history says it is unavailable: {body}");
    assert!(
        body.to_string().contains("the history is unavailable"),
        "{body}"
    );

    std::thread::sleep(Duration::from_secs(60).saturating_sub(killed.elapsed()));
    pg.restart();
    clinic.wait_for("the queue drained", Duration::from_secs(30), |c| {
        let s = c.get("/api/history/status");
        (s["available"] == true && s["pending"] == 0).then_some(s)
    });
    assert_eq!(
        pg.psql(&format!("SELECT count(*) FROM sessions WHERE robot_id = '{robot}' AND session_id = '{id}' AND patient_id = '{patient}'")),
        "1"
    );
    assert_eq!(
        pg.psql(&format!("SELECT string_agg(command::json->>'command', ',' ORDER BY at_ms, id) FROM command_audit WHERE robot_id = '{robot}' AND accepted = 1")),
        "start,pause,resume",
        "the commands before and during the outage, each once, in order"
    );
    assert_eq!(
        pg.psql("SELECT string_agg(outcome, ',' ORDER BY at_ms, id) FROM login_audit WHERE user_name = 'ana'"),
        "ok,failed,ok",
        "the logins of the minute, each once, in order"
    );
    let sessions = clinic.get(&format!("/api/patients/{patient}/sessions"));
    assert_eq!(sessions.as_array().map(Vec::len), Some(1), "{sessions}");
}

/// TLS to the server (`database_ca_file`): against a server that takes TLS connections only,
/// the store connects with the CA that signed the server's certificate, and its connection is
/// encrypted; without a CA it is refused, and with another CA the certificate is refused.
#[test]
fn tls_to_the_server_verifies_its_certificate_and_a_tls_only_server_refuses_plaintext() {
    let pg = PgServer::start_tls_only("tls");
    let tls = |ca: Option<std::path::PathBuf>| Location::Postgres {
        url: pg.url_by_name(),
        ca_file: ca,
        queue_file: None,
    };
    let mut store = Store::open_at(&tls(Some(pg.dir.join("ca.pem")))).expect("TLS with the CA");
    store
        .store_summary(
            "robot1",
            "case1-1",
            &summary("robot1", "case1-1", "P-1"),
            Source::Live,
        )
        .unwrap();
    assert_eq!(
        pg.psql("SELECT count(*) FROM pg_stat_ssl s JOIN pg_stat_activity a USING (pid) WHERE s.ssl AND a.application_name = ''"),
        "1",
        "the store's connection is encrypted"
    );
    let e = Store::open_at(&tls(None))
        .err()
        .expect("plaintext refused")
        .to_string();
    assert!(
        e.contains("no encryption") || e.contains("pg_hba.conf"),
        "{e}"
    );
    let other = OutDir::new("pg-other-ca");
    std::fs::create_dir_all(&other.0).unwrap();
    write_certs(&other.0);
    let e = Store::open_at(&tls(Some(other.0.join("ca.pem"))))
        .err()
        .expect("a certificate another CA signed is refused")
        .to_string();
    assert!(e.to_lowercase().contains("certificate"), "{e}");
}
