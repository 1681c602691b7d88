//! MPC step: warm start from the previous plan shifted by the elapsed time, solve, hand
//! back the first control and the plan.
//!
//! SKELETON: signatures fixed for the other crates; the bodies are being written (issue 8).

use crate::problem::{Control, Obstacle, Params, State};
use shm_types::MAX_HORIZON;

/// Solver outcome.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolveStatus {
    Converged,
    IterationCap,
    TimeBudget,
    /// Bounds cross at `stage` (lower > upper) for control component `axis` (0 = ux, 1 = uy).
    Infeasible {
        stage: usize,
        axis: u8,
    },
}

impl SolveStatus {
    /// The shared-memory code (`shm_types::SOLVE_*`).
    pub fn code(&self) -> u32 {
        match self {
            Self::Converged => shm_types::SOLVE_CONVERGED,
            Self::IterationCap => shm_types::SOLVE_ITERATION_CAP,
            Self::TimeBudget => shm_types::SOLVE_TIME_BUDGET,
            Self::Infeasible { .. } => shm_types::SOLVE_INFEASIBLE,
        }
    }
}

/// A plan over the horizon, with the bounds used at each stage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plan {
    /// Steps used (N).
    pub n: usize,
    /// `n + 1` states.
    pub states: [State; MAX_HORIZON + 1],
    /// `n` controls.
    pub controls: [Control; MAX_HORIZON],
    /// `n` rows of [ux_lo, ux_hi, uy_lo, uy_hi] at the plan's states.
    pub bounds: [[f64; 4]; MAX_HORIZON],
}

impl Default for Plan {
    fn default() -> Self {
        Self {
            n: 0,
            states: [[0.0; 4]; MAX_HORIZON + 1],
            controls: [[0.0; 2]; MAX_HORIZON],
            bounds: [[0.0; 4]; MAX_HORIZON],
        }
    }
}

/// What one solve reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveInfo {
    pub status: SolveStatus,
    pub iterations: u32,
    pub cost: f64,
    pub solve_ns: u64,
}

/// A monotonic clock in ns, supplied by the caller (the library reads no clock itself).
pub trait Clock {
    fn now_ns(&self) -> u64;
}

/// A clock that never advances: no time budget (tests, replay, offline solves).
pub struct NoClock;

impl Clock for NoClock {
    fn now_ns(&self) -> u64 {
        0
    }
}

/// The MPC: owns the solver workspace (allocated once in `new`) and the previous plan.
pub struct Mpc {
    params: Params,
    plan: Plan,
}

impl Mpc {
    pub fn new(params: &Params) -> Self {
        Self {
            params: *params,
            plan: Plan::default(),
        }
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
        let _ = (ego, obstacles, lambdas, elapsed_s, clock);
        todo!("issue 8")
    }

    /// The plan of the last step.
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// Forget the previous plan (next step is a cold solve).
    pub fn reset(&mut self) {
        self.plan.n = 0;
    }
}
