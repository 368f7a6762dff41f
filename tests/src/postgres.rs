//! A real PostgreSQL server per test: `initdb` in a temporary directory, a loopback port of its
//! own, password authentication (SCRAM), run as an unprivileged user when the tests run as
//! root (PostgreSQL refuses root). Killed and started again on the same data for the outage
//! tests; stopped and removed when dropped.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The unprivileged account the server runs as under root (`nobody`).
const UNPRIVILEGED: u32 = 65534;
const USER: &str = "rehab";

/// A PostgreSQL server of a test's own: initdb in a temporary directory, on a free port, as an
/// unprivileged user; stopped and removed when dropped.
pub struct PgServer {
    /// Its data directory (and the server's log).
    pub dir: PathBuf,
    /// The port it listens on (127.0.0.1).
    pub port: u16,
    password: String,
    server: Option<Child>,
}

/// PostgreSQL's programs: on the PATH, or where Debian's package puts them.
fn program(name: &str) -> PathBuf {
    let on_path = std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|d| d.join(name))
            .find(|p| p.is_file())
    });
    if let Some(p) = on_path {
        return p;
    }
    let mut versions: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.path().join("bin").join(name))
                .collect()
        })
        .unwrap_or_default();
    versions.sort();
    versions
        .pop()
        .filter(|p| p.is_file())
        .unwrap_or_else(|| panic!("no {name}: scripts/test installs PostgreSQL (apt's postgresql)"))
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

/// `program args…`, as the unprivileged user when we are root (setpriv execs: the child's pid
/// is the program's, so a kill reaches it).
fn as_server_user(program: &Path) -> Command {
    if is_root() {
        let mut c = Command::new("setpriv");
        c.arg(format!("--reuid={UNPRIVILEGED}"))
            .arg(format!("--regid={UNPRIVILEGED}"))
            .arg("--clear-groups")
            .arg("--")
            .arg(program);
        c
    } else {
        Command::new(program)
    }
}

fn chown_to_server_user(path: &Path) {
    if is_root() {
        let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        let rc = unsafe { libc::chown(c.as_ptr(), UNPRIVILEGED, UNPRIVILEGED) };
        assert_eq!(rc, 0, "chown {}", path.display());
    }
}

impl PgServer {
    /// A fresh cluster in a directory of its own, started and accepting connections.
    pub fn start(tag: &str) -> PgServer {
        PgServer::start_with(tag, false)
    }

    /// A server that takes TLS connections only (`hostssl`), with a certificate for
    /// `localhost` signed by the test CA in `<dir>/ca.pem` ([`crate::write_certs`]).
    pub fn start_tls_only(tag: &str) -> PgServer {
        PgServer::start_with(tag, true)
    }

    fn start_with(tag: &str, tls_only: bool) -> PgServer {
        let dir = std::env::temp_dir().join(format!("rehab-pg-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        chown_to_server_user(&dir);
        let password = format!("pw-{tag}-{}", std::process::id());
        let pwfile = dir.join("pwfile");
        std::fs::write(&pwfile, &password).unwrap();
        chown_to_server_user(&pwfile);
        let data = dir.join("data");
        let out = as_server_user(&program("initdb"))
            .arg("-D")
            .arg(&data)
            .args([
                "-U",
                USER,
                "--auth=scram-sha-256",
                "--encoding=UTF8",
                "--no-instructions",
            ])
            .arg(format!("--pwfile={}", pwfile.display()))
            .stdout(Stdio::null())
            .output()
            .expect("initdb");
        assert!(
            out.status.success(),
            "initdb: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        if tls_only {
            crate::write_certs(&dir);
            for f in ["router.pem", "router-key.pem"] {
                chown_to_server_user(&dir.join(f));
            }
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(
                dir.join("router-key.pem"),
                std::fs::Permissions::from_mode(0o600),
            )
            .unwrap();
            let conf = format!(
                "\nssl = on\nssl_cert_file = '{}'\nssl_key_file = '{}'\n",
                dir.join("router.pem").display(),
                dir.join("router-key.pem").display()
            );
            let mut c = std::fs::OpenOptions::new()
                .append(true)
                .open(data.join("postgresql.conf"))
                .unwrap();
            std::io::Write::write_all(&mut c, conf.as_bytes()).unwrap();
            std::fs::write(
                data.join("pg_hba.conf"),
                "local all all scram-sha-256\nhostssl all all 127.0.0.1/32 scram-sha-256\nhostssl all all ::1/128 scram-sha-256\n",
            )
            .unwrap();
        }
        let mut s = PgServer {
            dir,
            port: crate::free_port(),
            password,
            server: None,
        };
        s.run();
        s
    }

    /// The URL by the host name the certificate names.
    pub fn url_by_name(&self) -> String {
        self.url().replace("@127.0.0.1:", "@localhost:")
    }

    /// `postgres://rehab:…@127.0.0.1:<port>/postgres`.
    pub fn url(&self) -> String {
        format!(
            "postgres://{USER}:{}@127.0.0.1:{}/postgres",
            self.password, self.port
        )
    }

    fn run(&mut self) {
        let data = self.dir.join("data");
        let log = std::fs::File::create(self.dir.join("server.log")).unwrap();
        let child = as_server_user(&program("postgres"))
            .arg("-D")
            .arg(&data)
            .args([
                "-p",
                &self.port.to_string(),
                "-c",
                "listen_addresses=127.0.0.1",
            ])
            .arg("-c")
            .arg(format!("unix_socket_directories={}", self.dir.display()))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("postgres");
        self.server = Some(child);
        self.wait_ready(Duration::from_secs(30));
    }

    /// Until the postmaster says `ready` in its pid file (it accepts connections then).
    fn wait_ready(&mut self, ceiling: Duration) {
        let pid_file = self.dir.join("data/postmaster.pid");
        let until = Instant::now() + ceiling;
        loop {
            let ready = std::fs::read_to_string(&pid_file)
                .map(|t| t.lines().nth(7).is_some_and(|l| l.trim() == "ready"))
                .unwrap_or(false);
            if ready {
                return;
            }
            if let Some(Ok(Some(status))) = self.server.as_mut().map(|c| c.try_wait()) {
                panic!("postgres exited ({status}): {}", self.log());
            }
            assert!(
                Instant::now() < until,
                "postgres not ready within {ceiling:?}: {}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The server's log so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("server.log")).unwrap_or_default()
    }

    /// SIGKILL to the postmaster, as a crash or a pulled cable would leave it.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.server.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Starts the server again on the same data and port (after [`kill`](Self::kill)).
    pub fn restart(&mut self) {
        self.kill();
        // The killed postmaster's children see it gone and exit; until then the port is theirs.
        let until = Instant::now() + Duration::from_secs(20);
        while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_ok()
            && Instant::now() < until
        {
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = std::fs::remove_file(self.dir.join("data/postmaster.pid"));
        self.run();
    }

    /// Runs SQL with `psql` (as the tests' own view of the database, not the service's).
    pub fn psql(&self, sql: &str) -> String {
        let out = Command::new(program("psql"))
            .args([
                "-h",
                "127.0.0.1",
                "-p",
                &self.port.to_string(),
                "-U",
                USER,
                "-d",
                "postgres",
            ])
            .args(["-X", "-A", "-t", "-v", "ON_ERROR_STOP=1", "-c", sql])
            .env("PGPASSWORD", &self.password)
            .output()
            .expect("psql");
        assert!(
            out.status.success(),
            "psql {sql}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).trim().to_string()
    }
}

impl Drop for PgServer {
    fn drop(&mut self) {
        self.kill();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}
