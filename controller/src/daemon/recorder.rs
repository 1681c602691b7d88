#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

//! The flight recorder: one fixed-size [`Record`] per cycle (inputs, the solver's clock
//! reads and the output command), written by a non-real-time thread, and the replay that
//! runs a recording through the same step function and compares every command byte for
//! byte. The file format is documented in `docs/controller.md`.

use crate::config::Config;
use crate::mpc::Clock;
use crate::problem::Params;
use crate::supervisor::{Controller, Limits};
use bytemuck::Pod;
use shm_types::ControlCommand;
use std::cell::Cell;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

pub use shm_types::record::{
    FILE_MAGIC, FILE_VERSION, HEADER_LEN, Header, HeaderError, MAX_CLOCK_READS, REC_CLOCK_OVERFLOW,
    REC_HAS_ADVICE, REC_HAS_FRAME, RECORD_LEN, RECORD_MAGIC, Record, RecordError, command_bytes,
};

/// Why a recording could not be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("cannot open recording {}", path.display())]
    Open {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("reading the {HEADER_LEN}-byte header")]
    ReadHeader(#[source] std::io::Error),
    #[error(transparent)]
    Header(#[from] HeaderError),
    #[error(
        "the recording was made with another controller configuration (fingerprint {recorded:#018x}, this config {this:#018x}): pass the --config it was recorded with"
    )]
    Fingerprint { recorded: u64, this: u64 },
    #[error("reading record {index}")]
    ReadRecord {
        index: u64,
        #[source]
        source: std::io::Error,
    },
    #[error("record {index}")]
    Record {
        index: u64,
        #[source]
        source: RecordError,
    },
}

/// Identifies the step's configuration: a recording replays only under the same one.
pub fn config_fingerprint(p: &Params, l: &Limits) -> u64 {
    let text = format!("{p:?}|{l:?}");
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in text.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// A clock that reads CLOCK_MONOTONIC and remembers what it returned (for the recorder).
pub struct RecordingClock {
    reads: [Cell<u64>; MAX_CLOCK_READS],
    n: Cell<u32>,
    overflow: Cell<bool>,
}

impl Default for RecordingClock {
    fn default() -> Self {
        Self {
            reads: [const { Cell::new(0) }; MAX_CLOCK_READS],
            n: Cell::new(0),
            overflow: Cell::new(false),
        }
    }
}

impl RecordingClock {
    pub fn reset(&self) {
        self.n.set(0);
        self.overflow.set(false);
    }

    /// Copies the reads into a record.
    pub fn store(&self, r: &mut Record) {
        let n = (self.n.get() as usize).min(MAX_CLOCK_READS);
        r.n_clock = n as u32;
        for (dst, src) in r.clock.iter_mut().zip(self.reads.iter()).take(n) {
            *dst = src.get();
        }
        if self.overflow.get() {
            r.flags |= REC_CLOCK_OVERFLOW;
        }
    }
}

impl Clock for RecordingClock {
    fn now_ns(&self) -> u64 {
        let t = super::rt::now_ns();
        let n = self.n.get() as usize;
        match self.reads.get(n) {
            Some(c) => {
                c.set(t);
                self.n.set(n as u32 + 1);
            }
            None => self.overflow.set(true),
        }
        t
    }
}

/// A clock that returns a record's reads in order (then the last one again).
pub struct ReplayClock<'a> {
    reads: &'a [u64],
    i: Cell<usize>,
    pub extra_reads: Cell<u32>,
}

impl<'a> ReplayClock<'a> {
    pub fn new(reads: &'a [u64]) -> Self {
        Self {
            reads,
            i: Cell::new(0),
            extra_reads: Cell::new(0),
        }
    }
}

impl Clock for ReplayClock<'_> {
    fn now_ns(&self) -> u64 {
        let i = self.i.get();
        match self.reads.get(i) {
            Some(&t) => {
                self.i.set(i + 1);
                t
            }
            None => {
                self.extra_reads
                    .set(self.extra_reads.get().saturating_add(1));
                self.reads.last().copied().unwrap_or(0)
            }
        }
    }
}

/// Writes the header, then records as they come; flushes at the end.
pub struct RecordWriter<W: Write> {
    out: W,
    pub written: u64,
}

impl<W: Write> RecordWriter<W> {
    pub fn new(mut out: W, header: &Header) -> std::io::Result<Self> {
        out.write_all(&header.to_bytes())?;
        Ok(Self { out, written: 0 })
    }

    pub fn write(&mut self, r: &Record) -> std::io::Result<()> {
        self.out.write_all(r.as_bytes())?;
        self.written += 1;
        Ok(())
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

/// One output that differs in a replay.
#[derive(Debug, Clone, PartialEq)]
pub struct Difference {
    pub cycle: u64,
    pub seq: u64,
    /// Offset of the first differing byte within the command, and how many bytes differ.
    pub first_byte: usize,
    pub bytes_differing: usize,
    /// Names of the differing command fields.
    pub fields: String,
}

/// What a replay found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplayReport {
    pub records: u64,
    pub identical: u64,
    pub differing: u64,
    /// The first few differences (at most 20).
    pub differences: Vec<Difference>,
    /// Cycle gaps (records dropped while recording): (expected cycle, found cycle).
    pub gaps: Vec<(u64, u64)>,
    /// Records whose solver read the clock more often than recorded (not replayable
    /// exactly).
    pub clock_mismatches: u64,
    /// Bytes at the end of the file that do not form a whole record.
    pub trailing_bytes: usize,
}

impl ReplayReport {
    pub fn is_identical(&self) -> bool {
        self.differing == 0 && self.gaps.is_empty() && self.trailing_bytes == 0
    }
}

fn differing_fields(a: &ControlCommand, b: &ControlCommand) -> String {
    let mut f = Vec::new();
    macro_rules! cmp {
        ($($name:ident),*) => { $( if command_bytes_field(&a.$name) != command_bytes_field(&b.$name) { f.push(stringify!($name)); } )* };
    }
    fn command_bytes_field<T: Pod>(v: &T) -> &[u8] {
        bytemuck::bytes_of(v)
    }
    cmp!(
        schema,
        mode,
        seq,
        stamp_ns,
        frame_seq,
        advice_seq,
        frame_age_ns,
        advice_age_ns,
        solve_ns,
        ux,
        uy,
        cost,
        dt,
        solve_status,
        iterations,
        horizon,
        reason,
        infeasible_stage,
        n_obstacles,
        lambda,
        plan_states,
        plan_controls,
        car
    );
    f.join(",")
}

/// Runs a recording through a fresh [`Controller`] built from `cfg` and compares every
/// command with the recorded one, byte for byte.
pub fn replay_reader<R: Read>(cfg: &Config, mut input: R) -> Result<ReplayReport, ReplayError> {
    let mut head = [0u8; HEADER_LEN];
    input
        .read_exact(&mut head)
        .map_err(ReplayError::ReadHeader)?;
    let header = Header::from_bytes(&head)?;
    let params = Params::from_config(cfg);
    let limits = Limits::from_config(cfg);
    let fp = config_fingerprint(&params, &limits);
    if header.fingerprint != fp {
        return Err(ReplayError::Fingerprint {
            recorded: header.fingerprint,
            this: fp,
        });
    }
    let mut ctl = Controller::new(&params, &limits);
    let mut report = ReplayReport::default();
    let mut buf = vec![0u8; RECORD_LEN];
    let mut out = ControlCommand::default();
    let mut expect_cycle: Option<u64> = None;
    loop {
        let got = read_full(&mut input, &mut buf).map_err(|source| ReplayError::ReadRecord {
            index: report.records,
            source,
        })?;
        if got == 0 {
            break;
        }
        if got < RECORD_LEN {
            report.trailing_bytes = got;
            break;
        }
        let rec = Record::from_bytes(&buf).map_err(|source| ReplayError::Record {
            index: report.records,
            source,
        })?;
        if let Some(c) = expect_cycle
            && rec.cycle != c
        {
            report.gaps.push((c, rec.cycle));
        }
        expect_cycle = Some(rec.cycle.wrapping_add(1));
        report.records += 1;
        // Record::from_bytes refused n_clock > MAX_CLOCK_READS: the slice always exists.
        debug_assert!(rec.n_clock as usize <= MAX_CLOCK_READS);
        let n_clock = (rec.n_clock as usize).min(MAX_CLOCK_READS);
        let clock = ReplayClock::new(rec.clock.get(..n_clock).unwrap_or(&[]));
        let frame = (rec.flags & REC_HAS_FRAME != 0).then_some(&rec.frame);
        let advice = (rec.flags & REC_HAS_ADVICE != 0).then_some(&rec.advice);
        ctl.step(frame, advice, rec.now_ns, &clock, &mut out);
        if clock.extra_reads.get() > 0 || rec.flags & REC_CLOCK_OVERFLOW != 0 {
            report.clock_mismatches += 1;
        }
        let a = command_bytes(&out);
        let b = command_bytes(&rec.command);
        if a == b {
            report.identical += 1;
        } else {
            report.differing += 1;
            if report.differences.len() < 20 {
                let first = a.iter().zip(b).position(|(x, y)| x != y).unwrap_or(0);
                let n = a.iter().zip(b).filter(|(x, y)| x != y).count();
                report.differences.push(Difference {
                    cycle: rec.cycle,
                    seq: rec.command.seq,
                    first_byte: first,
                    bytes_differing: n,
                    fields: differing_fields(&out, &rec.command),
                });
            }
        }
    }
    Ok(report)
}

fn read_full<R: Read>(r: &mut R, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut at = 0;
    while at < buf.len() {
        let Some(rest) = buf.get_mut(at..) else { break };
        match r.read(rest) {
            Ok(0) => break,
            Ok(k) => at += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(at)
}

/// [`replay_reader`] on a file.
pub fn replay_file(cfg: &Config, path: &Path) -> Result<ReplayReport, ReplayError> {
    let f = std::fs::File::open(path).map_err(|source| ReplayError::Open {
        path: path.to_path_buf(),
        source,
    })?;
    replay_reader(cfg, std::io::BufReader::with_capacity(1 << 20, f))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn header_round_trips_and_rejects_bad_input() {
        let h = Header::new(0x1234_5678_9abc_def0, 10_000_000, 42);
        assert_eq!(Header::from_bytes(&h.to_bytes()).unwrap(), h);
        let mut b = h.to_bytes();
        b[0] = b'X';
        let e = Header::from_bytes(&b).unwrap_err();
        assert_eq!(e, HeaderError::Magic);
        assert!(e.to_string().contains("magic"), "{e}");
        let mut b = h.to_bytes();
        b[12] ^= 1;
        let e = Header::from_bytes(&b).unwrap_err();
        assert_eq!(
            e,
            HeaderError::RecordLength {
                record_len: RECORD_LEN as u32 ^ 1
            }
        );
        assert!(e.to_string().contains("record length"), "{e}");
        let e = Header::from_bytes(&b[..10]).unwrap_err();
        assert_eq!(e, HeaderError::Short { len: 10 });
        assert!(e.to_string().contains("shorter"), "{e}");
    }

    #[test]
    fn differing_fields_names_the_car_command() {
        let a = ControlCommand::default();
        let mut b = a;
        b.car.valid = 1;
        assert_eq!(differing_fields(&a, &b), "car");
        b.ux = 1.0;
        assert_eq!(differing_fields(&a, &b), "ux,car");
        assert_eq!(differing_fields(&a, &a), "");
    }

    /// The error and its sources, as `{:#}` prints them through anyhow.
    fn chain(e: &ReplayError) -> String {
        super::super::rt::error_chain(e)
    }

    #[test]
    fn replay_refuses_foreign_and_truncated_files_naming_what_was_expected() {
        let cfg = Config::default();
        let p = Params::from_config(&cfg);
        let l = Limits::from_config(&cfg);
        let header = Header::new(config_fingerprint(&p, &l), 1, 0).to_bytes();

        // A file of another format: the header's magic is named.
        let mut foreign = header;
        foreign[..8].copy_from_slice(b"PNG\r\n\x1a\n\0");
        let e = replay_reader(&cfg, &foreign[..]).unwrap_err();
        assert!(
            matches!(e, ReplayError::Header(HeaderError::Magic)),
            "{e:?}"
        );
        assert!(chain(&e).contains("\"CORRAREC\""), "{}", chain(&e));

        // A file cut inside the header: the read error is the source, the header's
        // length is named.
        let e = replay_reader(&cfg, &header[..10]).unwrap_err();
        let ReplayError::ReadHeader(io) = &e else {
            panic!("expected ReadHeader, got {e:?}")
        };
        assert_eq!(io.kind(), std::io::ErrorKind::UnexpectedEof);
        let text = chain(&e);
        assert!(
            text.starts_with(&format!("reading the {HEADER_LEN}-byte header: ")),
            "{text}"
        );

        // A whole record with a foreign magic: its index and the expected magic.
        let mut bytes = header.to_vec();
        let rec = Record {
            magic: u32::from_le_bytes(*b"XREC"),
            ..Record::default()
        };
        bytes.extend_from_slice(rec.as_bytes());
        let e = replay_reader(&cfg, &bytes[..]).unwrap_err();
        assert!(
            matches!(
                e,
                ReplayError::Record {
                    index: 0,
                    source: RecordError::Magic { .. }
                }
            ),
            "{e:?}"
        );
        let text = chain(&e);
        assert!(
            text.starts_with("record 0: record magic ") && text.contains("(\"CREC\")"),
            "{text}"
        );

        // A record claiming more clock reads than a record holds.
        let mut bytes = header.to_vec();
        let rec = Record {
            n_clock: MAX_CLOCK_READS as u32 + 1,
            ..Record::default()
        };
        bytes.extend_from_slice(rec.as_bytes());
        let e = replay_reader(&cfg, &bytes[..]).unwrap_err();
        assert!(
            chain(&e).contains(&format!("exceeds {MAX_CLOCK_READS}")),
            "{}",
            chain(&e)
        );

        // A missing file: the path and the OS error.
        let missing =
            std::env::temp_dir().join(format!("corra-missing-{}.rec", std::process::id()));
        let e = replay_file(&cfg, &missing).unwrap_err();
        let ReplayError::Open { source, .. } = &e else {
            panic!("expected Open, got {e:?}")
        };
        assert_eq!(source.kind(), std::io::ErrorKind::NotFound);
        assert!(
            chain(&e).starts_with(&format!("cannot open recording {}: ", missing.display())),
            "{}",
            chain(&e)
        );
    }

    #[test]
    fn record_round_trips() {
        let mut r = Record {
            cycle: 7,
            now_ns: 99,
            ..Record::default()
        };
        r.command.ux = -1.5;
        r.frame.ego.x = 3.0;
        let back = Record::from_bytes(r.as_bytes()).unwrap();
        assert_eq!(*back, r);
    }

    proptest! {
        #[test]
        fn parsers_never_panic_on_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = Header::from_bytes(&bytes);
            let _ = Record::from_bytes(&bytes);
            let cfg = Config::default();
            let _ = replay_reader(&cfg, &bytes[..]);
        }

        #[test]
        fn replay_never_panics_on_a_valid_header_and_garbage_records(
            tail in proptest::collection::vec(any::<u8>(), 0..(2 * RECORD_LEN))
        ) {
            let cfg = Config::default();
            let p = Params::from_config(&cfg);
            let l = Limits::from_config(&cfg);
            let mut bytes = Header::new(config_fingerprint(&p, &l), 1, 0).to_bytes().to_vec();
            bytes.extend_from_slice(&tail);
            let _ = replay_reader(&cfg, &bytes[..]);
        }
    }
}
