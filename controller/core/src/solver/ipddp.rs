//! Primal-dual interior-point DDP for the CorrA problem (Pavlov, Shames and Manzie,
//! "Interior point differential dynamic programming", IEEE TCST 2021, the variant with
//! slacks that starts from any control sequence).
//!
//! Every stage has the four constraints `c(s, u) <= 0` of `docs/ocp.md`:
//! `ux - ux_max`, `max(-vx/T, ux_min) - ux`, `uy - uy_hi(s)`, `uy_lo(s) - uy`, written
//! `c + y = 0` with slacks `y > 0` and duals `z > 0`. One iteration:
//! - backward pass: the Q-function expansion of the Lagrangian about the nominal, the
//!   perturbed KKT conditions (`z y = mu`) eliminated per stage into a 2x2 system
//!   (`Q_uu + c_u' diag(z / y) c_u`), the affine laws of `u`, `y` and `z`, and the value
//!   function propagated through them; `Q_uu` regularised by `reg I` when it is not
//!   positive definite;
//! - forward pass: the laws from `s_0` with step `alpha` (halving from the longest step
//!   the fraction-to-boundary rule allows along the linear model), that rule on `y` and
//!   `z`, and a filter on (primal infeasibility `sum |c + y|`, barrier
//!   cost `J - mu sum ln y`);
//! - barrier update with `IpSettings::probing` (set by the MPC for warm steps,
//!   `SolverSettings::polish_warm_probing`; off by default here): at every iteration from the
//!   affine-scaling step (Mehrotra's probing): `mu = sigma mu_c`, `mu_c` the mean
//!   complementarity, `sigma = (mu_aff / mu_c)^3` with `mu_aff` the mean complementarity
//!   after the longest step to the boundary along the `mu = 0` step, at most the last
//!   `mu` and at least `tol / 10`. The backward pass is affine in `mu` (only the linear
//!   terms of the perturbed complementarity hold it), so one pass gives the feedforward
//!   for any `mu`. Without probing: once the KKT error of the barrier problem is below
//!   `IpSettings::barrier_drop` times `mu` (10, IPOPT's `kappa_eps`), `mu` falls to
//!   `max(tol / 10, min(0.2 mu, mu^1.5))`.
//!
//! Converged: `mu` and the KKT error (stationarity in `u`, `|c + y|`, `|z y - mu|`, each
//! the largest over the stages) at most the tolerance. The iterates are not feasible
//! until then (the slacks absorb the violation); the plan written at the end is the
//! clamped rollout of the last controls, feasible wherever the bounds do not cross.
//!
//! Why: the active-set DDP of [`crate::ddp`] changes its active set a stage at a time
//! and creeps on the thin feasible regions of crowded corridors; the barrier moves every
//! constraint's multiplier at once and follows the central path to the optimum.
//!
//! Workspace: nominal and trial trajectories, duals, slacks, gains and bounds for
//! [`MAX_HORIZON`] stages, boxed in [`Ipddp::new`]; `solve` does not allocate.

// Indexing is allowed here only for nalgebra's fixed-size vectors and matrices, with
// constant indices or the control axis of `CU` (0 or 1), all within their static
// dimensions; the workspace arrays are read with `get`.
#![deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use super::ddp::{dynamics, stage_cost, terminal_cost};
use crate::corridor::{Corridor, StageBounds};
use crate::problem::{Control, Params, State};
use crate::solution::{Clock, Plan};
use nalgebra::{Matrix2x4, Matrix4, Matrix4x2, Vector2, Vector4};
use shm_types::MAX_HORIZON;

pub use super::settings::IpSettings;

/// Constraints per stage.
const NC: usize = 4;
/// Filter margins (IPOPT's gamma_theta, gamma_phi).
const GAMMA_THETA: f64 = 1e-5;
const GAMMA_PHI: f64 = 1e-5;
/// Filter entries kept (the oldest is dropped when full).
const FILTER_LEN: usize = 32;
/// Fraction to the boundary: a step keeps every slack and dual above `1 - TAU` of its
/// value.
const TAU: f64 = 0.99;
/// Smallest line-search step.
const MIN_ALPHA: f64 = 1.0 / 1048576.0;

/// What a solve reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IpInfo {
    pub converged: bool,
    pub iterations: u32,
    pub rollouts: u32,
    /// Cost of the clamped plan written out.
    pub cost: f64,
    /// Final barrier parameter and KKT error.
    pub mu: f64,
    pub kkt: f64,
    /// The first stage whose bounds cross along the plan, if any.
    pub crossed: Option<usize>,
    /// False when the feasible variant found its start not strictly feasible (nothing
    /// was solved; the plan is the start clamped).
    pub started: bool,
}

#[derive(Clone)]
struct Traj {
    xs: [State; MAX_HORIZON + 1],
    us: [Control; MAX_HORIZON],
    ys: [[f64; NC]; MAX_HORIZON],
    zs: [[f64; NC]; MAX_HORIZON],
    bnd: [StageBounds; MAX_HORIZON],
    cost: f64,
    /// sum ln y
    log_y: f64,
    /// sum |c + y|
    theta: f64,
}

impl Default for Traj {
    fn default() -> Self {
        Self {
            xs: [[0.0; 4]; MAX_HORIZON + 1],
            us: [[0.0; 2]; MAX_HORIZON],
            ys: [[1.0; NC]; MAX_HORIZON],
            zs: [[1.0; NC]; MAX_HORIZON],
            bnd: [StageBounds::default(); MAX_HORIZON],
            cost: 0.0,
            log_y: 0.0,
            theta: 0.0,
        }
    }
}

/// The constraint values of one stage, their control rows (each a unit vector, as
/// `(axis, sign)`), their state gradients and their second x-derivatives.
struct Cons {
    c: [f64; NC],
    cx: [[f64; 4]; NC],
    cxx: [f64; NC],
}

/// Control axis and sign of each constraint's `u` gradient.
const CU: [(usize, f64); NC] = [(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)];

#[inline]
fn cons(b: &StageBounds, u: &Control) -> Cons {
    let neg = |g: [f64; 4]| g.map(|v| -v);
    Cons {
        c: [
            u[0] - b.hi[0],
            b.lo[0] - u[0],
            u[1] - b.hi[1],
            b.lo[1] - u[1],
        ],
        cx: [neg(b.d_hi[0]), b.d_lo[0], neg(b.d_hi[1]), b.d_lo[1]],
        cxx: [-b.dd_hi_x[0], b.dd_lo_x[0], -b.dd_hi_x[1], b.dd_lo_x[1]],
    }
}

/// One constraint's slack and dual after a step `alpha` whose state deviation at the
/// stage is `dx` (the laws of the backward pass, linearised at the nominal): `y + dy`
/// with `dy = alpha (-r_p - c_u k) - c_u K dx - c_x dx`, and `z + alpha kz + Kz dx` with
/// `kz = -(r_d + z ky) / y`, `Kz = -z Ky / y`. `kf` and `kbdx` are the control axis's
/// feedforward and `K dx`.
#[allow(clippy::too_many_arguments)]
#[inline]
fn slack_dual(
    c: f64,
    cx: &[f64; 4],
    y: f64,
    z: f64,
    sg: f64,
    kf: f64,
    kbdx: f64,
    dx: &Vector4<f64>,
    alpha: f64,
    mu: f64,
) -> (f64, f64) {
    let rp = c + y;
    let cdx = cx[0] * dx[0] + cx[1] * dx[1] + cx[2] * dx[2] + cx[3] * dx[3];
    let cuk = sg * kf;
    let cukdx = sg * kbdx;
    let yv = y + (alpha * (-rp - cuk) - cukdx - cdx);
    let rd = z * y - mu;
    let ky = -rp - cuk;
    let zv = z + alpha * (-(rd + z * ky) / y) + z * (cukdx + cdx) / y;
    (yv, zv)
}

/// What a forward pass reads of stage `k`: the nominal's control, slacks, duals and
/// bounds, and the backward pass's gains (the feedforward at barrier `mu`, `k0 + mu k1`).
type StageLaw<'a> = (
    &'a Control,
    &'a [f64; NC],
    &'a [f64; NC],
    &'a StageBounds,
    Vector2<f64>,
    &'a Matrix2x4<f64>,
);

/// The feedforward's parts and the feedback gains of the last backward pass.
struct Gains<'a> {
    kff0: &'a [Vector2<f64>],
    kff1: &'a [Vector2<f64>],
    kfb: &'a [Matrix2x4<f64>],
}

#[inline]
fn stage_law<'a>(nom: &'a Traj, g: &Gains<'a>, mu: f64, k: usize) -> Option<StageLaw<'a>> {
    Some((
        nom.us.get(k)?,
        nom.ys.get(k)?,
        nom.zs.get(k)?,
        nom.bnd.get(k)?,
        g.kff0.get(k)? + g.kff1.get(k)? * mu,
        g.kfb.get(k)?,
    ))
}

/// The interior-point solver and its workspace.
pub struct Ipddp {
    pub settings: IpSettings,
    /// Prints one line per iteration to stderr (diagnostics).
    pub trace: bool,
    err_comp: f64,
    nom: Box<Traj>,
    trial: Box<Traj>,
    /// The feedforward's parts: `k(mu) = k0 + mu k1` (the backward pass is affine in `mu`).
    kff0: Box<[Vector2<f64>; MAX_HORIZON]>,
    kff1: Box<[Vector2<f64>; MAX_HORIZON]>,
    /// `dv1(mu) = dv[0] + mu dv[1] + mu^2 dv[2]`.
    dv: [f64; 3],
    kfb: Box<[Matrix2x4<f64>; MAX_HORIZON]>,
    filter: [(f64, f64); FILTER_LEN],
    filter_n: usize,
    filter_next: usize,
}

impl Default for Ipddp {
    fn default() -> Self {
        Self::new()
    }
}

impl Ipddp {
    /// Allocates the workspace.
    pub fn new() -> Self {
        Self {
            settings: IpSettings::default(),
            trace: false,
            err_comp: 0.0,
            nom: Box::default(),
            trial: Box::default(),
            kff0: Box::new([Vector2::zeros(); MAX_HORIZON]),
            kff1: Box::new([Vector2::zeros(); MAX_HORIZON]),
            dv: [0.0; 3],
            kfb: Box::new([Matrix2x4::zeros(); MAX_HORIZON]),
            filter: [(0.0, 0.0); FILTER_LEN],
            filter_n: 0,
            filter_next: 0,
        }
    }

    fn filter_reset(&mut self) {
        self.filter_n = 0;
        self.filter_next = 0;
    }

    fn filter_accepts(&self, theta: f64, phi: f64) -> bool {
        self.filter
            .iter()
            .take(self.filter_n)
            .all(|&(t, f)| theta <= (1.0 - GAMMA_THETA) * t || phi <= f - GAMMA_PHI * t)
    }

    fn filter_add(&mut self, theta: f64, phi: f64) {
        if let Some(e) = self.filter.get_mut(self.filter_next) {
            *e = (theta, phi);
        }
        self.filter_next = (self.filter_next + 1) % FILTER_LEN;
        self.filter_n = (self.filter_n + 1).min(FILTER_LEN);
    }

    /// Solves from `x0` starting from the controls `init` (missing ones are 0, replayed
    /// open loop) and writes the clamped plan into `out`, stopping before an iteration
    /// that would take the solve past `budget_ns` on `clock` (predicted from the mean
    /// iteration time so far; the feasible variant's iterate is feasible whenever it
    /// stops). Allocation-free.
    #[allow(clippy::too_many_arguments)]
    pub fn solve(
        &mut self,
        p: &Params,
        corr: &Corridor,
        x0: &State,
        init: &[Control],
        out: &mut Plan,
        clock: &dyn Clock,
        budget_ns: u64,
    ) -> IpInfo {
        let t0 = clock.now_ns();
        let n = p.n.min(MAX_HORIZON).min(corr.stages());
        let st = self.settings;
        let mut mu = st.mu0;
        // The start, strictly inside the bounds in the feasible variant: the controls
        // are kept `interior` of each bound's width inside, then a thousandth of that,
        // then a millionth (the last two move x by far less than a corridor's margin).
        let mut started = false;
        for shrink in [1.0, 1e-3, 1e-6] {
            if self.start(p, corr, x0, init, n, mu, st.interior * shrink) {
                started = true;
                break;
            }
            if !st.feasible {
                break;
            }
        }
        if !started {
            return self.finish(p, corr, x0, n, out, 0, 1, false, mu, f64::INFINITY, false);
        }
        self.filter_reset();
        let mut reg = 0.0f64;
        let mut iterations = 0u32;
        let mut rollouts = 1u32;
        let mut converged = false;
        let mut kkt = f64::INFINITY;
        while iterations < st.max_iterations {
            if iterations > 0 {
                let elapsed = clock.now_ns().saturating_sub(t0);
                let per_it = elapsed / u64::from(iterations);
                if elapsed.saturating_add(per_it) > budget_ns {
                    break;
                }
            }
            // Backward pass, raising the regularisation until every Q_uu is positive
            // definite.
            let (ok, err, mut dv1, _dv2) = loop {
                let r = self.backward(p, n, mu, reg);
                if r.0 {
                    break r;
                }
                reg = if reg == 0.0 { 1e-6 } else { reg * 10.0 };
                if reg > 1e12 {
                    break r;
                }
            };
            iterations += 1;
            if !ok {
                break;
            }
            kkt = err;
            // Converged: the KKT error at the tolerance, or (at the final barrier, with no
            // regularisation) a Newton step that predicts no change of the barrier cost
            // beyond its rounding.
            let stalled = reg == 0.0
                && err <= st.tol.sqrt()
                && dv1.abs() <= 1e-14 * (1.0 + self.nom.cost.abs());
            if mu <= st.tol && (err <= st.tol || stalled) {
                converged = true;
                break;
            }
            if st.probing && st.feasible {
                // The barrier from the affine-scaling step (Mehrotra's probing, as in
                // IPOPT's adaptive `mu`): the step at `mu = 0` along the linear model, the
                // mean complementarity `mu_aff` after the longest step to the boundary
                // along it, and `mu = sigma mu_c` with `sigma = (mu_aff / mu_c)^3`, `mu_c`
                // the mean complementarity now; never above the last `mu`, never below
                // `tol / 10`. The backward pass is affine in `mu`, so both steps come from
                // the one pass above (its feedforward `k0 + mu k1`, read at each `mu`).
                let (mu_c, mu_aff) = self.affine_mu(p, n);
                let sigma = if mu_c > 0.0 {
                    (mu_aff / mu_c).clamp(0.0, 1.0).powi(3)
                } else {
                    0.0
                };
                mu = (st.tol / 10.0).max(sigma * mu_c).min(mu);
                dv1 = self.dv1(mu);
            } else if (err <= st.barrier_drop * mu || stalled) && mu > st.tol / 10.0 {
                mu = (st.tol / 10.0).max((0.2 * mu).min(mu.powf(1.5)));
                self.filter_reset();
                continue;
            }
            // Forward pass.
            let phi0 = self.nom.cost - mu * self.nom.log_y;
            let theta0 = self.nom.theta;
            // The search starts at the longest step the fraction-to-boundary rule allows
            // along the linear model (IPOPT's `alpha_max`): exact for the duals and the
            // `ux` constraints, first order for the corridor's.
            let mut alpha = self.max_step(p, n, mu);
            let mut accepted = false;
            while alpha >= MIN_ALPHA {
                rollouts += 1;
                if self.forward(p, corr, n, x0, alpha, mu) {
                    let t = &*self.trial;
                    let phi = t.cost - mu * t.log_y;
                    let theta = t.theta;
                    let ok = if st.feasible {
                        // Armijo, relaxed by the rounding of phi (IPOPT's 10 eps |phi|).
                        phi <= phi0 + 1e-4 * alpha * dv1.min(0.0) + 10.0 * f64::EPSILON * phi0.abs()
                    } else {
                        let armijo_ok = theta0 > 1e-9 || phi <= phi0 + 1e-4 * alpha * dv1.min(0.0);
                        self.filter_accepts(theta, phi)
                            && (theta <= (1.0 - GAMMA_THETA) * theta0
                                || phi <= phi0 - GAMMA_PHI * theta0)
                            && armijo_ok
                    };
                    if ok {
                        accepted = true;
                        self.filter_add(theta, phi);
                        break;
                    }
                }
                alpha *= 0.5;
            }
            if self.trace {
                eprintln!(
                    "it {iterations} mu {mu:.1e} err {err:.2e} comp {:.2e} reg {reg:.0e} alpha {} theta {:.2e} phi {:.6e} dv1 {dv1:.2e}",
                    self.err_comp,
                    if accepted { alpha } else { 0.0 },
                    if accepted { self.trial.theta } else { theta0 },
                    if accepted {
                        self.trial.cost - mu * self.trial.log_y
                    } else {
                        phi0
                    },
                );
            }
            if accepted {
                std::mem::swap(&mut self.nom, &mut self.trial);
                // The trial wrote the bounds' values only (`forward`).
                corr.complete_rollout(&self.nom.xs, &mut self.nom.bnd, n);
                reg = if reg <= 1e-6 { 0.0 } else { reg / 10.0 };
            } else {
                reg = if reg == 0.0 { 1e-4 } else { reg * 10.0 };
                if reg > 1e12 {
                    break;
                }
            }
        }
        self.finish(
            p, corr, x0, n, out, iterations, rollouts, converged, mu, kkt, true,
        )
    }

    /// The start into the nominal: `init` rolled out (clamped `interior` inside the
    /// bounds in the feasible variant), slacks at `max(-c, y_min)`, duals `mu / y`. False
    /// when the feasible variant's start is not strictly feasible.
    #[allow(clippy::too_many_arguments)]
    fn start(
        &mut self,
        p: &Params,
        corr: &Corridor,
        x0: &State,
        init: &[Control],
        n: usize,
        mu: f64,
        interior: f64,
    ) -> bool {
        let st = self.settings;
        // The start: the open-loop rollout, slacks at max(-c, y_min), duals on the
        // central path.
        {
            let t = &mut *self.nom;
            let (xs, us) = (&mut t.xs, &mut t.us);
            if let Some(x) = xs.first_mut() {
                *x = *x0;
            }
            for k in 0..n {
                let mut u = init.get(k).copied().unwrap_or([0.0; 2]);
                let s = xs.get(k).copied().unwrap_or(*x0);
                if st.feasible {
                    // Strictly inside: each control at least `interior` of its bounds'
                    // width from either bound.
                    let b = corr.bounds_value(k, &s);
                    for (ax, v) in u.iter_mut().enumerate() {
                        let (lo, hi) = (
                            b.lo.get(ax).copied().unwrap_or(0.0),
                            b.hi.get(ax).copied().unwrap_or(0.0),
                        );
                        let d = interior * (hi - lo);
                        *v = v.max(lo + d).min(hi - d);
                    }
                }
                if let Some(uk) = us.get_mut(k) {
                    *uk = u;
                }
                if let Some(nx) = xs.get_mut(k + 1) {
                    *nx = dynamics(p.dt, &s, &u);
                }
            }
            for k in 0..n {
                let s = t.xs.get(k).copied().unwrap_or(*x0);
                let u = t.us.get(k).copied().unwrap_or([0.0; 2]);
                let b = corr.bounds(k, &s);
                let cs = cons(&b, &u);
                if let (Some(y), Some(z), Some(bk)) =
                    (t.ys.get_mut(k), t.zs.get_mut(k), t.bnd.get_mut(k))
                {
                    for j in 0..NC {
                        let cj = cs.c.get(j).copied().unwrap_or(0.0);
                        let yj = (-cj).max(st.y_min);
                        if let (Some(yv), Some(zv)) = (y.get_mut(j), z.get_mut(j)) {
                            *yv = yj;
                            *zv = mu / yj;
                        }
                    }
                    *bk = b;
                }
            }
            Self::measure(p, n, t, st.feasible)
        }
    }

    /// Writes the plan (the last controls replayed with the clamp) and the report.
    #[allow(clippy::too_many_arguments)]
    fn finish(
        &self,
        p: &Params,
        corr: &Corridor,
        x0: &State,
        n: usize,
        out: &mut Plan,
        iterations: u32,
        rollouts: u32,
        converged: bool,
        mu: f64,
        kkt: f64,
        started: bool,
    ) -> IpInfo {
        let mut s = *x0;
        let mut cost = 0.0;
        let mut crossed = None;
        out.n = n;
        if let Some(x) = out.states.first_mut() {
            *x = s;
        }
        for k in 0..n {
            let b = corr.bounds_value(k, &s);
            if crossed.is_none() && b.crossed_axis().is_some() {
                crossed = Some(k);
            }
            let u0 = self.nom.us.get(k).copied().unwrap_or([0.0; 2]);
            let (u, _) = b.clamp(u0);
            cost += stage_cost(p, &s, &u);
            if let Some(o) = out.controls.get_mut(k) {
                *o = u;
            }
            if let Some(o) = out.bounds.get_mut(k) {
                *o = [b.lo[0], b.hi[0], b.lo[1], b.hi[1]];
            }
            s = dynamics(p.dt, &s, &u);
            if let Some(o) = out.states.get_mut(k + 1) {
                *o = s;
            }
        }
        cost += terminal_cost(p, &s);
        IpInfo {
            converged,
            iterations,
            rollouts,
            cost,
            mu,
            kkt,
            crossed,
            started,
        }
    }

    /// Cost, `sum ln y` and `sum |c + y|` of `t` (its bounds already evaluated). With
    /// `feasible` the slacks are set to `-c`; false when some `c >= 0` then.
    fn measure(p: &Params, n: usize, t: &mut Traj, feasible: bool) -> bool {
        let mut cost = 0.0;
        let mut log_y = 0.0;
        let mut theta = 0.0;
        let mut ok = true;
        for k in 0..n {
            let (Some(s), Some(u), Some(b), Some(y)) =
                (t.xs.get(k), t.us.get(k), t.bnd.get(k), t.ys.get_mut(k))
            else {
                continue;
            };
            cost += stage_cost(p, s, u);
            let cs = cons(b, u);
            for (cj, yj) in cs.c.iter().zip(y.iter_mut()) {
                if feasible {
                    *yj = -cj;
                    ok &= *yj > 0.0;
                }
                log_y += yj.ln();
                theta += (cj + *yj).abs();
            }
        }
        if let Some(s) = t.xs.get(n) {
            cost += terminal_cost(p, s);
        }
        t.cost = cost;
        t.log_y = log_y;
        t.theta = theta;
        ok
    }

    /// One backward pass. Returns (every Q_uu positive definite, KKT error, the linear and
    /// quadratic terms of the expected change of the barrier cost along the step).
    fn backward(&mut self, p: &Params, n: usize, mu: f64, reg: f64) -> (bool, f64, f64, f64) {
        let dt = p.dt;
        let h = 0.5 * dt * dt;
        let a = Matrix4::new(
            1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        );
        let bm = Matrix4x2::new(h, 0.0, 0.0, h, dt, 0.0, 0.0, dt);
        let t = &*self.nom;
        let xn = t.xs.get(n).copied().unwrap_or([0.0; 4]);
        // The value function's gradient in two parts, `V_x = V_x0 + mu V_x1`: `mu` enters
        // the pass only through the perturbed complementarity's `mu / y` terms of the
        // linear coefficients; the quadratic ones and so the feedback gains do not depend
        // on it.
        let mut vx0 = Vector4::new(
            0.0,
            0.0,
            p.w_terminal_vx * (xn[2] - p.vdx),
            p.w_terminal_vy * (xn[3] - p.vdy),
        );
        let mut vx1 = Vector4::zeros();
        let mut vxx =
            Matrix4::from_diagonal(&Vector4::new(0.0, 0.0, p.w_terminal_vx, p.w_terminal_vy));
        let mut err = 0.0f64;
        self.err_comp = 0.0;
        let mut dv = [0.0f64; 3];
        let mut dv2 = 0.0;
        for k in (0..n).rev() {
            let (Some(s), Some(u), Some(b), Some(y), Some(z)) = (
                t.xs.get(k),
                t.us.get(k),
                t.bnd.get(k),
                t.ys.get(k),
                t.zs.get(k),
            ) else {
                return (false, err, 0.0, dv2);
            };
            let cs = cons(b, u);
            let lx = Vector4::new(0.0, 0.0, p.w_vx * (s[2] - p.vdx), p.w_vy * (s[3] - p.vdy));
            let lu = Vector2::new(p.w_ux * u[0], p.w_uy * u[1]);
            let mut qx0 = lx + a.transpose() * vx0;
            let mut qu0 = lu + bm.transpose() * vx0;
            let mut qx1 = a.transpose() * vx1;
            let mut qu1 = bm.transpose() * vx1;
            let vxx_a = vxx * a;
            let mut qxx = a.transpose() * vxx_a;
            qxx[(2, 2)] += p.w_vx;
            qxx[(3, 3)] += p.w_vy;
            let mut quu = bm.transpose() * vxx * bm;
            quu[(0, 0)] += p.w_ux;
            quu[(1, 1)] += p.w_uy;
            let mut qux = bm.transpose() * vxx_a;
            // The Lagrangian's gradient (for the KKT error) and the constraints' terms.
            let mut lag_u = lu + bm.transpose() * (vx0 + vx1 * mu);
            for j in 0..NC {
                let (Some(&cj), Some(cxj), Some(&cxxj), Some(&yj), Some(&zj), Some(&(ax, sg))) = (
                    cs.c.get(j),
                    cs.cx.get(j),
                    cs.cxx.get(j),
                    y.get(j),
                    z.get(j),
                    CU.get(j),
                ) else {
                    continue;
                };
                let cxv = Vector4::new(cxj[0], cxj[1], cxj[2], cxj[3]);
                lag_u[ax] += sg * zj;
                qx0 += cxv * zj;
                qu0[ax] += sg * zj;
                qxx[(0, 0)] += zj * cxxj;
                let rp = cj + yj;
                let rd = zj * yj - mu;
                err = err.max(rp.abs()).max(rd.abs());
                self.err_comp = self.err_comp.max(rd.abs());
                let sigma = zj / yj;
                // rhat = (z rp - (z y - mu)) / y, in its parts.
                let rhat0 = (zj * rp - zj * yj) / yj;
                let rhat1 = 1.0 / yj;
                // Q^_u += c_u' rhat, Q^_x += c_x' rhat, Q^_uu += sigma c_u c_u',
                // Q^_ux += sigma c_u c_x', Q^_xx += sigma c_x c_x'.
                qu0[ax] += sg * rhat0;
                qx0 += cxv * rhat0;
                qu1[ax] += sg * rhat1;
                qx1 += cxv * rhat1;
                quu[(ax, ax)] += sigma;
                for i in 0..4 {
                    qux[(ax, i)] += sigma * sg * cxv[i];
                }
                qxx += cxv * cxv.transpose() * sigma;
            }
            err = err.max(lag_u.amax());
            quu[(0, 0)] += reg;
            quu[(1, 1)] += reg;
            let Some(ch) = quu.cholesky() else {
                return (false, err, 0.0, dv2);
            };
            let kf0 = -ch.solve(&qu0);
            let kf1 = -ch.solve(&qu1);
            let kb = -ch.solve(&qux);
            dv[0] += kf0.dot(&qu0);
            dv[1] += kf0.dot(&qu1) + kf1.dot(&qu0);
            dv[2] += kf1.dot(&qu1);
            let kf = kf0 + kf1 * mu;
            dv2 += 0.5 * kf.dot(&(quu * kf));
            let kbt_quu = kb.transpose() * quu;
            vx0 = qx0 + kbt_quu * kf0 + kb.transpose() * qu0 + qux.transpose() * kf0;
            vx1 = qx1 + kbt_quu * kf1 + kb.transpose() * qu1 + qux.transpose() * kf1;
            let m = qxx + kbt_quu * kb + kb.transpose() * qux + qux.transpose() * kb;
            vxx = 0.5 * (m + m.transpose());
            if let (Some(k0), Some(k1), Some(kkb)) = (
                self.kff0.get_mut(k),
                self.kff1.get_mut(k),
                self.kfb.get_mut(k),
            ) {
                *k0 = kf0;
                *k1 = kf1;
                *kkb = kb;
            }
        }
        self.dv = dv;
        (true, err, self.dv1(mu), dv2)
    }

    /// The expected first-order change of the barrier cost along the last backward pass's
    /// step at barrier `mu`.
    fn dv1(&self, mu: f64) -> f64 {
        self.dv[0] + mu * (self.dv[1] + mu * self.dv[2])
    }

    /// The longest step in `(0, 1]` that keeps every slack and dual above `1 - TAU` of its
    /// nominal value along the linear model of the last backward pass: the dynamics are
    /// linear and the laws affine, so a trial's state deviation is `alpha d_k` with
    /// `d_{k+1} = A d_k + B (k_k + K_k d_k)`, and its slacks and duals move by `alpha`
    /// times the rates below (the same laws as [`Ipddp::forward`]; exact for the duals
    /// and the `ux` constraints, first order for the corridor's `uy` bounds, which the
    /// trial itself still checks). Saves the trials at 1, 1/2, ... that the rule rejects.
    fn max_step(&self, p: &Params, n: usize, mu: f64) -> f64 {
        let mut alpha = 1.0f64;
        self.model_rates(p, n, mu, |y, z, dy, dz| {
            if dy < 0.0 {
                alpha = alpha.min(TAU * y / -dy);
            }
            if dz < 0.0 {
                alpha = alpha.min(TAU * z / -dz);
            }
        });
        // A hair short of the limit, so that the trial's own test does not fail on the
        // rounding of a step that lands on it.
        if alpha < 1.0 {
            alpha * (1.0 - 1e-9)
        } else {
            alpha
        }
    }

    /// Runs the linear model of the last backward pass's laws (the feedforward at `mu`)
    /// over the stages and calls `f(y, z, dy, dz)` for every constraint: its nominal
    /// slack and dual and their rates per unit step (the state deviation is `alpha d_k`
    /// with `d_{k+1} = A d_k + B (k_k + K_k d_k)`), `mu` the barrier of the laws.
    fn model_rates(&self, p: &Params, n: usize, mu: f64, mut f: impl FnMut(f64, f64, f64, f64)) {
        let nom = &*self.nom;
        let g = Gains {
            kff0: &self.kff0[..],
            kff1: &self.kff1[..],
            kfb: &self.kfb[..],
        };
        let mut d = Vector4::zeros();
        for k in 0..n {
            let Some((ub, yb, zb, bb, kf, kb)) = stage_law(nom, &g, mu, k) else {
                break;
            };
            let du = kf + kb * d;
            let cs = cons(bb, ub);
            for j in 0..NC {
                let (Some(&cj), Some(cxj), Some(&yj), Some(&zj), Some(&(ax, sg))) =
                    (cs.c.get(j), cs.cx.get(j), yb.get(j), zb.get(j), CU.get(j))
                else {
                    continue;
                };
                // The rates per unit step: the deviation is `alpha d`.
                let kbd = (kb.row(ax) * d)[0];
                let (yv, zv) = slack_dual(cj, cxj, yj, zj, sg, kf[ax], kbd, &d, 1.0, mu);
                f(yj, zj, yv - yj, zv - zj);
            }
            d = Vector4::from(dynamics(p.dt, &d.into(), &[du[0], du[1]]));
        }
    }

    /// The mean complementarity `y z` over the stages' constraints now, and after the
    /// longest step in `(0, 1]` to the boundary (no fraction kept) along the linear model
    /// of the laws at `mu = 0` (the affine-scaling step). Two passes of
    /// [`Ipddp::model_rates`]: the step, then the complementarity at it.
    fn affine_mu(&self, p: &Params, n: usize) -> (f64, f64) {
        let mut alpha = 1.0f64;
        self.model_rates(p, n, 0.0, |y, z, dy, dz| {
            if dy < 0.0 {
                alpha = alpha.min(y / -dy);
            }
            if dz < 0.0 {
                alpha = alpha.min(z / -dz);
            }
        });
        let (mut now, mut after, mut count) = (0.0f64, 0.0f64, 0.0f64);
        self.model_rates(p, n, 0.0, |y, z, dy, dz| {
            now += y * z;
            after += (y + alpha * dy) * (z + alpha * dz);
            count += 1.0;
        });
        let count = count.max(1.0);
        (now / count, after / count)
    }

    /// One trial with step `alpha` into `self.trial`; false when the fraction-to-boundary
    /// rule fails.
    fn forward(
        &mut self,
        p: &Params,
        corr: &Corridor,
        n: usize,
        x0: &State,
        alpha: f64,
        mu: f64,
    ) -> bool {
        let feasible = self.settings.feasible;
        let nom = &*self.nom;
        let g = Gains {
            kff0: &self.kff0[..],
            kff1: &self.kff1[..],
            kfb: &self.kfb[..],
        };
        let tr = &mut *self.trial;
        if let Some(x) = tr.xs.first_mut() {
            *x = *x0;
        }
        for k in 0..n {
            let (Some(sb), Some((ub, yb, zb, bb, kf, kb))) =
                (nom.xs.get(k), stage_law(nom, &g, mu, k))
            else {
                return false;
            };
            let s = tr.xs.get(k).copied().unwrap_or(*x0);
            let dx = Vector4::new(s[0] - sb[0], s[1] - sb[1], s[2] - sb[2], s[3] - sb[3]);
            let du = kf * alpha + kb * dx;
            let u = [ub[0] + du[0], ub[1] + du[1]];
            // Slack and dual laws from the linearised constraints at the nominal.
            let cs = cons(bb, ub);
            let mut ynew = [0.0; NC];
            let mut znew = [0.0; NC];
            for j in 0..NC {
                let (Some(&cj), Some(cxj), Some(&yj), Some(&zj), Some(&(ax, sg))) =
                    (cs.c.get(j), cs.cx.get(j), yb.get(j), zb.get(j), CU.get(j))
                else {
                    return false;
                };
                let kbdx = (kb.row(ax) * dx)[0];
                let (yv, zv) = slack_dual(cj, cxj, yj, zj, sg, kf[ax], kbdx, &dx, alpha, mu);
                if (!feasible && yv < (1.0 - TAU) * yj) || zv < (1.0 - TAU) * zj {
                    return false;
                }
                if let Some(o) = ynew.get_mut(j) {
                    *o = yv;
                }
                if let Some(o) = znew.get_mut(j) {
                    *o = zv;
                }
            }
            if let (Some(yo), Some(zo)) = (tr.ys.get_mut(k), tr.zs.get_mut(k)) {
                *yo = ynew;
                *zo = znew;
            }
            if let Some(uo) = tr.us.get_mut(k) {
                *uo = u;
            }
            let nx = dynamics(p.dt, &s, &u);
            if let Some(o) = tr.xs.get_mut(k + 1) {
                *o = nx;
            }
            // Values only (what `measure` reads): the accepted trial's derivatives are
            // written once, by `Corridor::complete_rollout` (bit-identical to
            // `Corridor::bounds`).
            if let Some(bo) = tr.bnd.get_mut(k) {
                corr.values_into(k, &s, bo);
            }
        }
        if !Self::measure(p, n, tr, feasible) {
            return false;
        }
        if feasible {
            // Fraction to the boundary on the constraints themselves.
            for k in 0..n {
                let (Some(yn), Some(yb)) = (tr.ys.get(k), nom.ys.get(k)) else {
                    continue;
                };
                if yn.iter().zip(yb.iter()).any(|(a, b)| *a < (1.0 - TAU) * b) {
                    return false;
                }
            }
        }
        true
    }
}
