//! The `corra-controller` daemon: the pure step function ([`step`]), the fixed-period
//! real-time loop and its helper threads ([`run`]), the flight recorder and replay
//! ([`recorder`]), systemd notification ([`notify`]), real-time primitives ([`rt`]),
//! a traffic generator for benchmarks and tests
//! ([`traffic`]) and the cyclictest comparison ([`bench`]). See `docs/controller.md`.

pub mod bench;
pub mod notify;
pub mod recorder;
pub mod rt;
pub mod run;
pub mod step;
pub mod traffic;
pub mod triple;

pub use run::{InputKind, RunOptions, RunSummary, run};
pub use step::{Controller, Limits, StepCounters};
