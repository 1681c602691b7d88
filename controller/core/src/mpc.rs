//! MPC step: warm start from the previous plan shifted by the elapsed time, solve, hand
//! back the first control and the plan.
//!
//! Warm start: the previous plan's controls are shifted by `elapsed_s` and linearly
//! interpolated when `elapsed_s` is not a multiple of T (controls past the previous plan's
//! end hold its last control); the solver then re-rolls them out from the new state,
//! clamped into the new corridor. A cold step (no previous plan, `elapsed_s <= 0`, not
//! finite, or at least a whole horizon) starts from zero controls.
//!
//! A cold solve that ends with crossed bounds is followed by the feasibility test over
//! every reachable speed profile ([`crate::feasibility`]): with a profile, the step solves
//! once more from the phase-1 trajectory ([`phase1_start`], with what is left of the time
//! budget); an infeasible status then carries the test's certificate (its stage and axis)
//! when it gave one. A warm step that ends crossed (after the solver's corridor edges) runs
//! the certificate alone ([`Feasibility::certify`]): with one it is reported infeasible at
//! the certificate's stage, without one it is solved again from the phase-1 trajectory
//! ([`Mpc::certify_warm`], default on; [`Mpc::phase1_warm`] runs the full test on every
//! such step).

#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use crate::corridor::Corridor;
use crate::ddp::Ddp;
use crate::feasibility::{Feasibility, Verdict};
use crate::ipddp::Ipddp;
use crate::problem::{Control, Obstacle, Params, State};
use shm_types::MAX_HORIZON;

/// The share of the capped plan's cost by which a converged polish's plan (warm or cold)
/// may exceed it and still replace it (`Mpc::polish_capped`).
const POLISH_COST_SLACK: f64 = 1e-6;

pub use crate::solution::{Clock, NoClock, Plan, SolveInfo, SolveStatus};

/// The shift, in stages, of a warm MPC step `elapsed_s` after a plan of `prev_n` stages:
/// None (a cold step) when there is no previous plan, when `elapsed_s` is not finite and
/// positive, or when the shift passes the whole plan.
pub fn warm_shift(prev_n: usize, elapsed_s: f64, dt: f64) -> Option<f64> {
    let warm = prev_n > 0 && elapsed_s.is_finite() && elapsed_s > 0.0;
    let shift = if warm { elapsed_s / dt } else { 0.0 };
    (warm && shift < prev_n as f64).then_some(shift)
}

/// The warm start of an MPC step: the previous plan's controls `prev[..prev_n]` shifted by
/// `elapsed_s` (linear interpolation between stages, the last control held past the end),
/// written into `out[..n]`. Zeros (a cold start) when there is no previous plan, when
/// `elapsed_s` is not finite and positive, or when the shift passes the whole plan.
pub fn shifted_warm_start(
    prev: &[Control],
    prev_n: usize,
    elapsed_s: f64,
    dt: f64,
    out: &mut [Control],
    n: usize,
) -> bool {
    let prev_n = prev_n.min(prev.len());
    let Some(shift) = warm_shift(prev_n, elapsed_s, dt) else {
        out.iter_mut().for_each(|u| *u = [0.0; 2]);
        return false;
    };
    let last = prev.get(prev_n - 1).copied().unwrap_or([0.0; 2]);
    let at = |j: usize| {
        if j < prev_n {
            prev.get(j).copied().unwrap_or(last)
        } else {
            last
        }
    };
    for (k, u) in out.iter_mut().enumerate().take(n) {
        let t = k as f64 + shift;
        let j = t.floor();
        let f = t - j;
        let j = j as usize;
        let (a, b) = (at(j), at(j + 1));
        *u = [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])];
    }
    true
}

/// The step for an ego state with a non-finite component, shared by [`Mpc::step`] and
/// [`crate::baseline::Baseline::step`]: no plan, a full brake with no lateral action,
/// reported infeasible at stage 0. None when `ego` is usable.
pub fn unusable_state(p: &Params, ego: &State) -> Option<(Control, SolveInfo)> {
    (!ego.iter().all(|v| v.is_finite())).then(|| {
        let info = SolveInfo {
            status: SolveStatus::Infeasible { stage: 0, axis: 0 },
            iterations: 0,
            cost: f64::NAN,
            solve_ns: 0,
        };
        ([p.ux_min, 0.0], info)
    })
}

/// What is left of `p`'s time budget for a step that started at `t_step` (ns).
fn budget_left(p: &Params, clock: &dyn Clock, t_step: u64) -> u64 {
    p.time_budget_ns
        .saturating_sub(clock.now_ns().saturating_sub(t_step))
}

/// Stages the cold start looks ahead for the corridor it steers into (3 s at T = 0.25).
const START_LOOKAHEAD: usize = 12;
/// The cold start's lateral law `uy = KP (y* - y) - KD vy` (critically damped, 1 rad/s)
/// and its speed law `ux = -KV (vx - vdx)`.
const START_KP: f64 = 1.0;
const START_KD: f64 = 2.0;
const START_KV: f64 = 0.5;

/// The lateral target of the start laws at stage `k`: `y` clamped into the corridor common
/// to stages `k..k + START_LOOKAHEAD` (`window(j)`: stage `j`'s lower and upper boundary at
/// the x the start expects there), or the middle of that intersection when it is empty.
fn lookahead_target(y: f64, k: usize, n: usize, window: impl Fn(usize) -> (f64, f64)) -> f64 {
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    for j in k..(k + START_LOOKAHEAD).min(n) {
        let (l, h) = window(j);
        lo = lo.max(l);
        hi = hi.min(h);
    }
    if lo <= hi {
        y.clamp(lo, hi)
    } else {
        0.5 * (lo + hi)
    }
}

/// A cold start inside the corridor, into `out[..n]`: a clamped rollout from `ego` that
/// steers smoothly towards the corridor it will meet over the next [`START_LOOKAHEAD`]
/// stages (along its current speed), instead of zero controls that drive straight into
/// the obstacles' pulses and ride their steep flanks (where the DDP's line searches fail,
/// see `docs/core.md`). False (and `out` untouched beyond what was written) when the
/// rollout meets a stage whose bounds cross: then the caller starts from zero controls,
/// as before. No allocation.
pub fn corridor_start(
    p: &Params,
    corr: &Corridor,
    ego: &State,
    out: &mut [Control],
    n: usize,
) -> bool {
    let dt = p.dt;
    let mut s = *ego;
    for (k, o) in out.iter_mut().enumerate().take(n) {
        let target = lookahead_target(s[1], k, n, |j| {
            let lat = corr.lateral(j, s[0] + s[2] * (j - k) as f64 * dt);
            (lat.lower, lat.upper)
        });
        let b = corr.bounds_value(k, &s);
        if b.crossed_axis().is_some() {
            return false;
        }
        let want = [
            -START_KV * (s[2] - p.vdx),
            START_KP * (target - s[1]) - START_KD * s[3],
        ];
        let (u, _) = b.clamp(want);
        *o = u;
        s = crate::ddp::dynamics(dt, &s, &u);
    }
    true
}

/// The phase-1 start, into `out[..n]`: the longitudinal profile `ux` of a
/// [`Verdict::Feasible`] (its states `xs`, x and vx per stage) with a lateral law that
/// steers towards the corridor of the next [`START_LOOKAHEAD`] stages along that profile
/// (as [`corridor_start`] does along the current speed), every control clamped into its
/// bounds at the state reached. With no uy box the clamp keeps `y_{k+1}` between the
/// boundaries, so the rollout crosses no bound wherever the profile keeps the corridor
/// open. False when a stage's bounds cross all the same (a uy box, or rounding at a
/// boundary): the caller keeps its own start. No allocation.
pub fn phase1_start(
    p: &Params,
    corr: &Corridor,
    ego: &State,
    ux: &[f64],
    xs: &[[f64; 2]],
    out: &mut [Control],
    n: usize,
) -> bool {
    phase1_start_with(p, corr, ego, ux, xs, &[], out, n)
}

/// [`phase1_start`] whose lateral controls are `lateral[k][1]` (clamped into the uy bounds)
/// where given, the lateral law elsewhere: a warm step keeps its shifted plan's lateral
/// motion.
#[allow(clippy::too_many_arguments)]
pub fn phase1_start_with(
    p: &Params,
    corr: &Corridor,
    ego: &State,
    ux: &[f64],
    xs: &[[f64; 2]],
    lateral: &[Control],
    out: &mut [Control],
    n: usize,
) -> bool {
    if ux.len() < n {
        return false;
    }
    let mut s = *ego;
    for k in 0..n {
        let target = lookahead_target(s[1], k, n, |j| {
            corr.boundaries(j, xs.get(j).map_or(s[0], |q| q[0]))
        });
        let b = corr.bounds_value(k, &s);
        if b.crossed_axis().is_some() {
            return false;
        }
        let uy = match lateral.get(k) {
            Some(u) if u[1].is_finite() => u[1],
            _ => START_KP * (target - s[1]) - START_KD * s[3],
        };
        let want = [ux.get(k).copied().unwrap_or(0.0), uy];
        let (u, _) = b.clamp(want);
        let Some(o) = out.get_mut(k) else {
            return false;
        };
        *o = u;
        s = crate::ddp::dynamics(p.dt, &s, &u);
    }
    true
}

/// The MPC: owns the solver workspace (allocated once in `new`) and the previous plan.
pub struct Mpc {
    /// Cold steps start from [`corridor_start`] instead of zero controls. Off by default:
    /// it cuts cold iterations ~2x on bench scenes, but in `corra experiment --runs 40`
    /// (where every minimum-risk manoeuvre makes the next step cold) it gave one collided
    /// CorrA run of 40 that zero controls do not (see `docs/core.md`). Config
    /// `solver.cold_start_from_corridor`.
    pub cold_start: bool,
    /// Warm steps start from the last solve's policy, shifted ([`Ddp::solve_shifted`]),
    /// instead of its controls replayed open loop (the controls shifted by
    /// [`shifted_warm_start`]). Off by default: it cuts warm iterations by about 40 % on
    /// the bench, but in `corra experiment` (three seeds, 120 scenes) Table I fell from
    /// 102 to 97 successes and Fig. 4 had 2 collided runs against 0 (see `docs/core.md`).
    /// Config `solver.warm_start_from_policy`.
    pub track: bool,
    params: Params,
    plan: Plan,
    corridor: Box<Corridor>,
    ddp: Ddp,
    init: Box<[Control; MAX_HORIZON]>,
    scratch: Box<Plan>,
    feas: Feasibility,
    /// The last plan's (x, vx), shifted, for [`Feasibility::decide_near`].
    guide: Box<[[f64; 2]; MAX_HORIZON]>,
    verdict: Option<Verdict>,
    phase1: bool,
    /// Whether a warm step that ends crossed is solved again from the phase-1 trajectory
    /// too (default false: only cold steps are). Measured (`docs/feasibility.md`, `corra
    /// experiment --runs 40 --seed 7`): with it on, the closed loop's minimum-risk steps
    /// fell from 2.96 % to 0.004 %, but 20.2 % of the steps stopped at the iteration cap
    /// (3.9 % before), the Fig. 4 speed deficit rose from 0.81 to 2.72 m/s and Table II's
    /// warm p99 at N = 48 from 0.67 to 4.09 ms: from a phase-1 start on the thin feasible
    /// region the solver creeps to the cap. Off, the same run gives 2.65 % minimum-risk
    /// steps, 4.2 % at the cap, 0.81 m/s and 0.64 ms.
    pub phase1_warm: bool,
    /// Whether a warm step that still ends crossed (after the corridor edges) is reported
    /// infeasible only with the certificate of [`Feasibility::certify`]: without one it
    /// is solved again from the phase-1 trajectory, as a cold step would be (default true;
    /// config `solver.certify_warm`). Measured in `docs/feasibility.md` (`corra experiment
    /// --runs 40 --seed 7`): re-solves in 0.06-0.25 % of the closed loop's steps (N = 24
    /// to 48), ~2 ms each at N = 48 without a budget.
    pub certify_warm: bool,
    /// Whether a solve that stops at the iteration cap is continued by the interior-point
    /// solver ([`crate::ipddp`]) from its plan, within what is left of the time budget;
    /// its plan replaces the capped one when it is cheaper, or when it converged and costs
    /// at most [`POLISH_COST_SLACK`] of the capped plan's cost more (default true).
    pub polish: bool,
    /// A warm step that ends crossed is solved again as a cold one (config
    /// `solver.cold_retry`).
    pub cold_retry: bool,
    /// With a uy box, a phase-1 start whose lateral law (or a warm step's shifted lateral
    /// controls) crosses the corridor takes the exact lateral path along the profile
    /// ([`Feasibility::lateral`]) instead (config `solver.lateral_phase1`). Off by
    /// default; measured in `docs/feasibility.md`.
    pub lateral_phase1: bool,
    ip: Ipddp,
    ip_plan: Box<Plan>,
}

impl Mpc {
    /// Allocates the workspace; the solvers take `params.solver` (config `[solver]`).
    pub fn new(params: &Params) -> Self {
        let ddp = Ddp::with_settings(&params.solver);
        let mut ip = Ipddp::new();
        ip.settings = params.solver.ip;
        Self {
            cold_start: params.cold_start_from_corridor,
            track: params.warm_start_from_policy,
            params: *params,
            plan: Plan::default(),
            corridor: Box::new(Corridor::new(params)),
            ddp,
            init: Box::new([[0.0; 2]; MAX_HORIZON]),
            scratch: Box::default(),
            feas: Feasibility::new(),
            guide: Box::new([[0.0; 2]; MAX_HORIZON]),
            verdict: None,
            phase1: false,
            phase1_warm: params.phase1_warm,
            certify_warm: params.certify_warm,
            polish: params.interior_point_polish,
            cold_retry: params.cold_retry,
            lateral_phase1: params.lateral_phase1,
            ip,
            ip_plan: Box::default(),
        }
    }

    /// The corridor of the last step.
    pub fn corridor(&self) -> &Corridor {
        &self.corridor
    }

    /// The feasibility test's verdict in the last step, when it ran (it runs when the
    /// solve ends with crossed bounds; see [`Mpc::step`]).
    pub fn verdict(&self) -> Option<Verdict> {
        self.verdict
    }

    /// Whether the last step's solve started from the phase-1 trajectory.
    pub fn used_phase1(&self) -> bool {
        self.phase1
    }

    /// The feasibility test and the corridor of the last step (its profile, counters).
    pub fn feasibility(&self) -> &Feasibility {
        &self.feas
    }

    /// The solver (for its counters).
    pub fn solver(&self) -> &Ddp {
        &self.ddp
    }

    /// The solver, mutable (diagnostics: [`Ddp::relinearise`], [`Ddp::trial_cost`]).
    pub fn solver_mut(&mut self) -> (&mut Ddp, &Corridor) {
        (&mut self.ddp, &self.corridor)
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    /// One MPC step from `ego`, `elapsed_s` after the previous step (0 or negative = cold).
    /// Writes the new plan (see [`Mpc::plan`]) and returns the control to apply now.
    /// Allocation-free.
    pub fn step(
        &mut self,
        ego: &State,
        obstacles: &[Obstacle],
        lambdas: &[i8],
        elapsed_s: f64,
        clock: &dyn Clock,
    ) -> (Control, SolveInfo) {
        let p = self.params;
        let t_step = clock.now_ns();
        let n = p.n.min(MAX_HORIZON);
        self.corridor
            .build_within_reach(&p, obstacles, lambdas, ego);
        // With `track` a warm step needs no shifted controls: the solver shifts its policy.
        let tracked = warm_shift(self.plan.n, elapsed_s, p.dt).filter(|_| self.track);
        let warm = tracked.is_some()
            || shifted_warm_start(
                &self.plan.controls,
                self.plan.n,
                elapsed_s,
                p.dt,
                &mut self.init[..],
                n,
            );
        if let Some(brake) = unusable_state(&p, ego) {
            self.plan.n = 0;
            return brake;
        }
        // The stop of stalled solves is for warm steps (their solves again included): a
        // cold step has no plan to fall back on and keeps the whole iteration cap.
        self.ddp.settings.stall_patience = if warm { p.solver.stall_patience } else { 0 };
        self.ddp.settings.stop_decrease = if warm { p.solver.stop_decrease } else { 0.0 };
        if !warm {
            self.ddp.next_solve_cold();
            if self.cold_start && !corridor_start(&p, &self.corridor, ego, &mut self.init[..], n) {
                self.init.iter_mut().for_each(|u| *u = [0.0; 2]);
            }
        }
        self.verdict = None;
        self.phase1 = false;
        let mut info = if let Some(shift) = tracked {
            self.ddp
                .solve_shifted(&p, &self.corridor, ego, shift, &mut self.scratch, clock)
        } else {
            self.ddp.solve(
                &p,
                &self.corridor,
                ego,
                self.init.as_slice(),
                &mut self.scratch,
                clock,
            )
        };
        // A solve that ends with crossed bounds (its start crossed the corridor and it found
        // no way out: it stops within a few iterations) is not the problem's answer: decide
        // over every reachable speed profile, and solve again from the phase-1 trajectory
        // when one keeps the corridor open.
        if matches!(info.status, SolveStatus::Infeasible { .. }) && warm && self.cold_retry {
            // The warm start crossed and the solve found no way out: solve this step cold
            // (zero controls, the phase-1 start when those cross, the polish), within what
            // is left of the time budget.
            self.plan.n = 0;
            self.params.time_budget_ns = budget_left(&p, clock, t_step);
            let (u, again) = self.step(ego, obstacles, lambdas, 0.0, clock);
            self.params.time_budget_ns = p.time_budget_ns;
            let info = SolveInfo {
                iterations: info.iterations.saturating_add(again.iterations),
                solve_ns: clock.now_ns().saturating_sub(t_step),
                ..again
            };
            return (u, info);
        }
        // A warm step that still ends crossed (after the corridor edges): the certificate
        // alone first (`Feasibility::certify`, a few us); only a step without one is
        // solved again from the phase-1 trajectory.
        let mut uncertified = false;
        if matches!(info.status, SolveStatus::Infeasible { .. })
            && warm
            && self.certify_warm
            && !self.phase1_warm
        {
            if let Some((stage, axis)) = Feasibility::certify(&p, &self.corridor, ego) {
                self.verdict = Some(Verdict::Infeasible { stage, axis });
                info.status = SolveStatus::Infeasible { stage, axis };
            } else {
                uncertified = true;
            }
        }
        if matches!(info.status, SolveStatus::Infeasible { .. })
            && (!warm || self.phase1_warm || uncertified)
        {
            let shift = warm_shift(self.plan.n, elapsed_s, p.dt).filter(|_| warm);
            if self.try_phase1(&p, ego, n, shift) {
                // The second solve gets what is left of the time budget.
                let mut p2 = p;
                p2.time_budget_ns = budget_left(&p, clock, t_step);
                let again = self.ddp.solve(
                    &p2,
                    &self.corridor,
                    ego,
                    self.init.as_slice(),
                    &mut self.scratch,
                    clock,
                );
                info = SolveInfo {
                    iterations: info.iterations.saturating_add(again.iterations),
                    solve_ns: info.solve_ns.saturating_add(again.solve_ns),
                    ..again
                };
            }
            // Infeasible is reported with the certificate's stage when there is one.
            if let (SolveStatus::Infeasible { .. }, Some(Verdict::Infeasible { stage, axis })) =
                (info.status, self.verdict)
            {
                info.status = SolveStatus::Infeasible { stage, axis };
            }
        }
        if self.polish && info.status == SolveStatus::IterationCap {
            // The polish's settings per step, warm or cold:
            // - the iteration cap: the solve's in a warm step; four times it in a cold one
            //   (no plan to follow, and rare in the closed loop). Measured with `corra
            //   bench --horizons 48 --obstacles 9 --no-budget`: cold solves at the cap
            //   4.0 % with the solve's cap, 1.0 % with four times it;
            // - the KKT tolerance: `polish_warm_tol` (1e-6) in a warm step, `ip.tol` (1e-8)
            //   in a cold one. Measured with `corra experiment --runs 40 --seed 7 --ego
            //   point_mass --threads 1`: warm steps at the cap at N = 24 / 48 0.65 / 0.24 %
            //   with 1e-8, 0.03 / 0.05 % with 1e-6;
            // - the barrier: by probing in a warm step (`polish_warm_probing`), by
            //   `ip.probing` (levels by default) in a cold one (`docs/core.md`,
            //   interior-point polish).
            let ip = &mut self.ip.settings;
            (ip.max_iterations, ip.tol, ip.probing) = if warm {
                (
                    p.max_iterations,
                    p.solver.polish_warm_tol,
                    p.solver.polish_warm_probing,
                )
            } else {
                (
                    p.max_iterations.saturating_mul(4),
                    p.solver.ip.tol,
                    p.solver.ip.probing,
                )
            };
            self.polish_capped(&p, ego, n, clock, t_step, &mut info);
        }
        std::mem::swap(&mut self.plan, &mut *self.scratch);
        let u0 = self.plan.controls.first().copied().unwrap_or([0.0; 2]);
        (u0, info)
    }

    /// Continues a capped solve (its plan in `scratch`) with the interior-point solver,
    /// within what is left of the time budget since `t_step`; a plan that crosses no bound
    /// and is cheaper (or converged and within [`POLISH_COST_SLACK`] of the capped plan's
    /// cost) replaces the capped one, and `Converged` is reported when the interior-point
    /// solve converged.
    fn polish_capped(
        &mut self,
        p: &Params,
        ego: &State,
        n: usize,
        clock: &dyn Clock,
        t_step: u64,
        info: &mut SolveInfo,
    ) {
        let left = budget_left(p, clock, t_step);
        let start = self.scratch.controls.get(..n).unwrap_or(&[]);
        let r = self.ip.solve(
            p,
            &self.corridor,
            ego,
            start,
            &mut self.ip_plan,
            clock,
            left,
        );
        info.iterations = info.iterations.saturating_add(r.iterations);
        info.solve_ns = clock.now_ns().saturating_sub(t_step);
        // A converged polish ends about `mu / z` inside its active bounds, so its cost may
        // lie a hair above that of the capped plan, which rides them. Counted with a
        // diagnostic print (not kept) in a variant whose warm DDP stopped after 3
        // iterations (`corra experiment --runs 40 --seed 7 --ego point_mass`): 2105
        // converged polishes were above the capped plan's cost, by 3.7e-9 of it at the
        // median and 3.4e-8 at p90. Such a plan is the answer to the tolerance and
        // replaces the capped one within `POLISH_COST_SLACK` of its cost.
        let slack = if r.converged {
            POLISH_COST_SLACK * info.cost.abs()
        } else {
            0.0
        };
        if r.started && r.crossed.is_none() && r.cost.is_finite() && r.cost <= info.cost + slack {
            std::mem::swap(&mut self.scratch, &mut self.ip_plan);
            info.cost = r.cost;
            if r.converged {
                info.status = SolveStatus::Converged;
            }
        }
    }

    /// Runs the feasibility test (into `verdict`) and, when it finds a profile, writes the
    /// phase-1 start into `init` (cold solve: no sweeps, no pins). True when it did.
    fn try_phase1(&mut self, p: &Params, ego: &State, n: usize, shift: Option<f64>) -> bool {
        // A warm step keeps the profile near the last plan's, shifted (its states
        // interpolated at k + shift, the last one held), written into `guide`.
        let mut m = 0;
        if let Some(shift) = shift {
            let last = self.plan.n;
            for (k, g) in self.guide.iter_mut().enumerate().take(n) {
                let tk = k as f64 + shift;
                let j = (tk.floor() as usize).min(last);
                let f = (tk - tk.floor()).min(1.0);
                let (Some(a), Some(b)) = (
                    self.plan.states.get(j),
                    self.plan.states.get((j + 1).min(last)),
                ) else {
                    break;
                };
                let f = if j >= last { 0.0 } else { f };
                *g = [a[0] + f * (b[0] - a[0]), a[2] + f * (b[2] - a[2])];
                m = k + 1;
            }
        }
        if m == 0 {
            // A cold step keeps the profile near the speed law of `corridor_start` (towards
            // the desired speed within the ux bounds), the longitudinal plan the cost
            // prefers when no obstacle is in the way. Measured against the constant-speed
            // reference of `Feasibility::decide`: the reference set's 5 phase-1 problems
            // all converge, 62-90 % below IPOPT's cost where that one had reached a local
            // optimum 2.5x IPOPT's; `corra experiment --runs 40 --seed 7`: Fig. 4 deficit
            // 0.93 -> 0.79 m/s, minimum-risk 3.08 -> 2.88 %, 0 collided runs.
            let (mut x, mut v) = (ego[0], ego[2]);
            for g in self.guide.iter_mut().take(n) {
                *g = [x, v];
                let lo = (-v / p.dt).max(p.ux_min);
                let u = (-START_KV * (v - p.vdx)).max(lo).min(p.ux_max);
                x += v * p.dt + 0.5 * u * p.dt * p.dt;
                v += u * p.dt;
                m += 1;
            }
        }
        let guide = self.guide.get(..m).unwrap_or(&[]);
        let v = self.feas.decide_near(p, &self.corridor, ego, guide);
        self.verdict = Some(v);
        // Written into the scratch plan's controls first (the solve overwrites them): a
        // failed phase 1 leaves the caller's start as it was.
        let lateral = if m > 0 {
            self.init.get(..n).unwrap_or(&[])
        } else {
            &[]
        };
        let mut started = v == Verdict::Feasible
            && phase1_start_with(
                p,
                &self.corridor,
                ego,
                self.feas.profile(),
                self.feas.profile_states(),
                lateral,
                &mut self.scratch.controls[..],
                n,
            );
        // With a uy box the lateral law (or the shifted plan's lateral controls) may not
        // reach the corridor in time along the profile: the exact lateral reachable sets
        // along it give controls that do whenever any does.
        let boxed = p.uy_min > f64::NEG_INFINITY || p.uy_max < f64::INFINITY;
        if self.lateral_phase1
            && v == Verdict::Feasible
            && !started
            && boxed
            && self.feas.lateral(p, &self.corridor, ego).is_ok()
        {
            started = phase1_start_with(
                p,
                &self.corridor,
                ego,
                self.feas.profile(),
                self.feas.profile_states(),
                self.feas.lateral_controls(),
                &mut self.scratch.controls[..],
                n,
            );
        }
        if started {
            self.init.copy_from_slice(&self.scratch.controls);
            self.phase1 = true;
            self.ddp.next_solve_cold();
            return true;
        }
        false
    }

    /// The plan of the last step.
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// Makes `plan` the last step's plan again (the next warm step starts from it), after
    /// a step on another vector that is not used.
    pub fn restore(&mut self, plan: &Plan) {
        self.plan = *plan;
    }

    /// Forget the previous plan (next step is a cold solve).
    pub fn reset(&mut self) {
        self.plan.n = 0;
    }
}
