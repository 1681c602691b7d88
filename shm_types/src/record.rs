//! The flight-record file format of `corra-controller` (`docs/controller.md`): a
//! [`Header`] of [`HEADER_LEN`] bytes, then one fixed-size [`Record`] per cycle (the
//! cycle's inputs, the solver's clock reads and the output command). Shared by the
//! recorder and replay (controller) and `corra plot` (deploy). The byte views are
//! bytemuck's: [`Record`] derives `Pod`, which checks at compile time that it has no
//! padding.

use crate::{ControlCommand, LambdaAdvice, SCHEMA_VERSION, TrafficFrame};
use bytemuck::{Pod, Zeroable};

/// Most solver clock reads one record keeps.
pub const MAX_CLOCK_READS: usize = 128;

/// File magic (8 bytes) and format version. Version 2: the record's command is
/// `ControlCommand` schema 2 (with the car's command); version 1 files are refused.
pub const FILE_MAGIC: &[u8; 8] = b"CORRAREC";
pub const FILE_VERSION: u32 = 2;
/// Bytes of the file header.
pub const HEADER_LEN: usize = 64;
/// Bytes of the header's fields (magic, four u32, three u64); the rest is zero.
const HEADER_FIELDS_LEN: usize = 8 + 4 * 4 + 3 * 8;
const _: () = assert!(HEADER_FIELDS_LEN <= HEADER_LEN);
/// Magic of every record: ASCII "CREC" as a little-endian u32.
pub const RECORD_MAGIC: u32 = u32::from_le_bytes(*b"CREC");

/// Record flag: a traffic frame had been received (`frame` is valid).
pub const REC_HAS_FRAME: u32 = 1 << 0;
/// Record flag: an advice had been received (`advice` is valid).
pub const REC_HAS_ADVICE: u32 = 1 << 1;
/// Record flag: the solver read the clock more than `MAX_CLOCK_READS` times.
pub const REC_CLOCK_OVERFLOW: u32 = 1 << 2;

/// A record that cannot be parsed: what was found, and what was expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RecordError {
    #[error("record of {len} bytes, expected {RECORD_LEN}")]
    Length { len: usize },
    #[error("record magic {magic:#010x}, expected {RECORD_MAGIC:#010x} (\"CREC\")")]
    Magic { magic: u32 },
    #[error("record n_clock {n_clock} exceeds {MAX_CLOCK_READS}")]
    ClockReads { n_clock: u32 },
}

/// A file header that cannot be parsed: what was found, and what was expected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HeaderError {
    #[error("file of {len} bytes is shorter than the {HEADER_LEN}-byte header")]
    Short { len: usize },
    #[error("not a corra recording (magic \"CORRAREC\" missing)")]
    Magic,
    #[error(
        "recording format version {version}, expected {FILE_VERSION} (the record layout changed: replay or plot it with the corra build that recorded it)"
    )]
    Version { version: u32 },
    #[error("recording schema {schema}, expected {SCHEMA_VERSION}")]
    Schema { schema: u32 },
    #[error("recording record length {record_len}, expected {RECORD_LEN}")]
    RecordLength { record_len: u32 },
}

/// One cycle: the step's inputs and its output.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct Record {
    pub magic: u32,
    /// `REC_*` bits.
    pub flags: u32,
    /// Loop cycle index from 0 (a gap means records were dropped).
    pub cycle: u64,
    /// The step's `now_ns`.
    pub now_ns: u64,
    /// Used entries of `clock`.
    pub n_clock: u32,
    pub _reserved: u32,
    /// The values the solver's clock returned, in order.
    pub clock: [u64; MAX_CLOCK_READS],
    pub frame: TrafficFrame,
    pub advice: LambdaAdvice,
    pub command: ControlCommand,
}

/// Bytes of one record.
pub const RECORD_LEN: usize = std::mem::size_of::<Record>();

// No padding anywhere (the Pod derive checks it too): the file format is the plain
// concatenation of the fields, and the byte comparison of commands sees only field bytes.
const _: () = assert!(
    RECORD_LEN
        == 32
            + 8 * MAX_CLOCK_READS
            + std::mem::size_of::<TrafficFrame>()
            + std::mem::size_of::<LambdaAdvice>()
            + std::mem::size_of::<ControlCommand>()
);
const _: () = assert!(std::mem::size_of::<ControlCommand>() == 3512);
const _: () = assert!(std::mem::size_of::<TrafficFrame>() == 1264);
const _: () = assert!(std::mem::size_of::<LambdaAdvice>() == 240);

impl Default for Record {
    fn default() -> Self {
        Self {
            magic: RECORD_MAGIC,
            flags: 0,
            cycle: 0,
            now_ns: 0,
            n_clock: 0,
            _reserved: 0,
            clock: [0; MAX_CLOCK_READS],
            frame: TrafficFrame::default(),
            advice: LambdaAdvice::default(),
            command: ControlCommand::default(),
        }
    }
}

impl Record {
    pub fn as_bytes(&self) -> &[u8] {
        bytemuck::bytes_of(self)
    }

    /// Parses one record (any bit pattern of the right length and magic is a record:
    /// all fields are integers and floats).
    pub fn from_bytes(b: &[u8]) -> Result<Box<Record>, RecordError> {
        if b.len() != RECORD_LEN {
            return Err(RecordError::Length { len: b.len() });
        }
        let mut r = Box::new(Record::zeroed());
        bytemuck::bytes_of_mut(&mut *r).copy_from_slice(b);
        if r.magic != RECORD_MAGIC {
            return Err(RecordError::Magic { magic: r.magic });
        }
        if r.n_clock as usize > MAX_CLOCK_READS {
            return Err(RecordError::ClockReads { n_clock: r.n_clock });
        }
        Ok(r)
    }
}

/// The byte view of a command (for byte-for-byte comparison).
pub fn command_bytes(c: &ControlCommand) -> &[u8] {
    bytemuck::bytes_of(c)
}

/// The file header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub version: u32,
    pub record_len: u32,
    pub schema: u32,
    pub fingerprint: u64,
    pub period_ns: u64,
    pub start_ns: u64,
}

impl Header {
    pub fn new(fingerprint: u64, period_ns: u64, start_ns: u64) -> Self {
        Self {
            version: FILE_VERSION,
            record_len: RECORD_LEN as u32,
            schema: SCHEMA_VERSION,
            fingerprint,
            period_ns,
            start_ns,
        }
    }

    pub fn to_bytes(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        let fields: [&[u8]; 7] = [
            FILE_MAGIC,
            &self.version.to_le_bytes(),
            &self.record_len.to_le_bytes(),
            &self.schema.to_le_bytes(),
            &0u32.to_le_bytes(),
            &self.fingerprint.to_le_bytes(),
            &self.period_ns.to_le_bytes(),
        ];
        let mut at = 0;
        for f in fields
            .iter()
            .chain(std::iter::once(&&self.start_ns.to_le_bytes()[..]))
        {
            let dst = b.get_mut(at..at + f.len());
            // The fields fit by construction (HEADER_FIELDS_LEN <= HEADER_LEN, checked at
            // compile time); a miss would be a bug in this list.
            debug_assert!(
                dst.is_some(),
                "header field at byte {at} beyond {HEADER_LEN}"
            );
            if let Some(dst) = dst {
                dst.copy_from_slice(f);
            }
            at += f.len();
        }
        debug_assert_eq!(at, HEADER_FIELDS_LEN);
        b
    }

    pub fn from_bytes(b: &[u8]) -> Result<Self, HeaderError> {
        if b.len() < HEADER_LEN {
            return Err(HeaderError::Short { len: b.len() });
        }
        if b.get(..8) != Some(&FILE_MAGIC[..]) {
            return Err(HeaderError::Magic);
        }
        // `b` holds at least HEADER_LEN bytes (checked above) and every field ends within
        // HEADER_FIELDS_LEN: the reads below always find their bytes.
        let u32_at = |o: usize| -> u32 {
            let mut a = [0u8; 4];
            let s = b.get(o..o + 4);
            debug_assert!(s.is_some(), "header field at byte {o} beyond {}", b.len());
            if let Some(s) = s {
                a.copy_from_slice(s);
            }
            u32::from_le_bytes(a)
        };
        let u64_at = |o: usize| -> u64 {
            let mut a = [0u8; 8];
            let s = b.get(o..o + 8);
            debug_assert!(s.is_some(), "header field at byte {o} beyond {}", b.len());
            if let Some(s) = s {
                a.copy_from_slice(s);
            }
            u64::from_le_bytes(a)
        };
        let h = Header {
            version: u32_at(8),
            record_len: u32_at(12),
            schema: u32_at(16),
            fingerprint: u64_at(24),
            period_ns: u64_at(32),
            start_ns: u64_at(40),
        };
        if h.version != FILE_VERSION {
            return Err(HeaderError::Version { version: h.version });
        }
        if h.schema != SCHEMA_VERSION {
            return Err(HeaderError::Schema { schema: h.schema });
        }
        if h.record_len as usize != RECORD_LEN {
            return Err(HeaderError::RecordLength {
                record_len: h.record_len,
            });
        }
        Ok(h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_version_1_recording_is_refused_naming_found_and_expected() {
        let mut b = Header::new(1, 10_000_000, 0).to_bytes();
        b[8..12].copy_from_slice(&1u32.to_le_bytes());
        let e = Header::from_bytes(&b).unwrap_err();
        assert_eq!(e, HeaderError::Version { version: 1 });
        let text = e.to_string();
        assert!(
            text.starts_with("recording format version 1, expected 2 "),
            "{text}"
        );
    }

    #[test]
    fn the_record_carries_the_schema_2_command() {
        let mut r = Record::default();
        r.command.car.valid = 1;
        r.command.car.accel = -1.25;
        let back = Record::from_bytes(r.as_bytes()).unwrap();
        assert_eq!(back.command.car, r.command.car);
        assert_eq!(back.command.schema, crate::CONTROL_COMMAND_SCHEMA);
        assert_eq!(RECORD_LEN, 6072);
    }
}
