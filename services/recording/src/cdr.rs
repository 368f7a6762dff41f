//! The recording's message encoding: OMG CDR, little endian (the encoding ROS 2 uses), with a
//! ros2msg schema per channel. Foxglove and Lichtblick decode it field by field, PlotJuggler
//! reads it from files and from a live Foxglove WebSocket (its live client takes cdr + ros2msg
//! only), and every float travels as its 8 bytes, so replay compares bits, not text.
//!
//! Each sample kind lists its fields once ([`cdr_record!`]); the schema text, the encoder and
//! the decoder all come from that list, so they cannot disagree.

use std::fmt;

/// The CDR encapsulation header: plain CDR, little endian.
const HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// A message that does not decode: what was expected and where.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CdrError {
    /// What was expected.
    pub what: String,
    /// The byte it was expected at (from the message's start, header included).
    pub offset: usize,
}

impl fmt::Display for CdrError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "CDR: {} at byte {}", self.what, self.offset)
    }
}

impl std::error::Error for CdrError {}

/// Writes one message: the header, then the fields, each aligned to its size.
#[derive(Debug, Default)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl CdrWriter {
    /// A writer with the header written.
    pub fn new() -> CdrWriter {
        CdrWriter::with_buffer(Vec::with_capacity(512))
    }

    /// Reuses a buffer (cleared).
    pub fn with_buffer(mut buf: Vec<u8>) -> CdrWriter {
        buf.clear();
        buf.extend_from_slice(&HEADER);
        CdrWriter { buf }
    }

    fn align(&mut self, n: usize) {
        while !(self.buf.len() - HEADER.len()).is_multiple_of(n) {
            self.buf.push(0);
        }
    }

    /// Writes a field of any [`CdrField`] type.
    pub fn put<T: CdrField>(&mut self, v: &T) {
        v.write(self);
    }

    /// Writes a `uint8`.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    /// Writes a `uint16`, aligned to 2.
    pub fn u16(&mut self, v: u16) {
        self.align(2);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// Writes a `uint32`, aligned to 4.
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// Writes an `int32`, aligned to 4.
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// Writes a `uint64`, aligned to 8.
    pub fn u64(&mut self, v: u64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// Writes a `float64`, aligned to 8 (its bits as they are).
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_bits().to_le_bytes());
    }

    /// A string: its length with the terminating NUL, the bytes, the NUL.
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    /// The message's bytes.
    pub fn into_bytes(self) -> Vec<u8> {
        self.buf
    }

    /// The message's bytes so far.
    pub fn bytes(&self) -> &[u8] {
        &self.buf
    }
}

/// Reads one message written by [`CdrWriter`] (or any little-endian plain-CDR writer).
pub struct CdrReader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> CdrReader<'a> {
    /// A reader after the header (another header is an error).
    pub fn new(buf: &'a [u8]) -> Result<CdrReader<'a>, CdrError> {
        match buf.get(..HEADER.len()) {
            Some(h) if h == HEADER => Ok(CdrReader {
                buf,
                pos: HEADER.len(),
            }),
            Some(h) => Err(CdrError {
                what: format!("encapsulation header {h:02x?}, expected plain CDR little endian"),
                offset: 0,
            }),
            None => Err(CdrError {
                what: "message shorter than its header".into(),
                offset: 0,
            }),
        }
    }

    fn align(&mut self, n: usize) {
        let rel = self.pos - HEADER.len();
        self.pos += (n - rel % n) % n;
    }

    fn take<const N: usize>(&mut self, what: &str) -> Result<[u8; N], CdrError> {
        let end = self.pos.checked_add(N).filter(|&e| e <= self.buf.len());
        let Some(end) = end else {
            return Err(CdrError {
                what: format!("message ends inside {what}"),
                offset: self.pos,
            });
        };
        let mut out = [0; N];
        out.copy_from_slice(&self.buf[self.pos..end]);
        self.pos = end;
        Ok(out)
    }

    /// Reads a field of any [`CdrField`] type.
    pub fn get<T: CdrField>(&mut self) -> Result<T, CdrError> {
        T::read(self)
    }

    /// Reads a `uint8`.
    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take::<1>("a uint8")?[0])
    }

    /// Reads a `uint16`, aligned to 2.
    pub fn u16(&mut self) -> Result<u16, CdrError> {
        self.align(2);
        Ok(u16::from_le_bytes(self.take("a uint16")?))
    }

    /// Reads a `uint32`, aligned to 4.
    pub fn u32(&mut self) -> Result<u32, CdrError> {
        self.align(4);
        Ok(u32::from_le_bytes(self.take("a uint32")?))
    }

    /// Reads an `int32`, aligned to 4.
    pub fn i32(&mut self) -> Result<i32, CdrError> {
        self.align(4);
        Ok(i32::from_le_bytes(self.take("an int32")?))
    }

    /// Reads a `uint64`, aligned to 8.
    pub fn u64(&mut self) -> Result<u64, CdrError> {
        self.align(8);
        Ok(u64::from_le_bytes(self.take("a uint64")?))
    }

    /// Reads a `float64`, aligned to 8.
    pub fn f64(&mut self) -> Result<f64, CdrError> {
        self.align(8);
        Ok(f64::from_bits(u64::from_le_bytes(self.take("a float64")?)))
    }

    /// Reads a `string` (its length, UTF-8, a terminating NUL).
    pub fn string(&mut self) -> Result<String, CdrError> {
        let at = self.pos;
        let len = self.u32()? as usize;
        let end = self.pos.checked_add(len).filter(|&e| e <= self.buf.len());
        let (Some(end), true) = (end, len > 0) else {
            return Err(CdrError {
                what: format!("a string of {len} bytes past the message's end"),
                offset: at,
            });
        };
        let bytes = &self.buf[self.pos..end - 1];
        self.pos = end;
        String::from_utf8(bytes.to_vec()).map_err(|_| CdrError {
            what: "a string that is not UTF-8".into(),
            offset: at,
        })
    }

    /// Where the next field starts (from the message's start, header included).
    pub fn position(&self) -> usize {
        self.pos
    }

    /// Whether every byte was read (trailing alignment padding allowed).
    pub fn finish(&self) -> Result<(), CdrError> {
        match self.buf.len() - self.pos {
            0..=7 => Ok(()),
            n => Err(CdrError {
                what: format!("{n} bytes left over"),
                offset: self.pos,
            }),
        }
    }
}

/// A field type the records use, with its ros2msg name.
pub trait CdrField: Sized {
    /// The ros2msg type name (`float64[2]`, `uint8`…).
    const ROS_TYPE: &'static str;
    /// Writes the value.
    fn write(&self, w: &mut CdrWriter);
    /// Reads the value.
    fn read(r: &mut CdrReader) -> Result<Self, CdrError>;
}

impl CdrField for u8 {
    const ROS_TYPE: &'static str = "uint8";
    fn write(&self, w: &mut CdrWriter) {
        w.u8(*self)
    }
    fn read(r: &mut CdrReader) -> Result<Self, CdrError> {
        r.u8()
    }
}

impl CdrField for i8 {
    const ROS_TYPE: &'static str = "int8";
    fn write(&self, w: &mut CdrWriter) {
        w.u8(*self as u8)
    }
    fn read(r: &mut CdrReader) -> Result<Self, CdrError> {
        r.u8().map(|b| b as i8)
    }
}

impl CdrField for u16 {
    const ROS_TYPE: &'static str = "uint16";
    fn write(&self, w: &mut CdrWriter) {
        w.u16(*self)
    }
    fn read(r: &mut CdrReader) -> Result<Self, CdrError> {
        r.u16()
    }
}

impl CdrField for u32 {
    const ROS_TYPE: &'static str = "uint32";
    fn write(&self, w: &mut CdrWriter) {
        w.u32(*self)
    }
    fn read(r: &mut CdrReader) -> Result<Self, CdrError> {
        r.u32()
    }
}

impl CdrField for u64 {
    const ROS_TYPE: &'static str = "uint64";
    fn write(&self, w: &mut CdrWriter) {
        w.u64(*self)
    }
    fn read(r: &mut CdrReader) -> Result<Self, CdrError> {
        r.u64()
    }
}

impl CdrField for f64 {
    const ROS_TYPE: &'static str = "float64";
    fn write(&self, w: &mut CdrWriter) {
        w.f64(*self)
    }
    fn read(r: &mut CdrReader) -> Result<Self, CdrError> {
        r.f64()
    }
}

impl CdrField for [f64; 2] {
    const ROS_TYPE: &'static str = "float64[2]";
    fn write(&self, w: &mut CdrWriter) {
        w.f64(self[0]);
        w.f64(self[1]);
    }
    fn read(r: &mut CdrReader) -> Result<Self, CdrError> {
        Ok([r.f64()?, r.f64()?])
    }
}

impl CdrField for [f64; 6] {
    const ROS_TYPE: &'static str = "float64[6]";
    fn write(&self, w: &mut CdrWriter) {
        self.iter().for_each(|v| w.f64(*v));
    }
    fn read(r: &mut CdrReader) -> Result<Self, CdrError> {
        let mut v = [0.0; 6];
        for x in &mut v {
            *x = r.f64()?;
        }
        Ok(v)
    }
}

impl CdrField for String {
    const ROS_TYPE: &'static str = "string";
    fn write(&self, w: &mut CdrWriter) {
        w.string(self)
    }
    fn read(r: &mut CdrReader) -> Result<Self, CdrError> {
        r.string()
    }
}

/// The ros2msg type of a field, from its value's type.
pub fn ros_type_of<T: CdrField>(_: &T) -> &'static str {
    T::ROS_TYPE
}

/// A message kind of the recording: its schema, its encoding, its decoding.
pub trait CdrRecord: Sized + Default {
    /// The ros2msg schema's name, `package/msg/Type`.
    const SCHEMA_NAME: &'static str;
    /// The ros2msg schema text: one `type name` line per field.
    fn schema() -> String;
    /// Writes the message's fields after the header.
    fn encode_into(&self, w: &mut CdrWriter);
    /// Reads the message's fields after the header.
    fn decode_from(r: &mut CdrReader) -> Result<Self, CdrError>;
    /// Each recorded field's name and its value's bytes (for naming the field two records
    /// differ in).
    fn field_bytes(&self) -> Vec<(&'static str, Vec<u8>)>;

    /// The whole message: header and fields.
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.encode_into(&mut w);
        w.into_bytes()
    }

    /// Decodes a whole message; bytes left over are an error.
    fn decode(bytes: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(bytes)?;
        let v = Self::decode_from(&mut r)?;
        r.finish()?;
        Ok(v)
    }
}

/// Implements [`CdrRecord`] for a struct from the list of its recorded fields (fields not
/// listed — reserved padding — decode as their default).
#[macro_export]
macro_rules! cdr_record {
    ($ty:ty, $name:literal, [$($field:ident),* $(,)?]) => {
        impl $crate::cdr::CdrRecord for $ty {
            const SCHEMA_NAME: &'static str = $name;
            fn schema() -> String {
                let d = <$ty>::default();
                let mut s = String::new();
                $(
                    s.push_str($crate::cdr::ros_type_of(&d.$field));
                    s.push(' ');
                    s.push_str(stringify!($field));
                    s.push('\n');
                )*
                s
            }
            fn encode_into(&self, w: &mut $crate::cdr::CdrWriter) {
                $( w.put(&self.$field); )*
            }
            fn decode_from(
                r: &mut $crate::cdr::CdrReader,
            ) -> Result<Self, $crate::cdr::CdrError> {
                let mut v = <$ty>::default();
                $( v.$field = r.get()?; )*
                Ok(v)
            }
            fn field_bytes(&self) -> Vec<(&'static str, Vec<u8>)> {
                vec![$({
                    let mut w = $crate::cdr::CdrWriter::new();
                    w.put(&self.$field);
                    (stringify!($field), w.into_bytes())
                }),*]
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_aligned_to_their_size_after_the_header() {
        let mut w = CdrWriter::new();
        w.u8(7);
        w.u64(1);
        w.string("ab");
        w.f64(-0.0);
        let b = w.into_bytes();
        // header 4, u8 at 4, padding to 12 (8-aligned relative to 4), u64 12..20,
        // string length 20..24, "ab\0" 24..27, padding to 28, f64 28..36.
        assert_eq!(b.len(), 36);
        assert_eq!(b[4], 7);
        assert_eq!(&b[12..20], &1u64.to_le_bytes());
        assert_eq!(&b[20..24], &3u32.to_le_bytes());
        assert_eq!(&b[24..27], b"ab\0");
        let mut r = CdrReader::new(&b).unwrap();
        assert_eq!(r.u8().unwrap(), 7);
        assert_eq!(r.u64().unwrap(), 1);
        assert_eq!(r.string().unwrap(), "ab");
        assert_eq!(r.f64().unwrap().to_bits(), (-0.0f64).to_bits());
        r.finish().unwrap();
    }

    #[test]
    fn a_truncated_or_foreign_message_is_an_error_naming_where() {
        let mut w = CdrWriter::new();
        w.u64(5);
        let b = w.into_bytes();
        let mut r = CdrReader::new(&b[..8]).unwrap();
        let e = r.u64().unwrap_err();
        assert_eq!(e.offset, 4);
        assert!(e.to_string().contains("uint64"), "{e}");
        assert!(CdrReader::new(&[0, 0, 0, 0]).is_err());
        assert!(CdrReader::new(&[0]).is_err());
        // A string whose length runs past the end.
        let mut w = CdrWriter::new();
        w.u32(1000);
        assert!(CdrReader::new(w.bytes()).unwrap().string().is_err());
    }
}
