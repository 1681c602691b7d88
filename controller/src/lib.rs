//! The corra-controller daemon (threads, iceoryx2, sd_notify, the flight recorder,
//! cyclictest) around the algorithm of `corra_core`, configured by `corra_config`.
//!
//! The algorithm's modules and the configuration are re-exported under their former paths
//! (`controller::mpc`, `controller::config`, ...), so the daemon's users need one
//! dependency.

pub mod daemon;

pub use corra_config as config;
pub use corra_core::{
    Control, Obstacle, Params, State, baseline, corridor, ddp, feasibility, ipddp, lambda, mpc,
    problem, solution, solver, supervisor, vehicle,
};
