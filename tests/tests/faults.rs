//! Fault-injection system tests: the real `vicon-ingest` (simulator or live UDP),
//! `corra-controller` and `llm-bridge` binaries in private iceoryx2 sandboxes, with
//! processes killed (SIGKILL) and restarted mid-run, LLM servers that lie or hang, and a
//! flood of malformed Vicon datagrams. What each test shows and the bounds it uses are in
//! `docs/system_tests.md`.

use controller::config::Config;
use shm_types::ipc::{self, Sub};
use shm_types::rng::Rng;
use shm_types::{
    CMD_REASON_STALE_FRAME, ControlCommand, Health, LAMBDA_SRC_LLM, LAMBDA_SRC_RULES,
    LREASON_INFEASIBLE, LREASON_STALE, LREASON_UNSAFE, MODE_MINIMUM_RISK, MODE_NORMAL, OBJ_VALID,
    PROC_CONTROLLER, PROC_VICON_INGEST, TrafficFrame, service,
};
use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};
use system_tests::fake_llm::{FakeLlm, Mode};
use system_tests::{Sandbox, wait_for, workspace_root};

/// The tests of this file run one at a time: each starts up to nine processes and they
/// measure timing, which parallel runs on two cores would distort.
static HEAVY: Mutex<()> = Mutex::new(());

fn heavy() -> std::sync::MutexGuard<'static, ()> {
    HEAVY.lock().unwrap_or_else(|e| e.into_inner())
}

/// Margin on top of a configured staleness limit for "switched within the limit": the
/// controller's input thread polls every 0.5 ms and the loop runs every period (10 ms);
/// the rest is scheduling slack on a shared 2-core machine without real-time priority.
const STALE_MARGIN_MS: f64 = 150.0;

/// Largest allowed gap between two consecutive commands (`seq` n and n + 1, by their
/// `stamp_ns`): 10 periods of 10 ms. The controller skips ahead on overrun, so a gap
/// above one period is a skipped period, counted in its health.
const MAX_CMD_GAP_MS: f64 = 100.0;

/// Largest allowed fraction of skipped periods over a run.
const MAX_SKIPPED_FRACTION: f64 = 0.02;

const SIM_TRUTH: &str = "corra/sim_truth";

/// A free loopback UDP port.
fn free_udp_port() -> u16 {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    s.local_addr().expect("addr").port()
}

fn sim_overrides(scenario: &str, lanes: u32, extra: &str) -> String {
    let scen = workspace_root().join("scenarios/sim").join(scenario);
    assert!(scen.exists(), "missing scenario {}", scen.display());
    format!(
        "[road]\nn_lanes = {lanes}\n[vicon]\nsource = \"sim\"\nscenario = \"{}\"\n\
         [controller]\nlock_memory = false\n{extra}",
        scen.display()
    )
}

/// Sources of the lambdas of one command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Src {
    /// No obstacle in the command.
    None,
    AllLlm,
    AllRules,
    Mixed,
}

/// The figures of one observed command.
#[derive(Debug, Clone, Copy)]
struct Cmd {
    seq: u64,
    stamp_ns: u64,
    /// `seq` of the advice the command saw (a restarted bridge counts from 1 again).
    advice_seq: u64,
    mode: u32,
    reason: u32,
    src: Src,
    /// Some obstacle's LLM value was refused as unsafe or infeasible.
    llm_refused: bool,
    /// Every obstacle's LLM value was refused as stale (`LREASON_STALE`).
    all_stale: bool,
}

impl Cmd {
    fn of(c: &ControlCommand) -> Self {
        let n = (c.n_obstacles as usize).min(c.lambda.len());
        let used = &c.lambda[..n];
        let src = if n == 0 {
            Src::None
        } else if used.iter().all(|l| l.source == LAMBDA_SRC_LLM) {
            Src::AllLlm
        } else if used.iter().all(|l| l.source == LAMBDA_SRC_RULES) {
            Src::AllRules
        } else {
            Src::Mixed
        };
        Self {
            seq: c.seq,
            stamp_ns: c.stamp_ns,
            advice_seq: c.advice_seq,
            mode: c.mode,
            reason: c.reason,
            src,
            all_stale: n > 0 && used.iter().all(|l| l.reason == LREASON_STALE),
            llm_refused: used
                .iter()
                .any(|l| l.reason == LREASON_UNSAFE || l.reason == LREASON_INFEASIBLE),
        }
    }
}

/// One sandbox with the three processes and the test's subscribers.
/// (Fields drop in order: the ports and the node before the sandbox removes its files.)
struct World {
    cmds: Sub<ControlCommand>,
    truth: Sub<TrafficFrame>,
    health: Sub<Health>,
    _node: iceoryx2::prelude::Node<ipc::Svc>,
    sb: Sandbox,
    cfg: Config,
    /// Every new command seen (by `seq` change), in order.
    seen: Vec<Cmd>,
    truth_frames: u64,
    collisions: u64,
    min_gap: f64,
    /// Newest health record per process code.
    last_health: HashMap<u32, Health>,
}

impl World {
    fn new(tag: &str, overrides: &str) -> Self {
        let sb = Sandbox::new(tag, "full_scale.toml", overrides);
        let cfg = Config::load(&sb.config_path).expect("sandbox config valid");
        let node = ipc::node("fault_test", &sb.ipc_config()).expect("node");
        let cmds = ipc::subscriber(&node, service::CONTROL_COMMAND).expect("sub commands");
        let truth = ipc::subscriber(&node, SIM_TRUTH).expect("sub truth");
        let health = ipc::subscriber(&node, service::HEALTH).expect("sub health");
        Self {
            sb,
            cfg,
            _node: node,
            cmds,
            truth,
            health,
            seen: Vec::new(),
            truth_frames: 0,
            collisions: 0,
            min_gap: f64::INFINITY,
            last_health: HashMap::new(),
        }
    }

    /// Takes what is new on every subscribed service.
    fn poll(&mut self) {
        if let Some(c) = ipc::take_latest(&self.cmds)
            && self
                .seen
                .last()
                .is_none_or(|l| l.seq != c.seq || l.stamp_ns != c.stamp_ns)
        {
            self.seen.push(Cmd::of(&c));
        }
        if let Some(t) = ipc::take_latest(&self.truth) {
            self.truth_frames += 1;
            let len = (self.cfg.ego.length + self.cfg.obstacles.length) / 2.0;
            let wid = (self.cfg.ego.width + self.cfg.obstacles.width) / 2.0;
            for o in t.obstacles() {
                let g = ((o.x - t.ego.x).abs() - len).max((o.y - t.ego.y).abs() - wid);
                self.min_gap = self.min_gap.min(g);
                if g < 0.0 {
                    self.collisions += 1;
                }
            }
        }
        // Health has one publisher per process: take every sample, keep the newest each.
        while let Ok(Some(s)) = self.health.receive() {
            let h = *s.payload();
            let newer = self
                .last_health
                .get(&h.process)
                .is_none_or(|old| h.stamp_ns >= old.stamp_ns);
            if newer {
                self.last_health.insert(h.process, h);
            }
        }
    }

    /// Polls for `d`.
    fn run_for(&mut self, d: Duration) {
        let end = Instant::now() + d;
        while Instant::now() < end {
            self.poll();
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Polls until a new command satisfies `pred` (returns it) or `timeout` passes.
    fn run_until(&mut self, timeout: Duration, pred: impl Fn(&Cmd) -> bool) -> Option<Cmd> {
        let end = Instant::now() + timeout;
        let mut from = self.seen.len();
        while Instant::now() < end {
            self.poll();
            if let Some(c) = self.seen[from..].iter().find(|c| pred(c)) {
                return Some(*c);
            }
            from = self.seen.len();
            std::thread::sleep(Duration::from_millis(2));
        }
        None
    }

    fn metric(&self, process: u32, name: &str) -> Option<f64> {
        self.last_health.get(&process).and_then(|h| h.get(name))
    }

    /// Polls until a health record of `process` newer than `after_ns` is in.
    fn fresh_health(&mut self, process: u32, after_ns: u64) -> Option<Health> {
        let end = Instant::now() + Duration::from_secs(3);
        while Instant::now() < end {
            self.poll();
            if let Some(h) = self.last_health.get(&process)
                && h.stamp_ns > after_ns
            {
                return Some(*h);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }

    fn logs(&self) -> String {
        ["corra-controller", "llm-bridge", "vicon-ingest"]
            .iter()
            .map(|n| format!("--- {n} ---\n{}", tail(&self.sb.log(n), 3000)))
            .collect::<Vec<_>>()
            .join("\n")
    }
}

fn tail(s: &str, n: usize) -> &str {
    let start = s.len().saturating_sub(n);
    let start = (start..s.len())
        .find(|&i| s.is_char_boundary(i))
        .unwrap_or(0);
    &s[start..]
}

/// The largest `stamp_ns` gap (ms) between observed commands with consecutive `seq`
/// among `cmds` (one controller process).
fn max_consecutive_gap_ms(cmds: &[Cmd]) -> f64 {
    cmds.windows(2)
        .filter(|w| w[1].seq == w[0].seq + 1)
        .map(|w| (w[1].stamp_ns.saturating_sub(w[0].stamp_ns)) as f64 / 1e6)
        .fold(0.0, f64::max)
}

/// Commands per second over `cmds` (one controller process), from `seq` and `stamp_ns`.
fn command_rate(cmds: &[Cmd]) -> f64 {
    match (cmds.first(), cmds.last()) {
        (Some(a), Some(b)) if b.stamp_ns > a.stamp_ns => {
            (b.seq - a.seq) as f64 / ((b.stamp_ns - a.stamp_ns) as f64 / 1e9)
        }
        _ => 0.0,
    }
}

/// The observed commands are consecutive in seq where seen, with no seq going back.
fn assert_seq_monotonic(cmds: &[Cmd], what: &str) {
    for w in cmds.windows(2) {
        assert!(
            w[1].seq > w[0].seq && w[1].stamp_ns > w[0].stamp_ns,
            "{what}: command seq/stamp went back: {:?} then {:?}",
            w[0],
            w[1]
        );
    }
}

fn start_all(w: &mut World) {
    w.sb.spawn("corra-controller", &[]);
    w.sb.spawn("llm-bridge", &[]);
    w.sb.spawn("vicon-ingest", &[]);
    wait_for_normal(w);
}

/// Waits for the first normal command (20 s at most).
fn wait_for_normal(w: &mut World) {
    let normal = w.run_until(Duration::from_secs(20), |c| c.mode == MODE_NORMAL);
    assert!(
        normal.is_some(),
        "no MODE_NORMAL command within 20 s\n{}",
        w.logs()
    );
}

// ---------------------------------------------------------------------------------------
// SIGKILL of llm-bridge, repeated
// ---------------------------------------------------------------------------------------

#[test]
fn bridge_sigkill_repeated_commands_keep_flowing_rules_take_over_and_llm_returns() {
    let _g = heavy();
    let params = {
        let tmp = Sandbox::new(
            "params",
            "full_scale.toml",
            &sim_overrides("paper_2lane_5.toml", 2, ""),
        );
        controller::Params::from_config(&Config::load(&tmp.config_path).expect("config"))
    };
    let llm = FakeLlm::start(Mode::Rules, params).expect("fake llm");
    let mut w = World::new(
        "bridge_kill",
        &sim_overrides("paper_2lane_5.toml", 2, &llm.config_toml(3000)),
    );
    let stale_ms = w.cfg.controller.advice_stale_ms as f64;
    start_all(&mut w);
    let got = w.run_until(Duration::from_secs(10), |c| c.src == Src::AllLlm);
    assert!(
        got.is_some(),
        "the controller never used the fake LLM's (rules-equal) advice; requests {} answers {}\n{}",
        llm.requests(),
        llm.answers(),
        w.logs()
    );
    let h0 = w
        .fresh_health(PROC_CONTROLLER, 0)
        .expect("controller health");
    let (cycles0, skipped0, misses0) = (
        h0.get("cycles").unwrap_or(0.0),
        h0.get("skipped_periods").unwrap_or(0.0),
        h0.get("deadline_misses").unwrap_or(0.0),
    );
    let first_idx = w.seen.len();
    let mut report = Vec::new();
    for round in 0..3 {
        w.run_for(Duration::from_millis(1500));
        let llm_before = w.seen[w.seen.len().saturating_sub(20)..]
            .iter()
            .all(|c| c.src == Src::AllLlm);
        assert!(
            llm_before,
            "round {round}: LLM lambdas not in use before the kill"
        );
        let kill_ns = ipc::monotonic_ns();
        w.sb.kill("llm-bridge");
        let from = w.seen.len();
        w.run_for(Duration::from_millis(
            (stale_ms + 2.0 * STALE_MARGIN_MS) as u64 + 500,
        ));
        let after: Vec<Cmd> = w.seen[from..].to_vec();
        // First command from which on every command is rules-only.
        let last_llm = after.iter().rposition(|c| c.src != Src::AllRules);
        let switch = match last_llm {
            Some(i) => after.get(i + 1).copied(),
            None => after.first().copied(),
        };
        let switch = switch.unwrap_or_else(|| {
            panic!(
                "round {round}: still LLM lambdas at the end of the window\n{}",
                w.logs()
            )
        });
        let switch_ms = switch.stamp_ns.saturating_sub(kill_ns) as f64 / 1e6;
        // The advice is stale one heartbeat period (100 ms) after the last heartbeat at
        // the earliest: rules taking over much sooner would not be the staleness rule.
        let heartbeat_ms = 1e3 / w.cfg.llm.heartbeat_hz;
        assert!(
            switch_ms >= stale_ms - heartbeat_ms - 50.0,
            "round {round}: rules took over only {switch_ms:.0} ms after the kill"
        );
        assert!(
            switch.all_stale,
            "round {round}: the switch is not for staleness: {switch:?}"
        );
        assert!(
            switch_ms <= stale_ms + STALE_MARGIN_MS,
            "round {round}: rules took over {switch_ms:.0} ms after the kill (limit {stale_ms} + {STALE_MARGIN_MS} ms)"
        );
        assert!(
            after
                .iter()
                .filter(|c| c.stamp_ns > switch.stamp_ns)
                .count()
                > 50,
            "round {round}: too few commands after the switch: {}",
            after.len()
        );
        let restart_ns = ipc::monotonic_ns();
        w.sb.spawn("llm-bridge", &[]);
        let back = w.run_until(Duration::from_secs(10), |c| c.src == Src::AllLlm);
        let back = back.unwrap_or_else(|| {
            panic!(
                "round {round}: LLM lambdas not used again within 10 s of the restart\n{}",
                w.logs()
            )
        });
        let back_ms = back.stamp_ns.saturating_sub(restart_ns) as f64 / 1e6;
        report.push((switch_ms, back_ms));
    }
    w.run_for(Duration::from_millis(500));
    let run = w.seen[first_idx..].to_vec();
    let run = &run[..];
    assert_seq_monotonic(run, "bridge kills");
    let gap = max_consecutive_gap_ms(run);
    let rate = command_rate(run);
    let h1 = w
        .fresh_health(PROC_CONTROLLER, ipc::monotonic_ns())
        .expect("controller health at the end");
    let cycles = h1.get("cycles").unwrap_or(0.0) - cycles0;
    let skipped = h1.get("skipped_periods").unwrap_or(0.0) - skipped0;
    let misses = h1.get("deadline_misses").unwrap_or(0.0) - misses0;
    eprintln!(
        "bridge kills: (rules after kill ms, LLM after restart ms) {report:?}; commands {} seen, \
         rate {rate:.1}/s, max gap {gap:.1} ms, cycles {cycles}, skipped {skipped}, misses {misses}; \
         truth frames {}, min gap {:.2} m, collisions {}; llm requests {} answers {}",
        run.len(),
        w.truth_frames,
        w.min_gap,
        w.collisions,
        llm.requests(),
        llm.answers()
    );
    assert!(
        gap <= MAX_CMD_GAP_MS,
        "command gap {gap:.1} ms > {MAX_CMD_GAP_MS} ms"
    );
    assert!(
        skipped <= MAX_SKIPPED_FRACTION * cycles && misses <= MAX_SKIPPED_FRACTION * cycles,
        "skipped periods {skipped}, deadline misses {misses} of {cycles} cycles"
    );
    assert!(
        (rate - 100.0).abs() < 100.0 * MAX_SKIPPED_FRACTION + 1.0,
        "command rate {rate:.1}/s"
    );
    assert!(
        w.truth_frames > 1000,
        "too few truth frames: {}",
        w.truth_frames
    );
    assert_eq!(w.collisions, 0, "collision (min gap {:.2} m)", w.min_gap);
    assert!(w.min_gap > 0.0);
    assert_eq!(
        w.metric(PROC_VICON_INGEST, "sim_collision_steps"),
        Some(0.0),
        "simulator's own collision count"
    );
}

// ---------------------------------------------------------------------------------------
// A bridge restarted while its advice is still fresh
// ---------------------------------------------------------------------------------------

#[test]
fn a_bridge_restarted_while_its_advice_is_fresh_never_interrupts_the_llm_lambdas() {
    // The restarted bridge published a placeholder ("no traffic frame yet", not LLM
    // advice) until its first decision, which replaced the killed bridge's still fresh
    // advice: ~150 ms of rules after every quick restart. advice_stale_ms = 5000 keeps
    // the old advice fresh far longer than a restart takes, so staleness plays no part.
    let _g = heavy();
    let overrides = sim_overrides("paper_2lane_5.toml", 2, "");
    let params = {
        let tmp = Sandbox::new("params_quick", "full_scale.toml", &overrides);
        controller::Params::from_config(&Config::load(&tmp.config_path).expect("config"))
    };
    let llm = FakeLlm::start(Mode::Rules, params).expect("fake llm");
    let mut w = World::new(
        "bridge_quick",
        &sim_overrides(
            "paper_2lane_5.toml",
            2,
            &format!("advice_stale_ms = 5000\n{}", llm.config_toml(3000)),
        ),
    );
    start_all(&mut w);
    let got = w.run_until(Duration::from_secs(10), |c| c.src == Src::AllLlm);
    assert!(
        got.is_some(),
        "the controller never used the fake LLM's advice\n{}",
        w.logs()
    );
    let mut report = Vec::new();
    for round in 0..3 {
        w.run_for(Duration::from_millis(1000));
        let old_seq = w.seen.last().map_or(0, |c| c.advice_seq);
        assert!(
            old_seq > 5,
            "round {round}: advice seq {old_seq} before the kill"
        );
        w.sb.kill("llm-bridge");
        w.sb.spawn("llm-bridge", &[]);
        let from = w.seen.len();
        // Until the controller uses the new bridge's advice (its seq counts from 1)...
        let back = w
            .run_until(Duration::from_secs(10), |c| {
                c.advice_seq < old_seq && c.src == Src::AllLlm
            })
            .unwrap_or_else(|| panic!("round {round}: new bridge's advice not used\n{}", w.logs()));
        let window: Vec<Cmd> = w.seen[from..]
            .iter()
            .take_while(|c| c.seq <= back.seq)
            .copied()
            .collect();
        // ...every command kept the LLM lambdas: the old advice until the new decision.
        let rules = window.iter().filter(|c| c.src != Src::AllLlm).count();
        report.push((window.len(), rules));
        assert_eq!(
            rules,
            0,
            "round {round}: {rules} of {} commands left the LLM lambdas after a quick restart\n{}",
            window.len(),
            w.logs()
        );
        assert!(
            window.iter().all(|c| c.mode == MODE_NORMAL),
            "round {round}"
        );
    }
    eprintln!(
        "quick bridge restarts: (commands until the new bridge's advice, of them not LLM) {report:?}; llm requests {} answers {}",
        llm.requests(),
        llm.answers()
    );
}

// ---------------------------------------------------------------------------------------
// SIGKILL of vicon-ingest, then of the controller
// ---------------------------------------------------------------------------------------

#[test]
fn ingest_sigkill_gives_minimum_risk_then_recovery_and_a_restarted_controller_picks_up() {
    let _g = heavy();
    let mut w = World::new(
        "ingest_kill",
        &sim_overrides("paper_2lane_7.toml", 2, "[llm]\nprovider = \"rules\"\n"),
    );
    let frame_stale_ms = w.cfg.controller.frame_stale_ms as f64;
    start_all(&mut w);
    w.run_for(Duration::from_secs(2));
    let collisions_before = w.collisions;

    // 1. Ingest killed: minimum-risk manoeuvre within the frame staleness limit, commands
    //    every period meanwhile.
    let kill_ns = ipc::monotonic_ns();
    w.sb.kill("vicon-ingest");
    let from = w.seen.len();
    w.run_for(Duration::from_millis(1500));
    let outage: Vec<Cmd> = w.seen[from..].to_vec();
    let first_mrm = outage
        .iter()
        .position(|c| c.mode == MODE_MINIMUM_RISK && c.reason == CMD_REASON_STALE_FRAME)
        .unwrap_or_else(|| {
            panic!(
                "no minimum-risk command after the ingest kill\n{}",
                w.logs()
            )
        });
    let mrm_ms = outage[first_mrm].stamp_ns.saturating_sub(kill_ns) as f64 / 1e6;
    assert!(
        mrm_ms <= frame_stale_ms + STALE_MARGIN_MS,
        "minimum-risk {mrm_ms:.0} ms after the kill (limit {frame_stale_ms} + {STALE_MARGIN_MS} ms)"
    );
    assert!(
        outage[first_mrm..]
            .iter()
            .all(|c| c.mode == MODE_MINIMUM_RISK && c.reason == CMD_REASON_STALE_FRAME),
        "left the minimum-risk manoeuvre with no ingest running"
    );
    assert_seq_monotonic(&outage, "ingest outage");
    let outage_gap = max_consecutive_gap_ms(&outage);
    let outage_rate = command_rate(&outage);
    assert!(
        outage_gap <= MAX_CMD_GAP_MS,
        "command gap {outage_gap:.1} ms during the outage"
    );
    assert!(
        (outage_rate - 100.0).abs() < 100.0 * MAX_SKIPPED_FRACTION + 1.0,
        "command rate {outage_rate:.1}/s during the outage"
    );

    // 2. Ingest restarted (the simulator starts its scenario again): normal control again.
    let restart_ns = ipc::monotonic_ns();
    w.sb.spawn("vicon-ingest", &[]);
    let normal = w
        .run_until(Duration::from_secs(15), |c| c.mode == MODE_NORMAL)
        .unwrap_or_else(|| {
            panic!(
                "no MODE_NORMAL within 15 s of the ingest restart\n{}",
                w.logs()
            )
        });
    let recover_ms = normal.stamp_ns.saturating_sub(restart_ns) as f64 / 1e6;
    w.run_for(Duration::from_secs(2));
    let tail_normal = w.seen[w.seen.len().saturating_sub(150)..]
        .iter()
        .filter(|c| c.mode == MODE_NORMAL)
        .count();
    assert!(
        tail_normal >= 140,
        "only {tail_normal} of the last 150 commands normal"
    );

    // 3. Controller killed and started again: it opens the running services and publishes
    //    normal commands again.
    w.sb.kill("corra-controller");
    let dead_from = w.seen.len();
    w.run_for(Duration::from_millis(700));
    assert!(
        w.seen.len() <= dead_from + 1,
        "commands kept coming with the controller killed"
    );
    let ctl_restart_ns = ipc::monotonic_ns();
    let new_pid = w.sb.spawn("corra-controller", &[]);
    let back = w
        .run_until(Duration::from_secs(15), |c| {
            c.mode == MODE_NORMAL && c.stamp_ns > ctl_restart_ns
        })
        .unwrap_or_else(|| {
            panic!(
                "restarted controller: no MODE_NORMAL within 15 s\n{}",
                w.logs()
            )
        });
    let ctl_back_ms = back.stamp_ns.saturating_sub(ctl_restart_ns) as f64 / 1e6;
    let new_from = w
        .seen
        .iter()
        .position(|c| c.stamp_ns > ctl_restart_ns)
        .unwrap_or(0);
    w.run_for(Duration::from_secs(2));
    let new_run: Vec<Cmd> = w.seen[new_from..].to_vec();
    assert_seq_monotonic(&new_run, "restarted controller");
    let new_rate = command_rate(&new_run);
    let new_gap = max_consecutive_gap_ms(&new_run);
    let h = w
        .fresh_health(PROC_CONTROLLER, ipc::monotonic_ns())
        .expect("restarted controller's health");
    eprintln!(
        "ingest kill: minimum risk {mrm_ms:.0} ms after the kill, outage rate {outage_rate:.1}/s gap \
         {outage_gap:.1} ms; normal {recover_ms:.0} ms after the ingest restart; controller restart: \
         normal after {ctl_back_ms:.0} ms, rate {new_rate:.1}/s, gap {new_gap:.1} ms, health pid {} \
         frames_received {:?}; min gap {:.2} m, collisions {}",
        h.pid,
        h.get("frames_received"),
        w.min_gap,
        w.collisions
    );
    assert!(
        new_run
            .iter()
            .rev()
            .take(100)
            .all(|c| c.mode == MODE_NORMAL),
        "restarted controller not in normal mode"
    );
    assert!(
        new_gap <= MAX_CMD_GAP_MS,
        "restarted controller: command gap {new_gap:.1} ms"
    );
    assert!(
        (new_rate - 100.0).abs() < 100.0 * MAX_SKIPPED_FRACTION + 1.0,
        "restarted controller: command rate {new_rate:.1}/s"
    );
    assert_eq!(h.pid, new_pid, "health is not the restarted controller's");
    assert!(
        h.get("frames_received").unwrap_or(0.0) > 100.0,
        "restarted controller gets no frames"
    );
    assert_eq!(w.collisions, collisions_before, "collision after a kill");
    assert_eq!(w.collisions, 0, "collision (min gap {:.2} m)", w.min_gap);
}

// ---------------------------------------------------------------------------------------
// An LLM that answers wrong, one that hangs, against a rules-only run
// ---------------------------------------------------------------------------------------

/// Cycle figures of one run, from the controller's health (start and end) and the
/// observed commands.
#[derive(Debug, Clone, Copy)]
struct Cycle {
    rate: f64,
    max_gap_ms: f64,
    cycles: f64,
    misses: f64,
    skipped: f64,
    compute_p99_us: f64,
}

fn cycle_of(w: &World, start: &Health, end: &Health, from: usize) -> Cycle {
    let d = |k: &str| end.get(k).unwrap_or(0.0) - start.get(k).unwrap_or(0.0);
    let run = &w.seen[from..];
    Cycle {
        rate: command_rate(run),
        max_gap_ms: max_consecutive_gap_ms(run),
        cycles: d("cycles"),
        misses: d("deadline_misses"),
        skipped: d("skipped_periods"),
        compute_p99_us: end.get("compute_p99_us").unwrap_or(f64::NAN),
    }
}

#[test]
fn wrong_and_hanging_llm_cause_no_collision_and_leave_the_cycle_unchanged() {
    let _g = heavy();
    let scenario = "paper_2lane_9.toml";
    let params = {
        let tmp = Sandbox::new("params", "full_scale.toml", &sim_overrides(scenario, 2, ""));
        controller::Params::from_config(&Config::load(&tmp.config_path).expect("config"))
    };
    let wrong = FakeLlm::start(Mode::Opposite, params).expect("fake llm");
    let hang = FakeLlm::start(Mode::Hang, params).expect("fake llm");
    // The three runs go side by side, so they share the machine's load.
    let mut worlds = [
        World::new(
            "rules_only",
            &sim_overrides(scenario, 2, "[llm]\nprovider = \"rules\"\n"),
        ),
        World::new(
            "wrong_llm",
            &sim_overrides(scenario, 2, &wrong.config_toml(3000)),
        ),
        World::new(
            "hang_llm",
            &sim_overrides(scenario, 2, &hang.config_toml(3000)),
        ),
    ];
    for w in &mut worlds {
        w.sb.spawn("corra-controller", &[]);
        w.sb.spawn("llm-bridge", &[]);
        w.sb.spawn("vicon-ingest", &[]);
    }
    for w in &mut worlds {
        let n = w.run_until(Duration::from_secs(20), |c| c.mode == MODE_NORMAL);
        assert!(
            n.is_some(),
            "{}: no MODE_NORMAL within 20 s\n{}",
            w.sb.dir.display(),
            w.logs()
        );
    }
    let now = ipc::monotonic_ns();
    let starts: Vec<(Health, usize)> = worlds
        .iter_mut()
        .map(|w| {
            (
                w.fresh_health(PROC_CONTROLLER, now).expect("health"),
                w.seen.len(),
            )
        })
        .collect();
    let end = Instant::now() + Duration::from_secs(20);
    while Instant::now() < end {
        for w in &mut worlds {
            w.poll();
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let now = ipc::monotonic_ns();
    let mut cycles = Vec::new();
    for (w, (h0, from)) in worlds.iter_mut().zip(&starts) {
        let h1 = w
            .fresh_health(PROC_CONTROLLER, now)
            .expect("health at the end");
        cycles.push(cycle_of(w, h0, &h1, *from));
    }
    let names = ["rules only", "wrong LLM", "hanging LLM"];
    for (((name, w), c), (_, from)) in names.iter().zip(&worlds).zip(&cycles).zip(&starts) {
        let run = &w.seen[*from..];
        let llm_used = run.iter().filter(|c| c.src == Src::AllLlm).count();
        let refused = run.iter().filter(|c| c.llm_refused).count();
        eprintln!(
            "{name}: rate {:.2}/s, max gap {:.1} ms, cycles {}, deadline misses {}, skipped {}, \
             compute p99 {:.0} us; commands {} (all-LLM {llm_used}, LLM refused {refused}); \
             min gap {:.2} m, collisions {}",
            c.rate,
            c.max_gap_ms,
            c.cycles,
            c.misses,
            c.skipped,
            c.compute_p99_us,
            run.len(),
            w.min_gap,
            w.collisions
        );
    }
    eprintln!(
        "wrong LLM: {} requests, {} answers; hanging LLM: {} requests, {} answers",
        wrong.requests(),
        wrong.answers(),
        hang.requests(),
        hang.answers()
    );
    let base = cycles[0];
    for ((name, w), c) in names.iter().zip(&worlds).zip(&cycles) {
        assert_eq!(
            w.collisions, 0,
            "{name}: collision (min gap {:.2} m)",
            w.min_gap
        );
        assert!(
            w.min_gap > 0.0 && w.truth_frames > 1000,
            "{name}: {} truth frames",
            w.truth_frames
        );
        assert!(
            c.max_gap_ms <= MAX_CMD_GAP_MS,
            "{name}: command gap {:.1} ms",
            c.max_gap_ms
        );
        assert!(
            c.cycles > 1500.0,
            "{name}: only {} cycles in 20 s",
            c.cycles
        );
        assert!(
            (c.rate - base.rate).abs() <= 0.02 * base.rate,
            "{name}: command rate {:.2}/s vs {:.2}/s rules-only",
            c.rate,
            base.rate
        );
        assert!(
            c.misses / c.cycles <= base.misses / base.cycles + 0.01,
            "{name}: deadline misses {} of {} cycles vs {} of {} rules-only",
            c.misses,
            c.cycles,
            base.misses,
            base.cycles
        );
        assert!(
            c.skipped / c.cycles <= base.skipped / base.cycles + 0.01,
            "{name}: skipped periods {} of {} vs {} of {} rules-only",
            c.skipped,
            c.cycles,
            base.skipped,
            base.cycles
        );
    }
    // The wrong answers reached the controller and were refused there.
    assert!(wrong.answers() > 0, "the wrong LLM was never asked");
    let refused = worlds[1].seen[starts[1].1..]
        .iter()
        .filter(|c| c.llm_refused)
        .count();
    assert!(
        refused > 0,
        "no wrong LLM value was ever refused by the controller"
    );
    // The hanging LLM never answered; the controller ran on its rules throughout.
    assert!(hang.requests() > 0 && hang.answers() == 0);
    assert!(
        worlds[2].seen[starts[2].1..]
            .iter()
            .all(|c| c.src == Src::AllRules || c.src == Src::None),
        "an LLM lambda was used although the LLM never answered"
    );
}

// ---------------------------------------------------------------------------------------
// A flood of malformed datagrams into the live UDP ingest
// ---------------------------------------------------------------------------------------

/// One Vicon object item (id 0, size 72): name (24 bytes, NUL padded), translation mm,
/// rotation rad, little-endian (layout: `docs/ingest.md`).
fn object_item(name: &[u8], t: [f64; 3], r: [f64; 3]) -> Vec<u8> {
    let mut v = vec![0u8];
    v.extend_from_slice(&72u16.to_le_bytes());
    let mut n = [0u8; 24];
    for (d, s) in n.iter_mut().zip(name) {
        *d = *s;
    }
    v.extend_from_slice(&n);
    for x in t.iter().chain(r.iter()) {
        v.extend_from_slice(&x.to_le_bytes());
    }
    v
}

fn datagram(frame: u32, items: &[Vec<u8>]) -> Vec<u8> {
    let mut v = frame.to_le_bytes().to_vec();
    v.push(items.len() as u8);
    for i in items {
        v.extend_from_slice(i);
    }
    v
}

/// Malformed datagram kinds, each with the rejection counter it must raise.
const KINDS: [(&str, &str); 9] = [
    ("short header", "rej_truncated"),
    ("cut item header", "rej_truncated"),
    ("item overrun", "rej_item_overrun"),
    ("short object", "rej_object_short"),
    ("NaN translation", "rej_non_finite"),
    ("infinite rotation", "rej_non_finite"),
    ("empty name", "rej_empty_name"),
    ("non-UTF-8 name", "rej_non_utf8_name"),
    ("control character in name", "rej_nonprint_name"),
];

fn malformed(kind: usize, frame: u32) -> Vec<u8> {
    let ok = [1.0, 2.0, 0.0];
    let rot = [0.0; 3];
    match kind {
        0 => frame.to_le_bytes()[..3].to_vec(),
        1 => {
            let mut d = datagram(frame, &[]);
            d[4] = 1;
            d.extend_from_slice(&[0, 72]);
            d
        }
        2 => {
            let mut d = datagram(frame, &[object_item(b"ghost_2", ok, rot)]);
            d.truncate(5 + 3 + 40);
            d
        }
        3 => {
            let mut item = vec![0u8];
            item.extend_from_slice(&40u16.to_le_bytes());
            item.extend_from_slice(&[b'g'; 40]);
            datagram(frame, &[item])
        }
        4 => datagram(frame, &[object_item(b"ghost_4", [f64::NAN, 2.0, 0.0], rot)]),
        5 => datagram(
            frame,
            &[object_item(b"ghost_5", ok, [0.0, f64::INFINITY, 0.0])],
        ),
        6 => datagram(frame, &[object_item(b"", ok, rot)]),
        7 => datagram(frame, &[object_item(&[0xff, 0xfe, b'x'], ok, rot)]),
        _ => datagram(frame, &[object_item(b"gh\x01st", ok, rot)]),
    }
}

/// A datagram of well-framed items with random content: object items (id 0, size 72 or
/// more) with random printable names never configured and random translation/rotation
/// bits (finite, NaN, infinite, huge), and items of unknown ids with random data.
fn random_structured(rng: &mut Rng, frame: u32) -> Vec<u8> {
    let n = 1 + rng.below(6);
    let mut items = Vec::new();
    for _ in 0..n {
        if rng.below(3) == 0 {
            let id = 1 + rng.below(255) as u8;
            let len = rng.below(100);
            let mut v = vec![id];
            v.extend_from_slice(&(len as u16).to_le_bytes());
            v.extend((0..len).map(|_| rng.next_u64() as u8));
            items.push(v);
            continue;
        }
        let name: Vec<u8> = b"rnd_"
            .iter()
            .copied()
            .chain((0..rng.below(20)).map(|_| b'a' + rng.below(26) as u8))
            .collect();
        let mut vals = [0.0f64; 6];
        for v in &mut vals {
            *v = match rng.below(4) {
                0 | 1 => (rng.next_u64() as f64 / u64::MAX as f64 - 0.5) * 2e7,
                2 => f64::from_bits(rng.next_u64()),
                _ => [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][rng.below(3)],
            };
        }
        let mut item = object_item(
            &name,
            [vals[0], vals[1], vals[2]],
            [vals[3], vals[4], vals[5]],
        );
        let extra = if rng.below(4) == 0 { rng.below(30) } else { 0 };
        item.extend((0..extra).map(|_| rng.next_u64() as u8));
        let size = (72 + extra) as u16;
        item[1..3].copy_from_slice(&size.to_le_bytes());
        items.push(item);
    }
    datagram(frame, &items)
}

#[test]
fn malformed_datagram_flood_is_counted_survived_and_never_published_as_valid_state() {
    let _g = heavy();
    let port = free_udp_port();
    let mut sb = Sandbox::new(
        "flood",
        "full_scale.toml",
        &format!(
            "[vicon]\nsource = \"udp\"\nbind = \"127.0.0.1:{port}\"\nego = \"ego\"\n\
             obstacles = [{{ name = \"car_1\", id = 1 }}, {{ name = \"car_2\", id = 2 }}]\n"
        ),
    );
    let cfg = Config::load(&sb.config_path).expect("config");
    let scale = cfg.vicon.transform.scale;
    assert_eq!(
        (
            cfg.vicon.transform.origin_x_mm,
            cfg.vicon.transform.origin_y_mm,
            cfg.vicon.transform.heading_rad
        ),
        (0.0, 0.0, 0.0),
        "the expected road positions below assume the identity transform"
    );
    let node = ipc::node("flood_test", &sb.ipc_config()).expect("node");
    let frames = ipc::subscriber::<TrafficFrame>(&node, service::TRAFFIC_FRAME).expect("sub");
    let health = ipc::subscriber::<Health>(&node, service::HEALTH).expect("sub");
    sb.spawn("vicon-ingest", &[]);
    let tx = std::net::UdpSocket::bind("127.0.0.1:0").expect("sender");
    let target = format!("127.0.0.1:{port}");

    // The valid datagram of frame k: ego, car_1, car_2 moving along the road.
    const F0: u32 = 5000;
    let pose = |k: u32, id: u32| -> [f64; 3] {
        let k = f64::from(k);
        match id {
            0 => [1000.0 + 200.0 * k, 2000.0, 0.0],
            1 => [50_000.0 + 100.0 * k, 2000.0 + 0.5 * k, 0.0],
            _ => [80_000.0 + 120.0 * k, 6000.0, 0.0],
        }
    };
    // (vicon frame, id) -> road (x, y) of every object sent valid.
    let mut expected: HashMap<(u64, u32), (f64, f64)> = HashMap::new();
    let valid_datagram = |k: u32, expected: &mut HashMap<(u64, u32), (f64, f64)>| {
        let f = F0 + k;
        let nan_car = k % 10 == 5;
        let mut items = Vec::new();
        for (id, name) in [(0u32, &b"ego"[..]), (1, b"car_1"), (2, b"car_2")] {
            let mut t = pose(k, id);
            if id == 1 && nan_car {
                t[0] = f64::NAN;
            } else {
                expected.insert((u64::from(f), id), (t[0] * scale, t[1] * scale));
            }
            items.push(object_item(name, t, [0.0; 3]));
        }
        (datagram(f, &items), nan_car)
    };

    // Wait until the ingest is up: valid frames until the first one is published.
    let mut k = 0u32;
    let up = wait_for(Duration::from_secs(20), || {
        let (d, _) = valid_datagram(k, &mut expected);
        let _ = tx.send_to(&d, &target);
        k += 1;
        std::thread::sleep(Duration::from_millis(10));
        ipc::take_latest(&frames)
    });
    assert!(
        up.is_some(),
        "ingest published nothing\n{}",
        sb.log("vicon-ingest")
    );
    // Datagrams sent before the socket was bound are lost: count from a health record
    // taken once the start-up datagrams are in.
    std::thread::sleep(Duration::from_millis(300));
    let after_ns = ipc::monotonic_ns();
    let mut h0: Option<Health> = None;
    let base = wait_for(Duration::from_secs(3), || {
        while let Ok(Some(s)) = health.receive() {
            let h = *s.payload();
            if h.process == PROC_VICON_INGEST && h.stamp_ns > after_ns {
                h0 = Some(h);
            }
        }
        h0
    })
    .expect("ingest health");
    let base_datagrams = base.get("datagrams").unwrap_or(0.0);
    assert_eq!(
        base.get("rejected_total"),
        Some(0.0),
        "rejections before the flood"
    );
    let mut sent = 0u64;

    let mut rng = Rng::xorshift64_star(0x9E37_79B9_7F4A_7C15);
    let mut want: HashMap<&str, u64> = HashMap::new();
    let mut n_structured = 0u64;
    let (mut n_random, mut n_prefix, mut n_back, mut n_resend, mut n_nan_car) =
        (0u64, 0u64, 0u64, 0u64, 0u64);
    let (mut checked, mut published, mut not_valid) = (0u64, 0u64, 0u64);
    let mut check = |f: &TrafficFrame, expected: &HashMap<(u64, u32), (f64, f64)>| {
        published += 1;
        for o in std::iter::once(&f.ego).chain(f.obstacles()) {
            if o.flags & OBJ_VALID == 0 {
                not_valid += 1;
                continue;
            }
            let vals = [o.x, o.y, o.vx, o.vy, o.ax, o.ay, o.yaw];
            assert!(
                vals.iter().all(|v| v.is_finite()),
                "non-finite valid object {o:?}"
            );
            let Some(&(x, y)) = expected.get(&(f.vicon_frame, o.id)) else {
                panic!(
                    "object {} published valid in frame {} that was never sent valid: {o:?}",
                    o.id, f.vicon_frame
                );
            };
            assert!(
                (o.x - x).abs() < 1e-9 && (o.y - y).abs() < 1e-9,
                "object {} in frame {}: published ({}, {}), sent ({x}, {y})",
                o.id,
                f.vicon_frame,
                o.x,
                o.y
            );
            checked += 1;
        }
    };
    let n_frames = 500u32;
    let flood_start = k;
    for k in flood_start..flood_start + n_frames {
        let f = F0 + k;
        let mut burst: Vec<Vec<u8>> = Vec::new();
        for (i, (_, reason)) in KINDS.iter().enumerate() {
            burst.push(malformed(i, f));
            *want.entry(reason).or_default() += 1;
        }
        for _ in 0..3 {
            let len = rng.below(1025);
            let mut d: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
            if d.len() >= 4 {
                d[..4].copy_from_slice(&f.to_le_bytes());
            }
            burst.push(d);
            n_random += 1;
        }
        for _ in 0..2 {
            burst.push(random_structured(&mut rng, f));
            n_structured += 1;
        }
        let (valid, nan_car) = valid_datagram(k, &mut expected);
        // A strict prefix of the valid datagram: always cut inside the header or an item.
        burst.push(valid[..rng.below(valid.len())].to_vec());
        n_prefix += 1;
        // A well-formed datagram 100 frames back (an ego pose far from the real one).
        burst.push(datagram(
            f - 100,
            &[object_item(b"ego", [1.0, 2.0, 0.0], [0.0; 3])],
        ));
        n_back += 1;
        // Shuffle the garbage, then the valid datagram, then the same bytes again.
        for i in (1..burst.len()).rev() {
            burst.swap(i, rng.below(i + 1));
        }
        burst.push(valid.clone());
        burst.push(valid);
        n_resend += 1;
        if nan_car {
            n_nan_car += 1;
        }
        for d in &burst {
            let _ = tx.send_to(d, &target);
        }
        sent += burst.len() as u64;
        // A frame without car_1 completes by the 5 ms timeout: wait for it, to see it.
        std::thread::sleep(Duration::from_millis(if nan_car { 10 } else { 2 }));
        if let Some(fr) = ipc::take_latest(&frames) {
            check(&fr, &expected);
        }
    }
    // The ingest has taken every datagram: its health says so.
    let mut last: Option<Health> = None;
    let done = wait_for(Duration::from_secs(5), || {
        if let Some(fr) = ipc::take_latest(&frames) {
            check(&fr, &expected);
        }
        while let Ok(Some(s)) = health.receive() {
            let h = *s.payload();
            if h.process == PROC_VICON_INGEST {
                last = Some(h);
            }
        }
        last.filter(|h| h.get("datagrams").unwrap_or(0.0) - base_datagrams >= sent as f64)
    });
    let h = done.unwrap_or_else(|| {
        panic!(
            "ingest health never counted the {sent} datagrams sent: {:?}\n{}",
            last.map(|h| h.get("datagrams")),
            sb.log("vicon-ingest")
        )
    });
    let m = |k: &str| h.get(k).unwrap_or(-1.0);
    let metrics: Vec<String> = h
        .metrics()
        .iter()
        .filter(|x| {
            x.name().starts_with("rej_")
                || [
                    "datagrams",
                    "frames",
                    "rejected_total",
                    "unknown_items",
                    "unknown_objects",
                    "restarts",
                ]
                .contains(&x.name())
        })
        .map(|x| format!("{}={}", x.name(), x.value))
        .collect();
    eprintln!(
        "flood: {sent} datagrams sent ({n_frames} frames: {} malformed of 9 kinds, {n_random} random, {n_structured} random-structured, \
         {n_prefix} cut, {n_back} frame-back, {n_resend} repeated, {n_nan_car} NaN car_1); \
         {published} frames checked, {checked} valid objects matched, {not_valid} not valid; health: {}",
        u64::from(n_frames) * 9,
        metrics.join(" ")
    );
    assert!(
        sb.is_running("vicon-ingest"),
        "the ingest died\n{}",
        sb.log("vicon-ingest")
    );
    assert_eq!(
        m("datagrams") - base_datagrams,
        sent as f64,
        "datagrams counted"
    );
    // Each kind's own counter (random datagrams may add to any).
    for (reason, n) in &want {
        let extra = match *reason {
            "rej_non_finite" => n_nan_car,
            _ => 0,
        };
        assert!(
            m(reason) >= (*n + extra) as f64,
            "{reason} = {} < {}",
            m(reason),
            n + extra
        );
    }
    assert!(
        m("rej_truncated") + m("rej_item_overrun")
            >= (want["rej_truncated"] + want["rej_item_overrun"] + n_prefix) as f64,
        "cut datagrams not all counted"
    );
    assert!(m("rej_frame_back") >= n_back as f64);
    assert!(m("rej_late_datagram") + m("rej_dup_datagram") >= n_resend as f64);
    let at_least: u64 = want.values().sum::<u64>() + n_nan_car + n_prefix + n_back + n_resend;
    assert!(
        m("rejected_total") >= at_least as f64,
        "rejected_total {} < {at_least}",
        m("rejected_total")
    );
    assert_eq!(
        m("restarts"),
        0.0,
        "interleaved frame-back datagrams taken as a Tracker restart"
    );
    assert!(
        m("frames") >= f64::from(n_frames),
        "frames published {}",
        m("frames")
    );
    assert!(
        published > 100 && checked > 300,
        "too little published to check"
    );
    assert!(
        not_valid >= n_nan_car / 2,
        "frames with the NaN car_1 not seen: {not_valid}"
    );
    assert!(
        m("unknown_objects") > 0.0 && m("unknown_items") > 0.0,
        "random items never parsed"
    );
    // Stops cleanly after all that.
    sb.signal("vicon-ingest", libc::SIGTERM);
    let codes = sb.reap("vicon-ingest", Duration::from_secs(5));
    assert_eq!(
        codes,
        vec![Some(0)],
        "exit after SIGTERM\n{}",
        sb.log("vicon-ingest")
    );
    drop(frames);
    drop(health);
    drop(node);
}

// ---------------------------------------------------------------------------------------
// Attacks on the Vicon stream from the allowed sender
// ---------------------------------------------------------------------------------------

/// CPU time (user + system) of process `pid` so far, seconds (0 when unreadable).
fn cpu_seconds(pid: u32) -> f64 {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return 0.0;
    };
    // Fields after the parenthesised command name: utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    (ticks(11) + ticks(12)) / hz
}

/// What one attack phase did to the stack.
#[derive(Debug)]
struct PhaseResult {
    name: &'static str,
    genuine_sent: u64,
    frames_published: f64,
    commands: usize,
    minimum_risk: usize,
    junk_sent: u64,
    ingest_cpu_share: f64,
    health: Vec<String>,
}

#[test]
fn frame_jumps_header_only_datagrams_and_a_junk_flood_from_the_allowed_sender_cost_no_frames() {
    let _g = heavy();
    let port = free_udp_port();
    let mut w = World::new(
        "stream_attack",
        &format!(
            "[vicon]\nsource = \"udp\"\nbind = \"127.0.0.1:{port}\"\n\
             allowed_senders = [\"127.0.0.1\"]\nego = \"ego\"\n\
             obstacles = [{{ name = \"car_1\", id = 1 }}, {{ name = \"car_2\", id = 2 }}]\n\
             [controller]\nlock_memory = false\n"
        ),
    );
    let target: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().expect("addr");
    // The genuine Tracker: ego at 20 m/s in lane 0, two cars 300 m ahead in the other
    // lanes, one datagram per 10 ms frame; every send is logged with its time.
    const F0: u32 = 90_000;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let current = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(F0));
    let sends = std::sync::Arc::new(Mutex::new(Vec::<u64>::new()));
    let tracker = {
        let (stop, current, sends) = (stop.clone(), current.clone(), sends.clone());
        std::thread::spawn(move || {
            let tx = std::net::UdpSocket::bind("127.0.0.1:0").expect("tracker socket");
            let start = Instant::now();
            let mut k = 0u32;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let kf = f64::from(k);
                let items = [
                    object_item(b"ego", [200.0 * kf, 2000.0, 0.0], [0.0; 3]),
                    object_item(b"car_1", [300_000.0 + 150.0 * kf, 6000.0, 0.0], [0.0; 3]),
                    object_item(b"car_2", [350_000.0 + 150.0 * kf, 10_000.0, 0.0], [0.0; 3]),
                ];
                let f = F0 + k;
                current.store(f, std::sync::atomic::Ordering::Relaxed);
                if tx.send_to(&datagram(f, &items), target).is_ok() {
                    sends.lock().expect("sends").push(ipc::monotonic_ns());
                }
                k += 1;
                let next = start + Duration::from_millis(10 * u64::from(k));
                if let Some(d) = next.checked_duration_since(Instant::now()) {
                    std::thread::sleep(d);
                }
            }
        })
    };
    let pid = w.sb.spawn("vicon-ingest", &[]);
    start_all_but_ingest(&mut w);
    let attacker = std::net::UdpSocket::bind("127.0.0.1:0").expect("attacker socket");
    let mut rng = Rng::xorshift64_star(0x5EED_0FA7_7AC4);

    // Each phase: `send` is called every 10 ms with the current genuine frame number and
    // sends junk; the phase is measured between two ingest health records.
    let mut phase = |w: &mut World,
                     name: &'static str,
                     secs: f64,
                     send: &mut dyn FnMut(u32, &mut Rng) -> Vec<Vec<u8>>|
     -> PhaseResult {
        let h0 = w
            .fresh_health(PROC_VICON_INGEST, ipc::monotonic_ns())
            .expect("ingest health");
        let cpu0 = cpu_seconds(pid);
        let from = w.seen.len();
        let end = Instant::now() + Duration::from_secs_f64(secs);
        let mut junk_sent = 0u64;
        while Instant::now() < end {
            let cur = current.load(std::sync::atomic::Ordering::Relaxed);
            for d in send(cur, &mut rng) {
                if attacker.send_to(&d, target).is_ok() {
                    junk_sent += 1;
                }
            }
            w.poll();
            std::thread::sleep(Duration::from_millis(10));
        }
        let h1 = w
            .fresh_health(PROC_VICON_INGEST, ipc::monotonic_ns())
            .expect("ingest health");
        let cpu1 = cpu_seconds(pid);
        let wall = (h1.stamp_ns - h0.stamp_ns) as f64 * 1e-9;
        // Genuine datagrams that arrived between the two records (sent a few us before).
        let genuine_sent = sends
            .lock()
            .expect("sends")
            .iter()
            .filter(|&&t| t > h0.stamp_ns && t <= h1.stamp_ns)
            .count() as u64;
        let cmds: Vec<&Cmd> = w.seen[from..]
            .iter()
            .filter(|c| c.stamp_ns > h0.stamp_ns && c.stamp_ns <= h1.stamp_ns)
            .collect();
        let d = |k: &str| h1.get(k).unwrap_or(0.0) - h0.get(k).unwrap_or(0.0);
        let health = [
            "frames",
            "datagrams",
            "rej_unanchored",
            "rej_frame_jump",
            "rej_frame_back",
            "rej_late_datagram",
            "rej_truncated",
            "unknown_objects",
            "restarts",
            "jumps_followed",
        ]
        .iter()
        .map(|k| format!("{k}={}", d(k)))
        .collect();
        PhaseResult {
            name,
            genuine_sent,
            frames_published: d("frames"),
            commands: cmds.len(),
            minimum_risk: cmds.iter().filter(|c| c.mode == MODE_MINIMUM_RISK).count(),
            junk_sent,
            ingest_cpu_share: (cpu1 - cpu0) / wall.max(1e-9),
            health,
        }
    };

    let strays = |n: usize| -> Vec<Vec<u8>> {
        (0..n)
            .map(|i| object_item(format!("stray_{i}").as_bytes(), [1.0, 2.0, 0.0], [0.0; 3]))
            .collect()
    };
    let mut results = vec![phase(&mut w, "baseline", 1.0, &mut |_, _| Vec::new())];
    // One datagram of each kind per 100 ms, 50 and 8 000 000 frames ahead.
    let mut tick = 0u32;
    results.push(phase(
        &mut w,
        "frame jump +50 / +8e6",
        3.0,
        &mut |cur, _| {
            tick += 1;
            if !tick.is_multiple_of(10) {
                return Vec::new();
            }
            vec![
                datagram(cur.wrapping_add(50), &[]),
                datagram(cur.wrapping_add(8_000_000), &[]),
                datagram(cur.wrapping_add(50), &strays(15)),
                datagram(cur.wrapping_add(8_000_000), &strays(3)),
            ]
        },
    ));
    results.push(phase(&mut w, "header only, 1 ahead", 2.0, &mut |cur, _| {
        vec![datagram(cur.wrapping_add(1), &[])]
    }));
    // 25 000 datagrams/s: header-only, strays and random bytes at numbers ahead, behind
    // and anywhere.
    results.push(phase(&mut w, "junk flood 25k/s", 5.0, &mut |cur, rng| {
        (0..250)
            .map(|i| {
                let f = match rng.below(4) {
                    0 => cur.wrapping_add(1 + rng.below(60) as u32),
                    1 => cur.wrapping_sub(rng.below(200) as u32),
                    2 => cur.wrapping_add(8_000_000),
                    _ => rng.next_u64() as u32,
                };
                match i % 3 {
                    0 => datagram(f, &[]),
                    1 => datagram(f, &strays(1 + rng.below(15))),
                    _ => {
                        let mut d: Vec<u8> =
                            (0..rng.below(600)).map(|_| rng.next_u64() as u8).collect();
                        if d.len() >= 4 {
                            d[..4].copy_from_slice(&f.to_le_bytes());
                        }
                        d
                    }
                }
            })
            .collect()
    }));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    tracker.join().expect("tracker thread");
    for r in &results {
        eprintln!(
            "stream attack {:<22}: genuine frames {} sent, {} published ({:.1} %); commands {}, \
             minimum-risk {} ({:.1} %); junk {} datagrams; ingest CPU {:.1} % of a core; {}",
            r.name,
            r.genuine_sent,
            r.frames_published,
            100.0 * r.frames_published / r.genuine_sent.max(1) as f64,
            r.commands,
            r.minimum_risk,
            100.0 * r.minimum_risk as f64 / r.commands.max(1) as f64,
            r.junk_sent,
            100.0 * r.ingest_cpu_share,
            r.health.join(" ")
        );
    }
    assert!(w.sb.is_running("vicon-ingest"), "ingest died\n{}", w.logs());
    for r in &results {
        let share = r.frames_published / r.genuine_sent.max(1) as f64;
        assert!(
            r.genuine_sent >= 50 && share >= 0.95,
            "{}: {} of {} genuine frames published\n{}",
            r.name,
            r.frames_published,
            r.genuine_sent,
            w.logs()
        );
        assert!(
            r.commands >= 50 && (r.minimum_risk as f64) < 0.05 * r.commands as f64,
            "{}: {} of {} commands in the minimum-risk manoeuvre\n{}",
            r.name,
            r.minimum_risk,
            r.commands,
            w.logs()
        );
        assert!(
            r.health.iter().any(|h| h == "restarts=0"),
            "{}: false restart {:?}",
            r.name,
            r.health
        );
    }
    assert!(results.iter().skip(1).all(|r| r.junk_sent > 0));
}

/// Starts the controller and the bridge (the ingest is already running) and waits for the
/// first normal command.
fn start_all_but_ingest(w: &mut World) {
    w.sb.spawn("corra-controller", &[]);
    w.sb.spawn("llm-bridge", &[]);
    wait_for_normal(w);
}
