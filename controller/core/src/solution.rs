//! What a solve returns (the plan, its status and counts) and the clock a solve's time
//! budget reads: shared by the solvers, the MPC and the supervisor, so that none of them
//! imports another for these types.

use crate::problem::{Control, State};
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
