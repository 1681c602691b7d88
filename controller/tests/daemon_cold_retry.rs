//! The daemon's cold retry: when the warm-started solve (the previous plan shifted) of the
//! chosen vector comes back infeasible, the same vector gets one cold solve before the
//! minimum-risk manoeuvre is considered (`daemon::step`, docs/controller.md).

use controller::State;
use controller::config::Config;
use controller::daemon::step::Controller;
use controller::mpc::NoClock;
use shm_types::*;

mod daemon_common;
use daemon_common::obj;

/// Two lanes, the ego in lane 0 at 20 m/s behind a car at 20.66 m/s, three slower cars
/// far ahead (found by a random search of 2-3 lane scenes with the rules only: here the
/// warm start is infeasible in most of the first 60 cycles while a cold solve of the same
/// vector is not).
#[test]
fn an_infeasible_warm_start_is_retried_cold_and_the_cycle_stays_normal() {
    let mut c = Config::default();
    c.road.n_lanes = 2;
    c.validate().unwrap();
    let mut e: State = [0.0, 2.0, 20.0, 0.0];
    let mut cars: [State; 4] = [
        [136.53368731075773, 2.0, 13.697990401869426, 0.0],
        [46.761551724797926, 2.0, 20.656886703823467, 0.0],
        [142.7938014056287, 6.0, 14.121548853835261, 0.0],
        [152.16594320229714, 6.0, 11.166802678527421, 0.0],
    ];
    let mut ctl = Controller::from_config(&c);
    let mut now = 1_000_000_000_000u64;
    let mut retried_cycles = 0;
    for cycle in 0..100u64 {
        let mut f = TrafficFrame {
            seq: cycle + 1,
            stamp_ns: now,
            n_obstacles: cars.len() as u32,
            ego: obj(0, e),
            ..TrafficFrame::default()
        };
        for (i, (dst, s)) in f.obstacles.iter_mut().zip(cars.iter()).enumerate() {
            *dst = obj(i as u32 + 1, *s);
        }
        let before = *ctl.counters();
        let mut out = ControlCommand::default();
        ctl.step(Some(&f), None, now, &NoClock, &mut out);
        let after = *ctl.counters();
        if after.cold_retries > before.cold_retries {
            // The counter only moves when the warm solve was infeasible: the retry must
            // have rescued the cycle with a usable plan.
            retried_cycles += 1;
            assert_eq!(
                (out.mode, out.reason),
                (MODE_NORMAL, CMD_REASON_OK),
                "cycle {cycle}: {out:?}"
            );
            assert_ne!(out.solve_status, SOLVE_INFEASIBLE, "cycle {cycle}");
            assert!(out.iterations > 0);
        }
        assert_eq!(out.mode, MODE_NORMAL, "cycle {cycle}");
        e = controller::ddp::dynamics(0.01, &e, &[out.ux, out.uy]);
        for s in cars.iter_mut() {
            s[0] += s[2] * 0.01;
        }
        now += 10_000_000;
    }
    let n = ctl.counters();
    assert!(
        retried_cycles >= 10,
        "precondition: the scene must exercise the retry (retried {retried_cycles} cycles)"
    );
    assert_eq!((n.infeasible, n.minimum_risk), (0, 0), "{n:?}");
}
