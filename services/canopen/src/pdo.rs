//! The process data of a CiA 402 drive in cyclic synchronous torque (CST), as this master maps
//! it (CiA 301 §7.2.2: disable, set the type, clear, map, count, enable — by SDO, in
//! pre-operational):
//!
//! - RPDO1 (master → drive, applied at the next SYNC): controlword 0x6040 + target torque
//!   0x6071 — 4 bytes;
//! - TPDO1 (drive → master, on every SYNC): position actual 0x6064 + velocity actual 0x606C —
//!   8 bytes;
//! - TPDO2 (drive → master, on change): statusword 0x6041 + error code 0x603F — 4 bytes.

use crate::cia402::object;
use crate::cob;

/// One SDO write of the configuration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SdoWrite {
    /// The object's index.
    pub index: u16,
    /// Its sub-index.
    pub sub: u8,
    /// The value, little-endian, of the object's size.
    pub data: Vec<u8>,
}

fn w(index: u16, sub: u8, data: &[u8]) -> SdoWrite {
    SdoWrite {
        index,
        sub,
        data: data.to_vec(),
    }
}

/// A mapping entry: index, sub-index and length in bits, as 0x16xx/0x1Axx hold them.
pub fn mapping_entry(index: u16, sub: u8, bits: u8) -> u32 {
    (index as u32) << 16 | (sub as u32) << 8 | bits as u32
}

/// CiA 301: bit 31 of a PDO's COB-ID entry says "PDO not valid".
const PDO_INVALID: u32 = 0x8000_0000;

fn pdo_writes(
    communication: u16,
    mapping: u16,
    cob_id: u16,
    transmission_type: u8,
    entries: &[u32],
) -> Vec<SdoWrite> {
    let mut v = vec![
        w(
            communication,
            1,
            &(PDO_INVALID | cob_id as u32).to_le_bytes(),
        ),
        w(communication, 2, &[transmission_type]),
        w(mapping, 0, &[0]),
    ];
    for (i, e) in entries.iter().enumerate() {
        v.push(w(mapping, i as u8 + 1, &e.to_le_bytes()));
    }
    v.push(w(mapping, 0, &[entries.len() as u8]));
    v
}

/// Every SDO write that maps the three PDOs of `node`; `rpdo_timeout_ms` (0: none) is RPDO1's
/// deadline (0x1400 sub 5), the drive's own check that commands keep coming.
pub fn configuration(node: u8, rpdo_timeout_ms: u16) -> Vec<SdoWrite> {
    let mut v = pdo_writes(
        object::RPDO1_COMMUNICATION,
        object::RPDO1_MAPPING,
        cob::rpdo(1, node),
        1,
        &[
            mapping_entry(object::CONTROLWORD, 0, 16),
            mapping_entry(object::TARGET_TORQUE, 0, 16),
        ],
    );
    v.push(w(
        object::RPDO1_COMMUNICATION,
        5,
        &rpdo_timeout_ms.to_le_bytes(),
    ));
    v.extend(pdo_writes(
        object::TPDO1_COMMUNICATION,
        object::TPDO1_MAPPING,
        cob::tpdo(1, node),
        1,
        &[
            mapping_entry(object::POSITION_ACTUAL, 0, 32),
            mapping_entry(object::VELOCITY_ACTUAL, 0, 32),
        ],
    ));
    v.extend(pdo_writes(
        object::TPDO2_COMMUNICATION,
        object::TPDO2_MAPPING,
        cob::tpdo(2, node),
        255,
        &[
            mapping_entry(object::STATUSWORD, 0, 16),
            mapping_entry(object::ERROR_CODE, 0, 16),
        ],
    ));
    // Last: the three PDOs valid.
    for (comm, id) in [
        (object::RPDO1_COMMUNICATION, cob::rpdo(1, node)),
        (object::TPDO1_COMMUNICATION, cob::tpdo(1, node)),
        (object::TPDO2_COMMUNICATION, cob::tpdo(2, node)),
    ] {
        v.push(w(comm, 1, &(id as u32).to_le_bytes()));
    }
    v
}

/// RPDO1's payload.
pub fn rpdo1(controlword: u16, target_torque_permille: i16) -> [u8; 4] {
    let c = controlword.to_le_bytes();
    let t = target_torque_permille.to_le_bytes();
    [c[0], c[1], t[0], t[1]]
}

/// RPDO1's payload back to (controlword, target torque ‰); `None` for a wrong length.
pub fn parse_rpdo1(d: &[u8]) -> Option<(u16, i16)> {
    (d.len() == 4).then(|| {
        (
            u16::from_le_bytes([d[0], d[1]]),
            i16::from_le_bytes([d[2], d[3]]),
        )
    })
}

/// TPDO1's payload: position (counts) and velocity (counts/s).
pub fn tpdo1(position: i32, velocity: i32) -> [u8; 8] {
    let mut b = [0u8; 8];
    b[..4].copy_from_slice(&position.to_le_bytes());
    b[4..].copy_from_slice(&velocity.to_le_bytes());
    b
}

/// TPDO1's payload back to (position counts, velocity counts/s); `None` for a wrong length.
pub fn parse_tpdo1(d: &[u8]) -> Option<(i32, i32)> {
    (d.len() == 8).then(|| {
        (
            i32::from_le_bytes([d[0], d[1], d[2], d[3]]),
            i32::from_le_bytes([d[4], d[5], d[6], d[7]]),
        )
    })
}

/// TPDO2's payload: statusword and error code.
pub fn tpdo2(statusword: u16, error_code: u16) -> [u8; 4] {
    let s = statusword.to_le_bytes();
    let e = error_code.to_le_bytes();
    [s[0], s[1], e[0], e[1]]
}

/// TPDO2's payload back to (statusword, error code); `None` for a wrong length.
pub fn parse_tpdo2(d: &[u8]) -> Option<(u16, u16)> {
    (d.len() == 4).then(|| {
        (
            u16::from_le_bytes([d[0], d[1]]),
            u16::from_le_bytes([d[2], d[3]]),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mapping_bytes_are_the_standard_ones() {
        assert_eq!(mapping_entry(0x6040, 0, 16), 0x6040_0010);
        assert_eq!(mapping_entry(0x6064, 0, 32), 0x6064_0020);
        let c = configuration(2, 15);
        // RPDO1 disabled first: COB-ID 0x202 with bit 31 set.
        assert_eq!(c[0], w(0x1400, 1, &[0x02, 0x02, 0x00, 0x80]));
        assert_eq!(c[1], w(0x1400, 2, &[1]));
        assert_eq!(c[2], w(0x1600, 0, &[0]));
        assert_eq!(c[3], w(0x1600, 1, &[0x10, 0x00, 0x40, 0x60]));
        assert_eq!(c[4], w(0x1600, 2, &[0x10, 0x00, 0x71, 0x60]));
        assert_eq!(c[5], w(0x1600, 0, &[2]));
        assert_eq!(c[6], w(0x1400, 5, &[15, 0]));
        assert!(c.contains(&w(0x1A00, 1, &[0x20, 0x00, 0x64, 0x60])));
        assert!(c.contains(&w(0x1A00, 2, &[0x20, 0x00, 0x6C, 0x60])));
        assert!(c.contains(&w(0x1801, 2, &[255])));
        assert!(c.contains(&w(0x1A01, 2, &[0x10, 0x00, 0x3F, 0x60])));
        // And enabled last, in order.
        let n = c.len();
        assert_eq!(c[n - 3], w(0x1400, 1, &[0x02, 0x02, 0, 0]));
        assert_eq!(c[n - 2], w(0x1800, 1, &[0x82, 0x01, 0, 0]));
        assert_eq!(c[n - 1], w(0x1801, 1, &[0x82, 0x02, 0, 0]));
    }

    #[test]
    fn payloads_round_trip_and_refuse_other_lengths() {
        assert_eq!(rpdo1(0x000F, -800), [0x0F, 0x00, 0xE0, 0xFC]);
        assert_eq!(parse_rpdo1(&rpdo1(0x010F, 123)), Some((0x010F, 123)));
        assert_eq!(parse_tpdo1(&tpdo1(-5, 70_000)), Some((-5, 70_000)));
        assert_eq!(parse_tpdo2(&tpdo2(0x0237, 0x8130)), Some((0x0237, 0x8130)));
        assert_eq!(parse_tpdo1(&[0; 7]), None);
        assert_eq!(parse_rpdo1(&[0; 5]), None);
        assert_eq!(parse_tpdo2(&[]), None);
    }
}
