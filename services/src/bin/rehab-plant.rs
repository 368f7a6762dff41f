//! The plant process: owns the tick and the safe state.
//!
//! Behind the [`Driver`] trait sits the simulated arm with its virtual patient (the embedded
//! default, the same model as `rehab sim`) or real hardware. At tick k it publishes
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
//! latched: zero motor torque plus joint damping until the process ends.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use rehab_common::config::LoopMode;
use rehab_common::plant::{Driver, PlantMode, SimulatedPlant};
use rehab_common::safety::StopReason;
use rehab_common::samples::{
    JointState, Stage, StageState, SupervisorOrder, TorqueCommand, PLANT_PROTECTIVE_STOP,
};
use rehab_services::ipc::{self, now_ns, Inbox, Topic};
use rehab_services::stage::{exit_on_error, init_logging, StageContext};

fn main() -> std::process::ExitCode {
    init_logging();
    exit_on_error(Stage::Plant, run())
}

/// The transport's floor for `rehab bench loop`: ticks, no physics.
struct NullDriver {
    tick: u64,
    mode: PlantMode,
    held: bool,
}

impl Driver for NullDriver {
    fn sample(&self) -> JointState {
        let (plant_mode, (stop_code, stop_detail)) = match self.mode {
            PlantMode::Running => (0, (0, 0)),
            PlantMode::ProtectiveStop(r) => (PLANT_PROTECTIVE_STOP, r.encode()),
        };
        JointState {
            tick: self.tick,
            plant_mode,
            stop_code,
            stop_detail,
            held_command: self.held as u8,
            ..JointState::default()
        }
    }
    fn advance(&mut self, command: Option<&TorqueCommand>) -> JointState {
        self.held = command.is_none();
        self.tick += 1;
        self.sample()
    }
    fn protective_stop(&mut self, reason: StopReason) {
        if self.mode == PlantMode::Running {
            self.mode = PlantMode::ProtectiveStop(reason);
        }
    }
    fn mode(&self) -> PlantMode {
        self.mode
    }
    fn estop_open(&self) -> Option<bool> {
        None
    }
}

/// The simulated robot with an emergency-stop circuit: SIGUSR1 to this process opens it (a
/// trainer's e-stop button, latched like a real one: the arm stays stopped until the process
/// ends). The plant checks it every pass, as it would read a hardware circuit.
struct SimulatedRobot {
    plant: SimulatedPlant,
    estop_open: Arc<AtomicBool>,
}

impl Driver for SimulatedRobot {
    fn sample(&self) -> JointState {
        self.plant.sample()
    }
    fn advance(&mut self, command: Option<&TorqueCommand>) -> JointState {
        self.plant.advance(command)
    }
    fn protective_stop(&mut self, reason: StopReason) {
        self.plant.protective_stop(reason)
    }
    fn mode(&self) -> PlantMode {
        self.plant.mode()
    }
    fn estop_open(&self) -> Option<bool> {
        Some(self.estop_open.load(Ordering::Relaxed))
    }
}

fn secs_ns(s: f64) -> u64 {
    (s * 1e9).round() as u64
}

fn run() -> anyhow::Result<()> {
    let ctx = StageContext::open(Stage::Plant)?;
    let cfg = &ctx.cfg;
    let pc = &cfg.robot_pc;
    let js_out: Topic<JointState> = Topic::open(&ctx.node, ipc::JOINT_STATE)?;
    let commands: Inbox<TorqueCommand> = Inbox::open(&ctx.node, ipc::TORQUE_COMMAND, 64)?;
    let mut driver: Box<dyn Driver> = if ctx.args.null {
        Box::new(NullDriver {
            tick: 0,
            mode: PlantMode::Running,
            held: false,
        })
    } else {
        let estop_open = Arc::new(AtomicBool::new(false));
        signal_hook::flag::register(signal_hook::consts::SIGUSR1, estop_open.clone())?;
        Box::new(SimulatedRobot {
            plant: SimulatedPlant::new(cfg)?,
            estop_open,
        })
    };
    let mode = ctx.args.mode;
    let period_ns = secs_ns(cfg.control_period_s);
    let hold_ns = secs_ns(cfg.limits.command_hold_time_s);
    let spin_ns = secs_ns(pc.deadline_spin_s);
    let supervisor_timeout_ns = secs_ns(pc.supervisor_timeout_s);
    let orphan_hold_ns = secs_ns(pc.orphan_hold_s);
    let ticks = cfg.ticks();

    ctx.enter_realtime()?;
    ctx.report(StageState::Ready, 0, (0, 0))?;
    let mut last_heard = now_ns();
    loop {
        ipc::wait_readable(&[ctx.supervisor.fd()], Some(Duration::from_millis(10)))?;
        let (mut start, mut shutdown) = (false, false);
        if ctx.supervisor_orders(|o| match o {
            SupervisorOrder::Start => start = true,
            SupervisorOrder::Shutdown => shutdown = true,
            _ => {}
        })? {
            last_heard = now_ns();
        }
        if shutdown || ctx.termination.requested() {
            ctx.report(StageState::Exiting, 0, (0, 0))?;
            return Ok(());
        }
        if start {
            break;
        }
        if now_ns() - last_heard > secs_ns(pc.startup_timeout_s) {
            anyhow::bail!(
                "no word from the supervisor for {} s before the start; exiting",
                pc.startup_timeout_s
            );
        }
    }

    let mut t0 = now_ns();
    let mut js = driver.sample();
    js.timestamp_ns = t0;
    js_out.send(js)?;
    let mut published_at = t0;
    last_heard = t0;
    let mut lost_since: Option<u64> = None;
    let mut reported_stop = false;
    let mut shutdown = false;
    let mut last_command_at = t0;
    // Reports a protective stop the moment it is first seen.
    let report_stop = |driver: &dyn Driver, tick: u64, reported: &mut bool| -> anyhow::Result<()> {
        if let (PlantMode::ProtectiveStop(reason), false) = (driver.mode(), *reported) {
            *reported = true;
            tracing::warn!("protective stop at tick {tick}: {reason}");
            ctx.report(StageState::ProtectiveStop, tick, reason.encode())?;
        }
        Ok(())
    };
    while js.tick < ticks && !shutdown {
        let k = js.tick;
        let mut deadline = t0 + (k + 1) * period_ns;
        let mut command: Option<TorqueCommand> = None;
        let mut received_at = 0u64;
        loop {
            commands.drain(|c| {
                if c.tick == k && command.is_none() {
                    command = Some(c);
                    received_at = now_ns();
                    last_command_at = received_at;
                }
            })?;
            let (mut ordered_stop, mut pause) = (false, false);
            if ctx.supervisor_orders(|o| match o {
                SupervisorOrder::ProtectiveStop => ordered_stop = true,
                SupervisorOrder::Shutdown => shutdown = true,
                SupervisorOrder::Pause => pause = true,
                _ => {}
            })? {
                last_heard = now_ns();
            }
            if pause && !ordered_stop && !shutdown {
                // Paused: the simulated time stands still until Resume (a hardware driver
                // would hold the posture here). The supervisor's heartbeat is still watched.
                tracing::info!("paused at tick {k}");
                loop {
                    ipc::wait_readable(&[], Some(Duration::from_millis(5)))?;
                    let mut resume = false;
                    if ctx.supervisor_orders(|o| match o {
                        SupervisorOrder::Resume => resume = true,
                        SupervisorOrder::ProtectiveStop => ordered_stop = true,
                        SupervisorOrder::Shutdown => shutdown = true,
                        _ => {}
                    })? {
                        last_heard = now_ns();
                    }
                    let lost = now_ns().saturating_sub(last_heard) > supervisor_timeout_ns;
                    if resume || ordered_stop || shutdown || lost || ctx.termination.requested() {
                        break;
                    }
                }
                // Re-anchor the clock: this tick's window starts now.
                let now = now_ns();
                t0 = (now + period_ns).saturating_sub((k + 1) * period_ns);
                deadline = t0 + (k + 1) * period_ns;
                last_command_at = now;
                published_at = now;
                if command.is_some() {
                    // A command that came before the pause counts as arriving now.
                    received_at = now;
                }
                tracing::info!("resumed at tick {k}");
            }
            if ordered_stop {
                driver.protective_stop(StopReason::Commanded);
            }
            // The hardware e-stop circuit, where the driver has one (the simulation has none).
            if driver.estop_open() == Some(true) {
                driver.protective_stop(StopReason::HardwareEstop);
            }
            let now = now_ns();
            if ctx.termination.requested() {
                driver.protective_stop(StopReason::Terminated);
                shutdown = true;
            }
            if now.saturating_sub(last_heard) > supervisor_timeout_ns {
                driver.protective_stop(StopReason::SupervisorLost);
                lost_since.get_or_insert(now);
            }
            let expiry = last_command_at + hold_ns;
            if command.is_none() && now >= expiry {
                // The last command has been in force for the hold time: stop now.
                driver.protective_stop(StopReason::CommandTimeout);
            }
            report_stop(driver.as_ref(), k, &mut reported_stop)?;
            if shutdown {
                break;
            }
            let stopped = matches!(driver.mode(), PlantMode::ProtectiveStop(_));
            let wait_until = match (mode, stopped) {
                (LoopMode::Realtime, true) => deadline,
                (LoopMode::Realtime, false) if command.is_some() => deadline,
                (LoopMode::Realtime, false) => deadline.min(expiry),
                // After a stop nothing waits for commands: hold the safe state at the rate.
                (LoopMode::Lockstep, true) => published_at + period_ns,
                (LoopMode::Lockstep, false) if command.is_some() => break,
                (LoopMode::Lockstep, false) => expiry,
            };
            if now >= wait_until {
                if mode == LoopMode::Lockstep || now >= deadline {
                    break;
                }
                continue;
            }
            // A command or an order wakes the plant; otherwise it sleeps to the deadline, or
            // to `deadline_spin_s` before it once the tick's command is in, and spins the rest.
            let fds = [commands.fd(), ctx.supervisor.fd()];
            let sleep_ns = match (mode, command.is_some() || stopped) {
                // Nothing left to wait for but the deadline: sleep short of it, then spin.
                (LoopMode::Realtime, true) => (wait_until - now).saturating_sub(spin_ns),
                _ => wait_until - now,
            };
            if sleep_ns == 0 {
                std::hint::spin_loop();
                continue;
            }
            ipc::wait_readable(&fds, Some(Duration::from_nanos(sleep_ns)))?;
        }
        if shutdown {
            break;
        }
        let latency = command.map_or(0, |_| received_at.saturating_sub(published_at));
        js = driver.advance(command.as_ref());
        js.command_latency_ns = latency;
        published_at = now_ns();
        js.timestamp_ns = published_at;
        js_out.send(js)?;
        report_stop(driver.as_ref(), js.tick, &mut reported_stop)?;
        if let Some(since) = lost_since {
            if published_at - since > orphan_hold_ns {
                tracing::error!(
                    "supervisor lost; held the protective stop for {} s, exiting",
                    pc.orphan_hold_s
                );
                ipc::leave_realtime();
                return Ok(());
            }
        }
    }
    if js.tick >= ticks {
        ctx.report(StageState::Finished, js.tick, (0, 0))?;
        // The session is over; wait for the supervisor's shutdown (or its loss).
        let mut last = now_ns();
        while !shutdown && !ctx.termination.requested() {
            ipc::wait_readable(&[ctx.supervisor.fd()], Some(Duration::from_millis(10)))?;
            if ctx.supervisor_orders(|o| shutdown |= o == SupervisorOrder::Shutdown)? {
                last = now_ns();
            }
            if now_ns() - last > supervisor_timeout_ns + orphan_hold_ns {
                break;
            }
        }
    }
    ipc::leave_realtime();
    ctx.report(StageState::Exiting, js.tick, (0, 0))?;
    Ok(())
}
