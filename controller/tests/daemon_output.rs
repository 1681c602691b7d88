//! The controller's UDP output (`[output] udp`, `docs/output.md`): the real loop on the
//! built-in traffic generator sends one car-command datagram per cycle to a socket this
//! test binds on 127.0.0.1; every datagram decodes, its sequence increases, its mode and
//! stamp are those of the recorded command with the same sequence, and the car-side
//! receiver rule stops the car once the daemon has stopped. Send errors are counted, not
//! fatal.

use controller::config::Config;
use controller::daemon::recorder::{HEADER_LEN, RECORD_LEN, Record};
use controller::daemon::{InputKind, RunOptions, run};
use shm_types::car_wire::{self, Decision, StopReason, WIRE_LEN, Watchdog, Wire};
use shm_types::{CONTROL_COMMAND_SCHEMA, MODE_NORMAL, ipc};
use std::collections::HashMap;
use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use system_tests::Sandbox;

/// 10 ms period, a short horizon, no memory locking, the UDP output to `udp`.
fn config(udp: &str, bind: &str) -> Config {
    let mut c = Config::default();
    c.controller.lock_memory = false;
    c.horizon.steps = 16;
    c.output.udp = udp.to_string();
    c.output.bind = bind.to_string();
    c.validate().unwrap();
    c
}

fn generated() -> RunOptions {
    let mut opts = RunOptions::new(InputKind::Generated {
        n_obstacles: 3,
        seed: 1,
        frame_period_us: 10_000,
        advice_period_ms: 100,
    });
    opts.publish = false;
    opts
}

#[test]
fn datagrams_follow_the_commands_and_the_receiver_stops_after_the_daemon() {
    let sb = Sandbox::with_overrides("udp_out", "");
    let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
    rx.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let cfg = config(&rx.local_addr().unwrap().to_string(), "127.0.0.1:0");
    let rec_path = sb.dir.join("flight.rec");
    let mut opts = generated();
    opts.max_cycles = Some(150);
    opts.record = Some(rec_path.clone());

    // The receiver: every datagram with its arrival time, until told to stop.
    let stop = Arc::new(AtomicBool::new(false));
    let receiver = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut got: Vec<(Result<Wire, car_wire::WireError>, u64)> = Vec::new();
            // Larger than a datagram: a longer one would show as a length error.
            let mut buf = [0u8; 4 * WIRE_LEN];
            while !stop.load(Ordering::Acquire) {
                if let Ok(n) = rx.recv(&mut buf) {
                    got.push((car_wire::decode(&buf[..n]), ipc::monotonic_ns()));
                }
            }
            got
        })
    };
    let s = run(&cfg, &opts).unwrap();
    let stopped_ns = ipc::monotonic_ns();
    // Longer than the receiver's timeout after the daemon stopped.
    std::thread::sleep(Duration::from_millis(300));
    let listened_until = ipc::monotonic_ns();
    stop.store(true, Ordering::Release);
    let got = receiver.join().unwrap();

    assert_eq!(s.cycles, 150);
    assert_eq!(s.udp_failed, 0);
    assert_eq!(got.len() as u64, s.udp_sent, "every datagram sent arrived");
    let wires: Vec<(Wire, u64)> = got
        .into_iter()
        .map(|(w, at)| (w.expect("every datagram decodes"), at))
        .collect();
    let (first, last) = (wires[0].0, wires[wires.len() - 1].0);
    // One datagram per cycle, but for those the sender skipped (it sends the newest).
    assert_eq!(s.udp_sent + s.udp_skipped, last.seq - first.seq + 1);
    assert!(s.udp_sent >= 140, "only {} of 150 cycles sent", s.udp_sent);
    assert_eq!(Some(last.seq), s.last_command.map(|c| c.seq));
    assert!(
        wires.windows(2).all(|p| p[1].0.seq > p[0].0.seq),
        "sequence not increasing"
    );

    // Each datagram is the command the loop computed (the flight recording has them all).
    let bytes = std::fs::read(&rec_path).unwrap();
    let recorded: HashMap<u64, Box<Record>> = bytes[HEADER_LEN..]
        .chunks_exact(RECORD_LEN)
        .map(|b| Record::from_bytes(b).unwrap())
        .map(|r| (r.command.seq, r))
        .collect();
    assert_eq!(recorded.len(), 150);
    let mut normal = 0;
    for (w, _) in &wires {
        let c = &recorded[&w.seq].command;
        assert_eq!(c.schema, CONTROL_COMMAND_SCHEMA);
        assert_eq!((w.mode, w.stamp_ns), (c.mode, c.stamp_ns), "seq {}", w.seq);
        // The point-mass model computes no car command: none, explicitly.
        assert_eq!(c.car.valid, 0);
        assert_eq!((w.valid, w.accel, w.steer, w.speed), (0, 0.0, 0.0, 0.0));
        normal += usize::from(w.mode == MODE_NORMAL);
    }
    assert!(normal > 100, "only {normal} normal commands");

    // The car side: every datagram accepted in order; none is a valid command, so the car
    // is stopped throughout; no datagram after the daemon stopped, and the receiver's
    // timeout has run out by the end.
    let t = car_wire::DEFAULT_TIMEOUT_NS;
    let mut wd = Watchdog::new(t);
    for &(w, at) in &wires {
        assert!(wd.accept(w, at), "seq {} refused", w.seq);
        assert_eq!(wd.command(at), Decision::Stop(StopReason::NotValid));
    }
    assert_eq!(wd.counts().reordered, 0);
    let last_at = wires[wires.len() - 1].1;
    assert!(last_at <= stopped_ns, "a datagram after the daemon stopped");
    assert_eq!(
        wd.command(last_at + t - 1),
        Decision::Stop(StopReason::NotValid)
    );
    assert_eq!(wd.command(last_at + t), Decision::Stop(StopReason::Timeout));
    assert!(listened_until >= last_at + t);
    assert_eq!(
        wd.command(listened_until),
        Decision::Stop(StopReason::Timeout)
    );
}

#[test]
fn send_errors_are_counted_and_not_fatal() {
    // A broadcast address without SO_BROADCAST: every send fails (EACCES).
    let cfg = config("255.255.255.255:5005", "0.0.0.0:0");
    let mut opts = generated();
    opts.max_cycles = Some(40);
    let s = run(&cfg, &opts).unwrap();
    assert_eq!(s.cycles, 40);
    assert_eq!(s.udp_sent, 0);
    assert!(s.udp_failed >= 30, "failures {}", s.udp_failed);
    assert!(s.udp_failed + s.udp_skipped <= 40);
}

#[test]
fn a_target_without_an_address_of_the_bind_family_is_refused_naming_the_key() {
    let cfg = config("127.0.0.1:5005", "[::1]:0");
    let e = run(&cfg, &generated()).unwrap_err();
    let text = format!("{:#}", anyhow::Error::from(e));
    assert!(
        text.starts_with(
            "config key `output.udp` = \"127.0.0.1:5005\" (from `output.bind` = \"[::1]:0\"): cannot open the UDP output: no IPv6 address for it"
        ),
        "{text}"
    );
}

#[test]
fn without_output_udp_nothing_is_sent() {
    let cfg = config("", "0.0.0.0:0");
    assert!(!cfg.output.udp_enabled());
    let mut opts = generated();
    opts.max_cycles = Some(20);
    let s = run(&cfg, &opts).unwrap();
    assert_eq!((s.cycles, s.udp_sent, s.udp_failed), (20, 0, 0));
}
