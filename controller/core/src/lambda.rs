//! Lambda (+1 pass below / -1 pass above, per obstacle): the paper's static rules, the
//! efficiency check for more than two lanes, and the feasibility check of a vector.
//!
//! [`check_lambda`] judges a vector's feasibility over every speed profile reachable under
//! the ux bounds ([`crate::feasibility`]): it is refused as infeasible only with a
//! certificate. The efficiency check and [`free_space`] still work along the *reference
//! rollout*: the ego keeps its current speed `vx0` (x_k = x0 + vx0 k T), the obstacles move
//! as [`crate::corridor::predict_x`] says, and the corridor width at stage k is
//! `w_k = y~l_k(x_k) - y~r_k(x_k)`. The free-space measure of a vector is
//! `F = sum_k T * w_k` (m s, the area of the corridor swept along the reference rollout);
//! a vector with `w_k >= 0` at every stage beats one without, and among those without the
//! one with the smallest total crossing `sum_k T * max(0, -w_k)` is preferred. See
//! `docs/core.md` and `docs/feasibility.md`.
//!
//! All functions are allocation-free and panic-free (fixed-size stack buffers).

#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use crate::corridor::Corridor;
use crate::feasibility::Feasibility;
use crate::problem::{Obstacle, Params, State};
use shm_types::{MAX_HORIZON, MAX_OBSTACLES};

/// Why a lambda vector is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LambdaIssue {
    /// `lambdas.len() != obstacles.len()`.
    WrongLength,
    /// Value at this index is neither +1 nor -1.
    InvalidValue { index: usize },
    /// The corridor's bounds cross at this stage (lower > upper) because of this obstacle.
    Infeasible { stage: usize, obstacle_id: u32 },
    /// The corridor would force the ego through this obstacle's footprint.
    ThroughObstacle { obstacle_id: u32 },
}

/// At most this many undecided obstacles are searched exhaustively by the efficiency
/// check (2^8 = 256 sign combinations); further undecided ones keep the static rule.
pub const MAX_SEARCHED: usize = 8;

/// The static rule: `+1` if `y_i >= r_w / 2`, else `-1`, written into `out[i]`.
pub fn static_rule(p: &Params, obstacles: &[Obstacle], out: &mut [i8]) {
    let half = p.road_width / 2.0;
    for (o, l) in obstacles.iter().zip(out.iter_mut()) {
        *l = if o.y >= half { 1 } else { -1 };
    }
}

/// The side of obstacle `o` the ego is committed to, if any: `Some(1)` (pass below) when
/// the ego is laterally clear below it, `Some(-1)` (pass above) when clear above, provided
/// the ego is inside the obstacle's corridor window now, widened by half the two cars'
/// lengths: `x_i - d_rear - L <= x <= x_i + d_front + L`, `L = (ego_length +
/// obstacle_length) / 2`. "Laterally clear": `|y - y_i| >= (ego_width + obstacle_width) / 2`.
///
/// There the pulse already holds the boundary near its full depth, so the other sign asks
/// for the far side of the obstacle within a stage or two: the only way there is through
/// its footprint (the corridor has no lateral acceleration limit by default). In the
/// generated scenes, a switch of the rules to the other side of a car 6 m ahead in the next
/// lane gave a 193 m/s^2 lateral command and a collision with it (`docs/core.md`).
pub fn committed_side(p: &Params, ego: &State, o: &Obstacle) -> Option<i8> {
    let (len, wid) = p.contact_half_extents();
    let dx = ego[0] - o.x;
    let inside = dx >= -(p.d_rear + len) && dx <= p.d_front + len;
    let dy = ego[1] - o.y;
    // False for a NaN as well.
    let clear = dy.abs() >= wid;
    if !inside || !clear {
        return None;
    }
    Some(if dy < 0.0 { 1 } else { -1 })
}

/// Whether the ego fits on both sides of an obstacle at lateral position `y`
/// (`y - c >= y_lo` and `y + c <= y_hi`): only then is either sign possible.
pub fn either_side_possible(p: &Params, y: f64) -> bool {
    y - p.clearance >= p.y_lo() && y + p.clearance <= p.y_hi()
}

/// Per-obstacle pulse values along the reference rollout, computed once.
struct Sweep {
    n: usize,
    m: usize,
    /// Pulse p_{i,k}(x_k) per stage and obstacle.
    pulse: [[f64; MAX_OBSTACLES]; MAX_HORIZON],
}

impl Sweep {
    fn new(p: &Params, ego: &State, obstacles: &[Obstacle]) -> Self {
        let n = p.n.min(MAX_HORIZON);
        let m = obstacles.len().min(MAX_OBSTACLES);
        let mut s = Self {
            n,
            m,
            pulse: [[0.0; MAX_OBSTACLES]; MAX_HORIZON],
        };
        for (i, o) in obstacles.iter().take(m).enumerate() {
            for (k, row) in s.pulse.iter_mut().enumerate().take(n) {
                let x = ego[0] + ego[2] * k as f64 * p.dt;
                if let Some(v) = row.get_mut(i) {
                    *v = pulse_direct(p, o, k, x);
                }
            }
        }
        s
    }
}

/// The pulse p_{i,k}(x) with a numerically safe sigmoid.
fn pulse_direct(p: &Params, o: &Obstacle, k: usize, x: f64) -> f64 {
    let xi = crate::corridor::predict_x(p, o, k as f64 * p.dt);
    let sig = |z: f64| {
        if z >= 0.0 {
            1.0 / (1.0 + (-z).exp())
        } else {
            let e = z.exp();
            e / (1.0 + e)
        }
    };
    sig(p.slope * (x - (xi - p.d_rear))) - sig(p.slope * (x - (xi + p.d_front)))
}

/// Evaluation of one vector along the sweep.
#[derive(Debug, Clone, Copy)]
struct Score {
    free: f64,
    crossing: f64,
    first_bad: Option<(usize, u32)>,
}

fn score(p: &Params, sweep: &Sweep, obstacles: &[Obstacle], lambdas: &[i8]) -> Score {
    let (y_lo, y_hi) = (p.y_lo(), p.y_hi());
    let mut sc = Score {
        free: 0.0,
        crossing: 0.0,
        first_bad: None,
    };
    for (k, row) in sweep.pulse.iter().enumerate().take(sweep.n) {
        let (mut up, mut lo) = (y_hi, y_lo);
        let (mut up_by, mut lo_by) = (None, None);
        for ((o, &l), &pv) in obstacles
            .iter()
            .zip(lambdas.iter())
            .zip(row.iter())
            .take(sweep.m)
        {
            if l > 0 {
                let v = y_hi - (y_hi - (o.y - p.clearance)) * pv;
                if v < up {
                    up = v;
                    up_by = Some(o.id);
                }
            } else {
                let v = y_lo + ((o.y + p.clearance) - y_lo) * pv;
                if v > lo {
                    lo = v;
                    lo_by = Some(o.id);
                }
            }
        }
        let w = up - lo;
        if w >= 0.0 {
            sc.free += p.dt * w;
        } else {
            sc.crossing += p.dt * (-w);
            if sc.first_bad.is_none() {
                // Blame the obstacle that moved the boundary furthest from its edge value.
                let blame = match (up_by, lo_by) {
                    (Some(a), Some(b)) => {
                        if y_hi - up >= lo - y_lo {
                            a
                        } else {
                            b
                        }
                    }
                    (Some(a), None) => a,
                    (None, Some(b)) => b,
                    (None, None) => u32::MAX,
                };
                sc.first_bad = Some((k, blame));
            }
        }
    }
    sc
}

fn better(a: &Score, b: &Score) -> bool {
    match (a.first_bad.is_none(), b.first_bad.is_none()) {
        (true, false) => true,
        (false, true) => false,
        (true, true) => a.free > b.free + 1e-9,
        (false, false) => a.crossing < b.crossing - 1e-9,
    }
}

/// The rules' decision: the static rule, the side the ego is committed to for obstacles it
/// is beside or about to pass ([`committed_side`]), then (more than two lanes) the
/// efficiency check over the undecided middle-lane obstacles (committed ones are not
/// searched). Writes `out[i]` for `obstacles[i]`.
///
/// Undecided obstacles are those beside which the ego fits on both sides
/// ([`either_side_possible`]) and whose pulse is non-zero somewhere along the reference
/// rollout; at most [`MAX_SEARCHED`] of them (the earliest met) are searched over all sign
/// combinations, keeping the static rule on ties.
pub fn rules_lambda(p: &Params, ego: &State, obstacles: &[Obstacle], out: &mut [i8]) {
    static_rule(p, obstacles, out);
    let m = obstacles.len().min(out.len()).min(MAX_OBSTACLES);
    if m == 0 || !ego.iter().all(|v| v.is_finite()) {
        return;
    }
    // Obstacles the ego is beside or about to pass keep the side it is on.
    let mut committed = [false; MAX_OBSTACLES];
    for ((o, l), c) in obstacles
        .iter()
        .zip(out.iter_mut())
        .zip(committed.iter_mut())
    {
        if let Some(side) = committed_side(p, ego, o) {
            *l = side;
            *c = true;
        }
    }
    if p.n_lanes <= 2 {
        return;
    }
    let obstacles = obstacles.get(..m).unwrap_or(&[]);
    let sweep = Sweep::new(p, ego, obstacles);
    // Undecided obstacles, ordered by the first stage their pulse exceeds 1e-3.
    let mut cand = [(usize::MAX, 0usize); MAX_OBSTACLES];
    let mut nc = 0usize;
    for (i, o) in obstacles.iter().enumerate() {
        if !o.y.is_finite()
            || !either_side_possible(p, o.y)
            || committed.get(i).copied().unwrap_or(false)
        {
            continue;
        }
        let first = sweep
            .pulse
            .iter()
            .take(sweep.n)
            .position(|row| row.get(i).copied().unwrap_or(0.0) > 1e-3);
        if let (Some(k), Some(c)) = (first, cand.get_mut(nc)) {
            *c = (k, i);
            nc += 1;
        }
    }
    if nc == 0 {
        return;
    }
    let cand = cand.get_mut(..nc).unwrap_or(&mut []);
    cand.sort_unstable();
    let ns = nc.min(MAX_SEARCHED);
    let mut trial = [0i8; MAX_OBSTACLES];
    let trial = trial.get_mut(..m).unwrap_or(&mut []);
    trial.copy_from_slice(out.get(..m).unwrap_or(&[]));
    let base: [i8; MAX_OBSTACLES] = {
        let mut b = [0i8; MAX_OBSTACLES];
        for (d, s) in b.iter_mut().zip(trial.iter()) {
            *d = *s;
        }
        b
    };
    let mut best = score(p, &sweep, obstacles, trial);
    let mut best_mask: Option<u32> = None;
    for mask in 1u32..(1u32 << ns) {
        for (bit, &(_, i)) in cand.iter().take(ns).enumerate() {
            let flip = mask & (1 << bit) != 0;
            if let (Some(t), Some(&b0)) = (trial.get_mut(i), base.get(i)) {
                *t = if flip { -b0 } else { b0 };
            }
        }
        let sc = score(p, &sweep, obstacles, trial);
        if better(&sc, &best) {
            best = sc;
            best_mask = Some(mask);
        }
    }
    if let Some(mask) = best_mask {
        for (bit, &(_, i)) in cand.iter().take(ns).enumerate() {
            if mask & (1 << bit) != 0
                && let Some(l) = out.get_mut(i)
            {
                *l = -*l;
            }
        }
    }
}

/// Checks a lambda vector from the ego's current state: values, length, feasibility of the
/// corridor over the horizon, and that it never forces the ego through an obstacle.
///
/// "Through an obstacle": the ego overlaps the obstacle longitudinally now
/// (`|x - x_i| < (ego_length + obstacle_length) / 2`) and is on the side lambda forbids
/// (lambda = +1 needs `y < y_i`, lambda = -1 needs `y > y_i`), or lambda is not the side
/// the ego is committed to ([`committed_side`]): reaching the allowed side would cross the
/// obstacle's footprint. Feasibility: some longitudinal profile reachable under the ux
/// bounds keeps the corridor open at every stage ([`Feasibility::certify`]); the issue
/// names the certificate's stage (the first stage no reachable x keeps open) and the
/// obstacle [`blame`] picks there. A vector the test cannot decide passes.
pub fn check_lambda(
    p: &Params,
    ego: &State,
    obstacles: &[Obstacle],
    lambdas: &[i8],
) -> Result<(), LambdaIssue> {
    if lambdas.len() != obstacles.len() {
        return Err(LambdaIssue::WrongLength);
    }
    if let Some(index) = lambdas.iter().position(|&l| l != 1 && l != -1) {
        return Err(LambdaIssue::InvalidValue { index });
    }
    let (overlap, _) = p.contact_half_extents();
    for (o, &l) in obstacles.iter().zip(lambdas.iter()) {
        if (ego[0] - o.x).abs() < overlap {
            let wrong = if l > 0 { ego[1] >= o.y } else { ego[1] <= o.y };
            if wrong {
                return Err(LambdaIssue::ThroughObstacle { obstacle_id: o.id });
            }
        }
        if committed_side(p, ego, o).is_some_and(|side| side != l) {
            return Err(LambdaIssue::ThroughObstacle { obstacle_id: o.id });
        }
    }
    let m = obstacles.len().min(MAX_OBSTACLES);
    let obstacles = obstacles.get(..m).unwrap_or(&[]);
    let lambdas = lambdas.get(..m).unwrap_or(&[]);
    let mut corr = Corridor::new(p);
    corr.build(p, obstacles, lambdas);
    match Feasibility::certify(p, &corr, ego) {
        Some((stage, _)) => Err(LambdaIssue::Infeasible {
            stage,
            obstacle_id: blame(p, &corr, ego, obstacles, stage),
        }),
        None => Ok(()),
    }
}

/// The obstacle blamed for a certificate at `stage`: of the two obstacles defining the
/// boundaries at the constant-speed reference `x0 + vx0 k T` there, the one that moved its
/// boundary furthest from the road edge (`u32::MAX` for none).
fn blame(p: &Params, corr: &Corridor, ego: &State, obstacles: &[Obstacle], stage: usize) -> u32 {
    let x = ego[0] + ego[2] * stage as f64 * p.dt;
    let lat = corr.lateral(stage, x);
    let id = |i: usize| obstacles.get(i).map(|o| o.id);
    match (id(lat.upper_by), id(lat.lower_by)) {
        (Some(a), Some(b)) => {
            if p.y_hi() - lat.upper >= lat.lower - p.y_lo() {
                a
            } else {
                b
            }
        }
        (Some(a), None) => a,
        (None, Some(b)) => b,
        (None, None) => u32::MAX,
    }
}

/// The free-space measure `F` of a vector (m s) and its total crossing (m s), along the
/// reference rollout; exposed for tests, tools and the documentation.
pub fn free_space(p: &Params, ego: &State, obstacles: &[Obstacle], lambdas: &[i8]) -> (f64, f64) {
    let m = obstacles.len().min(lambdas.len()).min(MAX_OBSTACLES);
    let obstacles = obstacles.get(..m).unwrap_or(&[]);
    let sweep = Sweep::new(p, ego, obstacles);
    let sc = score(p, &sweep, obstacles, lambdas);
    (sc.free, sc.crossing)
}
