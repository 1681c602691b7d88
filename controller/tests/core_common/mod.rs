//! Shared helpers of the core tests: scenarios, independent dense formulations of the
//! problem, plan checks.
#![allow(dead_code, clippy::needless_range_loop)]

use controller::corridor::Corridor;
use controller::mpc::Plan;
use controller::{Obstacle, Params, State};
use nalgebra::{DMatrix, DVector};

pub fn obs(id: u32, x: f64, y: f64, vx: f64) -> Obstacle {
    Obstacle {
        id,
        x,
        y,
        vx,
        vy: 0.0,
        ax: 0.0,
    }
}

/// Params with a given lane count, horizon and tight solver settings.
pub fn params(n_lanes: u32, n: usize) -> Params {
    let mut cfg = controller::config::Config::default();
    cfg.road.n_lanes = n_lanes;
    cfg.horizon.steps = n as u32;
    let mut p = Params::from_config(&cfg);
    p.tolerance = 1e-10;
    p.max_iterations = 300;
    p
}

/// Independent dense model: stacked controls u (2N) -> states s_k = c_k + G_k u.
pub struct Dense {
    pub n: usize,
    pub c: Vec<DVector<f64>>,
    pub g: Vec<DMatrix<f64>>,
}

impl Dense {
    pub fn new(p: &Params, x0: &State) -> Self {
        let n = p.n;
        let t = p.dt;
        let a = DMatrix::from_row_slice(
            4,
            4,
            &[
                1.0, 0.0, t, 0.0, 0.0, 1.0, 0.0, t, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
            ],
        );
        let b =
            DMatrix::from_row_slice(4, 2, &[t * t / 2.0, 0.0, 0.0, t * t / 2.0, t, 0.0, 0.0, t]);
        let mut c = vec![DVector::from_row_slice(x0)];
        let mut g = vec![DMatrix::zeros(4, 2 * n)];
        for k in 0..n {
            let ck = &a * &c[k];
            let mut gk = &a * &g[k];
            for r in 0..4 {
                for j in 0..2 {
                    gk[(r, 2 * k + j)] += b[(r, j)];
                }
            }
            c.push(ck);
            g.push(gk);
        }
        Self { n, c, g }
    }

    /// Hessian and gradient (at u = 0) of the quadratic cost J(u) = 0.5 u'Hu + q'u + const.
    pub fn cost_qp(&self, p: &Params) -> (DMatrix<f64>, DVector<f64>) {
        let n = self.n;
        let mut h = DMatrix::zeros(2 * n, 2 * n);
        let mut q = DVector::zeros(2 * n);
        for k in 0..n {
            h[(2 * k, 2 * k)] += p.w_ux;
            h[(2 * k + 1, 2 * k + 1)] += p.w_uy;
        }
        for k in 0..=n {
            let (wx, wy) = if k < n {
                (p.w_vx, p.w_vy)
            } else {
                (p.w_terminal_vx, p.w_terminal_vy)
            };
            for (row, w, target) in [(2usize, wx, p.vdx), (3usize, wy, p.vdy)] {
                if w == 0.0 {
                    continue;
                }
                let gr = self.g[k].row(row).transpose();
                h += &gr * gr.transpose() * w;
                q += &gr * (w * (self.c[k][row] - target));
            }
        }
        (h, q)
    }

    pub fn states(&self, u: &DVector<f64>) -> Vec<State> {
        (0..=self.n)
            .map(|k| {
                let s = &self.c[k] + &self.g[k] * u;
                [s[0], s[1], s[2], s[3]]
            })
            .collect()
    }
}

/// The contract's cost evaluated independently on the dense model.
pub fn dense_cost(p: &Params, d: &Dense, u: &DVector<f64>) -> f64 {
    let xs = d.states(u);
    let mut j = 0.0;
    for k in 0..d.n {
        let s = xs[k];
        j += 0.5
            * (p.w_ux * u[2 * k] * u[2 * k]
                + p.w_uy * u[2 * k + 1] * u[2 * k + 1]
                + p.w_vx * (s[2] - p.vdx).powi(2)
                + p.w_vy * (s[3] - p.vdy).powi(2));
    }
    let s = xs[d.n];
    j + 0.5 * (p.w_terminal_vx * (s[2] - p.vdx).powi(2) + p.w_terminal_vy * (s[3] - p.vdy).powi(2))
}

/// Checks that a plan is a rollout of its controls from x0 and that every control is within
/// the bounds at its state where the bounds do not cross; returns the first crossed stage.
pub fn check_plan(
    p: &Params,
    corr: &Corridor,
    x0: &State,
    plan: &Plan,
) -> Result<Option<(usize, u8)>, String> {
    let n = plan.n;
    if n != p.n {
        return Err(format!("plan.n = {n}, expected {}", p.n));
    }
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs()));
    for i in 0..4 {
        if !close(plan.states[0][i], x0[i]) {
            return Err(format!("state 0 differs from x0: {:?}", plan.states[0]));
        }
    }
    let mut first = None;
    for k in 0..n {
        let s = plan.states[k];
        let u = plan.controls[k];
        let next = controller::ddp::dynamics(p.dt, &s, &u);
        for i in 0..4 {
            if !close(next[i], plan.states[k + 1][i]) {
                return Err(format!("stage {k}: state {} is not the rollout", k + 1));
            }
        }
        let b = corr.bounds(k, &s);
        for (j, name) in [(0, "ux"), (1, "uy")] {
            let (lo, hi) = (b.lo[j], b.hi[j]);
            if lo > hi {
                first.get_or_insert((k, j as u8));
                continue;
            }
            let tol = 1e-9 * (1.0 + lo.abs().max(hi.abs()));
            if u[j] < lo - tol || u[j] > hi + tol {
                return Err(format!("stage {k}: {name} = {} outside [{lo}, {hi}]", u[j]));
            }
        }
        let row = plan.bounds[k];
        for (a, bb) in row.iter().zip([b.lo[0], b.hi[0], b.lo[1], b.hi[1]]) {
            if !close(*a, bb) {
                return Err(format!("stage {k}: reported bounds {row:?} differ"));
            }
        }
    }
    Ok(first)
}

/// The corridor of `docs/ocp.md` recomputed directly from its formulas (constant-velocity
/// prediction, exact min/max, a numerically safe sigmoid), independent of
/// `controller::corridor`: `(y~r_k(x), y~l_k(x))` at stage `k`.
pub fn direct_boundaries(
    p: &Params,
    obstacles: &[Obstacle],
    lambdas: &[i8],
    k: usize,
    x: f64,
) -> (f64, f64) {
    let sig = |z: f64| {
        if z >= 0.0 {
            1.0 / (1.0 + (-z).exp())
        } else {
            let e = z.exp();
            e / (1.0 + e)
        }
    };
    let (y_lo, y_hi) = (
        p.edge_margin,
        p.n_lanes as f64 * p.lane_width - p.edge_margin,
    );
    let t = k as f64 * p.dt;
    let (mut lower, mut upper) = (y_lo, y_hi);
    for (o, &l) in obstacles.iter().zip(lambdas) {
        let xi = o.x + o.vx * t;
        let pulse = sig(p.slope * (x - (xi - p.d_rear))) - sig(p.slope * (x - (xi + p.d_front)));
        if l > 0 {
            upper = upper.min(y_hi - (y_hi - (o.y - p.clearance)) * pulse);
        } else {
            lower = lower.max(y_lo + ((o.y + p.clearance) - y_lo) * pulse);
        }
    }
    (lower, upper)
}

/// Checks a trajectory against `docs/ocp.md` with code independent of the solver's: the
/// states are the rollout of the controls from `x0` (the contract's dynamics written out),
/// every ux is within `[max(-vx/T, ux_min), ux_max]` and every `y_{k+1}` within the
/// corridor at `x_k` ([`direct_boundaries`]), to `tol`.
pub fn check_independent(
    p: &Params,
    obstacles: &[Obstacle],
    lambdas: &[i8],
    x0: &State,
    states: &[State],
    controls: &[[f64; 2]],
    tol: f64,
) -> Result<(), String> {
    let n = controls.len();
    if states.len() != n + 1 {
        return Err(format!("{} states for {n} controls", states.len()));
    }
    let t = p.dt;
    let mut s = *x0;
    for k in 0..n {
        for i in 0..4 {
            if (s[i] - states[k][i]).abs() > 1e-6 * (1.0 + s[i].abs()) {
                return Err(format!(
                    "stage {k}: state {:?} is not the rollout {s:?}",
                    states[k]
                ));
            }
        }
        let u = controls[k];
        let lo = (-s[2] / t).max(p.ux_min);
        if u[0] < lo - tol || u[0] > p.ux_max + tol {
            return Err(format!(
                "stage {k}: ux = {} outside [{lo}, {}]",
                u[0], p.ux_max
            ));
        }
        let (yr, yl) = direct_boundaries(p, obstacles, lambdas, k, s[0]);
        let next = [
            s[0] + s[2] * t + 0.5 * u[0] * t * t,
            s[1] + s[3] * t + 0.5 * u[1] * t * t,
            s[2] + u[0] * t,
            s[3] + u[1] * t,
        ];
        if next[1] < yr - tol || next[1] > yl + tol {
            return Err(format!(
                "stage {k}: y_(k+1) = {} outside the corridor [{yr}, {yl}] at x = {}",
                next[1], s[0]
            ));
        }
        s = next;
    }
    Ok(())
}
