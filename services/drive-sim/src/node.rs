//! One simulated CiA 402 drive: NMT (boot-up, heartbeat), an object dictionary behind an SDO
//! server, the drive state machine ([`rehab_cia402::state::transition`]), CST (the target
//! torque latched on SYNC), and the drive's own watchdogs — the master's heartbeat (0x1016),
//! SYNC and the RPDO deadline — each an EMCY and torque off per 0x6007, the error latched
//! until a fault reset. Times are handed in (monotonic ns).

use rehab_canopen::cob::{self, Cob, NmtCommand, NmtState};
use rehab_canopen::sdo::{AbortCode, ObjectDictionary, Server};
use rehab_canopen::{emcy, pdo, CanFrame};
use rehab_cia402::state::{object, Command, DriveState, DEVICE_PROFILE_402, MODE_CST};

/// Faults a test injects into one drive.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NodeFaults {
    /// Never boots, never answers.
    pub silent: bool,
    /// 0x1000 reads this instead of a servo drive's.
    pub device_type: Option<u32>,
    /// Every SDO access to this object is aborted (value range exceeded).
    pub sdo_abort: Option<u16>,
    /// The drive ignores enable operation (it stays switched on).
    pub never_enables: bool,
    /// At this SYNC (counted from the first), a drive fault with this EMCY code.
    pub fault_at_sync: Option<(u64, u16)>,
    /// The heartbeat-consumer entry is not kept (reads back 0).
    pub refuses_watchdog: bool,
}

/// What the drive did that the log must show.
#[derive(Debug, Clone, PartialEq)]
pub enum NodeEvent {
    Boot,
    State {
        from: DriveState,
        to: DriveState,
    },
    /// Torque off on the drive's own decision.
    /// `deadline_ns`: the watchdog's deadline, where a watchdog took it off.
    TorqueOff {
        cause: &'static str,
        code: u16,
        deadline_ns: Option<u64>,
    },
    Fault {
        code: u16,
    },
}

#[derive(Debug, Clone, Copy)]
struct Monitor {
    timeout_ns: u64,
    last_ns: Option<u64>,
}

impl Monitor {
    fn off() -> Monitor {
        Monitor {
            timeout_ns: 0,
            last_ns: None,
        }
    }
    fn deadline(&self) -> Option<u64> {
        match (self.timeout_ns, self.last_ns) {
            (0, _) | (_, None) => None,
            (t, Some(last)) => Some(last + t),
        }
    }
}

pub struct DriveNode {
    pub node: u8,
    pub nmt: NmtState,
    pub state: DriveState,
    pub faults: NodeFaults,
    od: std::collections::BTreeMap<(u16, u8), Vec<u8>>,
    sdo: Server,
    prev_controlword: u16,
    pub target_torque: i16,
    /// The torque latched at the last SYNC (‰), 0 when the power stage is off.
    pub latched_torque: i16,
    pub halt: bool,
    pub position_counts: i32,
    pub velocity_counts_per_s: i32,
    error_code: u16,
    latched_error: bool,
    heartbeat_period_ns: u64,
    next_heartbeat_ns: u64,
    master_heartbeat: Monitor,
    consumer_node: u8,
    sync: Monitor,
    rpdo: Monitor,
    sync_timeout_periods: u32,
    syncs: u64,
    sent_status: Option<(u16, u16)>,
    pending_emcy: Option<u16>,
    pub events: Vec<NodeEvent>,
}

fn bytes<const N: usize>(v: [u8; N]) -> Vec<u8> {
    v.to_vec()
}

impl DriveNode {
    pub fn new(node: u8, faults: NodeFaults, sync_timeout_periods: u32) -> DriveNode {
        let mut d = DriveNode {
            node,
            nmt: NmtState::BootUp,
            state: DriveState::NotReadyToSwitchOn,
            faults,
            od: Default::default(),
            sdo: Server::new(node),
            prev_controlword: 0,
            target_torque: 0,
            latched_torque: 0,
            halt: false,
            position_counts: 0,
            velocity_counts_per_s: 0,
            error_code: 0,
            latched_error: false,
            heartbeat_period_ns: 0,
            next_heartbeat_ns: 0,
            master_heartbeat: Monitor::off(),
            consumer_node: 0,
            sync: Monitor::off(),
            rpdo: Monitor::off(),
            sync_timeout_periods,
            syncs: 0,
            sent_status: None,
            pending_emcy: None,
            events: Vec::new(),
        };
        d.reset_communication();
        d
    }

    fn reset_communication(&mut self) {
        self.od.clear();
        self.od
            .insert((object::RPDO1_COMMUNICATION, 5), bytes(0u16.to_le_bytes()));
        self.od
            .insert((object::HEARTBEAT_CONSUMER, 1), bytes(0u32.to_le_bytes()));
        self.od.insert(
            (object::HEARTBEAT_PRODUCER_MS, 0),
            bytes(0u16.to_le_bytes()),
        );
        self.od
            .insert((object::SYNC_PERIOD_US, 0), bytes(0u32.to_le_bytes()));
        self.od.insert(
            (object::ABORT_CONNECTION_OPTION, 0),
            bytes(2i16.to_le_bytes()),
        );
        self.od.insert((object::MODES_OF_OPERATION, 0), vec![0]);
        self.od
            .insert((object::MAX_TORQUE, 0), bytes(1000u16.to_le_bytes()));
        self.od
            .insert((object::RATED_TORQUE, 0), bytes(1000u32.to_le_bytes()));
        self.heartbeat_period_ns = 0;
        self.master_heartbeat = Monitor::off();
        self.sync = Monitor::off();
        self.rpdo = Monitor::off();
        self.sent_status = None;
    }

    /// Power-on or an NMT reset: the boot-up message, pre-operational.
    pub fn boot(&mut self, now_ns: u64, out: &mut Vec<CanFrame>) {
        if self.faults.silent {
            return;
        }
        self.reset_communication();
        self.nmt = NmtState::PreOperational;
        if self.state == DriveState::NotReadyToSwitchOn {
            self.set_state(DriveState::SwitchOnDisabled);
        }
        self.next_heartbeat_ns = now_ns;
        self.events.push(NodeEvent::Boot);
        out.push(CanFrame::new(cob::heartbeat(self.node), &[0]).expect("1 byte"));
    }

    fn set_state(&mut self, to: DriveState) {
        if to != self.state {
            self.events.push(NodeEvent::State {
                from: self.state,
                to,
            });
            self.state = to;
        }
    }

    pub fn statusword(&self) -> u16 {
        self.state.statusword()
    }

    /// A frame off the bus, at `at_ns`; the answers go to `out`.
    pub fn on_frame(&mut self, f: &CanFrame, at_ns: u64, out: &mut Vec<CanFrame>) {
        if self.faults.silent {
            return;
        }
        let d = f.data();
        match Cob::of(f.id()) {
            Cob::Nmt if d.len() == 2 && (d[1] == 0 || d[1] == self.node) => {
                self.on_nmt(d[0], at_ns, out)
            }
            Cob::SdoRx(n) if n == self.node => {
                if let Some(answer) = self.sdo_request(d) {
                    out.push(answer);
                }
            }
            Cob::Heartbeat(n) if n == self.consumer_node && d.len() == 1 => {
                self.master_heartbeat.last_ns = Some(at_ns);
            }
            Cob::Rpdo(1, n) if n == self.node && self.nmt == NmtState::Operational => {
                if let Some((cw, torque)) = pdo::parse_rpdo1(d) {
                    self.rpdo.last_ns = Some(at_ns);
                    self.target_torque = torque;
                    self.on_controlword(cw);
                }
            }
            Cob::Sync if self.nmt == NmtState::Operational => self.on_sync(at_ns),
            _ => {}
        }
        self.status_pdo(out);
    }

    fn on_nmt(&mut self, command: u8, now_ns: u64, out: &mut Vec<CanFrame>) {
        match NmtCommand::from_byte(command) {
            Some(NmtCommand::Start) => self.nmt = NmtState::Operational,
            Some(NmtCommand::Stop) => self.nmt = NmtState::Stopped,
            Some(NmtCommand::EnterPreOperational) => self.nmt = NmtState::PreOperational,
            Some(NmtCommand::ResetNode | NmtCommand::ResetCommunication) => self.boot(now_ns, out),
            None => {}
        }
    }

    fn sdo_request(&mut self, d: &[u8]) -> Option<CanFrame> {
        let mut sdo = std::mem::replace(&mut self.sdo, Server::new(self.node));
        let answer = sdo.handle(self, d);
        self.sdo = sdo;
        answer
    }

    fn on_controlword(&mut self, cw: u16) {
        self.halt = cw & rehab_cia402::state::controlword::HALT != 0;
        let command = Command::decode(cw, self.prev_controlword);
        self.prev_controlword = cw;
        let Some(command) = command else { return };
        if command == Command::FaultReset {
            self.latched_error = false;
            self.error_code = 0;
        }
        // A latched error (a watchdog's) holds the drive disabled until a fault reset.
        if self.latched_error && command != Command::DisableVoltage {
            return;
        }
        if command == Command::EnableOperation && self.faults.never_enables {
            return;
        }
        if let Some((_, to)) = rehab_cia402::state::transition(self.state, command) {
            self.set_state(to);
        }
    }

    /// SYNC: latch the target torque (zero unless operation enabled and not halted); the
    /// caller steps the arm and then sends [`DriveNode::feedback`].
    fn on_sync(&mut self, at_ns: u64) {
        self.sync.last_ns = Some(at_ns);
        self.syncs += 1;
        if let Some((n, code)) = self.faults.fault_at_sync {
            if self.syncs == n {
                self.fault(code, "injected drive fault");
            }
        }
        let max = i16::from_le_bytes(self.od_2(object::MAX_TORQUE));
        self.latched_torque = if self.state == DriveState::OperationEnabled && !self.halt {
            self.target_torque.clamp(-max.abs(), max.abs())
        } else {
            0
        };
    }

    fn od_2(&self, index: u16) -> [u8; 2] {
        let v = self.od.get(&(index, 0)).cloned().unwrap_or_default();
        [
            v.first().copied().unwrap_or(0),
            v.get(1).copied().unwrap_or(0),
        ]
    }

    pub fn synced(&self) -> u64 {
        self.syncs
    }

    /// TPDO1 after the arm's step (in operational only).
    pub fn feedback(&self) -> Option<CanFrame> {
        (self.nmt == NmtState::Operational && !self.faults.silent).then(|| {
            CanFrame::new(
                cob::tpdo(1, self.node),
                &pdo::tpdo1(self.position_counts, self.velocity_counts_per_s),
            )
            .expect("8 bytes")
        })
    }

    /// TPDO2 when the statusword or error code changed (operational only).
    fn status_pdo(&mut self, out: &mut Vec<CanFrame>) {
        let now = (self.statusword(), self.error_code);
        if self.nmt == NmtState::Operational && self.sent_status != Some(now) {
            self.sent_status = Some(now);
            out.push(
                CanFrame::new(cob::tpdo(2, self.node), &pdo::tpdo2(now.0, now.1)).expect("4 bytes"),
            );
        }
    }

    /// A drive fault: EMCY, fault reaction, fault (torque off), latched until a fault reset.
    fn fault(&mut self, code: u16, cause: &'static str) {
        self.error_code = code;
        self.events.push(NodeEvent::Fault { code });
        let was_on = self.state.torque_on();
        self.set_state(DriveState::FaultReactionActive);
        self.set_state(DriveState::Fault);
        self.latched_torque = 0;
        if was_on {
            self.events.push(NodeEvent::TorqueOff {
                cause,
                code,
                deadline_ns: None,
            });
        }
        self.pending_emcy = Some(code);
    }

    /// The drive's watchdogs at `now_ns`; EMCY and status frames go to `out`.
    pub fn check(&mut self, now_ns: u64, out: &mut Vec<CanFrame>) {
        if self.faults.silent {
            return;
        }
        if self.heartbeat_period_ns > 0 && now_ns >= self.next_heartbeat_ns {
            self.next_heartbeat_ns = now_ns + self.heartbeat_period_ns;
            out.push(CanFrame::new(cob::heartbeat(self.node), &[self.nmt as u8]).expect("1 byte"));
        }
        let checks: [(&mut Monitor, u16, &'static str); 3] = [
            (
                &mut self.master_heartbeat,
                emcy::HEARTBEAT_LOST,
                "master heartbeat lost",
            ),
            (&mut self.sync, emcy::SYNC_TIMEOUT, "SYNC timeout"),
            (&mut self.rpdo, emcy::RPDO_TIMEOUT, "RPDO timeout"),
        ];
        let mut expired = None;
        for (m, code, cause) in checks {
            if let Some(deadline) = m.deadline() {
                if now_ns > deadline {
                    // Reported once; it watches again from the next frame.
                    m.last_ns = None;
                    expired.get_or_insert((code, cause, deadline));
                }
            }
        }
        if let Some((code, cause, deadline)) = expired {
            self.communication_lost(code, cause, deadline);
        }
        if let Some(code) = self.pending_emcy.take() {
            out.push(
                CanFrame::new(cob::emcy(self.node), &emcy::payload(code, 0x11)).expect("8 bytes"),
            );
        }
        self.status_pdo(out);
    }

    /// 0x6007: disable voltage (2) or quick stop (3), the error latched.
    fn communication_lost(&mut self, code: u16, cause: &'static str, deadline_ns: u64) {
        let was_on = self.state.torque_on();
        self.error_code = code;
        self.latched_error = true;
        self.latched_torque = 0;
        self.pending_emcy = Some(code);
        let option = i16::from_le_bytes(self.od_2(object::ABORT_CONNECTION_OPTION));
        if was_on {
            if option == 3 && self.state == DriveState::OperationEnabled {
                self.set_state(DriveState::QuickStopActive);
            }
            self.set_state(DriveState::SwitchOnDisabled);
            self.events.push(NodeEvent::TorqueOff {
                cause,
                code,
                deadline_ns: Some(deadline_ns),
            });
        } else if matches!(
            self.state,
            DriveState::ReadyToSwitchOn | DriveState::SwitchedOn
        ) {
            self.set_state(DriveState::SwitchOnDisabled);
        }
    }

    /// The next time [`DriveNode::check`] has something to do.
    pub fn next_deadline(&self) -> Option<u64> {
        let hb = (self.heartbeat_period_ns > 0).then_some(self.next_heartbeat_ns);
        [
            hb,
            self.master_heartbeat.deadline(),
            self.sync.deadline(),
            self.rpdo.deadline(),
        ]
        .into_iter()
        .flatten()
        .min()
        .map(|t| t + 1)
    }
}

impl ObjectDictionary for DriveNode {
    fn read(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, AbortCode> {
        if self.faults.sdo_abort == Some(index) {
            return Err(AbortCode::VALUE_RANGE);
        }
        Ok(match (index, sub) {
            (object::DEVICE_TYPE, 0) => {
                let t = self
                    .faults
                    .device_type
                    .unwrap_or(0x0002_0000 | DEVICE_PROFILE_402);
                bytes(t.to_le_bytes())
            }
            (object::ERROR_REGISTER, 0) => vec![if self.error_code != 0 { 0x11 } else { 0 }],
            (0x1008, 0) => b"rehab drive simulator".to_vec(),
            (object::IDENTITY, 0) => vec![4],
            (object::IDENTITY, 1) => bytes(0x0000_0DEFu32.to_le_bytes()),
            (object::IDENTITY, 2) => bytes(0x0000_0402u32.to_le_bytes()),
            (object::IDENTITY, 3 | 4) => bytes(1u32.to_le_bytes()),
            (object::STATUSWORD, 0) => bytes(self.statusword().to_le_bytes()),
            (object::CONTROLWORD, 0) => bytes(self.prev_controlword.to_le_bytes()),
            (object::ERROR_CODE, 0) => bytes(self.error_code.to_le_bytes()),
            (object::POSITION_ACTUAL, 0) => bytes(self.position_counts.to_le_bytes()),
            (object::VELOCITY_ACTUAL, 0) => bytes(self.velocity_counts_per_s.to_le_bytes()),
            (object::TARGET_TORQUE, 0) => bytes(self.target_torque.to_le_bytes()),
            (object::MODES_OF_OPERATION_DISPLAY, 0) => self
                .od
                .get(&(object::MODES_OF_OPERATION, 0))
                .cloned()
                .unwrap_or(vec![0]),
            (object::HEARTBEAT_CONSUMER, 1) if self.faults.refuses_watchdog => {
                bytes(0u32.to_le_bytes())
            }
            key => return self.od.get(&key).cloned().ok_or(AbortCode::NO_OBJECT),
        })
    }

    fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode> {
        if self.faults.sdo_abort == Some(index) {
            return Err(AbortCode::VALUE_RANGE);
        }
        let u = |n: usize| -> Result<u64, AbortCode> {
            if data.len() != n {
                return Err(AbortCode::LENGTH_MISMATCH);
            }
            let mut b = [0u8; 8];
            b[..n].copy_from_slice(data);
            Ok(u64::from_le_bytes(b))
        };
        match (index, sub) {
            (
                object::DEVICE_TYPE
                | object::STATUSWORD
                | object::POSITION_ACTUAL
                | object::VELOCITY_ACTUAL
                | object::ERROR_CODE
                | object::MODES_OF_OPERATION_DISPLAY
                | object::IDENTITY,
                _,
            ) => return Err(AbortCode::READ_ONLY),
            (object::CONTROLWORD, 0) => {
                self.on_controlword(u(2)? as u16);
                return Ok(());
            }
            (object::TARGET_TORQUE, 0) => {
                self.target_torque = u(2)? as u16 as i16;
                return Ok(());
            }
            (object::MODES_OF_OPERATION, 0) if u(1)? as i8 != MODE_CST => {
                return Err(AbortCode::VALUE_RANGE)
            }
            (object::HEARTBEAT_CONSUMER, 1) => {
                let v = u(4)? as u32;
                self.consumer_node = (v >> 16) as u8 & 0x7F;
                self.master_heartbeat = Monitor {
                    timeout_ns: (v & 0xFFFF) as u64 * 1_000_000,
                    last_ns: None,
                };
            }
            (object::HEARTBEAT_PRODUCER_MS, 0) => self.heartbeat_period_ns = u(2)? * 1_000_000,
            (object::SYNC_PERIOD_US, 0) => {
                let period_ns = u(4)? * 1000;
                self.sync = Monitor {
                    timeout_ns: period_ns * self.sync_timeout_periods as u64,
                    last_ns: None,
                };
            }
            (object::RPDO1_COMMUNICATION, 5) => {
                self.rpdo = Monitor {
                    timeout_ns: u(2)? * 1_000_000,
                    last_ns: None,
                }
            }
            (object::ABORT_CONNECTION_OPTION, 0) if !matches!(u(2)? as i16, 0..=3) => {
                return Err(AbortCode::VALUE_RANGE)
            }
            (object::MODES_OF_OPERATION, 0) | (object::ABORT_CONNECTION_OPTION, 0) => {}
            (object::MAX_TORQUE, 0) | (object::SOFTWARE_POSITION_LIMIT, 1 | 2) => {}
            (0x1400 | 0x1800 | 0x1801 | 0x1600 | 0x1A00 | 0x1A01, _) => {}
            _ => return Err(AbortCode::NO_OBJECT),
        }
        self.od.insert((index, sub), data.to_vec());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rehab_cia402::state::controlword as cw;

    const MS: u64 = 1_000_000;

    /// A drive booted, its watchdogs armed as the master arms them (consumer of node 127 at
    /// 15 ms, SYNC period 1 ms × 20, RPDO deadline 18 ms), then operational and enabled.
    fn enabled_drive() -> DriveNode {
        let mut d = DriveNode::new(1, NodeFaults::default(), 20);
        let mut out = Vec::new();
        d.boot(0, &mut out);
        assert_eq!(out[0].id(), 0x701, "the boot-up message");
        d.write(
            object::HEARTBEAT_CONSUMER,
            1,
            &(127u32 << 16 | 15).to_le_bytes(),
        )
        .unwrap();
        d.write(object::SYNC_PERIOD_US, 0, &1000u32.to_le_bytes())
            .unwrap();
        d.write(object::RPDO1_COMMUNICATION, 5, &18u16.to_le_bytes())
            .unwrap();
        d.write(object::ABORT_CONNECTION_OPTION, 0, &2i16.to_le_bytes())
            .unwrap();
        d.on_frame(&CanFrame::new(0x000, &[0x01, 0]).unwrap(), 0, &mut out);
        for c in [cw::SHUTDOWN, cw::SWITCH_ON, cw::ENABLE_OPERATION] {
            d.write(object::CONTROLWORD, 0, &c.to_le_bytes()).unwrap();
        }
        assert_eq!(d.state, DriveState::OperationEnabled);
        d.events.clear();
        d
    }

    fn torque_off(d: &DriveNode) -> Option<(&'static str, u16, Option<u64>)> {
        d.events.iter().find_map(|e| match e {
            NodeEvent::TorqueOff {
                cause,
                code,
                deadline_ns,
            } => Some((*cause, *code, *deadline_ns)),
            _ => None,
        })
    }

    fn feed(d: &mut DriveNode, at: u64, out: &mut Vec<CanFrame>) {
        for f in [
            CanFrame::new(0x77F, &[0x05]).unwrap(),
            CanFrame::new(0x201, &pdo::rpdo1(cw::ENABLE_OPERATION, 100)).unwrap(),
            CanFrame::new(0x080, &[]).unwrap(),
        ] {
            d.on_frame(&f, at, out);
        }
    }

    #[test]
    fn the_masters_heartbeat_lost_takes_the_torque_off_at_the_consumer_time() {
        let mut d = enabled_drive();
        let mut out = Vec::new();
        feed(&mut d, 10 * MS, &mut out);
        assert_eq!(d.latched_torque, 100);
        // SYNC and RPDO keep coming; only the heartbeat stops.
        for t in 11..=25 {
            d.on_frame(
                &CanFrame::new(0x201, &pdo::rpdo1(cw::ENABLE_OPERATION, 100)).unwrap(),
                t * MS,
                &mut out,
            );
            d.on_frame(&CanFrame::new(0x080, &[]).unwrap(), t * MS, &mut out);
            d.check(t * MS, &mut out);
        }
        assert_eq!(torque_off(&d), None, "not before 15 ms of silence");
        out.clear();
        d.check(25 * MS + 1, &mut out);
        assert_eq!(
            torque_off(&d),
            Some(("master heartbeat lost", 0x8130, Some(25 * MS)))
        );
        assert_eq!(
            d.state,
            DriveState::SwitchOnDisabled,
            "0x6007 = 2: disable voltage"
        );
        assert!(
            out.iter()
                .any(|f| f.id() == 0x081 && f.data()[..2] == [0x30, 0x81]),
            "EMCY 0x8130: {out:?}"
        );
        // The torque is off at the next SYNC, and the drive stays disabled until a fault reset.
        d.on_frame(&CanFrame::new(0x080, &[]).unwrap(), 26 * MS, &mut out);
        assert_eq!(d.latched_torque, 0);
        d.write(object::CONTROLWORD, 0, &cw::SHUTDOWN.to_le_bytes())
            .unwrap();
        assert_eq!(
            d.state,
            DriveState::SwitchOnDisabled,
            "latched until a fault reset"
        );
        d.write(object::CONTROLWORD, 0, &cw::FAULT_RESET.to_le_bytes())
            .unwrap();
        d.write(object::CONTROLWORD, 0, &cw::SHUTDOWN.to_le_bytes())
            .unwrap();
        assert_eq!(d.state, DriveState::ReadyToSwitchOn);
    }

    #[test]
    fn a_sync_timeout_and_an_rpdo_timeout_are_their_own_emcy() {
        let mut d = enabled_drive();
        let mut out = Vec::new();
        feed(&mut d, 0, &mut out);
        // Heartbeats go on, SYNC and RPDO stop: the RPDO deadline (18 ms) comes before the SYNC
        // watchdog (20 periods).
        for t in 1..=18 {
            d.on_frame(&CanFrame::new(0x77F, &[0x05]).unwrap(), t * MS, &mut out);
            d.check(t * MS, &mut out);
        }
        assert_eq!(torque_off(&d), None);
        d.on_frame(
            &CanFrame::new(0x77F, &[0x05]).unwrap(),
            18 * MS + 1,
            &mut out,
        );
        d.check(18 * MS + 1, &mut out);
        assert_eq!(
            torque_off(&d),
            Some(("RPDO timeout", 0x8250, Some(18 * MS)))
        );
        let mut d = enabled_drive();
        d.write(object::RPDO1_COMMUNICATION, 5, &0u16.to_le_bytes())
            .unwrap();
        feed(&mut d, 0, &mut out);
        for t in 1..=21 {
            d.on_frame(&CanFrame::new(0x77F, &[0x05]).unwrap(), t * MS, &mut out);
            d.check(t * MS, &mut out);
        }
        assert_eq!(
            torque_off(&d),
            Some(("SYNC timeout", 0x8100, Some(20 * MS)))
        );
    }

    #[test]
    fn the_target_torque_is_latched_on_sync_and_halt_holds() {
        let mut d = enabled_drive();
        let mut out = Vec::new();
        d.on_frame(
            &CanFrame::new(0x201, &pdo::rpdo1(cw::ENABLE_OPERATION, 250)).unwrap(),
            0,
            &mut out,
        );
        assert_eq!(d.latched_torque, 0, "nothing before SYNC");
        d.on_frame(&CanFrame::new(0x080, &[]).unwrap(), 0, &mut out);
        assert_eq!(d.latched_torque, 250);
        d.on_frame(
            &CanFrame::new(0x201, &pdo::rpdo1(cw::ENABLE_OPERATION | cw::HALT, 250)).unwrap(),
            1,
            &mut out,
        );
        d.on_frame(&CanFrame::new(0x080, &[]).unwrap(), 1, &mut out);
        assert!(d.halt);
        assert_eq!(d.latched_torque, 0, "halted: no torque");
        // Above 0x6072 the drive clips.
        d.write(object::MAX_TORQUE, 0, &200u16.to_le_bytes())
            .unwrap();
        d.on_frame(
            &CanFrame::new(0x201, &pdo::rpdo1(cw::ENABLE_OPERATION, -900)).unwrap(),
            2,
            &mut out,
        );
        d.on_frame(&CanFrame::new(0x080, &[]).unwrap(), 2, &mut out);
        assert_eq!(d.latched_torque, -200);
    }
}
