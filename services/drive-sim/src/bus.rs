//! The bench: the emulated wire, the two drives on it, the arm behind them, and the master's
//! UDP link. One thread: receive the master's frames, run the drives' watchdogs, put every
//! queued frame through the wire (the drives answer at the moment a frame leaves it), hand
//! the master its frames once the wire has carried them, log, sleep to the next deadline.

use std::collections::VecDeque;
use std::io::Write;
use std::net::{SocketAddr, UdpSocket};
use std::os::fd::AsRawFd;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use rehab_canopen::candump::CandumpWriter;
use rehab_canopen::medium::{Delivery, FaultRule, Medium};
use rehab_canopen::{cob, CanFrame};
use rehab_cia402::units::JointScaling;
use rehab_common::config::{Cia402Config, DriveSimulatorConfig, SessionConfig};
use rehab_common::plant::SimulatedArm;
use rehab_common::robot::Vec2;
use rehab_ipc::now_ns;

use crate::node::{DriveNode, NodeEvent, NodeFaults};
use crate::Args;

/// The wire's station of the master (the UDP peer); drive `i` is station `i + 1`.
const MASTER: usize = 0;

/// A wake-up this late is the machine stalling the bench (its drives' timing is then not a
/// drive's).
const STALL_NS: u64 = 2_000_000;

/// The bench never sleeps longer than this, so that a stall of the machine longer than it plus
/// [`LATE_NS`] shows as a late wake-up wherever it falls (a datagram that waited in the socket
/// while the bench was not running included).
const PROBE_NS: u64 = 500_000;

/// A wake-up this late is logged with its time: the window a test may blame the machine for.
/// The bench runs at SCHED_FIFO above every stage on a CPU of its own, so nothing of ours
/// delays it this much.
const LATE_NS: u64 = 300_000;

/// At most this many late wake-ups are kept (the first ones).
const MAX_LATE_WAKES: usize = 10_000;

/// How late the bench itself woke, since the start.
#[derive(Debug, Default)]
struct Stalls {
    worst_late_ns: u64,
    count: u64,
    /// Each wake-up at least [`LATE_NS`] late: (when it should have woken, how late), ns.
    late: Vec<(u64, u64)>,
    /// The steal time of the bench's CPU at the start.
    steal_at_start_ns: Option<u64>,
    cpu: Option<usize>,
}

impl Stalls {
    fn note_wake(&mut self, until: u64, now: u64) {
        let late = now.saturating_sub(until);
        self.worst_late_ns = self.worst_late_ns.max(late);
        if late >= STALL_NS {
            self.count += 1;
        }
        if late >= LATE_NS && self.late.len() < MAX_LATE_WAKES {
            self.late.push((until, late));
        }
    }
}

pub struct Bench {
    socket: UdpSocket,
    master: Option<SocketAddr>,
    medium: Medium,
    nodes: Vec<DriveNode>,
    scalings: Vec<JointScaling>,
    arm: SimulatedArm,
    outbox: VecDeque<Delivery>,
    log: CandumpWriter,
    events: std::io::BufWriter<std::fs::File>,
    summary_path: std::path::PathBuf,
    bitrate_bps: u32,
    wall_minus_mono_ns: i128,
    stop: Arc<AtomicBool>,
    malformed: u64,
    first_frame_ns: Option<u64>,
    last_frame_ns: u64,
    /// A foreign station's frames, each at a SYNC count (fault tests).
    injections: Vec<(u64, CanFrame)>,
    syncs: u64,
    stalls: Stalls,
    started_ns: u64,
}

fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

impl Bench {
    pub fn open(
        cfg: &SessionConfig,
        driver: &Cia402Config,
        sim: &DriveSimulatorConfig,
        faults: Vec<(u8, NodeFaults)>,
        rules: Vec<FaultRule>,
        args: &Args,
    ) -> anyhow::Result<Bench> {
        let socket =
            UdpSocket::bind(("127.0.0.1", args.port)).context("cannot bind the emulated bus")?;
        socket.set_nonblocking(true)?;
        let port = socket.local_addr()?.port();
        let arm = rehab_common::assembly::simulated_arm(cfg)?;
        let stop = Arc::new(AtomicBool::new(false));
        for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
            signal_hook::flag::register(sig, stop.clone())?;
        }
        // A drive bench outlives no supervisor: it ends with its parent.
        let _ = nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM);
        let nodes = faults
            .into_iter()
            .map(|(n, f)| DriveNode::new(n, f, sim.sync_timeout_periods))
            .collect();
        let mut bench = Bench {
            socket,
            master: None,
            // The master, the drives, and a foreign station (injected frames).
            medium: Medium::new(driver.bitrate_bps, 2 + driver.joints.len(), rules),
            nodes,
            scalings: driver
                .joints
                .iter()
                .map(rehab_drivers::cia402::scaling)
                .collect(),
            arm,
            outbox: VecDeque::new(),
            log: CandumpWriter::create(&args.out.join("can0.log"), &driver.interface)?,
            events: std::io::BufWriter::new(std::fs::File::create(
                args.out.join("drive-events.jsonl"),
            )?),
            summary_path: args.out.join("drive-sim.json"),
            bitrate_bps: driver.bitrate_bps,
            wall_minus_mono_ns: wall_ns() as i128 - now_ns() as i128,
            stop,
            malformed: 0,
            first_frame_ns: None,
            last_frame_ns: 0,
            injections: Vec::new(),
            syncs: 0,
            stalls: Stalls {
                cpu: sim.cpu,
                steal_at_start_ns: sim.cpu.and_then(rehab_ipc::placement::cpu_steal_ns),
                ..Stalls::default()
            },
            started_ns: now_ns(),
        };
        bench.update_feedback();
        // The port last: whoever waits for it finds the bench ready.
        let port_file = args.out.join("can-bus.port");
        std::fs::write(port_file.with_extension("tmp"), port.to_string())?;
        std::fs::rename(port_file.with_extension("tmp"), &port_file)?;
        tracing::info!(
            "drive simulator: bus on 127.0.0.1:{port} at {} bit/s, nodes {:?}",
            driver.bitrate_bps,
            driver.joints.iter().map(|j| j.node_id).collect::<Vec<_>>()
        );
        Ok(bench)
    }

    pub fn inject(mut self, injections: Vec<(u64, CanFrame)>) -> Bench {
        self.injections = injections;
        self
    }

    pub fn run(mut self) -> anyhow::Result<()> {
        let now = now_ns();
        for i in 0..self.nodes.len() {
            let mut out = Vec::new();
            self.nodes[i].boot(now, &mut out);
            self.enqueue(i + 1, out, now);
        }
        while !self.stop.load(Ordering::Relaxed) {
            let now = now_ns();
            self.receive(now);
            for i in 0..self.nodes.len() {
                let mut out = Vec::new();
                self.nodes[i].check(now, &mut out);
                self.enqueue(i + 1, out, now);
            }
            self.transmit()?;
            self.flush_outbox(now_ns());
            self.write_events()?;
            self.sleep();
        }
        self.finish()
    }

    fn enqueue(&mut self, station: usize, frames: Vec<CanFrame>, at_ns: u64) {
        for f in frames {
            self.medium.enqueue(station, f, at_ns);
        }
    }

    fn receive(&mut self, now: u64) {
        let mut buf = [0u8; 64];
        while let Ok((n, from)) = self.socket.recv_from(&mut buf) {
            // The first peer is the master; frames from others go on the wire all the same.
            if self.master.is_none() {
                tracing::info!("drive simulator: master at {from}");
                self.master = Some(from);
            }
            if n == 0 {
                continue;
            }
            match CanFrame::from_datagram(&buf[..n]) {
                Ok(f) => self.medium.enqueue(MASTER, f, now),
                Err(e) => {
                    self.malformed += 1;
                    tracing::warn!("drive simulator: datagram dropped: {e}");
                }
            }
        }
    }

    /// Every queued frame through the wire; the drives answer as each leaves it.
    fn transmit(&mut self) -> anyhow::Result<()> {
        while let Some(d) = self.medium.transmit_next() {
            self.first_frame_ns.get_or_insert(d.started_ns);
            self.last_frame_ns = d.at_ns;
            // A dropped frame went over the wire (the analyzer saw it); a corrupted one failed
            // every receiver's CRC (the drives discard it; the master gets the bad bytes).
            if !d.corrupted {
                let wall = (d.at_ns as i128 + self.wall_minus_mono_ns).max(0) as u64;
                self.log.write(wall, &d.frame)?;
            }
            if !d.delivered {
                continue;
            }
            if d.from != MASTER {
                self.outbox.push_back(d);
            }
            if d.corrupted {
                continue;
            }
            for i in 0..self.nodes.len() {
                if d.from == i + 1 {
                    continue;
                }
                let mut out = Vec::new();
                self.nodes[i].on_frame(&d.frame, d.at_ns, &mut out);
                self.enqueue(i + 1, out, d.at_ns);
            }
            if d.frame.id() == cob::SYNC {
                self.step_arm(d.at_ns);
                self.syncs += 1;
                let foreign = self.nodes.len() + 1;
                for (_, f) in self.injections.iter().filter(|(n, _)| *n == self.syncs) {
                    self.medium.enqueue(foreign, *f, d.at_ns);
                }
            }
        }
        Ok(())
    }

    /// After SYNC: the arm one period under the latched torques (unless every drive halts:
    /// the bench's time stands still), then every drive's TPDO1.
    fn step_arm(&mut self, at_ns: u64) {
        let all_halted = self.nodes.iter().all(|n| n.halt);
        if !all_halted {
            let mut tau = Vec2::zeros();
            for (j, n) in self.nodes.iter().enumerate().take(2) {
                tau[j] = self.scalings[j].joint_nm(n.latched_torque);
            }
            self.arm.step(&tau);
        }
        self.update_feedback();
        for i in 0..self.nodes.len() {
            if let Some(f) = self.nodes[i].feedback() {
                self.medium.enqueue(i + 1, f, at_ns);
            }
        }
    }

    fn update_feedback(&mut self) {
        let s = self.arm.state();
        for (j, n) in self.nodes.iter_mut().enumerate().take(2) {
            let sc = &self.scalings[j];
            n.position_counts = sc.counts_saturating(s.theta[j]);
            n.velocity_counts_per_s = sc.counts_per_s(s.theta_dot[j]);
        }
    }

    fn flush_outbox(&mut self, now: u64) {
        while self.outbox.front().is_some_and(|d| d.at_ns <= now) {
            let Some(d) = self.outbox.pop_front() else {
                break;
            };
            if let Some(master) = self.master {
                // A master that went away: its frames are lost, as on a real bus.
                let _ = self.socket.send_to(&d.datagram(), master);
            }
        }
    }

    fn write_events(&mut self) -> anyhow::Result<()> {
        let now = now_ns();
        let mut wrote = false;
        for n in &mut self.nodes {
            for e in n.events.drain(..) {
                let line = match e {
                    NodeEvent::Boot => {
                        serde_json::json!({"t_ns": now, "node": n.node, "event": "boot"})
                    }
                    NodeEvent::State { from, to } => {
                        serde_json::json!({"t_ns": now, "node": n.node, "event": "state", "from": from.to_string(), "to": to.to_string()})
                    }
                    NodeEvent::Fault { code } => {
                        serde_json::json!({"t_ns": now, "node": n.node, "event": "fault", "code": code})
                    }
                    NodeEvent::TorqueOff {
                        cause,
                        code,
                        deadline_ns,
                    } => {
                        let late = deadline_ns.map_or(String::new(), |d| {
                            format!(
                                ", {:.2} ms after the watchdog's deadline",
                                now.saturating_sub(d) as f64 / 1e6
                            )
                        });
                        tracing::warn!(
                            "node {}: torque off on its own: {cause} (EMCY 0x{code:04X}){late}",
                            n.node
                        );
                        serde_json::json!({"t_ns": now, "node": n.node, "event": "torque_off", "cause": cause, "code": code, "deadline_ns": deadline_ns})
                    }
                };
                writeln!(self.events, "{line}")?;
                wrote = true;
            }
        }
        if wrote {
            self.events.flush()?;
            self.log.flush()?;
        }
        Ok(())
    }

    /// Sleeps to the next thing to do: a frame due to the master, a drive's timer, or a
    /// datagram (at most [`PROBE_NS`]).
    fn sleep(&mut self) {
        let now = now_ns();
        let mut until = now + PROBE_NS;
        if let Some(d) = self.outbox.front() {
            until = until.min(d.at_ns);
        }
        for n in &self.nodes {
            if let Some(t) = n.next_deadline() {
                until = until.min(t);
            }
        }
        let wait = until.saturating_sub(now);
        if wait == 0 {
            return;
        }
        let fd = self.socket.as_raw_fd();
        let _ = rehab_ipc::wait_readable(&[fd], Some(Duration::from_nanos(wait)));
        // Past the time the timer was set for, whether or not a datagram came too: how late,
        // the bench's own account of the machine (a real drive has a processor of its own;
        // this one shares the machine).
        self.stalls.note_wake(until, now_ns());
    }

    fn finish(mut self) -> anyhow::Result<()> {
        self.write_events()?;
        self.log.flush()?;
        let s = self.medium.stats();
        let span_ns = self
            .last_frame_ns
            .saturating_sub(self.first_frame_ns.unwrap_or(0))
            .max(1);
        let load = s.bits as f64 * 1e9 / (self.bitrate_bps as f64 * span_ns as f64);
        let cpu_s = rehab_ipc::cpu_time_s(libc::RUSAGE_SELF);
        let wall_ns = now_ns().saturating_sub(self.started_ns).max(1);
        let steal = self.stalls.cpu.and_then(rehab_ipc::placement::cpu_steal_ns);
        let steal_fraction = steal
            .zip(self.stalls.steal_at_start_ns)
            .map(|(b, a)| b.saturating_sub(a) as f64 / wall_ns as f64);
        let summary = serde_json::json!({
            "cpu_s": cpu_s,
            "worst_wake_late_us": self.stalls.worst_late_ns as f64 / 1e3,
            "stalls_over_2ms": self.stalls.count,
            "late_wake_threshold_us": LATE_NS as f64 / 1e3,
            // [due monotonic ns, late µs] of each wake-up at least the threshold late.
            "late_wakes": self.stalls.late.iter().map(|(t, l)| serde_json::json!([t, *l as f64 / 1e3])).collect::<Vec<_>>(),
            "cpu_steal_fraction": steal_fraction,
            "bitrate_bps": self.bitrate_bps,
            "frames": s.frames,
            "bits": s.bits,
            "span_s": span_ns as f64 / 1e9,
            "bus_load": load,
            "dropped": s.dropped,
            "corrupted": s.corrupted,
            "delayed": s.delayed,
            "worst_queueing_us": s.worst_queueing_ns as f64 / 1e3,
            "malformed_datagrams": self.malformed,
            "syncs": self.nodes.first().map_or(0, |n| n.synced()),
        });
        std::fs::write(&self.summary_path, serde_json::to_string_pretty(&summary)?)?;
        tracing::info!(
            "drive simulator: {} frames, bus load {:.1} %",
            s.frames,
            100.0 * load
        );
        Ok(())
    }
}
