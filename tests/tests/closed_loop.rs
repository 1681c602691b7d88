//! Closed-loop system tests: the real `vicon-ingest` (simulator), `corra-controller` and
//! `llm-bridge` binaries, each test in its own iceoryx2 sandbox, on the paper's cases.

use shm_types::{ControlCommand, TrafficFrame, service};
use std::time::{Duration, Instant};
use system_tests::{Sandbox, ipc, wait_for, workspace_root};

/// A free loopback UDP port for the simulator's datagrams.
fn free_udp_port() -> u16 {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    s.local_addr().expect("addr").port()
}

/// What one closed-loop run showed.
#[derive(Debug, Default)]
struct Outcome {
    frames: u64,
    commands: u64,
    collisions: u64,
    /// Smallest footprint gap seen (m; negative = overlap).
    min_gap: f64,
    final_vx: f64,
    /// The ego ended ahead of every obstacle by more than 20 m (traffic no longer limits it).
    passed_all: bool,
    desired: f64,
    max_command_gap_ms: f64,
}

/// Gap between two axis-aligned rectangles (max of the per-axis gaps; < 0 means overlap).
fn footprint_gap(dx: f64, dy: f64, len: f64, wid: f64) -> f64 {
    (dx.abs() - len).max(dy.abs() - wid)
}

fn run_case(scenario: &str, lanes: u32, seconds: f64) -> Outcome {
    let scen = workspace_root().join("scenarios/sim").join(scenario);
    assert!(scen.exists(), "missing scenario {}", scen.display());
    let port = free_udp_port();
    let overrides = format!(
        "[road]\nn_lanes = {lanes}\n[vicon]\nsource = \"sim\"\nscenario = \"{}\"\nbind = \"127.0.0.1:{port}\"\n[controller]\nlock_memory = false\n",
        scen.display()
    );
    let tag = scenario.trim_end_matches(".toml");
    let mut sb = Sandbox::new(tag, "full_scale.toml", &overrides);
    let cfg = controller::config::Config::load(&sb.config_path).expect("sandbox config valid");
    let node = ipc::node("system_test", &sb.ipc_config()).expect("node");
    let frames =
        ipc::subscriber::<TrafficFrame>(&node, service::TRAFFIC_FRAME).expect("sub frames");
    let commands =
        ipc::subscriber::<ControlCommand>(&node, service::CONTROL_COMMAND).expect("sub commands");
    sb.spawn("corra-controller", &[]);
    sb.spawn("llm-bridge", &[]);
    sb.spawn("vicon-ingest", &[]);

    let first = wait_for(Duration::from_secs(20), || ipc::take_latest(&frames));
    assert!(
        first.is_some(),
        "no traffic frame within 20 s; ingest log:\n{}",
        sb.log("vicon-ingest")
    );

    let len = (cfg.ego.length + cfg.obstacles.length) / 2.0;
    let wid = (cfg.ego.width + cfg.obstacles.width) / 2.0;
    let mut out = Outcome {
        min_gap: f64::INFINITY,
        desired: cfg.ego.desired_speed,
        ..Default::default()
    };
    let start = Instant::now();
    let mut last_cmd: Option<(u64, Instant)> = None;
    while start.elapsed().as_secs_f64() < seconds {
        if let Some(f) = ipc::take_latest(&frames) {
            out.frames += 1;
            out.final_vx = f.ego.vx;
            out.passed_all = f.obstacles().iter().all(|o| f.ego.x > o.x + 20.0);
            for o in f.obstacles() {
                let g = footprint_gap(o.x - f.ego.x, o.y - f.ego.y, len, wid);
                out.min_gap = out.min_gap.min(g);
                if g < 0.0 {
                    out.collisions += 1;
                }
            }
        }
        if let Some(c) = ipc::take_latest(&commands) {
            let now = Instant::now();
            if let Some((seq, t)) = last_cmd
                && c.seq != seq
            {
                out.max_command_gap_ms = out.max_command_gap_ms.max((now - t).as_secs_f64() * 1e3);
            }
            if last_cmd.is_none_or(|(s, _)| s != c.seq) {
                out.commands += 1;
                last_cmd = Some((c.seq, now));
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    eprintln!("{scenario}: {out:?}");
    out
}

fn check(scenario: &str, lanes: u32) {
    let o = run_case(scenario, lanes, 30.0);
    assert!(o.frames > 1000, "{scenario}: too few frames: {o:?}");
    assert!(o.commands > 1000, "{scenario}: too few commands: {o:?}");
    assert_eq!(o.collisions, 0, "{scenario}: collision: {o:?}");
    assert!(o.min_gap > 0.0, "{scenario}: {o:?}");
    // Where traffic allows (every obstacle passed), the ego is back at its desired speed.
    if o.passed_all {
        assert!(
            (o.final_vx - o.desired).abs() < 0.1 * o.desired,
            "{scenario}: ego passed all obstacles but drives {:.2} m/s, desired {:.2}: {o:?}",
            o.final_vx,
            o.desired
        );
    }
}

#[test]
fn paper_2_lanes_5_obstacles() {
    check("paper_2lane_5.toml", 2);
}

#[test]
fn paper_2_lanes_7_obstacles() {
    check("paper_2lane_7.toml", 2);
}

#[test]
fn paper_2_lanes_9_obstacles() {
    check("paper_2lane_9.toml", 2);
}

#[test]
fn paper_3_lanes_5_obstacles() {
    check("paper_3lane_5.toml", 3);
}

#[test]
fn paper_3_lanes_7_obstacles() {
    check("paper_3lane_7.toml", 3);
}

#[test]
fn paper_3_lanes_9_obstacles() {
    check("paper_3lane_9.toml", 3);
}
