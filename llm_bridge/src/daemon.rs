//! The `llm-bridge` process: subscribes traffic frames, decides off the publishing thread,
//! republishes the current advice as a heartbeat and publishes its health record.
//!
//! Threads: the main thread never waits for the LLM. It takes the newest frame, hands it
//! to the query thread, picks up finished decisions, publishes the advice at
//! `llm.heartbeat_hz` (new `seq` and `heartbeat_ns` each time, `decision_seq` only on a new
//! decision; nothing before the first decision) and the health record at ~10 Hz. The
//! query thread asks the provider about the newest frame as soon as the previous query
//! ended and `llm.min_period_ms` has passed since its start; every call is bounded by
//! `llm.deadline_ms`. On shutdown the main thread does not wait for a query in flight: the
//! thread is detached and ends with the process.
//! With provider `rules` there is no query thread: the main thread decides on each new
//! frame at most every `llm.min_period_ms` (the rules take microseconds).

use crate::client::{CallLimits, Provider};
use crate::decide::{Decider, Decision, advice, log_record};
use crate::decision_log::DecisionLog;
use crate::prompt::{Road, Template};
use crate::scene::Scene;
use crate::secret::resolve_key;
use crate::stats::Stats;
use anyhow::{Context, bail};
use corra_config::Config;
use corra_core::Params;
use shm_types::ipc::{self, monotonic_ns};
use shm_types::{
    ADVICE_FALLBACK, ADVICE_LLM, Health, LambdaAdvice, PROC_LLM_BRIDGE, STATE_DEGRADED,
    STATE_RUNNING, STATE_STOPPING, TrafficFrame, service,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Builds the decider from the configuration; `provider` overrides `llm.provider`.
pub fn build_decider(cfg: &Config, provider: Option<&str>) -> anyhow::Result<Decider> {
    let name = provider.unwrap_or(&cfg.llm.provider);
    let template = Template::load(&cfg.llm.prompt_template).map_err(|e| {
        corra_config::ConfigError::file("llm.prompt_template", "", &cfg.llm.prompt_template, e)
    })?;
    let provider = if name == "rules" {
        None
    } else {
        let Some(pc) = cfg.llm.providers.get(name) else {
            let known: Vec<&str> = std::iter::once("rules")
                .chain(cfg.llm.providers.keys().map(String::as_str))
                .collect();
            bail!("--provider {name:?}: expected one of {known:?}");
        };
        let key = match resolve_key(name, pc, &|k| std::env::var(k).ok()) {
            Ok(Some((k, src))) => {
                tracing::info!("provider {name}: API key from {src}");
                Ok(Some(k))
            }
            Ok(None) => {
                tracing::info!("provider {name}: no API key configured");
                Ok(None)
            }
            Err(e) => {
                tracing::error!("{e}; every decision falls back to the rules");
                Err(e.to_string())
            }
        };
        let p = Provider::new(name, pc.clone(), key);
        if let Some(why) = &p.unusable {
            tracing::error!("provider {name} cannot be asked: {why}");
        }
        Some(p)
    };
    Ok(Decider {
        params: Params::from_config(cfg),
        road: Road::from_config(cfg),
        template,
        provider,
        limits: CallLimits::from_config(&cfg.llm),
    })
}

struct Slot {
    newest: Option<TrafficFrame>,
    stop: bool,
}

/// The query thread: decides on the newest frame, one query at a time.
fn query_loop(
    decider: Decider,
    shared: Arc<(Mutex<Slot>, Condvar)>,
    min_period: Duration,
    keep_ns: u64,
    tx: mpsc::Sender<Decision>,
) {
    let (lock, cv) = &*shared;
    let mut last_seq: Option<u64> = None;
    let mut last_start: Option<Instant> = None;
    loop {
        let frame = {
            let Ok(mut slot) = lock.lock() else { return };
            loop {
                if slot.stop {
                    return;
                }
                let wait_period =
                    last_start.map_or(Duration::ZERO, |t| min_period.saturating_sub(t.elapsed()));
                let fresh = slot.newest.filter(|f| Some(f.seq) != last_seq);
                match fresh {
                    Some(f) if wait_period.is_zero() => break f,
                    Some(_) => match cv.wait_timeout(slot, wait_period) {
                        Ok((s, _)) => slot = s,
                        Err(_) => return,
                    },
                    None => match cv.wait(slot) {
                        Ok(s) => slot = s,
                        Err(_) => return,
                    },
                }
            }
        };
        last_seq = Some(frame.seq);
        last_start = Some(Instant::now());
        let d = decider.decide(&Scene::from_frame_kept(&frame, keep_ns));
        if tx.send(d).is_err() {
            return;
        }
    }
}

/// Runs the bridge until `stop` is set.
pub fn run(cfg: &Config, decider: Decider, stop: Arc<AtomicBool>) -> anyhow::Result<()> {
    let icfg = ipc::config(&cfg.ipc.prefix, &cfg.ipc.root_path)?;
    let node = ipc::node("llm-bridge", &icfg)?;
    let frames = ipc::subscriber::<TrafficFrame>(&node, service::TRAFFIC_FRAME)?;
    let advice_pub = ipc::publisher::<LambdaAdvice>(&node, service::LAMBDA_ADVICE)?;
    let health_pub = ipc::publisher::<Health>(&node, service::HEALTH)?;
    let log = DecisionLog::open(&cfg.llm.decision_log, cfg.llm.decision_log_max_bytes)
        .with_context(|| format!("opening llm.decision_log = {:?}", cfg.llm.decision_log))?;

    let period = Duration::from_secs_f64(1.0 / cfg.llm.heartbeat_hz);
    let health_period = Duration::from_millis(100);
    let started = Instant::now();
    let mut bridge = Bridge::new(cfg, decider, log);
    tracing::info!(
        "llm-bridge: provider {}, heartbeat {} Hz, min period {} ms, deadline {} ms",
        bridge.decider.provider_name(),
        cfg.llm.heartbeat_hz,
        cfg.llm.min_period_ms,
        cfg.llm.deadline_ms
    );
    let shared = Arc::new((
        Mutex::new(Slot {
            newest: None,
            stop: false,
        }),
        Condvar::new(),
    ));
    let (tx, rx) = mpsc::channel::<Decision>();
    let worker = bridge.start_query_thread(&shared, tx)?;

    let mut next = Instant::now();
    let mut next_health = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        bridge.take_frame(&frames, &shared);
        bridge.decide_rules();
        bridge.take_decisions(&rx);
        bridge.heartbeat(&advice_pub);
        let now = Instant::now();
        if now >= next_health {
            next_health = now + health_period;
            bridge.publish_health(&health_pub);
        }
        next += period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }

    tracing::info!(
        "llm-bridge stopping after {:.1} s: {} decisions, {} queries, {} fallbacks",
        started.elapsed().as_secs_f64(),
        bridge.decision_seq,
        bridge.stats.queries,
        bridge.stats.fallbacks
    );
    stop_query_thread(&shared, worker);
    let health = &mut bridge.health;
    health.state = STATE_STOPPING;
    health.seq += 1;
    health.stamp_ns = monotonic_ns();
    let _ = health_pub.send_copy(*health);
    Ok(())
}

/// Tells the query thread to stop and gives it 100 ms to end: a query in flight is not
/// waited for (its call is bounded by the deadline anyway); an idle thread ends at once.
fn stop_query_thread(shared: &(Mutex<Slot>, Condvar), worker: Option<std::thread::JoinHandle<()>>) {
    {
        let (lock, cv) = shared;
        if let Ok(mut s) = lock.lock() {
            s.stop = true;
        }
        cv.notify_all();
    }
    if let Some(w) = worker {
        let until = Instant::now() + Duration::from_millis(100);
        while !w.is_finished() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// The main thread's state: the current advice, the decisions' bookkeeping and the
/// health record.
struct Bridge {
    decider: Decider,
    log: Option<DecisionLog>,
    min_period: Duration,
    /// The controller's own rule for which obstacles count (see `Scene::from_frame_kept`).
    keep_ns: u64,
    heartbeat_hz: f64,
    start_ns: u64,
    rules_only: bool,
    provider_unusable: bool,
    /// No advice at all until the first decision: a placeholder would replace the advice
    /// of a bridge that ran before this one (still fresh in the controller for
    /// `controller.advice_stale_ms`) with "use your rules" for the length of the first
    /// query. The health record says the bridge is up in the meantime.
    current: Option<LambdaAdvice>,
    stats: Stats,
    health: Health,
    decision_seq: u64,
    newest_seq: Option<u64>,
    newest: Option<TrafficFrame>,
    rules_last: Option<(u64, Instant)>,
    worker_dead: bool,
}

impl Bridge {
    /// The state before the first frame, with the timing of `cfg.llm`.
    fn new(cfg: &Config, decider: Decider, log: Option<DecisionLog>) -> Self {
        let rules_only = decider.provider.is_none();
        let provider_unusable = decider
            .provider
            .as_ref()
            .is_some_and(|p| p.unusable.is_some());
        Self {
            decider,
            log,
            min_period: Duration::from_millis(cfg.llm.min_period_ms),
            keep_ns: corra_core::supervisor::Limits::from_config(cfg).occluded_keep_ns,
            heartbeat_hz: cfg.llm.heartbeat_hz,
            start_ns: monotonic_ns(),
            rules_only,
            provider_unusable,
            current: None,
            stats: Stats::default(),
            health: Health {
                process: PROC_LLM_BRIDGE,
                pid: std::process::id(),
                ..Health::default()
            },
            decision_seq: 0,
            newest_seq: None,
            newest: None,
            rules_last: None,
            worker_dead: false,
        }
    }

    /// Starts the query thread (none with provider `rules`).
    fn start_query_thread(
        &self,
        shared: &Arc<(Mutex<Slot>, Condvar)>,
        tx: mpsc::Sender<Decision>,
    ) -> anyhow::Result<Option<std::thread::JoinHandle<()>>> {
        if self.rules_only {
            return Ok(None);
        }
        let (d, s) = (self.decider.clone(), shared.clone());
        let (min_period, keep_ns) = (self.min_period, self.keep_ns);
        Ok(Some(
            std::thread::Builder::new()
                .name("llm-query".into())
                .spawn(move || query_loop(d, s, min_period, keep_ns, tx))
                .context("starting the query thread")?,
        ))
    }

    /// Takes the newest traffic frame; a new one is handed to the query thread.
    fn take_frame(&mut self, frames: &ipc::Sub<TrafficFrame>, shared: &(Mutex<Slot>, Condvar)) {
        if let Some(f) = ipc::take_latest(frames) {
            self.stats.frames_seen += 1;
            if self.newest_seq != Some(f.seq) {
                self.newest_seq = Some(f.seq);
                self.newest = Some(f);
                if !self.rules_only {
                    let (lock, cv) = shared;
                    if let Ok(mut s) = lock.lock() {
                        s.newest = Some(f);
                    }
                    cv.notify_one();
                }
            }
        }
    }

    /// With provider `rules`: decides on a new frame, at most every `llm.min_period_ms`.
    fn decide_rules(&mut self) {
        if self.rules_only
            && let Some(f) = self.newest
            && self
                .rules_last
                .is_none_or(|(seq, t)| seq != f.seq && t.elapsed() >= self.min_period)
        {
            self.rules_last = Some((f.seq, Instant::now()));
            let d = self
                .decider
                .decide(&Scene::from_frame_kept(&f, self.keep_ns));
            self.adopt(d);
        }
    }

    /// Adopts the query thread's finished decisions; notes once that the thread ended.
    fn take_decisions(&mut self, rx: &mpsc::Receiver<Decision>) {
        loop {
            match rx.try_recv() {
                Ok(d) => self.adopt(d),
                Err(mpsc::TryRecvError::Empty) => break,
                Err(mpsc::TryRecvError::Disconnected) => {
                    if !self.rules_only && !self.worker_dead {
                        self.worker_dead = true;
                        tracing::error!("the query thread ended; advice is no longer updated");
                    }
                    break;
                }
            }
        }
    }

    /// Counts, logs and writes the decision to the decision log, and makes its advice the
    /// current one; the advice keeps counting the publications (`seq`) where the last one
    /// was.
    fn adopt(&mut self, d: Decision) {
        self.stats.record(&d);
        match &d.verdict {
            Ok(()) if d.source == ADVICE_LLM => tracing::info!(
                "frame {}: LLM {:?} (rules {:?}) in {:.0} ms",
                d.scene.frame_seq,
                d.lambdas,
                d.rules,
                d.latency().map_or(0.0, |l| l.as_secs_f64() * 1e3)
            ),
            Ok(()) => tracing::debug!("frame {}: rules {:?}", d.scene.frame_seq, d.lambdas),
            Err(r) => tracing::warn!(
                "frame {}: LLM answer rejected ({r}); publishing the rules {:?}",
                d.scene.frame_seq,
                d.lambdas
            ),
        }
        if let Some(l) = &mut self.log
            && let Err(e) = l.write(&log_record(&d, &self.decider))
        {
            self.stats.log_errors += 1;
            tracing::warn!("decision log {}: {e}", l.path().display());
        }
        self.decision_seq += 1;
        let mut new = advice(&d, self.decision_seq);
        new.seq = self.current.map_or(0, |c| c.seq);
        self.current = Some(new);
    }

    /// Republishes the current advice (if any) with a new `seq` and `heartbeat_ns`.
    fn heartbeat(&mut self, advice_pub: &ipc::Pub<LambdaAdvice>) {
        if let Some(c) = self.current.as_mut() {
            c.seq += 1;
            c.heartbeat_ns = monotonic_ns();
            if let Err(e) = advice_pub.send_copy(*c) {
                tracing::warn!("publishing advice: {e:?}");
            }
        }
    }

    /// Publishes the health record: degraded while the provider is unusable, the query
    /// thread has ended or the advice is the rules' fallback (or there is none yet).
    fn publish_health(&mut self, health_pub: &ipc::Pub<Health>) {
        let current = self.current;
        let degraded = self.provider_unusable
            || self.worker_dead
            || current.is_none_or(|c| c.source == ADVICE_FALLBACK);
        let health = &mut self.health;
        health.state = if degraded {
            STATE_DEGRADED
        } else {
            STATE_RUNNING
        };
        health.seq += 1;
        health.stamp_ns = monotonic_ns();
        health.uptime_ns = health.stamp_ns.saturating_sub(self.start_ns);
        self.stats.fill(health);
        health.set("decision_seq", self.decision_seq as f64);
        health.set("advice_seq", current.map_or(0.0, |c| c.seq as f64));
        health.set(
            "advice_source",
            current.map_or(0.0, |c| f64::from(c.source)),
        );
        health.set("heartbeat_hz", self.heartbeat_hz);
        let detail = match &current {
            Some(c) => shm_types::ascii_str(&c.detail).to_string(),
            None if self.stats.frames_seen == 0 => "no traffic frame yet".to_string(),
            None => "first decision pending".to_string(),
        };
        health.set_detail(&format!("{}: {detail}", self.decider.provider_name()));
        if let Err(e) = health_pub.send_copy(*health) {
            tracing::warn!("publishing health: {e:?}");
        }
    }
}
