//! Vicon ingest for corra: the Vicon Tracker UDP object stream parser ([`datagram`]),
//! frame assembly with roles, occlusion and counters ([`assemble`]), per-object state
//! estimation ([`estimate`]), the sources (live UDP, replay log [`replay`], and the
//! built-in traffic simulator [`sim`] driven by [`scenario`] files) and the process's
//! health record ([`health`]). The binary `vicon-ingest` wires them to iceoryx2.
//!
//! User documentation: `docs/ingest.md`.

pub mod assemble;
pub mod car_link;
pub mod datagram;
pub mod estimate;
pub mod health;
pub mod replay;
pub mod scenario;
pub mod sim;
pub mod source;

/// Service on which `vicon-ingest --source sim` publishes the simulator's ground truth
/// (type `shm_types::TrafficFrame`, same "latest value" QoS as the traffic frames).
pub const SIM_TRUTH_SERVICE: &str = "corra/sim_truth";
