//! The solvers' tunables in one struct, [`SolverSettings`], with their defaults and the
//! measured reasons for them.
//!
//! [`crate::ddp::Ddp`] holds one (`Ddp::with_settings`, the public `settings` field) and
//! [`crate::ipddp::Ipddp`] holds its [`SolverSettings::ip`]. [`crate::Params::from_config`]
//! fills it from the config's `[solver]` table (the keys are listed in
//! `config::SolverConfig`); the iteration cap, the tolerance and the time budget are
//! per-solve limits and stay in [`crate::Params`].

#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

/// Default of [`SolverSettings::min_step`].
pub const MIN_STEP: f64 = 1.0 / 65536.0;
/// Default of [`SolverSettings::ls_resume`].
pub const LS_RESUME: f64 = 8.0;
/// Default of [`SolverSettings::retry_min_step`].
pub const RETRY_MIN_STEP: f64 = 1.0 / 64.0;
/// Default of [`SolverSettings::mu_start`].
pub const MU_START: f64 = 1e-6;
/// Default of [`SolverSettings::mu_max`].
pub const MU_MAX: f64 = 1e16;
/// Default of [`SolverSettings::mu_converged`].
pub const MU_CONVERGED: f64 = 1e-3;
/// Default of [`SolverSettings::infeasible_patience`].
pub const INFEASIBLE_PATIENCE: u32 = 4;
/// Default of [`SolverSettings::stall_patience`].
pub const STALL_PATIENCE: u32 = 1;
/// Default of [`SolverSettings::stop_decrease`].
pub const STOP_DECREASE: f64 = 1e-3;
/// Default [`SolverSettings::polish_warm_tol`].
pub const POLISH_WARM_TOL: f64 = 1e-6;
/// Default of [`SolverSettings::infeasible_on_fail`] (and of
/// `solver.stop_crossed_on_failed_search`).
pub const INFEASIBLE_ON_FAIL: bool = true;
/// The default cap of [`SolverSettings::pin_sweeps`]: one sweep per stage at N = 48 (a
/// sweep can move a contact by one stage).
pub const PIN_SWEEPS: u32 = 48;
/// Default of [`SolverSettings::curvature_step`].
pub const CURV_STEP: f64 = 1.0;

/// Every tunable of the active-set DDP ([`crate::ddp::Ddp`]) and, in [`SolverSettings::ip`],
/// of the interior-point polish ([`crate::ipddp::Ipddp`]). `Default` gives the measured
/// defaults below.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverSettings {
    /// Use the active uy bounds' curvature in the backward pass (Hessian of the
    /// Lagrangian; default on).
    pub curvature: bool,
    /// Full-step length below which the curvature is used (default [`CURV_STEP`]).
    pub curvature_step: f64,
    /// Use the curvature after any accepted step, not only after a full one (default off).
    pub curvature_any_alpha: bool,
    /// Feedback of QP-free components whose nominal sits on a bound follows that bound
    /// (the exact first-order model of the clamped rollout at eps -> 0). Off by default:
    /// the Q-minimising feedback makes better finite steps (measured at N = 48 with 9
    /// obstacles: cold solves at the iteration cap 29 % -> 17 %, iterations p50 33 -> 27),
    /// and the line search needs no exact slope (it accepts any decrease).
    pub follow_bounds: bool,
    /// Globalisation: the regularisation after the first failed line search (default
    /// [`MU_START`]).
    pub mu_start: f64,
    /// The regularisation's growth factor after a failed line search (default 10).
    pub mu_grow: f64,
    /// The regularisation's shrink factor after a success (default 0.25).
    pub mu_shrink: f64,
    /// The regularisation's cap: a solve whose regularisation would pass it has found no
    /// descent even with a vanishing step and stops (stalled, not converged; default
    /// [`MU_MAX`]).
    pub mu_max: f64,
    /// Convergence is only declared with at most this regularisation (default
    /// [`MU_CONVERGED`]).
    pub mu_converged: f64,
    /// Smallest line-search step (default [`MIN_STEP`], 2^-16). Steps far below 2^-10 are
    /// often the only ones that decrease the clamped rollout's cost where a component free
    /// at the nominal reaches its bound within the step (the bound moves with the state);
    /// stopping the search at 2^-10 turned those iterations into failures and raised the
    /// regularisation.
    pub min_step: f64,
    /// Line-search start: 0 (the default) starts every line search at the full step;
    /// `f > 0` starts it at `min(1, f * alpha)` with `alpha` the last accepted step
    /// (development tunable; off by default for the reason in `docs/core.md`).
    pub ls_start: f64,
    /// Where a line search goes after its full step fails: `min(1/2, f * alpha)` with
    /// `f` this (default [`LS_RESUME`]) and `alpha` the solve's last accepted step, then
    /// halving as before; 0 halves from 1/2. When that point is below the search's floor
    /// (`min_step`, or `retry_min_step` in a retry) only the full step is tried. With
    /// `ls_start = 0` (the default) the full step is always tried first (near the solution
    /// it converges); the steps between 1/2 and `f alpha` that plain halving would try
    /// first rarely pass after a short step. Measured (`docs/core.md`) with `f = 8`: the
    /// bench's 200 cold solves at N = 48 with 9 obstacles took 28 % fewer stage evaluations
    /// and 3 % more iterations (39 at the cap instead of 34), costs 0.6 % lower in
    /// geometric mean (18 solves worse by more than 1e-6, the worst 2.2x, 19 better); the
    /// closed loop's Table II warm p99 at N = 48 0.60-0.70 ms instead of 1.0-1.2, Table I
    /// 205 instead of 208 of 240, 0 collided runs. With `f = 16` one run of 240 collided
    /// (rear-ended during a long minimum-risk manoeuvre).
    pub ls_resume: f64,
    /// Smallest step of a line search in the iteration after one without an accepted step
    /// (default [`RETRY_MIN_STEP`]; at most `min_step`, it searches as deep as the
    /// first). Such a retry starts from the same nominal as the failed search, which went
    /// down to `min_step` (or, for a failed retry, to this floor); only the regularisation
    /// (raised, or lowered when that search's last complete trial moved less than the
    /// tolerance), the curvature flag (off after a failure) and the sweeps' pins differ.
    /// A shorter retry also has fewer chances to end on a trial below the tolerance, so
    /// `mu` is raised more often. Measured (`docs/core.md`) against full-depth retries: the
    /// bench's 200 cold solves at N = 48 with 9 obstacles took 24 % fewer stage
    /// evaluations for costs equal in geometric mean (1 - 2e-5; 9 solves worse by more
    /// than 1e-6, the worst by 5.5 %, 13 better); its warm steps are unchanged; the closed
    /// loop's Table II warm p99 at N = 48 fell from 1.6-1.7 to 1.0-1.2 ms, Table I
    /// 207 -> 208 of 240. A floor of 2^-10 found lower costs (geometric mean 0.991) but
    /// gave Table I 201.
    pub retry_min_step: f64,
    /// Active-set sweeps per iteration on the linearised problem (default [`PIN_SWEEPS`];
    /// 0 = off): after a backward pass, the linear model's trajectory under
    /// the new law (`ds' = A ds + B du` from `ds = 0`) is checked against every stage's
    /// linearised bounds; components it drives past a bound are pinned to that bound,
    /// active ones whose multiplier has the wrong sign along that trajectory are released,
    /// and the backward pass is redone from the last changed stage, until nothing changes
    /// (a full-horizon active set instead of one decided stage by stage at `ds = 0`) or
    /// this many sweeps. A set that does not settle is dropped (the stage-wise law is
    /// used, and the sweeps are off for the rest of that solve: in closed-loop steps at
    /// the iteration cap they ran to the cap nearly every iteration, ~1100 backward passes
    /// per solve); a settled one is the start of the next iteration's. Not in cold solves
    /// ([`crate::ddp::Ddp::next_solve_cold`]) nor while the nominal has crossed bounds. On
    /// by default (`docs/core.md`): with the plain minimum-risk manoeuvre, closed-loop runs
    /// collided with them on seeds 2 and 4 of six experiment seeds (2 runs with the sweeps
    /// alone, 3 with the earlier infeasible exit too); the manoeuvre's evasive target
    /// removed those collisions.
    pub pin_sweeps: u32,
    /// Settled pins carry over to the next solve (an MPC warm step), not only to the
    /// next iteration of the same solve (default on).
    pub pin_carry: bool,
    /// A solve whose iterate still has crossed bounds after this many consecutive
    /// iterations stops (status Infeasible; default [`INFEASIBLE_PATIENCE`]): the crossing
    /// is a property of the corridor, not of the iterate, and creeping on it would only
    /// spend the cycle's time.
    pub infeasible_patience: u32,
    /// A solve whose line search fails this many iterations in a row from a nominal
    /// that crosses no bound stops, stalled (status `IterationCap`, never `Converged`;
    /// 0 = off, default [`STALL_PATIENCE`]).
    pub stall_patience: u32,
    /// A line search that fails while the nominal has crossed bounds ends the solve as
    /// infeasible at once (default [`INFEASIBLE_ON_FAIL`], on; with a patience of 4 instead
    /// of 8 it makes the bench's infeasible warm steps ~4x cheaper; `docs/core.md`).
    pub infeasible_on_fail: bool,
    /// A solve from given controls that ends crossed is solved again from them with a first
    /// rollout that keeps the corridor open by the longitudinal control (default on; not
    /// used with a `uy` box): where a stage's corridor is closed at the rolled-out `x`, the
    /// previous stage's `ux` is moved (within its bounds, as little as it takes) to the
    /// nearest `x` where it is open, and that edge stays a bound of that stage's `ux` for
    /// the rest of the solve ([`crate::corridor::StageBounds::edge_ux`]; `docs/core.md`).
    pub corridor_edges: bool,
    /// A corridor edge ([`SolverSettings::corridor_edges`]) whose bound on a control ties
    /// with the contract's `ux` bound at the nominal (the plan accelerates or brakes at the
    /// limit right up to the edge) gives the backward pass its gradient wherever the linear
    /// model's step would cross it; the stage-wise law otherwise follows the contract's
    /// constant bound while the rollout clamps to the edge (default on; `docs/core.md`,
    /// step 5).
    pub edge_ties: bool,
    /// A failed line search from a plan within its bounds ends the solve, converged to
    /// first order, when the model's expected decrease along the full step
    /// (`-sum_k k_k' Q_u,k`) is at most this share of `1 + |cost|` (0 = off; default
    /// [`STOP_DECREASE`]; `Mpc::step` sets 0 for cold steps).
    pub stop_decrease: f64,
    /// The interior-point polish's KKT tolerance in warm MPC steps (default
    /// [`POLISH_WARM_TOL`]; [`crate::mpc::Mpc::step`] sets `ip.tol` from it for warm
    /// steps, cold ones keep `ip.tol`). A warm step's polish starts from the stalled
    /// DDP plan; the barrier levels below 1e-6 took 15-21 % of its iterations, and 6-21 %
    /// of the polishes (N = 24-48) did not reach 1e-8 within the warm cap (`docs/core.md`,
    /// interior-point polish).
    pub polish_warm_tol: f64,
    /// The warm MPC steps' polish sets its barrier by probing (`IpSettings::probing`;
    /// [`crate::mpc::Mpc::step`] sets it per step, cold steps keep `ip.probing`). From the
    /// stalled DDP plan of a warm step it takes about half the iterations of the barrier
    /// by levels; from the phase-1 starts of the reference set it left two problems
    /// unconverged in 200 iterations (`docs/core.md`, interior-point polish).
    pub polish_warm_probing: bool,
    /// The interior-point solver's settings (its iteration cap and, by
    /// [`SolverSettings::polish_warm_tol`], its tolerance are set per step by
    /// [`crate::mpc::Mpc::step`]).
    pub ip: IpSettings,
}

impl Default for SolverSettings {
    fn default() -> Self {
        Self {
            curvature: true,
            curvature_step: CURV_STEP,
            curvature_any_alpha: false,
            follow_bounds: false,
            mu_start: MU_START,
            mu_grow: 10.0,
            mu_shrink: 0.25,
            mu_max: MU_MAX,
            mu_converged: MU_CONVERGED,
            min_step: MIN_STEP,
            ls_start: 0.0,
            ls_resume: LS_RESUME,
            retry_min_step: RETRY_MIN_STEP,
            pin_sweeps: PIN_SWEEPS,
            pin_carry: true,
            infeasible_patience: INFEASIBLE_PATIENCE,
            stall_patience: STALL_PATIENCE,
            infeasible_on_fail: INFEASIBLE_ON_FAIL,
            corridor_edges: true,
            edge_ties: true,
            stop_decrease: STOP_DECREASE,
            polish_warm_tol: POLISH_WARM_TOL,
            polish_warm_probing: true,
            ip: IpSettings::default(),
        }
    }
}

/// Settings of [`crate::ipddp::Ipddp::solve`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IpSettings {
    /// Initial barrier parameter. 0.1: from the phase-1 starts of the reference set
    /// (`tests/core_reference.rs`), 1 left two problems creeping at the first barrier for
    /// 200 iterations, 0.01 four stalled on the way down.
    pub mu0: f64,
    /// KKT tolerance (absolute) and final barrier parameter.
    pub tol: f64,
    /// Iteration cap (backward passes).
    pub max_iterations: u32,
    /// Smallest initial slack.
    pub y_min: f64,
    /// Feasible variant: every iterate strictly inside the bounds (slacks `-c`); the
    /// start is the given controls clamped at `interior` of each bound's width inside.
    pub feasible: bool,
    pub interior: f64,
    /// The barrier falls once the barrier problem's KKT error is at most this multiple of
    /// `mu` (IPOPT's `kappa_eps`, 10 there and here). Each barrier level is only a step on
    /// the way to the final `tol`, which is still met at the last one (measured against
    /// 0.2 in `docs/core.md`, interior-point polish).
    pub barrier_drop: f64,
    /// The barrier is set at every iteration from the affine-scaling step (Mehrotra's
    /// probing, `docs/core.md`, interior-point polish) instead of falling by levels
    /// (`barrier_drop`). Only in the feasible variant (`feasible`; the other keeps the
    /// levels). Off by default (the cold polish and the solver on its own); the warm
    /// polish's is `SolverSettings::polish_warm_probing`.
    pub probing: bool,
}

impl Default for IpSettings {
    fn default() -> Self {
        Self {
            mu0: 0.1,
            tol: 1e-8,
            max_iterations: 200,
            y_min: 1e-2,
            feasible: true,
            interior: 1e-3,
            barrier_drop: 10.0,
            probing: false,
        }
    }
}
