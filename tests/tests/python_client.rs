//! The Python client (`shm_types/python/corra_shm.py`, on iceoryx2's Python binding)
//! reads a live run's streams: the ingest on the simulator and the controller with its
//! flight recorder on. Every command and traffic frame the client printed must be, value
//! for value, the one in the flight recording with the same sequence number.
//!
//! Needs the venv `target/py-venv` with PyPI `iceoryx2==0.10.0` (`.ci/install-deps` makes
//! it). Without it the test prints SKIPPED, unless `CI` is set: then it fails.

use controller::daemon::recorder::{HEADER_LEN, RECORD_LEN, Record};
use serde_json::Value;
use std::collections::HashMap;
use std::io::Write as _;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;
use system_tests::{Sandbox, workspace_root};

fn venv_python() -> Option<PathBuf> {
    let venv = std::env::var_os("CORRA_PY_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("target/py-venv"));
    let py = venv.join("bin/python");
    let ok = py.exists()
        && Command::new(&py)
            .args(["-c", "import iceoryx2"])
            .output()
            .is_ok_and(|o| o.status.success());
    ok.then_some(py)
}

#[test]
fn python_client_reads_the_live_streams_as_the_flight_recording_has_them() {
    let Some(py) = venv_python() else {
        if std::env::var_os("CI").is_some() {
            panic!("target/py-venv with iceoryx2 missing: CI must run .ci/install-deps first");
        }
        // Straight to stderr: the harness captures `eprintln!` of passing tests.
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED python_client_reads_the_live_streams_as_the_flight_recording_has_them: \
             no target/py-venv with iceoryx2 (run .ci/install-deps)"
        );
        return;
    };
    let scen = workspace_root().join("scenarios/sim/paper_3lane_5.toml");
    let mut sb = Sandbox::new(
        "py_client",
        "full_scale.toml",
        &format!(
            "[vicon]\nsource = \"sim\"\nscenario = \"{}\"\n[controller]\nlock_memory = false\n",
            scen.display()
        ),
    );
    let recording = sb.dir.join("flight.rec");
    let rec = recording.to_string_lossy().to_string();
    sb.spawn("corra-controller", &["--record", &rec]);
    sb.spawn("vicon-ingest", &[]);
    std::thread::sleep(Duration::from_millis(1500));
    let out = Command::new(&py)
        .arg(workspace_root().join("shm_types/python/corra_shm.py"))
        .arg("--config")
        .arg(&sb.config_path)
        .args(["--seconds", "3"])
        .output()
        .expect("the Python client runs");
    assert!(
        out.status.success(),
        "client failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    sb.signal("corra-controller", libc::SIGTERM);
    let codes = sb.reap("corra-controller", Duration::from_secs(5));
    assert_eq!(codes, vec![Some(0)], "{}", sb.log("corra-controller"));
    sb.kill("vicon-ingest");

    let lines: Vec<Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    let of = |s: &str| -> Vec<&Value> { lines.iter().filter(|l| l["stream"] == s).collect() };
    let (cmds, frames, health) = (of("command"), of("frame"), of("health"));
    assert!(
        cmds.len() > 100 && frames.len() > 100 && !health.is_empty(),
        "too little read: {} commands, {} frames, {} health records",
        cmds.len(),
        frames.len(),
        health.len()
    );

    let bytes = std::fs::read(&recording).expect("the flight recording");
    let records: Vec<Box<Record>> = bytes
        .get(HEADER_LEN..)
        .unwrap_or(&[])
        .chunks_exact(RECORD_LEN)
        .map(|b| Record::from_bytes(b).expect("a record"))
        .collect();
    let by_cmd: HashMap<u64, &Record> = records.iter().map(|r| (r.command.seq, &**r)).collect();
    let by_frame: HashMap<u64, &Record> = records.iter().map(|r| (r.frame.seq, &**r)).collect();
    // serde_json reads floats to within an ulp of Python's shortest round-trip text.
    let same = |a: f64, v: &Value| {
        let b = v.as_f64().unwrap_or(f64::NAN);
        a == b || (a - b).abs() <= 4.0 * f64::EPSILON * a.abs().max(b.abs())
    };
    let mut matched = 0;
    for c in &cmds {
        let seq = c["seq"].as_u64().expect("seq");
        let Some(r) = by_cmd.get(&seq) else {
            panic!("command {seq} read by the client is not in the recording");
        };
        let rc = &r.command;
        assert_eq!(
            c["mode"].as_u64(),
            Some(u64::from(rc.mode)),
            "command {seq}"
        );
        assert_eq!(c["stamp_ns"].as_u64(), Some(rc.stamp_ns), "command {seq}");
        assert_eq!(c["frame_seq"].as_u64(), Some(rc.frame_seq), "command {seq}");
        assert_eq!(c["iterations"].as_u64(), Some(u64::from(rc.iterations)));
        assert!(
            same(rc.ux, &c["ux"]) && same(rc.uy, &c["uy"]),
            "command {seq}: {c}"
        );
        assert_eq!(
            c["schema"].as_u64(),
            Some(u64::from(shm_types::CONTROL_COMMAND_SCHEMA)),
            "command {seq}"
        );
        let car = &c["car"];
        assert_eq!(car["valid"].as_u64(), Some(u64::from(rc.car.valid)));
        assert!(
            same(rc.car.accel, &car["accel"])
                && same(rc.car.steer, &car["steer"])
                && same(rc.car.speed, &car["speed"]),
            "command {seq}: {c}"
        );
        matched += 1;
    }
    let mut frames_matched = 0;
    for f in &frames {
        let seq = f["seq"].as_u64().expect("seq");
        // The controller records the frames it used; the client may see others too.
        if let Some(r) = by_frame.get(&seq) {
            assert_eq!(f["vicon_frame"].as_u64(), Some(r.frame.vicon_frame));
            assert_eq!(f["stamp_ns"].as_u64(), Some(r.frame.stamp_ns));
            let e = &f["ego"];
            assert!(same(r.frame.ego.x, &e["x"]) && same(r.frame.ego.vx, &e["vx"]));
            assert_eq!(
                f["n_obstacles"].as_u64(),
                Some(u64::from(r.frame.n_obstacles))
            );
            frames_matched += 1;
        }
    }
    eprintln!(
        "python client: {} commands and {} frames read, {matched} commands and \
         {frames_matched} frames matched the flight recording ({} records)",
        cmds.len(),
        frames.len(),
        records.len()
    );
    assert!(frames_matched > 50, "only {frames_matched} frames matched");
}
