//! The trajectory solvers of the MPC step: the active-set constrained DDP ([`ddp`]), the
//! interior-point DDP that continues a capped solve ([`ipddp`]), and their tunables in
//! one struct ([`SolverSettings`], filled from the config's `[solver]` table by
//! [`crate::Params::from_config`]).

pub mod ddp;
pub mod ipddp;
pub mod settings;

pub use settings::{IpSettings, SolverSettings};
