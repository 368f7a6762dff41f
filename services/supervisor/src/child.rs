//! The stage processes as the supervisor sees them: where their binaries are, how they are
//! started (one argument list for every stage), reaped with their CPU time (wait4), and how
//! they ended in words.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{anyhow, Context};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use rehab_common::config::{ControllerKind, LoopMode, PlacementConfig};
use rehab_common::samples::Stage;
use rehab_ipc::stage::mode_arg;

/// A stage process of the group, as the supervisor tracks it.
pub struct Child {
    /// Which stage.
    pub stage: Stage,
    /// Its process id.
    pub pid: libc::pid_t,
    /// How it ended (in words) and its CPU seconds, once reaped.
    pub exited: Option<(String, f64)>,
    /// Its main thread's run-queue wait (ns) at recent watch passes, oldest first: (wall,
    /// waited).
    wait_samples: [(u64, u64); CPU_SAMPLES],
    /// What the kernel ran it at once every stage was ready (`/proc`), for the report.
    pub scheduling: Option<Scheduling>,
}

/// A process's scheduling as the kernel has it, not as the config asked: its main thread's
/// policy and real-time priority (`/proc/PID/stat` fields 41 and 40) and the CPUs it may run
/// on (`Cpus_allowed_list` of `/proc/PID/status`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, schemars::JsonSchema)]
pub struct Scheduling {
    /// The scheduling policy: `other`, `fifo`, `rr`, `batch`, `idle` (or `unknown`).
    pub policy: String,
    /// The real-time priority (0 under the default scheduler).
    pub rt_priority: u32,
    /// The CPUs it may run on, as the kernel lists them (`1`, `0-1`).
    pub cpus_allowed: String,
}

impl Scheduling {
    /// Reads it from `/proc`; `None` when the process is gone.
    pub fn of(pid: libc::pid_t) -> Option<Scheduling> {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        Scheduling::parse(&stat, &status)
    }

    /// From the texts of `/proc/PID/stat` and `/proc/PID/status`.
    pub fn parse(stat: &str, status: &str) -> Option<Scheduling> {
        // The fields after the command's closing parenthesis (the name may hold anything),
        // the first of which is field 3.
        let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
        let rt_priority = fields.get(37)?.parse().ok()?;
        let policy = match fields.get(38)?.parse::<i32>().ok()? {
            libc::SCHED_OTHER => "other",
            libc::SCHED_FIFO => "fifo",
            libc::SCHED_RR => "rr",
            libc::SCHED_BATCH => "batch",
            libc::SCHED_IDLE => "idle",
            _ => "unknown",
        };
        let cpus_allowed = status
            .lines()
            .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))?
            .trim()
            .to_string();
        Some(Scheduling {
            policy: policy.into(),
            rt_priority,
            cpus_allowed,
        })
    }
}

const CPU_SAMPLES: usize = 4;

/// A process's main thread's scheduler statistics (`/proc/PID/schedstat`): its CPU time and
/// its time runnable but waiting for a CPU, ns.
fn main_thread_schedstat(pid: libc::pid_t) -> Option<(u64, u64)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/schedstat")).ok()?;
    let mut fields = text.split_whitespace().map(|f| f.parse::<u64>().ok());
    Some((fields.next()??, fields.next()??))
}

/// The calling thread's time runnable but waiting for a CPU, ns (`/proc/thread-self/schedstat`).
pub fn own_run_wait_ns() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    text.split_whitespace().nth(1)?.parse().ok()
}

fn main_thread_cpu_ns(pid: libc::pid_t) -> Option<u64> {
    main_thread_schedstat(pid).map(|s| s.0)
}

/// The share of one core used between two (wall, cpu) samples, if they span `min_ns`.
pub fn cpu_share(old: (u64, u64), new: (u64, u64), min_ns: u64) -> Option<f64> {
    let wall = new.0.checked_sub(old.0)?;
    (wall >= min_ns && old.0 > 0).then(|| new.1.saturating_sub(old.1) as f64 / wall as f64)
}

fn describe_status(status: libc::c_int) -> String {
    if libc::WIFEXITED(status) {
        format!("exit code {}", libc::WEXITSTATUS(status))
    } else if libc::WIFSIGNALED(status) {
        let sig = libc::WTERMSIG(status);
        let name = match sig {
            libc::SIGKILL => " (SIGKILL)",
            libc::SIGTERM => " (SIGTERM)",
            libc::SIGSEGV => " (SIGSEGV)",
            libc::SIGABRT => " (SIGABRT)",
            libc::SIGINT => " (SIGINT)",
            _ => "",
        };
        format!("killed by signal {sig}{name}")
    } else {
        format!("status {status}")
    }
}

impl Child {
    /// A stage just spawned.
    pub fn new(stage: Stage, pid: libc::pid_t) -> Child {
        Child {
            stage,
            pid,
            exited: None,
            wait_samples: [(0, 0); CPU_SAMPLES],
            scheduling: None,
        }
    }

    /// Takes a scheduler sample (the watch does, every node check).
    pub fn sample_cpu(&mut self, now: u64) {
        if let Some((_, waited)) = main_thread_schedstat(self.pid) {
            self.wait_samples.rotate_left(1);
            self.wait_samples[CPU_SAMPLES - 1] = (now, waited);
        }
    }

    /// How long its main thread was runnable but not running over the oldest sampled window
    /// (up to ~80 ms) ending now, ns: the platform starving it.
    pub fn recent_run_wait_ns(&self, now: u64) -> Option<u64> {
        let (_, waited) = main_thread_schedstat(self.pid)?;
        let &(_, old) = self.wait_samples.iter().find(|s| s.0 > 0 && s.0 < now)?;
        Some(waited.saturating_sub(old))
    }

    /// Its main thread's CPU time now, ns.
    pub fn cpu_ns(&self) -> Option<u64> {
        main_thread_cpu_ns(self.pid)
    }

    /// Reaps the child if it has exited; returns its status in words and CPU seconds. Never
    /// blocks: teardown bounds every wait ([`Child::reap_within`]).
    pub fn poll(&mut self) -> Option<(String, f64)> {
        if self.exited.is_none() {
            let mut status: libc::c_int = 0;
            // SAFETY: rusage is a plain out-struct.
            let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
            // SAFETY: waits on our own child; pointers are valid.
            let r = unsafe { libc::wait4(self.pid, &mut status, libc::WNOHANG, &mut usage) };
            if r == self.pid {
                let cpu = usage.ru_utime.tv_sec as f64
                    + usage.ru_utime.tv_usec as f64 * 1e-6
                    + usage.ru_stime.tv_sec as f64
                    + usage.ru_stime.tv_usec as f64 * 1e-6;
                self.exited = Some((describe_status(status), cpu));
            }
        }
        self.exited.clone()
    }

    /// Sends the signal, unless the process has been reaped (its pid may be another's then).
    pub fn signal(&self, sig: Signal) {
        if self.exited.is_none() {
            let _ = kill(Pid::from_raw(self.pid), sig);
        }
    }

    /// Reaps the child if it is gone within `within` (it may take a moment after iceoryx2
    /// sees its node dead).
    pub fn reap_within(&mut self, within: Duration) -> Option<(String, f64)> {
        let until = std::time::Instant::now() + within;
        loop {
            if let Some(e) = self.poll() {
                return Some(e);
            }
            if std::time::Instant::now() >= until {
                return None;
            }
            std::thread::sleep(Duration::from_micros(100));
        }
    }
}

/// The three stage binaries, checked before anything starts: beside this executable, named
/// after it (`rehab` starts `rehab-plant`, `rehab-estimator`, `rehab-controller`; a build with
/// controllers of its own, such as the test build `rehab-plugged`, starts its own stages, which
/// know them).
pub fn stage_binaries() -> anyhow::Result<Vec<(Stage, PathBuf)>> {
    Stage::ALL
        .iter()
        .map(|&s| stage_binary(s).map(|p| (s, p)))
        .collect()
}

/// A process this executable starts, beside it and named after it: `rehab` + `plant` is
/// `rehab-plant`, `rehab-plugged` + `drive-sim` is `rehab-plugged-drive-sim`.
pub fn companion_binary(role: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot find the running executable")?;
    let name = exe
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| anyhow!("{}: not a name to start processes by", exe.display()))?;
    Ok(exe.with_file_name(format!("{name}-{role}")))
}

fn stage_binary(stage: Stage) -> anyhow::Result<PathBuf> {
    let path = companion_binary(stage.name())?;
    if !path.exists() {
        anyhow::bail!(
            "stage binary {} not found (build the workspace: cargo build --release)",
            path.display()
        );
    }
    Ok(path)
}

/// What every stage of one launch is started with: the same session file and overrides, the
/// group's prefix and mode, and each stage's placement.
pub struct StageLaunch<'a> {
    /// The session file.
    pub session: &'a Path,
    /// The group's iceoryx2 prefix.
    pub prefix: &'a str,
    /// Real time or lockstep.
    pub mode: LoopMode,
    /// Each stage's CPU and priority.
    pub placement: &'a PlacementConfig,
    /// Stages that do no work (the transport's floor).
    pub null: bool,
    /// Replaces the session's length, s.
    pub duration_s: Option<f64>,
    /// Replaces the control period, s.
    pub period_s: Option<f64>,
    /// Replaces robot_pc's deadline spin, s.
    pub deadline_spin_s: Option<f64>,
    /// The controller.
    pub controller: ControllerKind,
    /// A fault test's plan for one stage.
    pub inject_fault: Option<(Stage, &'a str)>,
    /// Replaces the session's robot_pc file.
    pub robot_pc: Option<&'a Path>,
    /// The drive simulator's bus, for the plant.
    pub can_bus: Option<std::net::SocketAddr>,
}

impl StageLaunch<'_> {
    /// The command line of one stage.
    pub fn command(&self, stage: Stage, binary: &Path) -> Command {
        let mut cmd = Command::new(binary);
        cmd.arg("--session")
            .arg(self.session)
            .arg("--prefix")
            .arg(self.prefix)
            .arg("--mode")
            .arg(mode_arg(self.mode));
        let p = self.placement;
        let cpu = match stage {
            Stage::Plant => p.plant_cpu,
            Stage::Estimator => p.estimator_cpu,
            Stage::Controller => p.controller_cpu,
        };
        if let Some(cpu) = cpu {
            cmd.arg("--cpu").arg(cpu.to_string());
        }
        let priority = match stage {
            Stage::Plant => p.plant_rt_priority,
            Stage::Estimator | Stage::Controller => p.rt_priority,
        };
        cmd.arg("--rt-priority").arg(priority.to_string());
        if p.require_rt {
            cmd.arg("--require-rt");
        }
        if self.null {
            cmd.arg("--null");
        }
        for (flag, value) in [
            ("--duration-s", self.duration_s),
            ("--period-s", self.period_s),
            ("--deadline-spin-s", self.deadline_spin_s),
        ] {
            if let Some(v) = value {
                cmd.arg(flag).arg(v.to_string());
            }
        }
        cmd.arg("--controller").arg(self.controller.id());
        if let Some((_, plan)) = self.inject_fault.filter(|(s, _)| *s == stage) {
            cmd.arg("--inject-fault").arg(plan);
        }
        if let Some(p) = self.robot_pc {
            cmd.arg("--robot-pc").arg(p);
        }
        if let (Stage::Plant, Some(addr)) = (stage, self.can_bus) {
            cmd.arg("--can-bus").arg(addr.to_string());
        }
        cmd.stdin(Stdio::null());
        // A file-size limit set on the supervisor (RLIMIT_FSIZE: a cap on the session's
        // recording) is not the stages': their shared-memory segments are files under
        // /dev/shm, and a stage that cannot create one cannot run. Each stage lifts its soft
        // limit to the hard one; the supervisor's own writes keep the cap.
        // SAFETY: getrlimit/setrlimit are async-signal-safe; nothing else runs in the hook.
        unsafe {
            use std::os::unix::process::CommandExt;
            cmd.pre_exec(|| {
                let mut lim = libc::rlimit {
                    rlim_cur: 0,
                    rlim_max: 0,
                };
                if libc::getrlimit(libc::RLIMIT_FSIZE, &mut lim) == 0 && lim.rlim_cur < lim.rlim_max
                {
                    lim.rlim_cur = lim.rlim_max;
                    libc::setrlimit(libc::RLIMIT_FSIZE, &lim);
                }
                Ok(())
            });
        }
        cmd
    }

    /// Starts plant, estimator and controller from their binaries ([`stage_binaries`]).
    pub fn spawn_all(&self, binaries: &[(Stage, PathBuf)]) -> anyhow::Result<Vec<Child>> {
        let mut children = Vec::new();
        for (stage, path) in binaries {
            let stage = *stage;
            let child = self
                .command(stage, path)
                .spawn()
                .with_context(|| format!("cannot start {}", path.display()))?;
            children.push(Child::new(stage, child.id() as libc::pid_t));
            // The std handle is dropped: we reap with wait4 to read each child's CPU time.
            drop(child);
        }
        Ok(children)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scheduling_is_read_from_proc_past_a_name_with_spaces_and_parentheses() {
        // A real /proc/PID/stat of a SCHED_FIFO 90 process, its name made awkward.
        let stat = "4242 (rehab (pl) ant) S 1 4242 4242 0 -1 4194560 200 0 0 0 5 3 0 0 -91 0 3 0 \
                    1000 100000000 500 18446744073709551615 1 1 0 0 0 0 0 4096 0 0 0 0 17 1 90 1 0 0 0";
        let status = "Name:\tplant\nCpus_allowed:\t2\nCpus_allowed_list:\t1\n";
        assert_eq!(
            Scheduling::parse(stat, status),
            Some(Scheduling {
                policy: "fifo".into(),
                rt_priority: 90,
                cpus_allowed: "1".into()
            })
        );
        let other = stat.replace(" 90 1 0 0 0", " 0 0 0 0 0");
        assert_eq!(Scheduling::parse(&other, status).unwrap().policy, "other");
        assert_eq!(Scheduling::parse("4242 (x) S 1", status), None);
    }

    #[test]
    fn this_process_scheduling_is_what_the_kernel_says() {
        let me = Scheduling::of(std::process::id() as libc::pid_t).unwrap();
        assert_eq!((me.policy.as_str(), me.rt_priority), ("other", 0));
        assert!(!me.cpus_allowed.is_empty());
    }

    #[test]
    fn exit_statuses_are_named_in_words() {
        assert_eq!(describe_status(0), "exit code 0");
        assert_eq!(describe_status(3 << 8), "exit code 3");
        assert_eq!(
            describe_status(libc::SIGKILL),
            "killed by signal 9 (SIGKILL)"
        );
    }

    #[test]
    fn every_stage_gets_the_same_session_and_its_own_placement() {
        let placement = PlacementConfig {
            plant_cpu: Some(1),
            estimator_cpu: None,
            controller_cpu: Some(1),
            supervisor_cpu: Some(0),
            rt_priority: 80,
            plant_rt_priority: 90,
            require_rt: false,
        };
        let launch = StageLaunch {
            session: Path::new("s.toml"),
            prefix: "p_",
            mode: LoopMode::Lockstep,
            placement: &placement,
            null: false,
            duration_s: Some(5.0),
            period_s: None,
            deadline_spin_s: None,
            controller: ControllerKind::HIPC,
            inject_fault: Some((Stage::Controller, "spin@5")),
            robot_pc: None,
            can_bus: None,
        };
        let args = |stage| {
            launch
                .command(stage, Path::new("x"))
                .get_args()
                .map(|a| a.to_string_lossy().into_owned())
                .collect::<Vec<_>>()
                .join(" ")
        };
        assert_eq!(
            args(Stage::Plant),
            "--session s.toml --prefix p_ --mode lockstep --cpu 1 --rt-priority 90 --duration-s 5 --controller hipc"
        );
        assert!(!args(Stage::Estimator).contains("--cpu"));
        assert!(args(Stage::Controller).contains("--rt-priority 80"));
    }
}
