//! The Python mirrors of the payload types (`shm_types/python/corra_shm.py`) against the
//! Rust types: every size and every field offset, so the two cannot drift. Runs the
//! module's `--layout` with the system `python3` (ctypes only, no iceoryx2).

use iceoryx2::prelude::ZeroCopySend;
use shm_types::{
    CarCommand, ControlCommand, Health, LambdaAdvice, LambdaEntry, LambdaUsed, Metric, ObjectState,
    TrafficFrame,
};
use std::collections::BTreeMap;
use std::mem::{offset_of, size_of};
use std::path::Path;
use std::process::Command;

/// The schema version at the end of a type's iceoryx2 name (`corra.ControlCommand.v2`: 2).
fn version_of<T: ZeroCopySend>() -> usize {
    // SAFETY: type_name only returns the pinned static string.
    let name = unsafe { <T as ZeroCopySend>::type_name() };
    // A name without a version gives usize::MAX, which no mirror prints: the test fails.
    name.rsplit_once(".v")
        .and_then(|(_, v)| v.parse().ok())
        .unwrap_or(usize::MAX)
}

/// `Type size N`, `Type version N` and `Type.field offset` of the Rust types, as the
/// module prints them.
fn rust_layout() -> BTreeMap<String, usize> {
    let mut m = BTreeMap::new();
    macro_rules! layout {
        ($t:ident { $($f:ident),* $(,)? }) => {
            m.insert(format!("{} size", stringify!($t)), size_of::<$t>());
            m.insert(format!("{} version", stringify!($t)), version_of::<$t>());
            $( m.insert(format!("{}.{}", stringify!($t), stringify!($f)), offset_of!($t, $f)); )*
        };
    }
    layout!(ObjectState {
        x,
        y,
        vx,
        vy,
        ax,
        ay,
        yaw,
        age_ns,
        id,
        flags
    });
    layout!(TrafficFrame {
        schema,
        n_obstacles,
        seq,
        stamp_ns,
        vicon_frame,
        source,
        _reserved,
        ego,
        obstacles
    });
    layout!(LambdaEntry {
        obstacle_id,
        lambda
    });
    layout!(LambdaAdvice {
        schema,
        n,
        seq,
        decision_seq,
        frame_seq,
        vicon_frame,
        decided_ns,
        heartbeat_ns,
        source,
        reason,
        entries,
        detail
    });
    layout!(LambdaUsed {
        obstacle_id,
        lambda,
        source,
        reason
    });
    layout!(CarCommand {
        accel,
        steer,
        speed,
        valid,
        _pad
    });
    layout!(ControlCommand {
        schema,
        mode,
        seq,
        stamp_ns,
        frame_seq,
        advice_seq,
        frame_age_ns,
        advice_age_ns,
        solve_ns,
        ux,
        uy,
        cost,
        dt,
        solve_status,
        iterations,
        horizon,
        reason,
        infeasible_stage,
        n_obstacles,
        lambda,
        plan_states,
        plan_controls,
        car,
    });
    layout!(Metric { name, value });
    layout!(Health {
        schema,
        process,
        pid,
        state,
        seq,
        stamp_ns,
        uptime_ns,
        n_metrics,
        _reserved,
        metrics,
        detail
    });
    m
}

#[test]
fn python_mirrors_have_the_rust_sizes_and_offsets() {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/corra_shm.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg("--layout")
        .output()
        .expect("python3 runs (the system Python 3)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut py = BTreeMap::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let (key, value) = line.rsplit_once(' ').expect("`key value` lines");
        py.insert(key.to_string(), value.parse::<usize>().expect("a number"));
    }
    let rust = rust_layout();
    // Every Rust field is mirrored and every mirrored field exists in Rust, at the same
    // offset; every type has the same size and type-name version.
    for (k, v) in &rust {
        assert_eq!(py.get(k), Some(v), "{k}: Python {:?}, Rust {v}", py.get(k));
    }
    for k in py.keys() {
        assert!(
            rust.contains_key(k),
            "the Python mirror has {k}, the Rust type does not"
        );
    }
    assert_eq!(py.len(), rust.len());
}
