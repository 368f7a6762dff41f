//! CANopen's predefined connection set (CiA 301 §7.3.5): the COB-ID of every service for
//! node `n`, and the NMT commands.

/// NMT node control, master → nodes.
pub const NMT: u16 = 0x000;
/// SYNC, the master's cycle.
pub const SYNC: u16 = 0x080;

/// EMCY (node → all).
pub fn emcy(node: u8) -> u16 {
    0x080 + node as u16
}
/// TPDO1..4 (node → master), `k` in 1..=4.
pub fn tpdo(k: u8, node: u8) -> u16 {
    0x080 + 0x100 * k as u16 + node as u16
}
/// RPDO1..4 (master → node), `k` in 1..=4.
pub fn rpdo(k: u8, node: u8) -> u16 {
    0x100 + 0x100 * k as u16 + node as u16
}
/// SDO server → client (responses).
pub fn sdo_tx(node: u8) -> u16 {
    0x580 + node as u16
}
/// SDO client → server (requests).
pub fn sdo_rx(node: u8) -> u16 {
    0x600 + node as u16
}
/// Heartbeat and boot-up.
pub fn heartbeat(node: u8) -> u16 {
    0x700 + node as u16
}

/// What a received COB-ID is, for node ids 1..=127.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cob {
    /// NMT node control.
    Nmt,
    /// SYNC.
    Sync,
    /// An EMCY of this node.
    Emcy(u8),
    /// TPDO `k` (1–4) of this node: (k, node).
    Tpdo(u8, u8),
    /// RPDO `k` (1–4) of this node: (k, node).
    Rpdo(u8, u8),
    /// An SDO response of this node's server.
    SdoTx(u8),
    /// An SDO request to this node's server.
    SdoRx(u8),
    /// A heartbeat (or boot-up) of this node.
    Heartbeat(u8),
    /// No service of the predefined connection set (or node id 0).
    Unknown,
}

impl Cob {
    /// The service and node of a received COB-ID.
    pub fn of(id: u16) -> Cob {
        let node = (id & 0x7F) as u8;
        if id == NMT {
            return Cob::Nmt;
        }
        if id == SYNC {
            return Cob::Sync;
        }
        if node == 0 {
            return Cob::Unknown;
        }
        match id & 0x780 {
            0x080 => Cob::Emcy(node),
            0x180 => Cob::Tpdo(1, node),
            0x280 => Cob::Tpdo(2, node),
            0x380 => Cob::Tpdo(3, node),
            0x480 => Cob::Tpdo(4, node),
            0x200 => Cob::Rpdo(1, node),
            0x300 => Cob::Rpdo(2, node),
            0x400 => Cob::Rpdo(3, node),
            0x500 => Cob::Rpdo(4, node),
            0x580 => Cob::SdoTx(node),
            0x600 => Cob::SdoRx(node),
            0x700 => Cob::Heartbeat(node),
            _ => Cob::Unknown,
        }
    }
}

/// NMT commands (byte 0 of an NMT frame; byte 1 is the node, 0 for all).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NmtCommand {
    /// Start remote node: to operational.
    Start = 0x01,
    /// Stop remote node: to stopped.
    Stop = 0x02,
    /// Enter pre-operational.
    EnterPreOperational = 0x80,
    /// Reset node: the application and communication reset.
    ResetNode = 0x81,
    /// Reset communication.
    ResetCommunication = 0x82,
}

impl NmtCommand {
    /// The command of an NMT frame's first byte, if any.
    pub fn from_byte(b: u8) -> Option<NmtCommand> {
        Some(match b {
            0x01 => NmtCommand::Start,
            0x02 => NmtCommand::Stop,
            0x80 => NmtCommand::EnterPreOperational,
            0x81 => NmtCommand::ResetNode,
            0x82 => NmtCommand::ResetCommunication,
            _ => return None,
        })
    }
}

/// A node's NMT state as its heartbeat carries it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NmtState {
    /// The boot-up message (sent once, on entering pre-operational).
    BootUp = 0x00,
    /// Stopped: only NMT and heartbeat.
    Stopped = 0x04,
    /// Operational: PDOs run.
    Operational = 0x05,
    /// Pre-operational: SDO, no PDOs.
    PreOperational = 0x7F,
}

impl NmtState {
    /// The state a heartbeat's byte carries (its toggle bit ignored), if any.
    pub fn from_byte(b: u8) -> Option<NmtState> {
        Some(match b & 0x7F {
            0x00 => NmtState::BootUp,
            0x04 => NmtState::Stopped,
            0x05 => NmtState::Operational,
            0x7F => NmtState::PreOperational,
            _ => return None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_predefined_connection_set() {
        assert_eq!(tpdo(1, 1), 0x181);
        assert_eq!(tpdo(2, 2), 0x282);
        assert_eq!(rpdo(1, 1), 0x201);
        assert_eq!(sdo_tx(5), 0x585);
        assert_eq!(sdo_rx(5), 0x605);
        assert_eq!(heartbeat(127), 0x77F);
        assert_eq!(emcy(3), 0x083);
        for (id, cob) in [
            (0x000, Cob::Nmt),
            (0x080, Cob::Sync),
            (0x081, Cob::Emcy(1)),
            (0x181, Cob::Tpdo(1, 1)),
            (0x282, Cob::Tpdo(2, 2)),
            (0x201, Cob::Rpdo(1, 1)),
            (0x581, Cob::SdoTx(1)),
            (0x601, Cob::SdoRx(1)),
            (0x701, Cob::Heartbeat(1)),
            (0x100, Cob::Unknown),
            (0x7E5, Cob::Unknown),
        ] {
            assert_eq!(Cob::of(id), cob, "0x{id:03X}");
        }
    }
}
