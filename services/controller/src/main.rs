//! The controller process: Estimate of tick k in, HAIPC or HIPC (from the session config),
//! TorqueCommand of tick k out, already shaped by the limits. Woken by the Estimate event.

use rehab_common::control::Controller;
use rehab_common::safety::ControllerFault;
use rehab_common::samples::{Estimate, Stage, TorqueCommand};
use rehab_ipc as ipc;
use rehab_ipc::stage::{exit_on_error, init_logging, relay, StageContext};

fn main() -> std::process::ExitCode {
    init_logging();
    exit_on_error(Stage::Controller, run())
}

fn run() -> anyhow::Result<()> {
    // If the supervisor dies, so do we; the plant then stops on the missing commands.
    ipc::die_with_parent(nix::sys::signal::Signal::SIGKILL);
    let ctx = StageContext::open(Stage::Controller)?;
    let controller = std::cell::RefCell::new(Controller::new(&ctx.cfg, ctx.cfg.controller));
    let dt = ctx.cfg.control_period_s;
    let null = ctx.args.null;
    relay(
        &ctx,
        ipc::ESTIMATE,
        ipc::TORQUE_COMMAND,
        |est: &Estimate| {
            if null {
                TorqueCommand {
                    tick: est.tick,
                    ..TorqueCommand::default()
                }
            } else {
                controller.borrow_mut().step_sample(est, dt)
            }
        },
        |tick, fault| {
            controller
                .borrow_mut()
                .fault_command(tick, ControllerFault::EstimateOutOfSequence(fault))
        },
    )
}
