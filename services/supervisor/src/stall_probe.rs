//! The machine's own stalls, measured while a session runs: one thread per CPU, pinned to it
//! at SCHED_FIFO 99, wakes every millisecond on absolute `CLOCK_MONOTONIC` deadlines. Nothing of
//! the product's runs above it, so a wake-up [`LATE_NS`] or more late is the machine's doing (the
//! hypervisor took the CPU, or the kernel did): each is kept with its time and CPU. This is the
//! evidence a test may cite to retry, for the window that failed and no other, in counts that
//! are not noise (the steal time of `/proc/stat` comes in 10 ms ticks over the whole session).
//! It costs each CPU about 1.5 % (some 15 µs a wake-up on a virtual machine; `cpu_s` in the
//! report is each probe's own account).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

use serde::Serialize;

/// How often each probe wakes.
pub const PROBE_PERIOD_NS: u64 = 1_000_000;
/// A wake-up this late is a stall of the machine.
pub const LATE_NS: u64 = 300_000;
/// At most this many stalls are kept per CPU (the first ones), so a long session on a busy
/// host stays in bounded memory; the count goes on.
const MAX_KEPT: usize = 5_000;
/// The probe's priority: above every stage and the drive simulator.
const PROBE_PRIORITY: u8 = 99;

/// One stall: when the probe should have woken (monotonic ns, the clock of every sample), on
/// which CPU, and how late it woke.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, schemars::JsonSchema)]
pub struct Stall {
    /// The CPU the probe ran on.
    pub cpu: usize,
    /// When it should have woken, CLOCK_MONOTONIC ns.
    pub at_ns: u64,
    /// How late it woke, µs.
    pub late_us: f64,
}

/// What the probes saw, for the report.
#[derive(Debug, Clone, Default, Serialize, schemars::JsonSchema)]
pub struct StallReport {
    /// The CPUs probed.
    pub cpus: Vec<usize>,
    /// Whether every probe got SCHED_FIFO 99 on its CPU; without it the figures are not
    /// evidence of anything.
    pub realtime: bool,
    /// The lateness from which a wake-up counts as a stall, µs.
    pub threshold_us: f64,
    /// Stalls in all, and the worst, per the order of `cpus`.
    pub count: Vec<u64>,
    /// The worst lateness per CPU, µs.
    pub worst_us: Vec<f64>,
    /// What each probe cost: its thread's CPU time over the session, s.
    pub cpu_s: Vec<f64>,
    /// Every stall, in time order.
    pub stalls: Vec<Stall>,
}

impl StallReport {
    /// The stalls that began within `[from_ns, to_ns]` or ran into it.
    pub fn within(&self, from_ns: u64, to_ns: u64) -> impl Iterator<Item = &Stall> {
        self.stalls.iter().filter(move |s| {
            let end = s.at_ns + (s.late_us * 1e3) as u64;
            s.at_ns <= to_ns && end >= from_ns
        })
    }
}

/// The probe's clock: absolute deadlines a period apart; after a stall of more than a period
/// it re-anchors (the missed wake-ups are one stall, not many).
#[derive(Debug, Clone, Copy)]
pub struct ProbeClock {
    /// The next deadline, CLOCK_MONOTONIC ns.
    pub next_ns: u64,
    /// The period, ns.
    pub period_ns: u64,
}

impl ProbeClock {
    /// Woken at `now_ns` for the deadline `next_ns`: how late, when at least [`LATE_NS`]; the
    /// next deadline is set.
    pub fn on_wake(&mut self, now_ns: u64) -> Option<(u64, u64)> {
        let due = self.next_ns;
        let late = now_ns.saturating_sub(due);
        self.next_ns = match late >= self.period_ns {
            true => now_ns + self.period_ns,
            false => due + self.period_ns,
        };
        (late >= LATE_NS).then_some((due, late))
    }
}

/// What one probe's thread hands back.
struct ProbeResult {
    realtime: bool,
    count: u64,
    worst_ns: u64,
    cpu_s: f64,
    kept: Vec<Stall>,
}

struct Probe {
    cpu: usize,
    handle: JoinHandle<ProbeResult>,
}

/// The running probes; [`StallProbes::stop`] ends them and gives the report.
pub struct StallProbes {
    stop: Arc<AtomicBool>,
    probes: Vec<Probe>,
}

impl StallProbes {
    /// One probe on each of `cpus`.
    pub fn start(cpus: &[usize]) -> StallProbes {
        let stop = Arc::new(AtomicBool::new(false));
        let probes = cpus
            .iter()
            .filter_map(|&cpu| {
                let stop = stop.clone();
                let handle = std::thread::Builder::new()
                    .name(format!("stall-probe-{cpu}"))
                    .spawn(move || probe(cpu, &stop))
                    .ok()?;
                Some(Probe { cpu, handle })
            })
            .collect();
        StallProbes { stop, probes }
    }

    /// Every online CPU (the probes must see the loop's CPU and the drive simulator's, and on
    /// a small robot PC that is all of them).
    pub fn start_on_every_cpu() -> StallProbes {
        // SAFETY: sysconf has no preconditions.
        let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) }.clamp(1, 64) as usize;
        StallProbes::start(&(0..n).collect::<Vec<_>>())
    }

    /// Stops the probes, joins their threads and reports what they saw.
    pub fn stop(mut self) -> StallReport {
        self.stop.store(true, Ordering::Relaxed);
        let probes = std::mem::take(&mut self.probes);
        let mut r = StallReport {
            realtime: true,
            threshold_us: LATE_NS as f64 / 1e3,
            ..StallReport::default()
        };
        for p in probes {
            let Ok(p_r) = p.handle.join() else {
                r.realtime = false;
                continue;
            };
            r.cpus.push(p.cpu);
            r.realtime &= p_r.realtime;
            r.count.push(p_r.count);
            r.worst_us.push(p_r.worst_ns as f64 / 1e3);
            r.cpu_s.push(p_r.cpu_s);
            r.stalls.extend(p_r.kept);
        }
        r.stalls.sort_by_key(|s| s.at_ns);
        r
    }
}

impl Drop for StallProbes {
    /// Probes never outlive their session, even one that failed to start (a daemon runs
    /// many): dropped, they stop within a millisecond.
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// One probe's thread: pinned to `cpu` at SCHED_FIFO 99 (or not: reported), until `stop`.
fn probe(cpu: usize, stop: &AtomicBool) -> ProbeResult {
    let placed = rehab_ipc::placement::apply_placement(Some(cpu), PROBE_PRIORITY, false);
    let realtime = placed.is_ok_and(|p| p.cpu == Some(cpu) && p.rt_priority == PROBE_PRIORITY);
    let mut clock = ProbeClock {
        next_ns: rehab_ipc::now_ns() + PROBE_PERIOD_NS,
        period_ns: PROBE_PERIOD_NS,
    };
    let (mut count, mut worst, mut kept) = (0u64, 0u64, Vec::new());
    while !stop.load(Ordering::Relaxed) {
        rehab_ipc::sleep_until(clock.next_ns);
        if let Some((at_ns, late)) = clock.on_wake(rehab_ipc::now_ns()) {
            count += 1;
            worst = worst.max(late);
            if kept.len() < MAX_KEPT {
                kept.push(Stall {
                    cpu,
                    at_ns,
                    late_us: late as f64 / 1e3,
                });
            }
        }
    }
    ProbeResult {
        realtime,
        count,
        worst_ns: worst,
        cpu_s: rehab_ipc::cpu_time_s(libc::RUSAGE_THREAD),
        kept,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wake_on_time_or_slightly_late_is_no_stall_and_keeps_the_grid() {
        let mut c = ProbeClock {
            next_ns: 1_000_000,
            period_ns: PROBE_PERIOD_NS,
        };
        assert_eq!(c.on_wake(1_000_000), None);
        assert_eq!(c.next_ns, 2_000_000);
        assert_eq!(c.on_wake(2_000_000 + LATE_NS - 1), None);
        assert_eq!(c.next_ns, 3_000_000);
    }

    #[test]
    fn a_late_wake_is_one_stall_with_its_due_time_and_a_long_one_re_anchors() {
        let mut c = ProbeClock {
            next_ns: 1_000_000,
            period_ns: PROBE_PERIOD_NS,
        };
        assert_eq!(c.on_wake(1_400_000), Some((1_000_000, 400_000)));
        assert_eq!(c.next_ns, 2_000_000);
        // 5 ms late: one stall, and the next deadline a period after the wake-up.
        assert_eq!(c.on_wake(7_000_000), Some((2_000_000, 5_000_000)));
        assert_eq!(c.next_ns, 8_000_000);
    }

    #[test]
    fn within_takes_stalls_that_overlap_the_window() {
        let s = |at_ns, late_us| Stall {
            cpu: 1,
            at_ns,
            late_us,
        };
        let r = StallReport {
            stalls: vec![
                s(1_000_000, 500.0),
                s(10_000_000, 4000.0),
                s(30_000_000, 300.0),
            ],
            ..StallReport::default()
        };
        let got = |a, b| r.within(a, b).map(|s| s.at_ns).collect::<Vec<_>>();
        assert_eq!(got(12_000_000, 20_000_000), vec![10_000_000]);
        assert_eq!(got(2_000_000, 9_000_000), Vec::<u64>::new());
        assert_eq!(got(0, 40_000_000), vec![1_000_000, 10_000_000, 30_000_000]);
    }

    #[test]
    fn dropped_probes_stop() {
        let p = StallProbes::start(&[0]);
        let stop = p.stop.clone();
        drop(p);
        assert!(stop.load(Ordering::Relaxed));
    }

    #[test]
    fn probes_run_and_stop_and_report_their_cpus() {
        let p = StallProbes::start(&[0]);
        std::thread::sleep(std::time::Duration::from_millis(20));
        let r = p.stop();
        assert_eq!(r.cpus, vec![0]);
        assert_eq!(r.count.len(), 1);
        assert!(r.stalls.iter().all(|s| s.cpu == 0 && s.late_us >= 300.0));
    }
}
