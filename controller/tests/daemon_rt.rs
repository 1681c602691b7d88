//! The real loop's timing accounting and real-time set-up reporting.

use controller::config::Config;
use controller::daemon::{InputKind, RunOptions, run};
use std::time::{Duration, Instant};

fn generated() -> RunOptions {
    let mut o = RunOptions::new(InputKind::Generated {
        n_obstacles: 5,
        seed: 9,
        frame_period_us: 2000,
        advice_period_ms: 50,
    });
    o.publish = false;
    o
}

#[test]
fn overruns_skip_ahead_and_every_period_is_accounted_for() {
    // A 200 us period with a 48-step horizon (a debug build solves in ~1-3 ms): nearly
    // every cycle overruns. Skip-ahead means: each period start is either a cycle or a
    // counted skipped period, so cycles + skipped = elapsed / period.
    let mut c = Config::default();
    c.controller.period_us = 200;
    c.controller.lock_memory = false;
    c.validate().unwrap();
    let mut o = generated();
    o.duration = Some(Duration::from_secs(2));
    let t0 = Instant::now();
    let s = run(&c, &o).unwrap();
    let elapsed = t0.elapsed().as_secs_f64();
    let periods = (s.cycles + s.skipped_periods) as f64;
    let expected = elapsed / 200e-6;
    eprintln!(
        "cycles {} skipped {} misses {} elapsed {elapsed:.3} s -> {expected:.0} periods; compute p50 {} us",
        s.cycles,
        s.skipped_periods,
        s.deadline_misses,
        s.compute.p50 / 1000
    );
    // Every late cycle skipped at least the period it overran into.
    assert!(s.skipped_periods >= s.deadline_misses);
    if cfg!(debug_assertions) {
        // Unoptimised solves are far longer than 200 us: the overrun path ran.
        assert!(s.skipped_periods > 0 && s.deadline_misses > 0);
    }
    // Set-up and tear-down around the loop take some of `elapsed`: allow 10 %.
    assert!(periods <= expected * 1.01 + 2.0, "{periods} > {expected}");
    assert!(periods >= expected * 0.9, "{periods} < {expected}");
    // Skip, never catch up: a cycle never starts more than one period late because of
    // an earlier overrun (wake latency stays a scheduling figure, not a backlog).
    assert!(s.wake.p50 < 200_000, "wake p50 {} ns", s.wake.p50);
}

#[test]
fn an_easy_period_has_no_misses_and_real_time_set_up_is_reported() {
    let mut c = Config::default();
    c.controller.period_us = 20_000;
    c.controller.lock_memory = false;
    c.controller.realtime_priority = 10;
    c.horizon.steps = 12;
    c.validate().unwrap();
    let mut o = generated();
    o.max_cycles = Some(50);
    let s = run(&c, &o).unwrap();
    assert_eq!(s.cycles, 50);
    assert_eq!(s.skipped_periods, 0);
    // SCHED_FIFO works as root / with CAP_SYS_NICE; elsewhere it must fail loudly.
    match &s.setup.fifo {
        Some(Ok(())) => assert!(s.setup.failures().is_none()),
        Some(Err(e)) => {
            assert!(e.to_string().contains("SCHED_FIFO"), "{e}");
            assert!(s.setup.failures().is_some());
        }
        None => panic!("priority 10 was requested"),
    }
    assert!(s.setup.mlock.is_none() && s.setup.affinity.is_none());
}

#[test]
fn a_failed_set_up_without_require_realtime_runs_degraded_and_says_why() {
    let mut c = Config::default();
    c.controller.period_us = 20_000;
    c.controller.lock_memory = false;
    c.controller.cpu_affinity = vec![1023];
    c.horizon.steps = 12;
    c.validate().unwrap();
    let mut o = generated();
    o.max_cycles = Some(20);
    let s = run(&c, &o).unwrap();
    assert_eq!(s.cycles, 20);
    let f = s.setup.failures().expect("affinity to CPU 1023 must fail");
    assert!(f.contains("CPU affinity"), "{f}");
}
