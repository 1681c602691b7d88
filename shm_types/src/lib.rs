//! The types that cross process boundaries in corra, and the small pieces of
//! infrastructure that every crate of the workspace shares.
//!
//! Every payload is `#[repr(C)]`, `Copy`, `ZeroCopySend`, has no implicit padding and holds
//! only integers, floats and fixed arrays (no `Option`, no `heapless::Vec`, no enums whose
//! discriminant could be invalid in shared memory: codes are plain integers with named
//! constants). Every payload derives `bytemuck::Pod`, whose derive rejects a type with
//! padding at compile time, so byte views of the payloads (the controller's flight
//! recorder) need no `unsafe`. Each payload type pins its iceoryx2 type name, which carries the schema
//! version, so a process built against another schema fails to open the service
//! (`IncompatibleTypes`) instead of misreading bytes.
//!
//! The [`ipc`] module holds the one definition of the services' QoS (which must match
//! exactly between creator and opener) and of node creation with iceoryx2's own signal
//! handling disabled, so that all three processes open the services the same way.
//!
//! [`car_wire`] is the UDP datagram that carries the car's command
//! ([`ControlCommand::car`]) to a vehicle, and the receiver rule a car applies to it.
//!
//! [`alloc_count`] is the counting global allocator that the binaries and the allocation
//! tests install (shm_types is the one crate that every process and test links, and it
//! does not link the solver). [`rng`] is the seeded generator of the benchmarks' scenes,
//! the simulator's noise and the tests' random inputs.

#![allow(
    clippy::indexing_slicing,
    reason = "the accessors index the fixed arrays with counts clamped to their lengths"
)]

pub mod alloc_count;
pub mod car_wire;
#[cfg(feature = "ipc")]
pub mod ipc;
pub mod path_limits;
pub mod record;
pub mod rng;

use bytemuck::{Pod, Zeroable};
#[cfg(feature = "ipc")]
use iceoryx2::prelude::ZeroCopySend;

/// Version of the shared-memory schema of the frame, advice and health payloads (their
/// `schema` field and the `.vN` of their type names). Bump on any change of their layouts.
pub const SCHEMA_VERSION: u32 = 1;

/// Version of the [`ControlCommand`] layout (its `schema` field and the `.vN` of its type
/// name). A version of its own: version 2 added [`ControlCommand::car`]; readers of frames,
/// advice and health records keep working unchanged, and every reader of commands built
/// against version 1 is refused by iceoryx2 instead of misreading.
pub const CONTROL_COMMAND_SCHEMA: u32 = 2;

/// Most obstacles a traffic frame, an advice or a command can carry. The paper's cases use
/// up to 9; a 1024-byte Vicon datagram holds 13 objects (ego + 12). 16 leaves headroom while
/// keeping a frame near 1.3 KiB.
pub const MAX_OBSTACLES: usize = 16;

/// Most steps of a planning horizon. The paper's horizons are 24..48 steps at T = 0.25 s;
/// 64 allows 16 s at 0.25 s or 6.4 s at 0.1 s.
pub const MAX_HORIZON: usize = 64;

/// Most metrics one health record carries.
pub const MAX_METRICS: usize = 48;

/// Bytes of a metric name (ASCII, NUL padded).
pub const METRIC_NAME_LEN: usize = 24;

/// Bytes of a short free-text detail (ASCII, NUL padded).
pub const DETAIL_LEN: usize = 48;

/// Service names (relative to the configured iceoryx2 prefix).
pub mod service {
    /// Traffic frames from `vicon-ingest`, at the Vicon rate.
    pub const TRAFFIC_FRAME: &str = "corra/traffic_frame";
    /// Lambda advice from `llm-bridge`, on decision and as a ~10 Hz heartbeat.
    pub const LAMBDA_ADVICE: &str = "corra/lambda_advice";
    /// Commands and plans from `corra-controller`, every period.
    pub const CONTROL_COMMAND: &str = "corra/control_command";
    /// Health records of all processes (each process is one publisher).
    pub const HEALTH: &str = "corra/health";
}

// ---------------------------------------------------------------------------------------
// Traffic frame
// ---------------------------------------------------------------------------------------

/// Per-object flag: the pose was measured in this frame and passed every check.
pub const OBJ_VALID: u32 = 1 << 0;
/// Per-object flag: the object was missing from the frame or its pose repeated bit for bit.
pub const OBJ_OCCLUDED: u32 = 1 << 1;
/// Per-object flag: the last measurement was rejected as an outlier (speed/accel limit).
pub const OBJ_OUTLIER: u32 = 1 << 2;
/// Per-object flag: velocity/acceleration come from too few samples to be trusted.
pub const OBJ_WARMING_UP: u32 = 1 << 3;

/// One object (ego or obstacle) in the road frame: x along the road, y lateral from the
/// right road edge, SI units.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable)]
#[cfg_attr(
    feature = "ipc",
    derive(ZeroCopySend),
    type_name("corra.ObjectState.v1")
)]
pub struct ObjectState {
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    pub ax: f64,
    pub ay: f64,
    /// Heading in the road frame, rad, unwrapped (continuous across +-pi).
    pub yaw: f64,
    /// Time since this object's last valid measurement, ns (0 when measured in this frame).
    pub age_ns: u64,
    /// Stable obstacle id (from configuration); 0 for the ego.
    pub id: u32,
    /// `OBJ_*` bits.
    pub flags: u32,
}

impl ObjectState {
    pub fn is_valid(&self) -> bool {
        self.flags & OBJ_VALID != 0
    }
}

/// Frame source codes.
pub const SOURCE_UDP: u32 = 1;
pub const SOURCE_REPLAY: u32 = 2;
pub const SOURCE_SIM: u32 = 3;

/// One assembled motion-capture frame in the road frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
#[cfg_attr(
    feature = "ipc",
    derive(ZeroCopySend),
    type_name("corra.TrafficFrame.v1")
)]
pub struct TrafficFrame {
    pub schema: u32,
    /// Number of used entries in `obstacles`.
    pub n_obstacles: u32,
    /// Publisher's sequence number, +1 per frame.
    pub seq: u64,
    /// CLOCK_MONOTONIC when the frame was complete, ns.
    pub stamp_ns: u64,
    /// Vicon frame number the frame was assembled from.
    pub vicon_frame: u64,
    /// `SOURCE_*`.
    pub source: u32,
    pub _reserved: u32,
    pub ego: ObjectState,
    pub obstacles: [ObjectState; MAX_OBSTACLES],
}

impl Default for TrafficFrame {
    fn default() -> Self {
        Self {
            schema: SCHEMA_VERSION,
            n_obstacles: 0,
            seq: 0,
            stamp_ns: 0,
            vicon_frame: 0,
            source: 0,
            _reserved: 0,
            ego: ObjectState::default(),
            obstacles: [ObjectState::default(); MAX_OBSTACLES],
        }
    }
}

impl TrafficFrame {
    /// The used obstacle entries (`n_obstacles` clamped to capacity).
    pub fn obstacles(&self) -> &[ObjectState] {
        let n = (self.n_obstacles as usize).min(MAX_OBSTACLES);
        &self.obstacles[..n]
    }
}

// ---------------------------------------------------------------------------------------
// Lambda advice
// ---------------------------------------------------------------------------------------

/// Advice source codes.
pub const ADVICE_LLM: u32 = 1;
pub const ADVICE_RULES: u32 = 2;
pub const ADVICE_FALLBACK: u32 = 3;

/// Advice reason codes (why this advice has the source it has).
pub const REASON_OK: u32 = 0;
pub const REASON_NO_LLM_CONFIGURED: u32 = 1;
pub const REASON_LLM_TIMEOUT: u32 = 2;
pub const REASON_LLM_HTTP_ERROR: u32 = 3;
pub const REASON_LLM_INVALID_ANSWER: u32 = 4;
pub const REASON_NO_FRAME: u32 = 5;
pub const REASON_LLM_TRANSPORT: u32 = 6;

/// One lambda value for one obstacle, keyed by the obstacle id.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Pod, Zeroable)]
#[cfg_attr(
    feature = "ipc",
    derive(ZeroCopySend),
    type_name("corra.LambdaEntry.v1")
)]
pub struct LambdaEntry {
    pub obstacle_id: u32,
    /// +1: pass below (right of) the obstacle; -1: pass above (left of) it.
    pub lambda: i32,
}

/// A lambda vector proposed by the LLM bridge.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
#[cfg_attr(
    feature = "ipc",
    derive(ZeroCopySend),
    type_name("corra.LambdaAdvice.v1")
)]
pub struct LambdaAdvice {
    pub schema: u32,
    /// Number of used entries in `entries`.
    pub n: u32,
    /// +1 per published sample (decisions and heartbeats).
    pub seq: u64,
    /// +1 per new decision; heartbeats repeat it.
    pub decision_seq: u64,
    /// `seq` of the traffic frame the decision was based on.
    pub frame_seq: u64,
    /// Vicon frame number of that traffic frame.
    pub vicon_frame: u64,
    /// CLOCK_MONOTONIC when the decision was made, ns.
    pub decided_ns: u64,
    /// CLOCK_MONOTONIC when this sample was published, ns.
    pub heartbeat_ns: u64,
    /// `ADVICE_*`.
    pub source: u32,
    /// `REASON_*`.
    pub reason: u32,
    pub entries: [LambdaEntry; MAX_OBSTACLES],
    /// Short ASCII detail (model name or rejection reason), NUL padded.
    pub detail: [u8; DETAIL_LEN],
}

impl Default for LambdaAdvice {
    fn default() -> Self {
        Self {
            schema: SCHEMA_VERSION,
            n: 0,
            seq: 0,
            decision_seq: 0,
            frame_seq: 0,
            vicon_frame: 0,
            decided_ns: 0,
            heartbeat_ns: 0,
            source: 0,
            reason: 0,
            entries: [LambdaEntry::default(); MAX_OBSTACLES],
            detail: [0; DETAIL_LEN],
        }
    }
}

impl LambdaAdvice {
    pub fn entries(&self) -> &[LambdaEntry] {
        let n = (self.n as usize).min(MAX_OBSTACLES);
        &self.entries[..n]
    }

    /// The advised lambda for an obstacle id, if the advice has one.
    pub fn lambda_for(&self, obstacle_id: u32) -> Option<i32> {
        self.entries()
            .iter()
            .find(|e| e.obstacle_id == obstacle_id)
            .map(|e| e.lambda)
    }
}

// ---------------------------------------------------------------------------------------
// Control command
// ---------------------------------------------------------------------------------------

/// Solver status codes (mirrors `controller::ddp::SolveStatus`).
pub const SOLVE_CONVERGED: u32 = 1;
pub const SOLVE_ITERATION_CAP: u32 = 2;
pub const SOLVE_TIME_BUDGET: u32 = 3;
pub const SOLVE_INFEASIBLE: u32 = 4;
pub const SOLVE_NOT_RUN: u32 = 5;

/// Controller mode codes.
pub const MODE_NORMAL: u32 = 1;
/// Braking within limits towards the nearest lane centre, or an evasive lateral target
/// when braking there would meet traffic: stale frame, invalid ego, infeasible corridor.
pub const MODE_MINIMUM_RISK: u32 = 2;
/// No frame received yet: zero command.
pub const MODE_WAITING: u32 = 3;

/// Why the controller entered or stays in its mode (`CMD_REASON_*`).
pub const CMD_REASON_OK: u32 = 0;
pub const CMD_REASON_STALE_FRAME: u32 = 1;
pub const CMD_REASON_INVALID_EGO: u32 = 2;
pub const CMD_REASON_INFEASIBLE: u32 = 3;
pub const CMD_REASON_NO_FRAME: u32 = 4;

/// Per-obstacle lambda source codes used by the controller.
pub const LAMBDA_SRC_LLM: u32 = 1;
pub const LAMBDA_SRC_RULES: u32 = 2;

/// Why the controller did not use the LLM's value (`LREASON_*`).
pub const LREASON_USED: u32 = 0;
pub const LREASON_NO_ADVICE: u32 = 1;
pub const LREASON_STALE: u32 = 2;
pub const LREASON_ID_MISMATCH: u32 = 3;
pub const LREASON_UNSAFE: u32 = 4;
pub const LREASON_INFEASIBLE: u32 = 5;
pub const LREASON_NOT_LLM: u32 = 6;

/// The lambda the controller used for one obstacle, and why.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Pod, Zeroable)]
#[cfg_attr(
    feature = "ipc",
    derive(ZeroCopySend),
    type_name("corra.LambdaUsed.v1")
)]
pub struct LambdaUsed {
    pub obstacle_id: u32,
    pub lambda: i32,
    /// `LAMBDA_SRC_*`.
    pub source: u32,
    /// `LREASON_*`.
    pub reason: u32,
}

/// A car's command: what a vehicle's motor and steering controllers take, computed from
/// the plan by the tracking law (`corra_core::vehicle`). Signs in the road frame: positive
/// steering turns towards +y (left in the direction of travel).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable)]
#[cfg_attr(
    feature = "ipc",
    derive(ZeroCopySend),
    type_name("corra.CarCommand.v1")
)]
pub struct CarCommand {
    /// Longitudinal acceleration to apply now, m/s^2.
    pub accel: f64,
    /// Front-wheel steering angle to apply now, rad.
    pub steer: f64,
    /// Speed the car should have one plan step from now, m/s.
    pub speed: f64,
    /// 1: computed this cycle from a plan; 0: no valid command (the car must stop).
    pub valid: u32,
    pub _pad: u32,
}

/// The controller's output every period: the control to apply now and the whole plan.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
#[cfg_attr(
    feature = "ipc",
    derive(ZeroCopySend),
    type_name("corra.ControlCommand.v2")
)]
pub struct ControlCommand {
    pub schema: u32,
    /// `MODE_*`.
    pub mode: u32,
    pub seq: u64,
    /// CLOCK_MONOTONIC at the start of the cycle that computed this command, ns.
    pub stamp_ns: u64,
    /// `seq` of the traffic frame used (0: none).
    pub frame_seq: u64,
    /// `seq` of the lambda advice used (0: none).
    pub advice_seq: u64,
    /// Age of that frame at the cycle start, ns.
    pub frame_age_ns: u64,
    /// Age of that advice's heartbeat at the cycle start, ns (u64::MAX: none).
    pub advice_age_ns: u64,
    /// Solver wall time, ns.
    pub solve_ns: u64,
    /// Control to apply now, m/s^2.
    pub ux: f64,
    pub uy: f64,
    /// Cost of the plan.
    pub cost: f64,
    /// Plan step T, s.
    pub dt: f64,
    /// `SOLVE_*`.
    pub solve_status: u32,
    pub iterations: u32,
    /// Horizon steps N of the plan.
    pub horizon: u32,
    /// `CMD_REASON_*`.
    pub reason: u32,
    /// For `SOLVE_INFEASIBLE`: the first stage whose bounds cross (else 0).
    pub infeasible_stage: u32,
    pub n_obstacles: u32,
    pub lambda: [LambdaUsed; MAX_OBSTACLES],
    /// Planned states [x, y, vx, vy], `horizon + 1` rows used.
    pub plan_states: [[f64; 4]; MAX_HORIZON + 1],
    /// Planned controls [ux, uy], `horizon` rows used.
    pub plan_controls: [[f64; 2]; MAX_HORIZON],
    /// The car's command for this cycle (schema 2). `valid = 0` until the tracking law
    /// computes it for a configured vehicle; a receiver then stops the car.
    pub car: CarCommand,
}

impl Default for ControlCommand {
    fn default() -> Self {
        Self {
            schema: CONTROL_COMMAND_SCHEMA,
            mode: MODE_WAITING,
            seq: 0,
            stamp_ns: 0,
            frame_seq: 0,
            advice_seq: 0,
            frame_age_ns: 0,
            advice_age_ns: u64::MAX,
            solve_ns: 0,
            ux: 0.0,
            uy: 0.0,
            cost: 0.0,
            dt: 0.0,
            solve_status: SOLVE_NOT_RUN,
            iterations: 0,
            horizon: 0,
            reason: CMD_REASON_NO_FRAME,
            infeasible_stage: 0,
            n_obstacles: 0,
            lambda: [LambdaUsed::default(); MAX_OBSTACLES],
            plan_states: [[0.0; 4]; MAX_HORIZON + 1],
            plan_controls: [[0.0; 2]; MAX_HORIZON],
            car: CarCommand::default(),
        }
    }
}

// ---------------------------------------------------------------------------------------
// Health
// ---------------------------------------------------------------------------------------

/// Process codes of a health record.
pub const PROC_VICON_INGEST: u32 = 1;
pub const PROC_CONTROLLER: u32 = 2;
pub const PROC_LLM_BRIDGE: u32 = 3;

/// Process state codes.
pub const STATE_STARTING: u32 = 1;
pub const STATE_RUNNING: u32 = 2;
/// Running, but something is degraded (e.g. real-time setup failed, LLM failing).
pub const STATE_DEGRADED: u32 = 3;
pub const STATE_STOPPING: u32 = 4;

/// One named figure of a health record.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, Pod, Zeroable)]
#[cfg_attr(feature = "ipc", derive(ZeroCopySend), type_name("corra.Metric.v1"))]
pub struct Metric {
    /// ASCII name, NUL padded (e.g. `wake_p99_us`).
    pub name: [u8; METRIC_NAME_LEN],
    pub value: f64,
}

impl Metric {
    /// A metric; the name is cut to `METRIC_NAME_LEN` bytes.
    pub fn new(name: &str, value: f64) -> Self {
        Self {
            name: fixed_ascii(name),
            value,
        }
    }

    pub fn name(&self) -> &str {
        ascii_str(&self.name)
    }
}

/// A process's health record, published at ~10 Hz. The metrics are named so that a
/// generic monitor (`corra top`) shows every process without knowing its figures.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
#[cfg_attr(feature = "ipc", derive(ZeroCopySend), type_name("corra.Health.v1"))]
pub struct Health {
    pub schema: u32,
    /// `PROC_*`.
    pub process: u32,
    pub pid: u32,
    /// `STATE_*`.
    pub state: u32,
    pub seq: u64,
    /// CLOCK_MONOTONIC at publication, ns.
    pub stamp_ns: u64,
    pub uptime_ns: u64,
    pub n_metrics: u32,
    pub _reserved: u32,
    pub metrics: [Metric; MAX_METRICS],
    /// Short ASCII status text, NUL padded.
    pub detail: [u8; DETAIL_LEN],
}

impl Default for Health {
    fn default() -> Self {
        Self {
            schema: SCHEMA_VERSION,
            process: 0,
            pid: 0,
            state: STATE_STARTING,
            seq: 0,
            stamp_ns: 0,
            uptime_ns: 0,
            n_metrics: 0,
            _reserved: 0,
            metrics: [Metric::default(); MAX_METRICS],
            detail: [0; DETAIL_LEN],
        }
    }
}

impl Health {
    pub fn metrics(&self) -> &[Metric] {
        let n = (self.n_metrics as usize).min(MAX_METRICS);
        &self.metrics[..n]
    }

    /// Sets a metric by name (replacing an existing one); returns false when full.
    pub fn set(&mut self, name: &str, value: f64) -> bool {
        let key = fixed_ascii::<METRIC_NAME_LEN>(name);
        let n = (self.n_metrics as usize).min(MAX_METRICS);
        if let Some(m) = self.metrics[..n].iter_mut().find(|m| m.name == key) {
            m.value = value;
            return true;
        }
        if n == MAX_METRICS {
            return false;
        }
        self.metrics[n] = Metric { name: key, value };
        self.n_metrics = (n + 1) as u32;
        true
    }

    pub fn get(&self, name: &str) -> Option<f64> {
        self.metrics()
            .iter()
            .find(|m| m.name() == name)
            .map(|m| m.value)
    }

    pub fn set_detail(&mut self, text: &str) {
        self.detail = fixed_ascii(text);
    }

    pub fn detail(&self) -> &str {
        ascii_str(&self.detail)
    }
}

/// Copies the ASCII-printable prefix of `s` into a NUL-padded array, cut to `N` bytes;
/// other characters become `?`.
pub fn fixed_ascii<const N: usize>(s: &str) -> [u8; N] {
    let mut out = [0u8; N];
    for (o, c) in out.iter_mut().zip(s.bytes()) {
        *o = if (0x20..0x7f).contains(&c) { c } else { b'?' };
    }
    out
}

/// The text of a NUL-padded ASCII array (up to the first NUL; "" if not UTF-8).
pub fn ascii_str(bytes: &[u8]) -> &str {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    std::str::from_utf8(&bytes[..end]).unwrap_or("")
}

// The layout tests also exercise each type through iceoryx2 (the `ipc` feature, on by
// default).
#[cfg(test)]
mod tests;
