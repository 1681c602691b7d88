//! `corra experiment`: the paper's comparisons, measured here. A seeded scenario generator
//! (2-4 lanes, 5-9 obstacles, densities, speeds, human-driven lane changes and car
//! following through the simulator's behaviours) and a batch runner that drives the
//! simulator library in-process with each planner's command at the controller period:
//!
//! - Table I: lambda success rate per provider (rules, the local llama.cpp model, any
//!   configured LLM);
//! - Table II: solve time per horizon (N = 24/32/40/48 at T = 0.25 s) of CorrA's `Mpc`
//!   and the potential-field baseline (`controller::baseline`) on identical inputs;
//! - Fig. 4 comparison: closed-loop speed deficit, time to pass, collisions, minimum gaps;
//! - per horizon, CorrA's closed-loop commands at the iteration cap, reported infeasible
//!   and in the minimum-risk manoeuvre.
//!
//! The scenes run into per-scene records, and one function (`report`) turns records into
//! the outputs, so a sweep split with `--shard I/N` and put together by
//! `corra experiment merge` (module `shard`) gives the unsharded outputs.
//!
//! Outputs: the tables on stdout, CSV + JSON + plots in `--out`. Definitions in
//! `docs/experiment.md`.

mod llm;
mod plots;
mod shard;

use anyhow::{Context, Result, anyhow, bail};
use controller::baseline::Baseline;
use controller::config::{Config, VehicleModel};
use controller::lambda::{check_lambda, rules_lambda, static_rule};
use controller::mpc::{Mpc, NoClock, SolveInfo};
use controller::supervisor::Controller as StepController;
use controller::vehicle::{CarState, Tracker};
use controller::{Control, Obstacle, Params, State};
use serde_json::{Value, json};
use shm_types::rng::Rng;
use shm_types::{
    CarCommand, ControlCommand, MAX_HORIZON, MODE_MINIMUM_RISK, SOLVE_INFEASIBLE,
    SOLVE_ITERATION_CAP, TrafficFrame,
};
use std::fmt::Write as _;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::Instant;
use vicon_ingest::scenario::Scenario;
use vicon_ingest::sim::{Simulator, seeded_rng};

#[derive(Debug, Clone, clap::Args)]
pub struct ExperimentArgs {
    /// A corra config for weights, limits, solver, footprints, lane width and the LLM
    /// providers (default: the built-in full-scale defaults). `road.n_lanes` is set per
    /// generated scene.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Number of generated scenes (default 20; --quick: 2).
    #[arg(long, value_name = "N")]
    pub runs: Option<usize>,
    /// Seed of the scenario generator.
    #[arg(long, default_value_t = 1, value_name = "S")]
    pub seed: u64,
    /// Lambda providers of Table I, comma-separated: `rules`, `local` (the llama.cpp
    /// model of scripts/local_llm, needs target/llm-venv) or a name in [llm.providers].
    #[arg(long, default_value = "rules", value_name = "P,..")]
    pub providers: String,
    /// Output folder.
    #[arg(long, default_value = "target/corra-experiment", value_name = "DIR")]
    pub out: PathBuf,
    /// A small run (2 scenes of 12 s, coarser sampling) that finishes in about a minute.
    #[arg(long)]
    pub quick: bool,
    /// Scene length, s (default 40; --quick: 12).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Controller period of the closed loops, ms (default: controller.period_us; --quick: 50).
    #[arg(long, value_name = "MS")]
    pub period_ms: Option<f64>,
    /// Table II: time the horizons' warm steps every this many controller periods
    /// (default 5; --quick: 4).
    #[arg(long, value_name = "K")]
    pub table2_every: Option<usize>,
    /// Table I: scenes asked per LLM provider (LLMs are slow; rules use every scene).
    #[arg(long, default_value_t = 10, value_name = "N")]
    pub llm_scenes: usize,
    /// Table I: seconds of closed loop with the provider's vector held.
    #[arg(long, default_value_t = 15.0, value_name = "S")]
    pub hold: f64,
    /// Scenes run at once for Fig. 4 and Table II (default: the cores available). The
    /// results do not depend on it (the fingerprint printed at the end stays the same);
    /// Table II's times are least disturbed with 1.
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Run only shard I of N (0-based, 0 <= I < N <= the runs): the scenes whose index i
    /// has i % N == I. Its results.json names the shard and the sweep, and
    /// `corra experiment merge` combines the N shards' folders into the unsharded outputs.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<String>,
    /// The ego the simulator drives: `bicycle` (a kinematic bicycle following each plan
    /// through the tracking law, docs/vehicle.md) or `point_mass` (the planner's double
    /// integrator). Default: the config's `[vehicle] model`; without --config, bicycle.
    #[arg(long, value_enum, value_name = "MODEL")]
    pub ego: Option<EgoArg>,
    #[command(subcommand)]
    pub command: Option<ExperimentCommand>,
}

/// `--ego`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EgoArg {
    #[value(name = "point_mass")]
    PointMass,
    Bicycle,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum ExperimentCommand {
    /// Combine the output folders of the N `--shard I/N` runs of one sweep into the
    /// outputs the unsharded run writes (results.json, tables, CSV, plots).
    Merge(MergeArgs),
}

#[derive(Debug, Clone, clap::Args)]
pub struct MergeArgs {
    /// The shards' output folders (each with results.json and shard_records.json).
    #[arg(required = true, value_name = "DIR")]
    pub dirs: Vec<PathBuf>,
    /// Output folder of the merged results.
    #[arg(long, default_value = "target/corra-experiment", value_name = "DIR")]
    pub out: PathBuf,
}

/// One shard of a sweep: the scenes with index % count == index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    pub fn has(&self, scene: usize) -> bool {
        scene % self.count == self.index
    }

    /// Parses `I/N` (0-based I) for a sweep of `runs` scenes.
    pub fn parse(text: &str, runs: usize) -> Result<Self> {
        let expected = || {
            format!(
                "--shard {text:?}: expected I/N with 0 <= I < N <= {runs} (the --runs), I 0-based (as SLURM_ARRAY_TASK_ID of --array=0-(N-1) or JOB_COMPLETION_INDEX)"
            )
        };
        let (i, n) = text.split_once('/').ok_or_else(|| anyhow!(expected()))?;
        let (Ok(index), Ok(count)) = (i.trim().parse::<usize>(), n.trim().parse::<usize>()) else {
            bail!(expected());
        };
        if count == 0 || index >= count || count > runs {
            bail!(expected());
        }
        Ok(Self { index, count })
    }
}

/// Horizons of Table II (T = 0.25 s: 6, 8, 10, 12 s).
pub const HORIZONS: [usize; 4] = [24, 32, 40, 48];

/// The settings after defaults and --quick.
#[derive(Debug, Clone)]
pub struct Settings {
    pub runs: usize,
    pub seed: u64,
    pub providers: Vec<String>,
    pub out: PathBuf,
    pub duration: f64,
    pub period: f64,
    pub table2_every: usize,
    pub llm_scenes: usize,
    pub hold: f64,
    pub threads: usize,
    pub shard: Option<Shard>,
}

fn settings(a: &ExperimentArgs, cfg: &Config) -> Result<Settings> {
    let runs = a.runs.unwrap_or(if a.quick { 2 } else { 20 });
    if runs == 0 || runs > 10_000 {
        bail!("--runs {runs}: expected 1..=10000 scenes");
    }
    let duration = a.duration.unwrap_or(if a.quick { 12.0 } else { 40.0 });
    if !(duration.is_finite() && (1.0..=600.0).contains(&duration)) {
        bail!("--duration {duration}: expected 1..=600 seconds");
    }
    let period_ms = a.period_ms.unwrap_or(if a.quick {
        50.0
    } else {
        cfg.controller.period_us as f64 / 1000.0
    });
    let frame_ms = 1000.0 / cfg.vicon.rate_hz;
    if !(period_ms.is_finite() && period_ms >= frame_ms * 0.999 && period_ms <= 1000.0) {
        bail!(
            "--period-ms {period_ms}: expected {frame_ms}..=1000 ms (at least one simulator frame)"
        );
    }
    let table2_every = a.table2_every.unwrap_or(if a.quick { 4 } else { 5 });
    if table2_every == 0 {
        bail!("--table2-every 0: expected a positive number of periods");
    }
    if !(a.hold.is_finite() && (0.5..=600.0).contains(&a.hold)) {
        bail!("--hold {}: expected 0.5..=600 seconds", a.hold);
    }
    let mut providers = Vec::new();
    for name in a
        .providers
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
    {
        let known = name == "rules" || name == "local" || cfg.llm.providers.contains_key(name);
        if !known {
            let mut names = vec!["rules".to_string(), "local".to_string()];
            names.extend(cfg.llm.providers.keys().cloned());
            bail!("--providers: {name:?} is not a provider; expected some of {names:?}");
        }
        if !providers.iter().any(|p| p == name) {
            providers.push(name.to_string());
        }
    }
    if providers.is_empty() {
        bail!(
            "--providers {:?}: expected at least one provider",
            a.providers
        );
    }
    let threads = a.threads.unwrap_or_else(|| {
        std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
    });
    if threads == 0 || threads > 256 {
        bail!("--threads {threads}: expected 1..=256");
    }
    let shard = a
        .shard
        .as_deref()
        .map(|t| Shard::parse(t, runs))
        .transpose()?;
    Ok(Settings {
        shard,
        threads,
        runs,
        seed: a.seed,
        providers,
        out: a.out.clone(),
        duration,
        period: period_ms / 1000.0,
        table2_every,
        llm_scenes: a.llm_scenes,
        hold: a.hold,
    })
}

// ---------------------------------------------------------------------------------------
// Scenario generator

/// One generated scene: its scenario (validated by the simulator's own parser) and the
/// config with its lane count.
#[derive(Debug, Clone)]
pub struct Scene {
    pub index: usize,
    pub scenario: Scenario,
    pub toml: String,
    pub cfg: Config,
    pub density: &'static str,
}

fn pick(rng: &mut Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.uniform()
}

fn pick_int(rng: &mut Rng, lo: u32, hi: u32) -> u32 {
    lo + (rng.next_u64() % u64::from(hi - lo + 1)) as u32
}

/// Scene `index` of the generator seeded with `seed` (scenes are independent: scene k is
/// the same whatever the number of runs).
///
/// Lanes 2-4, obstacles 5-9 at 8-18 m/s (the ego starts at 20 m/s in a random lane, its
/// desired speed comes from the config), placed ahead one after the other with gaps drawn
/// by density (dense 12-30 m, medium 20-50 m, sparse 35-80 m) in lanes chosen so that, at
/// the start, no stretch of 30 m has every lane occupied. Behaviours: 60 % constant speed,
/// 25 % a lane change to a neighbouring lane over 2.5-4 s, finished at least 1 s before an
/// ego at 25 m/s could be 20 m behind the car (a car too close for that keeps its lane:
/// no cut-in beside the ego), 15 % IDM car following (desired speed = its start speed).
pub fn generate(base: &Config, seed: u64, index: usize, duration: f64) -> Result<Scene> {
    let mut rng =
        seeded_rng(seed.wrapping_mul(0x1000_0000_01b3) ^ (index as u64).wrapping_mul(0x9e37));
    for _ in 0..4 {
        rng.next_u64();
    }
    let lanes = pick_int(&mut rng, 2, 4);
    let n_obs = pick_int(&mut rng, 5, 9);
    let (density, gap_lo, gap_hi) = match rng.next_u64() % 3 {
        0 => ("dense", 12.0, 30.0),
        1 => ("medium", 20.0, 50.0),
        _ => ("sparse", 35.0, 80.0),
    };
    let ego_lane = pick_int(&mut rng, 0, lanes - 1);
    let mut placed: Vec<(f64, u32)> = Vec::new();
    let mut x = pick(&mut rng, 40.0, 70.0);
    let mut t = String::new();
    let name = format!("experiment_s{seed}_{index:03}");
    let _ = writeln!(
        t,
        "# corra experiment scene {index} (seed {seed}, {density})"
    );
    let _ = writeln!(t, "name = \"{name}\"");
    let _ = writeln!(t, "seed = {}", rng.next_u64() >> 12);
    let _ = writeln!(t, "duration_s = {duration}");
    let _ = writeln!(
        t,
        "\n[road]\nn_lanes = {lanes}\nlane_width = {}",
        base.road.lane_width
    );
    let _ = writeln!(t, "\n[ego]\nx = 0.0\nlane = {ego_lane}\nspeed = 20.0");
    let _ = writeln!(t, "\n[noise]\nposition_m = 0.0");
    for id in 1..=n_obs {
        let lane = loop {
            let busy: Vec<u32> = placed
                .iter()
                .filter(|(px, _)| x - px < 30.0)
                .map(|(_, l)| *l)
                .collect();
            let free: Vec<u32> = (0..lanes).filter(|l| !busy.contains(l)).collect();
            if free.len() >= 2 || (free.len() == 1 && busy.len() + 1 < lanes as usize) {
                break free[(rng.next_u64() % free.len() as u64) as usize];
            }
            x += 15.0;
        };
        let speed = pick(&mut rng, 8.0, 18.0);
        let r = rng.uniform();
        let lc_possible = (x - 20.0) / (25.0 - speed).max(0.5) - 5.0 >= 1.0;
        let behaviour = if r < 0.6 || lanes < 2 || (r < 0.85 && !lc_possible) {
            "{ kind = \"constant\" }".to_string()
        } else if r < 0.85 {
            let to = if lane == 0 {
                1
            } else if lane + 1 == lanes || rng.uniform() < 0.5 {
                lane - 1
            } else {
                lane + 1
            };
            // Human drivers look before they change lanes: done well before the ego can
            // reach them (finished 1 s before an ego at 25 m/s is 20 m behind them); a car
            // the ego reaches sooner keeps its lane.
            let dur = pick(&mut rng, 2.5, 4.0);
            let t_meet = (x - 20.0) / (25.0 - speed).max(0.5);
            let latest = t_meet - 1.0 - dur;
            let at = pick(&mut rng, 1.0, latest.max(1.0));
            format!(
                "{{ kind = \"lane_change\", at_s = {at:.2}, to_lane = {to}, duration_s = {dur:.2} }}"
            )
        } else {
            format!("{{ kind = \"idm\", desired_speed = {speed:.2} }}")
        };
        let _ = writeln!(
            t,
            "\n[[obstacles]]\nname = \"car_{id}\"\nid = {id}\nx = {x:.2}\nlane = {lane}\nspeed = {speed:.2}\nbehaviour = {behaviour}"
        );
        placed.push((x, lane));
        x += pick(&mut rng, gap_lo, gap_hi);
    }
    let scenario = Scenario::from_toml_str(&t, &name)?;
    let mut cfg = base.clone();
    cfg.road.n_lanes = lanes;
    cfg.vicon.obstacles.clear();
    cfg.validate().map_err(|e| anyhow!("scene {index}: {e}"))?;
    Ok(Scene {
        index,
        scenario,
        toml: t,
        cfg,
        density,
    })
}

// ---------------------------------------------------------------------------------------
// Closed loop

/// How CorrA gets its lambdas in a closed loop.
#[derive(Debug, Clone)]
pub enum LambdaMode {
    /// `rules_lambda` every step (static rule + efficiency check), as the controller does
    /// without LLM advice.
    Rules,
    /// A vector held for the whole run, matched by obstacle id (ids not in it: static rule).
    Fixed(Vec<(u32, i8)>),
}

pub enum Planner {
    Corra(Box<Mpc>),
    Baseline(Box<Baseline>),
}

impl Planner {
    pub fn new(corra: bool, p: &Params) -> Self {
        if corra {
            Planner::Corra(Box::new(Mpc::new(p)))
        } else {
            Planner::Baseline(Box::new(Baseline::new(p)))
        }
    }

    /// One warm step; returns the control, the solver info and the wall time in s.
    fn step(
        &mut self,
        ego: &State,
        obs: &[Obstacle],
        lam: &[i8],
        elapsed: f64,
    ) -> (Control, SolveInfo, f64) {
        let t = Instant::now();
        let (u, info) = match self {
            Planner::Corra(m) => m.step(ego, obs, lam, elapsed, &NoClock),
            Planner::Baseline(b) => b.step(ego, obs, elapsed, &NoClock),
        };
        (u, info, t.elapsed().as_secs_f64())
    }
}

pub fn observe(f: &TrafficFrame) -> (State, Vec<Obstacle>) {
    let e = &f.ego;
    let ego = [e.x, e.y, e.vx, e.vy];
    let obs = f
        .obstacles
        .iter()
        .take(f.n_obstacles as usize)
        .filter(|o| o.is_valid())
        .map(Obstacle::from)
        .collect();
    (ego, obs)
}

fn lambdas_for(p: &Params, ego: &State, obs: &[Obstacle], mode: &LambdaMode, out: &mut Vec<i8>) {
    out.clear();
    out.resize(obs.len(), 0);
    match mode {
        LambdaMode::Rules => rules_lambda(p, ego, obs, out),
        LambdaMode::Fixed(v) => {
            static_rule(p, obs, out);
            for (l, o) in out.iter_mut().zip(obs) {
                if let Some((_, g)) = v.iter().find(|(id, _)| *id == o.id) {
                    *l = *g;
                }
            }
        }
    }
}

/// The Table II side planners: one of each kind per horizon, stepped on the primary run's
/// inputs every `every` periods.
struct Shadows {
    every: usize,
    planners: Vec<(bool, usize, Planner)>,
    times: Vec<Vec<f64>>,
    iterations: Vec<Vec<u32>>,
}

impl Shadows {
    fn new(p: &Params, every: usize) -> Self {
        let mut planners = Vec::new();
        for corra in [true, false] {
            for n in HORIZONS {
                let mut q = *p;
                q.n = n;
                planners.push((corra, n, Planner::new(corra, &q)));
            }
        }
        let k = planners.len();
        Self {
            every,
            planners,
            times: vec![Vec::new(); k],
            iterations: vec![Vec::new(); k],
        }
    }
}

/// One closed-loop run.
#[derive(Debug, Clone, Default)]
pub struct RunResult {
    /// Command times, s, and the ego's state then.
    pub t: Vec<f64>,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub vx: Vec<f64>,
    pub solve_s: Vec<f64>,
    pub iterations: Vec<u32>,
    /// The solve status of every command (`shm_types::SOLVE_*`): the controller step's
    /// `solve_status` for CorrA with the rules, `SolveStatus::code` otherwise.
    pub status: Vec<u32>,
    /// Every command: the controller was in the minimum-risk manoeuvre (CorrA with the
    /// rules only; always false otherwise).
    pub mrm: Vec<bool>,
    pub infeasible_steps: u64,
    pub cap_steps: u64,
    /// Controller cycles in the minimum-risk manoeuvre (CorrA with the rules only).
    pub mrm_steps: u64,
    /// First footprint overlap: (time s, obstacle id, obstacle behind the ego = it ran
    /// into the ego from behind).
    pub first_collision: Option<(f64, u32, bool)>,
    pub collision_steps: u64,
    pub min_gap: f64,
    pub time_to_pass: Option<f64>,
    pub mean_speed_deficit: f64,
    pub mean_speed: f64,
    /// The bicycle's tracking (`None` with the point mass).
    pub tracking: Option<TrackingStats>,
}

/// How the bicycle followed the plans of one closed loop.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TrackingStats {
    /// 99th percentile of |lateral error|, m, and of |heading error|, rad: the car against
    /// the plan it followed, measured at each controller step before the new plan replaces
    /// it.
    pub lateral_p99: f64,
    pub heading_p99: f64,
    /// Largest |lateral error|, m.
    pub lateral_max: f64,
    /// Share of simulator steps in which the steering rate limit was active.
    pub steer_rate_share: f64,
    /// Controller steps with no plan to track (an invalid car command: the car brakes).
    pub invalid_commands: u64,
}

/// The plan a bicycle follows: a copy of the last planner's plan.
struct HeldPlan {
    n: usize,
    dt: f64,
    states: [[f64; 4]; MAX_HORIZON + 1],
    controls: [[f64; 2]; MAX_HORIZON],
}

impl HeldPlan {
    fn set(&mut self, n: usize, dt: f64, states: &[[f64; 4]], controls: &[[f64; 2]]) {
        self.n = n.min(MAX_HORIZON);
        self.dt = dt;
        for (d, s) in self.states.iter_mut().zip(states.iter().take(self.n + 1)) {
            *d = *s;
        }
        for (d, s) in self.controls.iter_mut().zip(controls.iter().take(self.n)) {
            *d = *s;
        }
    }

    fn states(&self) -> &[[f64; 4]] {
        &self.states[..=self.n]
    }

    fn controls(&self) -> &[[f64; 2]] {
        &self.controls[..self.n]
    }
}

/// Drives the simulator of `scene` for `duration` s with the planner's command every
/// `period` s; `shadows` (Table II) are stepped on the same inputs.
fn closed_loop(
    scene: &Scene,
    corra: bool,
    mode: &LambdaMode,
    duration: f64,
    period: f64,
    mut shadows: Option<&mut Shadows>,
) -> Result<RunResult> {
    let cfg = &scene.cfg;
    let p = Params::from_config(cfg);
    let mut sc = scene.scenario.clone();
    sc.duration_s = duration;
    let mut sim = Simulator::new(&sc, cfg).map_err(|e| anyhow!("scene {}: {e}", scene.index))?;
    let per_cmd = ((period / sim.dt()).round() as u64).max(1);
    // CorrA's rules runs go through the controller's own step function (rules lambda with
    // hysteresis, infeasibility handling, minimum-risk manoeuvre); fixed vectors and the
    // baseline drive their planner directly.
    let mut daemon = (corra && matches!(mode, LambdaMode::Rules))
        .then(|| Box::new(StepController::from_config(cfg)));
    let mut planner = Planner::new(corra, &p);
    let mut cmd = ControlCommand::default();
    let mut out = Box::<ControlCommand>::default();
    let mut r = RunResult {
        min_gap: f64::INFINITY,
        ..Default::default()
    };
    let (half_len, half_wid) = p.contact_half_extents();
    let mut lam = Vec::new();
    let mut frame = 0u64;
    let mut n_cmd = 0usize;
    // The bicycle: the tracking law, the plan it follows, its errors.
    let tracker = sim.car_params().map(Tracker::new);
    let mut held = Box::new(HeldPlan {
        n: 0,
        dt: p.dt,
        states: [[0.0; 4]; MAX_HORIZON + 1],
        controls: [[0.0; 2]; MAX_HORIZON],
    });
    let (mut lat_err, mut head_err) = (Vec::new(), Vec::new());
    let mut invalid_commands = 0u64;
    let mut car_cmd: Option<CarCommand> = None;
    while !sim.done() {
        if frame.is_multiple_of(per_cmd) {
            let truth = *sim.truth();
            let (ego, obs) = observe(&truth);
            let elapsed = if n_cmd == 0 {
                0.0
            } else {
                per_cmd as f64 * sim.dt()
            };
            let (u, iterations, status, mrm, secs) = if let Some(d) = daemon.as_deref_mut() {
                let now_ns = (sim.time_s() * 1e9).round() as u64;
                let t = Instant::now();
                d.step(Some(&truth), None, now_ns, &NoClock, &mut out);
                let secs = t.elapsed().as_secs_f64();
                // The lambdas it used, in the order of `obs`, for the Table II planners.
                lambdas_for(&p, &ego, &obs, &LambdaMode::Rules, &mut lam);
                let used = out.lambda.iter().take(out.n_obstacles as usize);
                for (l, o) in lam.iter_mut().zip(&obs) {
                    if let Some(e) = used.clone().find(|e| e.obstacle_id == o.id) {
                        *l = e.lambda.clamp(-1, 1) as i8;
                    }
                }
                (
                    [out.ux, out.uy],
                    out.iterations,
                    out.solve_status,
                    out.mode == MODE_MINIMUM_RISK,
                    secs,
                )
            } else {
                lambdas_for(&p, &ego, &obs, mode, &mut lam);
                let (u, info, secs) = planner.step(&ego, &obs, &lam, elapsed);
                (u, info.iterations, info.status.code(), false, secs)
            };
            r.infeasible_steps += u64::from(status == SOLVE_INFEASIBLE);
            r.cap_steps += u64::from(status == SOLVE_ITERATION_CAP);
            r.mrm_steps += u64::from(mrm);
            r.status.push(status);
            r.mrm.push(mrm);
            if let Some(sh) = shadows.as_deref_mut()
                && n_cmd.is_multiple_of(sh.every)
            {
                let el = if n_cmd == 0 {
                    0.0
                } else {
                    (sh.every as u64 * per_cmd) as f64 * sim.dt()
                };
                for (i, (_, _, pl)) in sh.planners.iter_mut().enumerate() {
                    let (_, inf, s) = pl.step(&ego, &obs, &lam, el);
                    // The first (cold) step is not a warm MPC step.
                    if n_cmd > 0 {
                        sh.times[i].push(s);
                        sh.iterations[i].push(inf.iterations);
                    }
                }
            }
            r.t.push(sim.time_s());
            r.x.push(ego[0]);
            r.y.push(ego[1]);
            r.vx.push(ego[2]);
            r.solve_s.push(secs);
            r.iterations.push(iterations);
            if r.time_to_pass.is_none() && obs.iter().all(|o| ego[0] - o.x > half_len) {
                r.time_to_pass = Some(sim.time_s());
            }
            n_cmd += 1;
            cmd.seq += 1;
            cmd.ux = u[0];
            cmd.uy = u[1];
            if let (Some(tr), Some(car)) = (tracker.as_ref(), sim.car_state()) {
                // The errors against the plan followed so far, then the new plan.
                if n_cmd > 1 {
                    let (e, h) = tr.errors(held.states(), held.controls(), held.dt, &car);
                    lat_err.push(e.abs());
                    head_err.push(h.abs());
                }
                if daemon.is_some() {
                    let n = (out.horizon as usize).min(MAX_HORIZON);
                    held.set(n, out.dt, &out.plan_states, &out.plan_controls);
                } else {
                    let plan = match &planner {
                        Planner::Corra(m) => m.plan(),
                        Planner::Baseline(b) => b.plan(),
                    };
                    held.set(plan.n, p.dt, &plan.states, &plan.controls);
                }
                let mut c = track(tr, &held, &car);
                if c.valid == 0 {
                    // No plan (e.g. the minimum-risk manoeuvre's braking): the control
                    // itself, along and across the heading.
                    invalid_commands += 1;
                    c = control_as_car_command(tr, u, &car);
                }
                car_cmd = Some(c);
            }
        }
        if tracker.is_some() {
            sim.step_car(car_cmd.take().as_ref());
        } else {
            sim.step(Some(&cmd));
        }
        frame += 1;
        if r.first_collision.is_none() {
            let f = sim.truth();
            let e = f.ego;
            let hit = f
                .obstacles
                .iter()
                .take(f.n_obstacles as usize)
                .find(|o| (o.x - e.x).abs() < half_len && (o.y - e.y).abs() < half_wid);
            if let Some(o) = hit {
                r.first_collision = Some((sim.time_s(), o.id, o.x < e.x));
            }
        }
    }
    r.collision_steps = sim.collision_steps();
    r.min_gap = sim.min_gap();
    let n = r.vx.len().max(1) as f64;
    r.mean_speed = r.vx.iter().sum::<f64>() / n;
    r.mean_speed_deficit = r.vx.iter().map(|v| (p.vdx - v).max(0.0)).sum::<f64>() / n;
    if tracker.is_some() {
        r.tracking = Some(TrackingStats {
            lateral_p99: quantile(&lat_err, 0.99),
            heading_p99: quantile(&head_err, 0.99),
            lateral_max: lat_err.iter().copied().fold(0.0, f64::max),
            steer_rate_share: sim.steer_rate_limited_steps() as f64 / sim.steps().max(1) as f64,
            invalid_commands,
        });
    }
    Ok(r)
}

/// The point-mass control `u` as a car command: its component along the heading as the
/// acceleration, the one across as the lateral acceleration `v^2 tan(steer) / L`.
fn control_as_car_command(tr: &Tracker, u: Control, car: &CarState) -> CarCommand {
    let p = &tr.params;
    let (c, s) = (car.yaw.cos(), car.yaw.sin());
    let along = u[0] * c + u[1] * s;
    let across = -u[0] * s + u[1] * c;
    let v2 = car.v * car.v;
    let lim = p.steer_limit(car.v);
    let steer = if v2 > 1e-6 {
        (p.wheelbase * across / v2).atan().clamp(-lim, lim)
    } else {
        0.0
    };
    let accel = along.clamp(p.accel_min, p.accel_max);
    let ok = accel.is_finite() && steer.is_finite();
    CarCommand {
        accel: if ok { accel } else { 0.0 },
        steer: if ok { steer } else { 0.0 },
        speed: car.v,
        valid: u32::from(ok),
        _pad: 0,
    }
}

/// The car command for `car` following `plan`.
fn track(tr: &Tracker, plan: &HeldPlan, car: &CarState) -> CarCommand {
    tr.track(plan.states(), plan.controls(), plan.dt, car)
        .command
}

// ---------------------------------------------------------------------------------------
// Statistics and tables

pub fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let i = ((q * (s.len() - 1) as f64).round() as usize).min(s.len() - 1);
    s[i]
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 { f64::NAN } else { s / n as f64 }
}

fn planner_name(corra: bool) -> &'static str {
    if corra { "corra" } else { "baseline" }
}

/// Table I row of one provider.
#[derive(Debug, Clone, Default)]
struct LambdaRow {
    provider: String,
    scenes: usize,
    valid: usize,
    check_ok: usize,
    no_collision: usize,
    success: usize,
    agrees_rules: usize,
    latency_ms: Vec<f64>,
    by_lanes: [(usize, usize); 5],
}

/// Progress on stderr: a bar on a terminal, plain lines otherwise.
struct Progress {
    total: usize,
    done: usize,
    tty: bool,
    start: Instant,
}

impl Progress {
    fn new(total: usize) -> Self {
        Self {
            total,
            done: 0,
            tty: std::io::stderr().is_terminal(),
            start: Instant::now(),
        }
    }

    fn tick(&mut self, what: &str) {
        self.done += 1;
        let el = self.start.elapsed().as_secs_f64();
        if self.tty {
            let w = 30;
            let f = (self.done * w / self.total.max(1)).min(w);
            eprint!(
                "\r[{}{}] {}/{} {:.0}s {what:<40}",
                "#".repeat(f),
                " ".repeat(w - f),
                self.done,
                self.total,
                el
            );
            if self.done >= self.total {
                eprintln!();
            }
        } else {
            eprintln!(
                "corra experiment: [{}/{}] {what} ({el:.0} s)",
                self.done, self.total
            );
        }
        let _ = std::io::stderr().flush();
    }
}

pub fn run(a: &ExperimentArgs) -> Result<()> {
    if let Some(ExperimentCommand::Merge(m)) = &a.command {
        let text = shard::merge(m)?;
        print!("{text}");
        eprintln!("corra experiment merge: results in {}", m.out.display());
        return Ok(());
    }
    let mut base = match &a.config {
        Some(path) => Config::load(path)?,
        None => {
            // The experiment's own default ego: the car (docs/experiment.md).
            let mut c = Config::default();
            c.vehicle.model = VehicleModel::Bicycle;
            c
        }
    };
    match a.ego {
        Some(EgoArg::PointMass) => base.vehicle.model = VehicleModel::PointMass,
        Some(EgoArg::Bicycle) => base.vehicle.model = VehicleModel::Bicycle,
        None => {}
    }
    let st = settings(a, &base)?;
    let summary = run_experiment(&base, &st)?;
    print!("{}", summary.text);
    eprintln!("corra experiment: results in {}", st.out.display());
    Ok(())
}

pub struct Summary {
    pub text: String,
}

/// The settings every figure of a sweep depends on (after defaults), and the identity of
/// the sweep: a hash of these settings, the base config and every generated scene of the
/// sweep (not only a shard's). Shards of one sweep have equal identities.
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    pub runs: usize,
    pub seed: u64,
    pub providers: Vec<String>,
    pub duration: f64,
    pub period: f64,
    pub table2_every: usize,
    /// Scenes asked per LLM provider (at most `runs`).
    pub llm_scenes: usize,
    pub hold: f64,
    pub dt: f64,
    pub n: usize,
    pub vdx: f64,
    pub identity: String,
}

fn sweep_of(base: &Config, st: &Settings, scenes: &[Scene]) -> Sweep {
    let p0 = Params::from_config(base);
    let mut sw = Sweep {
        runs: st.runs,
        seed: st.seed,
        providers: st.providers.clone(),
        duration: st.duration,
        period: st.period,
        table2_every: st.table2_every,
        llm_scenes: st.llm_scenes.min(st.runs),
        hold: st.hold,
        dt: p0.dt,
        n: p0.n,
        vdx: p0.vdx,
        identity: String::new(),
    };
    // Debug formatting of f64 is exact (shortest round-trip), so equal text means equal
    // settings; the config's maps are ordered (BTreeMap).
    let mut text = format!("{sw:?}\n{base:?}\n");
    for s in scenes {
        text.push_str(&s.toml);
    }
    sw.identity = format!("{:016x}", fnv1a(text.as_bytes()));
    sw
}

/// Counts of a CorrA closed loop's commands by how the controller step ended.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StepCounts {
    pub commands: u64,
    pub iteration_cap: u64,
    pub infeasible: u64,
    pub minimum_risk: u64,
}

impl RunResult {
    pub fn counts(&self) -> StepCounts {
        StepCounts {
            commands: self.t.len() as u64,
            iteration_cap: self.cap_steps,
            infeasible: self.infeasible_steps,
            minimum_risk: self.mrm_steps,
        }
    }
}

/// The horizons of the solve-status table: Table II's, and the config's own N (the Fig. 4
/// closed loop) when it is not one of them.
pub fn status_horizons(n: usize) -> Vec<usize> {
    let mut v = HORIZONS.to_vec();
    if !v.contains(&n) {
        v.push(n);
        v.sort_unstable();
    }
    v
}

/// What one scene gave the closed loops (Fig. 4, Table II, the solve-status table).
#[derive(Debug, Clone)]
pub struct SceneRecord {
    pub index: usize,
    pub lanes: u32,
    pub obstacles: usize,
    pub density: String,
    pub corra: RunResult,
    pub baseline: RunResult,
    /// CorrA's closed loop at each of `status_horizons` (the one at the config's N is
    /// `corra`).
    pub horizon_counts: Vec<(usize, StepCounts)>,
    /// Table II: wall times (s) and iterations of the side planners' warm steps, in
    /// `Shadows` order.
    pub shadow_times: Vec<Vec<f64>>,
    pub shadow_iters: Vec<Vec<u32>>,
}

/// Table I: one provider's outcomes by global scene index, in scene order.
#[derive(Debug, Clone)]
pub struct ProviderOutcomes {
    pub provider: String,
    pub outcomes: Vec<(usize, LambdaOutcome)>,
}

/// Runs the sweep (or the scenes of `st.shard`) and writes its outputs.
pub fn run_experiment(base: &Config, st: &Settings) -> Result<Summary> {
    let (sweep, scenes) = prepare_scenes(base, st)?;
    // LLMs get the sweep's first `llm_scenes` scenes, whichever shard runs them.
    let llm_n = scenes.iter().filter(|s| s.index < sweep.llm_scenes).count();
    let mut prog = Progress::new(progress_total(st, scenes.len(), llm_n));
    let records = simulate_scenes(st, &sweep, &scenes, &mut prog)?;
    let lambda = ask_providers(base, st, &scenes, llm_n, &mut prog)?;

    let mut out = report(&sweep, &records, &lambda);
    let footer = match st.shard {
        None => format!("{} threads", st.threads),
        Some(sh) => {
            out.json["shard"] = shard::write_records(&st.out, &sweep, sh, &records, &lambda)?;
            format!(
                "{} threads; shard {}/{} of sweep {}",
                st.threads, sh.index, sh.count, sweep.identity
            )
        }
    };
    let text = write_outputs(&st.out, out, &footer)?;
    Ok(Summary { text })
}

/// Generates every scene of the sweep (for its identity) and writes the scene files of
/// those this run (or shard) runs; returns the sweep and those scenes.
fn prepare_scenes(base: &Config, st: &Settings) -> Result<(Sweep, Vec<Scene>)> {
    std::fs::create_dir_all(st.out.join("scenarios"))
        .with_context(|| format!("creating {}", st.out.display()))?;
    // Every scene of the sweep is generated (cheap) for the sweep's identity; a shard runs
    // its own.
    let all: Vec<Scene> = (0..st.runs)
        .map(|i| generate(base, st.seed, i, st.duration))
        .collect::<Result<_>>()?;
    let sweep = sweep_of(base, st, &all);
    let scenes: Vec<Scene> = all
        .into_iter()
        .filter(|s| st.shard.is_none_or(|sh| sh.has(s.index)))
        .collect();
    for s in &scenes {
        let path = st
            .out
            .join("scenarios")
            .join(format!("scene_{:03}.toml", s.index));
        std::fs::write(&path, &s.toml).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok((sweep, scenes))
}

/// The number of progress ticks: two closed loops per scene, and one per scene asked of
/// each lambda provider (`llm_n` scenes for an LLM).
fn progress_total(st: &Settings, scenes: usize, llm_n: usize) -> usize {
    let llm_providers = st.providers.iter().filter(|p| *p != "rules").count();
    let rules_in = st.providers.iter().any(|p| p == "rules");
    scenes * 2 + if rules_in { scenes } else { 0 } + llm_providers * llm_n
}

/// The closed loops of Fig. 4, Table II and the solve-status table: the scenes in
/// parallel, merged in scene order (the same results for any thread count).
fn simulate_scenes(
    st: &Settings,
    sweep: &Sweep,
    scenes: &[Scene],
    prog: &mut Progress,
) -> Result<Vec<SceneRecord>> {
    let horizons = status_horizons(sweep.n);
    let progress = std::sync::Mutex::new(prog);
    in_parallel(scenes, st.threads, |s| {
        scene_record(s, st, &horizons, &progress)
    })
    .into_iter()
    .collect()
}

/// One scene's closed loops: CorrA with the side planners of Table II, CorrA at each
/// other horizon of the solve-status table, and the baseline.
fn scene_record(
    s: &Scene,
    st: &Settings,
    horizons: &[usize],
    progress: &std::sync::Mutex<&mut Progress>,
) -> Result<SceneRecord> {
    let p = Params::from_config(&s.cfg);
    let mut sh = Shadows::new(&p, st.table2_every);
    let rc = closed_loop(
        s,
        true,
        &LambdaMode::Rules,
        st.duration,
        st.period,
        Some(&mut sh),
    )?;
    let mut horizon_counts = Vec::new();
    for &n in horizons {
        let counts = if n == p.n {
            rc.counts()
        } else {
            let mut sn = s.clone();
            sn.cfg.horizon.steps = n as u32;
            closed_loop(&sn, true, &LambdaMode::Rules, st.duration, st.period, None)?.counts()
        };
        horizon_counts.push((n, counts));
    }
    tick(progress, &format!("scene {} corra", s.index));
    let rb = closed_loop(s, false, &LambdaMode::Rules, st.duration, st.period, None)?;
    tick(progress, &format!("scene {} baseline", s.index));
    Ok(SceneRecord {
        index: s.index,
        lanes: s.cfg.road.n_lanes,
        obstacles: s.scenario.obstacles.len(),
        density: s.density.to_string(),
        corra: rc,
        baseline: rb,
        horizon_counts,
        shadow_times: sh.times,
        shadow_iters: sh.iterations,
    })
}

/// Table I's outcomes: every provider of `st.providers` in turn (the local server is
/// started at most once, and a provider it cannot serve is skipped with a note).
fn ask_providers(
    base: &Config,
    st: &Settings,
    scenes: &[Scene],
    llm_n: usize,
    prog: &mut Progress,
) -> Result<Vec<ProviderOutcomes>> {
    let mut lambda: Vec<ProviderOutcomes> = Vec::new();
    let mut local = None;
    for prov in &st.providers {
        let asker: Option<llm::Asker> = if prov == "rules" {
            None
        } else if prov == "local" {
            if local.is_none() {
                local = Some(llm::LocalServer::start(&st.out)?);
            }
            match local.as_ref().and_then(|l| l.as_ref()) {
                Some(srv) => Some(srv.asker(base)?),
                None => {
                    eprintln!("corra experiment: provider local skipped: {}", llm::NO_VENV);
                    continue;
                }
            }
        } else {
            Some(llm::Asker::configured(base, prov)?)
        };
        // The rules are asked about every scene, an LLM about the first `llm_n`.
        let n = if asker.is_some() { llm_n } else { scenes.len() };
        let asked = scenes.get(..n).unwrap_or(&[]);
        lambda.push(ask_provider(prov, asker.as_ref(), asked, st, prog)?);
    }
    Ok(lambda)
}

/// One provider's outcomes on `asked` (None: the rules, in parallel; an LLM is asked one
/// scene at a time).
fn ask_provider(
    prov: &str,
    asker: Option<&llm::Asker>,
    asked: &[Scene],
    st: &Settings,
    prog: &mut Progress,
) -> Result<ProviderOutcomes> {
    let threads = if asker.is_some() { 1 } else { st.threads };
    let progress = std::sync::Mutex::new(prog);
    let outcomes = in_parallel(asked, threads, |s| {
        let o = lambda_outcome(s, asker, st);
        tick(&progress, &format!("lambda {prov} scene {}", s.index));
        o
    });
    let outcomes = asked
        .iter()
        .zip(outcomes)
        .map(|(s, o)| o.map(|o| (s.index, o)))
        .collect::<Result<_>>()?;
    Ok(ProviderOutcomes {
        provider: prov.to_string(),
        outcomes,
    })
}

/// The tables, JSON, CSV texts and runs of a set of scene records, before writing.
pub struct Outputs {
    text: String,
    json: Value,
    runs_csv: String,
    solve_csv: String,
    lambda_csv: String,
    profile_csv: String,
    runs: Vec<(usize, bool, RunResult)>,
    json_solve: Vec<Value>,
    vdx: f64,
}

fn status_name(code: u32) -> &'static str {
    match code {
        shm_types::SOLVE_CONVERGED => "converged",
        SOLVE_ITERATION_CAP => "iteration_cap",
        shm_types::SOLVE_TIME_BUDGET => "time_budget",
        SOLVE_INFEASIBLE => "infeasible",
        shm_types::SOLVE_NOT_RUN => "not_run",
        _ => "unknown",
    }
}

/// Tables, JSON and CSV from the records (in scene order). A merge of shards calls this
/// with the union of their records, so its outputs are those of the unsharded run.
pub fn report(sw: &Sweep, records: &[SceneRecord], lambda: &[ProviderOutcomes]) -> Outputs {
    let runs: Vec<(usize, bool, RunResult)> = records
        .iter()
        .flat_map(|s| {
            [
                (s.index, true, s.corra.clone()),
                (s.index, false, s.baseline.clone()),
            ]
        })
        .collect();
    let (rows, lambda_csv) = lambda_rows(lambda);
    let mut text = String::new();
    let json_rows = lambda_table(sw, &rows, &mut text);
    let (solve_csv, json_solve) = solve_time_table(sw, records, &mut text);
    let json_fig4 = fig4_table(sw, records.len(), &runs, &mut text);
    let (runs_csv, json_runs) = run_rows(records, &runs);
    let mut json = json!({
        "settings": {
            "runs": sw.runs, "seed": sw.seed, "providers": sw.providers, "duration_s": sw.duration,
            "period_s": sw.period, "table2_every": sw.table2_every, "llm_scenes": sw.llm_scenes, "hold_s": sw.hold,
            "dt": sw.dt, "n": sw.n, "desired_speed": sw.vdx,
        },
        "table1_lambda": json_rows,
        "table2_solve": json_solve,
        "fig4": json_fig4,
        "runs": json_runs,
    });
    status_table(sw, records, &mut text, &mut json);
    let profile_csv = profiles_csv(&runs);
    Outputs {
        text,
        json,
        runs_csv,
        solve_csv,
        lambda_csv,
        profile_csv,
        runs,
        json_solve,
        vdx: sw.vdx,
    }
}

/// Table I's rows (one per provider) and lambda.csv (one line per provider and scene).
fn lambda_rows(lambda: &[ProviderOutcomes]) -> (Vec<LambdaRow>, String) {
    let mut rows: Vec<LambdaRow> = Vec::new();
    let mut lambda_csv = String::from(
        "provider,scene,lanes,obstacles,valid,check_ok,collision_steps,success,agrees_rules,latency_ms,reason\n",
    );
    for po in lambda {
        let prov = &po.provider;
        let mut row = LambdaRow {
            provider: prov.clone(),
            ..Default::default()
        };
        for (index, o) in &po.outcomes {
            row.scenes += 1;
            row.by_lanes[o.lanes.min(4)].0 += 1;
            if o.valid {
                row.valid += 1;
                row.latency_ms.push(o.latency_ms);
            }
            if o.check_ok {
                row.check_ok += 1;
            }
            if o.agrees {
                row.agrees_rules += 1;
            }
            let success = o.check_ok && o.collisions == Some(0);
            if o.collisions == Some(0) {
                row.no_collision += 1;
            }
            if success {
                row.success += 1;
                row.by_lanes[o.lanes.min(4)].1 += 1;
            }
            let _ = writeln!(
                lambda_csv,
                "{prov},{index},{},{},{},{},{},{success},{},{},\"{}\"",
                o.lanes,
                o.obstacles,
                o.valid,
                o.check_ok,
                o.collisions.map(|c| c.to_string()).unwrap_or_default(),
                o.agrees,
                o.latency_ms,
                o.reason.replace('"', "'")
            );
        }
        rows.push(row);
    }
    (rows, lambda_csv)
}

/// Table I (lambda success rate per provider) into `text`; returns its JSON rows.
fn lambda_table(sw: &Sweep, rows: &[LambdaRow], text: &mut String) -> Vec<Value> {
    let mut json_rows = Vec::new();
    let _ = writeln!(
        text,
        "\nTable I: lambda success rate (success = valid vector, check_lambda passes, {} s closed loop of CorrA with it held: no collision)",
        sw.hold
    );
    let _ = writeln!(
        text,
        "{:<14} {:>6} {:>7} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>11}",
        "provider",
        "scenes",
        "valid",
        "check ok",
        "success",
        "rate %",
        "2-lane",
        "3-lane",
        "4-lane",
        "latency p50"
    );
    for r in rows {
        let rate = 100.0 * r.success as f64 / r.scenes.max(1) as f64;
        let lane_rate = |l: usize| {
            let (n, k) = r.by_lanes[l];
            if n == 0 {
                "-".to_string()
            } else {
                format!("{}/{}", k, n)
            }
        };
        let _ = writeln!(
            text,
            "{:<14} {:>6} {:>7} {:>9} {:>9} {:>9.1} {:>8} {:>8} {:>8} {:>9.0}ms",
            r.provider,
            r.scenes,
            r.valid,
            r.check_ok,
            r.success,
            rate,
            lane_rate(2),
            lane_rate(3),
            lane_rate(4),
            quantile(&r.latency_ms, 0.5)
        );
        json_rows.push(json!({
            "provider": r.provider, "scenes": r.scenes, "valid": r.valid, "check_ok": r.check_ok,
            "no_collision": r.no_collision, "success": r.success, "success_rate": rate / 100.0,
            "agrees_rules": r.agrees_rules,
            "by_lanes": (2..=4).map(|l| json!({"lanes": l, "scenes": r.by_lanes[l].0, "success": r.by_lanes[l].1})).collect::<Vec<_>>(),
            "latency_ms_p50": finite(quantile(&r.latency_ms, 0.5)),
        }));
    }
    if sw.providers.iter().any(|p| p != "rules") {
        let _ = writeln!(
            text,
            "(LLM providers: the first {} scenes only)",
            sw.llm_scenes
        );
    }
    json_rows
}

/// The side planners' warm-step wall times (s) and iterations of all records, in
/// `Shadows` order (planner-major, then horizon).
fn shadow_samples(records: &[SceneRecord]) -> (Vec<Vec<f64>>, Vec<Vec<u32>>) {
    let mut shadow_times: Vec<Vec<f64>> = vec![Vec::new(); HORIZONS.len() * 2];
    let mut shadow_iters: Vec<Vec<u32>> = vec![Vec::new(); HORIZONS.len() * 2];
    for s in records {
        for (i, (t, it)) in s.shadow_times.iter().zip(&s.shadow_iters).enumerate() {
            if let (Some(at), Some(ai)) = (shadow_times.get_mut(i), shadow_iters.get_mut(i)) {
                at.extend_from_slice(t);
                ai.extend_from_slice(it);
            }
        }
    }
    (shadow_times, shadow_iters)
}

/// Table II (solve times per horizon and planner) into `text`; returns solve_times.csv
/// and its JSON rows.
fn solve_time_table(
    sw: &Sweep,
    records: &[SceneRecord],
    text: &mut String,
) -> (String, Vec<Value>) {
    let (shadow_times, shadow_iters) = shadow_samples(records);
    let _ = writeln!(
        text,
        "\nTable II: solve time of warm MPC steps, T = {} s, on identical inputs (CorrA's closed loops, every {} periods), no time budget",
        sw.dt, sw.table2_every
    );
    let _ = writeln!(
        text,
        "{:<8} {:>4} {:>8} {:>11} {:>11} {:>11} {:>12} {:>9} {:>10}",
        "horizon", "N", "planner", "p50 ms", "p99 ms", "max ms", "iter p50", "iter p99", "samples"
    );
    let mut solve_csv = String::from(
        "planner,horizon_s,n,samples,p50_ms,p99_ms,max_ms,mean_ms,iterations_p50,iterations_p99\n",
    );
    let mut json_solve = Vec::new();
    for (hi, n) in HORIZONS.iter().enumerate() {
        for (ci, corra) in [true, false].iter().enumerate() {
            let i = ci * HORIZONS.len() + hi;
            let t: Vec<f64> = shadow_times[i].iter().map(|s| s * 1e3).collect();
            let it: Vec<f64> = shadow_iters[i].iter().map(|v| *v as f64).collect();
            let (p50, p99, mx, mn) = (
                quantile(&t, 0.5),
                quantile(&t, 0.99),
                quantile(&t, 1.0),
                mean(t.iter().copied()),
            );
            // Iterations (the polish's included) are the tail's figure that does not
            // depend on the machine's load.
            let (it50, it99) = (quantile(&it, 0.5), quantile(&it, 0.99));
            let hs = *n as f64 * sw.dt;
            let _ = writeln!(
                text,
                "{:<8} {:>4} {:>8} {:>11.4} {:>11.4} {:>11.4} {:>12} {:>9} {:>10}",
                format!("{hs} s"),
                n,
                planner_name(*corra),
                p50,
                p99,
                mx,
                it50,
                it99,
                t.len()
            );
            let _ = writeln!(
                solve_csv,
                "{},{hs},{n},{},{p50},{p99},{mx},{mn},{it50},{it99}",
                planner_name(*corra),
                t.len(),
            );
            json_solve.push(json!({
                "planner": planner_name(*corra), "horizon_s": hs, "n": n, "samples": t.len(),
                "p50_ms": finite(p50), "p99_ms": finite(p99), "max_ms": finite(mx), "mean_ms": finite(mn),
                "iterations_p50": finite(it50), "iterations_p99": finite(it99),
            }));
        }
    }
    (solve_csv, json_solve)
}

/// The Fig. 4 comparison (speed deficit, passing, collisions per planner over
/// `scenes` scenes) into `text`; returns its JSON rows.
fn fig4_table(
    sw: &Sweep,
    scenes: usize,
    runs: &[(usize, bool, RunResult)],
    text: &mut String,
) -> Vec<Value> {
    let _ = writeln!(
        text,
        "\nFig. 4 comparison: closed loop on {} scenes of {} s, command every {} ms, N = {}, desired speed {} m/s",
        scenes,
        sw.duration,
        sw.period * 1e3,
        sw.n,
        sw.vdx
    );
    let _ = writeln!(
        text,
        "{:<9} {:>13} {:>11} {:>10} {:>14} {:>11} {:>12} {:>12} {:>11}",
        "planner",
        "speed deficit",
        "mean speed",
        "passed",
        "time to pass",
        "collisions",
        "coll. steps",
        "min gap",
        "solve p50"
    );
    let mut json_fig4 = Vec::new();
    for corra in [true, false] {
        let rs: Vec<&(usize, bool, RunResult)> = runs.iter().filter(|r| r.1 == corra).collect();
        let passed: Vec<f64> = rs.iter().filter_map(|r| r.2.time_to_pass).collect();
        let collided = rs.iter().filter(|r| r.2.collision_steps > 0).count();
        let steps: u64 = rs.iter().map(|r| r.2.collision_steps).sum();
        let deficit = mean(rs.iter().map(|r| r.2.mean_speed_deficit));
        let speed = mean(rs.iter().map(|r| r.2.mean_speed));
        let ttp = mean(passed.iter().copied());
        let min_gap = rs.iter().map(|r| r.2.min_gap).fold(f64::INFINITY, f64::min);
        let all_solves: Vec<f64> = rs
            .iter()
            .flat_map(|r| r.2.solve_s.iter().map(|s| s * 1e3))
            .collect();
        let ttp_text = if passed.is_empty() {
            "-".to_string()
        } else {
            format!("{ttp:.2} s")
        };
        let _ = writeln!(
            text,
            "{:<9} {:>11.3} m/s {:>7.2} m/s {:>5}/{:<4} {:>14} {:>11} {:>12} {:>10.2} m {:>8.3} ms",
            planner_name(corra),
            deficit,
            speed,
            passed.len(),
            rs.len(),
            ttp_text,
            collided,
            steps,
            min_gap,
            quantile(&all_solves, 0.5)
        );
        json_fig4.push(json!({
            "planner": planner_name(corra), "runs": rs.len(), "mean_speed_deficit": finite(deficit),
            "mean_speed": finite(speed), "passed": passed.len(), "mean_time_to_pass": finite(ttp),
            "collided_runs": collided, "collision_steps": steps, "min_gap": finite(min_gap),
            "solve_p50_ms": finite(quantile(&all_solves, 0.5)),
        }));
        let tracked: Vec<&TrackingStats> =
            rs.iter().filter_map(|r| r.2.tracking.as_ref()).collect();
        if !tracked.is_empty()
            && let Some(j) = json_fig4.last_mut()
        {
            j["tracking"] = tracking_json(&tracking_aggregate(&tracked));
        }
    }
    tracking_table(runs, text);
    json_fig4
}

/// The aggregate of runs' tracking: the worst p99 and maximum, the mean share.
fn tracking_aggregate(t: &[&TrackingStats]) -> TrackingStats {
    TrackingStats {
        lateral_p99: t.iter().map(|s| s.lateral_p99).fold(0.0, f64::max),
        heading_p99: t.iter().map(|s| s.heading_p99).fold(0.0, f64::max),
        lateral_max: t.iter().map(|s| s.lateral_max).fold(0.0, f64::max),
        steer_rate_share: mean(t.iter().map(|s| s.steer_rate_share)),
        invalid_commands: t.iter().map(|s| s.invalid_commands).sum(),
    }
}

fn tracking_json(t: &TrackingStats) -> Value {
    json!({
        "lateral_p99_m": finite(t.lateral_p99), "heading_p99_rad": finite(t.heading_p99),
        "lateral_max_m": finite(t.lateral_max), "steer_rate_share": finite(t.steer_rate_share),
        "invalid_commands": t.invalid_commands,
    })
}

/// The bicycle's tracking per run and per planner (nothing with the point mass).
fn tracking_table(runs: &[(usize, bool, RunResult)], text: &mut String) {
    if runs.iter().all(|r| r.2.tracking.is_none()) {
        return;
    }
    let _ = writeln!(
        text,
        "\nTracking (bicycle ego): |lateral| and |heading| error to the plan followed, steering-rate-limited share of simulator steps"
    );
    let _ = writeln!(
        text,
        "{:<9} {:>6} {:>13} {:>13} {:>13} {:>11} {:>9}",
        "planner", "scene", "lateral p99", "lateral max", "heading p99", "steer rate", "no plan"
    );
    let row = |text: &mut String, name: &str, scene: &str, t: &TrackingStats| {
        let _ = writeln!(
            text,
            "{:<9} {:>6} {:>11.4} m {:>11.4} m {:>9.5} rad {:>10.2} % {:>9}",
            name,
            scene,
            t.lateral_p99,
            t.lateral_max,
            t.heading_p99,
            100.0 * t.steer_rate_share,
            t.invalid_commands
        );
    };
    for corra in [true, false] {
        let mut all = Vec::new();
        for (idx, c, r) in runs.iter().filter(|r| r.1 == corra) {
            if let Some(t) = r.tracking.as_ref() {
                row(text, planner_name(*c), &idx.to_string(), t);
                all.push(t);
            }
        }
        if !all.is_empty() {
            row(text, planner_name(corra), "all", &tracking_aggregate(&all));
        }
    }
}

/// runs.csv and the JSON `runs`: one row per closed loop, with its scene's description.
fn run_rows(records: &[SceneRecord], runs: &[(usize, bool, RunResult)]) -> (String, Vec<Value>) {
    let by_index: std::collections::BTreeMap<usize, &SceneRecord> =
        records.iter().map(|s| (s.index, s)).collect();
    let mut runs_csv = String::from(
        "scene,lanes,obstacles,density,planner,mean_speed_deficit,mean_speed,time_to_pass,collision_steps,collided,min_gap,solve_p50_ms,solve_p99_ms,infeasible_steps,cap_steps,mrm_steps,first_collision_t,first_collision_id,hit_from_behind,lateral_p99_m,heading_p99_rad,steer_rate_share\n",
    );
    let mut json_runs = Vec::new();
    for (idx, corra, r) in runs {
        let Some(s) = by_index.get(idx) else { continue };
        let sol: Vec<f64> = r.solve_s.iter().map(|v| v * 1e3).collect();
        let (p50, p99) = (quantile(&sol, 0.5), quantile(&sol, 0.99));
        let _ = writeln!(
            runs_csv,
            "{idx},{},{},{},{},{},{},{},{},{},{},{p50},{p99},{},{},{},{},{},{},{}",
            s.lanes,
            s.obstacles,
            s.density,
            planner_name(*corra),
            r.mean_speed_deficit,
            r.mean_speed,
            r.time_to_pass.map(|t| t.to_string()).unwrap_or_default(),
            r.collision_steps,
            r.collision_steps > 0,
            r.min_gap,
            r.infeasible_steps,
            r.cap_steps,
            r.mrm_steps,
            r.first_collision
                .map(|c| c.0.to_string())
                .unwrap_or_default(),
            r.first_collision
                .map(|c| c.1.to_string())
                .unwrap_or_default(),
            r.first_collision
                .map(|c| c.2.to_string())
                .unwrap_or_default(),
            r.tracking
                .map(|t| format!("{},{},{}", t.lateral_p99, t.heading_p99, t.steer_rate_share))
                .unwrap_or_else(|| ",,".to_string())
        );
        json_runs.push(json!({
            "scene": idx, "lanes": s.lanes, "obstacles": s.obstacles,
            "density": s.density, "planner": planner_name(*corra),
            "mean_speed_deficit": finite(r.mean_speed_deficit), "mean_speed": finite(r.mean_speed),
            "time_to_pass": r.time_to_pass, "collision_steps": r.collision_steps,
            "collided": r.collision_steps > 0, "min_gap": finite(r.min_gap),
            "solve_p50_ms": finite(p50), "solve_p99_ms": finite(p99),
            "infeasible_steps": r.infeasible_steps, "cap_steps": r.cap_steps, "mrm_steps": r.mrm_steps,
            "first_collision": r.first_collision.map(|c| json!({"t": c.0, "obstacle": c.1, "from_behind": c.2})),
        }));
        // Only with the bicycle: the point mass's results (and fingerprint) stay as they were.
        if let (Some(t), Some(j)) = (r.tracking.as_ref(), json_runs.last_mut()) {
            j["tracking"] = tracking_json(t);
        }
    }
    (runs_csv, json_runs)
}

/// profiles.csv: every closed loop's command-by-command trace.
fn profiles_csv(runs: &[(usize, bool, RunResult)]) -> String {
    let mut profile_csv = String::from("scene,planner,t,x,y,vx,solve_status,minimum_risk\n");
    for (idx, corra, r) in runs {
        for i in 0..r.t.len() {
            let _ = writeln!(
                profile_csv,
                "{idx},{},{},{},{},{},{},{}",
                planner_name(*corra),
                r.t[i],
                r.x[i],
                r.y[i],
                r.vx[i],
                status_name(r.status.get(i).copied().unwrap_or(0)),
                r.mrm.get(i).copied().unwrap_or(false)
            );
        }
    }
    profile_csv
}

/// The solve-status table: per horizon, CorrA's closed-loop commands (the controller step
/// with the rules, as Fig. 4) that ended at the iteration cap, were reported infeasible, or
/// were in the minimum-risk manoeuvre, summed over the scenes, with their shares of all
/// commands. The three overlap (an infeasible step starts the manoeuvre).
fn status_table(sw: &Sweep, records: &[SceneRecord], text: &mut String, json: &mut Value) {
    let _ = writeln!(
        text,
        "\nCorrA closed-loop commands by solve outcome, per horizon ({} scenes; N = {} is the Fig. 4 loop)",
        records.len(),
        sw.n
    );
    let _ = writeln!(
        text,
        "{:<8} {:>4} {:>9} {:>20} {:>20} {:>20}",
        "horizon", "N", "commands", "iteration cap", "infeasible", "minimum risk"
    );
    let mut rows = Vec::new();
    for n in status_horizons(sw.n) {
        let mut c = StepCounts::default();
        for s in records {
            if let Some((_, k)) = s.horizon_counts.iter().find(|(h, _)| *h == n) {
                c.commands += k.commands;
                c.iteration_cap += k.iteration_cap;
                c.infeasible += k.infeasible;
                c.minimum_risk += k.minimum_risk;
            }
        }
        let share = |k: u64| k as f64 / c.commands.max(1) as f64;
        let cell = |k: u64| format!("{k} ({:.2} %)", 100.0 * share(k));
        let hs = n as f64 * sw.dt;
        let _ = writeln!(
            text,
            "{:<8} {:>4} {:>9} {:>20} {:>20} {:>20}",
            format!("{hs} s"),
            n,
            c.commands,
            cell(c.iteration_cap),
            cell(c.infeasible),
            cell(c.minimum_risk)
        );
        rows.push(json!({
            "horizon_s": hs, "n": n, "commands": c.commands,
            "iteration_cap": c.iteration_cap, "iteration_cap_share": share(c.iteration_cap),
            "infeasible": c.infeasible, "infeasible_share": share(c.infeasible),
            "minimum_risk": c.minimum_risk, "minimum_risk_share": share(c.minimum_risk),
        }));
    }
    json["closed_loop_status"] = Value::Array(rows);
}

/// Writes the outputs into `dir` (with the fingerprint and `footer` on the tables' last
/// line) and returns the tables' text.
pub fn write_outputs(dir: &std::path::Path, out: Outputs, footer: &str) -> Result<String> {
    let Outputs {
        mut text,
        mut json,
        runs_csv,
        solve_csv,
        lambda_csv,
        profile_csv,
        runs,
        json_solve,
        vdx,
    } = out;
    let fp = results_fingerprint(&json);
    json["fingerprint"] = json!(format!("{fp:016x}"));
    let _ = writeln!(
        text,
        "\nfingerprint of the results without wall-clock figures: {fp:016x} ({footer})"
    );
    let w = |name: &str, body: &str| -> Result<()> {
        let path = dir.join(name);
        std::fs::write(&path, body).with_context(|| format!("writing {}", path.display()))
    };
    w("runs.csv", &runs_csv)?;
    w("solve_times.csv", &solve_csv)?;
    w("lambda.csv", &lambda_csv)?;
    w("results.json", &serde_json::to_string_pretty(&json)?)?;
    w("tables.txt", &text)?;
    w("profiles.csv", &profile_csv)?;
    let files = plots::write(dir, &runs, &json_solve, vdx)?;
    let _ = writeln!(
        text,
        "\nplots: {}",
        files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(text)
}

/// What one scene gave one lambda provider (Table I).
#[derive(Debug, Clone)]
pub struct LambdaOutcome {
    pub lanes: usize,
    pub obstacles: usize,
    /// A valid vector came back.
    pub valid: bool,
    /// The answer's latency, ms (also of an invalid one).
    pub latency_ms: f64,
    pub agrees: bool,
    pub check_ok: bool,
    /// Collision steps of the closed loop with the vector held (when it passed the check).
    pub collisions: Option<u64>,
    pub reason: String,
}

/// Asks the provider (None: the rules) for the scene's vector, checks it and runs the
/// closed loop with it held.
fn lambda_outcome(s: &Scene, asker: Option<&llm::Asker>, st: &Settings) -> Result<LambdaOutcome> {
    let p = Params::from_config(&s.cfg);
    let sim = Simulator::new(&s.scenario, &s.cfg)?;
    let frame = *sim.truth();
    let (ego, obs) = observe(&frame);
    let mut rl = vec![0i8; obs.len()];
    rules_lambda(&p, &ego, &obs, &mut rl);
    let rules_v: Vec<(u32, i8)> = obs.iter().map(|o| o.id).zip(rl.iter().copied()).collect();
    let (answer, latency_ms, mut reason): (Option<Vec<(u32, i8)>>, f64, String) = match asker {
        None => (Some(rules_v.clone()), 0.0, String::new()),
        Some(a) => a.ask(&s.cfg, &frame),
    };
    let mut out = LambdaOutcome {
        lanes: s.cfg.road.n_lanes as usize,
        obstacles: obs.len(),
        valid: answer.is_some(),
        latency_ms,
        agrees: answer.as_ref().is_some_and(|v| *v == rules_v),
        check_ok: false,
        collisions: None,
        reason: String::new(),
    };
    if let Some(v) = &answer {
        let vec: Vec<i8> = obs
            .iter()
            .map(|o| {
                v.iter()
                    .find(|(id, _)| *id == o.id)
                    .map(|(_, l)| *l)
                    .unwrap_or(0)
            })
            .collect();
        match check_lambda(&p, &ego, &obs, &vec) {
            Ok(()) => {
                out.check_ok = true;
                let r = closed_loop(
                    s,
                    true,
                    &LambdaMode::Fixed(v.clone()),
                    st.hold,
                    st.period,
                    None,
                )?;
                out.collisions = Some(r.collision_steps);
            }
            Err(e) => reason = format!("check_lambda: {e:?}"),
        }
    }
    out.reason = reason;
    Ok(out)
}

/// Runs `f` on every item with `threads` scoped threads taking items in turn; the results
/// come back in item order.
fn in_parallel<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: impl Fn(&T) -> R + Sync,
) -> Vec<R> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let slots: Vec<std::sync::Mutex<Option<R>>> =
        items.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..threads.clamp(1, items.len().max(1)) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(item) = items.get(i) else { break };
                    let r = f(item);
                    if let Some(slot) = slots.get(i) {
                        *slot.lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
                    }
                }
            });
        }
    });
    slots
        .into_iter()
        .filter_map(|m| m.into_inner().unwrap_or_else(|e| e.into_inner()))
        .collect()
}

fn tick(progress: &std::sync::Mutex<&mut Progress>, what: &str) {
    progress
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .tick(what);
}

/// FNV-1a over the results' JSON text without its wall-clock figures (every key ending in
/// `_ms`): equal for equal closed loops, whatever the load or the thread count.
pub fn results_fingerprint(v: &Value) -> u64 {
    fn strip(v: &Value) -> Value {
        match v {
            Value::Object(m) => Value::Object(
                m.iter()
                    .filter(|(k, _)| !k.ends_with("_ms") && k.as_str() != "fingerprint")
                    .map(|(k, v)| (k.clone(), strip(v)))
                    .collect(),
            ),
            Value::Array(a) => Value::Array(a.iter().map(strip).collect()),
            other => other.clone(),
        }
    }
    fnv1a(strip(v).to_string().as_bytes())
}

/// 64-bit FNV-1a.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// JSON has no NaN/inf: those become null.
fn finite(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { Value::Null }
}
