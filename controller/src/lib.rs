//! corra's controller library: the CorrA algorithm with no I/O, no clocks and no IPC
//! (corridor geometry, lambda rules and checks, constrained DDP, MPC step), plus the
//! system configuration shared by all processes.

pub mod baseline;
pub mod config;
pub mod corridor;
pub mod daemon;
pub mod feasibility;
pub mod lambda;
pub mod mpc;
pub mod problem;
pub mod solver;

pub use problem::{Control, Obstacle, Params, State};
/// The solvers keep their paths `controller::ddp` and `controller::ipddp`.
pub use solver::{ddp, ipddp};
