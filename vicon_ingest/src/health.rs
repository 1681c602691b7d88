//! The ingest's health record (`PROC_VICON_INGEST`): rates, gaps, rejections by reason,
//! occlusions, parse and publish latency. Metric names are listed in `docs/ingest.md`.

use crate::assemble::Stats;
use crate::datagram::Reject;
use hdrhistogram::Histogram;
use shm_types::{Health, PROC_VICON_INGEST, STATE_RUNNING};

/// A latency histogram in ns (1 ns .. 60 s, 3 significant figures). Recording does not
/// allocate.
pub struct Latency {
    hist: Option<Histogram<u64>>,
    pub count: u64,
}

impl Default for Latency {
    fn default() -> Self {
        Self::new()
    }
}

impl Latency {
    pub fn new() -> Self {
        Self {
            hist: Histogram::new_with_bounds(1, 60_000_000_000, 3).ok(),
            count: 0,
        }
    }

    pub fn record(&mut self, ns: u64) {
        if let Some(h) = self.hist.as_mut() {
            h.saturating_record(ns.max(1));
        }
        self.count += 1;
    }

    /// Quantile in microseconds (0 when empty).
    pub fn quantile_us(&self, q: f64) -> f64 {
        match &self.hist {
            Some(h) if !h.is_empty() => h.value_at_quantile(q) as f64 / 1000.0,
            _ => 0.0,
        }
    }

    pub fn max_us(&self) -> f64 {
        match &self.hist {
            Some(h) if !h.is_empty() => h.max() as f64 / 1000.0,
            _ => 0.0,
        }
    }
}

/// Builds the health record from the counters; keeps what it needs for rates.
pub struct HealthReporter {
    health: Health,
    start_ns: u64,
    prev_ns: u64,
    prev_frames: u64,
    prev_datagrams: u64,
}

impl HealthReporter {
    pub fn new(start_ns: u64) -> Self {
        let health = Health {
            process: PROC_VICON_INGEST,
            pid: std::process::id(),
            ..Health::default()
        };
        Self {
            health,
            start_ns,
            prev_ns: start_ns,
            prev_frames: 0,
            prev_datagrams: 0,
        }
    }

    /// Fills the record for publication at `now_ns`; `extra` adds source-specific figures.
    #[allow(clippy::too_many_arguments)]
    pub fn fill(
        &mut self,
        now_ns: u64,
        state: u32,
        stats: &Stats,
        parse: &Latency,
        publish: &Latency,
        publish_errors: u64,
        extra: &[(&str, f64)],
    ) -> &Health {
        let h = &mut self.health;
        h.seq += 1;
        h.state = state;
        h.stamp_ns = now_ns;
        h.uptime_ns = now_ns.saturating_sub(self.start_ns);
        let dt = now_ns.saturating_sub(self.prev_ns) as f64 * 1e-9;
        let rate = |n: u64, prev: u64| {
            if dt > 0.0 {
                n.saturating_sub(prev) as f64 / dt
            } else {
                0.0
            }
        };
        h.set("frame_rate_hz", rate(stats.frames, self.prev_frames));
        h.set(
            "datagram_rate_hz",
            rate(stats.datagrams, self.prev_datagrams),
        );
        self.prev_ns = now_ns;
        self.prev_frames = stats.frames;
        self.prev_datagrams = stats.datagrams;
        h.set("frames", stats.frames as f64);
        h.set("datagrams", stats.datagrams as f64);
        h.set("frames_missing", stats.frames_missing as f64);
        h.set("gap_events", stats.gap_events as f64);
        h.set("max_gap_frames", stats.max_gap_frames as f64);
        h.set("rejected_total", stats.rejects.total() as f64);
        for r in Reject::ALL {
            h.set(r.metric(), stats.rejects.get(r) as f64);
        }
        h.set("unknown_items", stats.unknown_items as f64);
        h.set("unknown_objects", stats.unknown_objects as f64);
        h.set("occluded", stats.occluded as f64);
        h.set("outliers", stats.outliers as f64);
        h.set("timeout_frames", stats.timeout_frames as f64);
        h.set("restarts", stats.restarts as f64);
        h.set("frame_wraps", stats.frame_wraps as f64);
        h.set("jumps_followed", stats.jumps_followed as f64);
        h.set("obstacle_evictions", stats.evictions as f64);
        h.set("not_valid_now", stats.last_not_valid as f64);
        h.set("parse_p50_us", parse.quantile_us(0.5));
        h.set("parse_p99_us", parse.quantile_us(0.99));
        h.set("parse_max_us", parse.max_us());
        h.set("publish_p50_us", publish.quantile_us(0.5));
        h.set("publish_p99_us", publish.quantile_us(0.99));
        h.set("publish_max_us", publish.max_us());
        h.set("publish_errors", publish_errors as f64);
        for (name, v) in extra {
            h.set(name, *v);
        }
        let detail = if stats.frames == 0 {
            "waiting for Vicon datagrams"
        } else if state == STATE_RUNNING {
            "ok"
        } else {
            "degraded: see metrics"
        };
        h.set_detail(detail);
        &self.health
    }
}
