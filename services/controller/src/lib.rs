//! The controller process: Estimate of tick k in, HAIPC or HIPC (from the session config),
//! TorqueCommand of tick k out, already shaped by the limits. Woken by the Estimate event.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

use rehab_common::samples::{Estimate, Stage};
use rehab_common::stages::ControllerStage;
use rehab_ipc as ipc;
use rehab_ipc::stage::{exit_on_error, init_logging, relay, StageContext};

/// The process: its logging, then its loop until the session ends (the exit code says how).
pub fn main() -> std::process::ExitCode {
    init_logging();
    exit_on_error(Stage::Controller, run())
}

fn run() -> anyhow::Result<()> {
    // If the supervisor dies, so do we; the plant then stops on the missing commands.
    ipc::die_with_parent(nix::sys::signal::Signal::SIGKILL);
    let ctx = StageContext::open(Stage::Controller)?;
    let stage = std::cell::RefCell::new(ControllerStage::new(
        &ctx.cfg,
        ctx.cfg.controller,
        ctx.args.null,
    ));
    relay(
        &ctx,
        ipc::ESTIMATE,
        ipc::TORQUE_COMMAND,
        |est: &Estimate| stage.borrow_mut().step(est),
        |tick, fault| stage.borrow_mut().out_of_sequence(tick, fault),
    )
}
