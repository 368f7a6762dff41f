//! The drive simulator beside the group (`[driver.cia402.simulator]` of a cia402 robot_pc with an
//! emulated bus): started before the plant, since the plant's configure needs the drives on
//! the bus, and stopped after the group (the drives then see the master go and log it). It is
//! hardware to the group, not a stage: the supervisor does not watch it; the plant's master
//! does, through the drives' heartbeats and feedback.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context};
use rehab_common::config::{BusKind, SessionConfig};

use crate::plan::LaunchOptions;

/// The drive simulator beside the group: its process, its bus's address and its output.
pub struct DriveBench {
    child: std::process::Child,
    /// The emulated bus's address (the plant's `--can-bus`).
    pub addr: SocketAddr,
    /// Where its bus log and account go.
    pub out_dir: PathBuf,
}

/// Whether this session's driver needs the drive simulator.
pub fn needed(cfg: &SessionConfig) -> bool {
    cfg.robot_pc
        .driver
        .cia402()
        .is_some_and(|d| d.bus == BusKind::Emulated && d.simulator.is_some())
}

impl DriveBench {
    /// Starts the drive simulator beside this executable, named after it (`rehab` starts
    /// `rehab-drive-sim`; a build with controllers of its own starts its own, which knows them),
    /// and waits for its bus port.
    pub fn start(
        cfg: &SessionConfig,
        opts: &LaunchOptions,
        out_dir: &Path,
    ) -> anyhow::Result<DriveBench> {
        let binary = crate::child::companion_binary("drive-sim")?;
        let dir = out_dir.join("drive-sim");
        std::fs::create_dir_all(&dir)?;
        let port_file = dir.join("can-bus.port");
        let _ = std::fs::remove_file(&port_file);
        let mut cmd = Command::new(&binary);
        cmd.arg("--session")
            .arg(&opts.session)
            .arg("--out")
            .arg(&dir);
        if let Some(p) = &opts.robot_pc {
            cmd.arg("--robot-pc").arg(p);
        }
        for (flag, v) in [
            ("--duration-s", opts.duration_s),
            ("--period-s", opts.period_s),
        ] {
            if let Some(v) = v {
                cmd.arg(flag).arg(v.to_string());
            }
        }
        cmd.args(&opts.drive_sim_args).stdin(Stdio::null());
        let mut child = cmd
            .spawn()
            .with_context(|| format!("cannot start the drive simulator {}", binary.display()))?;
        let start = Instant::now();
        let limit = Duration::from_secs_f64(cfg.robot_pc.startup_timeout_s);
        loop {
            if let Ok(text) = std::fs::read_to_string(&port_file) {
                let port: u16 = text
                    .trim()
                    .parse()
                    .map_err(|_| anyhow!("{}: not a port", port_file.display()))?;
                tracing::info!("drive simulator (pid {}) on 127.0.0.1:{port}", child.id());
                return Ok(DriveBench {
                    child,
                    addr: SocketAddr::from(([127, 0, 0, 1], port)),
                    out_dir: dir,
                });
            }
            if let Some(status) = child.try_wait()? {
                anyhow::bail!("the drive simulator exited before its bus came up ({status}); see its log above");
            }
            if start.elapsed() > limit {
                let _ = child.kill();
                anyhow::bail!(
                    "the drive simulator's bus did not come up within {} s",
                    limit.as_secs_f64()
                );
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// The simulator's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGTERM, then its summary (`drive-sim.json`: the bus's load and faults); SIGKILL after
    /// 2 s.
    pub fn stop(mut self) -> Option<serde_json::Value> {
        let pid = nix::unistd::Pid::from_raw(self.child.id() as i32);
        let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(2) {
            if let Ok(Some(_)) = self.child.try_wait() {
                let text = std::fs::read_to_string(self.out_dir.join("drive-sim.json")).ok()?;
                return serde_json::from_str(&text).ok();
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        tracing::warn!("the drive simulator did not stop within 2 s: killed");
        let _ = self.child.kill();
        let _ = self.child.wait();
        None
    }
}
