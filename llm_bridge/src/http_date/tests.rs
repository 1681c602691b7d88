use super::*;
use proptest::prelude::*;

/// 2026-12-13 01:10:00 UTC (the reference "now" of the tests; Python's
/// `calendar.timegm`).
const NOW: i64 = 1_797_124_200;

/// Unix times of known dates (Python's `email.utils` + `calendar.timegm`, RFC 9110's
/// example, MDN's example).
const KNOWN: [(&str, i64); 7] = [
    ("Sun, 06 Nov 1994 08:49:37 GMT", 784_111_777),
    ("Wed, 21 Oct 2015 07:28:00 GMT", 1_445_412_480),
    ("Thu, 01 Jan 1970 00:00:00 GMT", 0),
    ("Wed, 31 Dec 1969 23:59:59 GMT", -1),
    ("Tue, 29 Feb 2000 12:00:00 GMT", 951_825_600),
    ("Mon, 01 Mar 2100 00:00:00 GMT", 4_107_542_400),
    ("Fri, 31 Dec 9999 23:59:59 GMT", MAX_UNIX),
];

#[test]
fn known_imf_fixdates() {
    for (s, t) in KNOWN {
        assert_eq!(parse_http_date(s, NOW), Some(t), "{s}");
        assert_eq!(format_imf_fixdate(t).as_deref(), Some(s), "{t}");
    }
    // Year 0 of the proleptic Gregorian calendar was a Saturday, 62167219200 s before
    // the epoch (719528 days).
    assert_eq!(
        parse_http_date("Sat, 01 Jan 0000 00:00:00 GMT", NOW),
        Some(-62_167_219_200)
    );
    // The leap second reads as the next second.
    assert_eq!(
        parse_http_date("Sat, 31 Dec 2016 23:59:60 GMT", NOW),
        parse_http_date("Sun, 01 Jan 2017 00:00:00 GMT", NOW)
    );
}

#[test]
fn the_three_forms_of_rfc_9110_name_the_same_instant() {
    for s in [
        "Sun, 06 Nov 1994 08:49:37 GMT",
        "Sunday, 06-Nov-94 08:49:37 GMT",
        "Sun Nov  6 08:49:37 1994",
        "Sun Nov 06 08:49:37 1994",
    ] {
        assert_eq!(parse_http_date(s, NOW), Some(784_111_777), "{s}");
    }
    assert_eq!(
        parse_http_date("Thu Oct 29 12:00:00 2026", NOW),
        parse_http_date("Thu, 29 Oct 2026 12:00:00 GMT", NOW)
    );
}

#[test]
fn rfc850_two_digit_years_are_placed_within_50_years_ahead() {
    // From 2026: 76 is 2076 (50 years ahead), 77 would be 2077 (51 ahead) so it is 1977.
    assert_eq!(
        parse_http_date("Wednesday, 01-Jan-76 00:00:00 GMT", NOW),
        parse_http_date("Wed, 01 Jan 2076 00:00:00 GMT", NOW)
    );
    assert_eq!(
        parse_http_date("Saturday, 01-Jan-77 00:00:00 GMT", NOW),
        parse_http_date("Sat, 01 Jan 1977 00:00:00 GMT", NOW)
    );
    assert_eq!(
        parse_http_date("Sunday, 13-Dec-26 01:10:00 GMT", NOW),
        Some(NOW)
    );
    // The same text read in 1994 is 1926 (2026 is more than 50 years after 1994), which
    // was not a Sunday: rejected.
    assert_eq!(
        parse_http_date("Sunday, 13-Dec-26 01:10:00 GMT", 784_111_777),
        None
    );
}

#[test]
fn malformed_dates_are_refused() {
    for s in [
        "",
        "GMT",
        "2",
        "Sun, 06 Nov 1994 08:49:37",        // no zone
        "Sun, 06 Nov 1994 08:49:37 UTC",    // zone must be GMT
        "Sun, 06 Nov 1994 08:49:37 GMT x",  // trailing
        "Sun, 6 Nov 1994 08:49:37 GMT",     // day must be 2 digits
        "Sun,  06 Nov 1994 08:49:37 GMT",   // double space
        "Sun, 06 nov 1994 08:49:37 GMT",    // month is case-sensitive
        "sun, 06 Nov 1994 08:49:37 GMT",    // so is the day name
        "Mon, 06 Nov 1994 08:49:37 GMT",    // wrong day name
        "Sun, 06 Nov 94 08:49:37 GMT",      // IMF needs 4 digits
        "Sun, 06 Nov 1994 24:00:00 GMT",    // hour
        "Sun, 06 Nov 1994 08:60:00 GMT",    // minute
        "Sun, 06 Nov 1994 08:49:61 GMT",    // second
        "Sun, 06 Nov 1994 8:49:37 GMT",     // 2-digit hour
        "Sun, 06 Nov 1994 08:49 GMT",       // no seconds
        "Sun, 06 Nov 1994 08:49:37:00 GMT", // extra field
        "Sun, 00 Nov 1994 08:49:37 GMT",    // day 0
        "Thu, 31 Nov 1994 08:49:37 GMT",    // November has 30 days
        "Mon, 29 Feb 2100 00:00:00 GMT",    // 2100 is not a leap year
        "Thu, 01 Mar 2100 00:00:00 GMT",    // 2100-03-01 was a Monday
        "Sun, +6 Nov 1994 08:49:37 GMT",    // sign
        "Sun, 06 Nov +994 08:49:37 GMT",
        "Sun, 06-Nov-94 08:49:37 GMT", // RFC 850 needs the long day name
        "Sunday, 06-Nov-1994 08:49:37 GMT", // and a 2-digit year
        "Sunday, 06 Nov 1994 08:49:37 GMT",
        "Sun Nov 6 08:49:37 1994", // asctime pads the day to 2 columns
        "Sun Nov  6 08:49:37 94",
        "Sun Nov  6 08:49:37 1994 ",
        "Sun, 06 Nov 1994 08:49:37 GMT\u{e9}",
        "Sun Nov 6\u{e9}08:49:37 1994", // 24 bytes, a column inside a character
        "Sun Nov  6 08:49:3\u{e9}1994",
        "\u{1F600}\u{1F600}\u{1F600}\u{1F600}\u{1F600}\u{1F600}", // 24 bytes
    ] {
        assert_eq!(parse_http_date(s, NOW), None, "{s:?}");
    }
}

#[test]
fn until_is_the_time_left_and_zero_for_the_past() {
    let now = UNIX_EPOCH + Duration::from_secs(NOW as u64);
    assert_eq!(
        until("Sun, 13 Dec 2026 01:10:30 GMT", now),
        Some(Duration::from_secs(30))
    );
    assert_eq!(
        until("Sun, 13 Dec 2026 01:10:00 GMT", now),
        Some(Duration::ZERO)
    );
    assert_eq!(
        until("Sun, 06 Nov 1994 08:49:37 GMT", now),
        Some(Duration::ZERO)
    );
    assert_eq!(until("soon", now), None);
    // A fraction of a second on the clock: the wait is counted from the whole second.
    assert_eq!(
        until(
            "Sun, 13 Dec 2026 01:10:01 GMT",
            now + Duration::from_millis(400)
        ),
        Some(Duration::from_secs(1))
    );
    assert_eq!(unix_seconds(UNIX_EPOCH - Duration::from_secs(5)), -5);
}

#[test]
fn formatting_is_refused_outside_four_digit_years() {
    assert_eq!(format_imf_fixdate(MAX_UNIX + 1), None);
    assert_eq!(format_imf_fixdate(-62_167_219_201), None);
    assert!(format_imf_fixdate(-62_167_219_200).is_some());
}

/// An independent reference: the date of a Unix time by counting whole years and months
/// from 1970 (slow, obviously right).
fn naive_civil(unix: i64) -> (i64, u32, u32, i64) {
    let mut days = unix.div_euclid(86_400);
    let secs = unix.rem_euclid(86_400);
    let year_len = |y: i64| if is_leap(y) { 366 } else { 365 };
    let mut y = 1970;
    while days < 0 {
        y -= 1;
        days += year_len(y);
    }
    while days >= year_len(y) {
        days -= year_len(y);
        y += 1;
    }
    let mut m = 1;
    while days >= i64::from(days_in_month(y, m)) {
        days -= i64::from(days_in_month(y, m));
        m += 1;
    }
    (y, m, days as u32 + 1, secs)
}

#[test]
fn calendar_agrees_with_day_counting_over_four_centuries() {
    // Every day from 1900 to 2300 (leap years, century rules, the epoch).
    let start = days_from_civil(1900, 1, 1);
    let end = days_from_civil(2300, 1, 1);
    let mut expect = (1900, 1, 1);
    for z in start..end {
        assert_eq!(civil_from_days(z), expect, "day {z}");
        assert_eq!(days_from_civil(expect.0, expect.1, expect.2), z);
        let (y, m, d) = expect;
        expect = if d < days_in_month(y, m) {
            (y, m, d + 1)
        } else if m < 12 {
            (y, m + 1, 1)
        } else {
            (y + 1, 1, 1)
        };
    }
    // 1900-01-01 was a Monday.
    assert_eq!(weekday(start), 1);
}

proptest! {
    #[test]
    fn no_string_panics(s in "\\PC{0,40}", now in -1_000_000_000_000i64..1_000_000_000_000) {
        let _ = parse_http_date(&s, now);
    }

    #[test]
    fn near_misses_do_not_panic(
        base in prop::sample::select(vec![
            "Sun, 06 Nov 1994 08:49:37 GMT",
            "Sunday, 06-Nov-94 08:49:37 GMT",
            "Sun Nov  6 08:49:37 1994",
        ]),
        at in 0usize..32,
        c in any::<char>(),
    ) {
        // One character replaced by any character (multi-byte ones included).
        let s: String = base
            .chars()
            .enumerate()
            .map(|(i, x)| if i == at { c } else { x })
            .collect();
        if let Some(t) = parse_http_date(&s, NOW) {
            // Whatever still parses is a real date that formats back to itself.
            let back = format_imf_fixdate(t).unwrap();
            prop_assert_eq!(parse_http_date(&back, NOW), Some(t));
        }
    }

    #[test]
    fn formatted_dates_round_trip(t in -62_167_219_200i64..=MAX_UNIX) {
        let s = format_imf_fixdate(t).unwrap();
        prop_assert_eq!(s.len(), 29);
        prop_assert_eq!(parse_http_date(&s, NOW), Some(t));
        // The written fields agree with the day-counting reference.
        if (-20_000_000_000..20_000_000_000).contains(&t) {
            let (y, m, d, secs) = naive_civil(t);
            let expect = format!(
                "{d:02} {} {y:04} {:02}:{:02}:{:02} GMT",
                MONTHS[m as usize - 1],
                secs / 3600,
                secs / 60 % 60,
                secs % 60
            );
            prop_assert_eq!(&s[5..], expect.as_str());
        }
    }

    #[test]
    fn the_obsolete_forms_name_the_same_instant(t in -2_208_988_800i64..4_102_444_800) {
        // 1900 to 2100: the RFC 850 year is resolved from a "now" in the same year.
        let s = format_imf_fixdate(t).unwrap();
        let (y, m, d, _) = naive_civil(t);
        let wd = weekday(t.div_euclid(86_400));
        let time = &s[17..25];
        let mon = MONTHS[m as usize - 1];
        let rfc850 = format!("{}, {d:02}-{mon}-{:02} {time} GMT", LONG_DAYS[wd], y % 100);
        let asctime = format!("{} {mon} {d:>2} {time} {y:04}", SHORT_DAYS[wd]);
        prop_assert_eq!(parse_http_date(&rfc850, t), Some(t), "{}", rfc850);
        prop_assert_eq!(parse_http_date(&asctime, NOW), Some(t), "{}", asctime);
    }
}
