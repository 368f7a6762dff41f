//! Emergency error codes (CiA 301 Table 21, CiA 402 §6.3 0x603F), by name.

/// Heartbeat of the master (a consumed heartbeat) lost: CiA 301 "life guard or heartbeat error".
pub const HEARTBEAT_LOST: u16 = 0x8130;
/// Communication error: the drive's SYNC did not come (CANopenNode's SYNC timeout).
pub const SYNC_TIMEOUT: u16 = 0x8100;
/// RPDO timeout (CiA 301: "RPDO timeout").
pub const RPDO_TIMEOUT: u16 = 0x8250;
/// Over-current (motor current beyond its limit).
pub const OVER_CURRENT: u16 = 0x2310;
/// Following error (CiA 402).
pub const FOLLOWING_ERROR: u16 = 0x8611;

/// The class of an EMCY or 0x603F code, in words.
pub fn describe(code: u16) -> &'static str {
    match code {
        0x0000 => "no error (error reset)",
        HEARTBEAT_LOST => "heartbeat of the master lost",
        SYNC_TIMEOUT => "communication: SYNC timeout",
        RPDO_TIMEOUT => "RPDO timeout",
        OVER_CURRENT => "over-current",
        FOLLOWING_ERROR => "following error",
        c => match c & 0xFF00 {
            0x1000 => "generic error",
            0x2000..=0x2F00 => "current",
            0x3000..=0x3F00 => "voltage",
            0x4000..=0x4F00 => "temperature",
            0x5000..=0x5F00 => "device hardware",
            0x6000..=0x6F00 => "device software",
            0x7000..=0x7F00 => "additional modules",
            0x8000..=0x8F00 => "monitoring or communication",
            0x9000 => "external error",
            0xFF00 => "device specific",
            _ => "unclassified",
        },
    }
}

/// An EMCY frame's payload: the code, the error register 0x1001, five manufacturer bytes.
pub fn payload(code: u16, error_register: u8) -> [u8; 8] {
    let c = code.to_le_bytes();
    [c[0], c[1], error_register, 0, 0, 0, 0, 0]
}

#[cfg(test)]
mod tests {
    #[test]
    fn codes_are_named() {
        assert_eq!(super::describe(0x8130), "heartbeat of the master lost");
        assert_eq!(super::describe(0x2311), "current");
        assert_eq!(
            super::payload(0x8250, 0x11),
            [0x50, 0x82, 0x11, 0, 0, 0, 0, 0]
        );
    }
}
