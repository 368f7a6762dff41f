//! The estimator process: JointState of tick k in, ESO (eqs. 25–28, corrected), Estimate of
//! tick k out. Woken by the JointState event; never busy-polls.

use rehab_common::estimator::Eso;
use rehab_common::safety::EstimatorFault;
use rehab_common::samples::{Estimate, JointState, Stage};
use rehab_ipc as ipc;
use rehab_ipc::stage::{exit_on_error, init_logging, relay, StageContext};

fn main() -> std::process::ExitCode {
    init_logging();
    exit_on_error(Stage::Estimator, run())
}

fn run() -> anyhow::Result<()> {
    // If the supervisor dies, so do we; the plant then stops on the missing commands.
    ipc::die_with_parent(nix::sys::signal::Signal::SIGKILL);
    let ctx = StageContext::open(Stage::Estimator)?;
    let mut eso = Eso::from_session(&ctx.cfg);
    let dt = ctx.cfg.control_period_s;
    let null = ctx.args.null;
    relay(
        &ctx,
        ipc::JOINT_STATE,
        ipc::ESTIMATE,
        |js: &JointState| {
            if null {
                Estimate {
                    tick: js.tick,
                    theta: js.theta,
                    ..Estimate::default()
                }
            } else {
                eso.step_sample(js, dt)
            }
        },
        |tick, fault| Estimate {
            tick,
            fault: EstimatorFault::JointStateOutOfSequence(fault).code(),
            ..Estimate::default()
        },
    )
}
