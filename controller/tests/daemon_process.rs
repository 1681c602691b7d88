//! The `corra-controller` process: systemd notifications (READY=1, WATCHDOG=1, STOPPING=1
//! over `$NOTIFY_SOCKET`), commands and health on iceoryx2, waiting -> normal when traffic
//! arrives, a clean exit on SIGTERM with the flight recording written, and a refused start
//! when `controller.require_realtime` is set and the real-time set-up fails.

use controller::Params;
use controller::config::Config;
use controller::daemon::recorder::{HEADER_LEN, RECORD_LEN};
use controller::daemon::traffic::TrafficGen;
use shm_types::{
    ControlCommand, Health, MODE_NORMAL, MODE_WAITING, PROC_CONTROLLER, TrafficFrame, ipc, service,
};
use std::os::unix::net::UnixDatagram;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use system_tests::Sandbox;

/// A sandbox whose config is 16 horizon steps, no memory locking and `extra` (more
/// `[controller]` keys), with the config loaded.
fn sandbox(tag: &str, extra: &str) -> (Sandbox, Config) {
    let sb = Sandbox::with_overrides(
        tag,
        &format!("[horizon]\nsteps = 16\n\n[controller]\nlock_memory = false\n{extra}\n"),
    );
    let cfg = Config::load(&sb.config_path).unwrap();
    (sb, cfg)
}

fn recv_until(rx: &UnixDatagram, want: &str, timeout: Duration) -> Vec<String> {
    let t0 = Instant::now();
    let mut seen = Vec::new();
    let mut buf = [0u8; 256];
    rx.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    while t0.elapsed() < timeout {
        if let Ok(k) = rx.recv(&mut buf) {
            let m = String::from_utf8_lossy(&buf[..k]).to_string();
            let hit = m == want;
            seen.push(m);
            if hit {
                return seen;
            }
        }
    }
    panic!("no {want:?} within {timeout:?}; got {seen:?}");
}

#[test]
fn daemon_notifies_systemd_publishes_and_stops_cleanly_on_sigterm() {
    let (sb, cfg) = sandbox("run", "");
    let cfg_path = &sb.config_path;
    let sock = sb.dir.join("notify.sock");
    let rx = UnixDatagram::bind(&sock).unwrap();
    let rec = sb.dir.join("flight.rec");
    let mut child = Command::new(env!("CARGO_BIN_EXE_corra-controller"))
        .arg("--config")
        .arg(cfg_path)
        .arg("--record")
        .arg(&rec)
        .env("NOTIFY_SOCKET", &sock)
        .env("WATCHDOG_USEC", "200000")
        .env_remove("WATCHDOG_PID")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();

    recv_until(&rx, "READY=1", Duration::from_secs(20));
    let seen = recv_until(&rx, "WATCHDOG=1", Duration::from_secs(2));
    assert!(!seen.iter().any(|m| m == "STOPPING=1"));

    // Commands and health on iceoryx2.
    let icfg = ipc::config(&cfg.ipc.prefix, &cfg.ipc.root_path).unwrap();
    let node = ipc::node("daemon-proc-test", &icfg).unwrap();
    let csub = ipc::subscriber::<ControlCommand>(&node, service::CONTROL_COMMAND).unwrap();
    let hsub = ipc::subscriber::<Health>(&node, service::HEALTH).unwrap();
    let fpub = ipc::publisher::<TrafficFrame>(&node, service::TRAFFIC_FRAME).unwrap();
    let t0 = Instant::now();
    let mut waiting = false;
    let mut health: Option<Health> = None;
    while t0.elapsed() < Duration::from_secs(5) && !(waiting && health.is_some()) {
        if let Some(c) = ipc::take_latest(&csub) {
            waiting |= c.mode == MODE_WAITING;
        }
        if let Some(h) = ipc::take_latest(&hsub) {
            health = Some(h);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(waiting, "no MODE_WAITING command before any traffic");
    let h = health.expect("no health record");
    assert_eq!(h.process, PROC_CONTROLLER);
    assert_eq!(h.pid, child.id());
    for m in [
        "cycles",
        "wake_p99_us",
        "compute_p99_us",
        "deadline_misses",
        "skipped_periods",
        "rt_allocs",
        "rt_minflt",
        "rt_mlock",
        "cyc_stale_frame",
    ] {
        assert!(
            h.get(m).is_some(),
            "health metric {m} missing: {:?}",
            h.metrics().iter().map(|m| m.name()).collect::<Vec<_>>()
        );
    }
    assert!(h.get("cycles").unwrap() > 0.0);
    assert_eq!(
        h.get("rt_mlock"),
        Some(-1.0),
        "mlock not requested in this config"
    );

    // Traffic arrives: normal control.
    let p = Params::from_config(&cfg);
    let mut g = TrafficGen::new(&p, 3, 1);
    let t0 = Instant::now();
    let mut normal = false;
    let mut u = [0.0, 0.0];
    while t0.elapsed() < Duration::from_secs(5) && !normal {
        g.advance(0.01, u);
        fpub.send_copy(g.frame(ipc::monotonic_ns())).unwrap();
        if let Some(c) = ipc::take_latest(&csub) {
            normal |= c.mode == MODE_NORMAL;
            u = [c.ux, c.uy];
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(normal, "no MODE_NORMAL command with fresh traffic");

    // SIGTERM: STOPPING=1 and exit 0.
    // SAFETY: plain kill(2) of our own child.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    recv_until(&rx, "STOPPING=1", Duration::from_secs(3));
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "did not exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    let mut err = String::new();
    use std::io::Read;
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    assert!(status.success(), "exit {status:?}: {err}");
    assert!(err.contains("stopped:"), "{err}");
    let len = std::fs::metadata(&rec).unwrap().len() as usize;
    assert!(
        len > HEADER_LEN && (len - HEADER_LEN).is_multiple_of(RECORD_LEN),
        "recording of {len} bytes"
    );

    // And the recording replays identically.
    let out = Command::new(env!("CARGO_BIN_EXE_corra-controller"))
        .arg("replay")
        .arg(&rec)
        .arg("--config")
        .arg(cfg_path)
        .output()
        .unwrap();
    assert_eq!(
        out.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
}

#[test]
fn require_realtime_refuses_to_start_when_set_up_fails() {
    // CPU 1023 does not exist here: the affinity call fails.
    let (sb, _) = sandbox("rt", "require_realtime = true\ncpu_affinity = [1023]");
    let cfg_path = &sb.config_path;
    let out = Command::new(env!("CARGO_BIN_EXE_corra-controller"))
        .arg("--config")
        .arg(cfg_path)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("require_realtime") && err.contains("CPU affinity"),
        "{err}"
    );
}

#[test]
fn bad_command_lines_and_configs_are_clear_errors() {
    let bin = env!("CARGO_BIN_EXE_corra-controller");
    let out = Command::new(bin).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--config FILE is required"));
    let sb = Sandbox::with_overrides("bad", "");
    let path = sb.dir.join("bad.toml");
    std::fs::write(&path, "[controller]\nperiod_us = 5\n").unwrap();
    let out = Command::new(bin)
        .arg("--config")
        .arg(&path)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    // A configuration it cannot use: EX_CONFIG, not the 2 of other errors.
    assert_eq!(
        out.status.code(),
        Some(controller::config::EX_CONFIG),
        "{err}"
    );
    assert!(err.contains("controller.period_us"), "{err}");
}

#[test]
fn failed_real_time_set_up_is_loud_in_log_and_health() {
    let (sb, cfg) = sandbox("degraded", "cpu_affinity = [1023]");
    let cfg_path = &sb.config_path;
    let icfg = ipc::config(&cfg.ipc.prefix, &cfg.ipc.root_path).unwrap();
    let node = ipc::node("daemon-proc-degraded", &icfg).unwrap();
    let hsub = ipc::subscriber::<Health>(&node, service::HEALTH).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_corra-controller"))
        .arg("--config")
        .arg(cfg_path)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let mut h = None;
    while t0.elapsed() < Duration::from_secs(10) && h.is_none() {
        h = ipc::take_latest(&hsub).filter(|h| h.process == PROC_CONTROLLER);
        std::thread::sleep(Duration::from_millis(10));
    }
    // SAFETY: plain kill(2) of our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let status = child.wait().unwrap();
    let mut err = String::new();
    use std::io::Read;
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    let h = h.expect("no health record");
    assert_eq!(h.state, shm_types::STATE_DEGRADED);
    assert!(
        h.detail().starts_with("rt set-up failed: CPU affinity"),
        "{}",
        h.detail()
    );
    assert_eq!(h.get("rt_affinity"), Some(0.0));
    assert!(
        err.contains("ERROR") && err.contains("CPU affinity"),
        "{err}"
    );
    assert!(status.success(), "SIGINT stops cleanly: {status:?}");
}
