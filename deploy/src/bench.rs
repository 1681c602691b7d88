//! `corra bench`: solver timing for horizons 24/32/40/48 at T = 0.25 s and 0/5/7/9
//! obstacles. Per cell: cold-solve time and warm MPC-step time (p50, p99, max), iterations
//! (p50, max), time per iteration, and heap allocations counted during the solves by the
//! `corra` binary's counting global allocator. The targets are printed next to the
//! figures, never asserted.
//!
//! Scenarios are deterministic (a fixed-seed generator): a 3-lane full-scale road, the ego
//! in the right lane at 20 m/s, obstacles at lane centres 15-230 m ahead at 8-16 m/s. Cold
//! solves start from zero controls in freshly generated scenarios. Warm steps drive one
//! scenario in closed loop at the controller period (default 10 ms): the ego follows the
//! first control of each plan, obstacles move at constant speed and are recycled ahead
//! when left 60 m behind, lambda comes from the rules every step.

use anyhow::Result;
use controller::config::Config;
use controller::ddp::SolveStats;
use controller::feasibility::{Feasibility, Verdict};
use controller::lambda::rules_lambda;
use controller::mpc::{Clock, Mpc, SolveInfo};
use controller::{Obstacle, Params, State};
use serde_json::json;
use shm_types::alloc_count::total_allocations;
use shm_types::rng::Rng;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// A corra config for road, limits, weights and solver settings (default: built-in
    /// full-scale defaults). Horizon and step are overridden per cell (T = 0.25 s).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Cold solves per cell.
    #[arg(long, default_value_t = 200)]
    pub cold: usize,
    /// Warm MPC steps per cell.
    #[arg(long, default_value_t = 2000)]
    pub warm: usize,
    /// Only these horizons (comma separated), default 24,32,40,48.
    #[arg(long, value_delimiter = ',')]
    pub horizons: Vec<usize>,
    /// Only these obstacle counts (comma separated), default 0,5,7,9.
    #[arg(long, value_delimiter = ',')]
    pub obstacles: Vec<usize>,
    /// Ignore `solver.time_budget_us` (iteration counts independent of machine load).
    #[arg(long)]
    pub no_budget: bool,
    /// Print the per-iteration trace (cost, step norm, accepted step, crossing) of up to
    /// this many warm steps that hit the iteration cap (diagnostics).
    #[arg(long, default_value_t = 0)]
    pub trace: usize,
}

struct WallClock(Instant);

impl Clock for WallClock {
    fn now_ns(&self) -> u64 {
        self.0.elapsed().as_nanos() as u64
    }
}

fn place(p: &Params, rng: &mut Rng, id: u32, x_min: f64, x_max: f64) -> Obstacle {
    let lane = (rng.uniform() * p.n_lanes as f64)
        .floor()
        .min(p.n_lanes as f64 - 1.0) as u32;
    Obstacle {
        id,
        x: rng.range(x_min, x_max),
        y: p.lane_centre(lane),
        vx: rng.range(8.0, 16.0),
        vy: 0.0,
        ax: 0.0,
    }
}

fn scenario(p: &Params, rng: &mut Rng, m: usize) -> (State, Vec<Obstacle>) {
    let ego = [0.0, p.lane_centre(0), 20.0, 0.0];
    let obs = (0..m)
        .map(|i| place(p, rng, i as u32 + 1, 15.0, 230.0))
        .collect();
    (ego, obs)
}

#[derive(Default)]
struct Samples {
    ns: Vec<u64>,
    /// Times of the solves whose status is not infeasible.
    feasible_ns: Vec<u64>,
    iters: Vec<u32>,
    allocs: u64,
    statuses: [u64; 4],
    /// A hash of every solve's cost, iterations and rollouts (see `push`): equal in two
    /// runs exactly when the solver returned the same results (with `--no-budget`).
    fingerprint: u64,
    rollouts: u64,
    backward: u64,
}

impl Samples {
    fn push(&mut self, info: &SolveInfo, ns: u64, st: SolveStats) {
        self.ns.push(ns);
        // FNV-1a over what each solve returned (cost bits, iterations, rollouts).
        for v in [
            info.cost.to_bits(),
            u64::from(info.iterations),
            u64::from(st.rollouts),
        ] {
            self.fingerprint = (self.fingerprint ^ v).wrapping_mul(0x0000_0100_0000_01B3);
        }
        self.rollouts += u64::from(st.rollouts);
        self.backward += u64::from(st.backward_passes);
        if !matches!(info.status, controller::mpc::SolveStatus::Infeasible { .. }) {
            self.feasible_ns.push(ns);
        }
        self.iters.push(info.iterations);
        let i = (info.status.code() as usize).saturating_sub(1).min(3);
        if let Some(s) = self.statuses.get_mut(i) {
            *s += 1;
        }
    }
    fn summary(&mut self) -> serde_json::Value {
        self.ns.sort_unstable();
        self.feasible_ns.sort_unstable();
        self.iters.sort_unstable();
        let q = |v: &[u64], f: f64| -> f64 {
            if v.is_empty() {
                return 0.0;
            }
            let i = ((v.len() as f64 - 1.0) * f).round() as usize;
            v.get(i).copied().unwrap_or(0) as f64 / 1000.0
        };
        let total_ns: u64 = self.ns.iter().sum();
        let total_it: u64 = self.iters.iter().map(|&i| u64::from(i)).sum();
        json!({
            "samples": self.ns.len(),
            "p50_us": q(&self.ns, 0.5),
            "p99_us": q(&self.ns, 0.99),
            "max_us": q(&self.ns, 1.0),
            "feasible_p50_us": q(&self.feasible_ns, 0.5),
            "feasible_p99_us": q(&self.feasible_ns, 0.99),
            "feasible_max_us": q(&self.feasible_ns, 1.0),
            "mean_us": if self.ns.is_empty() { 0.0 } else { total_ns as f64 / self.ns.len() as f64 / 1000.0 },
            "iterations_p50": self.iters.get(self.iters.len() / 2).copied().unwrap_or(0),
            "iterations_histogram": iteration_histogram(&self.iters),
            "iterations_max": self.iters.last().copied().unwrap_or(0),
            "us_per_iteration": if total_it == 0 { 0.0 } else { total_ns as f64 / total_it as f64 / 1000.0 },
            "allocations": self.allocs,
            "rollouts_per_iteration": if total_it == 0 { 0.0 } else { self.rollouts as f64 / total_it as f64 },
            "backward_passes_per_iteration": if total_it == 0 { 0.0 } else { self.backward as f64 / total_it as f64 },
            "cap_percent": if self.iters.is_empty() { 0.0 } else { 100.0 * self.statuses[1] as f64 / self.iters.len() as f64 },
            "converged": self.statuses[0],
            "iteration_cap": self.statuses[1],
            "time_budget": self.statuses[2],
            "infeasible": self.statuses[3],
            "fingerprint": format!("{:016x}", self.fingerprint),
        })
    }
}

/// The feasibility test run on every solve's corridor, timed apart from the solve.
#[derive(Default)]
struct FeasSamples {
    ns: Vec<u64>,
    /// `Feasibility::certify` (what `check_lambda` runs) on the same corridor.
    certify_ns: Vec<u64>,
    /// Verdicts: feasible, infeasible (certified), undecided.
    verdicts: [u64; 3],
    /// Solves that started from the phase-1 trajectory.
    phase1: u64,
}

impl FeasSamples {
    fn push(&mut self, f: &mut Feasibility, mpc: &Mpc, ego: &State, clock: &WallClock) {
        let p = *mpc.params();
        let t0 = clock.now_ns();
        let v = f.decide(&p, mpc.corridor(), ego);
        self.ns.push(clock.now_ns() - t0);
        let t1 = clock.now_ns();
        let _ = Feasibility::certify(&p, mpc.corridor(), ego);
        self.certify_ns.push(clock.now_ns() - t1);
        let i = match v {
            Verdict::Feasible => 0,
            Verdict::Infeasible { .. } => 1,
            Verdict::Undecided => 2,
        };
        if let Some(c) = self.verdicts.get_mut(i) {
            *c += 1;
        }
        self.phase1 += u64::from(mpc.used_phase1());
    }
    fn summary(&mut self) -> serde_json::Value {
        self.ns.sort_unstable();
        self.certify_ns.sort_unstable();
        let q = |v: &[u64], f: f64| -> f64 {
            if v.is_empty() {
                return 0.0;
            }
            let i = ((v.len() as f64 - 1.0) * f).round() as usize;
            v.get(i).copied().unwrap_or(0) as f64 / 1000.0
        };
        json!({
            "p50_us": q(&self.ns, 0.5),
            "p99_us": q(&self.ns, 0.99),
            "max_us": q(&self.ns, 1.0),
            "certify_p50_us": q(&self.certify_ns, 0.5),
            "certify_p99_us": q(&self.certify_ns, 0.99),
            "certify_max_us": q(&self.certify_ns, 1.0),
            "feasible": self.verdicts[0],
            "infeasible": self.verdicts[1],
            "undecided": self.verdicts[2],
            "phase1_starts": self.phase1,
        })
    }
}

/// Solves per iteration count: 1, 2, 3, 4, 5, 6-10, 11-20, more than 20 (`ITER_BUCKETS`).
fn iteration_histogram(iters: &[u32]) -> [u64; 8] {
    let mut h = [0u64; 8];
    for &i in iters {
        let b = match i {
            0..=5 => (i as usize).saturating_sub(1),
            6..=10 => 5,
            11..=20 => 6,
            _ => 7,
        };
        if let Some(v) = h.get_mut(b) {
            *v += 1;
        }
    }
    h
}

/// Labels of [`iteration_histogram`]'s buckets.
const ITER_BUCKETS: [&str; 8] = ["1", "2", "3", "4", "5", "6-10", "11-20", ">20"];

fn cell(base: &Config, n: usize, m: usize, args: &BenchArgs) -> serde_json::Value {
    let (cold, warm) = (args.cold, args.warm);
    let mut traces = 0usize;
    let mut cfg = base.clone();
    if args.no_budget {
        cfg.solver.time_budget_us = 10_000_000;
    }
    cfg.horizon.steps = n as u32;
    cfg.horizon.step = 0.25;
    let p = Params::from_config(&cfg);
    let period = cfg.controller.period_us as f64 * 1e-6;
    // xorshift64*: the scenes (and so the fingerprints) depend on this exact sequence.
    let mut rng = Rng::xorshift64_star(0x9E37_79B9_7F4A_7C15 ^ ((n as u64) << 8) ^ m as u64);
    let mut mpc = Mpc::new(&p);
    let mut lam = vec![0i8; m];
    let clock = WallClock(Instant::now());

    let mut feas = Feasibility::new();
    let mut cf = FeasSamples::default();
    let mut wf = FeasSamples::default();
    let mut cs = Samples::default();
    for _ in 0..cold {
        let (ego, obs) = scenario(&p, &mut rng, m);
        rules_lambda(&p, &ego, &obs, &mut lam);
        mpc.reset();
        let a0 = total_allocations();
        let t0 = clock.now_ns();
        let (_, info) = mpc.step(&ego, &obs, &lam, 0.0, &clock);
        let dt = clock.now_ns() - t0;
        cs.allocs += total_allocations() - a0;
        cs.push(&info, dt, mpc.solver().stats());
        cf.push(&mut feas, &mpc, &ego, &clock);
        if traces < args.trace && info.iterations >= p.max_iterations {
            traces += 1;
            let tr = &mpc.solver().trace;
            let line: Vec<String> = tr
                .iter()
                .zip(mpc.solver().trace_ties.iter())
                .take(info.iterations as usize)
                .map(|(t, c)| {
                    let gap = (t.0 - info.cost) / info.cost.abs().max(1e-300);
                    format!("{:.0e}/{:.1e}/{c}/{gap:.0e}", t.2, t.1)
                })
                .collect();
            if std::env::var("CORRA_DIAG").is_ok() {
                diag(&p, &ego, &obs, &lam);
            }
            println!(
                "cold trace (alpha/step/tie changes/relative cost above the final): {}; final cost {:.6e}",
                line.join(" "),
                info.cost
            );
        }
    }

    let mut ws = Samples::default();
    // Warm steps where the lambda vector or the obstacle set is the same as in the previous
    // step (no new corridor topology).
    let mut steady = Samples::default();
    let (mut ego, mut obs) = scenario(&p, &mut rng, m);
    let mut prev_lam = vec![0i8; m];
    let mut changed = true;
    let warm_diag = std::env::var_os("CORRA_WARM_DIAG").is_some();
    mpc.reset();
    for step in 0..=warm {
        rules_lambda(&p, &ego, &obs, &mut lam);
        changed |= lam != prev_lam;
        prev_lam.copy_from_slice(&lam);
        let a0 = total_allocations();
        let t0 = clock.now_ns();
        let (u, info) = mpc.step(
            &ego,
            &obs,
            &lam,
            if step == 0 { 0.0 } else { period },
            &clock,
        );
        let dt = clock.now_ns() - t0;
        if step > 0 {
            ws.allocs += total_allocations() - a0;
            let st = mpc.solver().stats();
            ws.push(&info, dt, st);
            wf.push(&mut feas, &mpc, &ego, &clock);
            if !changed {
                steady.push(&info, dt, st);
            }
            if warm_diag && step % 97 == 0 {
                let tr = &mpc.solver().trace;
                let line: Vec<String> = tr
                    .iter()
                    .zip(mpc.solver().trace_ties.iter())
                    .take(info.iterations as usize)
                    .map(|(t, c)| format!("{:.0e}/{:.1e}/{c}", t.2, t.1))
                    .collect();
                println!(
                    "warm {step}: {:?} {} rollouts {:.1} us: {}",
                    info.status,
                    st.rollouts,
                    dt as f64 / 1000.0,
                    line.join(" ")
                );
            }
            if traces < args.trace && info.iterations >= p.max_iterations {
                traces += 1;
                println!(
                    "trace N = {n}, {m} obstacles, warm step {step}: {:?}, {} rollouts, final mu {:e}",
                    info.status, st.rollouts, st.final_mu
                );
                for (i, t) in mpc
                    .solver()
                    .trace
                    .iter()
                    .take(info.iterations as usize)
                    .enumerate()
                {
                    println!(
                        "  it {i:>2}: cost {:.9e} step {:.3e} alpha {:.3e} crossing {:.1e}",
                        t.0, t.1, t.2, t.3
                    );
                }
                let (ddp, corr) = mpc.solver_mut();
                let j0 = ddp.nominal_cost();
                for curv in [false, true] {
                    if ddp.relinearise_with(&p, corr, 0.0, curv) {
                        let slope = ddp.stats().predicted_slope;
                        print!(
                            "  at the returned plan (mu = 0, curvature {curv}): slope {slope:.3e}; J(eps) - J0:"
                        );
                        for e in [1.0, 0.25, 1.0 / 16.0, 1.0 / 256.0, 1.0 / 4096.0, 1e-6, 1e-8] {
                            let j = ddp.trial_cost(&p, corr, &ego, e);
                            print!(" [{e:.1e}: {:.3e} (lin {:.3e})]", j - j0, slope * e);
                        }
                        println!();
                    }
                }
                if ddp.relinearise_with(&p, corr, 0.0, false) {
                    for e in [1e-6, 2.4e-4, 1e-3, 3.9e-3] {
                        let j = ddp.trial_cost(&p, corr, &ego, e);
                        println!("   eps {e:.1e}: dJ {:.3e}", j - j0);
                        for k in 0..p.n {
                            if let Some((nt, tt, u, b, kf)) = ddp.diag_stage(k) {
                                let gap = [u[0] - b[0], b[1] - u[0], u[1] - b[2], b[3] - u[1]];
                                if nt != tt || gap.iter().any(|g| *g < 1e-3) {
                                    println!(
                                        "     k {k:>2}: tie nom {nt:?} trial {tt:?} u [{:.4}, {:.4}] gaps [{:.2e} {:.2e} {:.2e} {:.2e}] kff [{:.2e}, {:.2e}]",
                                        u[0], u[1], gap[0], gap[1], gap[2], gap[3], kf[0], kf[1]
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
        changed = false;
        let h = 0.5 * period * period;
        ego = [
            ego[0] + ego[2] * period + u[0] * h,
            ego[1] + ego[3] * period + u[1] * h,
            ego[2] + u[0] * period,
            ego[3] + u[1] * period,
        ];
        for (i, o) in obs.iter_mut().enumerate() {
            o.x += o.vx * period;
            if o.x < ego[0] - 60.0 {
                *o = place(&p, &mut rng, i as u32 + 1, ego[0] + 150.0, ego[0] + 260.0);
                changed = true;
            }
        }
    }
    json!({
        "horizon": n,
        "obstacles": m,
        "cold": cs.summary(),
        "warm": ws.summary(),
        "warm_steady": steady.summary(),
        "feasibility_cold": cf.summary(),
        "feasibility_warm": wf.summary(),
    })
}

fn diag(p: &Params, ego: &State, obs: &[Obstacle], lam: &[i8]) {
    for m in 1..=14u32 {
        let mut pm = *p;
        pm.max_iterations = m;
        let mut mpc = Mpc::new(&pm);
        let (_, info) = mpc.step(ego, obs, lam, 0.0, &controller::mpc::NoClock);
        let (d, c) = mpc.solver_mut();
        let j0 = d.nominal_cost();
        let mu = d.stats().final_mu;
        d.relinearise_with(&pm, c, mu, false);
        let mut line = format!("it {m} J0 {j0:.6e} mu {mu:.0e} st {:?}:", info.status);
        let mut a = 1.0;
        for _ in 0..8 {
            let j = d.trial_cost(&pm, c, ego, a);
            let ties = (0..pm.n)
                .filter(|&k| d.diag_stage(k).map(|s| s.0 != s.1).unwrap_or(false))
                .count();
            line.push_str(&format!(" {a}:{:+.1e}/{ties}", (j - j0) / j0));
            a *= 0.5;
        }
        println!("{line}");
    }
}

pub fn run(args: &BenchArgs) -> Result<()> {
    let base = match &args.config {
        Some(path) => Config::load(path)?,
        None => Config::default(),
    };
    let horizons = if args.horizons.is_empty() {
        vec![24, 32, 40, 48]
    } else {
        args.horizons.clone()
    };
    let counts = if args.obstacles.is_empty() {
        vec![0, 5, 7, 9]
    } else {
        args.obstacles.clone()
    };
    for &n in &horizons {
        if !(2..=shm_types::MAX_HORIZON).contains(&n) {
            anyhow::bail!("--horizons {n}: expected 2..={}", shm_types::MAX_HORIZON);
        }
    }
    for &m in &counts {
        if m > shm_types::MAX_OBSTACLES {
            anyhow::bail!(
                "--obstacles {m}: expected at most {}",
                shm_types::MAX_OBSTACLES
            );
        }
    }
    let mut cells = Vec::new();
    if !args.json {
        println!(
            "corra bench: T = 0.25 s, {} cold solves and {} warm steps (period {} us) per cell",
            args.cold, args.warm, base.controller.period_us
        );
        println!(
            "{:>3} {:>3} | {:>8} {:>8} {:>8} {:>5} {:>5} {:>7} | {:>8} {:>8} {:>8} {:>5} {:>5} {:>7} | {:>6}",
            "N",
            "obs",
            "cold p50",
            "p99",
            "max",
            "it50",
            "itmx",
            "us/it",
            "warm p50",
            "p99",
            "max",
            "it50",
            "itmx",
            "us/it",
            "allocs"
        );
    }
    for &n in &horizons {
        for &m in &counts {
            let c = cell(&base, n, m, args);
            if !args.json {
                let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
                let (cd, wm) = (&c["cold"], &c["warm"]);
                println!(
                    "{n:>3} {m:>3} | {:>8.1} {:>8.1} {:>8.1} {:>5} {:>5} {:>7.2} | {:>8.1} {:>8.1} {:>8.1} {:>5} {:>5} {:>7.2} | {:>6}",
                    f(cd, "p50_us"),
                    f(cd, "p99_us"),
                    f(cd, "max_us"),
                    cd["iterations_p50"].as_u64().unwrap_or(0),
                    cd["iterations_max"].as_u64().unwrap_or(0),
                    f(cd, "us_per_iteration"),
                    f(wm, "p50_us"),
                    f(wm, "p99_us"),
                    f(wm, "max_us"),
                    wm["iterations_p50"].as_u64().unwrap_or(0),
                    wm["iterations_max"].as_u64().unwrap_or(0),
                    f(wm, "us_per_iteration"),
                    cd["allocations"].as_u64().unwrap_or(0)
                        + wm["allocations"].as_u64().unwrap_or(0),
                );
            }
            cells.push(c);
        }
    }
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({ "step": 0.25, "cells": cells }))?
        );
    } else {
        println!(
            "times in us; targets at N = 48, 9 obstacles: warm p50 <= 20, p99 <= 100, cold p50 <= 300, <= 8 us/iteration; allocations must be 0"
        );
        if let Some(c) = cells
            .iter()
            .find(|c| c["horizon"] == 48 && c["obstacles"] == 9)
        {
            let s = |c: &serde_json::Value, k: &str| -> String {
                let v: Vec<String> = ["converged", "iteration_cap", "time_budget", "infeasible"]
                    .iter()
                    .map(|name| format!("{name} {}", c[k][name]))
                    .collect();
                v.join(", ")
            };
            println!(
                "N = 48, 9 obstacles statuses: cold: {}; warm: {}",
                s(c, "cold"),
                s(c, "warm")
            );
            println!(
                "N = 48, 9 obstacles result fingerprints (equal exactly when the solves returned the same costs, iterations and rollouts; with --no-budget independent of the machine): cold {} warm {}",
                c["cold"]["fingerprint"].as_str().unwrap_or("-"),
                c["warm"]["fingerprint"].as_str().unwrap_or("-"),
            );
            let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
            println!(
                "N = 48, 9 obstacles, solves not reported infeasible: cold p50 {:.1} p99 {:.1} max {:.1}; warm p50 {:.1} p99 {:.1} max {:.1}",
                f(&c["cold"], "feasible_p50_us"),
                f(&c["cold"], "feasible_p99_us"),
                f(&c["cold"], "feasible_max_us"),
                f(&c["warm"], "feasible_p50_us"),
                f(&c["warm"], "feasible_p99_us"),
                f(&c["warm"], "feasible_max_us"),
            );
            println!(
                "N = 48, 9 obstacles: rollouts per iteration cold {:.2} warm {:.2}, backward passes per iteration cold {:.2} warm {:.2}; at the iteration cap: cold {:.1} %, warm {:.1} %",
                f(&c["cold"], "rollouts_per_iteration"),
                f(&c["warm"], "rollouts_per_iteration"),
                f(&c["cold"], "backward_passes_per_iteration"),
                f(&c["warm"], "backward_passes_per_iteration"),
                f(&c["cold"], "cap_percent"),
                f(&c["warm"], "cap_percent"),
            );
            let hist = |k: &str| -> String {
                let h = &c[k]["iterations_histogram"];
                ITER_BUCKETS
                    .iter()
                    .enumerate()
                    .map(|(i, b)| format!("{b}: {}", h[i].as_u64().unwrap_or(0)))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            println!(
                "N = 48, 9 obstacles, solves per iteration count: cold {}; warm {}",
                hist("cold"),
                hist("warm")
            );
            let fc = |k: &str| -> String {
                let v = &c[k];
                format!(
                    "decide p50 {:.1} p99 {:.1} max {:.1} us, certify (check_lambda's test) p50 {:.1} p99 {:.1} max {:.1} us, feasible {} infeasible {} undecided {}, solves from the phase-1 start {}",
                    f(v, "p50_us"),
                    f(v, "p99_us"),
                    f(v, "max_us"),
                    f(v, "certify_p50_us"),
                    f(v, "certify_p99_us"),
                    f(v, "certify_max_us"),
                    v["feasible"],
                    v["infeasible"],
                    v["undecided"],
                    v["phase1_starts"]
                )
            };
            println!(
                "N = 48, 9 obstacles, feasibility test over every reachable speed profile (run on each solve's corridor, timed apart from it): cold {}; warm {}",
                fc("feasibility_cold"),
                fc("feasibility_warm")
            );
            let st = &c["warm_steady"];
            println!(
                "N = 48, 9 obstacles, warm steps with the same lambda and obstacles as the step before ({} steps): p50 {:.1} p99 {:.1} max {:.1}, iterations p50 {} max {}",
                st["samples"],
                f(st, "p50_us"),
                f(st, "p99_us"),
                f(st, "max_us"),
                st["iterations_p50"],
                st["iterations_max"]
            );
        }
    }
    Ok(())
}
