//! The secured clinic: the committed router config (`config/zenoh/clinic-router.json5`: TLS,
//! user/password, access control) run by `rehab clinic serve` in router mode, with robots
//! (`rehab serve`) and clinicians as clients built from the committed client configs. Only the
//! certificates (made here with rcgen), the passwords, paths and ports are the test's own.

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use rehab_telemetry::wire::{Frame, TelemetrySample, FRAME_SCHEMA_VERSION};
use rehab_tests::*;
use zenoh::Wait;

const USERS: &str =
    "robot1:pw-robot1\nrobot2:pw-robot2\nclinic:pw-clinic\nalice:pw-alice\nbob:pw-bob\n";

/// Certificates, users and the router's config in a directory of the test's own.
struct SecureClinic {
    dir: OutDir,
    router: ClinicService,
    port: u16,
}

fn committed(name: &str) -> String {
    std::fs::read_to_string(config_dir().join("zenoh").join(name)).unwrap()
}

fn replace_once(text: &str, from: &str, to: &str) -> String {
    assert!(
        text.contains(from),
        "`{from}` is not in the committed config"
    );
    text.replace(from, to)
}

impl SecureClinic {
    fn start(tag: &str) -> SecureClinic {
        SecureClinic::start_with(tag, None)
    }

    /// The router with the committed clinic config (development mode, the example admin
    /// logged in), or with `accounts`' config (logged in as nobody).
    fn start_with(tag: &str, accounts: Option<&std::path::Path>) -> SecureClinic {
        let dir = OutDir::new(tag);
        std::fs::create_dir_all(&dir.0).unwrap();
        write_certs(&dir.0);
        std::fs::write(dir.0.join("users.txt"), USERS).unwrap();
        let certs = format!("{}/", dir.0.display());
        let mut router = committed("clinic-router.json5");
        router = replace_once(&router, "config/zenoh/certs/", &certs);
        router = replace_once(
            &router,
            "config/zenoh/users.txt",
            &format!("{certs}users.txt"),
        );
        let path = dir.0.join("router.json5");
        std::fs::write(&path, router).unwrap();
        let args = [
            "--zenoh-config",
            path.to_str().unwrap(),
            "--listen",
            "tls/127.0.0.1:0",
        ];
        let router = match accounts {
            None => ClinicService::start(&args),
            Some(config) => {
                let data = std::sync::Arc::new(OutDir::new(&format!("{tag}-data")));
                ClinicService::spawn(config, &data, &args)
            }
        };
        let port = router.locators[0]
            .rsplit(':')
            .next()
            .unwrap()
            .parse()
            .expect("router port");
        assert!(
            router.locators[0].starts_with("tls/"),
            "{:?}",
            router.locators
        );
        SecureClinic { dir, router, port }
    }

    /// The committed robot client config, for `user` with `password`.
    fn client_config(&self, user: &str, password: &str) -> PathBuf {
        let mut c = committed("robot-client-tls.json5");
        c = replace_once(
            &c,
            "tls/clinic-router:7447",
            &format!("tls/localhost:{}", self.port),
        );
        c = replace_once(
            &c,
            "config/zenoh/certs/ca.pem",
            &format!("{}/ca.pem", self.dir.0.display()),
        );
        c = replace_once(
            &c,
            r#"user: "robot1", password: "change-me-robot1""#,
            &format!(r#"user: "{user}", password: "{password}""#),
        );
        let path = self.dir.0.join(format!("{user}-{password}.json5"));
        std::fs::write(&path, c).unwrap();
        path
    }

    fn session(&self, user: &str, password: &str) -> zenoh::Result<zenoh::Session> {
        let c = zenoh::Config::from_file(self.client_config(user, password))?;
        zenoh::open(c).wait()
    }

    /// A robot daemon connected to the router as `robot`.
    fn robot(&self, robot: &str, prefix: &Prefix) -> KillOnDrop {
        let cfg = self.client_config(robot, &format!("pw-{robot}"));
        let args = [
            "--seconds".as_ref(),
            "2".as_ref(),
            "--robot-id".as_ref(),
            robot.as_ref(),
            "--zenoh-config".as_ref(),
            cfg.as_os_str(),
        ];
        let sessions = config_dir().join("session");
        let out = self.dir.0.join(robot);
        KillOnDrop(Some(spawn(serve_cmd(
            "rehab", &sessions, prefix, &out, &args,
        ))))
    }
}

/// The answer to a command, or None when nothing answers (a denied query vanishes).
fn command(s: &zenoh::Session, robot: &str, payload: &str) -> Option<serde_json::Value> {
    let replies = s
        .get(format!("rehab/{robot}/cmd"))
        .payload(payload.to_string())
        .timeout(Duration::from_millis(1500))
        .wait()
        .ok()?;
    let reply = replies
        .recv_timeout(Duration::from_secs(3))
        .ok()
        .flatten()?;
    let bytes = match reply.result() {
        Ok(s) => s.payload().to_bytes().to_vec(),
        Err(e) => e.payload().to_bytes().to_vec(),
    };
    serde_json::from_slice(&bytes).ok()
}

fn forged_frame(robot: &str, session: &str) -> Vec<u8> {
    let sample = TelemetrySample::from(&rehab_common::samples::TickRecord::default());
    Frame {
        schema_version: FRAME_SCHEMA_VERSION,
        robot_id: robot.into(),
        session_id: session.into(),
        seq: 0,
        period_s: 0.001,
        samples: vec![sample; 5],
    }
    .encode()
}

#[test]
fn unauthenticated_and_wrong_password_clients_cannot_connect_and_are_told_why() {
    let clinic = SecureClinic::start("sa");
    // The right password connects (the control for everything below).
    let alice = clinic
        .session("alice", "pw-alice")
        .expect("alice with her password");
    alice.close().wait().unwrap();
    // No credentials at all.
    let anonymous = format!(
        r#"{{ mode: "client", connect: {{ endpoints: ["tls/localhost:{}"] }}, scouting: {{ multicast: {{ enabled: false }} }},
              transport: {{ link: {{ tls: {{ root_ca_certificate: "{}/ca.pem" }} }} }} }}"#,
        clinic.port,
        clinic.dir.0.display()
    );
    assert!(
        zenoh_session(&anonymous).is_err(),
        "a client without credentials connected"
    );
    // Plain TCP to the TLS port.
    let plain = format!(
        r#"{{ mode: "client", connect: {{ endpoints: ["tcp/127.0.0.1:{}"] }}, scouting: {{ multicast: {{ enabled: false }} }},
              transport: {{ auth: {{ usrpwd: {{ user: "alice", password: "pw-alice" }} }} }} }}"#,
        clinic.port
    );
    assert!(
        zenoh_session(&plain).is_err(),
        "a plain TCP client connected to the TLS listener"
    );
    // A wrong password: refused, and the clinic service says what may be wrong.
    assert!(
        clinic.session("alice", "not-her-password").is_err(),
        "a wrong password connected"
    );
    let wrong = clinic.client_config("alice", "not-her-password");
    let started = Instant::now();
    let data = OutDir::new("sec-wrong-data");
    let o = Command::new(release_bin("rehab"))
        .args([
            "clinic",
            "serve",
            "--http",
            "127.0.0.1:0",
            "--dev",
            "--config",
        ])
        .arg(config_dir().join("clinic/clinic.toml"))
        .arg("--data-dir")
        .arg(&data.0)
        .arg("--zenoh-config")
        .arg(&wrong)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("refused this session's credentials"), "{err}");
    assert!(err.contains("usrpwd user and password"), "{err}");
    assert!(
        started.elapsed() < Duration::from_secs(15),
        "took {:?}",
        started.elapsed()
    );
}

#[test]
fn clinicians_command_only_their_robots_and_robots_publish_only_under_their_own_id() {
    let _one_at_a_time = realtime_lock();
    let clinic = SecureClinic::start("sb");
    let (p1, p2) = (Prefix::new("sb1"), Prefix::new("sb2"));
    let robot1 = clinic.robot("robot1", &p1);
    let robot2 = clinic.robot("robot2", &p2);
    let router = &clinic.router;
    for r in ["robot1", "robot2"] {
        router.wait_for(
            &format!("{r} online with its info at the router"),
            Duration::from_secs(20),
            |c| {
                c.robot(r)
                    .filter(|v| v["online"] == true && v["info"]["daemon"] == true)
            },
        );
    }
    let alice = clinic.session("alice", "pw-alice").expect("alice");

    // Alice reads telemetry: the robots' info answers her.
    let info = alice
        .get("rehab/robot2/info")
        .timeout(Duration::from_secs(2))
        .wait()
        .unwrap()
        .recv_timeout(Duration::from_secs(3))
        .ok()
        .flatten()
        .expect("robot2's info answers alice");
    let info: serde_json::Value =
        serde_json::from_slice(&info.result().unwrap().payload().to_bytes()).unwrap();
    assert_eq!(info["state"], "idle");

    // Her own robot takes her commands ...
    let r = command(
        &alice,
        "robot1",
        r#"{"command":"select_controller","controller":"hipc"}"#,
    )
    .expect("robot1 answers alice");
    assert_eq!(r["accepted"], true, "{r}");
    // ... another robot's do not reach it, and its state is unchanged.
    assert_eq!(
        command(
            &alice,
            "robot2",
            r#"{"command":"select_controller","controller":"hipc"}"#
        ),
        None
    );
    assert_eq!(
        command(&alice, "robot2", r#"{"command":"start","session":"case1"}"#),
        None
    );
    // An absence is seen only over time: 0.7 s for a command to have had an effect.
    std::thread::sleep(Duration::from_millis(700));
    let r2 = router.robot("robot2").unwrap();
    assert_eq!(r2["info"]["state"], "idle", "{r2}");
    assert!(r2["info"]["next_controller"].is_null(), "{r2}");
    assert!(r2["info"]["last_outcome"].is_null(), "{r2}");
    assert!(r2["session_id"].is_null(), "{r2}");

    // Alice cannot publish frames; robot2 cannot publish under robot1's id, but can under its own.
    alice
        .put(
            "rehab/robot1/session/forged/frames",
            forged_frame("robot1", "forged"),
        )
        .wait()
        .unwrap();
    alice
        .put("rehab/robot2/session/forged/events", r#"{"type":"forged"}"#)
        .wait()
        .unwrap();
    let impostor = clinic
        .session("robot2", "pw-robot2")
        .expect("robot2's credentials");
    impostor
        .put(
            "rehab/robot1/session/impostor/frames",
            forged_frame("robot1", "impostor"),
        )
        .wait()
        .unwrap();
    impostor
        .put(
            "rehab/robot1/session/impostor/events",
            r#"{"type":"impostor"}"#,
        )
        .wait()
        .unwrap();
    impostor
        .put(
            "rehab/robot2/session/own/events",
            r#"{"type":"transition","text":"own id"}"#,
        )
        .wait()
        .unwrap();
    router.wait_for(
        "robot2's message under its own id (the control)",
        Duration::from_secs(5),
        |c| c.robot("robot2").filter(|v| v["session_id"] == "own"),
    );
    // The forged messages went out before the control, from the same session and in order:
    // had the router let them through, they would be there by now.
    let r1 = router.get("/api/robots/robot1/view");
    assert!(
        r1["session_id"].is_null(),
        "a forged message reached the router: {r1}"
    );
    assert_eq!(r1["frames_received"], 0, "{r1}");
    let r2 = router.get("/api/robots/robot2/view");
    let types: Vec<&str> = r2["events"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|e| e["type"].as_str())
        .collect();
    assert_eq!(types, ["transition"], "only robot2's own message: {r2}");

    // Alice starts her robot's session: it runs with the controller she chose, and its
    // telemetry reaches both her and the router.
    let frames = alice
        .declare_subscriber("rehab/robot1/session/*/frames")
        .with(zenoh::handlers::FifoChannel::new(10_000))
        .wait()
        .unwrap();
    // A real-time session: on a stalling machine the plant may stop it protectively, and then
    // (only for the machine's stall the robot's own probes measured before the stop) Alice
    // starts it again, at most three times, each printed.
    let mut previous = serde_json::Value::Null;
    for attempt in 1.. {
        let r = command(&alice, "robot1", r#"{"command":"start","session":"case1"}"#)
            .expect("robot1 answers");
        assert_eq!(r["accepted"], true, "{r}");
        let summary = router.wait_for(
            "robot1's summary at the router",
            Duration::from_secs(20),
            |c| {
                let v = c.get("/api/robots/robot1/view");
                let s = &v["summary"];
                (!s.is_null() && s["session_id"] != previous["session_id"]).then(|| s.clone())
            },
        );
        assert_eq!(summary["controller"], "HIPC", "{summary}");
        match unexpected_stop_explained(&summary) {
            Some(why) if summary["final_state"] != "finished" && attempt < 3 => {
                note_retry("security robot1's session", &why)
            }
            _ => {
                assert_eq!(summary["final_state"], "finished", "{summary}");
                break;
            }
        }
        previous = summary;
    }
    let mut got = 0;
    while let Ok(Some(_)) = frames.recv_timeout(Duration::from_millis(300)) {
        got += 1;
    }
    assert!(got > 50, "alice received {got} frames of robot1's session");
    let r1 = router.get("/api/robots/robot1/view");
    assert_eq!(r1["frames_missing"], 0, "{r1}");
    assert_eq!(r1["frames_rejected"], 0, "{r1}");

    impostor.close().wait().unwrap();
    alice.close().wait().unwrap();
    for robot in [robot1, robot2] {
        let mut robot = robot.take();
        kill(robot.id() as i32, libc::SIGINT);
        let start = Instant::now();
        while robot.try_wait().ok().flatten().is_none() && start.elapsed() < Duration::from_secs(10)
        {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = robot.kill();
        let o = robot.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
    }
}

/// A robot's summary of one session, as the history stores it.
fn summary_of(robot: &str, session: &str, patient: &str) -> String {
    serde_json::json!({
        "session_id": session, "robot_id": robot, "patient_id": patient, "session": "case1",
        "controller": "HAIPC", "started_unix_ms": 1_000, "ended_unix_ms": 31_000,
        "outcome": "Finished", "timing": {"ticks": 30_000, "rate_hz": 1000.0},
        "outcomes": {"repetitions": 3}, "out_dir": "/srv/robot/out",
        "recording": {"path": "/srv/robot/out/session.mcap", "complete": true},
    })
    .to_string()
}

#[test]
fn a_robot_cannot_file_sessions_into_another_robots_patient_history_nor_take_its_session_id() {
    let accounts_dir = OutDir::new("sc-accounts");
    let accounts = clinic_config_with_users(
        &accounts_dir,
        &[("boss", "admin", &["*"]), ("one", "viewer", &["robot1"])],
        "",
    );
    let mut clinic = SecureClinic::start_with("sc", Some(&accounts));
    assert_eq!(clinic.router.login("one", &test_password("one")), 200);
    let robot1 = clinic
        .session("robot1", "pw-robot1")
        .expect("robot1's credentials");
    let robot2 = clinic
        .session("robot2", "pw-robot2")
        .expect("robot2's credentials");
    // In order, each published by `who` under its own key (the ACL allows that), as
    // (who, the key's robot and session id, the summary's robot, session id and patient):
    #[rustfmt::skip]
    let filed = [
        // robot2 files a session claiming robot1 and robot1's patient; and, first, its own
        // session under the id robot1 is about to use.
        (&robot2, "robot2", "case1-77", "robot1", "case1-77", "P-robot1"),
        (&robot2, "robot2", "case1-99", "robot2", "case1-99", "P-robot2"),
        // A summary whose session id is not its key's, and one with a malformed patient id.
        (&robot2, "robot2", "case1-78", "robot2", "case1-79", "P-robot2"),
        (&robot2, "robot2", "case1-80", "robot2", "case1-80", "P robot2"),
        (&robot2, "robot2", "case1-55", "robot2", "case1-55", "P-robot2"),
        // Then robot1's real session of that id.
        (&robot1, "robot1", "case1-99", "robot1", "case1-99", "P-robot1"),
    ];
    for (who, own, key_id, robot, id, patient) in filed {
        who.put(
            format!("rehab/{own}/session/{key_id}/summary"),
            summary_of(robot, id, patient),
        )
        .wait()
        .unwrap();
    }
    let history = clinic.router.wait_for(
        "robot1's session in its patient's history (the control)",
        Duration::from_secs(10),
        |c| {
            let v = c.get("/api/patients/P-robot1/sessions");
            (!v.as_array()?.is_empty()).then_some(v)
        },
    );
    // Sent before the control by the same router, in order: had they been stored, they would
    // be here. The forged session is nowhere, robot1's is robot1's.
    let sessions = history.as_array().unwrap();
    assert_eq!(sessions.len(), 1, "{history}");
    assert_eq!(
        (
            sessions[0]["session_id"].as_str(),
            sessions[0]["robot_id"].as_str()
        ),
        (Some("case1-99"), Some("robot1"))
    );
    assert!(
        sessions[0]["recording"].is_null(),
        "a viewer sees no robot paths: {history}"
    );
    let (status, body) = clinic.router.get_status("/api/sessions/case1-77", &[]);
    assert_eq!(status, 404, "{body}");
    let (status, one) = clinic.router.get_status("/api/sessions/case1-99", &[]);
    assert_eq!(status, 200, "{one}");
    assert_eq!(one["session"]["robot_id"], "robot1", "{one}");
    let text = one.to_string();
    assert!(
        !text.contains("/srv/robot"),
        "a viewer sees no robot paths: {text}"
    );
    assert_eq!(one["summary"]["recording"]["complete"], true, "{one}");
    // robot2's own session exists, and a robot1-only viewer is told it does not (a 403
    // would confirm it).
    let (status, body) = clinic.router.get_status("/api/sessions/case1-55", &[]);
    assert_eq!(status, 404, "{body}");
    // The admin sees what was refused and what was stored.
    assert_eq!(clinic.router.login("boss", &test_password("boss")), 200);
    let (_, both) = clinic.router.get_status("/api/sessions/case1-99", &[]);
    assert!(
        both.to_string().contains("/srv/robot/out"),
        "admins see the paths: {both}"
    );
    let robot2_patients = clinic.router.get("/api/patients/P-robot2/sessions");
    let ids: Vec<&str> = robot2_patients
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|s| s["session_id"].as_str())
        .collect();
    assert_eq!(ids, ["case1-55", "case1-99"], "{robot2_patients}");
    assert_eq!(
        clinic.router.get_status("/api/sessions/case1-55", &[]).0,
        200
    );
    let view = clinic.router.get("/api/robots/robot2/view");
    assert_eq!(view["summaries_refused"], 3, "{view}");
    robot1.close().wait().unwrap();
    robot2.close().wait().unwrap();
}

/// A clinic service in peer mode (no router: its HTTP side is under test) with an admin, a
/// therapist and a viewer (`<name>-pw-for-tests`) and `extra` config lines.
fn http_clinic(tag: &str, extra: &str) -> (OutDir, ClinicService) {
    let dir = OutDir::new(tag);
    let config = clinic_config_with_users(
        &dir,
        &[
            ("boss", "admin", &["*"]),
            ("thera", "therapist", &["*"]),
            ("watcher", "viewer", &["*"]),
        ],
        extra,
    );
    let data = std::sync::Arc::new(OutDir::new(&format!("{tag}-data")));
    let clinic = ClinicService::peer(&config, &data);
    (dir, clinic)
}

/// `POST /api/login` as `user`, through the trusted proxy for `forwarded_for` when given.
fn login_from(http: &str, user: &str, password: &str, forwarded_for: Option<&str>) -> u16 {
    let body = serde_json::json!({"user": user, "password": password}).to_string();
    let mut req = ureq::post(format!("{http}/api/login"))
        .config()
        .http_status_as_error(false)
        .build()
        .header("content-type", "application/json");
    if let Some(a) = forwarded_for {
        req = req.header("x-forwarded-for", a);
    }
    req.send(&body).map(|r| r.status().as_u16()).unwrap_or(0)
}

/// `f(k)` for k in 0..n, all released at once; their results in order.
fn burst<T: Send + 'static>(n: usize, f: impl Fn(usize) -> T + Send + Sync + 'static) -> Vec<T> {
    let (f, gate) = (
        std::sync::Arc::new(f),
        std::sync::Arc::new(std::sync::Barrier::new(n)),
    );
    let threads: Vec<_> = (0..n)
        .map(|k| {
            let (f, gate) = (f.clone(), gate.clone());
            std::thread::spawn(move || {
                gate.wait();
                f(k)
            })
        })
        .collect();
    threads.into_iter().map(|t| t.join().unwrap()).collect()
}

/// A field of `/proc/<pid>/status`, KiB.
fn status_kib(pid: u32, field: &str) -> u64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(&format!("{field}:")))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or_else(|| panic!("no {field} in /proc/{pid}/status"))
}

#[test]
fn simultaneous_logins_are_limited_before_any_password_is_checked_and_hold_bounded_memory() {
    // 80 argon2 checks: alone, so that the real-time tests beside it keep their CPU.
    let _one_at_a_time = realtime_lock();
    let (_dir, mut clinic) = http_clinic("sl", "trusted_proxies = [\"127.0.0.1\"]");
    assert_eq!(clinic.login("boss", &test_password("boss")), 200);
    let (http, pid) = (clinic.http.clone(), clinic.child.id());
    let before_kib = status_kib(pid, "VmRSS");
    // The peak from here on (the kernel's high-water mark reset: clear_refs 5).
    std::fs::write(format!("/proc/{pid}/clear_refs"), "5").unwrap();
    // 40 at once from one client address behind the proxy, a known name, wrong passwords.
    let h = http.clone();
    let got = burst(40, move |_| {
        login_from(&h, "thera", "wrong", Some("192.0.2.1"))
    });
    let checked = got.iter().filter(|s| **s == 401).count();
    let limited = got.iter().filter(|s| **s == 429).count();
    assert!(
        checked <= 5,
        "{checked} of 40 checked, the limit is 5: {got:?}"
    );
    assert_eq!(checked + limited, 40, "{got:?}");
    // The right password from that address is refused until the window ends; from another
    // address the name still logs in (one address cannot lock a name out).
    assert_eq!(
        login_from(&http, "thera", &test_password("thera"), Some("192.0.2.1")),
        429
    );
    assert_eq!(
        login_from(&http, "thera", &test_password("thera"), Some("192.0.2.2")),
        200
    );
    // 40 at once from 40 addresses (as many clients behind the proxy): the pool of password
    // checks bounds what they hold; those past its queue are told to come back.
    let h = http.clone();
    let got = burst(40, move |k| {
        login_from(
            &h,
            &format!("u{k}"),
            "wrong",
            Some(&format!("198.51.100.{k}")),
        )
    });
    assert!(got.iter().all(|s| *s == 401 || *s == 503), "{got:?}");
    assert!(got.contains(&401), "{got:?}");
    // argon2id works in 19 MiB: 40 at once took 645 MiB and kept it; the pool of 2 checking
    // threads holds 2 x 19 = 38 MiB, allocated once.
    let grew_mib = status_kib(pid, "VmHWM").saturating_sub(before_kib) / 1024;
    eprintln!(
        "login burst: the service's peak grew by {grew_mib} MiB over {} MiB",
        before_kib / 1024
    );
    assert!(grew_mib < 60, "the service grew by {grew_mib} MiB");
    // Every refusal is audited: the first at once, the rest coalesced at the next flush.
    let refused = (limited + 1) as u64;
    let audited = clinic.wait_for(
        "the coalesced refusals in the audit",
        Duration::from_secs(15),
        |c| {
            let rows = c.get("/api/audit/logins");
            let n: u64 = rows
                .as_array()?
                .iter()
                .filter(|r| r["user"] == "thera")
                .filter_map(|r| {
                    let o = r["outcome"].as_str()?;
                    match o.strip_prefix("rate_limited") {
                        Some("") => Some(1),
                        Some(x) => x.trim_start_matches(" x").parse().ok(),
                        None => None,
                    }
                })
                .sum();
            (n == refused).then_some(rows)
        },
    );
    let rows = audited
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["user"] == "thera");
    assert!(
        rows.count() <= 5 + 1 + 2 + 1,
        "refusals written one by one: {audited}"
    );
}

#[test]
fn connections_that_never_finish_their_headers_are_closed_and_the_service_answers_meanwhile() {
    use std::io::{Read, Write};
    let (_dir, mut clinic) = http_clinic("slow", "header_read_timeout_s = 2.0");
    assert_eq!(clinic.login("watcher", &test_password("watcher")), 200);
    let addr = clinic.http.trim_start_matches("http://").to_string();
    let opened = Instant::now();
    let mut held: Vec<std::net::TcpStream> = (0..200)
        .map(|_| {
            let mut s = std::net::TcpStream::connect(&addr).unwrap();
            s.write_all(b"GET /api/me HTTP/1.1\r\nHost: 127.0.0.1\r\n")
                .unwrap();
            s
        })
        .collect();
    for _ in 0..20 {
        let (status, me) = clinic.get_status("/api/me", &[]);
        assert_eq!((status, me["user"].as_str()), (200, Some("watcher")));
    }
    // Each is closed by the service: not at once, and within the timeout's fixed ceiling.
    let ceiling = Duration::from_secs(2 + 8);
    for (k, s) in held.iter_mut().enumerate() {
        s.set_read_timeout(Some(Duration::from_millis(200)))
            .unwrap();
        let mut buf = [0u8; 512];
        loop {
            match s.read(&mut buf) {
                Ok(0) | Err(_) if opened.elapsed() > ceiling => break,
                Ok(0) => break,
                Ok(_) => {}
                Err(e)
                    if e.kind() == std::io::ErrorKind::WouldBlock
                        || e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(_) => break,
            }
            assert!(
                opened.elapsed() < ceiling,
                "connection {k} still open after {ceiling:?}"
            );
        }
    }
    assert!(
        opened.elapsed() > Duration::from_millis(1500),
        "closed before the timeout"
    );
}

#[test]
fn a_command_the_clinic_cannot_parse_is_refused_unforwarded_and_audited_as_an_excerpt() {
    let (_dir, mut clinic) = http_clinic("cmd", "");
    assert_eq!(clinic.login("watcher", &test_password("watcher")), 200);
    let garbage = format!("{{\"command\": \"{}\"}}", "x".repeat(15_000));
    let started = Instant::now();
    let (status, reply) = clinic.command("robot1", &garbage);
    // Forwarded, it would wait the robot's 3 s and end in a 504.
    assert_eq!(status, 400, "{reply}");
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "{:?}",
        started.elapsed()
    );
    let (status, reply) = clinic.command("robot1", r#"{"command":"pause"}"#);
    assert_eq!(status, 403, "a viewer's pause: {reply}");
    // A body past the limit is not even read.
    let big = format!("{{\"command\": \"{}\"}}", "y".repeat(20_000));
    let r = ureq::post(format!("{}/api/robots/robot1/cmd", clinic.http))
        .config()
        .http_status_as_error(false)
        .build()
        .header("content-type", "application/json")
        .header("cookie", clinic.cookie.as_deref().unwrap())
        .send(&big)
        .unwrap();
    assert_eq!(r.status().as_u16(), 413);
    // Patient data and logins are never cached; the page itself is revalidated.
    let r = ureq::get(format!("{}/api/me", clinic.http))
        .header("cookie", clinic.cookie.as_deref().unwrap())
        .call()
        .unwrap();
    assert_eq!(r.headers()["cache-control"], "no-store");
    let r = ureq::get(format!("{}/", clinic.http)).call().unwrap();
    assert_eq!(r.headers()["cache-control"], "no-cache");
    assert_eq!(clinic.login("boss", &test_password("boss")), 200);
    let audit = clinic.get("/api/audit/commands");
    let rows = audit.as_array().unwrap();
    let unparsed: Vec<&serde_json::Value> = rows
        .iter()
        .filter(|r| !r["command"]["unparsed_excerpt"].is_null())
        .collect();
    assert_eq!(unparsed.len(), 1, "{audit}");
    let excerpt = unparsed[0]["command"]["unparsed_excerpt"].as_str().unwrap();
    assert!(
        excerpt.chars().count() <= 257,
        "{} characters",
        excerpt.len()
    );
    assert_eq!(unparsed[0]["command"]["bytes"], garbage.len());
    assert_eq!(unparsed[0]["accepted"], false);
    assert!(
        audit.to_string().len() < 4_000,
        "the audit holds the whole body: {audit}"
    );

    // A liveliness token whose robot id is not one is ignored; a good one is followed.
    let peer = zenoh_session(&format!(
        r#"{{ mode: "peer", connect: {{ endpoints: ["{}"] }}, scouting: {{ multicast: {{ enabled: false }} }} }}"#,
        clinic.locators[0]
    ))
    .unwrap();
    let bad = peer
        .liveliness()
        .declare_token("rehab/not.a.robot.id/alive")
        .wait()
        .unwrap();
    let good = peer
        .liveliness()
        .declare_token("rehab/goodbot/alive")
        .wait()
        .unwrap();
    clinic.wait_for(
        "the good robot online (the control)",
        Duration::from_secs(10),
        |c| c.robot("goodbot").filter(|r| r["online"] == true),
    );
    let robots = clinic.get("/api/robots");
    assert_eq!(robots.as_array().unwrap().len(), 1, "{robots}");
    drop((bad, good));
    peer.close().wait().unwrap();
}

#[test]
fn api_me_stays_fast_while_two_clients_send_the_largest_subscribe_messages_accepted() {
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use tungstenite::client::IntoClientRequest;
    let _one_at_a_time = realtime_lock();
    let (_dir, mut clinic) = http_clinic("fx", "");
    assert_eq!(clinic.login("boss", &test_password("boss")), 200);
    let url = format!("{}/foxglove", clinic.http.replace("http://", "ws://"));
    let cookie = clinic.cookie.clone().unwrap();
    let connect = || {
        let mut req = url.as_str().into_client_request().unwrap();
        let h = req.headers_mut();
        h.insert(
            "Sec-WebSocket-Protocol",
            "foxglove.websocket.v1".parse().unwrap(),
        );
        h.insert("Cookie", cookie.parse().unwrap());
        let (mut ws, _) = tungstenite::connect(req).expect("the live view");
        if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
            s.set_read_timeout(Some(Duration::from_millis(100)))
                .unwrap();
        }
        ws
    };
    let mut clients = vec![connect(), connect(), connect()];
    // A robot's frames make its channels, advertised to the connected clients.
    let peer = zenoh_session(&format!(
        r#"{{ mode: "peer", connect: {{ endpoints: ["{}"] }}, scouting: {{ multicast: {{ enabled: false }} }} }}"#,
        clinic.locators[0]
    ))
    .unwrap();
    let mut channels: Vec<u64> = Vec::new();
    for ws in clients.iter_mut() {
        let mut mine = Vec::new();
        poll_until(
            "the robot's channels advertised",
            Duration::from_secs(10),
            || {
                peer.put("rehab/rfx/session/s-1/frames", forged_frame("rfx", "s-1"))
                    .wait()
                    .ok();
                while let Ok(tungstenite::Message::Text(t)) = ws.read() {
                    let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                    if v["op"] == "advertise" {
                        mine.extend(
                            v["channels"]
                                .as_array()
                                .unwrap()
                                .iter()
                                .filter_map(|c| c["id"].as_u64()),
                        );
                    }
                }
                (mine.len() >= 3).then_some(())
            },
        );
        channels = mine;
    }
    // The largest subscribe the service accepts: entries until just under its 64 KiB.
    let cap = 64 * 1024;
    let mut entries = Vec::new();
    let largest = loop {
        let k = entries.len();
        entries.push(serde_json::json!({"id": k, "channelId": channels[k % channels.len()]}));
        let text = serde_json::json!({"op": "subscribe", "subscriptions": entries}).to_string();
        if text.len() > cap - 64 {
            break text;
        }
    };
    // One byte past it ends that client's connection.
    let mut over = clients.pop().unwrap();
    let oversize = format!("{largest}{}", " ".repeat(cap + 1 - largest.len()));
    assert!(oversize.len() > cap);
    let _ = over.send(tungstenite::Message::text(oversize));
    poll_until(
        "the oversize client closed",
        Duration::from_secs(5),
        || match over.read() {
            Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::WouldBlock => None,
            Err(_) | Ok(tungstenite::Message::Close(_)) => Some(()),
            Ok(_) => None,
        },
    );
    let (stop, sent) = (
        std::sync::Arc::new(AtomicBool::new(false)),
        std::sync::Arc::new(AtomicU64::new(0)),
    );
    let senders: Vec<_> = clients
        .into_iter()
        .map(|mut ws| {
            let (stop, sent, text) = (stop.clone(), sent.clone(), largest.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    ws.send(tungstenite::Message::text(text.clone()))
                        .expect("the service took it");
                    sent.fetch_add(1, Ordering::Relaxed);
                }
            })
        })
        .collect();
    let mut ms: Vec<f64> = (0..200)
        .map(|_| {
            let t = Instant::now();
            let (status, _) = clinic.get_status("/api/me", &[]);
            assert_eq!(status, 200);
            std::thread::sleep(Duration::from_millis(10));
            t.elapsed().as_secs_f64() * 1000.0 - 10.0
        })
        .collect();
    stop.store(true, Ordering::Relaxed);
    for s in senders {
        s.join().unwrap();
    }
    ms.sort_by(f64::total_cmp);
    let (p99, sent) = (ms[197], sent.load(Ordering::Relaxed));
    eprintln!("/api/me under subscribe floods: p50 {:.2} ms, p99 {p99:.2} ms, max {:.2} ms; {sent} messages of {} bytes", ms[100], ms[199], largest.len());
    assert!(sent >= 20, "the clients sent only {sent} messages");
    assert!(
        p99 < 50.0,
        "/api/me p99 {p99:.1} ms while two clients sent {sent} subscribe messages"
    );
    peer.close().wait().unwrap();
}
