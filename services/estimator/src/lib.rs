//! The estimator process: JointState of tick k in, ESO (eqs. 25–28, corrected), Estimate of
//! tick k out. Woken by the JointState event; never busy-polls.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

use rehab_common::samples::{JointState, Stage};
use rehab_common::stages::EstimatorStage;
use rehab_ipc as ipc;
use rehab_ipc::stage::{exit_on_error, init_logging, relay, StageContext};

/// The process: its logging, then its loop until the session ends (the exit code says how).
pub fn main() -> std::process::ExitCode {
    init_logging();
    exit_on_error(Stage::Estimator, run())
}

fn run() -> anyhow::Result<()> {
    // If the supervisor dies, so do we; the plant then stops on the missing commands.
    ipc::die_with_parent(nix::sys::signal::Signal::SIGKILL);
    let ctx = StageContext::open(Stage::Estimator)?;
    let stage = std::cell::RefCell::new(EstimatorStage::new(&ctx.cfg, ctx.args.null));
    relay(
        &ctx,
        ipc::JOINT_STATE,
        ipc::ESTIMATE,
        |js: &JointState| stage.borrow_mut().step(js),
        |tick, fault| stage.borrow_mut().out_of_sequence(tick, fault),
    )
}
