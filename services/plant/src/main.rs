//! The plant process: owns the tick and the safe state.
//!
//! Behind the [`Driver`] trait (I/O only) sits the simulated arm with its virtual patient (the
//! embedded default, the same model as `rehab sim`) or real hardware; the enforcement layer
//! ([`Enforced`]: limits, checks, watchdog, stops) wraps whichever it is. At tick k it publishes
//! JointState k, then waits — on the command's event, with a nanosecond timeout (see
//! `ipc::wait_readable`) — for TorqueCommand k:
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

mod drivers;
mod plant_loop;

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use rehab_common::plant::{Driver, Enforced, SimulatedArm};
use rehab_common::samples::Stage;
use rehab_ipc::stage::{exit_on_error, init_logging, StageContext};

use drivers::{NullDriver, SimulatedRobot};
use plant_loop::PlantLoop;

fn main() -> std::process::ExitCode {
    init_logging();
    exit_on_error(Stage::Plant, run())
}

fn run() -> anyhow::Result<()> {
    let ctx = StageContext::open(Stage::Plant)?;
    let arm = SimulatedArm::new(&ctx.cfg)?;
    let driver: Box<dyn Driver> = if ctx.args.null {
        Box::new(NullDriver::new(arm.state().theta))
    } else {
        let estop_open = Arc::new(AtomicBool::new(false));
        signal_hook::flag::register(signal_hook::consts::SIGUSR1, estop_open.clone())?;
        Box::new(SimulatedRobot { arm, estop_open })
    };
    PlantLoop::open(&ctx, Enforced::wrap(driver, &ctx.cfg))?.run()
}
