//! `rt-bench` support: runs `cyclictest` (Debian `rt-tests`) with the loop's period and
//! priority and parses its histogram, so both can be printed side by side.

use super::run::HistSummary;
use std::process::Command;

/// cyclictest's figures (µs, as cyclictest measures).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CyclicResult {
    pub samples: u64,
    pub min_us: u64,
    pub p50_us: u64,
    pub p99_us: u64,
    pub p999_us: u64,
    pub max_us: u64,
    /// Samples beyond the histogram range (the range is set to the period, so these are
    /// wake-ups later than one whole period: deadline misses).
    pub overflows: u64,
}

/// Parses `cyclictest -h N -q` output: histogram lines `BUCKET COUNT...` (first thread's
/// column), `# Min Latencies:`, `# Max Latencies:`, `# Histogram Overflows:`.
pub fn parse_cyclictest(text: &str) -> Result<CyclicResult, String> {
    let mut buckets: Vec<(u64, u64)> = Vec::new();
    let mut r = CyclicResult::default();
    let mut have_max = false;
    let first_num = |rest: &str| -> Option<u64> { rest.split_whitespace().next()?.parse().ok() };
    for line in text.lines() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix("# Min Latencies:") {
            r.min_us = first_num(rest).ok_or_else(|| format!("bad min line {line:?}"))?;
        } else if let Some(rest) = line.strip_prefix("# Max Latencies:") {
            r.max_us = first_num(rest).ok_or_else(|| format!("bad max line {line:?}"))?;
            have_max = true;
        } else if let Some(rest) = line.strip_prefix("# Histogram Overflows:") {
            r.overflows = first_num(rest).ok_or_else(|| format!("bad overflow line {line:?}"))?;
        } else if line.starts_with(|c: char| c.is_ascii_digit()) {
            let mut it = line.split_whitespace();
            let (Some(b), Some(c)) = (it.next(), it.next()) else {
                continue;
            };
            if let (Ok(b), Ok(c)) = (b.parse::<u64>(), c.parse::<u64>()) {
                buckets.push((b, c));
            }
        }
    }
    if !have_max {
        return Err("no \"# Max Latencies:\" line in cyclictest output (was -h given?)".into());
    }
    buckets.sort_unstable();
    let in_hist: u64 = buckets
        .iter()
        .map(|&(_, c)| c)
        .fold(0u64, u64::saturating_add);
    r.samples = in_hist.saturating_add(r.overflows);
    if r.samples == 0 {
        return Err("cyclictest reported no samples".into());
    }
    let q = |quant: f64| -> u64 {
        let target = ((quant * r.samples as f64).ceil() as u64).max(1);
        let mut acc = 0u64;
        for &(b, c) in &buckets {
            acc = acc.saturating_add(c);
            if acc >= target {
                return b;
            }
        }
        r.max_us // in the overflow range
    };
    r.p50_us = q(0.50);
    r.p99_us = q(0.99);
    r.p999_us = q(0.999);
    Ok(r)
}

/// Whether `cyclictest` is on PATH.
pub fn cyclictest_available() -> bool {
    Command::new("cyclictest")
        .arg("--help")
        .output()
        .map(|o| o.status.success() || !o.stdout.is_empty() || !o.stderr.is_empty())
        .unwrap_or(false)
}

/// Starts cyclictest for `loops` wake-ups at `period_us` and `priority` (0: SCHED_OTHER)
/// in the background (so that it can measure over the same time as the loop).
pub fn spawn_cyclictest(
    period_us: u64,
    priority: u32,
    loops: u64,
    cpus: &[usize],
) -> Result<std::process::Child, String> {
    let mut cmd = Command::new("cyclictest");
    cmd.args(["-m", "-q", "-t", "1"])
        .arg(format!("-i{period_us}"))
        .arg(format!("-l{loops}"))
        .arg(format!("-h{}", period_us.clamp(100, 100_000)))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    if priority > 0 {
        cmd.arg(format!("-p{priority}"));
    } else {
        cmd.arg("--policy=other");
    }
    if let Some(c) = cpus.first() {
        cmd.arg(format!("-a{c}"));
    }
    cmd.spawn().map_err(|e| format!("running cyclictest: {e}"))
}

/// Waits for a [`spawn_cyclictest`] and parses its figures.
pub fn finish_cyclictest(child: std::process::Child) -> Result<CyclicResult, String> {
    let out = child
        .wait_with_output()
        .map_err(|e| format!("waiting for cyclictest: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "cyclictest failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    parse_cyclictest(&String::from_utf8_lossy(&out.stdout))
}

/// Runs cyclictest to completion (see [`spawn_cyclictest`]).
pub fn run_cyclictest(
    period_us: u64,
    priority: u32,
    loops: u64,
    cpus: &[usize],
) -> Result<CyclicResult, String> {
    finish_cyclictest(spawn_cyclictest(period_us, priority, loops, cpus)?)
}

/// One line of the side-by-side table, µs.
pub fn row(name: &str, ours_ns: u64, theirs_us: Option<u64>) -> String {
    let ours = ours_ns as f64 / 1000.0;
    match theirs_us {
        Some(t) => {
            let ratio = if t > 0 {
                format!("{:.2}x", ours / t as f64)
            } else {
                "-".into()
            };
            format!("{name:<10} {ours:>12.1} {t:>12} {ratio:>8}")
        }
        None => format!("{name:<10} {ours:>12.1} {:>12} {:>8}", "-", "-"),
    }
}

/// The wake-latency table (ours in ns from the loop, cyclictest's in µs).
pub fn wake_table(ours: &HistSummary, theirs: Option<&CyclicResult>) -> String {
    let mut s = format!(
        "{:<10} {:>12} {:>12} {:>8}\n",
        "wake (us)", "corra", "cyclictest", "ratio"
    );
    let rows = [
        ("min", ours.min, theirs.map(|t| t.min_us)),
        ("p50", ours.p50, theirs.map(|t| t.p50_us)),
        ("p99", ours.p99, theirs.map(|t| t.p99_us)),
        ("p99.9", ours.p999, theirs.map(|t| t.p999_us)),
        ("max", ours.max, theirs.map(|t| t.max_us)),
    ];
    for (n, o, t) in rows {
        s.push_str(&row(n, o, t));
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const SAMPLE: &str = "# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000001 000000
000002 000050
000003 000040
000004 000009
000005 000000
000006 000001
# Total: 000000100
# Min Latencies: 00002
# Avg Latencies: 00003
# Max Latencies: 00006
# Histogram Overflows: 00000
# Histogram Overflow at cycle number:
# Thread 0:
";

    #[test]
    fn parses_a_histogram_with_known_percentiles() {
        let r = parse_cyclictest(SAMPLE).unwrap();
        assert_eq!(r.samples, 100);
        assert_eq!((r.min_us, r.max_us), (2, 6));
        assert_eq!(r.p50_us, 2); // 50 samples at 2
        assert_eq!(r.p99_us, 4); // 99th sample is in bucket 4
        assert_eq!(r.p999_us, 6);
        assert_eq!(r.overflows, 0);
    }

    #[test]
    fn overflows_count_as_samples_beyond_the_range() {
        let t = SAMPLE
            .replace("Overflows: 00000", "Overflows: 00010")
            .replace("Max Latencies: 00006", "Max Latencies: 20000");
        let r = parse_cyclictest(&t).unwrap();
        assert_eq!(r.samples, 110);
        assert_eq!(r.p999_us, 20000);
        assert_eq!(r.overflows, 10);
    }

    #[test]
    fn output_without_histogram_is_an_error() {
        assert!(
            parse_cyclictest("T: 0 ( 1) P:80 I:10000 C: 100 Min: 2 Act: 3 Avg: 3 Max: 6").is_err()
        );
    }

    proptest! {
        #[test]
        fn parser_never_panics(s in ".{0,400}") {
            let _ = parse_cyclictest(&s);
        }

        #[test]
        fn parser_never_panics_on_numeric_lines(lines in proptest::collection::vec((0u64..u64::MAX, 0u64..u64::MAX), 0..20), max in any::<u64>(), ovf in any::<u64>()) {
            let mut s = String::new();
            for (b, c) in lines { s.push_str(&format!("{b:06} {c:06}\n")); }
            s.push_str(&format!("# Max Latencies: {max}\n# Histogram Overflows: {ovf}\n"));
            let _ = parse_cyclictest(&s);
        }
    }
}
