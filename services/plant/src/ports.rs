//! What the plant's loop touches outside its own state: the monotonic clock, its ports
//! (commands in, JointState out, the supervisor's orders in, status reports out), the waits,
//! and the process's scheduling. One trait, [`LoopPorts`], so that the loop's decisions (the
//! deadline, the hold, the re-anchor after an overrun, the ramp-down, pause) run under a
//! scripted clock in unit tests (`plant_loop::tests`), and over iceoryx2 in the process
//! ([`ShmPorts`]).

use std::time::Duration;

use rehab_common::faults::ProcessFault;
use rehab_common::samples::{JointState, StageState, SupervisorOrder, TorqueCommand};
use rehab_ipc::placement::leave_realtime;
use rehab_ipc::stage::{carry_out, StageContext};
use rehab_ipc::{self as ipc, Inbox, Topic};

/// What a wait may be woken by, besides its timeout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WakeOn {
    /// A command or a supervisor's order (a tick's wait).
    CommandOrOrder,
    /// A supervisor's order (before the start, after the end).
    Order,
    /// Nothing: the timeout only (paused).
    Timeout,
}

/// The plant loop's world. Every time is CLOCK_MONOTONIC in ns, as in the samples.
pub trait LoopPorts {
    fn now_ns(&mut self) -> u64;
    /// Every command that arrived since the last drain, in order.
    fn drain_commands(&mut self, on: &mut dyn FnMut(TorqueCommand)) -> anyhow::Result<()>;
    /// Every order of the supervisor since the last drain, in order; whether anything (a
    /// heartbeat included) arrived.
    fn drain_orders(&mut self, on: &mut dyn FnMut(SupervisorOrder)) -> anyhow::Result<bool>;
    fn publish(&mut self, js: &JointState) -> anyhow::Result<()>;
    fn report(&mut self, state: StageState, tick: u64, detail: (u8, u8, u16))
        -> anyhow::Result<()>;
    /// Sleeps until `timeout` has passed or, earlier, something of `wake_on` arrives.
    fn wait(&mut self, wake_on: WakeOn, timeout: Duration) -> anyhow::Result<()>;
    /// One pass of a busy wait just before a deadline.
    fn spin(&mut self);
    /// Sleeps `d` whatever arrives (the end-of-session ramp's pacing).
    fn sleep(&mut self, d: Duration);
    /// SIGTERM, SIGINT or SIGHUP received.
    fn termination_requested(&self) -> bool;
    fn enter_realtime(&mut self) -> anyhow::Result<()>;
    fn leave_realtime(&mut self);
    /// A fault test's fault of the process itself (`--inject-fault`).
    fn carry_out(&mut self, fault: ProcessFault);
}

/// The process's ports: iceoryx2 shared memory, the real clock, the stage's scheduling.
pub struct ShmPorts<'a> {
    ctx: &'a StageContext,
    js_out: Topic<JointState>,
    commands: Inbox<TorqueCommand>,
}

impl<'a> ShmPorts<'a> {
    pub fn open(ctx: &'a StageContext) -> anyhow::Result<ShmPorts<'a>> {
        Ok(ShmPorts {
            ctx,
            js_out: Topic::open(&ctx.node, ipc::JOINT_STATE)?,
            commands: Inbox::open(&ctx.node, ipc::TORQUE_COMMAND, 64)?,
        })
    }
}

impl LoopPorts for ShmPorts<'_> {
    fn now_ns(&mut self) -> u64 {
        ipc::now_ns()
    }

    fn drain_commands(&mut self, on: &mut dyn FnMut(TorqueCommand)) -> anyhow::Result<()> {
        self.commands.drain(on).map(drop)
    }

    fn drain_orders(&mut self, on: &mut dyn FnMut(SupervisorOrder)) -> anyhow::Result<bool> {
        self.ctx.supervisor_orders(on)
    }

    fn publish(&mut self, js: &JointState) -> anyhow::Result<()> {
        self.js_out.send(*js)
    }

    fn report(
        &mut self,
        state: StageState,
        tick: u64,
        detail: (u8, u8, u16),
    ) -> anyhow::Result<()> {
        self.ctx.report(state, tick, detail)
    }

    fn wait(&mut self, wake_on: WakeOn, timeout: Duration) -> anyhow::Result<()> {
        let both = [self.commands.fd(), self.ctx.supervisor.fd()];
        let fds = match wake_on {
            WakeOn::CommandOrOrder => &both[..],
            WakeOn::Order => &both[1..],
            WakeOn::Timeout => &[],
        };
        ipc::wait_readable(fds, Some(timeout))?;
        Ok(())
    }

    fn spin(&mut self) {
        std::hint::spin_loop()
    }

    fn sleep(&mut self, d: Duration) {
        std::thread::sleep(d)
    }

    fn termination_requested(&self) -> bool {
        self.ctx.termination.requested()
    }

    fn enter_realtime(&mut self) -> anyhow::Result<()> {
        self.ctx.enter_realtime()
    }

    fn leave_realtime(&mut self) {
        leave_realtime()
    }

    fn carry_out(&mut self, fault: ProcessFault) {
        carry_out(fault)
    }
}
