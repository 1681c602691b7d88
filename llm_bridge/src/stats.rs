//! The bridge's counters and latency histogram, and the health record built from them.

use crate::decide::Decision;
use crate::validate::RejectKind;
use hdrhistogram::Histogram;
use shm_types::{ADVICE_FALLBACK, ADVICE_LLM, ADVICE_RULES, Health};

#[derive(Debug)]
pub struct Stats {
    pub queries: u64,
    pub answers_ok: u64,
    pub fallbacks: u64,
    pub rules_decisions: u64,
    pub retries: u64,
    pub rejections: [u64; RejectKind::ALL.len()],
    /// 0: last verdict ok; k + 1: `RejectKind::ALL[k]`.
    pub last_verdict: u32,
    pub last_latency_ms: f64,
    /// LLM answers that differ from the rules' vector.
    pub llm_differs_from_rules: u64,
    /// LLM answers the controller library's check refuses.
    pub llm_check_failed: u64,
    pub frames_seen: u64,
    pub log_errors: u64,
    latency_ms: Option<Histogram<u64>>,
}

impl Default for Stats {
    fn default() -> Self {
        Self {
            queries: 0,
            answers_ok: 0,
            fallbacks: 0,
            rules_decisions: 0,
            retries: 0,
            rejections: [0; RejectKind::ALL.len()],
            last_verdict: 0,
            last_latency_ms: 0.0,
            llm_differs_from_rules: 0,
            llm_check_failed: 0,
            frames_seen: 0,
            log_errors: 0,
            // 1 ms .. 1 h, 3 significant digits.
            latency_ms: Histogram::new_with_bounds(1, 3_600_000, 3).ok(),
        }
    }
}

impl Stats {
    pub fn record(&mut self, d: &Decision) {
        match d.source {
            ADVICE_RULES => self.rules_decisions += 1,
            ADVICE_LLM => self.answers_ok += 1,
            ADVICE_FALLBACK => self.fallbacks += 1,
            _ => {}
        }
        if let Some(c) = &d.call {
            self.queries += 1;
            self.retries += u64::from(c.attempts.saturating_sub(1));
            let ms = c.latency.as_secs_f64() * 1e3;
            self.last_latency_ms = ms;
            if let Some(h) = &mut self.latency_ms {
                h.saturating_record((ms.round() as u64).max(1));
            }
        }
        match &d.verdict {
            Ok(()) => self.last_verdict = 0,
            Err(r) => {
                let i = r.kind.index();
                if let Some(n) = self.rejections.get_mut(i) {
                    *n += 1;
                }
                self.last_verdict = i as u32 + 1;
            }
        }
        if d.source == ADVICE_LLM {
            if d.lambdas != d.rules {
                self.llm_differs_from_rules += 1;
            }
            if matches!(d.llm_check, Some(Err(_))) {
                self.llm_check_failed += 1;
            }
        }
    }

    pub fn latency_quantile_ms(&self, q: f64) -> f64 {
        match &self.latency_ms {
            Some(h) if !h.is_empty() => h.value_at_quantile(q) as f64,
            _ => 0.0,
        }
    }

    /// Writes the metrics into a health record.
    pub fn fill(&self, h: &mut Health) {
        h.set("queries", self.queries as f64);
        h.set("answers_ok", self.answers_ok as f64);
        h.set("fallbacks", self.fallbacks as f64);
        h.set("rules_decisions", self.rules_decisions as f64);
        h.set("retries", self.retries as f64);
        h.set("latency_p50_ms", self.latency_quantile_ms(0.5));
        h.set("latency_p99_ms", self.latency_quantile_ms(0.99));
        h.set("last_latency_ms", self.last_latency_ms);
        h.set("last_verdict", f64::from(self.last_verdict));
        h.set("llm_differs_rules", self.llm_differs_from_rules as f64);
        h.set("llm_check_failed", self.llm_check_failed as f64);
        h.set("frames_seen", self.frames_seen as f64);
        h.set("log_errors", self.log_errors as f64);
        for (k, n) in RejectKind::ALL.iter().zip(self.rejections.iter()) {
            h.set(&format!("rej_{}", k.name()), *n as f64);
        }
    }
}
