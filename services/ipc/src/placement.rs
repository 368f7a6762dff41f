//! Where the loop's processes run (ARCHITECTURE.md: co-locating the loop on one core at
//! SCHED_FIFO is the cheap path on a 2-vCPU machine): CPU affinity, the real-time priority,
//! timer slack. Not permitted → a warning, or an error when the config requires it.
//!
//! nix covers affinity and the prctl calls; `sched_setscheduler` and `sysconf(_SC_CLK_TCK)`
//! (for the steal time of `/proc/stat`) are the libc calls here.

use anyhow::anyhow;
use nix::sched::{sched_setaffinity, CpuSet};
use nix::unistd::Pid;

/// Asks for timers without slack: a default (non-real-time) process may be woken up to 50 µs
/// late, which would eat into every tick's command window.
pub fn precise_timers() {
    let _ = nix::sys::prctl::set_timerslack(1);
}

fn set_scheduler(policy: libc::c_int, priority: i32) -> std::io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: param is a valid sched_param; failure leaves the policy as it was.
    match unsafe { libc::sched_setscheduler(0, policy, &param) } {
        0 => Ok(()),
        _ => Err(std::io::Error::last_os_error()),
    }
}

/// Back to the default scheduler: tearing down (unmapping shared memory, removing files) must
/// not run at real-time priority on the loop's core, where it would starve another loop.
pub fn leave_realtime() {
    let _ = set_scheduler(libc::SCHED_OTHER, 0);
}

/// What placement was achieved, for the record.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct PlacementReport {
    /// The CPU the process is pinned to, if any.
    pub cpu: Option<usize>,
    /// Its SCHED_FIFO priority (0: the default scheduler).
    pub rt_priority: u8,
    /// What could not be set, in words.
    pub warnings: Vec<String>,
}

fn pin(cpu: usize) -> Result<(), String> {
    let mut set = CpuSet::new();
    set.set(cpu)
        .map_err(|_| format!("CPU {cpu} is beyond what this system can address"))?;
    sched_setaffinity(Pid::from_raw(0), &set).map_err(|e| format!("cannot pin to CPU {cpu}: {e}"))
}

/// Pins this process to `cpu` and asks for SCHED_FIFO at `rt_priority` (0: leave the
/// scheduler alone). Not permitted → a warning, or an error when `require`.
pub fn apply_placement(
    cpu: Option<usize>,
    rt_priority: u8,
    require: bool,
) -> anyhow::Result<PlacementReport> {
    let mut report = PlacementReport {
        cpu,
        rt_priority,
        warnings: Vec::new(),
    };
    if let Some(cpu) = cpu {
        if let Err(msg) = pin(cpu) {
            if require {
                return Err(anyhow!(msg));
            }
            report.warnings.push(msg);
            report.cpu = None;
        }
    }
    if rt_priority > 0 {
        if let Err(e) = set_scheduler(libc::SCHED_FIFO, rt_priority as i32) {
            let msg = format!("SCHED_FIFO priority {rt_priority} not permitted: {e}");
            if require {
                return Err(anyhow!(msg));
            }
            report.warnings.push(msg);
            report.rt_priority = 0;
        }
    }
    for w in &report.warnings {
        tracing::warn!("{w}; running with the default placement");
    }
    Ok(report)
}

/// Time the hypervisor took from `cpu` so far (the `steal` column of `/proc/stat`), in ns;
/// `None` where the kernel does not report it. On a virtual machine this is the loop's CPU
/// running someone else: no process of ours, at any priority, gets it back.
pub fn cpu_steal_ns(cpu: usize) -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    steal_from_proc_stat(&stat, cpu, clock_ticks_per_second()?)
}

fn clock_ticks_per_second() -> Option<u64> {
    // SAFETY: sysconf reads a constant of the system; no memory is passed.
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    u64::try_from(ticks).ok().filter(|&t| t > 0)
}

/// The steal column (the 8th value) of the `cpu<N>` line, converted from clock ticks to ns.
fn steal_from_proc_stat(stat: &str, cpu: usize, ticks_per_s: u64) -> Option<u64> {
    let name = format!("cpu{cpu}");
    let line = stat
        .lines()
        .find(|l| l.split_whitespace().next() == Some(name.as_str()))?;
    let steal: u64 = line.split_whitespace().nth(8)?.parse().ok()?;
    steal.checked_mul(1_000_000_000 / ticks_per_s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_steal_column_of_the_named_cpu_is_read_in_ns() {
        let stat = "cpu  5747082 3389 367443 2403740 31955 0 25611 140421 0 0\n\
                    cpu0 2855168 1765 179459 1232690 13699 0 10862 64938 0 0\n\
                    cpu1 2891913 1624 187983 1171049 18256 0 14749 75482 0 0\n";
        assert_eq!(steal_from_proc_stat(stat, 1, 100), Some(754_820_000_000));
        assert_eq!(steal_from_proc_stat(stat, 0, 100), Some(649_380_000_000));
        assert_eq!(steal_from_proc_stat(stat, 2, 100), None);
        assert_eq!(steal_from_proc_stat("cpu1 1 2 3", 1, 100), None);
    }

    #[test]
    fn this_machine_reports_steal_for_its_first_cpu() {
        assert!(cpu_steal_ns(0).is_some());
    }
}
