//! `rehab-drive-sim`: the bench-top robot without motors. The simulated arm and its virtual
//! patient (the same model as the simulated driver) behind two CiA 402 drive nodes
//! ([`node::DriveNode`]), on the user-space CAN bus it hosts ([`rehab_canopen::medium`]: bit
//! times at the bitrate, arbitration by id, injected faults) — the master reaches it over UDP
//! on loopback, one frame per datagram.
//!
//! On SYNC both drives latch their target torque (INT16 ‰ of rated), the arm steps one period
//! under them, and each drive answers its position (INT32 counts) and velocity: quantized as
//! a drive quantizes. The simulated arm's time advances with SYNC only.
//!
//! It runs as hardware would: on its own CPU at its own priority (`[driver.cia402.simulator]`), so a
//! plant starved on the loop's core cannot starve the drives' watchdogs. It writes the bus log
//! as an analyzer sees the wire (`can0.log`, candump format), the drives' events
//! (`drive-events.jsonl`: boot, state changes, faults, torque off with its cause and the
//! watchdog's deadline), and at exit `drive-sim.json` (the bus's load and faults).

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

mod bus;
mod node;

use std::path::PathBuf;

use clap::Parser;
use rehab_canopen::medium::FaultRule;

use node::NodeFaults;

/// The drive simulator's command line.
#[derive(Parser, Debug)]
#[command(
    name = "rehab-drive-sim",
    about = "Two simulated CiA 402 drives and the arm behind them, on an emulated CAN bus"
)]
pub struct Args {
    /// The session file (the arm, the patient, the control period).
    #[arg(long)]
    pub session: PathBuf,
    /// Replaces the session's robot_pc file (its `[driver]` table must be cia402, emulated).
    #[arg(long)]
    pub robot_pc: Option<PathBuf>,
    /// Replaces the session's length, s.
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Replaces the session's control period, s.
    #[arg(long)]
    pub period_s: Option<f64>,
    /// Where the bus port, the bus log and the events go.
    #[arg(long)]
    pub out: PathBuf,
    /// Bind the bus to this UDP port on 127.0.0.1 (0: any; the port is written to
    /// `<out>/can-bus.port`).
    #[arg(long, default_value_t = 0)]
    pub port: u16,
    /// Bus faults by id: ID:drop|corrupt|delay=NS[:SKIP[:COUNT]] (repeatable).
    #[arg(long)]
    pub bus_fault: Vec<String>,
    /// Frames a foreign station puts on the bus: ID#DATA@SYNC (candump's ID#DATA; at that
    /// SYNC, counted from the first; repeatable) — unknown or malformed frames for the master.
    #[arg(long)]
    pub bus_inject: Vec<String>,
    /// Drive faults: NODE:KIND[@N] with KIND silent, device-type=0xVALUE, sdo-abort=0xINDEX,
    /// never-enables, refuses-watchdog, over-current@SYNC or following-error@SYNC (repeatable).
    #[arg(long)]
    pub drive_fault: Vec<String>,
}

/// Parses one `--drive-fault` into (node, the fault added).
pub fn parse_drive_fault(text: &str, faults: &mut [(u8, NodeFaults)]) -> Result<(), String> {
    let bad = |rule: &str| format!("--drive-fault {text:?}: {rule}");
    let (node, kind) = text.split_once(':').ok_or_else(|| bad("NODE:KIND"))?;
    let node: u8 = node.parse().map_err(|_| bad("the node is a number"))?;
    let f = &mut faults
        .iter_mut()
        .find(|(n, _)| *n == node)
        .ok_or_else(|| bad("no drive has this node id"))?
        .1;
    let hex = |v: &str| {
        u32::from_str_radix(v.trim_start_matches("0x"), 16).map_err(|_| bad("a hex value"))
    };
    let at = |v: &str| {
        v.parse::<u64>()
            .map_err(|_| bad("@SYNC is a count of SYNCs"))
    };
    match kind.split_once(['=', '@']) {
        None if kind == "silent" => f.silent = true,
        None if kind == "never-enables" => f.never_enables = true,
        None if kind == "refuses-watchdog" => f.refuses_watchdog = true,
        Some(("device-type", v)) => f.device_type = Some(hex(v)?),
        Some(("sdo-abort", v)) => f.sdo_abort = Some(hex(v)? as u16),
        Some(("over-current", n)) => {
            f.fault_at_sync = Some((at(n)?, rehab_cia402::emcy::OVER_CURRENT))
        }
        Some(("following-error", n)) => {
            f.fault_at_sync = Some((at(n)?, rehab_cia402::emcy::FOLLOWING_ERROR))
        }
        _ => return Err(bad("unknown kind")),
    }
    Ok(())
}

/// Parses one `--bus-inject ID#DATA@SYNC`.
pub fn parse_injection(text: &str) -> Result<(u64, rehab_canopen::CanFrame), String> {
    let (frame, at) = text
        .rsplit_once('@')
        .ok_or_else(|| format!("--bus-inject {text:?}: ID#DATA@SYNC"))?;
    let at: u64 = at
        .parse()
        .map_err(|_| format!("--bus-inject {text:?}: @SYNC is a count"))?;
    let line = format!("(0.000000) can0 {frame}");
    let (_, _, f) = rehab_canopen::CanFrame::parse_candump_line(&line)
        .map_err(|e| format!("--bus-inject {text:?}: {e}"))?;
    Ok((at, f))
}

/// The process: its logging, its arguments, then the drives until the master stops (the exit
/// code says how).
pub fn main() -> std::process::ExitCode {
    rehab_ipc::stage::init_logging();
    let args = Args::parse();
    match run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("drive simulator: {e:#}");
            eprintln!("rehab-drive-sim: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    let cfg = rehab_ipc::stage::load_session(
        &args.session,
        args.duration_s,
        args.period_s,
        args.robot_pc.as_deref(),
    )?;
    let Some(driver) = cfg.robot_pc.driver.cia402().cloned() else {
        anyhow::bail!(
            "{}: [driver] kind is not cia402: nothing to simulate",
            cfg.sources.robot_pc.display()
        );
    };
    let Some(sim) = driver.simulator.clone() else {
        anyhow::bail!(
            "{}: [driver.cia402.simulator] is missing (bus = \"emulated\" needs one)",
            cfg.sources.robot_pc.display()
        );
    };
    let mut faults: Vec<(u8, NodeFaults)> = driver
        .joints
        .iter()
        .map(|j| (j.node_id, NodeFaults::default()))
        .collect();
    for f in &args.drive_fault {
        parse_drive_fault(f, &mut faults).map_err(anyhow::Error::msg)?;
    }
    let rules = args
        .bus_fault
        .iter()
        .map(|r| FaultRule::parse(r))
        .collect::<Result<Vec<_>, _>>()
        .map_err(anyhow::Error::msg)?;
    let injections = args
        .bus_inject
        .iter()
        .map(|t| parse_injection(t))
        .collect::<Result<Vec<_>, _>>()
        .map_err(anyhow::Error::msg)?;
    rehab_ipc::placement::precise_timers();
    rehab_ipc::placement::apply_placement(sim.cpu, sim.rt_priority, false)?;
    std::fs::create_dir_all(&args.out)?;
    bus::Bench::open(&cfg, &driver, &sim, faults, rules, &args)?
        .inject(injections)
        .run()
}
