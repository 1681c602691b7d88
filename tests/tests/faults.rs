//! Fault-injection system tests: the real `vicon-ingest` (simulator or live UDP),
//! `corra-controller` and `llm-bridge` binaries in private iceoryx2 sandboxes, with
//! processes killed (SIGKILL) and restarted mid-run, LLM servers that lie or hang, and a
//! flood of malformed Vicon datagrams. What each test shows and the bounds it uses are in
//! `docs/system_tests.md`.

use controller::config::Config;
use shm_types::ipc::{self, Sub};
use shm_types::{
    CMD_REASON_STALE_FRAME, ControlCommand, Health, LAMBDA_SRC_LLM, LAMBDA_SRC_RULES,
    LREASON_INFEASIBLE, LREASON_UNSAFE, MODE_MINIMUM_RISK, MODE_NORMAL, OBJ_VALID,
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
    mode: u32,
    reason: u32,
    src: Src,
    /// Some obstacle's LLM value was refused as unsafe or infeasible.
    llm_refused: bool,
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
            mode: c.mode,
            reason: c.reason,
            src,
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
            && self.seen.last().is_none_or(|l| l.seq != c.seq || l.stamp_ns != c.stamp_ns)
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
    let start = (start..s.len()).find(|&i| s.is_char_boundary(i)).unwrap_or(0);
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
    let normal = w.run_until(Duration::from_secs(20), |c| c.mode == MODE_NORMAL);
    assert!(normal.is_some(), "no MODE_NORMAL command within 20 s\n{}", w.logs());
}

// ---------------------------------------------------------------------------------------
// SIGKILL of llm-bridge, repeated
// ---------------------------------------------------------------------------------------

#[test]
fn bridge_sigkill_repeated_commands_keep_flowing_rules_take_over_and_llm_returns() {
    let _g = heavy();
    let params = {
        let tmp = Sandbox::new("params", "full_scale.toml", &sim_overrides("paper_2lane_5.toml", 2, ""));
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
        let kill_ns = ipc::monotonic_ns();
        w.sb.kill("llm-bridge");
        let from = w.seen.len();
        w.run_for(Duration::from_millis((stale_ms + 2.0 * STALE_MARGIN_MS) as u64 + 500));
        let after: Vec<Cmd> = w.seen[from..].to_vec();
        // First command from which on every command is rules-only.
        let last_llm = after.iter().rposition(|c| c.src != Src::AllRules);
        let switch = match last_llm {
            Some(i) => after.get(i + 1).copied(),
            None => after.first().copied(),
        };
        let switch = switch.unwrap_or_else(|| {
            panic!("round {round}: still LLM lambdas at the end of the window\n{}", w.logs())
        });
        let switch_ms = switch.stamp_ns.saturating_sub(kill_ns) as f64 / 1e6;
        assert!(
            switch_ms <= stale_ms + STALE_MARGIN_MS,
            "round {round}: rules took over {switch_ms:.0} ms after the kill (limit {stale_ms} + {STALE_MARGIN_MS} ms)"
        );
        assert!(
            after.iter().filter(|c| c.stamp_ns > switch.stamp_ns).count() > 50,
            "round {round}: too few commands after the switch: {}",
            after.len()
        );
        let restart_ns = ipc::monotonic_ns();
        w.sb.spawn("llm-bridge", &[]);
        let back = w.run_until(Duration::from_secs(10), |c| c.src == Src::AllLlm);
        let back = back.unwrap_or_else(|| {
            panic!("round {round}: LLM lambdas not used again within 10 s of the restart\n{}", w.logs())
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
    assert!(gap <= MAX_CMD_GAP_MS, "command gap {gap:.1} ms > {MAX_CMD_GAP_MS} ms");
    assert!(
        skipped <= MAX_SKIPPED_FRACTION * cycles,
        "skipped periods {skipped} of {cycles} cycles"
    );
    assert!((rate - 100.0).abs() < 100.0 * MAX_SKIPPED_FRACTION + 1.0, "command rate {rate:.1}/s");
    assert!(w.truth_frames > 1000, "too few truth frames: {}", w.truth_frames);
    assert_eq!(w.collisions, 0, "collision (min gap {:.2} m)", w.min_gap);
    assert!(w.min_gap > 0.0);
    assert_eq!(
        w.metric(PROC_VICON_INGEST, "sim_collision_steps"),
        Some(0.0),
        "simulator's own collision count"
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
        .unwrap_or_else(|| panic!("no minimum-risk command after the ingest kill\n{}", w.logs()));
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
    assert!(outage_gap <= MAX_CMD_GAP_MS, "command gap {outage_gap:.1} ms during the outage");
    assert!(
        (outage_rate - 100.0).abs() < 100.0 * MAX_SKIPPED_FRACTION + 1.0,
        "command rate {outage_rate:.1}/s during the outage"
    );

    // 2. Ingest restarted (the simulator starts its scenario again): normal control again.
    let restart_ns = ipc::monotonic_ns();
    w.sb.spawn("vicon-ingest", &[]);
    let normal = w
        .run_until(Duration::from_secs(15), |c| c.mode == MODE_NORMAL)
        .unwrap_or_else(|| panic!("no MODE_NORMAL within 15 s of the ingest restart\n{}", w.logs()));
    let recover_ms = normal.stamp_ns.saturating_sub(restart_ns) as f64 / 1e6;
    w.run_for(Duration::from_secs(2));
    let tail_normal = w.seen[w.seen.len().saturating_sub(150)..]
        .iter()
        .filter(|c| c.mode == MODE_NORMAL)
        .count();
    assert!(tail_normal >= 140, "only {tail_normal} of the last 150 commands normal");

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
        .unwrap_or_else(|| panic!("restarted controller: no MODE_NORMAL within 15 s\n{}", w.logs()));
    let ctl_back_ms = back.stamp_ns.saturating_sub(ctl_restart_ns) as f64 / 1e6;
    let new_from = w.seen.iter().position(|c| c.stamp_ns > ctl_restart_ns).unwrap_or(0);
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
        new_run.iter().rev().take(100).all(|c| c.mode == MODE_NORMAL),
        "restarted controller not in normal mode"
    );
    assert!(new_gap <= MAX_CMD_GAP_MS, "restarted controller: command gap {new_gap:.1} ms");
    assert!(
        (new_rate - 100.0).abs() < 100.0 * MAX_SKIPPED_FRACTION + 1.0,
        "restarted controller: command rate {new_rate:.1}/s"
    );
    assert_eq!(h.pid, new_pid, "health is not the restarted controller's");
    assert!(h.get("frames_received").unwrap_or(0.0) > 100.0, "restarted controller gets no frames");
    assert_eq!(w.collisions, collisions_before, "collision after a kill");
    assert_eq!(w.collisions, 0, "collision (min gap {:.2} m)", w.min_gap);
}
