//! A classic CAN 2.0A data frame (11-bit identifier, 0–8 data bytes, ISO 11898-1), its time on
//! a wire, its datagram form on the emulated bus, and its line in a candump log (`candump -l`).

use std::fmt;

/// The highest 11-bit identifier.
pub const MAX_STANDARD_ID: u16 = 0x7FF;

/// One data frame. Constructed only through [`CanFrame::new`]: the id fits 11 bits and the
/// length is at most 8.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFrame {
    id: u16,
    len: u8,
    data: [u8; 8],
}

/// Why bytes are not a frame.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The identifier does not fit 11 bits.
    #[error("identifier 0x{0:X} does not fit 11 bits")]
    IdTooLarge(u32),
    /// More than 8 data bytes.
    #[error("{0} data bytes: a classic CAN frame carries at most 8")]
    TooLong(usize),
    /// An emulated-bus datagram of the wrong size.
    #[error("datagram of {0} bytes: a frame's datagram is 16")]
    DatagramSize(usize),
    /// An emulated-bus datagram whose CRC does not match: corrupted on the wire.
    #[error("frame 0x{id:03X} failed its CRC: corrupted on the wire")]
    Crc {
        /// The frame's identifier.
        id: u16,
    },
    /// A candump log line that is not a frame.
    #[error("candump line {line:?}: {rule}")]
    Candump {
        /// The line.
        line: String,
        /// What is wrong with it.
        rule: &'static str,
    },
}

impl CanFrame {
    /// A frame of this identifier and data; the error names what does not fit.
    pub fn new(id: u16, data: &[u8]) -> Result<CanFrame, FrameError> {
        if id > MAX_STANDARD_ID {
            return Err(FrameError::IdTooLarge(id as u32));
        }
        if data.len() > 8 {
            return Err(FrameError::TooLong(data.len()));
        }
        let mut d = [0u8; 8];
        d[..data.len()].copy_from_slice(data);
        Ok(CanFrame {
            id,
            len: data.len() as u8,
            data: d,
        })
    }

    /// The 11-bit identifier (the COB-ID).
    pub fn id(&self) -> u16 {
        self.id
    }

    /// The data bytes (0–8).
    pub fn data(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }

    /// Bits the frame occupies on the wire, worst-case bit stuffing included, plus the
    /// 3-bit interframe space: 44 fixed bits + 8 per data byte + one stuff bit per 4 of the
    /// 34 + 8n stuffable bits. 55 bits empty, 95 with 4 bytes, 135 with 8.
    pub fn bits_on_wire(&self) -> u32 {
        let n = self.len as u32;
        let stuffable = 34 + 8 * n;
        44 + 8 * n + (stuffable - 1) / 4 + 3
    }

    /// The time the frame holds a bus of `bitrate_bps`, ns.
    pub fn wire_time_ns(&self, bitrate_bps: u32) -> u64 {
        self.bits_on_wire() as u64 * 1_000_000_000 / bitrate_bps.max(1) as u64
    }

    /// CAN's CRC-15 (polynomial 0x4599) over the id, the length and the data, as the
    /// emulated bus carries it: a frame corrupted on the wire fails it at the receiver, as a
    /// real controller's CRC check fails and discards it.
    pub fn crc15(&self) -> u16 {
        let mut crc: u16 = 0;
        let id = self.id.to_be_bytes();
        for byte in [id[0], id[1], self.len].iter().chain(self.data()) {
            for bit in (0..8).rev() {
                let next = ((byte >> bit) & 1) as u16 ^ ((crc >> 14) & 1);
                crc = (crc << 1) & 0x7FFF;
                if next != 0 {
                    crc ^= 0x4599;
                }
            }
        }
        crc
    }

    /// The frame as one datagram of the emulated bus: id (u16 LE), length, CRC-15 (u16 LE),
    /// 3 reserved zero bytes, 8 data bytes.
    pub fn to_datagram(&self) -> [u8; 16] {
        let mut b = [0u8; 16];
        b[..2].copy_from_slice(&self.id.to_le_bytes());
        b[2] = self.len;
        b[3..5].copy_from_slice(&self.crc15().to_le_bytes());
        b[8..].copy_from_slice(&self.data);
        b
    }

    /// A frame from its emulated-bus datagram (16 bytes, CRC checked).
    pub fn from_datagram(b: &[u8]) -> Result<CanFrame, FrameError> {
        if b.len() != 16 {
            return Err(FrameError::DatagramSize(b.len()));
        }
        let id = u16::from_le_bytes([b[0], b[1]]);
        let len = b[2] as usize;
        if len > 8 {
            return Err(FrameError::TooLong(len));
        }
        let f = CanFrame::new(id, &b[8..8 + len])?;
        if f.crc15() != u16::from_le_bytes([b[3], b[4]]) {
            return Err(FrameError::Crc { id });
        }
        Ok(f)
    }

    /// The frame's `ID#DATA` as candump writes it (three hex digits, data in upper-case hex).
    pub fn candump_payload(&self) -> String {
        let mut s = format!("{:03X}#", self.id);
        for b in self.data() {
            s.push_str(&format!("{b:02X}"));
        }
        s
    }

    /// One line of a candump log: `(seconds.micros) interface ID#DATA`.
    pub fn candump_line(&self, time_ns: u64, interface: &str) -> String {
        format!(
            "({}.{:06}) {interface} {}",
            time_ns / 1_000_000_000,
            (time_ns % 1_000_000_000) / 1000,
            self.candump_payload()
        )
    }

    /// Parses one candump log line into (time in ns, interface, frame). Remote, extended
    /// and CAN FD frames are refused, named.
    pub fn parse_candump_line(line: &str) -> Result<(u64, String, CanFrame), FrameError> {
        let bad = |rule| FrameError::Candump {
            line: line.chars().take(80).collect(),
            rule,
        };
        let mut parts = line.split_whitespace();
        let (Some(time), Some(interface), Some(frame), None) =
            (parts.next(), parts.next(), parts.next(), parts.next())
        else {
            return Err(bad("expected `(seconds.micros) interface ID#DATA`"));
        };
        let time = time
            .strip_prefix('(')
            .and_then(|t| t.strip_suffix(')'))
            .ok_or(bad("the time is not in parentheses"))?;
        let (secs, micros) = time.split_once('.').ok_or(bad("the time has no '.'"))?;
        let secs: u64 = secs
            .parse()
            .map_err(|_| bad("the seconds are not a number"))?;
        if micros.len() != 6 {
            return Err(bad("the time needs six digits of microseconds"));
        }
        let micros: u64 = micros
            .parse()
            .map_err(|_| bad("the microseconds are not a number"))?;
        let (id, data) = frame
            .split_once('#')
            .ok_or(bad("no '#' between id and data"))?;
        if id.len() != 3 {
            return Err(bad("only 11-bit identifiers (three hex digits) are read"));
        }
        if data.starts_with('R') || data.starts_with('#') {
            return Err(bad("remote and CAN FD frames are not read"));
        }
        let id = u16::from_str_radix(id, 16).map_err(|_| bad("the id is not hex"))?;
        if data.len() % 2 != 0 || data.len() > 16 {
            return Err(bad("the data must be 0 to 8 bytes in hex"));
        }
        let bytes: Result<Vec<u8>, _> = (0..data.len() / 2)
            .map(|i| u8::from_str_radix(&data[2 * i..2 * i + 2], 16))
            .collect();
        let bytes = bytes.map_err(|_| bad("the data is not hex"))?;
        let time_ns = secs
            .checked_mul(1_000_000_000)
            .and_then(|s| s.checked_add(micros * 1000))
            .ok_or(bad("the time is out of range"))?;
        Ok((time_ns, interface.to_string(), CanFrame::new(id, &bytes)?))
    }
}

impl fmt::Display for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.candump_payload())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn wire_bits_match_the_worst_case_of_iso_11898() {
        let f = |n: usize| CanFrame::new(0x181, &[0u8; 8][..n]).unwrap().bits_on_wire();
        assert_eq!(f(0), 55);
        assert_eq!(f(4), 95);
        assert_eq!(f(8), 135);
        let one = CanFrame::new(0x181, &[0; 8]).unwrap();
        assert_eq!(one.wire_time_ns(1_000_000), 135_000);
    }

    #[test]
    fn bad_frames_are_refused_by_name() {
        assert_eq!(
            CanFrame::new(0x800, &[]),
            Err(FrameError::IdTooLarge(0x800))
        );
        assert_eq!(CanFrame::new(1, &[0; 9]), Err(FrameError::TooLong(9)));
        assert!(CanFrame::from_datagram(&[0; 15]).is_err());
        let mut d = [0u8; 16];
        d[2] = 9;
        assert_eq!(CanFrame::from_datagram(&d), Err(FrameError::TooLong(9)));
    }

    #[test]
    fn a_corrupted_datagram_fails_its_crc() {
        let f = CanFrame::new(0x181, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        let mut d = f.to_datagram();
        assert_eq!(CanFrame::from_datagram(&d), Ok(f));
        d[9] ^= 0x10;
        assert_eq!(
            CanFrame::from_datagram(&d),
            Err(FrameError::Crc { id: 0x181 })
        );
        // CRC-15/CAN's check value over "123456789".
        let mut crc: u16 = 0;
        for byte in b"123456789" {
            for bit in (0..8).rev() {
                let next = ((byte >> bit) & 1) as u16 ^ ((crc >> 14) & 1);
                crc = (crc << 1) & 0x7FFF;
                if next != 0 {
                    crc ^= 0x4599;
                }
            }
        }
        assert_eq!(crc, 0x059E);
    }

    #[test]
    fn candump_lines_read_as_candump_writes_them() {
        let (t, i, f) =
            CanFrame::parse_candump_line("(1700000000.123456) can0 181#0102030405060708").unwrap();
        assert_eq!(t, 1_700_000_000_123_456_000);
        assert_eq!(i, "can0");
        assert_eq!(f.id(), 0x181);
        assert_eq!(f.data(), &[1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!(
            f.candump_line(t, "can0"),
            "(1700000000.123456) can0 181#0102030405060708"
        );
        let empty = CanFrame::parse_candump_line("(0.000001) can0 080#")
            .unwrap()
            .2;
        assert_eq!(empty.data(), &[] as &[u8]);
        for bad in [
            "",
            "(1.5) can0 181#00",
            "1.000000 can0 181#00",
            "(1.000000) can0 12345678#00",
            "(1.000000) can0 181#R",
            "(1.000000) can0 181#0",
            "(1.000000) can0 181#zz",
            "(1.000000) can0 181##100",
        ] {
            assert!(
                CanFrame::parse_candump_line(bad).is_err(),
                "{bad:?} was read"
            );
        }
    }

    proptest! {
        #[test]
        fn datagrams_and_candump_lines_round_trip(
            id in 0u16..=0x7FF,
            data in proptest::collection::vec(any::<u8>(), 0..=8),
            t in 0u64..4_000_000_000_000_000_000,
        ) {
            let f = CanFrame::new(id, &data).unwrap();
            prop_assert_eq!(CanFrame::from_datagram(&f.to_datagram()).unwrap(), f);
            let t = t / 1000 * 1000;
            let (t2, _, f2) = CanFrame::parse_candump_line(&f.candump_line(t, "can0")).unwrap();
            prop_assert_eq!((t2, f2), (t, f));
        }

        #[test]
        fn no_datagram_panics(bytes in proptest::collection::vec(any::<u8>(), 0..32)) {
            let _ = CanFrame::from_datagram(&bytes);
        }
    }
}
