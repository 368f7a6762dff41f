//! The SDO protocol (CiA 301 §7.2.4.3): expedited and segmented transfers, both ways, and the
//! abort codes by name. [`Client`] is the master's side over any [`CanBus`]; [`Server`] is a
//! node's side over an [`ObjectDictionary`] (the drive simulator's). Both are tested against
//! each other.

use std::fmt;
use std::time::{Duration, Instant};

use crate::bus::{BusError, CanBus};
use crate::cob;
use crate::frame::CanFrame;

/// An SDO abort code (CiA 301 Table 22), named where the standard names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AbortCode(pub u32);

impl AbortCode {
    /// 0x0503 0000: toggle bit not alternated.
    pub const TOGGLE_BIT: AbortCode = AbortCode(0x0503_0000);
    /// 0x0504 0000: SDO protocol timed out.
    pub const TIMED_OUT: AbortCode = AbortCode(0x0504_0000);
    /// 0x0504 0001: client/server command specifier not valid or unknown.
    pub const COMMAND_SPECIFIER: AbortCode = AbortCode(0x0504_0001);
    /// 0x0601 0000: unsupported access to an object.
    pub const UNSUPPORTED_ACCESS: AbortCode = AbortCode(0x0601_0000);
    /// 0x0601 0001: attempt to read a write-only object.
    pub const WRITE_ONLY: AbortCode = AbortCode(0x0601_0001);
    /// 0x0601 0002: attempt to write a read-only object.
    pub const READ_ONLY: AbortCode = AbortCode(0x0601_0002);
    /// 0x0602 0000: object does not exist in the object dictionary.
    pub const NO_OBJECT: AbortCode = AbortCode(0x0602_0000);
    /// 0x0607 0010: data type does not match, length of service parameter does not match.
    pub const LENGTH_MISMATCH: AbortCode = AbortCode(0x0607_0010);
    /// 0x0609 0011: sub-index does not exist.
    pub const NO_SUBINDEX: AbortCode = AbortCode(0x0609_0011);
    /// 0x0609 0030: value range of parameter exceeded.
    pub const VALUE_RANGE: AbortCode = AbortCode(0x0609_0030);
    /// 0x0800 0000: general error.
    pub const GENERAL: AbortCode = AbortCode(0x0800_0000);
    /// 0x0800 0022: data cannot be transferred because of the present device state.
    pub const DEVICE_STATE: AbortCode = AbortCode(0x0800_0022);

    /// The standard's words for the code (`"unnamed abort code"` for one it does not name).
    pub fn name(self) -> &'static str {
        match self.0 {
            0x0503_0000 => "toggle bit not alternated",
            0x0504_0000 => "SDO protocol timed out",
            0x0504_0001 => "client/server command specifier not valid or unknown",
            0x0504_0005 => "out of memory",
            0x0601_0000 => "unsupported access to an object",
            0x0601_0001 => "attempt to read a write-only object",
            0x0601_0002 => "attempt to write a read-only object",
            0x0602_0000 => "object does not exist in the object dictionary",
            0x0604_0041 => "object cannot be mapped to the PDO",
            0x0604_0042 => "the mapped objects would exceed the PDO length",
            0x0604_0043 => "general parameter incompatibility",
            0x0604_0047 => "general internal incompatibility in the device",
            0x0606_0000 => "access failed due to a hardware error",
            0x0607_0010 => "data type does not match, length of service parameter does not match",
            0x0607_0012 => "data type does not match, length too high",
            0x0607_0013 => "data type does not match, length too low",
            0x0609_0011 => "sub-index does not exist",
            0x0609_0030 => "value range of parameter exceeded",
            0x0609_0031 => "value of parameter written too high",
            0x0609_0032 => "value of parameter written too low",
            0x0800_0000 => "general error",
            0x0800_0020 => "data cannot be transferred or stored to the application",
            0x0800_0021 => "data cannot be transferred because of local control",
            0x0800_0022 => "data cannot be transferred because of the present device state",
            _ => "unnamed abort code",
        }
    }
}

impl fmt::Display for AbortCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "0x{:08X} ({})", self.0, self.name())
    }
}

/// Why an SDO transfer failed; every variant names the node and the object.
#[derive(Debug, thiserror::Error)]
pub enum SdoError {
    /// The server answered with an abort.
    #[error("node {node}: SDO {op} of 0x{index:04X}:{sub:02X} aborted by the drive: {code}")]
    Aborted {
        /// The node.
        node: u8,
        /// `"read"` or `"write"`.
        op: &'static str,
        /// The object's index.
        index: u16,
        /// Its sub-index.
        sub: u8,
        /// The abort code the server sent.
        code: AbortCode,
    },
    /// No answer within the timeout.
    #[error("node {node}: SDO {op} of 0x{index:04X}:{sub:02X}: no answer within {timeout_ms} ms")]
    Timeout {
        /// The node.
        node: u8,
        /// `"read"` or `"write"`.
        op: &'static str,
        /// The object's index.
        index: u16,
        /// Its sub-index.
        sub: u8,
        /// How long the client waited, ms.
        timeout_ms: u64,
    },
    /// An answer that breaks the protocol (a wrong command specifier, toggle or size).
    #[error("node {node}: SDO {op} of 0x{index:04X}:{sub:02X}: {rule}")]
    Protocol {
        /// The node.
        node: u8,
        /// `"read"` or `"write"`.
        op: &'static str,
        /// The object's index.
        index: u16,
        /// Its sub-index.
        sub: u8,
        /// The protocol rule the answer broke.
        rule: &'static str,
    },
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
}

fn header(cs: u8, index: u16, sub: u8) -> [u8; 8] {
    let i = index.to_le_bytes();
    [cs, i[0], i[1], sub, 0, 0, 0, 0]
}

fn abort_frame(node_cob: u16, index: u16, sub: u8, code: AbortCode) -> CanFrame {
    let mut d = header(0x80, index, sub);
    d[4..].copy_from_slice(&code.0.to_le_bytes());
    CanFrame::new(node_cob, &d).expect("8 bytes")
}

/// An object's bytes as an unsigned little-endian value (short ones zero-extended, extra ones
/// ignored), as CiA 301 sends them.
pub fn le_u32(v: &[u8]) -> u32 {
    let mut b = [0u8; 4];
    let n = v.len().min(4);
    b[..n].copy_from_slice(&v[..n]);
    u32::from_le_bytes(b)
}

/// The master's SDO client. Frames that are not this transfer's answer go to `other` (the
/// master handles heartbeats and EMCY that arrive meanwhile).
pub struct Client {
    /// How long a transfer waits for each answer.
    pub timeout: Duration,
}

struct Transfer<'a> {
    node: u8,
    op: &'static str,
    index: u16,
    sub: u8,
    timeout: Duration,
    other: &'a mut dyn FnMut(CanFrame),
}

impl Transfer<'_> {
    fn err(&self, rule: &'static str) -> SdoError {
        SdoError::Protocol {
            node: self.node,
            op: self.op,
            index: self.index,
            sub: self.sub,
            rule,
        }
    }

    /// Sends one request and waits for the server's answer.
    fn exchange(&mut self, bus: &mut dyn CanBus, request: [u8; 8]) -> Result<[u8; 8], SdoError> {
        bus.send(&CanFrame::new(cob::sdo_rx(self.node), &request).expect("8 bytes"))?;
        let deadline = Instant::now() + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            // Read even at the deadline: an answer already there came in time.
            let Some(f) = bus.recv(left)? else {
                // Tell the server the transfer is over (CiA 301: abort on timeout).
                let _ = bus.send(&abort_frame(
                    cob::sdo_rx(self.node),
                    self.index,
                    self.sub,
                    AbortCode::TIMED_OUT,
                ));
                return Err(SdoError::Timeout {
                    node: self.node,
                    op: self.op,
                    index: self.index,
                    sub: self.sub,
                    timeout_ms: self.timeout.as_millis() as u64,
                });
            };
            if f.id() != cob::sdo_tx(self.node) {
                (self.other)(f);
                continue;
            }
            if f.data().len() != 8 {
                return Err(self.err("an SDO answer of other than 8 bytes"));
            }
            let mut d = [0u8; 8];
            d.copy_from_slice(f.data());
            if d[0] == 0x80 {
                return Err(SdoError::Aborted {
                    node: self.node,
                    op: self.op,
                    index: self.index,
                    sub: self.sub,
                    code: AbortCode(u32::from_le_bytes([d[4], d[5], d[6], d[7]])),
                });
            }
            return Ok(d);
        }
    }

    fn check_mux(&self, d: &[u8; 8]) -> Result<(), SdoError> {
        if u16::from_le_bytes([d[1], d[2]]) != self.index || d[3] != self.sub {
            return Err(self.err("the answer names another object"));
        }
        Ok(())
    }
}

impl Client {
    /// Writes `data` to `index:sub` of `node`: expedited up to 4 bytes, segmented above.
    pub fn download(
        &self,
        bus: &mut dyn CanBus,
        node: u8,
        index: u16,
        sub: u8,
        data: &[u8],
        other: &mut dyn FnMut(CanFrame),
    ) -> Result<(), SdoError> {
        let mut t = Transfer {
            node,
            op: "write",
            index,
            sub,
            timeout: self.timeout,
            other,
        };
        if data.len() <= 4 {
            let n = 4 - data.len() as u8;
            let mut req = header(0x23 | (n << 2), index, sub);
            req[4..4 + data.len()].copy_from_slice(data);
            let d = t.exchange(bus, req)?;
            if d[0] != 0x60 {
                return Err(t.err("expected an initiate-download response (0x60)"));
            }
            return t.check_mux(&d);
        }
        let mut req = header(0x21, index, sub);
        req[4..].copy_from_slice(&(data.len() as u32).to_le_bytes());
        let d = t.exchange(bus, req)?;
        if d[0] != 0x60 {
            return Err(t.err("expected an initiate-download response (0x60)"));
        }
        t.check_mux(&d)?;
        let mut toggle = 0u8;
        let chunks: Vec<&[u8]> = data.chunks(7).collect();
        for (i, chunk) in chunks.iter().enumerate() {
            let last = (i + 1 == chunks.len()) as u8;
            let n = 7 - chunk.len() as u8;
            let mut seg = [0u8; 8];
            seg[0] = (toggle << 4) | (n << 1) | last;
            seg[1..1 + chunk.len()].copy_from_slice(chunk);
            let d = t.exchange(bus, seg)?;
            if d[0] != (0x20 | (toggle << 4)) {
                return Err(t.err("expected a download-segment response with the toggle bit"));
            }
            toggle ^= 1;
        }
        Ok(())
    }

    /// Reads `index:sub` of `node`: expedited or segmented, as the server answers.
    pub fn upload(
        &self,
        bus: &mut dyn CanBus,
        node: u8,
        index: u16,
        sub: u8,
        other: &mut dyn FnMut(CanFrame),
    ) -> Result<Vec<u8>, SdoError> {
        let mut t = Transfer {
            node,
            op: "read",
            index,
            sub,
            timeout: self.timeout,
            other,
        };
        let d = t.exchange(bus, header(0x40, index, sub))?;
        if d[0] & 0xE0 != 0x40 {
            return Err(t.err("expected an initiate-upload response (0x4x)"));
        }
        t.check_mux(&d)?;
        let (e, s) = (d[0] & 0x02 != 0, d[0] & 0x01 != 0);
        if e {
            let n = if s { ((d[0] >> 2) & 0x03) as usize } else { 0 };
            return Ok(d[4..8 - n].to_vec());
        }
        let size = if s {
            u32::from_le_bytes([d[4], d[5], d[6], d[7]]) as usize
        } else {
            usize::MAX
        };
        if s && size > 1 << 16 {
            return Err(t.err("a segmented upload of more than 64 KiB"));
        }
        let mut out = Vec::new();
        let mut toggle = 0u8;
        loop {
            let d = t.exchange(bus, header(0x60 | (toggle << 4), 0, 0))?;
            if d[0] & 0xE0 != 0x00 || (d[0] >> 4) & 1 != toggle {
                return Err(t.err("expected an upload segment with the toggle bit"));
            }
            let n = ((d[0] >> 1) & 0x07) as usize;
            out.extend_from_slice(&d[1..8 - n]);
            if out.len() > (1 << 16) {
                return Err(t.err("a segmented upload of more than 64 KiB"));
            }
            if d[0] & 0x01 != 0 {
                break;
            }
            toggle ^= 1;
        }
        if s && out.len() != size {
            return Err(t.err("the segments do not add up to the size announced"));
        }
        Ok(out)
    }

    /// An upload (read) of a value of at most 4 bytes, as an unsigned integer.
    pub fn read_u32(
        &self,
        bus: &mut dyn CanBus,
        node: u8,
        index: u16,
        sub: u8,
        other: &mut dyn FnMut(CanFrame),
    ) -> Result<u32, SdoError> {
        Ok(le_u32(&self.upload(bus, node, index, sub, other)?))
    }
}

/// A node's object dictionary, as the SDO server sees it.
pub trait ObjectDictionary {
    /// The value of an object, or the abort code that refuses it.
    fn read(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, AbortCode>;
    /// Writes an object, or the abort code that refuses it.
    fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode>;
}

/// A transfer in progress on the server.
#[derive(Debug, Clone)]
enum Pending {
    Idle,
    Download {
        index: u16,
        sub: u8,
        size: usize,
        data: Vec<u8>,
        toggle: u8,
    },
    Upload {
        index: u16,
        sub: u8,
        data: Vec<u8>,
        sent: usize,
        toggle: u8,
    },
}

/// A node's SDO server: one request in, one answer out.
#[derive(Debug, Clone)]
pub struct Server {
    node: u8,
    pending: Pending,
}

impl Server {
    /// The SDO server of node `node`, idle.
    pub fn new(node: u8) -> Server {
        Server {
            node,
            pending: Pending::Idle,
        }
    }

    fn reply(&self, d: [u8; 8]) -> CanFrame {
        CanFrame::new(cob::sdo_tx(self.node), &d).expect("8 bytes")
    }

    fn abort(&mut self, index: u16, sub: u8, code: AbortCode) -> Option<CanFrame> {
        self.pending = Pending::Idle;
        Some(abort_frame(cob::sdo_tx(self.node), index, sub, code))
    }

    /// Handles one request frame (`0x600 + node`); returns the answer, if any.
    pub fn handle(&mut self, od: &mut dyn ObjectDictionary, request: &[u8]) -> Option<CanFrame> {
        if request.len() != 8 {
            return self.abort(0, 0, AbortCode::COMMAND_SPECIFIER);
        }
        let index = u16::from_le_bytes([request[1], request[2]]);
        let sub = request[3];
        match request[0] >> 5 {
            1 => self.initiate_download(od, request, index, sub),
            0 => self.download_segment(od, request),
            2 => self.initiate_upload(od, index, sub),
            3 => self.upload_segment(request),
            4 => {
                self.pending = Pending::Idle;
                None
            }
            _ => self.abort(index, sub, AbortCode::COMMAND_SPECIFIER),
        }
    }

    fn initiate_download(
        &mut self,
        od: &mut dyn ObjectDictionary,
        r: &[u8],
        index: u16,
        sub: u8,
    ) -> Option<CanFrame> {
        let (e, s) = (r[0] & 0x02 != 0, r[0] & 0x01 != 0);
        if e {
            let n = if s { ((r[0] >> 2) & 0x03) as usize } else { 0 };
            return match od.write(index, sub, &r[4..8 - n]) {
                Ok(()) => Some(self.reply(header(0x60, index, sub))),
                Err(code) => self.abort(index, sub, code),
            };
        }
        let size = if s {
            u32::from_le_bytes([r[4], r[5], r[6], r[7]]) as usize
        } else {
            1 << 16
        };
        if size > 1 << 16 {
            return self.abort(index, sub, AbortCode::LENGTH_MISMATCH);
        }
        self.pending = Pending::Download {
            index,
            sub,
            size,
            data: Vec::new(),
            toggle: 0,
        };
        Some(self.reply(header(0x60, index, sub)))
    }

    fn download_segment(&mut self, od: &mut dyn ObjectDictionary, r: &[u8]) -> Option<CanFrame> {
        let Pending::Download {
            index,
            sub,
            size,
            data,
            toggle,
        } = &mut self.pending
        else {
            return self.abort(0, 0, AbortCode::COMMAND_SPECIFIER);
        };
        let (index, sub) = (*index, *sub);
        if (r[0] >> 4) & 1 != *toggle {
            return self.abort(index, sub, AbortCode::TOGGLE_BIT);
        }
        let n = ((r[0] >> 1) & 0x07) as usize;
        data.extend_from_slice(&r[1..8 - n]);
        if data.len() > *size {
            return self.abort(index, sub, AbortCode::LENGTH_MISMATCH);
        }
        let answer = header(0x20 | (*toggle << 4), 0, 0);
        *toggle ^= 1;
        if r[0] & 0x01 == 0 {
            return Some(self.reply(answer));
        }
        let data = std::mem::take(data);
        self.pending = Pending::Idle;
        match od.write(index, sub, &data) {
            Ok(()) => Some(self.reply(answer)),
            Err(code) => self.abort(index, sub, code),
        }
    }

    fn initiate_upload(
        &mut self,
        od: &mut dyn ObjectDictionary,
        index: u16,
        sub: u8,
    ) -> Option<CanFrame> {
        let data = match od.read(index, sub) {
            Ok(d) => d,
            Err(code) => return self.abort(index, sub, code),
        };
        if data.len() <= 4 {
            let n = 4 - data.len() as u8;
            let mut d = header(0x43 | (n << 2), index, sub);
            d[4..4 + data.len()].copy_from_slice(&data);
            return Some(self.reply(d));
        }
        let mut d = header(0x41, index, sub);
        d[4..].copy_from_slice(&(data.len() as u32).to_le_bytes());
        self.pending = Pending::Upload {
            index,
            sub,
            data,
            sent: 0,
            toggle: 0,
        };
        Some(self.reply(d))
    }

    fn upload_segment(&mut self, r: &[u8]) -> Option<CanFrame> {
        let Pending::Upload {
            index,
            sub,
            data,
            sent,
            toggle,
        } = &mut self.pending
        else {
            return self.abort(0, 0, AbortCode::COMMAND_SPECIFIER);
        };
        let (index, sub) = (*index, *sub);
        if (r[0] >> 4) & 1 != *toggle {
            return self.abort(index, sub, AbortCode::TOGGLE_BIT);
        }
        let chunk = &data[*sent..(*sent + 7).min(data.len())];
        let last = (*sent + chunk.len() == data.len()) as u8;
        let n = 7 - chunk.len() as u8;
        let mut d = [0u8; 8];
        d[0] = (*toggle << 4) | (n << 1) | last;
        d[1..1 + chunk.len()].copy_from_slice(chunk);
        *sent += chunk.len();
        *toggle ^= 1;
        if last == 1 {
            self.pending = Pending::Idle;
        }
        Some(self.reply(d))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::collections::{BTreeMap, VecDeque};

    /// An object dictionary of byte strings, with one read-only entry.
    #[derive(Default)]
    pub struct MapOd(pub BTreeMap<(u16, u8), Vec<u8>>);

    impl ObjectDictionary for MapOd {
        fn read(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, AbortCode> {
            self.0
                .get(&(index, sub))
                .cloned()
                .ok_or(AbortCode::NO_OBJECT)
        }
        fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode> {
            if index == 0x1000 {
                return Err(AbortCode::READ_ONLY);
            }
            self.0.insert((index, sub), data.to_vec());
            Ok(())
        }
    }

    /// A bus with one server on it: every request is answered at once.
    pub struct Loopback {
        pub server: Server,
        pub od: MapOd,
        pub queue: VecDeque<CanFrame>,
        pub sent: Vec<CanFrame>,
    }

    impl CanBus for Loopback {
        fn send(&mut self, f: &CanFrame) -> Result<(), BusError> {
            self.sent.push(*f);
            if f.id() == cob::sdo_rx(5) {
                if let Some(a) = self.server.handle(&mut self.od, f.data()) {
                    self.queue.push_back(a);
                }
            }
            Ok(())
        }
        fn recv(&mut self, _t: Duration) -> Result<Option<CanFrame>, BusError> {
            Ok(self.queue.pop_front())
        }
    }

    fn bus() -> Loopback {
        let mut od = MapOd::default();
        od.0.insert((0x1000, 0), 0x0002_0192u32.to_le_bytes().to_vec());
        od.0.insert((0x1008, 0), b"bench-top drive simulator".to_vec());
        Loopback {
            server: Server::new(5),
            od,
            queue: VecDeque::new(),
            sent: Vec::new(),
        }
    }

    fn client() -> Client {
        Client {
            timeout: Duration::from_millis(10),
        }
    }

    #[test]
    fn expedited_reads_and_writes_use_the_standard_bytes() {
        let mut b = bus();
        let c = client();
        assert_eq!(
            c.read_u32(&mut b, 5, 0x1000, 0, &mut |_| {}).unwrap(),
            0x0002_0192
        );
        assert_eq!(b.sent[0].data(), &[0x40, 0x00, 0x10, 0, 0, 0, 0, 0]);
        c.download(&mut b, 5, 0x6060, 0, &[10], &mut |_| {})
            .unwrap();
        assert_eq!(b.sent[1].data(), &[0x2F, 0x60, 0x60, 0, 10, 0, 0, 0]);
        c.download(&mut b, 5, 0x6072, 0, &800u16.to_le_bytes(), &mut |_| {})
            .unwrap();
        assert_eq!(b.sent[2].data()[0], 0x2B);
        c.download(
            &mut b,
            5,
            0x1016,
            1,
            &0x007F_000Au32.to_le_bytes(),
            &mut |_| {},
        )
        .unwrap();
        assert_eq!(b.sent[3].data(), &[0x23, 0x16, 0x10, 1, 0x0A, 0, 0x7F, 0]);
        assert_eq!(b.od.0[&(0x6060, 0)], vec![10]);
        assert_eq!(b.od.0[&(0x1016, 1)], 0x007F_000Au32.to_le_bytes().to_vec());
    }

    #[test]
    fn segmented_transfers_both_ways() {
        let mut b = bus();
        let c = client();
        let name = c.upload(&mut b, 5, 0x1008, 0, &mut |_| {}).unwrap();
        assert_eq!(name, b"bench-top drive simulator");
        // initiate + 4 segments of 7, 7, 7, 4 bytes.
        assert_eq!(b.sent.len(), 5);
        let text: Vec<u8> = (0..40).collect();
        c.download(&mut b, 5, 0x2000, 0, &text, &mut |_| {})
            .unwrap();
        assert_eq!(b.od.0[&(0x2000, 0)], text);
        let seg = b.sent[6].data();
        assert_eq!(
            seg[0], 0x00,
            "the first segment: toggle 0, 7 bytes, more follow"
        );
        assert_eq!(b.sent[7].data()[0], 0x10, "the second segment toggles");
        // The sixth and last segment of 40 = 5·7 + 5 bytes: toggle 1, 2 bytes empty, c set.
        assert_eq!(b.sent.last().unwrap().data()[0], (1 << 4) | (2 << 1) | 1);
    }

    #[test]
    fn aborts_are_named_with_the_object() {
        let mut b = bus();
        let c = client();
        let e = c
            .download(&mut b, 5, 0x1000, 0, &[1, 2, 3, 4], &mut |_| {})
            .unwrap_err();
        assert!(matches!(
            e,
            SdoError::Aborted {
                code: AbortCode::READ_ONLY,
                ..
            }
        ));
        let text = e.to_string();
        assert!(
            text.contains("0x1000:00") && text.contains("read-only"),
            "{text}"
        );
        let e = c.upload(&mut b, 5, 0x6041, 0, &mut |_| {}).unwrap_err();
        assert!(e.to_string().contains("does not exist"), "{e}");
    }

    #[test]
    fn a_silent_node_times_out_naming_the_object() {
        let mut b = bus();
        let c = client();
        let e = c.upload(&mut b, 6, 0x1000, 0, &mut |_| {}).unwrap_err();
        assert!(matches!(e, SdoError::Timeout { node: 6, .. }), "{e}");
        // The client aborts the transfer it gave up on.
        assert_eq!(b.sent.last().unwrap().data()[0], 0x80);
    }

    #[test]
    fn frames_that_are_not_the_answer_go_to_the_master() {
        let mut b = bus();
        b.queue
            .push_back(CanFrame::new(cob::heartbeat(5), &[0x7F]).unwrap());
        // The heartbeat was queued before the request: it is handed on, the answer follows.
        let mut others = Vec::new();
        let v = client()
            .read_u32(&mut b, 5, 0x1000, 0, &mut |f| others.push(f))
            .unwrap();
        assert_eq!(v, 0x0002_0192);
        assert_eq!(others.len(), 1);
    }

    #[test]
    fn a_wrong_toggle_bit_is_aborted_by_the_server() {
        let mut s = Server::new(5);
        let mut od = MapOd::default();
        let mut init = header(0x21, 0x2000, 0);
        init[4] = 14;
        s.handle(&mut od, &init).unwrap();
        let bad = [0x10, 1, 2, 3, 4, 5, 6, 7];
        let a = s.handle(&mut od, &bad).unwrap();
        assert_eq!(a.data()[0], 0x80);
        assert_eq!(
            u32::from_le_bytes(a.data()[4..8].try_into().unwrap()),
            AbortCode::TOGGLE_BIT.0
        );
    }
}
