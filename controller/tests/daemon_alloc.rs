//! The real loop (all its threads, iceoryx2 input and output) makes zero heap allocations
//! on its real-time thread after warm-up, over 10 000+ cycles of moving traffic published
//! from this test, including traffic and advice publishers that restart mid-run (iceoryx2's
//! new-publisher connection allocations must land on the input thread, not the loop), with
//! the UDP output of the car's command on (`[output] udp`).

use controller::Params;
use controller::config::Config;
use controller::daemon::traffic::TrafficGen;
use controller::daemon::{InputKind, RunOptions, run};
use shm_types::alloc_count::{self as alloc, CountingAlloc};
use shm_types::{ControlCommand, LambdaAdvice, MODE_NORMAL, TrafficFrame, ipc, service};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;
use system_tests::Sandbox;

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

#[test]
fn the_counter_sees_allocations_on_a_marked_thread() {
    std::thread::spawn(|| {
        alloc::mark_rt_thread(true);
        let before = alloc::rt_allocations();
        let v = std::hint::black_box(vec![1u8; 100]);
        let after = alloc::rt_allocations();
        alloc::mark_rt_thread(false);
        assert_eq!(v.len(), 100);
        assert!(after > before, "a Vec on a marked thread must be counted");
        assert!(alloc::counting_installed());
    })
    .join()
    .unwrap();
}

/// The loop's config in a sandbox: a 1 ms period, a short horizon and solver budget, the
/// UDP output to `udp`.
fn sandbox_config(udp: &str) -> (Config, Sandbox) {
    let sb = Sandbox::with_overrides("dalloc", "");
    let mut c = Config::default();
    c.ipc.prefix = sb.prefix.clone();
    c.ipc.root_path = sb.root_path();
    c.controller.period_us = 1000;
    c.controller.lock_memory = false;
    c.controller.frame_stale_ms = 100;
    c.horizon.steps = 12;
    c.solver.max_iterations = 10;
    c.solver.time_budget_us = 600;
    c.output.udp = udp.to_string();
    c.validate().unwrap();
    (c, sb)
}

#[test]
fn real_loop_is_allocation_free_after_warm_up() {
    // The car's command datagrams go to a socket nobody reads (the kernel drops what
    // overflows its buffer; the sends succeed).
    let car_rx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let (cfg, _sb) = sandbox_config(&car_rx.local_addr().unwrap().to_string());
    let p = Params::from_config(&cfg);
    let done = Arc::new(AtomicBool::new(false));
    let normal_seen = Arc::new(AtomicU64::new(0));
    let publishers_made = Arc::new(AtomicU64::new(0));

    // Traffic: frames at 1 kHz (closed loop on the published commands), advice at 20 Hz;
    // the frame publisher is dropped and re-created every 3 s.
    let traffic = {
        let cfg = cfg.clone();
        let done = done.clone();
        let normal_seen = normal_seen.clone();
        let made = publishers_made.clone();
        std::thread::spawn(move || {
            let icfg = ipc::config(&cfg.ipc.prefix, &cfg.ipc.root_path).unwrap();
            let node = ipc::node("daemon-alloc-traffic", &icfg).unwrap();
            let mut fpub =
                Some(ipc::publisher::<TrafficFrame>(&node, service::TRAFFIC_FRAME).unwrap());
            made.fetch_add(1, Ordering::Relaxed);
            let mut apub =
                Some(ipc::publisher::<LambdaAdvice>(&node, service::LAMBDA_ADVICE).unwrap());
            let csub = ipc::subscriber::<ControlCommand>(&node, service::CONTROL_COMMAND).unwrap();
            let mut g = TrafficGen::new(&p, 5, 7);
            let mut u = [0.0, 0.0];
            let start = std::time::Instant::now();
            let mut k = 0u64;
            let mut last_restart = 0u64;
            while !done.load(Ordering::Acquire) {
                k += 1;
                if let Some(c) = ipc::take_latest(&csub) {
                    u = [c.ux, c.uy];
                    if c.mode == MODE_NORMAL {
                        normal_seen.fetch_add(1, Ordering::Relaxed);
                    }
                }
                g.advance(0.001, u);
                let now = ipc::monotonic_ns();
                let f = g.frame(now);
                let secs = start.elapsed().as_secs();
                if secs >= last_restart + 3 {
                    last_restart = secs;
                    // A "restarted" publisher: the subscriber connects to a new one.
                    drop(fpub.take());
                    fpub = Some(
                        ipc::publisher::<TrafficFrame>(&node, service::TRAFFIC_FRAME).unwrap(),
                    );
                    made.fetch_add(1, Ordering::Relaxed);
                    // And a "restarted LLM bridge".
                    drop(apub.take());
                    apub = Some(
                        ipc::publisher::<LambdaAdvice>(&node, service::LAMBDA_ADVICE).unwrap(),
                    );
                }
                if let Some(fp) = &fpub {
                    let _ = fp.send_copy(f);
                }
                if k.is_multiple_of(50)
                    && let Some(ap) = &apub
                {
                    let _ = ap.send_copy(g.advice(&f, now));
                }
                std::thread::sleep(Duration::from_micros(900));
            }
            drop(fpub);
        })
    };

    let mut opts = RunOptions::new(InputKind::Ipc);
    opts.max_cycles = Some(10_500);
    opts.warmup_cycles = 500;
    let s = run(&cfg, &opts).unwrap();
    done.store(true, Ordering::Release);
    traffic.join().unwrap();

    eprintln!(
        "cycles {} frames {} advices {} normal {} min-risk {} published {} normal seen by test {} publishers {} wake p99 {} us compute p99 {} us skipped {} udp sent {} failed {} skipped {}",
        s.cycles,
        s.frames_received,
        s.advices_received,
        s.counters.normal,
        s.counters.minimum_risk,
        s.commands_published,
        normal_seen.load(Ordering::Relaxed),
        publishers_made.load(Ordering::Relaxed),
        s.wake.p99 / 1000,
        s.compute.p99 / 1000,
        s.skipped_periods,
        s.udp_sent,
        s.udp_failed,
        s.udp_skipped
    );
    assert!(s.alloc_counting, "counting allocator must be active");
    assert_eq!(s.cycles, 10_500);
    assert!(s.cycles - s.warmup_cycles >= 10_000);
    // The loop really worked on moving traffic from iceoryx2, and published.
    assert!(s.frames_received > 5_000, "frames {}", s.frames_received);
    assert!(s.advices_received > 50, "advices {}", s.advices_received);
    assert!(
        s.counters.normal > 9_000,
        "normal cycles {}",
        s.counters.normal
    );
    assert!(
        s.commands_published > 9_000,
        "published {}",
        s.commands_published
    );
    assert!(normal_seen.load(Ordering::Relaxed) > 1_000);
    assert!(
        s.udp_sent > 9_000,
        "car command datagrams sent {}",
        s.udp_sent
    );
    assert_eq!(s.udp_failed, 0);
    assert!(
        publishers_made.load(Ordering::Relaxed) >= 3,
        "publisher restarts happened"
    );
    assert_eq!(
        s.rt_allocs_after_warmup, 0,
        "heap allocations on the real-time thread"
    );
}
