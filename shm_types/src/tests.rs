#![cfg(feature = "ipc")]
#![allow(clippy::field_reassign_with_default)]

//! Layout tests: sizes, alignments and field offsets are pinned, so reordering a field,
//! adding one, or introducing implicit padding fails here. Round-trip tests send every type
//! through a real iceoryx2 publish/subscribe service.

use super::*;
use core::mem::{align_of, offset_of, size_of};

/// Sum of the field sizes equals the type size: no implicit padding anywhere.
macro_rules! assert_no_padding {
    ($t:ty, $($f:ident : $ft:ty),+ $(,)?) => {{
        let sum = 0 $(+ size_of::<$ft>())+;
        assert_eq!(sum, size_of::<$t>(), concat!(stringify!($t), " has implicit padding"));
        // Each field is placed right after the previous one.
        let mut expect = 0usize;
        $(
            assert_eq!(offset_of!($t, $f), expect, concat!(stringify!($t), ".", stringify!($f), " moved"));
            expect += size_of::<$ft>();
        )+
        let _ = expect;
    }};
}

#[test]
fn object_state_layout() {
    assert_eq!(size_of::<ObjectState>(), 72);
    assert_eq!(align_of::<ObjectState>(), 8);
    assert_no_padding!(ObjectState,
        x: f64, y: f64, vx: f64, vy: f64, ax: f64, ay: f64, yaw: f64,
        age_ns: u64, id: u32, flags: u32);
}

#[test]
fn traffic_frame_layout() {
    assert_eq!(size_of::<TrafficFrame>(), 40 + 72 * (1 + MAX_OBSTACLES));
    assert_eq!(align_of::<TrafficFrame>(), 8);
    assert_no_padding!(TrafficFrame,
        schema: u32, n_obstacles: u32, seq: u64, stamp_ns: u64, vicon_frame: u64,
        source: u32, _reserved: u32, ego: ObjectState,
        obstacles: [ObjectState; MAX_OBSTACLES]);
}

#[test]
fn lambda_advice_layout() {
    assert_eq!(size_of::<LambdaEntry>(), 8);
    assert_no_padding!(LambdaEntry, obstacle_id: u32, lambda: i32);
    assert_eq!(
        size_of::<LambdaAdvice>(),
        64 + 8 * MAX_OBSTACLES + DETAIL_LEN
    );
    assert_eq!(align_of::<LambdaAdvice>(), 8);
    assert_no_padding!(LambdaAdvice,
        schema: u32, n: u32, seq: u64, decision_seq: u64, frame_seq: u64, vicon_frame: u64,
        decided_ns: u64, heartbeat_ns: u64, source: u32, reason: u32,
        entries: [LambdaEntry; MAX_OBSTACLES], detail: [u8; DETAIL_LEN]);
}

#[test]
fn control_command_layout() {
    assert_eq!(size_of::<LambdaUsed>(), 16);
    assert_no_padding!(LambdaUsed, obstacle_id: u32, lambda: i32, source: u32, reason: u32);
    assert_eq!(size_of::<CarCommand>(), 32);
    assert_no_padding!(CarCommand, accel: f64, steer: f64, speed: f64, valid: u32, _pad: u32);
    assert_eq!(align_of::<ControlCommand>(), 8);
    assert_no_padding!(ControlCommand,
        schema: u32, mode: u32, seq: u64, stamp_ns: u64, frame_seq: u64, advice_seq: u64,
        frame_age_ns: u64, advice_age_ns: u64, solve_ns: u64, ux: f64, uy: f64, cost: f64,
        dt: f64, solve_status: u32, iterations: u32, horizon: u32, reason: u32,
        infeasible_stage: u32, n_obstacles: u32, lambda: [LambdaUsed; MAX_OBSTACLES],
        plan_states: [[f64; 4]; MAX_HORIZON + 1], plan_controls: [[f64; 2]; MAX_HORIZON],
        car: CarCommand);
    assert_eq!(
        size_of::<ControlCommand>(),
        120 + 16 * MAX_OBSTACLES + 32 * (MAX_HORIZON + 1) + 16 * MAX_HORIZON + 32
    );
    assert_eq!(offset_of!(ControlCommand, car), 3480);
    assert_eq!(ControlCommand::default().schema, CONTROL_COMMAND_SCHEMA);
    assert_eq!(ControlCommand::default().car, CarCommand::default());
}

#[test]
fn health_layout() {
    assert_eq!(size_of::<Metric>(), 32);
    assert_no_padding!(Metric, name: [u8; METRIC_NAME_LEN], value: f64);
    assert_eq!(align_of::<Health>(), 8);
    assert_no_padding!(Health,
        schema: u32, process: u32, pid: u32, state: u32, seq: u64, stamp_ns: u64,
        uptime_ns: u64, n_metrics: u32, _reserved: u32, metrics: [Metric; MAX_METRICS],
        detail: [u8; DETAIL_LEN]);
}

#[test]
fn type_names_carry_the_schema_version() {
    use iceoryx2::prelude::ZeroCopySend;
    // SAFETY: type_name only returns the pinned static string.
    let names = unsafe {
        [
            TrafficFrame::type_name(),
            LambdaAdvice::type_name(),
            ControlCommand::type_name(),
            Health::type_name(),
        ]
    };
    assert_eq!(
        names,
        [
            "corra.TrafficFrame.v1",
            "corra.LambdaAdvice.v1",
            "corra.ControlCommand.v2",
            "corra.Health.v1"
        ]
    );
    // Each name carries its type's schema: the command has its own version, the others
    // share SCHEMA_VERSION.
    let versions = [
        SCHEMA_VERSION,
        SCHEMA_VERSION,
        CONTROL_COMMAND_SCHEMA,
        SCHEMA_VERSION,
    ];
    for (n, v) in names.iter().zip(versions) {
        assert!(n.ends_with(&format!(".v{v}")), "{n} does not carry .v{v}");
    }
    assert_eq!(TrafficFrame::default().schema, SCHEMA_VERSION);
    assert_eq!(LambdaAdvice::default().schema, SCHEMA_VERSION);
    assert_eq!(Health::default().schema, SCHEMA_VERSION);
}

#[test]
fn health_metrics_set_get_and_capacity() {
    let mut h = Health::default();
    assert!(h.set("wake_p99_us", 12.5));
    assert!(h.set("wake_p99_us", 13.0));
    assert_eq!(h.n_metrics, 1);
    assert_eq!(h.get("wake_p99_us"), Some(13.0));
    assert_eq!(h.get("missing"), None);
    for i in 1..MAX_METRICS {
        assert!(h.set(&format!("m{i}"), i as f64));
    }
    assert!(!h.set("one_too_many", 1.0));
    assert_eq!(h.metrics().len(), MAX_METRICS);
    h.set_detail("ok \u{e9}");
    assert_eq!(h.detail(), "ok ??");
}

#[test]
fn advice_lookup_is_by_id_not_position() {
    let mut a = LambdaAdvice::default();
    a.n = 2;
    a.entries[0] = LambdaEntry {
        obstacle_id: 7,
        lambda: -1,
    };
    a.entries[1] = LambdaEntry {
        obstacle_id: 3,
        lambda: 1,
    };
    assert_eq!(a.lambda_for(3), Some(1));
    assert_eq!(a.lambda_for(7), Some(-1));
    assert_eq!(a.lambda_for(0), None);
    a.n = 99; // a corrupt count never reads past capacity
    assert_eq!(a.entries().len(), MAX_OBSTACLES);
}

/// A private iceoryx2 prefix and root path for one test, removed on drop.
struct TestIpc {
    cfg: iceoryx2::prelude::Config,
    root: std::path::PathBuf,
}

impl TestIpc {
    fn new(tag: &str) -> Self {
        let unique = format!("corra_t{}_{}_", std::process::id(), tag);
        let root = std::env::temp_dir().join(format!("{unique}iox2/"));
        let cfg = ipc::config(&unique, &format!("{}/", root.display())).expect("config");
        Self { cfg, root }
    }
}

impl Drop for TestIpc {
    fn drop(&mut self) {
        // The test's nodes are gone (declared after `TestIpc`): the global management
        // segment in /dev/shm goes too.
        let removed = ipc::remove_global_mgmt_if_unused(&self.cfg);
        let _ = std::fs::remove_dir_all(&self.root);
        if !std::thread::panicking() {
            assert!(
                matches!(removed, Ok(true)),
                "global management segment: {removed:?}"
            );
        }
    }
}

fn round_trip<T>(tag: &str, value: T)
where
    T: core::fmt::Debug + iceoryx2::prelude::ZeroCopySend + Copy + PartialEq + 'static,
{
    let t = TestIpc::new(tag);
    let node = ipc::node(&format!("test_{tag}"), &t.cfg).expect("node");
    let service = format!("corra_test/{tag}");
    let sub = ipc::subscriber::<T>(&node, &service).expect("subscriber");
    let publ = ipc::publisher::<T>(&node, &service).expect("publisher");
    assert_eq!(ipc::take_latest(&sub), None);
    publ.send_copy(value).expect("send");
    assert_eq!(ipc::take_latest(&sub), Some(value));
    // Latest-value QoS: two sends, the subscriber sees only the newest.
    publ.send_copy(value).expect("send");
    publ.send_copy(value).expect("send");
    assert_eq!(ipc::take_latest(&sub), Some(value));
    assert_eq!(ipc::take_latest(&sub), None);
}

#[test]
fn traffic_frame_round_trips_through_iceoryx2() {
    let mut f = TrafficFrame::default();
    f.seq = 42;
    f.vicon_frame = 123_456;
    f.n_obstacles = 2;
    f.ego = ObjectState {
        x: 1.0,
        y: 2.0,
        vx: 20.0,
        flags: OBJ_VALID,
        ..Default::default()
    };
    f.obstacles[1] = ObjectState {
        id: 9,
        x: 50.0,
        y: 6.0,
        vx: 10.0,
        age_ns: 7,
        flags: OBJ_VALID | OBJ_WARMING_UP,
        ..Default::default()
    };
    round_trip("frame", f);
}

#[test]
fn lambda_advice_round_trips_through_iceoryx2() {
    let mut a = LambdaAdvice::default();
    a.n = 3;
    a.source = ADVICE_LLM;
    a.entries[2] = LambdaEntry {
        obstacle_id: 5,
        lambda: -1,
    };
    a.detail = fixed_ascii("smollm2");
    round_trip("advice", a);
}

#[test]
fn control_command_round_trips_through_iceoryx2() {
    let mut c = ControlCommand::default();
    c.mode = MODE_NORMAL;
    c.horizon = 48;
    c.plan_states[48] = [1.0, 2.0, 3.0, 4.0];
    c.plan_controls[47] = [-1.0, 0.5];
    c.car = CarCommand {
        accel: -0.5,
        steer: 0.01,
        speed: 9.5,
        valid: 1,
        _pad: 0,
    };
    c.lambda[0] = LambdaUsed {
        obstacle_id: 1,
        lambda: 1,
        source: LAMBDA_SRC_RULES,
        reason: LREASON_STALE,
    };
    round_trip("command", c);
}

#[test]
fn health_round_trips_through_iceoryx2() {
    let mut h = Health::default();
    h.process = PROC_CONTROLLER;
    h.set("deadline_misses", 0.0);
    h.set_detail("running");
    round_trip("health", h);
}

#[test]
fn opening_with_another_type_is_refused() {
    let t = TestIpc::new("mismatch");
    let node = ipc::node("test_mismatch", &t.cfg).expect("node");
    let _p = ipc::publisher::<TrafficFrame>(&node, "corra_test/mismatch").expect("publisher");
    let e = ipc::subscriber::<LambdaAdvice>(&node, "corra_test/mismatch");
    assert!(
        e.is_err(),
        "a service of another payload type must not open"
    );
}
