//! HTTP dates (RFC 9110 section 5.6.7), as a `Retry-After` header may carry them:
//! - IMF-fixdate, the one senders must use: `Sun, 06 Nov 1994 08:49:37 GMT`;
//! - the obsolete RFC 850 form: `Sunday, 06-Nov-94 08:49:37 GMT` (a two-digit year that
//!   would lie more than 50 years in the future is read as the latest past year with the
//!   same last two digits, as RFC 9110 requires);
//! - the obsolete asctime form: `Sun Nov  6 08:49:37 1994`.
//!
//! Parsing is strict to the grammar (case-sensitive names, single spaces, `GMT`, two-digit
//! fields, a real calendar day, the day name matching the date); anything else is `None`.
//! Times are seconds since the Unix epoch (UTC, no leap seconds; a `:60` second is read as
//! the next second). Nothing here panics, whatever the input.

#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use std::time::{Duration, SystemTime, UNIX_EPOCH};

const SHORT_DAYS: [&str; 7] = ["Sun", "Mon", "Tue", "Wed", "Thu", "Fri", "Sat"];
const LONG_DAYS: [&str; 7] = [
    "Sunday",
    "Monday",
    "Tuesday",
    "Wednesday",
    "Thursday",
    "Friday",
    "Saturday",
];
const MONTHS: [&str; 12] = [
    "Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec",
];

/// The latest time [`format_imf_fixdate`] can write: 9999-12-31 23:59:59 UTC.
pub const MAX_UNIX: i64 = 253_402_300_799;

/// Days from 1970-01-01 to the proleptic Gregorian date `y-m-d` (`m` 1..=12).
fn days_from_civil(y: i64, m: u32, d: u32) -> i64 {
    // Years counted from March, so that the leap day is the last day of a year.
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400; // 0..=399
    let mp = i64::from((m + 9) % 12); // March = 0
    let doy = (153 * mp + 2) / 5 + i64::from(d) - 1; // 0..=365
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy; // 0..=146096
    era * 146_097 + doe - 719_468
}

/// The date `(y, m, d)` of a day count from 1970-01-01 (inverse of [`days_from_civil`]).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    // m is 1..=12 and d 1..=31 by construction.
    (y, m as u32, d as u32)
}

/// 0 = Sunday.
fn weekday(days: i64) -> usize {
    // 1970-01-01 was a Thursday.
    (days + 4).rem_euclid(7) as usize
}

fn is_leap(y: i64) -> bool {
    (y % 4 == 0 && y % 100 != 0) || y % 400 == 0
}

fn days_in_month(y: i64, m: u32) -> u32 {
    match m {
        2 if is_leap(y) => 29,
        2 => 28,
        4 | 6 | 9 | 11 => 30,
        _ => 31,
    }
}

/// `n` ASCII digits exactly, as a number.
fn digits(s: &str, n: usize) -> Option<u32> {
    if s.len() != n || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

fn month(s: &str) -> Option<u32> {
    MONTHS.iter().position(|m| *m == s).map(|i| i as u32 + 1)
}

/// `hh:mm:ss` (00:00:00 to 23:59:60) as seconds of the day.
fn time_of_day(s: &str) -> Option<i64> {
    let mut parts = s.split(':');
    let h = digits(parts.next()?, 2)?;
    let m = digits(parts.next()?, 2)?;
    let sec = digits(parts.next()?, 2)?;
    if parts.next().is_some() || h > 23 || m > 59 || sec > 60 {
        return None;
    }
    Some(i64::from(h) * 3600 + i64::from(m) * 60 + i64::from(sec))
}

/// The Unix time of a checked date and time, with the day name (index into the day
/// lists) required to match.
fn assemble(day_name: usize, y: i64, m: u32, d: u32, secs: i64) -> Option<i64> {
    if !(1..=12).contains(&m) || d == 0 || d > days_in_month(y, m) {
        return None;
    }
    let days = days_from_civil(y, m, d);
    (weekday(days) == day_name).then_some(days * 86_400 + secs)
}

/// `Sun, 06 Nov 1994 08:49:37 GMT`.
fn imf_fixdate(s: &str) -> Option<i64> {
    let (name, rest) = s.split_once(", ")?;
    let wd = SHORT_DAYS.iter().position(|d| *d == name)?;
    let mut f = rest.split(' ');
    let d = digits(f.next()?, 2)?;
    let m = month(f.next()?)?;
    let y = digits(f.next()?, 4)?;
    let t = time_of_day(f.next()?)?;
    if f.next()? != "GMT" || f.next().is_some() {
        return None;
    }
    assemble(wd, i64::from(y), m, d, t)
}

/// `Sunday, 06-Nov-94 08:49:37 GMT`; `now_year` resolves the century.
fn rfc850(s: &str, now_year: i64) -> Option<i64> {
    let (name, rest) = s.split_once(", ")?;
    let wd = LONG_DAYS.iter().position(|d| *d == name)?;
    let mut f = rest.split(' ');
    let mut date = f.next()?.split('-');
    let t = time_of_day(f.next()?)?;
    if f.next()? != "GMT" || f.next().is_some() {
        return None;
    }
    let d = digits(date.next()?, 2)?;
    let m = month(date.next()?)?;
    let yy = i64::from(digits(date.next()?, 2)?);
    if date.next().is_some() {
        return None;
    }
    let mut y = now_year - now_year.rem_euclid(100) + yy;
    if y > now_year + 50 {
        y -= 100;
    }
    assemble(wd, y, m, d, t)
}

/// `Sun Nov  6 08:49:37 1994` (the day space-padded, or two digits).
fn asctime(s: &str) -> Option<i64> {
    // Fixed columns: "Www Mmm DD hh:mm:ss YYYY" (24 bytes). `get` is None off a char
    // boundary, so non-ASCII input cannot panic.
    if s.len() != 24 {
        return None;
    }
    let sp = |i: usize| s.get(i..=i) == Some(" ");
    if !(sp(3) && sp(7) && sp(10) && sp(19)) {
        return None;
    }
    let wd = SHORT_DAYS.iter().position(|d| Some(*d) == s.get(0..3))?;
    let m = month(s.get(4..7)?)?;
    let day = s.get(8..10)?;
    let d = match day.strip_prefix(' ') {
        Some(one) => digits(one, 1)?,
        None => digits(day, 2)?,
    };
    let t = time_of_day(s.get(11..19)?)?;
    let y = digits(s.get(20..24)?, 4)?;
    assemble(wd, i64::from(y), m, d, t)
}

/// The year (UTC) of a Unix time.
fn year_of(unix: i64) -> i64 {
    civil_from_days(unix.div_euclid(86_400)).0
}

/// Parses an HTTP date in any of the three forms into a Unix time. `now_unix` is only
/// used to place an RFC 850 two-digit year.
pub fn parse_http_date(s: &str, now_unix: i64) -> Option<i64> {
    imf_fixdate(s)
        .or_else(|| rfc850(s, year_of(now_unix)))
        .or_else(|| asctime(s))
}

/// Writes a Unix time as an IMF-fixdate; `None` outside year 0000 to 9999.
pub fn format_imf_fixdate(unix: i64) -> Option<String> {
    if !(days_from_civil(0, 1, 1) * 86_400..=MAX_UNIX).contains(&unix) {
        return None;
    }
    let days = unix.div_euclid(86_400);
    let secs = unix.rem_euclid(86_400);
    let (y, m, d) = civil_from_days(days);
    Some(format!(
        "{}, {d:02} {} {y:04} {:02}:{:02}:{:02} GMT",
        SHORT_DAYS.get(weekday(days))?,
        MONTHS.get(m as usize - 1)?,
        secs / 3600,
        secs / 60 % 60,
        secs % 60
    ))
}

/// Seconds since the Unix epoch of a system time (negative before it).
pub fn unix_seconds(t: SystemTime) -> i64 {
    match t.duration_since(UNIX_EPOCH) {
        Ok(d) => i64::try_from(d.as_secs()).unwrap_or(i64::MAX),
        Err(e) => -i64::try_from(e.duration().as_secs()).unwrap_or(i64::MAX),
    }
}

/// How long from `now` until the HTTP date `s`: zero for a date in the past, `None` when
/// `s` is not an HTTP date. Whole seconds (HTTP dates have no fraction); `now`'s fraction
/// is dropped, so the wait may be up to a second longer than exact, never shorter.
pub fn until(s: &str, now: SystemTime) -> Option<Duration> {
    let now = unix_seconds(now);
    let at = parse_http_date(s, now)?;
    Some(Duration::from_secs(
        u64::try_from(at.saturating_sub(now)).unwrap_or(0),
    ))
}

#[cfg(test)]
#[allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]
mod tests;
