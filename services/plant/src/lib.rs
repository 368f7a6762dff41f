//! The plant process: owns the tick and the safe state.
//!
//! Behind the [`Driver`] trait (I/O only, with a lifecycle) sits the driver the `[driver]`
//! table of `robot_pc.toml` names (`rehab_drivers`): the simulated arm with its virtual
//! patient (the embedded default, the same model as `rehab sim`) or two CiA 402 servo drives
//! over CANopen. The plant configures and activates it before it reports ready (a drive that
//! does not boot, is not a servo drive or does not reach operation enabled starts nothing),
//! and deactivates it after the session's controlled stop. The enforcement layer
//! ([`Enforced`]: limits, checks, watchdog, stops) wraps whichever it is. At tick k it
//! publishes JointState k, then waits — on the command's event, with a nanosecond timeout
//! (see `ipc::wait_readable`) — for TorqueCommand k:
//!
//! - **real-time**: until the tick's deadline t0 + (k+1)·Δt on CLOCK_MONOTONIC; a command not
//!   there by then is a miss, and the deadline policy holds the last one for at most the hold
//!   time (default 20 ms), then stops;
//! - **lockstep**: until the command arrives (bit-identical to the in-process simulation), at
//!   most the hold time of wall clock, then a protective stop.
//!
//! The hold time is enforced on the wall clock: the plant wakes at the last command's arrival
//! plus the hold time and, if nothing newer came, enters the protective stop at that moment
//! (reported with its timestamp) — so the robot is stopped within the hold time of the last
//! command it received, not at the end of a tick. The tick-counting watchdog in
//! `rehab_common::safety` still decides which ticks repeat the last command.
//!
//! An open emergency-stop circuit (`Driver::estop_open`) is a protective stop at once. The
//! simulated robot's circuit opens on SIGUSR1 to this process (a trainer's e-stop button).
//!
//! It also stops on its own when the supervisor's heartbeat is silent for
//! `supervisor_timeout_s`, holds the stop for `orphan_hold_s` and exits. A protective stop is
//! latched: zero motor torque plus joint damping until the process ends. A clinician's Stop or
//! an interrupted supervisor is a controlled stop: the torque ramps to zero within the rate
//! limit, then the drive holds.
//!
//! Commands out of sequence are counted in every JointState: stale ones (late, for a tick
//! already past) are dropped; a duplicate or a future one is a protective stop, as is any
//! command carrying a fault code, whatever its tick.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

mod plant_loop;
mod ports;

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::Context;
use std::time::Duration;

use rehab_common::config::LoopMode;
use rehab_common::plant::Driver;
use rehab_common::samples::{JointState, Stage};
use rehab_drivers::{Cia402Driver, NullDriver, SimulatedRobot};
use rehab_ipc::stage::{exit_on_error, init_logging, StageContext};

use plant_loop::{PlantLoop, Timing};
use ports::ShmPorts;

/// The process: its logging, then its loop until the session ends (the exit code says how).
pub fn main() -> std::process::ExitCode {
    init_logging();
    exit_on_error(Stage::Plant, run())
}

/// The driver the config names, configured (the plant's loop activates it once its ports are
/// open: from then on the drives' watchdogs must be fed every few milliseconds).
fn driver(ctx: &StageContext) -> anyhow::Result<Box<dyn Driver>> {
    let arm = rehab_common::assembly::simulated_arm(&ctx.cfg)?;
    let mut driver: Box<dyn Driver> = match (ctx.cfg.robot_pc.driver.cia402(), ctx.args.null) {
        (_, true) => Box::new(NullDriver::new(arm.state().theta)),
        (None, false) => {
            let estop_open = Arc::new(AtomicBool::new(false));
            signal_hook::flag::register(signal_hook::consts::SIGUSR1, estop_open.clone())?;
            Box::new(SimulatedRobot { arm, estop_open })
        }
        (Some(c), false) => {
            // Lockstep waits for the feedback as long as the master's heartbeat period, well
            // inside every drive watchdog: a drive side stalled for less than that loses no
            // frame, and no bit. A feedback later still is held and counted as in real time
            // (`lost_feedback`), and the run is no longer bit-identical to `rehab sim`.
            let lockstep = ctx.args.mode == LoopMode::Lockstep;
            let wait = Duration::from_millis(c.heartbeat_producer_ms as u64);
            let period = ctx.cfg.control_period_s;
            Box::new(Cia402Driver::open(
                c,
                period,
                ctx.args.can_bus,
                lockstep.then_some(wait),
            )?)
        }
    };
    let file = ctx.cfg.sources.robot_pc.display().to_string();
    driver
        .configure()
        .with_context(|| format!("the driver of {file} did not configure; nothing was enabled"))?;
    Ok(driver)
}

fn run() -> anyhow::Result<()> {
    let ctx = StageContext::open(Stage::Plant)?;
    let driver = driver(&ctx)?;
    let mut ports = ShmPorts::open(&ctx)?;
    let timing = Timing::of(&ctx.cfg, ctx.args.mode);
    let fault_plan = ctx.fault_plan::<JointState>()?;
    let source = ctx.cfg.sources.robot_pc.display().to_string();
    let plant = rehab_common::assembly::enforced(driver, &ctx.cfg);
    PlantLoop::new(&mut ports, plant, timing, fault_plan, source).run()
}
