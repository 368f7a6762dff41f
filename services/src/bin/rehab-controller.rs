//! The controller process: Estimate of tick k in, HAIPC or HIPC (from the session config),
//! TorqueCommand of tick k out, already shaped by the limits. Woken by the Estimate event.

use std::time::Duration;

use rehab_common::control::Controller;
use rehab_common::samples::{Estimate, Stage, StageState, SupervisorOrder, TorqueCommand};
use rehab_services::ipc::{self, Inbox, Topic};
use rehab_services::stage::{exit_on_error, init_logging, StageContext};

fn main() -> std::process::ExitCode {
    init_logging();
    exit_on_error(Stage::Controller, run())
}

fn run() -> anyhow::Result<()> {
    ipc::die_with_parent(libc::SIGKILL);
    let ctx = StageContext::open(Stage::Controller)?;
    let inbox: Inbox<Estimate> = Inbox::open(&ctx.node, ipc::ESTIMATE, 64)?;
    let out: Topic<TorqueCommand> = Topic::open(&ctx.node, ipc::TORQUE_COMMAND)?;
    let mut controller = Controller::new(&ctx.cfg, ctx.cfg.controller);
    let dt = ctx.cfg.control_period_s;
    ctx.report(StageState::Ready, 0, (0, 0))?;
    let mut last_tick: Option<u64> = None;
    loop {
        ipc::wait_readable(
            &[inbox.fd(), ctx.supervisor.fd()],
            Some(Duration::from_millis(20)),
        )?;
        let mut shutdown = false;
        ctx.supervisor_orders(|o| shutdown |= o == SupervisorOrder::Shutdown)?;
        if shutdown || ctx.termination.requested() {
            ctx.report(StageState::Exiting, last_tick.unwrap_or(0), (0, 0))?;
            return Ok(());
        }
        let mut failed = None;
        inbox.drain(|est| {
            if last_tick.is_some_and(|t| est.tick <= t) {
                tracing::warn!(
                    "rejecting estimate of tick {} after tick {:?}",
                    est.tick,
                    last_tick
                );
                return;
            }
            last_tick = Some(est.tick);
            let mut cmd = if ctx.args.null {
                TorqueCommand {
                    tick: est.tick,
                    ..TorqueCommand::default()
                }
            } else {
                controller.step_sample(&est, dt)
            };
            cmd.timestamp_ns = ipc::now_ns();
            if let Err(e) = out.send(cmd) {
                failed = Some(e);
            }
        })?;
        if let Some(e) = failed {
            return Err(e);
        }
    }
}
