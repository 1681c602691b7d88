//! The car's command on the wire: one fixed-size UDP datagram per controller cycle, from
//! the controller's output adapter (`[output] udp`, `docs/output.md`) to a program on the
//! vehicle, and the rule that program applies to what it receives ([`Watchdog`]).
//!
//! No iceoryx2 here: a car-side receiver or the simulator links this module alone.
//!
//! # Datagram
//!
//! [`WIRE_LEN`] = 64 bytes, every field little-endian:
//!
//! | offset | type | field |
//! |---|---|---|
//! | 0 | 4 bytes | magic `CORC` ([`WIRE_MAGIC`]) |
//! | 4 | u16 | version ([`WIRE_VERSION`] = 1) |
//! | 6 | u16 | flags, reserved: sent as 0, ignored by the decoder |
//! | 8 | u64 | sequence: the command's `seq`, +1 per controller cycle |
//! | 16 | u64 | stamp, ns: CLOCK_MONOTONIC of the controller's cycle start (the controller's host clock) |
//! | 24 | u32 | mode: the command's `MODE_*` |
//! | 28 | u32 | plan validity: 1 the command below was computed from a plan, 0 none (stop) |
//! | 32 | f64 | longitudinal acceleration, m/s^2 |
//! | 40 | f64 | front-wheel steering angle, rad (positive towards +y, left) |
//! | 48 | f64 | speed setpoint one plan step ahead, m/s |
//! | 56 | 8 bytes | reserved: sent as 0, ignored by the decoder |
//!
//! The validity sits before the three floats so that every field is naturally aligned: a
//! C struct on the car can mirror the datagram without packing attributes.
//!
//! [`decode`] refuses a datagram of another length, magic or version, a validity other
//! than 0 or 1, and a non-finite acceleration, steering angle or speed; each error names
//! what it found and what it expected.
//!
//! # Receiver rule
//!
//! A car applies a command only while it is fresh and valid ([`Watchdog`], timeout `T`,
//! [`DEFAULT_TIMEOUT_NS`] = 100 ms, ten periods at 100 Hz):
//!
//! 1. A datagram whose sequence is not above the last accepted one is dropped and
//!    counted (a late or duplicated datagram never replaces a newer command). After `T`
//!    without an accepted datagram any sequence is accepted again: a restarted controller
//!    counts from 1.
//! 2. The command to apply is the last accepted datagram, when it arrived less than `T`
//!    ago (by the receiver's clock: the stamp is the controller host's clock and is not
//!    compared), has validity 1 and mode `MODE_NORMAL` or `MODE_MINIMUM_RISK`.
//! 3. Otherwise the car stops: nothing received yet, silence for `T` or more, or a last
//!    datagram that is not a valid command (`MODE_WAITING`, validity 0). A datagram that
//!    is not a valid command stops the car at once; it never extends the life of an
//!    earlier valid one.

use crate::{ControlCommand, MODE_MINIMUM_RISK, MODE_NORMAL};

/// Magic of every datagram: ASCII "CORC".
pub const WIRE_MAGIC: [u8; 4] = *b"CORC";
/// Version of the datagram format.
pub const WIRE_VERSION: u16 = 1;
/// Bytes of one datagram.
pub const WIRE_LEN: usize = 64;
/// The receiver's default timeout `T`, ns (100 ms: ten controller periods at 100 Hz).
pub const DEFAULT_TIMEOUT_NS: u64 = 100_000_000;

/// The decoded fields of one datagram.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Wire {
    /// The command's `seq`.
    pub seq: u64,
    /// CLOCK_MONOTONIC of the controller's cycle start, ns.
    pub stamp_ns: u64,
    /// The command's `MODE_*`.
    pub mode: u32,
    /// Plan validity: 1 the three values were computed from a plan, 0 none.
    pub valid: u32,
    /// Longitudinal acceleration, m/s^2.
    pub accel: f64,
    /// Front-wheel steering angle, rad.
    pub steer: f64,
    /// Speed setpoint one plan step ahead, m/s.
    pub speed: f64,
}

impl Wire {
    /// The datagram of a controller command: its sequence, stamp and mode and its car
    /// command. A car command that could not be decoded (validity other than 1, or a
    /// non-finite value) goes out as validity 0 with zeros: the car stops.
    pub fn from_command(c: &ControlCommand) -> Self {
        let car = &c.car;
        let usable = car.valid == 1
            && car.accel.is_finite()
            && car.steer.is_finite()
            && car.speed.is_finite();
        let (accel, steer, speed, valid) = if usable {
            (car.accel, car.steer, car.speed, 1)
        } else {
            (0.0, 0.0, 0.0, 0)
        };
        Self {
            seq: c.seq,
            stamp_ns: c.stamp_ns,
            mode: c.mode,
            valid,
            accel,
            steer,
            speed,
        }
    }

    /// A command a car may apply: validity 1 and mode `MODE_NORMAL` or `MODE_MINIMUM_RISK`.
    pub fn is_valid_command(&self) -> bool {
        self.valid == 1 && matches!(self.mode, MODE_NORMAL | MODE_MINIMUM_RISK)
    }
}

/// A datagram that cannot be decoded: what was found, and what was expected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("car command datagram: expected {WIRE_LEN} bytes, got {len}")]
    Length { len: usize },
    #[error(
        "car command datagram: magic \"{}\", expected \"CORC\"",
        found.escape_ascii()
    )]
    Magic { found: [u8; 4] },
    #[error("car command datagram: version {version} unsupported, expected {WIRE_VERSION}")]
    Version { version: u16 },
    #[error("car command datagram: validity {valid}, expected 0 or 1")]
    Validity { valid: u32 },
    #[error("car command datagram: {field} = {value}, expected a finite number")]
    NonFinite { field: &'static str, value: f64 },
}

/// Writes the datagram of `w` into `out`.
pub fn encode(w: &Wire, out: &mut [u8; WIRE_LEN]) {
    *out = [0; WIRE_LEN];
    out[0..4].copy_from_slice(&WIRE_MAGIC);
    out[4..6].copy_from_slice(&WIRE_VERSION.to_le_bytes());
    out[8..16].copy_from_slice(&w.seq.to_le_bytes());
    out[16..24].copy_from_slice(&w.stamp_ns.to_le_bytes());
    out[24..28].copy_from_slice(&w.mode.to_le_bytes());
    out[28..32].copy_from_slice(&w.valid.to_le_bytes());
    out[32..40].copy_from_slice(&w.accel.to_le_bytes());
    out[40..48].copy_from_slice(&w.steer.to_le_bytes());
    out[48..56].copy_from_slice(&w.speed.to_le_bytes());
}

/// `N` bytes of `b` from `at` (the offsets are the constants of [`decode`], within
/// [`WIRE_LEN`]).
fn field<const N: usize>(b: &[u8; WIRE_LEN], at: usize) -> [u8; N] {
    let mut a = [0u8; N];
    a.copy_from_slice(&b[at..at + N]);
    a
}

/// Parses one datagram.
pub fn decode(bytes: &[u8]) -> Result<Wire, WireError> {
    let b: &[u8; WIRE_LEN] = bytes
        .try_into()
        .map_err(|_| WireError::Length { len: bytes.len() })?;
    let magic = field::<4>(b, 0);
    if magic != WIRE_MAGIC {
        return Err(WireError::Magic { found: magic });
    }
    let version = u16::from_le_bytes(field(b, 4));
    if version != WIRE_VERSION {
        return Err(WireError::Version { version });
    }
    let w = Wire {
        seq: u64::from_le_bytes(field(b, 8)),
        stamp_ns: u64::from_le_bytes(field(b, 16)),
        mode: u32::from_le_bytes(field(b, 24)),
        valid: u32::from_le_bytes(field(b, 28)),
        accel: f64::from_le_bytes(field(b, 32)),
        steer: f64::from_le_bytes(field(b, 40)),
        speed: f64::from_le_bytes(field(b, 48)),
    };
    if w.valid > 1 {
        return Err(WireError::Validity { valid: w.valid });
    }
    for (field, value) in [
        ("acceleration", w.accel),
        ("steering", w.steer),
        ("speed", w.speed),
    ] {
        if !value.is_finite() {
            return Err(WireError::NonFinite { field, value });
        }
    }
    Ok(w)
}

/// Why a receiver stops the car.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// No datagram accepted yet.
    NothingReceived,
    /// The last accepted datagram arrived `T` or more ago.
    Timeout,
    /// The last accepted datagram is not a valid command (validity 0 or a mode without
    /// a command).
    NotValid,
}

/// What the car does now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    /// Apply this command.
    Apply(Wire),
    /// Stop the car.
    Stop(StopReason),
}

/// Counts of a [`Watchdog`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WatchdogCounts {
    /// Datagrams accepted.
    pub accepted: u64,
    /// Datagrams dropped because their sequence was not above the last accepted one.
    pub reordered: u64,
}

/// The car-side receiver rule (module doc): feed it every decoded datagram with its
/// arrival time, ask it what to apply.
#[derive(Debug, Clone)]
pub struct Watchdog {
    timeout_ns: u64,
    /// The last accepted datagram and its arrival time, ns.
    last: Option<(Wire, u64)>,
    counts: WatchdogCounts,
}

impl Watchdog {
    /// A receiver that stops the car `timeout_ns` after the last accepted datagram.
    pub fn new(timeout_ns: u64) -> Self {
        Self {
            timeout_ns,
            last: None,
            counts: WatchdogCounts::default(),
        }
    }

    pub fn timeout_ns(&self) -> u64 {
        self.timeout_ns
    }

    pub fn counts(&self) -> WatchdogCounts {
        self.counts
    }

    /// Takes a datagram that arrived at `now_ns`; false when it is dropped (its sequence
    /// is not above the last accepted one, which arrived less than `T` ago).
    pub fn accept(&mut self, w: Wire, now_ns: u64) -> bool {
        if let Some((last, at)) = &self.last {
            let silent = now_ns.saturating_sub(*at) >= self.timeout_ns;
            if w.seq <= last.seq && !silent {
                self.counts.reordered += 1;
                return false;
            }
        }
        self.last = Some((w, now_ns));
        self.counts.accepted += 1;
        true
    }

    /// What to do at `now_ns`.
    pub fn command(&self, now_ns: u64) -> Decision {
        match &self.last {
            None => Decision::Stop(StopReason::NothingReceived),
            Some((_, at)) if now_ns.saturating_sub(*at) >= self.timeout_ns => {
                Decision::Stop(StopReason::Timeout)
            }
            Some((w, _)) if !w.is_valid_command() => Decision::Stop(StopReason::NotValid),
            Some((w, _)) => Decision::Apply(*w),
        }
    }
}

impl Default for Watchdog {
    fn default() -> Self {
        Self::new(DEFAULT_TIMEOUT_NS)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{CarCommand, MODE_WAITING};
    use proptest::prelude::*;

    const MS: u64 = 1_000_000;

    fn known() -> Wire {
        Wire {
            seq: 0x0102_0304_0506_0708,
            stamp_ns: 1_000_000_000,
            mode: MODE_NORMAL,
            valid: 1,
            accel: 1.5,
            steer: -0.25,
            speed: 10.0,
        }
    }

    /// The datagram of `known()`, written out by hand from the table in the module doc.
    #[rustfmt::skip]
    const GOLDEN: [u8; WIRE_LEN] = [
        b'C', b'O', b'R', b'C',                         // 0: magic
        0x01, 0x00,                                     // 4: version 1
        0x00, 0x00,                                     // 6: flags
        0x08, 0x07, 0x06, 0x05, 0x04, 0x03, 0x02, 0x01, // 8: seq
        0x00, 0xca, 0x9a, 0x3b, 0x00, 0x00, 0x00, 0x00, // 16: stamp 1e9 ns
        0x01, 0x00, 0x00, 0x00,                         // 24: MODE_NORMAL
        0x01, 0x00, 0x00, 0x00,                         // 28: valid
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xf8, 0x3f, // 32: 1.5
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xd0, 0xbf, // 40: -0.25
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x24, 0x40, // 48: 10.0
        0, 0, 0, 0, 0, 0, 0, 0,                         // 56: reserved
    ];

    #[test]
    fn a_known_command_encodes_to_the_golden_bytes_and_back() {
        let mut b = [0xffu8; WIRE_LEN];
        encode(&known(), &mut b);
        assert_eq!(b, GOLDEN);
        assert_eq!(decode(&GOLDEN), Ok(known()));
    }

    #[test]
    fn decoding_names_what_was_wrong_and_what_was_expected() {
        let e = decode(&GOLDEN[..12]).unwrap_err();
        assert_eq!(e, WireError::Length { len: 12 });
        assert_eq!(
            e.to_string(),
            "car command datagram: expected 64 bytes, got 12"
        );

        let mut b = GOLDEN;
        b[..4].copy_from_slice(b"XY\x00Z");
        let e = decode(&b).unwrap_err();
        assert_eq!(
            e.to_string(),
            "car command datagram: magic \"XY\\x00Z\", expected \"CORC\""
        );

        let mut b = GOLDEN;
        b[4] = 7;
        let e = decode(&b).unwrap_err();
        assert_eq!(e, WireError::Version { version: 7 });
        assert_eq!(
            e.to_string(),
            "car command datagram: version 7 unsupported, expected 1"
        );

        let mut b = GOLDEN;
        b[28] = 2;
        assert_eq!(decode(&b), Err(WireError::Validity { valid: 2 }));

        for (at, name) in [(32, "acceleration"), (40, "steering"), (48, "speed")] {
            let mut b = GOLDEN;
            b[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
            let e = decode(&b).unwrap_err();
            assert!(
                matches!(e, WireError::NonFinite { field, .. } if field == name),
                "{e:?}"
            );
            assert_eq!(
                e.to_string(),
                format!("car command datagram: {name} = NaN, expected a finite number")
            );
        }
    }

    #[test]
    fn reserved_bytes_are_ignored() {
        let mut b = GOLDEN;
        b[6] = 0xaa;
        b[60] = 0x55;
        assert_eq!(decode(&b), Ok(known()));
    }

    #[test]
    fn from_command_takes_the_car_command_or_sends_stop() {
        let mut c = ControlCommand {
            seq: 9,
            stamp_ns: 77,
            mode: MODE_MINIMUM_RISK,
            car: CarCommand {
                accel: -3.0,
                steer: 0.1,
                speed: 4.0,
                valid: 1,
                _pad: 0,
            },
            ..ControlCommand::default()
        };
        let w = Wire::from_command(&c);
        assert_eq!(
            w,
            Wire {
                seq: 9,
                stamp_ns: 77,
                mode: MODE_MINIMUM_RISK,
                valid: 1,
                accel: -3.0,
                steer: 0.1,
                speed: 4.0
            }
        );
        assert!(w.is_valid_command());
        c.car.steer = f64::INFINITY;
        let w = Wire::from_command(&c);
        assert_eq!((w.valid, w.accel, w.steer, w.speed), (0, 0.0, 0.0, 0.0));
        assert!(!w.is_valid_command());
        // The default command (waiting, car command invalid) encodes and decodes.
        let w = Wire::from_command(&ControlCommand::default());
        let mut b = [0u8; WIRE_LEN];
        encode(&w, &mut b);
        assert_eq!(decode(&b), Ok(w));
        assert_eq!((w.mode, w.valid), (MODE_WAITING, 0));
    }

    fn valid_at(seq: u64) -> Wire {
        Wire { seq, ..known() }
    }

    #[test]
    fn receiver_stops_exactly_t_after_the_last_command() {
        let t = 100 * MS;
        let mut wd = Watchdog::new(t);
        assert_eq!(wd.command(0), Decision::Stop(StopReason::NothingReceived));
        // Commands every 10 ms for 1 s, the decision checked between them.
        for i in 0..100u64 {
            let now = i * 10 * MS;
            assert!(wd.accept(valid_at(i + 1), now));
            assert_eq!(wd.command(now), Decision::Apply(valid_at(i + 1)));
            assert_eq!(wd.command(now + 9 * MS), Decision::Apply(valid_at(i + 1)));
        }
        let last = 990 * MS;
        // Then silence: the last command holds until just before T, stop from T on.
        assert_eq!(wd.command(last + t - 1), Decision::Apply(valid_at(100)));
        assert_eq!(wd.command(last + t), Decision::Stop(StopReason::Timeout));
        assert_eq!(
            wd.command(last + 10 * t),
            Decision::Stop(StopReason::Timeout)
        );
        assert_eq!(
            wd.counts(),
            WatchdogCounts {
                accepted: 100,
                reordered: 0
            }
        );
    }

    #[test]
    fn reordered_and_duplicated_datagrams_are_dropped_and_counted() {
        let t = 100 * MS;
        let mut wd = Watchdog::new(t);
        assert!(wd.accept(valid_at(5), 0));
        assert!(!wd.accept(valid_at(4), MS), "older sequence");
        assert!(!wd.accept(valid_at(5), 2 * MS), "duplicate");
        assert_eq!(wd.command(3 * MS), Decision::Apply(valid_at(5)));
        // A dropped datagram does not refresh the timeout.
        assert!(!wd.accept(valid_at(3), 90 * MS));
        assert_eq!(wd.command(t), Decision::Stop(StopReason::Timeout));
        assert!(wd.accept(valid_at(7), t + MS));
        assert_eq!(wd.command(t + MS), Decision::Apply(valid_at(7)));
        assert_eq!(
            wd.counts(),
            WatchdogCounts {
                accepted: 2,
                reordered: 3
            }
        );
        // After T of silence a restarted controller's sequence (from 1) is accepted.
        assert!(wd.accept(valid_at(1), 2 * t + MS));
        assert_eq!(wd.command(2 * t + MS), Decision::Apply(valid_at(1)));
    }

    #[test]
    fn invalid_plans_stop_at_once_and_do_not_refresh_the_watchdog() {
        let t = 100 * MS;
        let mut wd = Watchdog::new(t);
        assert!(wd.accept(valid_at(1), 0));
        assert_eq!(wd.command(MS), Decision::Apply(valid_at(1)));
        let invalid = |seq, mode, valid| Wire {
            seq,
            mode,
            valid,
            ..known()
        };
        // Validity 0, then a valid flag in a mode without a command, every 10 ms.
        for i in 0..30u64 {
            let w = if i % 2 == 0 {
                invalid(i + 2, MODE_NORMAL, 0)
            } else {
                invalid(i + 2, MODE_WAITING, 1)
            };
            assert!(wd.accept(w, (i + 1) * 10 * MS));
            assert_eq!(
                wd.command((i + 1) * 10 * MS),
                Decision::Stop(StopReason::NotValid)
            );
        }
        // No valid command for 300 ms: never applied again, at no time.
        for now in (0..400).map(|k| k * MS + 10 * MS) {
            assert!(!matches!(wd.command(now), Decision::Apply(_)), "at {now}");
        }
        // A valid command applies again at once.
        assert!(wd.accept(valid_at(100), 400 * MS));
        assert_eq!(wd.command(400 * MS), Decision::Apply(valid_at(100)));
    }

    fn finite() -> impl Strategy<Value = f64> {
        prop::num::f64::NORMAL | prop::num::f64::SUBNORMAL | prop::num::f64::ZERO
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..130)) {
            let _ = decode(&bytes);
        }

        #[test]
        fn arbitrary_64_byte_datagrams_never_panic_and_reencode(
            tail in prop::collection::vec(any::<u8>(), WIRE_LEN - 6)
        ) {
            let mut b = [0u8; WIRE_LEN];
            b[..4].copy_from_slice(&WIRE_MAGIC);
            b[4..6].copy_from_slice(&WIRE_VERSION.to_le_bytes());
            b[6..].copy_from_slice(&tail);
            if let Ok(w) = decode(&b) {
                let mut again = [0u8; WIRE_LEN];
                encode(&w, &mut again);
                prop_assert_eq!(decode(&again), Ok(w));
            }
        }

        #[test]
        fn every_encoded_value_decodes_to_itself(
            seq in any::<u64>(), stamp_ns in any::<u64>(), mode in any::<u32>(),
            valid in 0u32..=1, accel in finite(), steer in finite(), speed in finite(),
        ) {
            let w = Wire { seq, stamp_ns, mode, valid, accel, steer, speed };
            let mut b = [0u8; WIRE_LEN];
            encode(&w, &mut b);
            let back = decode(&b);
            prop_assert_eq!(&back, &Ok(w));
            // Bit for bit (0.0 and -0.0 differ on the wire and must survive).
            let back = back.unwrap_or_default();
            prop_assert_eq!(back.accel.to_bits(), accel.to_bits());
            prop_assert_eq!(back.steer.to_bits(), steer.to_bits());
            prop_assert_eq!(back.speed.to_bits(), speed.to_bits());
        }
    }
}
