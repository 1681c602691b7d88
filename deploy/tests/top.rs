//! `corra top --once --json` against health records, frames and commands published by the
//! test itself on a private iceoryx2 prefix and root path.

use shm_types::ipc;
use shm_types::{
    ControlCommand, Health, MODE_NORMAL, PROC_CONTROLLER, PROC_LLM_BRIDGE, PROC_VICON_INGEST,
    STATE_DEGRADED, STATE_RUNNING, TrafficFrame, service,
};
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use system_tests::Sandbox;

/// Runs `corra top --config <sandbox config>` with `extra`; exit code, stdout, stderr.
fn top(sb: &Sandbox, extra: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_corra"))
        .arg("top")
        .arg("--config")
        .arg(&sb.config_path)
        .args(extra)
        .output()
        .expect("corra runs");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

/// Publishes health for `procs` (process code, state, metric value) plus frames and
/// commands at 20 Hz until stopped.
fn publish(
    sb: &Sandbox,
    procs: Vec<(u32, u32, f64)>,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<()> {
    let cfg = sb.ipc_config();
    std::thread::spawn(move || {
        let node = ipc::node("top-test-publisher", &cfg).expect("node");
        let health: Vec<_> = procs
            .iter()
            .map(|_| ipc::publisher::<Health>(&node, service::HEALTH).expect("health publisher"))
            .collect();
        let frames = ipc::publisher::<TrafficFrame>(&node, service::TRAFFIC_FRAME).expect("frames");
        let cmds = ipc::publisher::<ControlCommand>(&node, service::CONTROL_COMMAND).expect("cmds");
        let mut seq = 0u64;
        while !stop.load(Ordering::Relaxed) {
            seq += 1;
            let now = ipc::monotonic_ns();
            for (p, &(code, state, value)) in health.iter().zip(&procs) {
                let mut h = Health {
                    process: code,
                    pid: 1000 + code,
                    state,
                    seq,
                    stamp_ns: now,
                    uptime_ns: seq * 50_000_000,
                    ..Default::default()
                };
                h.set("wake_p99_us", value);
                h.set("cycles", seq as f64);
                h.set_detail("test record");
                p.send_copy(h).expect("send health");
            }
            let f = TrafficFrame {
                seq,
                stamp_ns: now,
                n_obstacles: 2,
                ..Default::default()
            };
            frames.send_copy(f).expect("send frame");
            let c = ControlCommand {
                seq: seq * 2,
                stamp_ns: now,
                mode: MODE_NORMAL,
                ux: 0.5,
                ..Default::default()
            };
            cmds.send_copy(c).expect("send command");
            std::thread::sleep(Duration::from_millis(50));
        }
    })
}

#[test]
fn once_json_shows_every_process_and_the_newest_command() {
    let sb = Sandbox::with_overrides("all", "");
    let stop = Arc::new(AtomicBool::new(false));
    let t = publish(
        &sb,
        vec![
            (PROC_VICON_INGEST, STATE_RUNNING, 1.5),
            (PROC_CONTROLLER, STATE_DEGRADED, 912.25),
            (PROC_LLM_BRIDGE, STATE_RUNNING, 3.0),
        ],
        Arc::clone(&stop),
    );
    std::thread::sleep(Duration::from_millis(300));
    let (code, out, err) = top(&sb, &["--once", "--json"]);
    stop.store(true, Ordering::Relaxed);
    t.join().expect("publisher");
    assert_eq!(code, 0, "stdout:\n{out}\nstderr:\n{err}");
    let v: serde_json::Value = serde_json::from_str(&out).expect("JSON");
    assert_eq!(v["all_fresh"], true);
    assert_eq!(v["missing"].as_array().map(Vec::len), Some(0));
    let procs = v["processes"].as_array().expect("processes");
    let names: Vec<&str> = procs.iter().filter_map(|p| p["process"].as_str()).collect();
    assert_eq!(names, ["vicon-ingest", "corra-controller", "llm-bridge"]);
    let ctl = &procs[1];
    assert_eq!(ctl["pid"], 1000 + PROC_CONTROLLER);
    assert_eq!(ctl["state"], "degraded");
    assert_eq!(ctl["detail"], "test record");
    assert_eq!(ctl["metrics"]["wake_p99_us"], 912.25);
    assert!(ctl["age_ms"].as_f64().expect("age") < 1000.0);
    let cseq = v["command"]["seq"].as_u64().expect("command seq");
    let fseq = v["frame"]["seq"].as_u64().expect("frame seq");
    assert!(cseq >= 2 && cseq.is_multiple_of(2), "{cseq}");
    assert!(fseq >= 1);
    assert!(
        v["command"]["detail"]
            .as_str()
            .is_some_and(|d| d.contains("mode normal"))
    );

    // The plain table of the same view.
    let stop = Arc::new(AtomicBool::new(false));
    let t = publish(
        &sb,
        vec![(PROC_CONTROLLER, STATE_RUNNING, 7.0)],
        Arc::clone(&stop),
    );
    std::thread::sleep(Duration::from_millis(300));
    let (code, out, err) = top(&sb, &["--once", "--listen-ms", "600"]);
    stop.store(true, Ordering::Relaxed);
    t.join().expect("publisher");
    // Only the controller publishes now: the others are reported and the exit status is 2.
    assert_eq!(code, 2, "stdout:\n{out}\nstderr:\n{err}");
    assert!(
        out.contains("corra-controller") && out.contains("wake_p99_us=7"),
        "{out}"
    );
    assert!(
        err.contains("not every process has a fresh health record"),
        "{err}"
    );
}

#[test]
fn missing_processes_and_bad_configs_are_reported() {
    let sb = Sandbox::with_overrides("none", "");
    let (code, out, _) = top(&sb, &["--once", "--json", "--listen-ms", "300"]);
    assert_eq!(code, 2);
    let v: serde_json::Value = serde_json::from_str(&out).expect("JSON");
    assert_eq!(v["all_fresh"], false);
    assert_eq!(v["missing"].as_array().map(Vec::len), Some(3));
    assert!(v["command"].is_null());

    std::fs::write(&sb.config_path, "[ipc]\nprefix = \"a b\"\n").expect("config");
    let (code, _, err) = top(&sb, &["--once"]);
    assert_ne!(code, 0);
    assert!(err.contains("ipc.prefix"), "{err}");
}
