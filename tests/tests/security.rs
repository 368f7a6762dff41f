//! The secured clinic: the committed router config (`config/zenoh/clinic-router.json5`: TLS,
//! user/password, access control) run by `rehab clinic serve` in router mode, with robots
//! (`rehab serve`) and clinicians as clients built from the committed client configs. Only the
//! certificates (made here with rcgen), the passwords, paths and ports are the test's own.

use std::path::PathBuf;
use std::process::{Command, Stdio};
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
        let router = ClinicService::start(&[
            "--zenoh-config",
            path.to_str().unwrap(),
            "--listen",
            "tls/127.0.0.1:0",
        ]);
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
        let mut c = Command::new(release_bin("rehab"));
        c.arg("serve")
            .arg(config_dir().join("session"))
            .args(["--prefix", &prefix.0, "--seconds", "2", "--robot-id", robot])
            .arg("--zenoh-config")
            .arg(&cfg)
            .arg("--out")
            .arg(self.dir.0.join(robot))
            .env("RUST_LOG", "info")
            .stdin(Stdio::null());
        KillOnDrop(Some(spawn(c)))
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
    let r = command(&alice, "robot1", r#"{"command":"start","session":"case1"}"#)
        .expect("robot1 answers");
    assert_eq!(r["accepted"], true, "{r}");
    let summary = router.wait_for(
        "robot1's summary at the router",
        Duration::from_secs(20),
        |c| {
            let v = c.get("/api/robots/robot1/view");
            (!v["summary"].is_null()).then(|| v["summary"].clone())
        },
    );
    assert_eq!(summary["controller"], "HIPC", "{summary}");
    assert_eq!(summary["final_state"], "finished", "{summary}");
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
