//! A demo run as recorded from shared memory (traffic frames, commands, advice, health),
//! the figures computed from it, and the report folder (plots, metrics JSON, CSV).

pub mod corridor;
pub mod geometry;
pub mod plots;

use geometry::Rect;
use serde::Serialize;
use shm_types::{
    ADVICE_FALLBACK, ADVICE_LLM, ADVICE_RULES, ControlCommand, LAMBDA_SRC_LLM, LAMBDA_SRC_RULES,
    LambdaAdvice, MODE_MINIMUM_RISK, MODE_NORMAL, MODE_WAITING, TrafficFrame,
};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// One object of a recorded frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ObjSample {
    pub id: u32,
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    pub yaw: f64,
    pub valid: bool,
}

impl ObjSample {
    fn from_shm(o: &shm_types::ObjectState) -> Self {
        Self {
            id: o.id,
            x: o.x,
            y: o.y,
            vx: o.vx,
            vy: o.vy,
            yaw: o.yaw,
            valid: o.is_valid(),
        }
    }

    fn finite(&self) -> bool {
        [self.x, self.y, self.vx, self.vy, self.yaw]
            .iter()
            .all(|v| v.is_finite())
    }
}

/// One recorded traffic frame; `t` is seconds since the first frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRec {
    pub t: f64,
    pub seq: u64,
    pub ego: ObjSample,
    pub obstacles: Vec<ObjSample>,
}

/// The lambda the controller used for one obstacle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LambdaRec {
    pub id: u32,
    pub lambda: i32,
    pub source: u32,
    pub reason: u32,
}

/// One recorded control command.
#[derive(Debug, Clone, PartialEq)]
pub struct CommandRec {
    pub t: f64,
    pub seq: u64,
    pub mode: u32,
    pub reason: u32,
    pub ux: f64,
    pub uy: f64,
    pub solve_us: f64,
    pub solve_status: u32,
    pub iterations: u32,
    pub lambdas: Vec<LambdaRec>,
    /// Planned states [x, y, vx, vy].
    pub plan: Vec<[f64; 4]>,
    /// Planned controls [ux, uy] and the plan's step, s.
    pub controls: Vec<[f64; 2]>,
    pub dt: f64,
    /// The car's command (acceleration, steering angle, speed set-point) when it is valid.
    pub car: Option<[f64; 3]>,
}

/// One recorded advice sample (decisions and heartbeats).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdviceRec {
    pub t: f64,
    pub seq: u64,
    pub decision_seq: u64,
    pub source: u32,
    pub reason: u32,
}

/// Everything a demo run recorded, in arrival order.
#[derive(Debug, Clone, Default)]
pub struct Recording {
    /// CLOCK_MONOTONIC of the first frame, ns (the time origin).
    pub t0_ns: Option<u64>,
    pub frames: Vec<FrameRec>,
    pub commands: Vec<CommandRec>,
    pub advice: Vec<AdviceRec>,
    /// Latest health metrics per process name.
    pub health: BTreeMap<String, BTreeMap<String, f64>>,
    /// Times the demo restarted the LLM bridge.
    pub bridge_restarts: u32,
}

impl Recording {
    fn t_of(&mut self, stamp_ns: u64) -> f64 {
        let t0 = *self.t0_ns.get_or_insert(stamp_ns);
        (stamp_ns as f64 - t0 as f64) * 1e-9
    }

    pub fn push_frame(&mut self, f: &TrafficFrame) {
        let t = self.t_of(f.stamp_ns);
        self.frames.push(FrameRec {
            t,
            seq: f.seq,
            ego: ObjSample::from_shm(&f.ego),
            obstacles: f.obstacles().iter().map(ObjSample::from_shm).collect(),
        });
    }

    pub fn push_command(&mut self, c: &ControlCommand) {
        if self.t0_ns.is_none() {
            return; // no time origin before the first frame
        }
        let t = self.t_of(c.stamp_ns);
        let n_obs = (c.n_obstacles as usize).min(c.lambda.len());
        let rows = (c.horizon as usize + 1).min(c.plan_states.len());
        self.commands.push(CommandRec {
            t,
            seq: c.seq,
            mode: c.mode,
            reason: c.reason,
            ux: c.ux,
            uy: c.uy,
            solve_us: c.solve_ns as f64 * 1e-3,
            solve_status: c.solve_status,
            iterations: c.iterations,
            lambdas: c
                .lambda
                .iter()
                .take(n_obs)
                .map(|l| LambdaRec {
                    id: l.obstacle_id,
                    lambda: l.lambda,
                    source: l.source,
                    reason: l.reason,
                })
                .collect(),
            plan: c.plan_states.iter().take(rows).copied().collect(),
            controls: c
                .plan_controls
                .iter()
                .take(rows.saturating_sub(1))
                .copied()
                .collect(),
            dt: c.dt,
            car: (c.car.valid == 1).then_some([c.car.accel, c.car.steer, c.car.speed]),
        });
    }

    pub fn push_advice(&mut self, a: &LambdaAdvice) {
        if self.t0_ns.is_none() {
            return;
        }
        let t = self.t_of(a.heartbeat_ns);
        self.advice.push(AdviceRec {
            t,
            seq: a.seq,
            decision_seq: a.decision_seq,
            source: a.source,
            reason: a.reason,
        });
    }

    /// The last command at or before time `t`.
    /// The car's lateral tracking error per frame, (t, m): the signed distance of the ego
    /// from the plan of the newest command before the frame whose car command is valid
    /// (frames before the first such command have none).
    pub fn tracking_errors(&self) -> Vec<(f64, f64)> {
        let mut out = Vec::new();
        let mut j = 0;
        let mut following: Option<&CommandRec> = None;
        for f in self.frames.iter().filter(|f| f.ego.finite()) {
            while let Some(c) = self.commands.get(j).filter(|c| c.t <= f.t) {
                if c.car.is_some() && c.plan.len() >= 2 {
                    following = Some(c);
                }
                j += 1;
            }
            if let Some(c) = following {
                let r = controller::vehicle::nearest(&c.plan, &c.controls, c.dt, f.ego.x, f.ego.y);
                out.push((f.t, r.lateral));
            }
        }
        out
    }

    pub fn command_at(&self, t: f64) -> Option<&CommandRec> {
        let i = self.commands.partition_point(|c| c.t <= t);
        self.commands.get(i.checked_sub(1)?)
    }

    /// The last frame at or before time `t`.
    pub fn frame_at(&self, t: f64) -> Option<&FrameRec> {
        let i = self.frames.partition_point(|f| f.t <= t);
        self.frames.get(i.checked_sub(1)?)
    }
}

/// Footprints and targets the figures are measured against (from the config).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geometry {
    pub ego_length: f64,
    pub ego_width: f64,
    pub obstacle_length: f64,
    pub obstacle_width: f64,
    pub road_width: f64,
    pub desired_speed: f64,
}

impl Geometry {
    pub fn from_params(p: &controller::Params) -> Self {
        Self {
            ego_length: p.ego_length,
            ego_width: p.ego_width,
            obstacle_length: p.obstacle_length,
            obstacle_width: p.obstacle_width,
            road_width: p.road_width,
            desired_speed: p.vdx,
        }
    }

    pub fn ego_rect(&self, o: &ObjSample) -> Rect {
        Rect {
            x: o.x,
            y: o.y,
            yaw: o.yaw,
            length: self.ego_length,
            width: self.ego_width,
        }
    }

    pub fn obstacle_rect(&self, o: &ObjSample) -> Rect {
        Rect {
            x: o.x,
            y: o.y,
            yaw: o.yaw,
            length: self.obstacle_length,
            width: self.obstacle_width,
        }
    }
}

/// A stretch of time over which one obstacle's lambda, source and reason did not change.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LambdaSegment {
    pub obstacle_id: u32,
    pub t_start: f64,
    pub t_end: f64,
    pub lambda: i32,
    pub source: String,
    pub reason: String,
}

/// The summary figures of a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metrics {
    pub duration_s: f64,
    pub frames: usize,
    pub commands: usize,
    /// Commands the recorder did not see (gaps in the command sequence numbers).
    pub commands_missed: u64,
    /// Times the controller's command sequence went backwards (a controller restart).
    pub controller_seq_resets: u32,
    /// Starts of an overlap between the ego's and an obstacle's rectangular footprints.
    pub collisions: u32,
    pub collision_time_s: f64,
    /// Smallest distance between the ego's and any obstacle's footprint.
    pub min_gap_m: Option<f64>,
    pub min_gap_obstacle: Option<u32>,
    pub min_gap_t_s: Option<f64>,
    /// Frames in which the ego's footprint left the road.
    pub off_road_frames: usize,
    pub mean_speed_mps: Option<f64>,
    pub desired_speed_mps: f64,
    /// mean speed / desired speed.
    pub speed_ratio: Option<f64>,
    /// First time after which the ego's rear stays ahead of every obstacle's front.
    pub time_to_pass_s: Option<f64>,
    /// Seconds of commands per controller mode.
    pub mode_time_s: BTreeMap<String, f64>,
    /// Seconds of advice per advice source (llm / rules / fallback).
    pub advice_source_time_s: BTreeMap<String, f64>,
    /// Per obstacle, the lambdas the controller used over time.
    pub lambda_segments: Vec<LambdaSegment>,
    pub solve_us_mean: Option<f64>,
    pub solve_us_max: Option<f64>,
    pub bridge_restarts: u32,
    /// The car (a bicycle ego): the largest |steering angle| commanded, rad, and the 99th
    /// percentile of |lateral tracking error| ([`Recording::tracking_errors`]), m. None
    /// without valid car commands.
    pub car_steer_abs_max: Option<f64>,
    pub tracking_lateral_p99_m: Option<f64>,
    /// The last health metrics of each process (controller loop figures etc.).
    pub health: BTreeMap<String, BTreeMap<String, f64>>,
}

pub fn mode_name(m: u32) -> &'static str {
    match m {
        MODE_NORMAL => "normal",
        MODE_MINIMUM_RISK => "minimum_risk",
        MODE_WAITING => "waiting",
        _ => "unknown",
    }
}

pub fn advice_source_name(s: u32) -> &'static str {
    match s {
        ADVICE_LLM => "llm",
        ADVICE_RULES => "rules",
        ADVICE_FALLBACK => "fallback",
        _ => "unknown",
    }
}

pub fn lambda_source_name(s: u32) -> &'static str {
    match s {
        LAMBDA_SRC_LLM => "llm",
        LAMBDA_SRC_RULES => "rules",
        _ => "unknown",
    }
}

pub fn lambda_reason_name(r: u32) -> &'static str {
    use shm_types::*;
    match r {
        LREASON_USED => "used",
        LREASON_NO_ADVICE => "no_advice",
        LREASON_STALE => "stale",
        LREASON_ID_MISMATCH => "id_mismatch",
        LREASON_UNSAFE => "unsafe",
        LREASON_INFEASIBLE => "infeasible",
        LREASON_NOT_LLM => "not_llm",
        _ => "unknown",
    }
}

/// Adds `dt` of each sample's key to a time table (each sample lasts until the next).
fn time_per_key<T>(
    samples: &[T],
    t: impl Fn(&T) -> f64,
    key: impl Fn(&T) -> &'static str,
) -> BTreeMap<String, f64> {
    let mut out = BTreeMap::new();
    for w in samples.windows(2) {
        if let [a, b] = w {
            let dt = (t(b) - t(a)).max(0.0);
            *out.entry(key(a).to_string()).or_insert(0.0) += dt;
        }
    }
    out
}

/// True when the frame has obstacles and the ego's rear is ahead of every obstacle's front.
pub fn all_passed(f: &FrameRec, g: &Geometry) -> bool {
    let rear = f.ego.x - g.ego_length / 2.0;
    !f.obstacles.is_empty()
        && f.obstacles
            .iter()
            .filter(|o| o.finite())
            .all(|o| rear > o.x + g.obstacle_length / 2.0)
}

/// Computes the summary figures of a recording.
pub fn compute(rec: &Recording, g: &Geometry) -> Metrics {
    let frames: Vec<&FrameRec> = rec.frames.iter().filter(|f| f.ego.finite()).collect();
    let duration_s = match (rec.frames.first(), rec.frames.last()) {
        (Some(a), Some(b)) => b.t - a.t,
        _ => 0.0,
    };

    // Collisions and gaps, frame by frame and obstacle by obstacle.
    let mut collisions = 0;
    let mut collision_time_s = 0.0;
    let mut in_collision: BTreeMap<u32, bool> = BTreeMap::new();
    let mut min_gap: Option<(f64, u32, f64)> = None;
    let mut off_road_frames = 0;
    for (i, f) in frames.iter().enumerate() {
        let ego = g.ego_rect(&f.ego);
        let dt = frames.get(i + 1).map_or(0.0, |n| (n.t - f.t).max(0.0));
        let mut any = false;
        for o in f.obstacles.iter().filter(|o| o.finite()) {
            let r = g.obstacle_rect(o);
            let d = geometry::distance(&ego, &r);
            if min_gap.is_none_or(|(m, _, _)| d < m) {
                min_gap = Some((d, o.id, f.t));
            }
            let hit = geometry::overlap(&ego, &r);
            let was = in_collision.insert(o.id, hit).unwrap_or(false);
            if hit && !was {
                collisions += 1;
            }
            any |= hit;
        }
        if any {
            collision_time_s += dt;
        }
        let ys = ego.corners().map(|c| c[1]);
        if ys.iter().any(|&y| y < 0.0 || y > g.road_width) {
            off_road_frames += 1;
        }
    }

    // Speed.
    let speeds: Vec<f64> = frames.iter().map(|f| f.ego.vx).collect();
    let mean_speed = (!speeds.is_empty()).then(|| speeds.iter().sum::<f64>() / speeds.len() as f64);

    // Time to pass: the first frame from which on the ego stays ahead of every obstacle.
    let mut time_to_pass = None;
    for f in frames.iter().rev() {
        if all_passed(f, g) {
            time_to_pass = Some(f.t);
        } else {
            break;
        }
    }

    // Command sequence: gaps and resets.
    let mut missed = 0;
    let mut resets = 0;
    for w in rec.commands.windows(2) {
        if let [a, b] = w {
            if b.seq > a.seq {
                missed += b.seq - a.seq - 1;
            } else {
                resets += 1;
            }
        }
    }

    // Lambda segments per obstacle.
    let mut open: BTreeMap<u32, LambdaSegment> = BTreeMap::new();
    let mut segments = Vec::new();
    for c in &rec.commands {
        for l in &c.lambdas {
            let source = lambda_source_name(l.source).to_string();
            let reason = lambda_reason_name(l.reason).to_string();
            match open.get_mut(&l.id) {
                Some(s) if s.lambda == l.lambda && s.source == source && s.reason == reason => {
                    s.t_end = c.t;
                }
                _ => {
                    let new = LambdaSegment {
                        obstacle_id: l.id,
                        t_start: c.t,
                        t_end: c.t,
                        lambda: l.lambda,
                        source,
                        reason,
                    };
                    if let Some(old) = open.insert(l.id, new) {
                        segments.push(old);
                    }
                }
            }
        }
    }
    segments.extend(open.into_values());
    segments.sort_by(|a, b| {
        (a.obstacle_id, a.t_start)
            .partial_cmp(&(b.obstacle_id, b.t_start))
            .unwrap_or(std::cmp::Ordering::Equal)
    });

    let solve: Vec<f64> = rec
        .commands
        .iter()
        .filter(|c| c.mode == MODE_NORMAL)
        .map(|c| c.solve_us)
        .collect();

    Metrics {
        duration_s,
        frames: rec.frames.len(),
        commands: rec.commands.len(),
        commands_missed: missed,
        controller_seq_resets: resets,
        collisions,
        collision_time_s,
        min_gap_m: min_gap.map(|m| m.0),
        min_gap_obstacle: min_gap.map(|m| m.1),
        min_gap_t_s: min_gap.map(|m| m.2),
        off_road_frames,
        mean_speed_mps: mean_speed,
        desired_speed_mps: g.desired_speed,
        speed_ratio: mean_speed.map(|v| v / g.desired_speed),
        time_to_pass_s: time_to_pass,
        mode_time_s: time_per_key(&rec.commands, |c| c.t, |c| mode_name(c.mode)),
        advice_source_time_s: time_per_key(&rec.advice, |a| a.t, |a| advice_source_name(a.source)),
        lambda_segments: segments,
        solve_us_mean: (!solve.is_empty()).then(|| solve.iter().sum::<f64>() / solve.len() as f64),
        solve_us_max: solve.iter().copied().reduce(f64::max),
        bridge_restarts: rec.bridge_restarts,
        car_steer_abs_max: rec
            .commands
            .iter()
            .filter_map(|c| c.car.map(|k| k[1].abs()))
            .reduce(f64::max),
        tracking_lateral_p99_m: p99_abs(rec.tracking_errors().iter().map(|e| e.1)),
        health: rec.health.clone(),
    }
}

/// The 99th percentile (nearest rank) of |v|; None when empty.
fn p99_abs(v: impl Iterator<Item = f64>) -> Option<f64> {
    let mut a: Vec<f64> = v.map(f64::abs).filter(|x| x.is_finite()).collect();
    if a.is_empty() {
        return None;
    }
    a.sort_by(f64::total_cmp);
    let k = ((a.len() as f64 * 0.99).ceil() as usize).clamp(1, a.len()) - 1;
    a.get(k).copied()
}

fn opt(v: Option<f64>, unit: &str, digits: usize) -> String {
    match v {
        Some(v) => format!("{v:.digits$}{unit}"),
        None => "n/a".to_string(),
    }
}

/// The human-readable summary printed at the end of a demo.
pub fn summary_text(m: &Metrics) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "== corra demo summary");
    let _ = writeln!(
        s,
        "run:          {:.1} s, {} frames, {} commands ({} not seen by the recorder, {} controller restarts)",
        m.duration_s, m.frames, m.commands, m.commands_missed, m.controller_seq_resets
    );
    let _ = writeln!(
        s,
        "collisions:   {} (footprint overlap for {:.2} s), off-road frames: {}",
        m.collisions, m.collision_time_s, m.off_road_frames
    );
    let _ = writeln!(
        s,
        "minimum gap:  {}{}",
        opt(m.min_gap_m, " m", 2),
        match (m.min_gap_obstacle, m.min_gap_t_s) {
            (Some(id), Some(t)) => format!(" (obstacle {id} at t = {t:.2} s)"),
            _ => String::new(),
        }
    );
    let _ = writeln!(
        s,
        "mean speed:   {} vs desired {:.2} m/s ({})",
        opt(m.mean_speed_mps, " m/s", 2),
        m.desired_speed_mps,
        opt(m.speed_ratio.map(|r| r * 100.0), " %", 1)
    );
    let _ = writeln!(
        s,
        "time to pass: {}",
        match m.time_to_pass_s {
            Some(t) => format!("{t:.2} s (all obstacles behind the ego)"),
            None => "not all obstacles passed".to_string(),
        }
    );
    let modes: Vec<String> = m
        .mode_time_s
        .iter()
        .map(|(k, v)| format!("{k} {v:.1} s"))
        .collect();
    let _ = writeln!(s, "modes:        {}", modes.join(", "));
    let adv: Vec<String> = m
        .advice_source_time_s
        .iter()
        .map(|(k, v)| format!("{k} {v:.1} s"))
        .collect();
    let _ = writeln!(
        s,
        "advice:       {} (bridge restarts: {})",
        if adv.is_empty() {
            "none received".to_string()
        } else {
            adv.join(", ")
        },
        m.bridge_restarts
    );
    let _ = writeln!(
        s,
        "lambda used by the controller (per obstacle, over time):"
    );
    let mut by_id: BTreeMap<u32, Vec<String>> = BTreeMap::new();
    for seg in &m.lambda_segments {
        by_id.entry(seg.obstacle_id).or_default().push(format!(
            "{:+} {} ({}) {:.1}-{:.1} s",
            seg.lambda, seg.source, seg.reason, seg.t_start, seg.t_end
        ));
    }
    if by_id.is_empty() {
        let _ = writeln!(s, "  (no commands with obstacles)");
    }
    for (id, v) in by_id {
        let _ = writeln!(s, "  obstacle {id}: {}", v.join("; "));
    }
    let _ = writeln!(
        s,
        "solver:       mean {} max {} per solve (from the commands)",
        opt(m.solve_us_mean, " us", 0),
        opt(m.solve_us_max, " us", 0)
    );
    if m.car_steer_abs_max.is_some() {
        let _ = writeln!(
            s,
            "car:          steering |max| {}, lateral tracking error p99 {}",
            opt(m.car_steer_abs_max, " rad", 3),
            opt(m.tracking_lateral_p99_m, " m", 3)
        );
    }
    if let Some(h) = m.health.get("corra-controller") {
        let _ = writeln!(s, "controller loop (last health record):");
        let known = controller_loop_lines(h);
        if known.is_empty() {
            let figs: Vec<String> = h
                .iter()
                .map(|(k, v)| format!("{k}={}", fmt_num(*v)))
                .collect();
            let _ = writeln!(s, "  {}", figs.join(" "));
        }
        for l in known {
            let _ = writeln!(s, "  {l}");
        }
        let _ = writeln!(
            s,
            "  (every metric of every process: metrics.json, key \"health\")"
        );
    } else {
        let _ = writeln!(s, "controller loop: no health record received");
    }
    s
}

/// The controller's loop figures as short lines (only the groups whose metrics exist).
fn controller_loop_lines(h: &BTreeMap<String, f64>) -> Vec<String> {
    let g = |k: &str| h.get(k).map(|v| fmt_num(*v));
    let quad = |label: &str, keys: [&str; 4]| -> Option<String> {
        let v = keys.map(|k| g(k).unwrap_or_else(|| "?".into()));
        let [p50, p99, p999, max] = v;
        keys.iter()
            .any(|k| h.contains_key(*k))
            .then(|| format!("{label} p50 {p50} / p99 {p99} / p99.9 {p999} / max {max} us"))
    };
    let mut out = Vec::new();
    out.extend(quad(
        "wake-up latency",
        ["wake_p50_us", "wake_p99_us", "wake_p999_us", "wake_max_us"],
    ));
    out.extend(quad(
        "compute time   ",
        [
            "compute_p50_us",
            "compute_p99_us",
            "compute_p999_us",
            "compute_max_us",
        ],
    ));
    let counts: Vec<String> = [
        ("cycles", "cycles"),
        ("deadline_misses", "deadline misses"),
        ("skipped_periods", "skipped periods"),
        ("rt_allocs", "allocations in the loop"),
        ("rt_minflt", "minor faults"),
        ("rt_majflt", "major faults"),
    ]
    .iter()
    .filter_map(|(k, label)| g(k).map(|v| format!("{label} {v}")))
    .chain(
        [("rt_fifo", "SCHED_FIFO"), ("rt_mlock", "mlockall")]
            .iter()
            .filter_map(|(k, label)| {
                // docs/controller.md: 1 ok, 0 failed, -1 not requested.
                h.get(*k).map(|v| match *v as i64 {
                    1 => format!("{label} on"),
                    0 => format!("{label} FAILED"),
                    _ => format!("{label} not requested"),
                })
            }),
    )
    .collect();
    if !counts.is_empty() {
        out.push(counts.join(", "));
    }
    out
}

/// A number with few digits for tables.
pub fn fmt_num(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{v:.0}")
    } else if v.abs() >= 100.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}

/// Writes the recording as CSV files (frames.csv, commands.csv) into `dir`.
pub fn write_csv(rec: &Recording, dir: &Path) -> std::io::Result<()> {
    let mut f = String::from("t,seq,kind,id,x,y,vx,vy,yaw,valid\n");
    for fr in &rec.frames {
        for (kind, o) in
            std::iter::once(("ego", &fr.ego)).chain(fr.obstacles.iter().map(|o| ("obstacle", o)))
        {
            let _ = writeln!(
                f,
                "{:.4},{},{kind},{},{},{},{},{},{},{}",
                fr.t, fr.seq, o.id, o.x, o.y, o.vx, o.vy, o.yaw, o.valid as u8
            );
        }
    }
    std::fs::write(dir.join("frames.csv"), f)?;
    let mut c = String::from("t,seq,mode,reason,ux,uy,solve_us,solve_status,iterations,lambdas\n");
    for cm in &rec.commands {
        let l: Vec<String> = cm
            .lambdas
            .iter()
            .map(|l| format!("{}:{:+}:{}", l.id, l.lambda, lambda_source_name(l.source)))
            .collect();
        let _ = writeln!(
            c,
            "{:.4},{},{},{},{},{},{:.1},{},{},{}",
            cm.t,
            cm.seq,
            mode_name(cm.mode),
            cm.reason,
            cm.ux,
            cm.uy,
            cm.solve_us,
            cm.solve_status,
            cm.iterations,
            l.join(" ")
        );
    }
    std::fs::write(dir.join("commands.csv"), c)
}

#[cfg(test)]
mod tests;
