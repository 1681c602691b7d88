//! The `corra-controller` daemon around the supervisor (`corra_core::supervisor`, the pure
//! step function): the fixed-period real-time loop and its helper threads ([`run`]), the
//! flight recorder and replay ([`recorder`]), systemd notification ([`notify`]), real-time
//! primitives ([`rt`]), a traffic generator for benchmarks and tests ([`traffic`]) and the
//! cyclictest comparison ([`bench`]). See `docs/controller.md`.

pub mod bench;
pub mod notify;
pub mod recorder;
pub mod rt;
pub mod run;
pub mod traffic;
pub mod triple;

pub use corra_core::supervisor::{Controller, Limits, StepCounters};
pub use run::{InputKind, RunOptions, RunSummary, run};
