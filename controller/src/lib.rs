//! corra's controller library: the CorrA algorithm with no I/O, no clocks and no IPC
//! (corridor geometry, lambda rules and checks, constrained DDP, MPC step), plus the
//! system configuration shared by all processes.

pub mod baseline;
pub mod config;
pub mod corridor;
pub mod daemon;
pub mod ddp;
pub mod feasibility;
pub mod ipddp;
pub mod lambda;
pub mod mpc;
pub mod problem;

pub use problem::{Control, Obstacle, Params, State};
