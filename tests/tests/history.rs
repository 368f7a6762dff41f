//! The clinic's history and its front door: a session the clinic missed while it was killed is
//! filled in from the robot once it is back (once, with the robot's final summary); the
//! service refuses the committed example passwords off development mode and loopback, foreign
//! Hosts and Origins, and too many failed logins; its responses forbid framing.
//! Real processes: `rehab serve`, `rehab clinic serve`, Zenoh on loopback.

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use rehab_tests::*;

fn robot_id(tag: &str) -> String {
    format!("h{tag}{}", std::process::id())
}

/// The clinic as a Zenoh client of the robot's fixed endpoint (it can be restarted and find
/// the robot again), with the committed example accounts, logged in as their admin.
fn clinic_of(robot_endpoint: &str, data: &Arc<OutDir>) -> ClinicService {
    let mut c = ClinicService::spawn(
        &config_dir().join("clinic/clinic.toml"),
        data,
        &["--connect", robot_endpoint, "--dev"],
    );
    assert_eq!(c.login("admin", &example_password("admin")), 200);
    c
}

fn sessions_of(clinic: &ClinicService, patient: &str) -> Vec<serde_json::Value> {
    clinic
        .get(&format!("/api/patients/{patient}/sessions"))
        .as_array()
        .cloned()
        .unwrap_or_default()
}

#[test]
fn a_session_the_clinic_missed_while_killed_is_in_the_history_once_with_the_robots_summary() {
    let _one_at_a_time = realtime_lock();
    let robot = robot_id("k");
    let patient = format!("P-k{}", std::process::id());
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (prefix, out) = (Prefix::new("hk"), OutDir::new("hk"));
    let args = [
        "--zenoh-listen",
        &endpoint,
        "--robot-id",
        &robot,
        "--seconds",
        "3",
    ];
    let sessions = config_dir().join("session");
    let daemon = serve_cmd("rehab", &sessions, &prefix, &out.0, &args);
    let _daemon = KillOnDrop(Some(spawn(daemon)));
    let data = Arc::new(OutDir::new("hk-data"));
    let clinic = clinic_of(&endpoint, &data);
    clinic.wait_for("the robot online", Duration::from_secs(15), |c| {
        c.robot(&robot)
            .filter(|r| r["online"] == true && r["summaries_checked"] == 0)
    });

    // Start a 4 s session, and kill the clinic while it runs.
    let start = format!(
        r#"{{"command":"start","session":"case1","patient_id":"{patient}","duration_s":4}}"#
    );
    let (_, r) = clinic.command(&robot, &start);
    assert_eq!(r["accepted"], true, "{r}");
    clinic.wait_for("the session active", Duration::from_secs(10), |c| {
        c.robot(&robot).filter(|r| r["info"]["state"] == "active")
    });
    kill(clinic.child.id() as i32, libc::SIGKILL);
    drop(clinic);
    let summary_file = out.0.join("run1/summary.json");
    let summary: serde_json::Value =
        poll_until("the robot's summary.json", Duration::from_secs(30), || {
            std::fs::read_to_string(&summary_file)
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok())
        });
    assert_eq!(
        summary["patient_id"],
        patient.as_str(),
        "the robot records who it was for"
    );

    // Back: the robot is asked for its sessions, and the missed one is stored once.
    let clinic = clinic_of(&endpoint, &data);
    clinic.wait_for(
        "the robot's sessions checked",
        Duration::from_secs(15),
        |c| c.robot(&robot).filter(|r| r["summaries_checked"] == 1),
    );
    let stored = sessions_of(&clinic, &patient);
    assert_eq!(stored.len(), 1, "{stored:?}");
    let s = &stored[0];
    assert_eq!(s["session_id"], summary["session_id"]);
    assert_eq!(s["source"], "filled_in");
    assert_eq!(s["outcome"], summary["outcome"]);
    assert_eq!(
        s["measures"], summary["outcomes"],
        "the robot's final measures"
    );
    assert_eq!(s["plan"]["duration_s"], 4.0);
    let full = clinic.get(&format!(
        "/api/sessions/{}",
        summary["session_id"].as_str().unwrap()
    ));
    assert_eq!(full["summary"], summary, "the robot's whole final summary");

    // A second session, seen live; a third start of the clinic fills in nothing twice.
    let start = start.replace(r#""duration_s":4"#, r#""duration_s":2"#);
    let (_, r) = clinic.command(&robot, &start);
    assert_eq!(r["accepted"], true, "{r}");
    clinic.wait_for("the live session stored", Duration::from_secs(30), |c| {
        (sessions_of(c, &patient).len() == 2).then_some(())
    });
    drop(clinic);
    let clinic = clinic_of(&endpoint, &data);
    clinic.wait_for(
        "the robot's sessions checked again",
        Duration::from_secs(15),
        |c| c.robot(&robot).filter(|r| r["summaries_checked"] == 2),
    );
    let sources: Vec<String> = sessions_of(&clinic, &patient)
        .iter()
        .map(|s| s["source"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(sources, ["filled_in", "live"], "each session once");
}

/// `rehab clinic serve ARGS…` expected to refuse to start; returns its stderr.
fn refused_start(args: &[&str]) -> String {
    let data = OutDir::new(&format!("hr-{}", free_port()));
    let out = Command::new(release_bin("rehab"))
        .args([
            "clinic",
            "serve",
            "--seconds",
            "5",
            "--connect",
            "tcp/127.0.0.1:1",
            "--data-dir",
        ])
        .arg(&data.0)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("rehab clinic serve");
    assert!(!out.status.success(), "it started: {args:?}");
    String::from_utf8_lossy(&out.stderr).to_string()
}

#[test]
fn the_example_passwords_serve_only_in_development_mode_on_loopback() {
    let committed = config_dir().join("clinic/clinic.toml");
    let committed = committed.to_str().unwrap();
    let e = refused_start(&["--config", committed, "--http", "127.0.0.1:0"]);
    assert!(e.contains("example password") && e.contains("--dev"), "{e}");
    let e = refused_start(&["--config", committed, "--http", "0.0.0.0:0", "--dev"]);
    assert!(e.contains("not a loopback address"), "{e}");
    let bad = OutDir::new("hr-bad");
    std::fs::create_dir_all(&bad.0).unwrap();
    let cfg = bad.0.join("clinic.toml");
    std::fs::write(&cfg, "users_file = \"nope.toml\"\ndata_dir = \"d\"\nserver_names = []\nlogin_failures_per_minute = 5\nlogin_idle_timeout_s = 60.0\nlogin_max_age_s = 600.0\n").unwrap();
    let e = refused_start(&["--config", cfg.to_str().unwrap(), "--dev"]);
    assert!(e.contains("nope.toml"), "{e}");
}

#[test]
fn foreign_hosts_and_origins_are_refused_and_responses_forbid_framing_and_logins_are_rate_limited()
{
    let data = Arc::new(OutDir::new(&format!("hs-{}", free_port())));
    let mut clinic = ClinicService::spawn(
        &config_dir().join("clinic/clinic.toml"),
        &data,
        &["--connect", "tcp/127.0.0.1:1", "--dev"],
    );
    let port = clinic.http.rsplit(':').next().unwrap().to_string();
    assert_eq!(clinic.login("admin", &example_password("admin")), 200);
    let get = |host: &str, path: &str, extra: &str| {
        raw_http(
            &clinic.http,
            &format!("GET {path} HTTP/1.1\r\nHost: {host}\r\n{extra}Connection: close\r\n\r\n"),
        )
    };
    let (status, page) = get(&format!("127.0.0.1:{port}"), "/", "");
    assert_eq!(status, 200);
    let head = page.to_ascii_lowercase();
    assert!(
        head.contains("content-security-policy: default-src 'self'"),
        "{head}"
    );
    assert!(head.contains("frame-ancestors 'none'"));
    assert!(head.contains("x-frame-options: deny"));
    assert!(head.contains("x-content-type-options: nosniff"));
    // DNS rebinding: the page reached under another name.
    let (status, body) = get(&format!("evil.example:{port}"), "/", "");
    assert_eq!(status, 403, "{body}");
    assert!(body.contains("evil.example"));
    let (status, _) = get(&format!("localhost:{port}"), "/api/robots", "");
    assert_eq!(status, 401, "the API needs a login");
    // Another site's page posting a login (or anything) is refused.
    let login = |origin: &str, password: &str| {
        let body = format!(r#"{{"user":"therapist","password":"{password}"}}"#);
        raw_http(
            &clinic.http,
            &format!(
                "POST /api/login HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n{origin}Content-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            ),
        )
    };
    let (status, body) = login("Origin: http://evil.example\r\n", "therapist-example");
    assert_eq!(status, 403, "{body}");
    let (status, ok) = login(
        &format!("Origin: http://127.0.0.1:{port}\r\n"),
        "therapist-example",
    );
    assert_eq!(status, 200, "{ok}");
    let cookie = ok
        .lines()
        .find(|l| l.to_ascii_lowercase().starts_with("set-cookie:"))
        .unwrap();
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );
    // Five failures in a minute, then even the right password waits.
    for k in 0..5 {
        assert_eq!(login("", "guess").0, 401, "failure {k}");
    }
    let (status, body) = login("", "therapist-example");
    assert_eq!(status, 429, "{body}");
    assert!(body.to_ascii_lowercase().contains("retry-after:"), "{body}");
    // The address is blocked for every name now; the admin's earlier login still reads the
    // audit of these attempts.
    assert_eq!(clinic.login("admin", &example_password("admin")), 429);
    let logins = clinic.get("/api/audit/logins");
    let outcomes: Vec<&str> = logins
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["outcome"].as_str().unwrap())
        .collect();
    assert_eq!(
        outcomes,
        [
            "ok",
            "ok",
            "failed",
            "failed",
            "failed",
            "failed",
            "failed",
            "rate_limited",
            "rate_limited"
        ],
        "{logins}"
    );
}

/// One HTTPS request to 127.0.0.1:`port`, trusting only the test CA in `ca_pem`.
fn raw_https(port: &str, ca_pem: &Path, request: &str) -> Result<(u16, String), String> {
    use rustls_pki_types::pem::PemObject;
    use std::io::{Read, Write};
    let ca = rustls_pki_types::CertificateDer::from_pem_file(ca_pem).map_err(|e| e.to_string())?;
    let mut roots = rustls::RootCertStore::empty();
    roots.add(ca).map_err(|e| e.to_string())?;
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let config = rustls::ClientConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?
        .with_root_certificates(roots)
        .with_no_client_auth();
    let name = rustls_pki_types::ServerName::try_from("localhost").map_err(|e| e.to_string())?;
    let conn = rustls::ClientConnection::new(Arc::new(config), name).map_err(|e| e.to_string())?;
    let tcp =
        std::net::TcpStream::connect(format!("127.0.0.1:{port}")).map_err(|e| e.to_string())?;
    tcp.set_read_timeout(Some(Duration::from_secs(10))).ok();
    let mut tls = rustls::StreamOwned::new(conn, tcp);
    tls.write_all(request.as_bytes())
        .map_err(|e| e.to_string())?;
    let mut text = String::new();
    let _ = tls.read_to_string(&mut text);
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    Ok((status, text))
}

#[test]
fn with_a_certificate_the_service_speaks_https_only_and_its_login_cookie_is_secure() {
    let dir = OutDir::new("htls");
    let config = clinic_config_with_users(
        &dir,
        &[("nurse", "therapist", &["*"])],
        "tls_cert_file = \"router.pem\"\ntls_key_file = \"router-key.pem\"",
    );
    write_certs(&dir.0);
    let data = Arc::new(OutDir::new("htls-data"));
    let clinic = ClinicService::spawn(&config, &data, &["--connect", "tcp/127.0.0.1:1"]);
    assert!(clinic.http.starts_with("https://"), "{}", clinic.http);
    let port = clinic.http.rsplit(':').next().unwrap().to_string();
    let ca = dir.0.join("ca.pem");
    let body = format!(
        r#"{{"user":"nurse","password":"{}"}}"#,
        test_password("nurse")
    );
    let (status, text) = raw_https(
        &port,
        &ca,
        &format!(
            "POST /api/login HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        ),
    )
    .expect("an HTTPS exchange");
    assert_eq!(status, 200, "{text}");
    let head = text.to_ascii_lowercase();
    let cookie = head
        .lines()
        .find(|l| l.starts_with("set-cookie:"))
        .unwrap_or("");
    assert!(
        cookie.contains("; secure") && cookie.contains("httponly"),
        "{cookie}"
    );
    assert!(
        head.contains("strict-transport-security: max-age="),
        "{head}"
    );
    // Plain HTTP on the same port gets no page.
    let (status, _) = raw_http(
        &format!("http://127.0.0.1:{port}"),
        &format!("GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n"),
    );
    assert_eq!(status, 0, "plain HTTP was answered");
    // A certificate the client does not trust ends the handshake (here: another CA).
    let other = OutDir::new("htls-other");
    std::fs::create_dir_all(&other.0).unwrap();
    write_certs(&other.0);
    let r = raw_https(&port, &other.0.join("ca.pem"), "GET / HTTP/1.1\r\n\r\n");
    assert!(
        r.as_ref().is_err_and(|e| e.contains("certificate")),
        "{r:?}"
    );
}
