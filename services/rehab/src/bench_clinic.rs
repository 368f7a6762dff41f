//! `rehab bench clinic`: how many robots one clinic service follows. For each N, a fresh
//! `rehab clinic serve` process (a Zenoh peer, development accounts, its own data directory)
//! takes the telemetry of N robots at the real rate: each robot its own Zenoh session with
//! its liveliness token, publishing a frame of 5 ticks every 5 ms (1 kHz of samples), as the
//! supervisor does. Printed per N: the frames per second taken in, the end-to-end latency
//! (a frame's handover on the robot to the clinic's state, same clock), frames lost (sequence
//! gaps), and the clinic's CPU and resident memory over the measured window.

use std::io::BufRead;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context};
use rehab_telemetry::wire::{alive_key, session_key, Frame, TelemetrySample, FRAME_SCHEMA_VERSION};
use zenoh::Wait;

use crate::cli::ClinicBenchArgs;

/// Ticks per frame and the frame period: the supervisor's 5 ms drain at 1 kHz.
const TICKS_PER_FRAME: u64 = 5;
const FRAME_PERIOD: Duration = Duration::from_millis(5);

struct ClinicProcess {
    child: Child,
    http: String,
    locator: String,
    cookie: String,
    _data: tempdir::Dir,
}

mod tempdir {
    /// A scratch directory removed when dropped.
    pub struct Dir(pub std::path::PathBuf);
    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

impl ClinicProcess {
    fn start(n: usize) -> anyhow::Result<ClinicProcess> {
        let data = tempdir::Dir(
            std::env::temp_dir().join(format!("rehab-bench-clinic-{}-{n}", std::process::id())),
        );
        let mut child = Command::new(std::env::current_exe()?)
            .args(["clinic", "serve", "--dev", "--http", "127.0.0.1:0"])
            .args(["--config", "config/clinic/clinic.toml", "--data-dir"])
            .arg(&data.0)
            .args(["--zenoh-config", "config/zenoh/clinic-peer.json5"])
            .args(["--listen", "tcp/127.0.0.1:0"])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("cannot start the clinic service")?;
        let out = child.stdout.take().ok_or_else(|| anyhow!("no stdout"))?;
        let (mut http, mut locator) = (None, None);
        let mut lines = std::io::BufReader::new(out).lines();
        for line in lines.by_ref().map_while(Result::ok) {
            if let Some(l) = line.strip_prefix("zenoh locators: ") {
                locator = l.split_whitespace().next().map(String::from);
            } else if let Some(u) = line.strip_prefix("dashboard at ") {
                http = Some(u.trim_end_matches('/').to_string());
            }
            if http.is_some() && locator.is_some() {
                break;
            }
        }
        // Its later output is read on and dropped.
        std::thread::spawn(move || lines.for_each(drop));
        let (Some(http), Some(locator)) = (http, locator) else {
            let _ = child.kill();
            anyhow::bail!("the clinic service printed no addresses (run from the repository root)");
        };
        let r = ureq::post(format!("{http}/api/login"))
            .header("content-type", "application/json")
            .send(r#"{"user":"admin","password":"admin-example"}"#)
            .context("log in to the clinic service")?;
        let cookie = r
            .headers()
            .get("set-cookie")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.split(';').next())
            .ok_or_else(|| anyhow!("the login set no cookie"))?
            .to_string();
        Ok(ClinicProcess {
            child,
            http,
            locator,
            cookie,
            _data: data,
        })
    }

    fn stats(&self, reset: bool) -> anyhow::Result<serde_json::Value> {
        let url = format!(
            "{}/api/stats{}",
            self.http,
            if reset { "?reset=true" } else { "" }
        );
        Ok(ureq::get(url)
            .header("cookie", &self.cookie)
            .call()?
            .body_mut()
            .read_json()?)
    }

    /// (CPU seconds, resident KiB) from /proc.
    fn usage(&self) -> (f64, u64) {
        proc_usage(self.child.id())
    }
}

impl Drop for ClinicProcess {
    fn drop(&mut self) {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(self.child.id() as i32),
            nix::sys::signal::Signal::SIGTERM,
        );
        let _ = self.child.wait();
    }
}

/// A process's CPU seconds (user + system) and resident memory (KiB).
pub fn proc_usage(pid: u32) -> (f64, u64) {
    // SAFETY: sysconf reads a constant of the system; no pointer is involved.
    let tick = match unsafe { libc::sysconf(libc::_SC_CLK_TCK) } {
        t if t > 0 => t as f64,
        _ => 100.0,
    };
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let after = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = after.split_whitespace().collect();
    let cpu = [11, 12]
        .iter()
        .filter_map(|&i| f.get(i).and_then(|v| v.parse::<f64>().ok()))
        .sum::<f64>()
        / tick;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    (cpu, rss)
}

/// One simulated robot until `stop`: its own Zenoh session, liveliness and frames.
fn robot(
    id: String,
    locator: String,
    stop: Arc<AtomicBool>,
    sent: Arc<AtomicU64>,
) -> anyhow::Result<()> {
    let mut c = zenoh::Config::default();
    for (k, v) in [
        ("mode", r#""peer""#.to_string()),
        ("scouting/multicast/enabled", "false".into()),
        ("listen/endpoints", "[]".into()),
        ("connect/endpoints", format!("[{locator:?}]")),
    ] {
        c.insert_json5(k, &v).map_err(|e| anyhow!("{k}: {e}"))?;
    }
    let session = zenoh::open(c)
        .wait()
        .map_err(|e| anyhow!("robot {id}: {e}"))?;
    let _alive = session
        .liveliness()
        .declare_token(alive_key(&id))
        .wait()
        .map_err(|e| anyhow!("{e}"))?;
    let sid = format!("bench-{}", std::process::id());
    let publisher = session
        .declare_publisher(session_key(&id, &sid, "frames"))
        .wait()
        .map_err(|e| anyhow!("{e}"))?;
    let mut frame = Frame {
        schema_version: FRAME_SCHEMA_VERSION,
        robot_id: id.clone(),
        session_id: sid,
        seq: 0,
        period_s: 0.001,
        samples: Vec::new(),
    };
    let mut next = Instant::now();
    let mut tick = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let now_ns = rehab_telemetry::now_ns();
        frame.samples.clear();
        for _ in 0..TICKS_PER_FRAME {
            let mut s = sample(tick);
            s.supervisor_ns = now_ns;
            frame.samples.push(s);
            tick += 1;
        }
        publisher
            .put(frame.encode())
            .wait()
            .map_err(|e| anyhow!("{e}"))?;
        frame.seq += 1;
        sent.fetch_add(1, Ordering::Relaxed);
        next += FRAME_PERIOD;
        match next.checked_duration_since(Instant::now()) {
            Some(d) => std::thread::sleep(d),
            None => next = Instant::now(), // behind: no burst to catch up
        }
    }
    let _ = session.close().wait();
    Ok(())
}

/// A plausible tick of the case I ellipse (the values only give the frame its real size).
fn sample(tick: u64) -> TelemetrySample {
    let t = tick as f64 * 0.001;
    let (s, c) = (t * 0.628).sin_cos();
    TelemetrySample {
        tick,
        theta_r: [0.3 * s, 0.4 * c],
        theta_d: [0.3 * s, 0.4 * c],
        theta: [0.3 * s, 0.4 * c],
        theta_dot: [0.0; 2],
        endpoint: [0.25 + 0.1 * c, 0.3 + 0.06 * s],
        endpoint_r: [0.25 + 0.1 * c, 0.3 + 0.06 * s],
        tau: [0.1 * s, 0.05 * c],
        tau_applied: [0.0; 2],
        tau_h: [0.0; 2],
        tau_h_hat: [0.01 * s, 0.0],
        d_hat: [0.0; 2],
        k_hat: [0.0; 2],
        tau_i: [0.0; 2],
        plant_mode: 0,
        held_command: 0,
        teleop_state: 0,
        teleop_status: 0,
        teleop_flags: 0,
        supervisor_ns: 0,
    }
}

struct Row {
    n: usize,
    frames_per_s: f64,
    p50_us: u64,
    p99_us: u64,
    max_us: u64,
    missing: u64,
    loss: f64,
    cpu_percent: f64,
    rss_mib: f64,
}

fn one(n: usize, seconds: f64) -> anyhow::Result<Row> {
    let clinic = ClinicProcess::start(n)?;
    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicU64::new(0));
    let robots: Vec<_> = (0..n)
        .map(|k| {
            let (id, loc, st, se) = (
                format!("bench{k}"),
                clinic.locator.clone(),
                stop.clone(),
                sent.clone(),
            );
            std::thread::spawn(move || robot(id, loc, st, se))
        })
        .collect();
    let online = Instant::now();
    while clinic.stats(false)?["robots_online"].as_u64() != Some(n as u64) {
        if online.elapsed() > Duration::from_secs(30) {
            anyhow::bail!("{n} robots not online at the clinic within 30 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(2)); // warm-up: connections and first frames
    clinic.stats(true)?;
    let (cpu0, _) = clinic.usage();
    let sent0 = sent.load(Ordering::Relaxed);
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let wall = t0.elapsed().as_secs_f64();
    let (cpu1, rss) = clinic.usage();
    let sent_n = sent.load(Ordering::Relaxed) - sent0;
    let s = clinic.stats(false)?;
    stop.store(true, Ordering::Relaxed);
    for r in robots {
        r.join().map_err(|_| anyhow!("a robot thread panicked"))??;
    }
    let frames = s["frames"].as_u64().unwrap_or(0);
    let missing = s["frames_missing"].as_u64().unwrap_or(0);
    Ok(Row {
        n,
        frames_per_s: frames as f64 / wall,
        p50_us: s["latency_us"]["p50"].as_u64().unwrap_or(0),
        p99_us: s["latency_us"]["p99"].as_u64().unwrap_or(0),
        max_us: s["latency_us"]["max"].as_u64().unwrap_or(0),
        missing,
        loss: if sent_n > 0 {
            missing as f64 / (frames + missing).max(1) as f64
        } else {
            0.0
        },
        cpu_percent: 100.0 * (cpu1 - cpu0) / wall,
        rss_mib: rss as f64 / 1024.0,
    })
}

pub fn run(a: &ClinicBenchArgs) -> anyhow::Result<()> {
    if !Path::new("config/clinic/clinic.toml").exists() {
        anyhow::bail!("run `rehab bench clinic` from the repository root (it starts the clinic service with config/clinic/clinic.toml)");
    }
    if !(a.seconds.is_finite() && (1.0..=600.0).contains(&a.seconds)) {
        anyhow::bail!("--seconds must be 1 to 600, got {}", a.seconds);
    }
    if let Some(n) = a.robots.iter().find(|&&n| n == 0 || n > 200) {
        anyhow::bail!("--robots: each N must be 1 to 200, got {n}");
    }
    println!(
        "One clinic service, N robots at 1 kHz (a 5-tick frame every 5 ms each), {} s measured per N",
        a.seconds
    );
    println!(
        "{:>4} {:>10} {:>9} {:>9} {:>9} {:>8} {:>8} {:>12} {:>9} {:>14}",
        "N",
        "frames/s",
        "p50 ms",
        "p99 ms",
        "max ms",
        "lost",
        "loss %",
        "clinic CPU %",
        "RSS MiB",
        "CPU %/robot"
    );
    for &n in &a.robots {
        let r = one(n, a.seconds)?;
        println!(
            "{:>4} {:>10.0} {:>9.2} {:>9.2} {:>9.2} {:>8} {:>8.3} {:>12.1} {:>9.1} {:>14.2}",
            r.n,
            r.frames_per_s,
            r.p50_us as f64 / 1000.0,
            r.p99_us as f64 / 1000.0,
            r.max_us as f64 / 1000.0,
            r.missing,
            100.0 * r.loss,
            r.cpu_percent,
            r.rss_mib,
            r.cpu_percent / r.n as f64
        );
    }
    Ok(())
}
