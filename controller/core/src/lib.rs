//! The CorrA algorithm with no I/O, no clocks and no IPC: the problem parameters, the
//! sigmoid corridor, the lambda rules and checks, the feasibility test over every
//! reachable speed profile, the constrained DDP solvers, the MPC step, the potential-field
//! baseline, and the supervisor that turns a traffic frame and LLM advice into a command.
//!
//! The modules in dependency order: `problem` <- `corridor` <- `feasibility` <- `lambda`;
//! `solution` <- `solver` <- `mpc` <- {`baseline`, `supervisor`}. The `config` feature adds
//! `from_config` constructors from `corra_config`'s file types; without it the crate has
//! no serde and no toml. See `docs/architecture.md`.

pub mod baseline;
pub mod corridor;
pub mod feasibility;
pub mod lambda;
pub mod mpc;
pub mod problem;
pub mod solution;
pub mod solver;
pub mod supervisor;
pub mod vehicle;

pub use problem::{Control, Obstacle, Params, State};
/// The solvers keep their paths `corra_core::ddp` and `corra_core::ipddp`.
pub use solver::{ddp, ipddp};
