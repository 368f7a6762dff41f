//! The controller process: Estimate of tick k in, HAIPC or HIPC (from the session config),
//! TorqueCommand of tick k out, already shaped by the limits. Woken by the Estimate event.
//! Remote guidance reaches it from the supervisor ([`ipc::TELEOP`]), read before each tick: an
//! input marked with a tick (a lockstep command log, sent whole before the start) waits for it;
//! any other is taken at the next tick.

// Others build on this crate: every public item says what it is.
#![deny(missing_docs)]

use std::collections::VecDeque;

use rehab_common::samples::{Estimate, Stage};
use rehab_common::stages::ControllerStage;
use rehab_common::teleop::sample::{verdict, TeleopSample, TeleopVerdict};
use rehab_common::teleop::{Rejection, Verdict};
use rehab_ipc as ipc;
use rehab_ipc::stage::{exit_on_error, init_logging, relay, StageContext};
use rehab_ipc::{Inbox, Topic};

/// The process: its logging, then its loop until the session ends (the exit code says how).
pub fn main() -> std::process::ExitCode {
    init_logging();
    exit_on_error(Stage::Controller, run())
}

/// The operator's inputs between the supervisor and the stage: those waiting for their tick,
/// and where each verdict goes back (the recording's command channel).
struct Guidance {
    inbox: Inbox<TeleopSample>,
    verdicts: Topic<TeleopVerdict>,
    pending: VecDeque<TeleopSample>,
    refused: u64,
}

/// A verdict's wire code.
fn verdict_code(v: Verdict) -> u8 {
    match v {
        Verdict::Applied => verdict::APPLIED,
        Verdict::Noted => verdict::NOTED,
        Verdict::Rejected(r) => {
            verdict::REJECTED + Rejection::ALL.iter().position(|x| *x == r).unwrap_or(0) as u8
        }
    }
}

impl Guidance {
    /// Hands the stage every input due before tick `tick`.
    fn feed(&mut self, stage: &mut ControllerStage, tick: u64) {
        let pending = &mut self.pending;
        if let Err(e) = self.inbox.drain(|s| pending.push_back(s)) {
            tracing::warn!("teleop inbox: {e:#}");
        }
        while let Some(s) = self.pending.front() {
            if s.apply_tick > tick {
                break;
            }
            let s = *s;
            self.pending.pop_front();
            let v = stage.receive_teleop(&s, tick);
            if let Verdict::Rejected(r) = v {
                self.refused += 1;
                tracing::debug!("teleop command seq {} refused: {}", s.seq, r.name());
            }
            let judged = TeleopVerdict {
                input: s,
                tick,
                t_applied_ns: ipc::now_ns(),
                verdict: verdict_code(v),
                _reserved: [0; 7],
            };
            if let Err(e) = self.verdicts.send(judged) {
                tracing::warn!("a teleop verdict did not reach the supervisor: {e:#}");
            }
        }
    }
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
    let guidance = std::cell::RefCell::new(Guidance {
        inbox: Inbox::open_unwoken(&ctx.node, ipc::TELEOP, ipc::TELEOP_BUFFER)?,
        verdicts: Topic::open(&ctx.node, ipc::TELEOP_VERDICT)?,
        pending: VecDeque::new(),
        refused: 0,
    });
    let result = relay(
        &ctx,
        ipc::ESTIMATE,
        ipc::TORQUE_COMMAND,
        |est: &Estimate| {
            let mut stage = stage.borrow_mut();
            guidance.borrow_mut().feed(&mut stage, est.tick);
            stage.step(est)
        },
        |tick, fault| stage.borrow_mut().out_of_sequence(tick, fault),
    );
    if let Some(t) = stage.borrow().teleop() {
        tracing::info!("{}", t.account());
    }
    result
}
