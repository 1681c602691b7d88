//! Criterion benches of the solver for development: `cargo bench -p controller`.
//!
//! Everything runs on `configs/full_scale.toml` (N = 48, T = 0.25 s, 3 lanes) with the
//! solver's time budget off (`NoClock`: iteration counts do not depend on machine load).
//! Scenes come from a fixed-seed generator (the idea of `corra bench`): the ego in the
//! right lane at 20 m/s, obstacles at lane centres 15-230 m ahead at 8-16 m/s, lambda from
//! the rules.
//!
//! - `corridor_bounds/9_obstacles`: `Corridor::bounds` at one stage, at the state the
//!   solved plan reaches there, for the stage where most pulses are unsaturated; as the
//!   solver sees the corridor (after `restrict_to_reach`) and with every obstacle listed.
//! - `cold_solve/N48_0_obstacles/sceneS`, `cold_solve/N48_9_obstacles/sceneS`: one
//!   `Ddp::solve` from zero controls (corridor built outside the timing).
//! - `warm_step/N48_9_obstacles/after_drive`: the closed loop's step right after a drive
//!   of `WARM_DRIVE_STEPS` controller periods, reproduced exactly (its state, obstacles,
//!   lambda and the warm start `Mpc::step` made from the previous plan, checked bit for bit
//!   against the real step): corridor build, `restrict_to_reach`, `Ddp::solve`.
//!   `typical`: the same for the first later step that needs no more iterations than the
//!   drive's median (the early drive is dense, so `after_drive` is a harder step).
//! - `warm_step/N48_9_obstacles/closed_loop`: every timed iteration is the next step of the
//!   continuing closed-loop drive (the world advance and the rules are not timed); the
//!   figure is the mean over the stretch of the drive criterion happens to cover.
//!
//! Before each group the status and iteration count of what is timed are printed, so the
//! times can be read against them. Speed goals are printed by `corra bench`, never here.

use criterion::measurement::WallTime;
use criterion::{BenchmarkGroup, Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use std::path::Path;
use std::time::{Duration, Instant};

use controller::config::Config;
use controller::corridor::{Corridor, SATURATED_Z, predict_x};
use controller::ddp::Ddp;
use controller::lambda::rules_lambda;
use controller::mpc::{Mpc, NoClock, Plan, SolveInfo, SolveStatus};
use controller::{Control, Obstacle, Params, State};
use shm_types::MAX_HORIZON;
use shm_types::rng::Rng;

/// Closed-loop controller periods driven before the warm step is benched.
const WARM_DRIVE_STEPS: usize = 300;
/// Seeds of the cold-solve scenes.
const COLD_SEEDS: [u64; 3] = [1, 2, 3];
/// Seed of the scene used for `bounds` and the warm step.
const DRIVE_SEED: u64 = 9;

/// The shipped full-scale configuration, as every corra process reads it.
fn full_scale() -> (Config, Params) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/full_scale.toml");
    let cfg = match Config::load(&path) {
        Ok(c) => c,
        Err(e) => panic!("bench needs {}: {e}", path.display()),
    };
    let p = Params::from_config(&cfg);
    assert_eq!(
        (p.n, p.dt, p.n_lanes),
        (48, 0.25, 3),
        "configs/full_scale.toml no longer has N = 48, T = 0.25 s, 3 lanes: the bench ids would lie"
    );
    (cfg, p)
}

/// splitmix64 from a scrambled seed: the scenes' generator (the benchmark ids name seeds,
/// so the scenes must stay those of each seed).
fn seeded(seed: u64) -> Rng {
    Rng::splitmix64(seed.wrapping_mul(0xA076_1D64_78BD_642F) ^ 0xE703_7ED1_A0B4_28DB)
}

fn obstacle(p: &Params, rng: &mut Rng, id: u32, x_lo: f64, x_hi: f64) -> Obstacle {
    let lane = ((rng.uniform() * p.n_lanes as f64) as u32).min(p.n_lanes - 1);
    Obstacle {
        id,
        x: rng.range(x_lo, x_hi),
        y: p.lane_centre(lane),
        vx: rng.range(8.0, 16.0),
        vy: 0.0,
        ax: 0.0,
    }
}

/// Ego in the right lane at 20 m/s, `m` obstacles 15-230 m ahead.
fn scene(p: &Params, seed: u64, m: usize) -> (State, Vec<Obstacle>) {
    let mut rng = seeded(seed);
    let ego = [0.0, p.lane_centre(0), 20.0, 0.0];
    let obs = (0..m)
        .map(|i| obstacle(p, &mut rng, i as u32 + 1, 15.0, 230.0))
        .collect();
    (ego, obs)
}

fn lambdas(p: &Params, ego: &State, obs: &[Obstacle]) -> Vec<i8> {
    let mut l = vec![0i8; obs.len()];
    rules_lambda(p, ego, obs, &mut l);
    l
}

/// The contract's double integrator over `dt` (a braking ego stops, never reverses).
fn advance(s: &State, u: &Control, dt: f64) -> State {
    let ux = if s[2] <= 0.0 && u[0] < 0.0 { 0.0 } else { u[0] };
    [
        s[0] + s[2] * dt + 0.5 * ux * dt * dt,
        s[1] + s[3] * dt + 0.5 * u[1] * dt * dt,
        (s[2] + ux * dt).max(0.0),
        s[3] + u[1] * dt,
    ]
}

/// A closed-loop drive: the ego follows the first control of each plan, obstacles keep
/// their speed and are placed 150-260 m ahead again once 60 m behind.
struct Drive {
    p: Params,
    period: f64,
    rng: Rng,
    mpc: Mpc,
    ego: State,
    obs: Vec<Obstacle>,
    lam: Vec<i8>,
    u: Control,
    steps: usize,
}

impl Drive {
    fn new(p: &Params, period: f64, seed: u64, m: usize) -> Self {
        let (ego, obs) = scene(p, seed, m);
        let lam = lambdas(p, &ego, &obs);
        Self {
            p: *p,
            period,
            rng: seeded(seed ^ 0x5EED),
            mpc: Mpc::new(p),
            ego,
            obs,
            lam,
            u: [0.0; 2],
            steps: 0,
        }
    }

    /// Moves the world one period on with the last control and takes the rules' lambda
    /// (not part of the timed step).
    fn advance_world(&mut self) {
        if self.steps > 0 {
            self.ego = advance(&self.ego, &self.u, self.period);
            for (i, o) in self.obs.iter_mut().enumerate() {
                o.x += o.vx * self.period;
                if o.x < self.ego[0] - 60.0 {
                    let x0 = self.ego[0];
                    *o = obstacle(&self.p, &mut self.rng, i as u32 + 1, x0 + 150.0, x0 + 260.0);
                }
            }
        }
        rules_lambda(&self.p, &self.ego, &self.obs, &mut self.lam);
    }

    /// The MPC step of this period (warm after the first).
    fn solve(&mut self) -> SolveInfo {
        let elapsed = if self.steps == 0 { 0.0 } else { self.period };
        let (u, info) = self
            .mpc
            .step(&self.ego, &self.obs, &self.lam, elapsed, &NoClock);
        self.u = u;
        self.steps += 1;
        info
    }
}

/// Unsaturated pulses at (k, x): those `Corridor::lateral` computes an `exp` for.
fn live_pulses(p: &Params, obs: &[Obstacle], k: usize, x: f64) -> usize {
    let a = p.slope * (p.d_rear + p.d_front);
    obs.iter()
        .filter(|o| {
            let z1 = p.slope * (x - (predict_x(p, o, k as f64 * p.dt) - p.d_rear));
            z1 > -SATURATED_Z && z1 - a < SATURATED_Z
        })
        .count()
}

/// The drive scene with 9 obstacles and its corridor, restricted to the ego's reach (as
/// `Mpc::step` builds it).
fn drive_corridor(p: &Params) -> (State, Vec<Obstacle>, Vec<i8>, Corridor) {
    let (ego, obs) = scene(p, DRIVE_SEED, 9);
    let lam = lambdas(p, &ego, &obs);
    let mut corr = Corridor::new(p);
    corr.build(p, &obs, &lam);
    corr.restrict_to_reach(&ego);
    (ego, obs, lam, corr)
}

fn bench_bounds(c: &mut Criterion) {
    let (_, p) = full_scale();
    let (ego, obs, lam, corr) = drive_corridor(&p);
    let mut plan = Plan::default();
    let init = [[0.0; 2]; MAX_HORIZON];
    let info = Ddp::new().solve(&p, &corr, &ego, &init, &mut plan, &NoClock);
    let (k, live) = (0..p.n)
        .map(|k| (k, live_pulses(&p, &obs, k, plan.states[k][0])))
        .max_by_key(|&(k, n)| (n, usize::MAX - k))
        .unwrap_or((0, 0));
    let s = plan.states[k];
    println!(
        "corridor_bounds: seed {DRIVE_SEED}, 9 obstacles, lambda {lam:?}, plan {:?} in {} iterations; stage {k} at x = {:.1} m: {live} of 9 pulses unsaturated",
        info.status, info.iterations, s[0]
    );
    let mut all = Corridor::new(&p);
    all.build(&p, &obs, &lam);
    assert_eq!(
        corr.bounds(k, &s),
        all.bounds(k, &s),
        "restrict_to_reach changed the bounds at a reachable state"
    );
    let mut g = c.benchmark_group("corridor_bounds/9_obstacles");
    g.bench_function("restricted", |b| {
        b.iter(|| corr.bounds(black_box(k), black_box(&s)))
    });
    g.bench_function("unrestricted", |b| {
        b.iter(|| all.bounds(black_box(k), black_box(&s)))
    });
    g.finish();
}

/// One clamped rollout (the forward pass: state, bounds, clamp, next state over 48 stages)
/// and one backward pass, about the solved plan of the drive scene: the two parts every
/// iteration is made of.
fn bench_passes(c: &mut Criterion) {
    let (_, p) = full_scale();
    let (ego, _, _, corr) = drive_corridor(&p);
    let mut ddp = Ddp::new();
    let mut plan = Plan::default();
    let init = [[0.0; 2]; MAX_HORIZON];
    let info = ddp.solve(&p, &corr, &ego, &init, &mut plan, &NoClock);
    let j = ddp.trial_cost(&p, &corr, &ego, 0.5);
    println!(
        "passes: seed {DRIVE_SEED}, 9 obstacles: plan {:?} in {} iterations, cost {:.6}; half-step rollout cost {j:.6}",
        info.status, info.iterations, info.cost
    );
    let mut g = c.benchmark_group("passes/N48_9_obstacles");
    g.bench_function("rollout", |b| {
        b.iter(|| ddp.trial_cost(&p, &corr, black_box(&ego), black_box(0.5)))
    });
    g.bench_function("backward", |b| b.iter(|| ddp.relinearise(&p, &corr)));
    g.finish();
}

fn bench_cold(c: &mut Criterion) {
    let (_, p) = full_scale();
    for m in [0usize, 9] {
        let mut g = c.benchmark_group(format!("cold_solve/N48_{m}_obstacles"));
        for seed in COLD_SEEDS {
            let (mut ego, obs) = scene(&p, seed, m);
            if m == 0 {
                // No obstacle: vary the start instead (lane, speed, lateral speed).
                let mut r = seeded(seed);
                ego = [
                    0.0,
                    p.lane_centre((r.uniform() * 3.0) as u32 % 3),
                    r.range(10.0, 30.0),
                    r.range(-0.5, 0.5),
                ];
            }
            let lam = lambdas(&p, &ego, &obs);
            let mut corr = Corridor::new(&p);
            corr.build(&p, &obs, &lam);
            corr.restrict_to_reach(&ego);
            let mut ddp = Ddp::new();
            let mut plan = Plan::default();
            let init = [[0.0; 2]; MAX_HORIZON];
            let info = ddp.solve(&p, &corr, &ego, &init, &mut plan, &NoClock);
            println!(
                "cold_solve N = 48, {m} obstacles, scene{seed}: ego {ego:.2?}, lambda {lam:?}: {:?}, {} iterations, cost {:.4}",
                info.status, info.iterations, info.cost
            );
            g.bench_function(format!("scene{seed}"), |b| {
                b.iter(|| {
                    ddp.solve(&p, &corr, black_box(&ego), &init, &mut plan, &NoClock)
                        .iterations
                })
            });
        }
        g.finish();
    }
}

/// The warm start `Mpc::step` makes from the previous plan `elapsed` seconds later: its
/// controls shifted by `elapsed / T` stages, linearly interpolated, the last one held past
/// its end. The bench checks against the real step that this copy still matches.
fn shifted_controls(p: &Params, prev: &Plan, elapsed: f64) -> [Control; MAX_HORIZON] {
    let mut init = [[0.0; 2]; MAX_HORIZON];
    let shift = elapsed / p.dt;
    let m = prev.n;
    if m == 0 || shift >= m as f64 {
        return init;
    }
    let last = prev.controls[m - 1];
    let at = |j: usize| if j < m { prev.controls[j] } else { last };
    for (k, u) in init.iter_mut().enumerate().take(p.n) {
        let t = k as f64 + shift;
        let j = t.floor();
        let f = t - j;
        let (a, b) = (at(j as usize), at(j as usize + 1));
        *u = [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])];
    }
    init
}

/// One warm MPC step of the drive, reproducible: the state, obstacles and lambda of the
/// step, and the warm start the real `Mpc::step` used.
struct WarmCase {
    step: usize,
    ego: State,
    obs: Vec<Obstacle>,
    lam: Vec<i8>,
    init: [Control; MAX_HORIZON],
    info: SolveInfo,
}

impl Drive {
    /// Runs the next step of the drive and returns it as a [`WarmCase`], after checking
    /// that corridor build + `restrict_to_reach` + `Ddp::solve` from [`shifted_controls`]
    /// reproduce the real `Mpc::step` bit for bit.
    fn next_case(&mut self) -> WarmCase {
        self.advance_world();
        let init = shifted_controls(&self.p, self.mpc.plan(), self.period);
        let (ego, obs, lam) = (self.ego, self.obs.clone(), self.lam.clone());
        let real = self.solve();
        let mut corr = Corridor::new(&self.p);
        corr.build(&self.p, &obs, &lam);
        corr.restrict_to_reach(&ego);
        let mut plan = Plan::default();
        let info = Ddp::new().solve(&self.p, &corr, &ego, &init, &mut plan, &NoClock);
        assert!(
            info.status == real.status
                && info.iterations == real.iterations
                && plan.controls == self.mpc.plan().controls,
            "the bench's copy of the MPC warm start no longer matches Mpc::step ({info:?} vs {real:?}): update shifted_controls"
        );
        WarmCase {
            step: self.steps,
            ego,
            obs,
            lam,
            init,
            info,
        }
    }
}

/// Benches one warm step as `Mpc::step` does it (corridor build, restriction to the
/// reachable range, solve from the shifted previous plan).
fn bench_case(g: &mut BenchmarkGroup<'_, WallTime>, name: &str, p: &Params, w: &WarmCase) {
    println!(
        "warm_step {name}: step {} of the drive, ego {:.2?}: {:?}, {} iterations",
        w.step, w.ego, w.info.status, w.info.iterations
    );
    let mut corr = Corridor::new(p);
    let mut ddp = Ddp::new();
    let mut plan = Plan::default();
    g.bench_function(name, |b| {
        b.iter(|| {
            corr.build(p, &w.obs, &w.lam);
            corr.restrict_to_reach(black_box(&w.ego));
            ddp.solve(p, &corr, &w.ego, &w.init, &mut plan, &NoClock)
                .iterations
        })
    });
}

fn bench_warm(c: &mut Criterion) {
    let (cfg, p) = full_scale();
    let period = cfg.controller.period_us as f64 * 1e-6;
    let mut d = Drive::new(&p, period, DRIVE_SEED, 9);
    let mut iters = Vec::with_capacity(WARM_DRIVE_STEPS);
    for _ in 0..WARM_DRIVE_STEPS {
        d.advance_world();
        iters.push(d.solve().iterations);
    }
    // The drive's warm steps (the first one is cold), to read the benched steps against.
    let mut warm_iters = iters.get(1..).unwrap_or(&[]).to_vec();
    warm_iters.sort_unstable();
    let q = |f: f64| warm_iters[((warm_iters.len() - 1) as f64 * f).round() as usize];
    let median = q(0.5);
    println!(
        "warm_step: seed {DRIVE_SEED}, 9 obstacles, {WARM_DRIVE_STEPS} closed-loop steps of {} ms: iterations of its warm steps p50 {median} p90 {} max {}",
        cfg.controller.period_us / 1000,
        q(0.9),
        q(1.0),
    );
    let next = d.next_case();
    // A typical warm step: the first later one that needs no more than the median.
    let mut typical = d.next_case();
    for _ in 0..1000 {
        if typical.info.iterations <= median {
            break;
        }
        typical = d.next_case();
    }
    let mut g = c.benchmark_group("warm_step/N48_9_obstacles");
    bench_case(&mut g, "after_drive", &p, &next);
    bench_case(&mut g, "typical", &p, &typical);

    let mut d = Drive::new(&p, period, DRIVE_SEED, 9);
    for _ in 0..WARM_DRIVE_STEPS {
        d.advance_world();
        d.solve();
    }
    let (mut capped, mut infeasible, mut steps) = (0u64, 0u64, 0u64);
    g.bench_function("closed_loop", |b| {
        b.iter_custom(|iters| {
            let mut t = Duration::ZERO;
            for _ in 0..iters {
                d.advance_world();
                let t0 = Instant::now();
                let info = black_box(d.solve());
                t += t0.elapsed();
                steps += 1;
                match info.status {
                    SolveStatus::IterationCap => capped += 1,
                    SolveStatus::Infeasible { .. } => infeasible += 1,
                    _ => {}
                }
            }
            t
        })
    });
    g.finish();
    println!(
        "warm_step closed_loop: {steps} steps timed (incl. criterion's warm-up), {capped} at the iteration cap, {infeasible} infeasible; ego at the end {:.2?}",
        d.ego
    );
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(4));
    targets = bench_bounds, bench_passes, bench_cold, bench_warm
}
criterion_main!(benches);
