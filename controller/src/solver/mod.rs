//! The trajectory solvers of the MPC step: the active-set constrained DDP ([`ddp`]) and
//! the interior-point DDP that continues a capped solve ([`ipddp`]).

pub mod ddp;
pub mod ipddp;
