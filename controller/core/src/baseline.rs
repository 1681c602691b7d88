//! A baseline planner for comparisons: a potential-field MPC.
//!
//! Same double-integrator dynamics and the same quadratic cost as CorrA (`docs/ocp.md`),
//! but no corridor: every obstacle adds a smooth repulsive Gaussian potential around its
//! predicted position (elongated along x), the road edges are soft quadratic penalties and
//! the longitudinal limits `max(-vx/T, ux_min) <= ux <= ux_max` are enforced by clamping.
//! Lateral control is unbounded, as in CorrA's default.
//!
//! Per stage `k` (state `s_k`, control `u_k`, obstacles predicted as in the corridor):
//!
//! ```text
//! l_k = w1 ux^2/2 + w2 uy^2/2 + w3 (vx - vdx)^2/2 + w4 (vy - vdy)^2/2
//!     + sum_i A exp(-(dx_i^2 / (2 sx^2) + dy_i^2 / (2 sy^2)))      dx_i = x - x_i(t_k), dy_i = y - y_i
//!     + we/2 (max(0, y_lo - y)^2 + max(0, y - y_hi)^2)
//! ```
//!
//! plus CorrA's terminal velocity term. A Gaussian has no lateral gradient straight behind
//! an obstacle (a saddle a single descent cannot leave), so every step is a multi-start
//! solve, the dynamic-programming flavour of the paper's baseline: the warm start plus one
//! initial guess per lane (a critically damped lateral move to its centre), each refined,
//! the cheapest kept. Each refinement is iLQR (Gauss-Newton DDP: the potential's
//! 2x2 position Hessian summed over obstacles is projected onto the positive semidefinite
//! cone), with a clamped forward pass and a backward pass that fixes a `ux` whose step would
//! leave its bounds (the free `uy` is then optimised given it), Levenberg-Marquardt
//! regularisation of `Quu`, backtracking line search on the true cost, an iteration cap and
//! the caller's time budget. It is a separate code path from [`crate::ddp`].
//!
//! Fixed size: all buffers for `MAX_HORIZON` stages and `MAX_OBSTACLES` obstacles are
//! allocated in [`Baseline::new`]; [`Baseline::step`] does not allocate.

#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use crate::corridor::predict_x;
use crate::problem::{Control, Obstacle, Params, State};
use crate::solution::{Clock, Plan, SolveInfo, SolveStatus};
use nalgebra::{Matrix2, Matrix2x4, Matrix4, Vector2, Vector4};
use shm_types::{MAX_HORIZON, MAX_OBSTACLES};

/// Natural frequency of the lane-change initial guesses, rad/s.
pub const LANE_GUESS_WN: f64 = 0.8;

/// At most this many lane candidates (one per lane) besides the warm start.
pub const MAX_LANE_CANDIDATES: u32 = 8;

/// The potential field's shape. Defaults scale with the configuration (lengths with the
/// corridor's switch distances and the lateral clearance, the amplitude with the speed cost).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldParams {
    /// Peak of one obstacle's potential (cost units per stage).
    pub amplitude: f64,
    /// Longitudinal standard deviation, m.
    pub sigma_x: f64,
    /// Lateral standard deviation, m.
    pub sigma_y: f64,
    /// Weight of the soft road-edge penalty, cost per m^2.
    pub edge_weight: f64,
    /// Potentials further than this many `sigma_x` away along x are skipped (exactly 0 is
    /// replaced by less than `exp(-cutoff^2/2)` of the amplitude).
    pub cutoff_sigmas: f64,
}

impl FieldParams {
    /// The defaults: `sx = (d_rear + d_front) / 4`, `sy = c / 2`, `A = 2 w3 vdx^2`
    /// (four times the per-stage speed cost of standing still), `we = A / (l_w / 4)^2` (a quarter lane
    /// past the edge margin costs `A`).
    pub fn from_params(p: &Params) -> Self {
        let amplitude = (2.0 * p.w_vx * p.vdx * p.vdx).max(1e-6);
        let q = (p.lane_width / 4.0).max(1e-6);
        Self {
            amplitude,
            sigma_x: ((p.d_rear + p.d_front) / 4.0).max(1e-6),
            sigma_y: (p.clearance / 2.0).max(1e-6),
            edge_weight: amplitude / (q * q),
            cutoff_sigmas: 6.0,
        }
    }
}

/// One Gaussian potential at offset `(dx, dy)` from the obstacle: value, gradient
/// `[d/dx, d/dy]` and exact Hessian `[xx, xy, yy]`.
pub fn potential(f: &FieldParams, dx: f64, dy: f64) -> (f64, [f64; 2], [f64; 3]) {
    let ax = 1.0 / (f.sigma_x * f.sigma_x);
    let ay = 1.0 / (f.sigma_y * f.sigma_y);
    let q = 0.5 * (dx * dx * ax + dy * dy * ay);
    let v = f.amplitude * (-q).exp();
    let gx = -v * dx * ax;
    let gy = -v * dy * ay;
    let hxx = v * (dx * dx * ax * ax - ax);
    let hxy = v * dx * dy * ax * ay;
    let hyy = v * (dy * dy * ay * ay - ay);
    (v, [gx, gy], [hxx, hxy, hyy])
}

/// The soft road-edge penalty at `y`: value, first and second derivative.
pub fn edge_penalty(f: &FieldParams, p: &Params, y: f64) -> (f64, f64, f64) {
    let lo = p.y_lo() - y;
    let hi = y - p.y_hi();
    if lo > 0.0 {
        (
            0.5 * f.edge_weight * lo * lo,
            -f.edge_weight * lo,
            f.edge_weight,
        )
    } else if hi > 0.0 {
        (
            0.5 * f.edge_weight * hi * hi,
            f.edge_weight * hi,
            f.edge_weight,
        )
    } else {
        (0.0, 0.0, 0.0)
    }
}

/// Projection of the symmetric 2x2 matrix `[a b; b c]` onto the PSD cone.
fn psd2(a: f64, b: f64, c: f64) -> (f64, f64, f64) {
    let m = 0.5 * (a + c);
    let r = (0.25 * (a - c) * (a - c) + b * b).sqrt();
    let (l1, l2) = (m + r, m - r);
    if l2 >= 0.0 {
        return (a, b, c);
    }
    if l1 <= 0.0 {
        return (0.0, 0.0, 0.0);
    }
    // Eigenvector of l1.
    let (vx, vy) = if b.abs() > 1e-300 {
        (l1 - c, b)
    } else if a >= c {
        (1.0, 0.0)
    } else {
        (0.0, 1.0)
    };
    let n2 = vx * vx + vy * vy;
    if n2 <= 0.0 || !n2.is_finite() {
        return (a.max(0.0), 0.0, c.max(0.0));
    }
    let s = l1 / n2;
    (s * vx * vx, s * vx * vy, s * vy * vy)
}

/// The longitudinal control bounds at state `s`.
#[inline]
fn ux_bounds(p: &Params, s: &State) -> (f64, f64) {
    ((-s[2] / p.dt).max(p.ux_min), p.ux_max)
}

#[inline]
fn dynamics(dt: f64, s: &State, u: &Control) -> State {
    let h = 0.5 * dt * dt;
    [
        s[0] + s[2] * dt + u[0] * h,
        s[1] + s[3] * dt + u[1] * h,
        s[2] + u[0] * dt,
        s[3] + u[1] * dt,
    ]
}

/// State-dependent part of a stage cost: value, gradient, exact Hessian and the
/// Gauss-Newton (PSD) Hessian used by the solver.
#[derive(Debug, Clone, Copy)]
pub struct StateTerms {
    pub value: f64,
    pub grad: [f64; 4],
    /// Row-major 4x4.
    pub hess: [[f64; 4]; 4],
    pub hess_psd: [[f64; 4]; 4],
}

/// The potential-field MPC with its preallocated workspace.
pub struct Baseline {
    p: Params,
    f: FieldParams,
    n_obs: usize,
    obs: Box<[Obstacle; MAX_OBSTACLES]>,
    /// Predicted obstacle x per stage (MAX_HORIZON + 1 stages).
    pred: Box<[[f64; MAX_OBSTACLES]; MAX_HORIZON + 1]>,
    xs: Box<[State; MAX_HORIZON + 1]>,
    us: Box<[Control; MAX_HORIZON]>,
    xt: Box<[State; MAX_HORIZON + 1]>,
    ut: Box<[Control; MAX_HORIZON]>,
    kk: Box<[Vector2<f64>; MAX_HORIZON]>,
    gain: Box<[Matrix2x4<f64>; MAX_HORIZON]>,
    init: Box<[Control; MAX_HORIZON]>,
    warm: Box<[Control; MAX_HORIZON]>,
    best_x: Box<[State; MAX_HORIZON + 1]>,
    best_u: Box<[Control; MAX_HORIZON]>,
    total_iterations: u32,
    plan: Box<Plan>,
    /// Backward passes of the last solve.
    pub last_iterations: u32,
}

impl Baseline {
    /// A baseline with the default field of `p`.
    pub fn new(p: &Params) -> Self {
        Self::with_field(p, &FieldParams::from_params(p))
    }

    pub fn with_field(p: &Params, f: &FieldParams) -> Self {
        Self {
            p: *p,
            f: *f,
            n_obs: 0,
            obs: Box::new([Obstacle::default(); MAX_OBSTACLES]),
            pred: Box::new([[0.0; MAX_OBSTACLES]; MAX_HORIZON + 1]),
            xs: Box::new([[0.0; 4]; MAX_HORIZON + 1]),
            us: Box::new([[0.0; 2]; MAX_HORIZON]),
            xt: Box::new([[0.0; 4]; MAX_HORIZON + 1]),
            ut: Box::new([[0.0; 2]; MAX_HORIZON]),
            kk: Box::new([Vector2::zeros(); MAX_HORIZON]),
            gain: Box::new([Matrix2x4::zeros(); MAX_HORIZON]),
            init: Box::new([[0.0; 2]; MAX_HORIZON]),
            warm: Box::new([[0.0; 2]; MAX_HORIZON]),
            best_x: Box::new([[0.0; 4]; MAX_HORIZON + 1]),
            best_u: Box::new([[0.0; 2]; MAX_HORIZON]),
            total_iterations: 0,
            plan: Box::default(),
            last_iterations: 0,
        }
    }

    pub fn params(&self) -> &Params {
        &self.p
    }

    pub fn field(&self) -> &FieldParams {
        &self.f
    }

    /// The plan of the last step (bounds rows: `[ux_lo, ux_hi, -inf, +inf]`).
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// Forget the previous plan (next step is cold).
    pub fn reset(&mut self) {
        self.plan.n = 0;
    }

    fn horizon(&self) -> usize {
        self.p.n.min(MAX_HORIZON)
    }

    /// Sets the obstacles (non-finite ones and those beyond `MAX_OBSTACLES` are left out)
    /// and predicts them over the horizon.
    pub fn set_obstacles(&mut self, obstacles: &[Obstacle]) {
        let mut n = 0;
        for o in obstacles {
            let finite = [o.x, o.y, o.vx, o.vy, o.ax].iter().all(|v| v.is_finite());
            if !finite {
                continue;
            }
            if let Some(slot) = self.obs.get_mut(n) {
                *slot = *o;
                n += 1;
            }
        }
        self.n_obs = n;
        let p = self.p;
        for (k, row) in self.pred.iter_mut().enumerate() {
            let t = k as f64 * p.dt;
            for (x, o) in row.iter_mut().zip(self.obs.iter()).take(n) {
                *x = predict_x(&p, o, t);
            }
        }
    }

    /// State terms of stage `k` (potentials of the obstacles set by
    /// [`Baseline::set_obstacles`], edge penalty, velocity cost).
    pub fn state_terms(&self, k: usize, s: &State) -> StateTerms {
        let p = &self.p;
        let f = &self.f;
        let (mut v, mut gx, mut gy, mut hxx, mut hxy, mut hyy) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        if let Some(row) = self.pred.get(k) {
            let cut = f.cutoff_sigmas * f.sigma_x;
            for (xo, o) in row.iter().zip(self.obs.iter()).take(self.n_obs) {
                let dx = s[0] - xo;
                if dx.abs() > cut {
                    continue;
                }
                let (pv, pg, ph) = potential(f, dx, s[1] - o.y);
                v += pv;
                gx += pg[0];
                gy += pg[1];
                hxx += ph[0];
                hxy += ph[1];
                hyy += ph[2];
            }
        }
        let (ev, eg, eh) = edge_penalty(f, p, s[1]);
        let (px, pxy, py) = psd2(hxx, hxy, hyy + eh);
        let dvx = s[2] - p.vdx;
        let dvy = s[3] - p.vdy;
        let value = v + ev + 0.5 * (p.w_vx * dvx * dvx + p.w_vy * dvy * dvy);
        let grad = [gx, gy + eg, p.w_vx * dvx, p.w_vy * dvy];
        let hess = [
            [hxx, hxy, 0.0, 0.0],
            [hxy, hyy + eh, 0.0, 0.0],
            [0.0, 0.0, p.w_vx, 0.0],
            [0.0, 0.0, 0.0, p.w_vy],
        ];
        let hess_psd = [
            [px, pxy, 0.0, 0.0],
            [pxy, py, 0.0, 0.0],
            [0.0, 0.0, p.w_vx, 0.0],
            [0.0, 0.0, 0.0, p.w_vy],
        ];
        StateTerms {
            value,
            grad,
            hess,
            hess_psd,
        }
    }

    fn stage_cost(&self, k: usize, s: &State, u: &Control) -> f64 {
        let p = &self.p;
        self.state_terms(k, s).value + 0.5 * (p.w_ux * u[0] * u[0] + p.w_uy * u[1] * u[1])
    }

    fn terminal_cost(&self, s: &State) -> f64 {
        let p = &self.p;
        let dvx = s[2] - p.vdx;
        let dvy = s[3] - p.vdy;
        0.5 * (p.w_terminal_vx * dvx * dvx + p.w_terminal_vy * dvy * dvy)
    }

    /// The baseline's cost of a control sequence from `x0` (no clamping), with the
    /// obstacles last set.
    pub fn cost_of(&self, x0: &State, us: &[Control]) -> f64 {
        let mut s = *x0;
        let mut j = 0.0;
        for (k, u) in us.iter().enumerate() {
            j += self.stage_cost(k, &s, u);
            s = dynamics(self.p.dt, &s, u);
        }
        j + self.terminal_cost(&s)
    }

    /// Rolls out `init` from `x0`, clamping ux, into (xs, us); returns the cost.
    fn rollout_init(&mut self, x0: &State) -> f64 {
        let n = self.horizon();
        let p = self.p;
        let mut s = *x0;
        let mut j = 0.0;
        if let Some(first) = self.xs.first_mut() {
            *first = s;
        }
        for k in 0..n {
            let mut u = self.init.get(k).copied().unwrap_or([0.0; 2]);
            let (lo, hi) = ux_bounds(&p, &s);
            u[0] = u[0].clamp(lo.min(hi), hi);
            if let Some(slot) = self.us.get_mut(k) {
                *slot = u;
            }
            j += self.stage_cost(k, &s, &u);
            s = dynamics(p.dt, &s, &u);
            if let Some(slot) = self.xs.get_mut(k + 1) {
                *slot = s;
            }
        }
        j + self.terminal_cost(&s)
    }

    /// Backward pass with regularisation `mu`; false when some `Quu` is not positive
    /// definite.
    fn backward(&mut self, mu: f64) -> bool {
        let n = self.horizon();
        let p = self.p;
        let dt = p.dt;
        let h = 0.5 * dt * dt;
        let a = Matrix4::new(
            1.0, 0.0, dt, 0.0, //
            0.0, 1.0, 0.0, dt, //
            0.0, 0.0, 1.0, 0.0, //
            0.0, 0.0, 0.0, 1.0,
        );
        let b = nalgebra::Matrix4x2::new(
            h, 0.0, //
            0.0, h, //
            dt, 0.0, //
            0.0, dt,
        );
        let sn = self.xs.get(n).copied().unwrap_or([0.0; 4]);
        let mut vx = Vector4::new(
            0.0,
            0.0,
            p.w_terminal_vx * (sn[2] - p.vdx),
            p.w_terminal_vy * (sn[3] - p.vdy),
        );
        let mut vxx =
            Matrix4::from_diagonal(&Vector4::new(0.0, 0.0, p.w_terminal_vx, p.w_terminal_vy));
        for k in (0..n).rev() {
            let s = self.xs.get(k).copied().unwrap_or([0.0; 4]);
            let u = self.us.get(k).copied().unwrap_or([0.0; 2]);
            let t = self.state_terms(k, &s);
            let lx = Vector4::from(t.grad);
            let lxx = Matrix4::from_fn(|i, j| {
                t.hess_psd
                    .get(i)
                    .and_then(|r| r.get(j))
                    .copied()
                    .unwrap_or(0.0)
            });
            let lu = Vector2::new(p.w_ux * u[0], p.w_uy * u[1]);
            let qx = lx + a.transpose() * vx;
            let qu = lu + b.transpose() * vx;
            let qxx = lxx + a.transpose() * vxx * a;
            let quu0 = Matrix2::new(p.w_ux, 0.0, 0.0, p.w_uy) + b.transpose() * vxx * b;
            let qux = b.transpose() * vxx * a;
            let quu = quu0 + Matrix2::identity() * mu;
            let det = quu.m11 * quu.m22 - quu.m12 * quu.m21;
            if !(quu.m11 > 0.0 && det > 0.0 && det.is_finite()) {
                return false;
            }
            let inv = Matrix2::new(quu.m22, -quu.m12, -quu.m21, quu.m11) / det;
            let mut kf = -(inv * qu);
            let mut kg = -(inv * qux);
            let (lo, hi) = ux_bounds(&p, &s);
            let target = u[0] + kf.x;
            if target > hi || target < lo {
                // ux would leave its bounds: fix it on the bound, optimise uy given it.
                let fixed = target.clamp(lo.min(hi), hi) - u[0];
                kf.x = fixed;
                kf.y = -(qu.y + quu.m21 * fixed) / quu.m22;
                let row_y = -qux.row(1) / quu.m22;
                kg = Matrix2x4::from_rows(&[nalgebra::RowVector4::zeros(), row_y]);
            }
            vx = qx + kg.transpose() * quu0 * kf + kg.transpose() * qu + qux.transpose() * kf;
            vxx = qxx + kg.transpose() * quu0 * kg + kg.transpose() * qux + qux.transpose() * kg;
            vxx = 0.5 * (vxx + vxx.transpose());
            if let Some(slot) = self.kk.get_mut(k) {
                *slot = kf;
            }
            if let Some(slot) = self.gain.get_mut(k) {
                *slot = kg;
            }
        }
        true
    }

    /// Forward pass with step `alpha` into (xt, ut); returns (cost, ||ut - us||_2).
    fn forward(&mut self, alpha: f64) -> (f64, f64) {
        let n = self.horizon();
        let p = self.p;
        let mut s = self.xs.first().copied().unwrap_or([0.0; 4]);
        if let Some(first) = self.xt.first_mut() {
            *first = s;
        }
        let mut j = 0.0;
        let mut du2 = 0.0;
        for k in 0..n {
            let sb = self.xs.get(k).copied().unwrap_or(s);
            let ub = self.us.get(k).copied().unwrap_or([0.0; 2]);
            let kf = self.kk.get(k).copied().unwrap_or_else(Vector2::zeros);
            let kg = self.gain.get(k).copied().unwrap_or_else(Matrix2x4::zeros);
            let ds = Vector4::new(s[0] - sb[0], s[1] - sb[1], s[2] - sb[2], s[3] - sb[3]);
            let d = alpha * kf + kg * ds;
            let mut u = [ub[0] + d.x, ub[1] + d.y];
            let (lo, hi) = ux_bounds(&p, &s);
            u[0] = u[0].clamp(lo.min(hi), hi);
            du2 += (u[0] - ub[0]).powi(2) + (u[1] - ub[1]).powi(2);
            if let Some(slot) = self.ut.get_mut(k) {
                *slot = u;
            }
            j += self.stage_cost(k, &s, &u);
            s = dynamics(p.dt, &s, &u);
            if let Some(slot) = self.xt.get_mut(k + 1) {
                *slot = s;
            }
        }
        (j + self.terminal_cost(&s), du2.sqrt())
    }

    /// iLQR from the controls in `init`, until convergence, the iteration cap or the time
    /// budget (counted from `t0`). Leaves the result in (xs, us); returns (cost, status,
    /// iterations).
    fn refine(&mut self, x0: &State, clock: &dyn Clock, t0: u64) -> (f64, SolveStatus, u32) {
        let p = self.p;
        let mut cost = self.rollout_init(x0);
        let mut mu = 1e-6;
        let mut iterations = 0u32;
        let mut status = SolveStatus::IterationCap;
        while iterations < p.max_iterations {
            if p.time_budget_ns > 0 && self.total_iterations > 0 {
                let used = clock.now_ns().saturating_sub(t0);
                let per = used / u64::from(self.total_iterations);
                if used.saturating_add(per) > p.time_budget_ns {
                    status = SolveStatus::TimeBudget;
                    break;
                }
            }
            iterations += 1;
            self.total_iterations += 1;
            if !self.backward(mu) {
                mu *= 10.0;
                if mu > 1e12 {
                    break;
                }
                continue;
            }
            let mut accepted = false;
            let mut full_step = f64::INFINITY;
            let mut alpha = 1.0;
            for trial in 0..10 {
                let (c, du) = self.forward(alpha);
                if trial == 0 {
                    full_step = du;
                }
                if c.is_finite() && (c < cost || (trial == 0 && du < p.tolerance && c <= cost)) {
                    cost = c;
                    std::mem::swap(&mut self.xs, &mut self.xt);
                    std::mem::swap(&mut self.us, &mut self.ut);
                    accepted = true;
                    break;
                }
                alpha *= 0.5;
            }
            if full_step < p.tolerance && mu <= 1e-3 {
                status = SolveStatus::Converged;
                break;
            }
            if accepted {
                mu = (mu / 4.0).max(1e-9);
            } else {
                mu *= 10.0;
                if mu > 1e12 {
                    // Stalled: no descent even with tiny regularised steps.
                    break;
                }
            }
        }
        (cost, status, iterations)
    }

    /// Initial guess of candidate `lane`: a critically damped lateral move to the lane's
    /// centre (natural frequency `LANE_GUESS_WN`), ux from the warm start.
    fn lane_guess(&mut self, x0: &State, lane: u32) {
        let p = self.p;
        let n = self.horizon();
        let target = p.lane_centre(lane);
        let wn = LANE_GUESS_WN;
        let mut s = *x0;
        for k in 0..n {
            let ux = self.warm.get(k).map(|u| u[0]).unwrap_or(0.0);
            let uy = wn * wn * (target - s[1]) - 2.0 * wn * s[3];
            let u = [ux, uy];
            if let Some(slot) = self.init.get_mut(k) {
                *slot = u;
            }
            s = dynamics(p.dt, &s, &u);
        }
    }

    /// Multi-start solve from `x0`: the warm start (in `warm`), then one lateral-manoeuvre
    /// guess per lane, each refined by iLQR; the cheapest result becomes the plan.
    fn solve(&mut self, x0: &State, clock: &dyn Clock) -> SolveInfo {
        let p = self.p;
        let n = self.horizon();
        let t0 = clock.now_ns();
        self.total_iterations = 0;
        let mut best = (f64::INFINITY, SolveStatus::IterationCap);
        let candidates = 1 + p.n_lanes.min(MAX_LANE_CANDIDATES);
        for c in 0..candidates {
            if c == 0 {
                for (d, w) in self.init.iter_mut().zip(self.warm.iter()) {
                    *d = *w;
                }
            } else {
                if p.time_budget_ns > 0 && clock.now_ns().saturating_sub(t0) > p.time_budget_ns {
                    best.1 = SolveStatus::TimeBudget;
                    break;
                }
                self.lane_guess(x0, c - 1);
            }
            let (cost, status, _) = self.refine(x0, clock, t0);
            if cost < best.0 || !best.0.is_finite() {
                best = (cost, status);
                for (d, s) in self.best_x.iter_mut().zip(self.xs.iter()) {
                    *d = *s;
                }
                for (d, u) in self.best_u.iter_mut().zip(self.us.iter()) {
                    *d = *u;
                }
            }
        }
        self.last_iterations = self.total_iterations;
        self.plan.n = n;
        for (d, s) in self
            .plan
            .states
            .iter_mut()
            .zip(self.best_x.iter())
            .take(n + 1)
        {
            *d = *s;
        }
        for ((d, u), (bd, s)) in self
            .plan
            .controls
            .iter_mut()
            .zip(self.best_u.iter())
            .zip(self.plan.bounds.iter_mut().zip(self.best_x.iter()))
            .take(n)
        {
            *d = *u;
            let (lo, hi) = ux_bounds(&p, s);
            *bd = [lo, hi, f64::NEG_INFINITY, f64::INFINITY];
        }
        SolveInfo {
            status: best.1,
            iterations: self.total_iterations,
            cost: best.0,
            solve_ns: clock.now_ns().saturating_sub(t0),
        }
    }

    /// One MPC step from `ego`, `elapsed_s` after the previous one (0 or negative = cold):
    /// warm start from the previous plan shifted by `elapsed_s` (linear interpolation, the
    /// last control held past its end), solve, return the first control. Allocation-free.
    pub fn step(
        &mut self,
        ego: &State,
        obstacles: &[Obstacle],
        elapsed_s: f64,
        clock: &dyn Clock,
    ) -> (Control, SolveInfo) {
        let p = self.p;
        let n = self.horizon();
        self.set_obstacles(obstacles);
        crate::mpc::shifted_warm_start(
            &self.plan.controls,
            self.plan.n,
            elapsed_s,
            p.dt,
            &mut self.warm[..],
            n,
        );
        if let Some(brake) = crate::mpc::unusable_state(&p, ego) {
            self.plan.n = 0;
            return brake;
        }
        let info = self.solve(ego, clock);
        let u0 = self.plan.controls.first().copied().unwrap_or([0.0; 2]);
        (u0, info)
    }
}
