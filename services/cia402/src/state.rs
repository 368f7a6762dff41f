//! The CiA 402 drive state machine (IEC 61800-7-201 §6.2, "power drive system" FSA): the
//! states as the statusword shows them, the commands as the controlword carries them, and
//! the transition table. The master reads the statusword against [`DriveState::from_statusword`];
//! the drive simulator steps [`transition`].

use std::fmt;

/// Objects of the CiA 402 profile and CiA 301 communication area the master uses.
pub mod object {
    /// 0x1000, the device type (CiA 301).
    pub const DEVICE_TYPE: u16 = 0x1000;
    /// 0x1001, the error register (CiA 301).
    pub const ERROR_REGISTER: u16 = 0x1001;
    /// 0x1006, the communication cycle period, µs (the SYNC period).
    pub const SYNC_PERIOD_US: u16 = 0x1006;
    /// 0x1016, the consumer heartbeat time: the drive's watchdog on the master's heartbeat.
    pub const HEARTBEAT_CONSUMER: u16 = 0x1016;
    /// 0x1017, the producer heartbeat time, ms.
    pub const HEARTBEAT_PRODUCER_MS: u16 = 0x1017;
    /// 0x1018, the identity object (vendor id, product code, revision, serial).
    pub const IDENTITY: u16 = 0x1018;
    /// 0x1400, RPDO1's communication parameters.
    pub const RPDO1_COMMUNICATION: u16 = 0x1400;
    /// 0x1600, RPDO1's mapping.
    pub const RPDO1_MAPPING: u16 = 0x1600;
    /// 0x1800, TPDO1's communication parameters.
    pub const TPDO1_COMMUNICATION: u16 = 0x1800;
    /// 0x1801, TPDO2's communication parameters.
    pub const TPDO2_COMMUNICATION: u16 = 0x1801;
    /// 0x1A00, TPDO1's mapping.
    pub const TPDO1_MAPPING: u16 = 0x1A00;
    /// 0x1A01, TPDO2's mapping.
    pub const TPDO2_MAPPING: u16 = 0x1A01;
    /// 0x603F, the error code (CiA 402).
    pub const ERROR_CODE: u16 = 0x603F;
    /// 0x6040, the controlword.
    pub const CONTROLWORD: u16 = 0x6040;
    /// 0x6041, the statusword.
    pub const STATUSWORD: u16 = 0x6041;
    /// 0x6007, the abort connection option code: the drive's reaction to a lost master.
    pub const ABORT_CONNECTION_OPTION: u16 = 0x6007;
    /// 0x6060, the modes of operation.
    pub const MODES_OF_OPERATION: u16 = 0x6060;
    /// 0x6061, the modes of operation display.
    pub const MODES_OF_OPERATION_DISPLAY: u16 = 0x6061;
    /// 0x6064, the position actual value, counts.
    pub const POSITION_ACTUAL: u16 = 0x6064;
    /// 0x606C, the velocity actual value, counts/s.
    pub const VELOCITY_ACTUAL: u16 = 0x606C;
    /// 0x6071, the target torque, ‰ of rated torque.
    pub const TARGET_TORQUE: u16 = 0x6071;
    /// 0x6072, the max torque, ‰ of rated torque.
    pub const MAX_TORQUE: u16 = 0x6072;
    /// 0x6076, the motor rated torque, mN·m.
    pub const RATED_TORQUE: u16 = 0x6076;
    /// 0x607D, the software position limit (sub 1 min, sub 2 max), counts.
    pub const SOFTWARE_POSITION_LIMIT: u16 = 0x607D;
}

/// The device type 0x1000 of a servo drive: device profile 402 in its low 16 bits.
pub const DEVICE_PROFILE_402: u32 = 0x0192;
/// Cyclic synchronous torque mode (0x6060 = 10).
pub const MODE_CST: i8 = 10;

/// Controlword bits and commands (the "device control commands" table).
pub mod controlword {
    /// Shutdown: to ready to switch on.
    pub const SHUTDOWN: u16 = 0x0006;
    /// Switch on: to switched on.
    pub const SWITCH_ON: u16 = 0x0007;
    /// Enable operation: to operation enabled.
    pub const ENABLE_OPERATION: u16 = 0x000F;
    /// Disable voltage: to switch on disabled.
    pub const DISABLE_VOLTAGE: u16 = 0x0000;
    /// Quick stop: to quick stop active (from operation enabled).
    pub const QUICK_STOP: u16 = 0x0002;
    /// Disable operation: from operation enabled back to switched on.
    pub const DISABLE_OPERATION: u16 = 0x0007;
    /// Fault reset (bit 7, on its rising edge): from fault to switch on disabled.
    pub const FAULT_RESET: u16 = 0x0080;
    /// Bit 8: halt (the drive holds, by its halt option code).
    pub const HALT: u16 = 0x0100;
}

/// A command decoded from a controlword (bit 7 edge-triggered).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// Shutdown (controlword xxxx.x110).
    Shutdown,
    /// Switch on, or disable operation (xxxx.0111): the state tells which.
    SwitchOn,
    /// Enable operation (xxxx.1111).
    EnableOperation,
    /// Disable voltage (xxxx.xx0x).
    DisableVoltage,
    /// Quick stop (xxxx.x01x).
    QuickStop,
    /// Fault reset (bit 7's rising edge).
    FaultReset,
}

impl Command {
    /// Decodes `cw` (the previous controlword `prev` tells a fault reset's rising edge).
    pub fn decode(cw: u16, prev: u16) -> Option<Command> {
        if cw & 0x80 != 0 && prev & 0x80 == 0 {
            return Some(Command::FaultReset);
        }
        if cw & 0x80 != 0 {
            return None;
        }
        let low = cw & 0x0F;
        Some(if low & 0x02 == 0 {
            Command::DisableVoltage
        } else if low & 0x04 == 0 {
            Command::QuickStop
        } else if low & 0x07 == 0x06 {
            Command::Shutdown
        } else if low == 0x07 {
            // Switch on and disable operation are one command: the state says which.
            Command::SwitchOn
        } else {
            Command::EnableOperation
        })
    }
}

/// The FSA's states.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveState {
    /// Not ready to switch on: the drive initialising.
    NotReadyToSwitchOn,
    /// Switch on disabled: no power to the motor, waiting for shutdown.
    SwitchOnDisabled,
    /// Ready to switch on.
    ReadyToSwitchOn,
    /// Switched on: the power stage on, no torque.
    SwitchedOn,
    /// Operation enabled: the drive follows its set points (the only state that applies torque).
    OperationEnabled,
    /// Quick stop active: the drive decelerates by its quick stop option code.
    QuickStopActive,
    /// Fault reaction active: the drive reacting to a fault.
    FaultReactionActive,
    /// Fault: latched until a fault reset.
    Fault,
}

impl DriveState {
    /// The state a statusword shows (the masks and patterns of the profile); `None`: none.
    pub fn from_statusword(sw: u16) -> Option<DriveState> {
        Some(match (sw & 0x4F, sw & 0x6F) {
            (0x00, _) => DriveState::NotReadyToSwitchOn,
            (0x40, _) => DriveState::SwitchOnDisabled,
            (0x0F, _) => DriveState::FaultReactionActive,
            (0x08, _) => DriveState::Fault,
            (_, 0x21) => DriveState::ReadyToSwitchOn,
            (_, 0x23) => DriveState::SwitchedOn,
            (_, 0x27) => DriveState::OperationEnabled,
            (_, 0x07) => DriveState::QuickStopActive,
            _ => return None,
        })
    }

    /// The statusword a drive in this state sends: the state's pattern, plus remote (bit 9)
    /// and voltage enabled (bit 4) where power is on.
    pub fn statusword(self) -> u16 {
        let remote = 0x0200;
        remote
            | match self {
                DriveState::NotReadyToSwitchOn => 0x0000,
                DriveState::SwitchOnDisabled => 0x0040,
                DriveState::ReadyToSwitchOn => 0x0031,
                DriveState::SwitchedOn => 0x0033,
                DriveState::OperationEnabled => 0x0037,
                DriveState::QuickStopActive => 0x0017,
                DriveState::FaultReactionActive => 0x001F,
                DriveState::Fault => 0x0018,
            }
    }

    /// Whether the drive produces torque in this state.
    pub fn torque_on(self) -> bool {
        matches!(
            self,
            DriveState::OperationEnabled
                | DriveState::QuickStopActive
                | DriveState::FaultReactionActive
        )
    }
}

impl fmt::Display for DriveState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DriveState::NotReadyToSwitchOn => "not ready to switch on",
            DriveState::SwitchOnDisabled => "switch on disabled",
            DriveState::ReadyToSwitchOn => "ready to switch on",
            DriveState::SwitchedOn => "switched on",
            DriveState::OperationEnabled => "operation enabled",
            DriveState::QuickStopActive => "quick stop active",
            DriveState::FaultReactionActive => "fault reaction active",
            DriveState::Fault => "fault",
        })
    }
}

/// A statusword in words: its value and the state it shows.
pub fn describe_statusword(sw: u16) -> String {
    match DriveState::from_statusword(sw) {
        Some(s) => format!("statusword 0x{sw:04X} ({s})"),
        None => format!("statusword 0x{sw:04X} (no CiA 402 state)"),
    }
}

/// The transition a command causes from a state (the FSA's transitions 2–12, 15, 16); `None`:
/// the command does nothing there. Transitions 0, 1, 13 and 14 are the drive's own (start-up,
/// a fault, the fault reaction's end).
pub fn transition(state: DriveState, command: Command) -> Option<(u8, DriveState)> {
    use Command as C;
    use DriveState as S;
    Some(match (state, command) {
        (S::SwitchOnDisabled, C::Shutdown) => (2, S::ReadyToSwitchOn),
        (S::ReadyToSwitchOn, C::SwitchOn) => (3, S::SwitchedOn),
        (S::SwitchedOn, C::EnableOperation) => (4, S::OperationEnabled),
        (S::OperationEnabled, C::SwitchOn) => (5, S::SwitchedOn),
        (S::SwitchedOn, C::Shutdown) => (6, S::ReadyToSwitchOn),
        (S::ReadyToSwitchOn, C::QuickStop | C::DisableVoltage) => (7, S::SwitchOnDisabled),
        (S::OperationEnabled, C::Shutdown) => (8, S::ReadyToSwitchOn),
        (S::OperationEnabled, C::DisableVoltage) => (9, S::SwitchOnDisabled),
        (S::SwitchedOn, C::DisableVoltage | C::QuickStop) => (10, S::SwitchOnDisabled),
        (S::OperationEnabled, C::QuickStop) => (11, S::QuickStopActive),
        (S::QuickStopActive, C::DisableVoltage) => (12, S::SwitchOnDisabled),
        (S::Fault, C::FaultReset) => (15, S::SwitchOnDisabled),
        (S::QuickStopActive, C::EnableOperation) => (16, S::OperationEnabled),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use DriveState as S;

    const ALL: [DriveState; 8] = [
        S::NotReadyToSwitchOn,
        S::SwitchOnDisabled,
        S::ReadyToSwitchOn,
        S::SwitchedOn,
        S::OperationEnabled,
        S::QuickStopActive,
        S::FaultReactionActive,
        S::Fault,
    ];

    #[test]
    fn every_state_reads_back_from_its_statusword() {
        for s in ALL {
            assert_eq!(DriveState::from_statusword(s.statusword()), Some(s), "{s}");
            // Warning, target reached and manufacturer bits do not change the state.
            assert_eq!(
                DriveState::from_statusword(s.statusword() | 0xFC80),
                Some(s)
            );
        }
        // The profile's own examples.
        assert_eq!(
            DriveState::from_statusword(0x0237),
            Some(S::OperationEnabled)
        );
        assert_eq!(
            DriveState::from_statusword(0x0250),
            Some(S::SwitchOnDisabled)
        );
        assert_eq!(DriveState::from_statusword(0x0218), Some(S::Fault));
        assert_eq!(DriveState::from_statusword(0x0001), None);
        assert!(describe_statusword(0x0218).contains("fault"));
    }

    #[test]
    fn controlwords_decode_as_the_command_table() {
        use controlword::*;
        assert_eq!(Command::decode(SHUTDOWN, 0), Some(Command::Shutdown));
        assert_eq!(Command::decode(SWITCH_ON, 0), Some(Command::SwitchOn));
        assert_eq!(
            Command::decode(ENABLE_OPERATION, 0),
            Some(Command::EnableOperation)
        );
        assert_eq!(
            Command::decode(ENABLE_OPERATION | HALT, 0),
            Some(Command::EnableOperation)
        );
        assert_eq!(
            Command::decode(DISABLE_VOLTAGE, 0),
            Some(Command::DisableVoltage)
        );
        assert_eq!(Command::decode(QUICK_STOP, 0), Some(Command::QuickStop));
        assert_eq!(Command::decode(FAULT_RESET, 0), Some(Command::FaultReset));
        // Only the rising edge resets.
        assert_eq!(Command::decode(FAULT_RESET, FAULT_RESET), None);
    }

    /// The profile's transition table, row by row: (from, command, number, to).
    #[test]
    fn the_transition_table() {
        use Command as C;
        let table = [
            (S::SwitchOnDisabled, C::Shutdown, 2, S::ReadyToSwitchOn),
            (S::ReadyToSwitchOn, C::SwitchOn, 3, S::SwitchedOn),
            (S::SwitchedOn, C::EnableOperation, 4, S::OperationEnabled),
            (S::OperationEnabled, C::SwitchOn, 5, S::SwitchedOn),
            (S::SwitchedOn, C::Shutdown, 6, S::ReadyToSwitchOn),
            (
                S::ReadyToSwitchOn,
                C::DisableVoltage,
                7,
                S::SwitchOnDisabled,
            ),
            (S::ReadyToSwitchOn, C::QuickStop, 7, S::SwitchOnDisabled),
            (S::OperationEnabled, C::Shutdown, 8, S::ReadyToSwitchOn),
            (
                S::OperationEnabled,
                C::DisableVoltage,
                9,
                S::SwitchOnDisabled,
            ),
            (S::SwitchedOn, C::DisableVoltage, 10, S::SwitchOnDisabled),
            (S::SwitchedOn, C::QuickStop, 10, S::SwitchOnDisabled),
            (S::OperationEnabled, C::QuickStop, 11, S::QuickStopActive),
            (
                S::QuickStopActive,
                C::DisableVoltage,
                12,
                S::SwitchOnDisabled,
            ),
            (S::Fault, C::FaultReset, 15, S::SwitchOnDisabled),
            (
                S::QuickStopActive,
                C::EnableOperation,
                16,
                S::OperationEnabled,
            ),
        ];
        for (from, cmd, n, to) in table {
            assert_eq!(transition(from, cmd), Some((n, to)), "{from} on {cmd:?}");
        }
        // Everything else does nothing: 8 states × 6 commands − the rows above.
        let mut moves = 0;
        for s in ALL {
            for c in [
                C::Shutdown,
                C::SwitchOn,
                C::EnableOperation,
                C::DisableVoltage,
                C::QuickStop,
                C::FaultReset,
            ] {
                moves += transition(s, c).is_some() as usize;
            }
        }
        assert_eq!(moves, table.len());
        // No command skips a state on the way up, nor leaves a fault but a reset.
        assert_eq!(transition(S::SwitchOnDisabled, C::EnableOperation), None);
        assert_eq!(transition(S::Fault, C::Shutdown), None);
    }
}
