//! The CANopen master of a group of CiA 402 drives in cyclic synchronous torque.
//!
//! Lifecycle (each step checked, each failure named):
//! 1. [`Master::configure`]: NMT reset communication; every node's boot-up within the boot
//!    timeout; the device type 0x1000 a CiA 402 drive (and the whole value and the identity
//!    0x1018 where configured); the PDOs mapped ([`crate::pdo`]); mode 0x6060 = 10 read back
//!    from 0x6061; max torque 0x6072; software position limits 0x607D; the SYNC period 0x1006;
//!    the drive's heartbeat 0x1017; and **the drive's watchdog**: heartbeat consumer 0x1016
//!    (the master's node id, a time no longer than the hold time), RPDO deadline 0x1400 sub 5
//!    and abort-connection option 0x6007 — each read back, a drive that does not keep them
//!    refused. Then the actual position by SDO.
//! 2. [`Master::activate`]: NMT start, the master's heartbeat on, and the state machine walked
//!    to operation enabled, reading the statusword after every controlword (fault reset,
//!    shutdown, switch on, enable operation), each step with a timeout naming where it stuck.
//! 3. [`Master::exchange`]: per period, RPDO1 to every drive, then SYNC (the master's heartbeat
//!    when due), then every drive's TPDO1 within the feedback timeout. A TPDO lost is held and
//!    counted; a run of them, an EMCY, a statusword out of operation enabled or a drive's
//!    heartbeat lost is a [`CycleError`] naming the node.
//! 4. [`Master::deactivate`]: shutdown and disable voltage (checked), the drive watchdog
//!    disarmed, NMT pre-operational.

use std::time::{Duration, Instant};

use crate::bus::{BusError, CanBus};
use crate::cia402::{
    controlword, describe_statusword, object, DriveState, DEVICE_PROFILE_402, MODE_CST,
};
use crate::cob::{self, Cob, NmtCommand};
use crate::frame::CanFrame;
use crate::pdo;
use crate::sdo::{Client, SdoError};
use crate::units::JointScaling;

/// One drive as configured.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveSettings {
    /// The drive's CANopen node id (1–127).
    pub node: u8,
    /// The conversions between joint units and the drive's (counts, ‰ of rated torque).
    pub scaling: JointScaling,
    /// 0x6072, ‰ of rated torque.
    pub max_torque_permille: u16,
    /// 0x607D sub 1 and 2, counts.
    pub position_limits_counts: (i32, i32),
    /// 0x1000 exactly, where set (else only its profile: 402).
    pub device_type: Option<u32>,
    /// 0x1018 sub 1, the vendor id, where set.
    pub vendor_id: Option<u32>,
    /// 0x1018 sub 2, the product code, where set.
    pub product_code: Option<u32>,
}

/// 0x6007: what a drive does when communication is lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AbortConnection {
    /// The power stage disabled at once: no torque (CiA 402's option code 2).
    DisableVoltage = 2,
    /// The drive's quick stop, then disabled (option code 3).
    QuickStop = 3,
}

/// The master's settings: its node, the cycle, the heartbeats and watchdogs it writes to
/// the drives, and the time it allows each step of bringing them up.
#[derive(Debug, Clone, PartialEq)]
pub struct MasterSettings {
    /// The master's own node id: its heartbeat's COB-ID, which every drive's consumer watches.
    pub master_node: u8,
    /// The cycle: one SYNC, one torque per drive and their feedback per period.
    pub period: Duration,
    /// The master's heartbeat period.
    pub heartbeat_producer: Duration,
    /// The heartbeat-consumer time written to every drive (0x1016).
    pub drive_watchdog: Duration,
    /// Each drive's heartbeat period (0x1017).
    pub drive_heartbeat: Duration,
    /// The master declares a drive lost after this much heartbeat silence.
    pub drive_heartbeat_timeout: Duration,
    /// RPDO1's deadline on each drive (0x1400 sub 5); zero: none.
    pub rpdo_timeout: Duration,
    /// 0x6007, written to every drive: what it does on its own when the master goes silent.
    pub abort_connection: AbortConnection,
    /// Each drive must send its boot-up within this.
    pub boot_timeout: Duration,
    /// An SDO transfer must be answered within this.
    pub sdo_timeout: Duration,
    /// Each step of the CiA 402 state machine must be reached within this.
    pub state_timeout: Duration,
    /// How long after SYNC the master waits for the TPDOs.
    pub feedback_timeout: Duration,
    /// Lost TPDOs in a row that end the session.
    pub max_lost_feedback: u32,
}

/// Why configuring or activating failed: nothing was enabled.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    /// No boot-up message from the node within the boot timeout.
    #[error("node {node} did not boot within {waited_ms} ms (no boot-up message 0x{:03X}): is it powered, wired, at this node id and bitrate?", cob::heartbeat(*node))]
    NeverBooted {
        /// The node.
        node: u8,
        /// How long the master waited, ms.
        waited_ms: u64,
    },
    /// The node's device type 0x1000 is not a CiA 402 drive's (or not the one configured).
    #[error("node {node} is not a CiA 402 drive: device type 0x1000 = 0x{found:08X}, expected {expected}")]
    WrongDevice {
        /// The node.
        node: u8,
        /// The device type it reported.
        found: u32,
        /// What the configuration expects, in words.
        expected: String,
    },
    /// The node's identity 0x1018 is not the configured one.
    #[error("node {node}: identity 0x1018:{sub:02X} = 0x{found:08X}, expected 0x{expected:08X}")]
    WrongIdentity {
        /// The node.
        node: u8,
        /// The sub-index: 1 the vendor id, 2 the product code.
        sub: u8,
        /// What the node reported.
        found: u32,
        /// What the configuration expects.
        expected: u32,
    },
    /// An object written to the node did not read back as written.
    #[error("node {node} refused its {what}: wrote {wrote}, reads back {read}")]
    Refused {
        /// The node.
        node: u8,
        /// The object, in words.
        what: &'static str,
        /// The value written.
        wrote: String,
        /// The value read back.
        read: String,
    },
    /// The node did not reach a state of the CiA 402 state machine in time.
    #[error("node {node} did not reach {wanted} within {timeout_ms} ms after controlword 0x{controlword:04X}: stuck at {}", describe_statusword(*statusword))]
    StateTimeout {
        /// The node.
        node: u8,
        /// The state asked for.
        wanted: DriveState,
        /// The controlword sent.
        controlword: u16,
        /// The statusword it shows.
        statusword: u16,
        /// How long the master waited, ms.
        timeout_ms: u64,
    },
    /// The node refused a step, in words.
    #[error("node {node}: {message}")]
    Drive {
        /// The node.
        node: u8,
        /// What went wrong.
        message: String,
    },
    /// An SDO transfer failed.
    #[error(transparent)]
    Sdo(#[from] SdoError),
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// What ended a cycle: the session stops on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CycleFault {
    /// The drive reported an error (EMCY, or 0x603F with the fault bit).
    DriveFault {
        /// The EMCY error code, or 0x603F's.
        code: u16,
    },
    /// The drive's heartbeat went silent.
    HeartbeatLost,
    /// This many TPDOs in a row did not come.
    FeedbackLost {
        /// How many in a row.
        frames: u32,
    },
    /// The drive left operation enabled on its own.
    LeftOperation {
        /// The statusword it showed.
        statusword: u16,
    },
    /// The bus refused a frame.
    Bus,
}

/// What ended a cycle, and on which node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CycleError {
    /// The node.
    pub node: u8,
    /// What happened.
    pub fault: CycleFault,
}

impl std::fmt::Display for CycleError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.node;
        match self.fault {
            CycleFault::DriveFault { code } => write!(
                f,
                "node {n}: drive fault 0x{code:04X} ({})",
                crate::emcy::describe(code)
            ),
            CycleFault::HeartbeatLost => write!(f, "node {n}: heartbeat lost"),
            CycleFault::FeedbackLost { frames } => {
                write!(f, "node {n}: {frames} TPDOs in a row lost")
            }
            CycleFault::LeftOperation { statusword } => write!(
                f,
                "node {n} left operation enabled: {}",
                describe_statusword(statusword)
            ),
            CycleFault::Bus => write!(f, "node {n}: the bus refused a frame"),
        }
    }
}

/// One drive's feedback as of the last cycle.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Feedback {
    /// The position actual value 0x6064, counts.
    pub position_counts: i32,
    /// The velocity actual value 0x606C, counts/s.
    pub velocity_counts_per_s: i32,
    /// `false`: this cycle's TPDO did not come; the values are the last ones.
    pub fresh: bool,
}

/// Counters of what the master saw go wrong without stopping, since the start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MasterCounts {
    /// TPDOs that did not come within the feedback timeout (each held and counted).
    pub lost_feedback: u64,
    /// Frames of a known service with the wrong length, or of an unknown one.
    pub malformed: u64,
    /// Frames of no service the master knows.
    pub unknown: u64,
    /// TPDOs that came after the feedback timeout.
    pub late_feedback: u64,
}

#[derive(Debug, Clone)]
struct Link {
    s: DriveSettings,
    statusword: u16,
    error_code: u16,
    emcy: Option<u16>,
    last_heartbeat: Option<Instant>,
    booted: bool,
    feedback: Feedback,
    lost_run: u32,
}

/// The CANopen master of the robot's CiA 402 drives on one bus: it brings them up (NMT,
/// identity, PDO mapping, watchdogs, the state machine), runs the cycle (SYNC, a torque per
/// drive, their feedback), watches their heartbeats and EMCYs, and brings them down.
pub struct Master<B: CanBus> {
    bus: B,
    settings: MasterSettings,
    links: Vec<Link>,
    sdo: Client,
    active: bool,
    heartbeat_due: Option<Instant>,
    counts: MasterCounts,
}

impl<B: CanBus> Master<B> {
    /// A master of these drives on this bus, not yet configured.
    pub fn new(bus: B, settings: MasterSettings, drives: Vec<DriveSettings>) -> Master<B> {
        Master {
            sdo: Client {
                timeout: settings.sdo_timeout,
            },
            bus,
            settings,
            links: drives
                .into_iter()
                .map(|s| Link {
                    s,
                    statusword: 0,
                    error_code: 0,
                    emcy: None,
                    last_heartbeat: None,
                    booted: false,
                    feedback: Feedback::default(),
                    lost_run: 0,
                })
                .collect(),
            active: false,
            heartbeat_due: None,
            counts: MasterCounts::default(),
        }
    }

    /// What the master counted going wrong without stopping (the bus's malformed frames too).
    pub fn counts(&self) -> MasterCounts {
        let mut c = self.counts;
        c.malformed += self.bus.malformed();
        c
    }

    /// Drive `i`'s feedback as of the last cycle (a default one for no such drive).
    pub fn feedback(&self, i: usize) -> Feedback {
        self.links.get(i).map(|l| l.feedback).unwrap_or_default()
    }

    /// The drives as configured, joint 1 first.
    pub fn drives(&self) -> impl Iterator<Item = &DriveSettings> {
        self.links.iter().map(|l| &l.s)
    }

    /// Handles a frame that is not the answer being waited for.
    fn on_frame(links: &mut [Link], counts: &mut MasterCounts, f: CanFrame) {
        let d = f.data();
        let link =
            |node: u8, links: &'_ mut [Link]| links.iter_mut().position(|l| l.s.node == node);
        match Cob::of(f.id()) {
            Cob::Heartbeat(n) => match (link(n, links), d.len()) {
                (Some(i), 1) => {
                    links[i].last_heartbeat = Some(Instant::now());
                    if d[0] == 0 {
                        links[i].booted = true;
                    }
                }
                (Some(_), _) => counts.malformed += 1,
                (None, _) => counts.unknown += 1,
            },
            Cob::Emcy(n) => match (link(n, links), d.len()) {
                (Some(i), 8) => {
                    let code = u16::from_le_bytes([d[0], d[1]]);
                    tracing::warn!(
                        "node {n}: EMCY 0x{code:04X} ({})",
                        crate::emcy::describe(code)
                    );
                    if code != 0 {
                        links[i].emcy.get_or_insert(code);
                    }
                }
                (Some(_), _) => counts.malformed += 1,
                (None, _) => counts.unknown += 1,
            },
            Cob::Tpdo(2, n) => match (link(n, links), pdo::parse_tpdo2(d)) {
                (Some(i), Some((sw, code))) => {
                    links[i].statusword = sw;
                    links[i].error_code = code;
                }
                (Some(_), None) => counts.malformed += 1,
                (None, _) => counts.unknown += 1,
            },
            // A TPDO1 outside its cycle's window: too late to use.
            Cob::Tpdo(1, n) if link(n, links).is_some() => counts.late_feedback += 1,
            // Our own traffic echoed, SDO answers nobody waits for: ignored.
            Cob::Sync | Cob::Nmt | Cob::Rpdo(..) | Cob::SdoRx(_) | Cob::SdoTx(_) => {}
            _ => counts.unknown += 1,
        }
    }

    fn pump(&mut self, wait: Duration) -> Result<(), BusError> {
        if let Some(f) = self.bus.recv(wait)? {
            Self::on_frame(&mut self.links, &mut self.counts, f);
        }
        Ok(())
    }

    fn nmt(&mut self, command: NmtCommand, node: u8) -> Result<(), BusError> {
        self.bus
            .send(&CanFrame::new(cob::NMT, &[command as u8, node]).expect("2 bytes"))
    }

    fn write(&mut self, node: u8, index: u16, sub: u8, data: &[u8]) -> Result<(), SdoError> {
        self.heartbeat_if_due()?;
        let (links, counts) = (&mut self.links, &mut self.counts);
        self.sdo
            .download(&mut self.bus, node, index, sub, data, &mut |f| {
                Self::on_frame(links, counts, f)
            })
    }

    fn read(&mut self, node: u8, index: u16, sub: u8) -> Result<Vec<u8>, SdoError> {
        self.heartbeat_if_due()?;
        let (links, counts) = (&mut self.links, &mut self.counts);
        self.sdo.upload(&mut self.bus, node, index, sub, &mut |f| {
            Self::on_frame(links, counts, f)
        })
    }

    fn read_u32(&mut self, node: u8, index: u16, sub: u8) -> Result<u32, SdoError> {
        Ok(crate::sdo::le_u32(&self.read(node, index, sub)?))
    }

    /// Writes, reads back, and refuses a drive that does not keep the value.
    fn write_checked(
        &mut self,
        node: u8,
        index: u16,
        sub: u8,
        data: &[u8],
        what: &'static str,
    ) -> Result<(), SetupError> {
        self.write(node, index, sub, data)?;
        let back = self.read(node, index, sub)?;
        if back != data {
            return Err(SetupError::Refused {
                node,
                what,
                wrote: format!("{data:02X?}"),
                read: format!("{back:02X?}"),
            });
        }
        Ok(())
    }

    /// Step 1: boot-up, identity, PDOs, mode, limits and the drive watchdog.
    pub fn configure(&mut self) -> Result<(), SetupError> {
        self.nmt(NmtCommand::ResetCommunication, 0)?;
        let start = Instant::now();
        while self.links.iter().any(|l| !l.booted) {
            let left = self.settings.boot_timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                let node = self
                    .links
                    .iter()
                    .find(|l| !l.booted)
                    .map_or(0, |l| l.s.node);
                return Err(SetupError::NeverBooted {
                    node,
                    waited_ms: self.settings.boot_timeout.as_millis() as u64,
                });
            }
            self.pump(left.min(Duration::from_millis(10)))?;
        }
        for i in 0..self.links.len() {
            let s = self.links[i].s.clone();
            self.check_identity(&s)?;
            self.configure_drive(&s)?;
            let p = self.read_u32(s.node, object::POSITION_ACTUAL, 0)? as i32;
            let v = self.read_u32(s.node, object::VELOCITY_ACTUAL, 0)? as i32;
            self.links[i].feedback = Feedback {
                position_counts: p,
                velocity_counts_per_s: v,
                fresh: true,
            };
            tracing::info!(
                "node {}: configured (CST, watchdog {} ms, abort option {:?}), at {p} counts",
                s.node,
                self.settings.drive_watchdog.as_millis(),
                self.settings.abort_connection
            );
        }
        Ok(())
    }

    fn check_identity(&mut self, s: &DriveSettings) -> Result<(), SetupError> {
        let node = s.node;
        let device = self.read_u32(node, object::DEVICE_TYPE, 0)?;
        let ok = match s.device_type {
            Some(t) => device == t,
            None => device & 0xFFFF == DEVICE_PROFILE_402,
        };
        if !ok {
            let expected = s
                .device_type
                .map_or("profile 402 (0x....0192)".to_string(), |t| {
                    format!("0x{t:08X}")
                });
            return Err(SetupError::WrongDevice {
                node,
                found: device,
                expected,
            });
        }
        for (sub, want) in [(1u8, s.vendor_id), (2, s.product_code)] {
            if let Some(expected) = want {
                let found = self.read_u32(node, object::IDENTITY, sub)?;
                if found != expected {
                    return Err(SetupError::WrongIdentity {
                        node,
                        sub,
                        found,
                        expected,
                    });
                }
            }
        }
        Ok(())
    }

    fn configure_drive(&mut self, s: &DriveSettings) -> Result<(), SetupError> {
        let node = s.node;
        let m = self.settings.clone();
        self.nmt(NmtCommand::EnterPreOperational, node)?;
        for w in pdo::configuration(
            node,
            m.rpdo_timeout.as_millis().min(u16::MAX as u128) as u16,
        ) {
            self.write(node, w.index, w.sub, &w.data)?;
        }
        self.write(node, object::MODES_OF_OPERATION, 0, &[MODE_CST as u8])?;
        let shown = self.read(node, object::MODES_OF_OPERATION_DISPLAY, 0)?;
        if shown != [MODE_CST as u8] {
            return Err(SetupError::Refused {
                node,
                what: "cyclic synchronous torque mode (0x6060 = 10, shown in 0x6061)",
                wrote: "[0A]".into(),
                read: format!("{shown:02X?}"),
            });
        }
        self.write(node, object::TARGET_TORQUE, 0, &0i16.to_le_bytes())?;
        self.write_checked(
            node,
            object::MAX_TORQUE,
            0,
            &s.max_torque_permille.to_le_bytes(),
            "max torque 0x6072",
        )?;
        let (lo, hi) = s.position_limits_counts;
        self.write_checked(
            node,
            object::SOFTWARE_POSITION_LIMIT,
            1,
            &lo.to_le_bytes(),
            "software position limit 0x607D:01",
        )?;
        self.write_checked(
            node,
            object::SOFTWARE_POSITION_LIMIT,
            2,
            &hi.to_le_bytes(),
            "software position limit 0x607D:02",
        )?;
        self.write_checked(
            node,
            object::SYNC_PERIOD_US,
            0,
            &(m.period.as_micros() as u32).to_le_bytes(),
            "SYNC period 0x1006",
        )?;
        self.write_checked(
            node,
            object::HEARTBEAT_PRODUCER_MS,
            0,
            &(m.drive_heartbeat.as_millis() as u16).to_le_bytes(),
            "heartbeat producer time 0x1017",
        )?;
        self.arm_watchdog(node)
    }

    /// The drive's own watchdog: heartbeat consumer (0x1016:01, the master's node id and the
    /// time), the abort-connection option (0x6007), each read back.
    fn arm_watchdog(&mut self, node: u8) -> Result<(), SetupError> {
        let m = self.settings.clone();
        let consumer =
            (m.master_node as u32) << 16 | (m.drive_watchdog.as_millis() as u32 & 0xFFFF);
        self.write_checked(
            node,
            object::HEARTBEAT_CONSUMER,
            1,
            &consumer.to_le_bytes(),
            "heartbeat consumer 0x1016:01 (the drive's watchdog)",
        )?;
        self.write_checked(
            node,
            object::ABORT_CONNECTION_OPTION,
            0,
            &(m.abort_connection as i16).to_le_bytes(),
            "abort connection option 0x6007",
        )?;
        if !m.rpdo_timeout.is_zero() {
            let back = self.read(node, object::RPDO1_COMMUNICATION, 5)?;
            let want = (m.rpdo_timeout.as_millis() as u16).to_le_bytes();
            if back != want {
                return Err(SetupError::Refused {
                    node,
                    what: "RPDO1 deadline 0x1400:05",
                    wrote: format!("{want:02X?}"),
                    read: format!("{back:02X?}"),
                });
            }
        }
        Ok(())
    }

    /// The master's heartbeat (0x700 + its node id, state operational), when due.
    pub fn heartbeat_if_due(&mut self) -> Result<(), BusError> {
        let now = Instant::now();
        match self.heartbeat_due {
            Some(due) if now < due => Ok(()),
            None => Ok(()),
            Some(_) => {
                self.heartbeat_due = Some(now + self.settings.heartbeat_producer);
                self.bus.send(
                    &CanFrame::new(cob::heartbeat(self.settings.master_node), &[0x05])
                        .expect("1 byte"),
                )
            }
        }
    }

    /// Step 2: operational, heartbeating, every drive walked to operation enabled.
    pub fn activate(&mut self) -> Result<(), SetupError> {
        self.heartbeat_due = Some(Instant::now());
        self.heartbeat_if_due()?;
        self.nmt(NmtCommand::Start, 0)?;
        for i in 0..self.links.len() {
            let node = self.links[i].s.node;
            self.links[i].emcy = None;
            // A fault, or an error a watchdog latched: cleared by the rising edge of bit 7
            // (from 0 first). A drive without one stays where it is (switch on disabled).
            self.write(node, object::CONTROLWORD, 0, &0u16.to_le_bytes())?;
            self.step(node, controlword::FAULT_RESET, DriveState::SwitchOnDisabled)?;
            self.step(node, controlword::SHUTDOWN, DriveState::ReadyToSwitchOn)?;
            self.step(node, controlword::SWITCH_ON, DriveState::SwitchedOn)?;
            self.step(
                node,
                controlword::ENABLE_OPERATION,
                DriveState::OperationEnabled,
            )?;
            self.links[i].statusword = DriveState::OperationEnabled.statusword();
            self.links[i].last_heartbeat = Some(Instant::now());
            tracing::info!("node {node}: operation enabled");
        }
        self.active = true;
        Ok(())
    }

    fn statusword(&mut self, node: u8) -> Result<u16, SdoError> {
        Ok(crate::sdo::le_u32(&self.read(node, object::STATUSWORD, 0)?) as u16)
    }

    /// One controlword, then the statusword until it shows `wanted` or the timeout names the
    /// state it stuck in.
    fn step(&mut self, node: u8, cw: u16, wanted: DriveState) -> Result<(), SetupError> {
        self.write(node, object::CONTROLWORD, 0, &cw.to_le_bytes())?;
        let start = Instant::now();
        loop {
            let sw = self.statusword(node)?;
            if DriveState::from_statusword(sw) == Some(wanted) {
                return Ok(());
            }
            if start.elapsed() >= self.settings.state_timeout {
                return Err(SetupError::StateTimeout {
                    node,
                    wanted,
                    controlword: cw,
                    statusword: sw,
                    timeout_ms: self.settings.state_timeout.as_millis() as u64,
                });
            }
            self.pump(Duration::from_millis(1))?;
        }
    }

    /// Step 3, one period: the torques (‰, one per drive, in order), then SYNC, then the
    /// feedback. `halt` sets controlword bit 8: the drives hold (pause, before the start).
    pub fn exchange(&mut self, torque_permille: &[i16], halt: bool) -> Result<(), CycleError> {
        let bus_err = |node| CycleError {
            node,
            fault: CycleFault::Bus,
        };
        // Frames left from the period before (a TPDO later than its feedback timeout) belong
        // to it: too late to use, counted — never taken for this period's.
        while let Some(f) = self
            .bus
            .recv(Duration::from_micros(1))
            .map_err(|_| bus_err(0))?
        {
            match Cob::of(f.id()) {
                Cob::Tpdo(1, n) if self.links.iter().any(|l| l.s.node == n) => {
                    self.counts.late_feedback += 1
                }
                _ => Self::on_frame(&mut self.links, &mut self.counts, f),
            }
        }
        let cw = controlword::ENABLE_OPERATION | if halt { controlword::HALT } else { 0 };
        for (i, l) in self.links.iter().enumerate() {
            let t = torque_permille.get(i).copied().unwrap_or(0);
            let f = CanFrame::new(cob::rpdo(1, l.s.node), &pdo::rpdo1(cw, t)).expect("4 bytes");
            self.bus.send(&f).map_err(|_| bus_err(l.s.node))?;
        }
        self.bus
            .send(&CanFrame::new(cob::SYNC, &[]).expect("empty"))
            .map_err(|_| bus_err(0))?;
        self.heartbeat_if_due()
            .map_err(|_| bus_err(self.settings.master_node))?;
        let sent = Instant::now();
        for l in &mut self.links {
            l.feedback.fresh = false;
        }
        // A frame already there is read even when the wait is over: a master that woke late
        // must not count lost what came in time.
        while self.links.iter().any(|l| !l.feedback.fresh) {
            let left = self
                .settings
                .feedback_timeout
                .saturating_sub(sent.elapsed());
            // The master's heartbeat goes on while it waits.
            match self.bus.recv(left.min(self.settings.heartbeat_producer)) {
                Ok(Some(f)) => self.on_cycle_frame(f),
                Ok(None) if left.is_zero() => break,
                Ok(None) => {}
                Err(_) => return Err(bus_err(0)),
            }
            self.heartbeat_if_due()
                .map_err(|_| bus_err(self.settings.master_node))?;
        }
        self.judge()
    }

    fn on_cycle_frame(&mut self, f: CanFrame) {
        if let Cob::Tpdo(1, n) = Cob::of(f.id()) {
            if let Some(l) = self.links.iter_mut().find(|l| l.s.node == n) {
                match pdo::parse_tpdo1(f.data()) {
                    Some((p, v)) if !l.feedback.fresh => {
                        l.feedback = Feedback {
                            position_counts: p,
                            velocity_counts_per_s: v,
                            fresh: true,
                        };
                        l.lost_run = 0;
                    }
                    Some(_) => self.counts.late_feedback += 1,
                    None => self.counts.malformed += 1,
                }
                return;
            }
        }
        Self::on_frame(&mut self.links, &mut self.counts, f);
    }

    /// After a cycle: the faults, in order of gravity.
    fn judge(&mut self) -> Result<(), CycleError> {
        let m = &self.settings;
        for l in &mut self.links {
            let node = l.s.node;
            if let Some(code) = l.emcy {
                return Err(CycleError {
                    node,
                    fault: CycleFault::DriveFault { code },
                });
            }
            match DriveState::from_statusword(l.statusword) {
                Some(DriveState::OperationEnabled) => {}
                Some(DriveState::Fault | DriveState::FaultReactionActive) => {
                    return Err(CycleError {
                        node,
                        fault: CycleFault::DriveFault { code: l.error_code },
                    })
                }
                _ if self.active => {
                    return Err(CycleError {
                        node,
                        fault: CycleFault::LeftOperation {
                            statusword: l.statusword,
                        },
                    })
                }
                _ => {}
            }
            if l.last_heartbeat
                .is_some_and(|t| t.elapsed() > m.drive_heartbeat_timeout)
            {
                return Err(CycleError {
                    node,
                    fault: CycleFault::HeartbeatLost,
                });
            }
            if !l.feedback.fresh {
                l.lost_run += 1;
                self.counts.lost_feedback += 1;
                if l.lost_run >= m.max_lost_feedback {
                    return Err(CycleError {
                        node,
                        fault: CycleFault::FeedbackLost { frames: l.lost_run },
                    });
                }
            }
        }
        Ok(())
    }

    /// Step 4: every drive disabled (shutdown, then disable voltage, each checked), its
    /// watchdog disarmed, the bus pre-operational. Every drive is tried; the first failure is
    /// returned.
    pub fn deactivate(&mut self) -> Result<(), SetupError> {
        self.active = false;
        let mut first = None;
        for i in 0..self.links.len() {
            let node = self.links[i].s.node;
            let r = self.disable(node);
            if let Err(e) = r {
                tracing::error!("node {node}: deactivate: {e}");
                first.get_or_insert(e);
            }
        }
        let _ = self.nmt(NmtCommand::EnterPreOperational, 0);
        self.heartbeat_due = None;
        first.map_or(Ok(()), Err)
    }

    /// One drive to switch on disabled (a faulted one is already without torque), its
    /// watchdog disarmed.
    fn disable(&mut self, node: u8) -> Result<(), SetupError> {
        let sw = self.statusword(node)?;
        match DriveState::from_statusword(sw) {
            Some(DriveState::Fault | DriveState::SwitchOnDisabled) => {}
            Some(DriveState::OperationEnabled | DriveState::SwitchedOn) => {
                self.step(node, controlword::SHUTDOWN, DriveState::ReadyToSwitchOn)?;
                self.step(
                    node,
                    controlword::DISABLE_VOLTAGE,
                    DriveState::SwitchOnDisabled,
                )?;
            }
            _ => self.step(
                node,
                controlword::DISABLE_VOLTAGE,
                DriveState::SwitchOnDisabled,
            )?,
        }
        self.write(node, object::HEARTBEAT_CONSUMER, 1, &0u32.to_le_bytes())?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::VecDeque;

    /// A bus that answers each SYNC with what the test queued for that cycle.
    struct Scripted {
        cycles: VecDeque<Vec<CanFrame>>,
        pending: VecDeque<CanFrame>,
    }

    impl CanBus for Scripted {
        fn send(&mut self, f: &CanFrame) -> Result<(), BusError> {
            if f.id() == cob::SYNC {
                self.pending
                    .extend(self.cycles.pop_front().unwrap_or_default());
            }
            Ok(())
        }
        fn recv(&mut self, _t: Duration) -> Result<Option<CanFrame>, BusError> {
            Ok(self.pending.pop_front())
        }
    }

    fn settings() -> MasterSettings {
        let ms = Duration::from_millis;
        MasterSettings {
            master_node: 127,
            period: ms(1),
            heartbeat_producer: ms(5),
            drive_watchdog: ms(15),
            drive_heartbeat: ms(10),
            drive_heartbeat_timeout: ms(30),
            rpdo_timeout: ms(18),
            abort_connection: AbortConnection::DisableVoltage,
            boot_timeout: ms(1),
            sdo_timeout: ms(1),
            state_timeout: ms(1),
            feedback_timeout: Duration::from_micros(200),
            max_lost_feedback: 3,
        }
    }

    fn drive(node: u8) -> DriveSettings {
        DriveSettings {
            node,
            scaling: JointScaling {
                counts_per_rev: 4096,
                gear_ratio: 1.0,
                direction: 1,
                rated_torque_nm: 1.0,
                zero_offset_counts: 0,
            },
            max_torque_permille: 1000,
            position_limits_counts: (-1000, 1000),
            device_type: None,
            vendor_id: None,
            product_code: None,
        }
    }

    fn tpdo1(node: u8, p: i32) -> CanFrame {
        CanFrame::new(cob::tpdo(1, node), &pdo::tpdo1(p, 0)).unwrap()
    }

    fn master(cycles: Vec<Vec<CanFrame>>) -> Master<Scripted> {
        let mut m = Master::new(
            Scripted {
                cycles: cycles.into(),
                pending: VecDeque::new(),
            },
            settings(),
            vec![drive(1)],
        );
        m.links[0].last_heartbeat = Some(Instant::now());
        m.active = true;
        m.links[0].statusword = DriveState::OperationEnabled.statusword();
        m
    }

    #[test]
    fn a_lost_tpdo_is_held_and_counted_and_a_run_stops() {
        let mut m = master(vec![
            vec![tpdo1(1, 10)],
            vec![],
            vec![tpdo1(1, 30)],
            vec![],
            vec![],
            vec![],
        ]);
        m.exchange(&[0], false).unwrap();
        assert_eq!(m.feedback(0).position_counts, 10);
        m.exchange(&[0], false).unwrap();
        let f = m.feedback(0);
        assert_eq!((f.position_counts, f.fresh), (10, false), "held");
        m.exchange(&[0], false).unwrap();
        assert_eq!(m.feedback(0).position_counts, 30);
        m.exchange(&[0], false).unwrap();
        m.exchange(&[0], false).unwrap();
        let e = m.exchange(&[0], false).unwrap_err();
        assert_eq!(
            e,
            CycleError {
                node: 1,
                fault: CycleFault::FeedbackLost { frames: 3 }
            }
        );
        assert_eq!(m.counts().lost_feedback, 4);
    }

    #[test]
    fn a_drives_heartbeat_silent_past_its_timeout_is_lost() {
        let mut m = master(vec![vec![tpdo1(1, 1)], vec![tpdo1(1, 2)]]);
        m.exchange(&[0], false).unwrap();
        m.links[0].last_heartbeat = Some(Instant::now() - Duration::from_millis(31));
        let e = m.exchange(&[0], false).unwrap_err();
        assert_eq!(e.fault, CycleFault::HeartbeatLost);
    }

    #[test]
    fn emcy_and_statusword_changes_are_named() {
        let emcy = CanFrame::new(cob::emcy(1), &crate::emcy::payload(0x2310, 0x11)).unwrap();
        let mut m = master(vec![vec![emcy, tpdo1(1, 1)]]);
        let e = m.exchange(&[0], false).unwrap_err();
        assert_eq!(e.fault, CycleFault::DriveFault { code: 0x2310 });
        assert!(e.to_string().contains("over-current"), "{e}");
        let sod = CanFrame::new(
            cob::tpdo(2, 1),
            &pdo::tpdo2(DriveState::SwitchOnDisabled.statusword(), 0),
        )
        .unwrap();
        let mut m = master(vec![vec![sod, tpdo1(1, 1)]]);
        let e = m.exchange(&[0], false).unwrap_err();
        assert_eq!(e.fault, CycleFault::LeftOperation { statusword: 0x0240 });
    }

    #[test]
    fn malformed_unknown_and_late_frames_are_counted_never_used() {
        let short = CanFrame::new(cob::tpdo(1, 1), &[1, 2, 3]).unwrap();
        let unknown = CanFrame::new(0x1F0, &[0]).unwrap();
        let other_node = tpdo1(9, 999);
        let mut m = master(vec![
            vec![short, unknown, other_node, tpdo1(1, 7), tpdo1(1, 8)],
            vec![tpdo1(1, 9)],
        ]);
        m.exchange(&[0], false).unwrap();
        assert_eq!(
            m.feedback(0).position_counts,
            7,
            "the first valid one, not the short one"
        );
        let c = m.counts();
        assert_eq!(
            (c.malformed, c.unknown, c.late_feedback),
            (1, 2, 0),
            "{c:?}"
        );
        // The extra TPDO1 left over belongs to the period before: counted late, never taken
        // for this period's, which comes in its own time.
        m.exchange(&[0], false).unwrap();
        assert_eq!(m.feedback(0).position_counts, 9);
        assert_eq!(m.counts().late_feedback, 1);
    }
}
