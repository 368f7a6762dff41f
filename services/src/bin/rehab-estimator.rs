//! The estimator process: JointState of tick k in, ESO (eqs. 25–28, corrected), Estimate of
//! tick k out. Woken by the JointState event; never busy-polls.

use std::time::Duration;

use rehab_common::estimator::Eso;
use rehab_common::samples::{Estimate, JointState, Stage, StageState, SupervisorOrder};
use rehab_services::ipc::{self, Inbox, Topic};
use rehab_services::stage::{exit_on_error, init_logging, StageContext};

fn main() -> std::process::ExitCode {
    init_logging();
    exit_on_error(Stage::Estimator, run())
}

fn run() -> anyhow::Result<()> {
    // If the supervisor dies, so do we; the plant then stops on the missing commands.
    ipc::die_with_parent(libc::SIGKILL);
    let ctx = StageContext::open(Stage::Estimator)?;
    let inbox: Inbox<JointState> = Inbox::open(&ctx.node, ipc::JOINT_STATE, 64)?;
    let out: Topic<Estimate> = Topic::open(&ctx.node, ipc::ESTIMATE)?;
    let mut eso = Eso::from_session(&ctx.cfg);
    let dt = ctx.cfg.control_period_s;
    ctx.report(StageState::Ready, 0, (0, 0))?;
    let mut last_tick: Option<u64> = None;
    let mut rejected = 0u64;
    loop {
        ipc::wait_readable(
            &[inbox.fd(), ctx.supervisor.fd()],
            Some(Duration::from_millis(20)),
        )?;
        let mut shutdown = false;
        ctx.supervisor_orders(|o| shutdown |= o == SupervisorOrder::Shutdown)?;
        if shutdown || ctx.termination.requested() {
            ctx.report(StageState::Exiting, last_tick.unwrap_or(0), (0, 0))?;
            if rejected > 0 {
                tracing::warn!("rejected {rejected} out-of-order joint states");
            }
            return Ok(());
        }
        let mut failed = None;
        inbox.drain(|js| {
            if last_tick.is_some_and(|t| js.tick <= t) {
                rejected += 1;
                tracing::warn!(
                    "rejecting joint state of tick {} after tick {:?}",
                    js.tick,
                    last_tick
                );
                return;
            }
            last_tick = Some(js.tick);
            let mut est = if ctx.args.null {
                Estimate {
                    tick: js.tick,
                    theta: js.theta,
                    ..Estimate::default()
                }
            } else {
                eso.step_sample(&js, dt)
            };
            est.timestamp_ns = ipc::now_ns();
            if let Err(e) = out.send(est) {
                failed = Some(e);
            }
        })?;
        if let Some(e) = failed {
            return Err(e);
        }
    }
}
