//! Where the loop's processes run (ARCHITECTURE.md: co-locating the loop on one core at
//! SCHED_FIFO is the cheap path on a 2-vCPU machine): CPU affinity, the real-time priority,
//! timer slack. Not permitted → a warning, or an error when the config requires it.
//!
//! nix covers affinity and the prctl calls; `sched_setscheduler` has no nix or rustix wrapper,
//! so it is the one libc call here.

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
    pub cpu: Option<usize>,
    pub rt_priority: u8,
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
