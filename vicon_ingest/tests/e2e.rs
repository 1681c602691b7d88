//! End to end: the real `vicon-ingest` binary with a private iceoryx2 prefix and root path.

#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing,
    reason = "test helpers: a failed setup step fails the test"
)]

use shm_types::ipc::{self, monotonic_ns};
use shm_types::{
    ControlCommand, Health, OBJ_VALID, PROC_VICON_INGEST, SOURCE_SIM, SOURCE_UDP, TrafficFrame,
    service,
};
use std::net::UdpSocket;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use system_tests::Sandbox;
use vicon_ingest::datagram::{Encoder, RawObject, name_from_str};

struct Proc(Child);

impl Proc {
    fn start(args: &[&str]) -> Self {
        Proc(
            Command::new(env!("CARGO_BIN_EXE_vicon-ingest"))
                .args(args)
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap(),
        )
    }

    fn sigterm_and_wait(self) -> (std::process::ExitStatus, String) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        self.wait()
    }

    fn wait(mut self) -> (std::process::ExitStatus, String) {
        let t0 = Instant::now();
        loop {
            if let Some(st) = self.0.try_wait().unwrap() {
                let mut err = String::new();
                use std::io::Read;
                if let Some(mut e) = self.0.stderr.take() {
                    let _ = e.read_to_string(&mut err);
                }
                return (st, err);
            }
            if t0.elapsed() > Duration::from_secs(10) {
                let _ = self.0.kill();
                panic!("vicon-ingest did not stop within 10 s");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

const SCENARIO: &str = r#"
name = "e2e"
seed = 1
duration_s = 30.0
[road]
n_lanes = 3
lane_width = 4.0
[ego]
x = 0.0
lane = 0
speed = 20.0
[[obstacles]]
name = "car_1"
id = 11
x = 100.0
lane = 1
speed = 10.0
[[obstacles]]
name = "car_2"
id = 12
x = 150.0
lane = 2
speed = 12.5
[[obstacles]]
name = "car_3"
id = 13
x = 220.0
lane = 0
speed = 9.0
"#;

#[test]
fn sim_mode_publishes_frames_that_match_the_scenario_and_follows_commands() {
    let sb = Sandbox::with_overrides("sim", "");
    let scn = sb.write("scn.toml", SCENARIO);
    let cfg = sb.write(
        "corra.toml",
        &format!(
            "{}[vicon]\nsource = \"sim\"\nscenario = \"{}\"\n",
            sb.ipc_toml(),
            scn.display()
        ),
    );
    let node = sb.node("e2e_test");
    let frames = ipc::subscriber::<TrafficFrame>(&node, service::TRAFFIC_FRAME).unwrap();
    let truth = ipc::subscriber::<TrafficFrame>(&node, vicon_ingest::SIM_TRUTH_SERVICE).unwrap();
    let health = ipc::subscriber::<Health>(&node, service::HEALTH).unwrap();
    let commands = ipc::publisher::<ControlCommand>(&node, service::CONTROL_COMMAND).unwrap();
    let proc = Proc::start(&["--config", cfg.to_str().unwrap()]);

    // Phase 1 (no command): everything at constant speed.
    let mut got: Vec<TrafficFrame> = Vec::new();
    let mut last_health: Option<Health> = None;
    let mut truth_seen = 0;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(1500) {
        if let Some(f) = ipc::take_latest(&frames) {
            got.push(f);
        }
        if ipc::take_latest(&truth).is_some() {
            truth_seen += 1;
        }
        if let Some(h) = ipc::take_latest(&health) {
            last_health = Some(h);
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    assert!(got.len() > 50, "frames received: {}", got.len());
    assert!(truth_seen > 50);
    let scenario = vicon_ingest::scenario::Scenario::from_toml_str(SCENARIO, "e2e").unwrap();
    let now = monotonic_ns();
    for w in got.windows(2) {
        assert!(w[1].seq > w[0].seq && w[1].vicon_frame > w[0].vicon_frame);
    }
    let (first, last) = (got[0], *got.last().unwrap());
    // Frame numbers advance at ~100 Hz of wall time.
    let rate = (last.vicon_frame - first.vicon_frame) as f64
        / ((last.stamp_ns - first.stamp_ns) as f64 * 1e-9);
    assert!((rate - 100.0).abs() < 10.0, "rate {rate}");
    assert!(now - last.stamp_ns < 100_000_000);
    for f in got.iter().filter(|f| f.vicon_frame > 10) {
        assert_eq!(f.source, SOURCE_SIM);
        assert_eq!(f.n_obstacles, 3);
        let t = (f.vicon_frame - 1) as f64 / 100.0;
        assert!(f.ego.flags & OBJ_VALID != 0);
        assert!(
            (f.ego.x - 20.0 * t).abs() < 1e-6,
            "ego x {} at t {t}",
            f.ego.x
        );
        assert!((f.ego.vx - 20.0).abs() < 1e-6);
        assert!((f.ego.y - 2.0).abs() < 1e-9);
        for (o, s) in f.obstacles().iter().zip(&scenario.obstacles) {
            assert_eq!(o.id, s.id, "ids from the scenario");
            assert!(o.is_valid());
            assert!(
                (o.x - (s.x + s.speed * t)).abs() < 1e-6,
                "{} x {}",
                s.name,
                o.x
            );
            assert!((o.y - scenario.lane_centre(s.lane)).abs() < 1e-9);
            assert!((o.vx - s.speed).abs() < 1e-6);
        }
    }
    let h = last_health.expect("a health record");
    assert_eq!(h.process, PROC_VICON_INGEST);
    assert!(h.get("frames").unwrap() > 50.0);
    let fr = h.get("frame_rate_hz").unwrap();
    assert!((fr - 100.0).abs() < 15.0, "health frame rate {fr}");
    assert_eq!(h.get("rejected_total"), Some(0.0));
    let vr = h.get("vicon_frame_rate_hz").unwrap();
    assert!((vr - 100.0).abs() < 15.0, "vicon frame rate {vr}");
    assert_eq!(h.get("sim_collision_steps"), Some(0.0));
    let gap = h.get("sim_min_gap_m").unwrap();
    assert!(
        gap > 50.0 && gap < 100.0 - 4.5,
        "nearest obstacle gap {gap}"
    );
    let age = h.get("last_frame_age_ms").unwrap();
    assert!((0.0..50.0).contains(&age), "last frame age {age} ms");

    // Phase 2: a controller command ux = 2 m/s^2 reaches the simulated ego.
    let start_v = got.last().unwrap().ego.vx;
    let mut seq = 0;
    let t1 = Instant::now();
    let mut vx = start_v;
    while t1.elapsed() < Duration::from_millis(1000) {
        seq += 1;
        let c = ControlCommand {
            seq,
            ux: 2.0,
            uy: 0.0,
            stamp_ns: monotonic_ns(),
            ..ControlCommand::default()
        };
        commands.send_copy(c).unwrap();
        if let Some(f) = ipc::take_latest(&frames) {
            vx = f.ego.vx;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(
        vx > start_v + 1.2 && vx < start_v + 2.2,
        "ego accelerated: {start_v} -> {vx}"
    );

    let (status, err) = proc.sigterm_and_wait();
    assert!(status.success(), "exit {status:?}: {err}");
    assert!(err.contains("frames from"), "{err}");
}

fn obj(name: &str, x: f64, y: f64) -> RawObject {
    RawObject {
        name: name_from_str(name),
        translation_mm: [x * 1000.0, y * 1000.0, 0.0],
        rotation_rad: [0.0, 0.0, 0.0],
    }
}

fn dgram(frame: u32, objs: &[RawObject]) -> Vec<u8> {
    let mut buf = [0u8; 2048];
    let mut e = Encoder::new(&mut buf, frame).unwrap();
    for o in objs {
        assert!(e.push_object(o));
    }
    e.finish().to_vec()
}

fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn wait_health(sub: &ipc::Sub<Health>, until: impl Fn(&Health) -> bool) -> Health {
    let t0 = Instant::now();
    loop {
        if let Some(h) = ipc::take_latest(sub)
            && until(&h)
        {
            return h;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "health condition not reached"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn udp_mode_counts_bad_input_by_reason_records_and_replays() {
    let sb = Sandbox::with_overrides("udp", "");
    let port = free_port();
    let cfg = sb.write(
        "corra.toml",
        &format!(
            "{}[vicon]\nsource = \"udp\"\nbind = \"127.0.0.1:{port}\"\nallowed_senders = [\"127.0.0.1\"]\nego = \"ego\"\nobstacles = [{{ name = \"car_a\", id = 5 }}]\n",
            sb.ipc_toml()
        ),
    );
    let log = sb.dir.join("rec.vdl");
    let node = sb.node("e2e_test");
    let frames = ipc::subscriber::<TrafficFrame>(&node, service::TRAFFIC_FRAME).unwrap();
    let health = ipc::subscriber::<Health>(&node, service::HEALTH).unwrap();
    let proc = Proc::start(&[
        "--config",
        cfg.to_str().unwrap(),
        "--record",
        log.to_str().unwrap(),
    ]);
    let _ = wait_health(&health, |h| h.process == PROC_VICON_INGEST);

    let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
    let stranger = UdpSocket::bind("127.0.0.2:0").unwrap();
    let to = format!("127.0.0.1:{port}");
    let scene = |f: u32| {
        let x = f as f64 * 0.1;
        vec![obj("ego", x, 2.0), obj("car_a", 40.0 + x, 6.0)]
    };
    let mut seen: Vec<TrafficFrame> = Vec::new();
    let collect = |seen: &mut Vec<TrafficFrame>| {
        if let Some(f) = ipc::take_latest(&frames) {
            seen.push(f);
        }
    };
    let bad_values = [obj("ego", f64::NAN, 2.0), obj("car_a", f64::INFINITY, 1.0)];
    for f in 1..=60u32 {
        let good = dgram(f, &scene(f));
        match f {
            // Bad input of every kind, each in place of the frame's good datagram.
            20 => {
                tx.send_to(&good[..3], &to).unwrap();
            }
            21 => {
                let mut d = good.clone();
                d[6] = 0xff; // the first item's size (255) overruns the datagram
                tx.send_to(&d, &to).unwrap();
            }
            22 => {
                tx.send_to(&dgram(f, &bad_values), &to).unwrap();
            }
            23 => {
                let mut d = good.clone();
                d[8] = 0; // empty ego name
                d[83] = 0xc3; // car_a's name becomes "\xc3ar_a": not UTF-8
                tx.send_to(&d, &to).unwrap();
            }
            24 => {
                let s = scene(f);
                tx.send_to(&dgram(f, &[s[0], s[1], obj("car_a", 0.0, 0.0)]), &to)
                    .unwrap();
            }
            25 => {
                stranger.send_to(&good, &to).unwrap();
            }
            26 => {
                tx.send_to(&good, &to).unwrap();
                tx.send_to(&dgram(3, &scene(3)), &to).unwrap(); // late (reordered)
            }
            _ => {
                tx.send_to(&good, &to).unwrap();
            }
        }
        for _ in 0..10 {
            collect(&mut seen);
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    // A datagram far ahead (frame 2000) and one far behind (frame 1): out of range, not
    // confirmed by the live stream, which goes on undisturbed.
    tx.send_to(&dgram(2000, &scene(61)), &to).unwrap();
    for f in 61..=63u32 {
        std::thread::sleep(Duration::from_millis(10));
        tx.send_to(&dgram(f, &scene(f)), &to).unwrap();
        if f == 62 {
            tx.send_to(&dgram(1, &scene(1)), &to).unwrap();
        }
        collect(&mut seen);
    }
    // A header-only datagram one frame ahead: it may not open a frame.
    tx.send_to(&dgram(64, &[]), &to).unwrap();
    std::thread::sleep(Duration::from_millis(10));
    tx.send_to(&dgram(64, &scene(64)), &to).unwrap();
    let h = wait_health(&health, |h| {
        h.get("rej_unanchored").unwrap_or(0.0) >= 1.0 && h.get("frames").unwrap_or(0.0) >= 59.0
    });
    for (metric, want) in [
        ("rej_truncated", 1.0),
        ("rej_item_overrun", 1.0),
        ("rej_non_finite", 2.0),
        ("rej_empty_name", 1.0),
        ("rej_non_utf8_name", 1.0),
        ("rej_duplicate_name", 1.0),
        ("rej_sender", 1.0),
        ("rej_late_datagram", 1.0),
        ("rej_frame_jump", 1.0),
        ("rej_frame_back", 1.0),
        ("rej_unanchored", 1.0),
        ("restarts", 0.0),
    ] {
        assert_eq!(h.get(metric), Some(want), "{metric}");
    }
    // Frames 20-25 carried only bad input: 22 and 23 are missing (no valid object with a
    // role), the others published with what was valid.
    assert!(h.get("frames_missing").unwrap() <= 6.0);
    // No bad value reached a subscriber as a valid state.
    assert!(seen.len() > 20);
    for f in &seen {
        assert_eq!(f.source, SOURCE_UDP);
        for o in std::iter::once(&f.ego).chain(f.obstacles()) {
            if o.is_valid() {
                assert!(o.x.is_finite() && o.y.is_finite());
                assert!(o.x.abs() < 100.0, "{o:?}");
            }
        }
        if (20..=25).contains(&f.vicon_frame) {
            assert!(
                !f.obstacles()[0].is_valid(),
                "frame {}: {:?}",
                f.vicon_frame,
                f.obstacles()[0]
            );
        }
    }
    let (status, err) = proc.sigterm_and_wait();
    assert!(status.success(), "{err}");

    // The recording replays into the same frames and counters (sender allowlist included).
    let summary = |err: &str| -> String {
        let at = err.find("vicon-ingest: ").unwrap_or(0);
        let line = err[at..]
            .lines()
            .find(|l| l.contains("frames from"))
            .unwrap_or("")
            .to_string();
        line.split("; parse").next().unwrap_or("").to_string()
    };
    let live = summary(&err);
    assert!(
        live.contains("rej_sender=1")
            && live.contains("rej_frame_back=1")
            && live.contains("rej_frame_jump=1"),
        "{live}"
    );
    let out = Command::new(env!("CARGO_BIN_EXE_vicon-ingest"))
        .args([
            "--config",
            cfg.to_str().unwrap(),
            "--replay",
            log.to_str().unwrap(),
            "--replay-speed",
            "0",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert_eq!(summary(&err), live);
    assert!(Path::new(&log).metadata().unwrap().len() > 16);
}

#[test]
fn sim_mode_runs_across_the_u32_frame_number_wrap_without_a_gap_or_a_restart() {
    // The simulator starts 100 frames (1 s) before the Tracker counter wraps.
    let first = u32::MAX - 99;
    let sb = Sandbox::with_overrides("wrap", "");
    let text = SCENARIO.replace(
        "duration_s = 30.0",
        &format!("duration_s = 2.5\nfirst_frame = {first}"),
    );
    let scn = sb.write("scn.toml", &text);
    let cfg = sb.write(
        "corra.toml",
        &format!(
            "{}[vicon]\nsource = \"sim\"\nscenario = \"{}\"\n",
            sb.ipc_toml(),
            scn.display()
        ),
    );
    let node = sb.node("e2e_test");
    let frames = ipc::subscriber::<TrafficFrame>(&node, service::TRAFFIC_FRAME).unwrap();
    let health = ipc::subscriber::<Health>(&node, service::HEALTH).unwrap();
    let proc = Proc::start(&["--config", cfg.to_str().unwrap()]);
    let scenario = vicon_ingest::scenario::Scenario::from_toml_str(&text, "e2e").unwrap();
    let mut got: Vec<TrafficFrame> = Vec::new();
    let mut last_health: Option<Health> = None;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(4000) {
        if let Some(f) = ipc::take_latest(&frames) {
            got.push(f);
        }
        while let Ok(Some(s)) = health.receive() {
            if s.payload().process == PROC_VICON_INGEST {
                last_health = Some(*s.payload());
            }
        }
        if last_health.is_some_and(|h| h.state == shm_types::STATE_STOPPING) {
            break;
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    let (status, err) = proc.wait();
    assert!(status.success(), "{err}");
    assert!(got.len() > 100, "frames received: {}", got.len());
    for w in got.windows(2) {
        assert!(
            w[1].vicon_frame > w[0].vicon_frame,
            "{} then {}",
            w[0].vicon_frame,
            w[1].vicon_frame
        );
    }
    let wrap = 1u64 << 32;
    assert!(got.iter().any(|f| f.vicon_frame < wrap));
    assert!(got.iter().filter(|f| f.vicon_frame > wrap + 10).count() > 50);
    // Every frame, on both sides of the wrap, matches the scenario at its frame time.
    for f in got.iter().filter(|f| f.vicon_frame > u64::from(first) + 10) {
        let t = (f.vicon_frame - u64::from(first)) as f64 / 100.0;
        assert!(f.ego.is_valid());
        assert!(
            (f.ego.x - 20.0 * t).abs() < 1e-6,
            "ego x {} at t {t}",
            f.ego.x
        );
        assert!((f.ego.vx - 20.0).abs() < 1e-6, "ego vx {}", f.ego.vx);
        for (o, s) in f.obstacles().iter().zip(&scenario.obstacles) {
            assert!(o.is_valid() && o.id == s.id);
            assert!(
                (o.x - (s.x + s.speed * t)).abs() < 1e-6,
                "{} x {}",
                s.name,
                o.x
            );
            assert!((o.vx - s.speed).abs() < 1e-6);
        }
    }
    let h = last_health.expect("a health record");
    let m = |k: &str| h.get(k).unwrap_or(-1.0);
    assert_eq!(
        (m("frame_wraps"), m("restarts"), m("rejected_total")),
        (1.0, 0.0, 0.0)
    );
    assert_eq!((m("frames_missing"), m("gap_events")), (0.0, 0.0));
    assert!(m("frames") >= 240.0, "frames {}", m("frames"));
    assert!(
        err.contains("missing frames 0 in 0 gaps")
            && err.contains("restarts 0; jumps followed 0; frame wraps 1"),
        "{err}"
    );
}
