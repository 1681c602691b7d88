//! The datagram log written by `--record` and read by the replay source.
//!
//! Format (little-endian), documented in `docs/ingest.md`:
//!
//! - header, 16 bytes: magic `CORRAVDL`, u32 version (1), u32 reserved (0);
//! - then records: u64 arrival time in ns since the first record, 16-byte sender IP
//!   (IPv6, or IPv4-mapped `::ffff:a.b.c.d`), u16 sender port, u16 datagram length,
//!   then the datagram bytes.
//!
//! The reader loads the file once and checks every record's framing; a damaged file gives
//! an error naming the offset, never a panic.

use std::io::Write;
use std::net::{IpAddr, Ipv6Addr, SocketAddr};
use std::path::Path;

pub const MAGIC: &[u8; 8] = b"CORRAVDL";
pub const VERSION: u32 = 1;
pub const HEADER_LEN: usize = 16;
pub const RECORD_HEADER_LEN: usize = 8 + 16 + 2 + 2;

/// A replay log that cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ReplayError {
    #[error("cannot read replay log {path}: {message}")]
    Io { path: String, message: String },
    #[error(
        "replay log: not a corra datagram log (expected magic \"CORRAVDL\" in the first 8 bytes)"
    )]
    BadMagic,
    #[error("replay log: version {0} not supported (expected {VERSION})")]
    BadVersion(u32),
    #[error(
        "replay log: truncated {what} at byte offset {offset} (need {need} bytes, {have} left)"
    )]
    Truncated {
        what: &'static str,
        offset: usize,
        need: usize,
        have: usize,
    },
    #[error(
        "replay log: record at byte offset {offset} goes back in time ({t_ns} ns after {prev_ns} ns)"
    )]
    TimeBack {
        offset: usize,
        t_ns: u64,
        prev_ns: u64,
    },
}

/// One recorded datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Record<'a> {
    pub t_ns: u64,
    pub sender: SocketAddr,
    pub data: &'a [u8],
}

/// A parsed replay log (the whole file in memory).
pub struct ReplayLog {
    bytes: Vec<u8>,
}

impl ReplayLog {
    pub fn open(path: &Path) -> Result<Self, ReplayError> {
        let bytes = std::fs::read(path).map_err(|e| ReplayError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_bytes(bytes)
    }

    /// Checks the header and every record's framing and time order.
    pub fn from_bytes(bytes: Vec<u8>) -> Result<Self, ReplayError> {
        let head = bytes.get(..HEADER_LEN).ok_or(ReplayError::Truncated {
            what: "header",
            offset: 0,
            need: HEADER_LEN,
            have: bytes.len(),
        })?;
        if head.get(..8) != Some(MAGIC.as_slice()) {
            return Err(ReplayError::BadMagic);
        }
        let head: [u8; HEADER_LEN] = head.try_into().map_err(|_| ReplayError::BadMagic)?;
        let version = u32::from_le_bytes([head[8], head[9], head[10], head[11]]);
        if version != VERSION {
            return Err(ReplayError::BadVersion(version));
        }
        let log = Self { bytes };
        let mut it = log.records();
        let mut prev = 0u64;
        loop {
            let offset = it.at;
            match it.next_record()? {
                None => break,
                Some(r) => {
                    if r.t_ns < prev {
                        return Err(ReplayError::TimeBack {
                            offset,
                            t_ns: r.t_ns,
                            prev_ns: prev,
                        });
                    }
                    prev = r.t_ns;
                }
            }
        }
        Ok(log)
    }

    pub fn records(&self) -> Records<'_> {
        self.records_from(HEADER_LEN)
    }

    /// Records from a byte offset previously given by [`Records::offset`].
    pub fn records_from(&self, offset: usize) -> Records<'_> {
        Records {
            bytes: &self.bytes,
            at: offset.max(HEADER_LEN),
        }
    }
}

/// Iterator over the records of a [`ReplayLog`].
pub struct Records<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Records<'a> {
    /// Byte offset of the next record.
    pub fn offset(&self) -> usize {
        self.at
    }

    /// The next record, `Ok(None)` at the end.
    pub fn next_record(&mut self) -> Result<Option<Record<'a>>, ReplayError> {
        let rest = self.bytes.get(self.at..).unwrap_or(&[]);
        if rest.is_empty() {
            return Ok(None);
        }
        let h = rest
            .get(..RECORD_HEADER_LEN)
            .ok_or(ReplayError::Truncated {
                what: "record header",
                offset: self.at,
                need: RECORD_HEADER_LEN,
                have: rest.len(),
            })?;
        let h: [u8; RECORD_HEADER_LEN] = h.try_into().map_err(|_| ReplayError::Truncated {
            what: "record header",
            offset: self.at,
            need: RECORD_HEADER_LEN,
            have: rest.len(),
        })?;
        let t = [h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7]];
        let mut ip = [0u8; 16];
        for (o, b) in ip.iter_mut().zip(h.iter().skip(8)) {
            *o = *b;
        }
        let port = u16::from_le_bytes([h[24], h[25]]);
        let len = u16::from_le_bytes([h[26], h[27]]) as usize;
        let data =
            rest.get(RECORD_HEADER_LEN..RECORD_HEADER_LEN + len)
                .ok_or(ReplayError::Truncated {
                    what: "datagram",
                    offset: self.at + RECORD_HEADER_LEN,
                    need: len,
                    have: rest.len() - RECORD_HEADER_LEN,
                })?;
        self.at += RECORD_HEADER_LEN + len;
        let v6 = Ipv6Addr::from(ip);
        let ip = match v6.to_ipv4_mapped() {
            Some(v4) => IpAddr::V4(v4),
            None => IpAddr::V6(v6),
        };
        Ok(Some(Record {
            t_ns: u64::from_le_bytes(t),
            sender: SocketAddr::new(ip, port),
            data,
        }))
    }
}

/// Writes a replay log.
pub struct Recorder<W: Write> {
    out: W,
    first_ns: Option<u64>,
}

impl Recorder<std::io::BufWriter<std::fs::File>> {
    pub fn create(path: &Path) -> std::io::Result<Self> {
        let f = std::fs::File::create(path)?;
        Recorder::new(std::io::BufWriter::with_capacity(1 << 20, f))
    }
}

impl<W: Write> Recorder<W> {
    pub fn new(mut out: W) -> std::io::Result<Self> {
        out.write_all(MAGIC)?;
        out.write_all(&VERSION.to_le_bytes())?;
        out.write_all(&0u32.to_le_bytes())?;
        Ok(Self {
            out,
            first_ns: None,
        })
    }

    /// Appends one datagram received at `now_ns` (CLOCK_MONOTONIC) from `sender`.
    pub fn write(&mut self, now_ns: u64, sender: SocketAddr, data: &[u8]) -> std::io::Result<()> {
        let first = *self.first_ns.get_or_insert(now_ns);
        let len = u16::try_from(data.len()).map_err(|_| {
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "datagram over 65535 bytes",
            )
        })?;
        let ip = match sender.ip() {
            IpAddr::V4(v4) => v4.to_ipv6_mapped(),
            IpAddr::V6(v6) => v6,
        };
        self.out
            .write_all(&now_ns.saturating_sub(first).to_le_bytes())?;
        self.out.write_all(&ip.octets())?;
        self.out.write_all(&sender.port().to_le_bytes())?;
        self.out.write_all(&len.to_le_bytes())?;
        self.out.write_all(data)
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }

    pub fn into_inner(self) -> W {
        self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn addr(s: &str) -> SocketAddr {
        s.parse().unwrap()
    }

    #[test]
    fn round_trip_keeps_timing_sender_and_bytes() {
        let mut r = Recorder::new(Vec::new()).unwrap();
        r.write(1_000, addr("192.168.1.7:51001"), &[1, 2, 3])
            .unwrap();
        r.write(11_000, addr("[fe80::1]:40000"), &[]).unwrap();
        r.write(21_500, addr("10.0.0.1:1"), &[9; 300]).unwrap();
        let bytes = r.into_inner();
        // Golden header and first record header.
        assert_eq!(&bytes[..8], b"CORRAVDL");
        assert_eq!(&bytes[8..16], &[1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(&bytes[16..24], &0u64.to_le_bytes());
        assert_eq!(
            &bytes[24..40],
            &[0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0xff, 0xff, 192, 168, 1, 7]
        );
        assert_eq!(&bytes[40..44], &[0x39, 0xc7, 3, 0]);
        let log = ReplayLog::from_bytes(bytes).unwrap();
        let mut it = log.records();
        let a = it.next_record().unwrap().unwrap();
        assert_eq!(
            (a.t_ns, a.sender, a.data),
            (0, addr("192.168.1.7:51001"), &[1u8, 2, 3][..])
        );
        let b = it.next_record().unwrap().unwrap();
        assert_eq!(
            (b.t_ns, b.sender, b.data.len()),
            (10_000, addr("[fe80::1]:40000"), 0)
        );
        let c = it.next_record().unwrap().unwrap();
        assert_eq!((c.t_ns, c.data.len()), (20_500, 300));
        assert_eq!(it.next_record().unwrap(), None);
    }

    #[test]
    fn damaged_logs_are_refused_with_the_reason() {
        assert_eq!(
            ReplayLog::from_bytes(b"CORRA".to_vec())
                .err()
                .map(|e| matches!(e, ReplayError::Truncated { what: "header", .. })),
            Some(true)
        );
        let mut bad = b"NOTCORRA".to_vec();
        bad.extend_from_slice(&[1, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(
            ReplayLog::from_bytes(bad).err(),
            Some(ReplayError::BadMagic)
        );
        let mut v2 = MAGIC.to_vec();
        v2.extend_from_slice(&[2, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(
            ReplayLog::from_bytes(v2).err(),
            Some(ReplayError::BadVersion(2))
        );
        let mut r = Recorder::new(Vec::new()).unwrap();
        r.write(0, addr("1.2.3.4:5"), &[7; 10]).unwrap();
        let mut bytes = r.into_inner();
        bytes.pop();
        let e = ReplayLog::from_bytes(bytes).err().unwrap();
        assert!(
            e.to_string()
                .contains("truncated datagram at byte offset 44"),
            "{e}"
        );
    }

    #[test]
    fn time_going_back_is_refused() {
        let mut r = Recorder::new(Vec::new()).unwrap();
        r.write(5_000, addr("1.2.3.4:5"), &[1]).unwrap();
        r.write(9_000, addr("1.2.3.4:5"), &[1]).unwrap();
        let mut bytes = r.into_inner();
        // Patch the second record's time below the first one.
        let second = HEADER_LEN + RECORD_HEADER_LEN + 1;
        bytes[second..second + 8].copy_from_slice(&0u64.to_le_bytes());
        // First record is at t = 0, second now also 0: fine; make the first later.
        bytes[HEADER_LEN..HEADER_LEN + 8].copy_from_slice(&7u64.to_le_bytes());
        assert!(matches!(
            ReplayLog::from_bytes(bytes),
            Err(ReplayError::TimeBack {
                t_ns: 0,
                prev_ns: 7,
                ..
            })
        ));
    }

    proptest! {
        #[test]
        fn random_logs_never_panic(body in proptest::collection::vec(any::<u8>(), 0..400), cut in 0usize..500) {
            let mut bytes = MAGIC.to_vec();
            bytes.extend_from_slice(&[1, 0, 0, 0, 0, 0, 0, 0]);
            bytes.extend_from_slice(&body);
            let n = bytes.len().min(cut);
            let _ = ReplayLog::from_bytes(bytes[..n].to_vec());
            let _ = ReplayLog::from_bytes(bytes);
        }
    }
}
