//! The daemon's pure step function: every lambda decision path, the minimum-risk
//! manoeuvre (stale frame, invalid ego, infeasible corridor) and the recovery from it.

use controller::config::Config;
use controller::daemon::recorder::command_bytes;
use controller::daemon::traffic::TrafficGen;
use controller::lambda::rules_lambda;
use controller::supervisor::{
    Controller, Limits, MRM_LEAD_GAP_M, lead_decel, mrm_clearance, mrm_control, mrm_target,
    nearest_lane,
};
use controller::{Obstacle, Params};
use shm_types::*;

mod daemon_common;
use daemon_common::{step, used};

const NOW: u64 = 1_000_000_000_000;
const MS: u64 = 1_000_000;

fn cfg(lanes: u32) -> Config {
    let mut c = Config::default();
    c.road.n_lanes = lanes;
    c.validate().unwrap();
    c
}

fn obj(id: u32, x: f64, y: f64, vx: f64) -> ObjectState {
    ObjectState {
        x,
        y,
        vx,
        id,
        flags: OBJ_VALID,
        ..ObjectState::default()
    }
}

fn frame(stamp_ns: u64, ego: ObjectState, obstacles: &[ObjectState]) -> TrafficFrame {
    let mut f = TrafficFrame {
        seq: 1,
        stamp_ns,
        n_obstacles: obstacles.len() as u32,
        ego,
        ..TrafficFrame::default()
    };
    f.obstacles[..obstacles.len()].copy_from_slice(obstacles);
    f
}

fn advice(heartbeat_ns: u64, entries: &[(u32, i32)]) -> LambdaAdvice {
    let mut a = LambdaAdvice {
        seq: 5,
        source: ADVICE_LLM,
        heartbeat_ns,
        decided_ns: heartbeat_ns,
        n: entries.len() as u32,
        ..LambdaAdvice::default()
    };
    for (e, &(id, l)) in a.entries.iter_mut().zip(entries) {
        *e = LambdaEntry {
            obstacle_id: id,
            lambda: l,
        };
    }
    a
}

/// A single middle-lane obstacle far ahead on 3 lanes: both sides are feasible. Returns
/// (frame, rules' lambda).
fn middle_lane_scene(c: &Config) -> (TrafficFrame, i8) {
    let f = frame(NOW, obj(0, 0.0, 2.0, 20.0), &[obj(1, 60.0, 6.0, 10.0)]);
    let p = Params::from_config(c);
    let mut rules = [0i8];
    let o = Obstacle {
        id: 1,
        x: 60.0,
        y: 6.0,
        vx: 10.0,
        ..Obstacle::default()
    };
    rules_lambda(&p, &[0.0, 2.0, 20.0, 0.0], &[o], &mut rules);
    (f, rules[0])
}

#[test]
fn no_frame_yet_waits_with_a_zero_command() {
    let c = cfg(3);
    let mut ctl = Controller::from_config(&c);
    let cmd = step(&mut ctl, None, None, NOW);
    assert_eq!(cmd.mode, MODE_WAITING);
    assert_eq!(cmd.reason, CMD_REASON_NO_FRAME);
    assert_eq!((cmd.ux, cmd.uy), (0.0, 0.0));
    assert_eq!(cmd.solve_status, SOLVE_NOT_RUN);
}

#[test]
fn fresh_valid_llm_advice_is_used_even_when_it_differs_from_the_rules() {
    let c = cfg(3);
    let (f, rule) = middle_lane_scene(&c);
    let llm = -rule as i32;
    let mut ctl = Controller::from_config(&c);
    let a = advice(NOW - 10 * MS, &[(1, llm)]);
    let cmd = step(&mut ctl, Some(&f), Some(&a), NOW);
    assert_eq!(cmd.mode, MODE_NORMAL, "{cmd:?}");
    assert_eq!(used(&cmd), vec![(1, llm, LAMBDA_SRC_LLM, LREASON_USED)]);
    assert_eq!(cmd.advice_seq, 5);
    assert_eq!(cmd.advice_age_ns, 10 * MS);
    assert!(cmd.iterations > 0 && cmd.horizon == c.horizon.steps);
    assert_eq!(ctl.counters().lambda_llm, 1);
}

#[test]
fn stale_advice_falls_back_to_the_rules() {
    let c = cfg(3);
    let (f, rule) = middle_lane_scene(&c);
    let mut ctl = Controller::from_config(&c);
    let stale = NOW - c.controller.advice_stale_ms * MS - 1;
    let a = advice(stale, &[(1, -rule as i32)]);
    let cmd = step(&mut ctl, Some(&f), Some(&a), NOW);
    assert_eq!(cmd.mode, MODE_NORMAL);
    assert_eq!(
        used(&cmd),
        vec![(1, rule as i32, LAMBDA_SRC_RULES, LREASON_STALE)]
    );
    // Exactly at the limit it is still fresh.
    let a = advice(
        NOW - c.controller.advice_stale_ms * MS,
        &[(1, -rule as i32)],
    );
    let cmd = step(&mut ctl, Some(&f), Some(&a), NOW);
    assert_eq!(used(&cmd)[0].3, LREASON_USED);
}

#[test]
fn advice_whose_ids_do_not_match_the_frame_falls_back_to_the_rules() {
    let c = cfg(3);
    let f = frame(
        NOW,
        obj(0, 0.0, 2.0, 20.0),
        &[obj(1, 60.0, 6.0, 10.0), obj(2, 120.0, 10.0, 10.0)],
    );
    let mut ctl = Controller::from_config(&c);
    for entries in [
        vec![(1, 1), (7, 1)],         // unknown id
        vec![(1, 1)],                 // missing id
        vec![(1, 1), (1, 1)],         // duplicate id
        vec![(1, 1), (2, 1), (3, 1)], // extra id
    ] {
        let a = advice(NOW, &entries);
        let cmd = step(&mut ctl, Some(&f), Some(&a), NOW);
        let u = used(&cmd);
        assert_eq!(u.len(), 2);
        for (i, (id, _, src, reason)) in u.into_iter().enumerate() {
            assert_eq!(id, i as u32 + 1);
            assert_eq!(
                (src, reason),
                (LAMBDA_SRC_RULES, LREASON_ID_MISMATCH),
                "{entries:?}"
            );
        }
    }
    // Same ids in another order are a match (matched by id, never by position).
    let p = Params::from_config(&c);
    let mut rules = [0i8; 2];
    let obs: Vec<Obstacle> = f
        .obstacles()
        .iter()
        .map(|o| Obstacle {
            id: o.id,
            x: o.x,
            y: o.y,
            vx: o.vx,
            ..Obstacle::default()
        })
        .collect();
    rules_lambda(&p, &[0.0, 2.0, 20.0, 0.0], &obs, &mut rules);
    let a = advice(NOW, &[(2, rules[1] as i32), (1, rules[0] as i32)]);
    let cmd = step(&mut ctl, Some(&f), Some(&a), NOW);
    assert_eq!(
        used(&cmd),
        vec![
            (1, rules[0] as i32, LAMBDA_SRC_LLM, LREASON_USED),
            (2, rules[1] as i32, LAMBDA_SRC_LLM, LREASON_USED)
        ]
    );
}

#[test]
fn advice_forcing_the_ego_through_an_obstacle_is_refused() {
    // Two lanes; the obstacle is right beside the ego in the upper lane. Passing above it
    // (-1) would cross its footprint.
    let c = cfg(2);
    let f = frame(NOW, obj(0, 0.0, 2.0, 15.0), &[obj(1, 2.0, 6.0, 15.0)]);
    let mut ctl = Controller::from_config(&c);
    let a = advice(NOW, &[(1, -1)]);
    let cmd = step(&mut ctl, Some(&f), Some(&a), NOW);
    assert_eq!(used(&cmd), vec![(1, 1, LAMBDA_SRC_RULES, LREASON_UNSAFE)]);
    assert_eq!(cmd.mode, MODE_NORMAL);
}

#[test]
fn advice_with_values_other_than_plus_minus_one_is_refused() {
    let c = cfg(3);
    let (f, rule) = middle_lane_scene(&c);
    let mut ctl = Controller::from_config(&c);
    for bad in [0, 2, -2, 257, i32::MIN] {
        let a = advice(NOW, &[(1, bad)]);
        let cmd = step(&mut ctl, Some(&f), Some(&a), NOW);
        assert_eq!(
            used(&cmd),
            vec![(1, rule as i32, LAMBDA_SRC_RULES, LREASON_UNSAFE)],
            "{bad}"
        );
    }
}

#[test]
fn infeasible_advice_is_replaced_by_the_rules_efficiency_choice() {
    // ocp.md scene B with the two cars stopped 20 m closer: ego in the top lane at
    // 20 m/s, obstacles at (25, 2) and (35, 6). The static rule (-1, +1) leaves no room
    // where the two windows overlap, and no speed profile stays out of that stretch (40 m
    // to stop, more than 8 m to jump in one stage): a certified infeasible vector. The
    // rules' efficiency check gives (-1, -1). (At 10 m/s, as in ocp.md, braking behind the
    // two cars keeps the corridor open: the vector is feasible and no longer refused.)
    let c = cfg(3);
    let f = frame(
        NOW,
        obj(0, 0.0, 10.0, 20.0),
        &[obj(1, 25.0, 2.0, 0.0), obj(2, 35.0, 6.0, 0.0)],
    );
    let mut ctl = Controller::from_config(&c);
    let a = advice(NOW, &[(1, -1), (2, 1)]);
    let cmd = step(&mut ctl, Some(&f), Some(&a), NOW);
    assert_eq!(
        used(&cmd),
        vec![
            (1, -1, LAMBDA_SRC_RULES, LREASON_INFEASIBLE),
            (2, -1, LAMBDA_SRC_RULES, LREASON_INFEASIBLE)
        ]
    );
    assert_eq!(cmd.mode, MODE_NORMAL);
}

#[test]
fn rules_advice_and_missing_advice_use_the_controllers_rules() {
    let c = cfg(3);
    let (f, rule) = middle_lane_scene(&c);
    let mut ctl = Controller::from_config(&c);
    let mut a = advice(NOW, &[(1, -rule as i32)]);
    a.source = ADVICE_RULES;
    let cmd = step(&mut ctl, Some(&f), Some(&a), NOW);
    assert_eq!(
        used(&cmd),
        vec![(1, rule as i32, LAMBDA_SRC_RULES, LREASON_NOT_LLM)]
    );
    let cmd = step(&mut ctl, Some(&f), None, NOW);
    assert_eq!(
        used(&cmd),
        vec![(1, rule as i32, LAMBDA_SRC_RULES, LREASON_NO_ADVICE)]
    );
    assert_eq!(cmd.advice_age_ns, u64::MAX);
}

/// Two lanes blocked side by side 15 m ahead of an ego at 20 m/s: no lambda leaves a
/// corridor and the ego cannot stop before it.
fn wall(now: u64) -> TrafficFrame {
    frame(
        now,
        obj(0, 0.0, 2.0, 20.0),
        &[obj(1, 15.0, 2.0, 0.0), obj(2, 15.0, 6.0, 0.0)],
    )
}

#[test]
fn infeasible_corridor_leads_to_the_minimum_risk_manoeuvre() {
    let c = cfg(2);
    let mut ctl = Controller::from_config(&c);
    let f = wall(NOW);
    for a in [None, Some(advice(NOW, &[(1, -1), (2, 1)]))] {
        let cmd = step(&mut ctl, Some(&f), a.as_ref(), NOW);
        assert_eq!(cmd.mode, MODE_MINIMUM_RISK, "{:?}", cmd.mode);
        assert_eq!(cmd.reason, CMD_REASON_INFEASIBLE);
        assert_eq!(cmd.solve_status, SOLVE_INFEASIBLE);
        // The wall is nearer than a stop at minimum_risk_decel: the manoeuvre brakes at
        // the limit (lead-vehicle braking, `lead_decel`).
        assert!(c.controller.minimum_risk_decel < -Params::from_config(&c).ux_min);
        assert_eq!(cmd.ux, Params::from_config(&c).ux_min);
        // Braking cannot stop before the wall, and both lane centres are blocked: the
        // manoeuvre evades to the lane line (y = 4, 2 m from both cars' centres, more than
        // the contact width 1.8 m), at the comfort cap of the lateral command.
        assert_eq!(cmd.uy, -Params::from_config(&c).ux_min);
        assert!(used(&cmd).iter().all(|l| l.2 == LAMBDA_SRC_RULES));
        // The manoeuvre's plan brakes to a stop on the lane line.
        let last = cmd.plan_states[cmd.horizon as usize];
        assert!(
            last[2].abs() < 1e-9 && (last[1] - 4.0).abs() < 1e-3,
            "{last:?}"
        );
    }
    assert!(ctl.counters().infeasible >= 2);
}

#[test]
fn stale_frame_brakes_in_lane_and_fresh_data_resumes_normal_control() {
    let c = cfg(3);
    let mut ctl = Controller::from_config(&c);
    let f = frame(NOW, obj(0, 0.0, 6.0, 20.0), &[obj(1, 80.0, 10.0, 10.0)]);
    let cmd = step(&mut ctl, Some(&f), None, NOW);
    assert_eq!(cmd.mode, MODE_NORMAL);
    let limit = c.controller.frame_stale_ms * MS;
    // At the limit: still fresh.
    let cmd = step(&mut ctl, Some(&f), None, NOW + limit);
    assert_eq!(cmd.mode, MODE_NORMAL);
    // Past it: minimum risk, for as long as no new frame comes.
    for k in 1..=50u64 {
        let now = NOW + limit + k * 10 * MS;
        let cmd = step(&mut ctl, Some(&f), None, now);
        assert_eq!(
            (cmd.mode, cmd.reason),
            (MODE_MINIMUM_RISK, CMD_REASON_STALE_FRAME)
        );
        assert_eq!(cmd.ux, -c.controller.minimum_risk_decel);
        assert!(cmd.uy.abs() < 1e-9, "holds lane 1 (y = 6): {}", cmd.uy);
        assert_eq!(cmd.frame_age_ns, now - NOW);
    }
    assert_eq!(ctl.counters().stale_frame, 50);
    // Fresh data again: normal control.
    let now = NOW + 2_000 * MS;
    let f2 = frame(now, obj(0, 30.0, 6.0, 18.0), &[obj(1, 100.0, 10.0, 10.0)]);
    let cmd = step(&mut ctl, Some(&f2), None, now);
    assert_eq!((cmd.mode, cmd.reason), (MODE_NORMAL, CMD_REASON_OK));
}

#[test]
fn invalid_ego_leads_to_the_minimum_risk_manoeuvre_and_recovers() {
    let c = cfg(3);
    let mut ctl = Controller::from_config(&c);
    let good = frame(NOW, obj(0, 0.0, 2.0, 20.0), &[]);
    assert_eq!(step(&mut ctl, Some(&good), None, NOW).mode, MODE_NORMAL);
    let mut no_flag = frame(NOW + 10 * MS, obj(0, 0.2, 2.0, 20.0), &[]);
    no_flag.ego.flags = OBJ_OCCLUDED;
    let mut nan = frame(NOW + 20 * MS, obj(0, 0.4, 2.0, 20.0), &[]);
    nan.ego.vy = f64::NAN;
    // vicon-ingest restarts its estimator after an outlier: valid, warming up, vx = 0.
    let mut warming = frame(NOW + 25 * MS, obj(0, 0.5, 2.0, 0.0), &[]);
    warming.ego.flags = OBJ_VALID | OBJ_WARMING_UP;
    for (f, now) in [
        (no_flag, NOW + 10 * MS),
        (nan, NOW + 20 * MS),
        (warming, NOW + 25 * MS),
    ] {
        let cmd = step(&mut ctl, Some(&f), None, now);
        assert_eq!(
            (cmd.mode, cmd.reason),
            (MODE_MINIMUM_RISK, CMD_REASON_INVALID_EGO)
        );
        assert_eq!(cmd.ux, -c.controller.minimum_risk_decel);
        assert!(cmd.ux.is_finite() && cmd.uy.is_finite());
    }
    let f = frame(NOW + 30 * MS, obj(0, 0.6, 2.0, 19.9), &[]);
    assert_eq!(
        step(&mut ctl, Some(&f), None, NOW + 30 * MS).mode,
        MODE_NORMAL
    );
}

#[test]
fn invalid_ego_without_any_history_still_brakes() {
    let c = cfg(3);
    let mut ctl = Controller::from_config(&c);
    let mut f = frame(NOW, obj(0, f64::NAN, f64::INFINITY, 20.0), &[]);
    f.ego.flags = 0;
    let cmd = step(&mut ctl, Some(&f), None, NOW);
    assert_eq!(cmd.mode, MODE_MINIMUM_RISK);
    assert_eq!((cmd.ux, cmd.uy), (-c.controller.minimum_risk_decel, 0.0));
}

#[test]
fn occluded_obstacles_are_kept_predicted_then_dropped() {
    let c = cfg(3);
    let mut ctl = Controller::from_config(&c);
    let limits = Limits::from_config(&c);
    let mut occluded = obj(1, 60.0, 6.0, 10.0);
    occluded.flags = OBJ_OCCLUDED;
    occluded.age_ns = 200 * MS;
    let f = frame(NOW, obj(0, 0.0, 2.0, 20.0), &[occluded]);
    let cmd = step(&mut ctl, Some(&f), None, NOW);
    assert_eq!(cmd.n_obstacles, 1);
    assert_eq!(cmd.lambda[0].obstacle_id, 1);
    occluded.age_ns = limits.occluded_keep_ns + 1;
    let f = frame(NOW, obj(0, 0.0, 2.0, 20.0), &[occluded]);
    let cmd = step(&mut ctl, Some(&f), None, NOW);
    assert_eq!(cmd.n_obstacles, 0);
    assert_eq!(ctl.counters().obstacles_dropped, 1);
    // Non-finite obstacle states are dropped too.
    let mut bad = obj(2, f64::NAN, 6.0, 10.0);
    bad.flags = OBJ_VALID;
    let f = frame(
        NOW,
        obj(0, 0.0, 2.0, 20.0),
        &[bad, obj(3, 80.0, 10.0, 10.0)],
    );
    let cmd = step(&mut ctl, Some(&f), None, NOW);
    assert_eq!(cmd.n_obstacles, 1);
    assert_eq!(cmd.lambda[0].obstacle_id, 3);
}

#[test]
fn minimum_risk_law_stops_in_the_lane_centre_within_the_limits() {
    let (p, l) = mrm_setup(3);
    // The last start is beyond the edge margin (y_hi = 11): the edge bound pulls it in.
    for (y0, vy0) in [(3.5, 0.8), (0.9, -0.3), (7.9, 1.5), (11.2, 0.0)] {
        let lane = nearest_lane(&p, y0);
        let mut s = [0.0, y0, 25.0, vy0];
        let dt = 0.01;
        for _ in 0..3000 {
            let u = mrm_control(&p, &l, (p.lane_centre(lane), false), &s, &[], 0.0);
            assert!(u[0] >= p.ux_min && u[0] <= 0.0 && u[0] >= -s[2].max(0.0) / p.dt - 1e-12);
            let inside = s[1] >= p.y_lo() && s[1] <= p.y_hi() && s[3].abs() < 2.0;
            if inside {
                assert!(u[1].abs() <= -p.ux_min + 1e-12, "{s:?} {u:?}");
            }
            s = advance(&s, &u, dt);
        }
        let yc = p.lane_centre(lane);
        assert!(
            (s[1] - yc).abs() < 0.02,
            "y0 {y0}: y {} vs lane centre {yc}",
            s[1]
        );
        assert!(s[2] < 1e-9 && s[3].abs() < 0.02, "{s:?}");
    }
}

#[test]
fn lead_decel_brakes_for_the_closing_car_in_the_path_only() {
    let c = cfg(3);
    let p = Params::from_config(&c);
    let len = (p.ego_length + p.obstacle_length) / 2.0;
    let ego = [100.0, 2.0, 25.0, 0.0];
    let lane0 = p.lane_centre(0);
    let car = |x: f64, y: f64, vx: f64| Obstacle {
        id: 1,
        x,
        y,
        vx,
        vy: 0.0,
        ax: 0.0,
    };
    // 30 m ahead in the ego's lane at 15 m/s: dv^2 / (2 (gap - margin)).
    let want = 100.0 / (2.0 * (30.0 - len - MRM_LEAD_GAP_M));
    let a = lead_decel(&p, &ego, lane0, &[car(130.0, 2.0, 15.0)], 0.0);
    assert!((a - want).abs() < 1e-12, "{a} {want}");
    // Predicted 1 s ahead: the lead is 15 m further (the ego's state is already there).
    let a1 = lead_decel(&p, &ego, lane0, &[car(115.0, 2.0, 15.0)], 1.0);
    assert!((a1 - want).abs() < 1e-12, "{a1} {want}");
    // Next lane, behind, or faster: nothing to brake for.
    assert_eq!(
        lead_decel(&p, &ego, lane0, &[car(130.0, 6.0, 15.0)], 0.0),
        0.0
    );
    assert_eq!(
        lead_decel(&p, &ego, lane0, &[car(90.0, 2.0, 15.0)], 0.0),
        0.0
    );
    assert_eq!(
        lead_decel(&p, &ego, lane0, &[car(130.0, 2.0, 26.0)], 0.0),
        0.0
    );
    // In the held lane while the ego is still beside it (changing lanes): counted.
    let between = [100.0, 4.0, 25.0, 0.0];
    assert!(
        lead_decel(
            &p,
            &between,
            p.lane_centre(1),
            &[car(130.0, 6.0, 15.0)],
            0.0
        ) > 0.0
    );
    // Margin gone: infinite (the law clamps it to the braking limit).
    let close = car(100.0 + len + 1.0, 2.0, 15.0);
    assert_eq!(lead_decel(&p, &ego, lane0, &[close], 0.0), f64::INFINITY);
    let u = mrm_control(
        &p,
        &Limits::from_config(&c),
        (p.lane_centre(0), false),
        &ego,
        &[close],
        0.0,
    );
    assert_eq!(u[0], p.ux_min);
}

/// A slow car ahead in the lane: the fixed minimum-risk deceleration (3 m/s^2) runs into
/// it, the lead-aware law stops behind it.
#[test]
fn minimum_risk_law_stops_behind_a_slow_lead() {
    let (p, l) = mrm_setup(3);
    let (len, _) = p.contact_half_extents();
    let run = |aware: bool| -> f64 {
        let mut s = [0.0, 2.0, 25.0, 0.0];
        let mut lead = Obstacle {
            id: 1,
            x: 40.0,
            y: 2.0,
            vx: 9.0,
            vy: 0.0,
            ax: 0.0,
        };
        let dt = 0.01;
        let mut min_gap = f64::INFINITY;
        for _ in 0..2000 {
            let traffic = [lead];
            let target = (p.lane_centre(0), false);
            let u = mrm_control(&p, &l, target, &s, if aware { &traffic } else { &[] }, 0.0);
            s = advance(&s, &u, dt);
            lead.x += lead.vx * dt;
            min_gap = min_gap.min(lead.x - s[0] - len);
        }
        min_gap
    };
    let fixed = run(false);
    let aware = run(true);
    assert!(
        fixed < 0.0,
        "the fixed deceleration should run into the lead: {fixed}"
    );
    assert!(aware > 0.5 * MRM_LEAD_GAP_M, "lead-aware gap {aware}");
}

#[test]
fn the_step_is_deterministic() {
    let c = cfg(3);
    let p = Params::from_config(&c);
    let run = || {
        let mut g = TrafficGen::new(&p, 5, 42);
        let mut ctl = Controller::from_config(&c);
        let mut out = Vec::new();
        let mut u = [0.0, 0.0];
        for k in 0..100u64 {
            let now = NOW + k * 10 * MS;
            g.advance(0.01, u);
            let f = g.frame(now);
            let a = g.advice(&f, now);
            let cmd = step(&mut ctl, Some(&f), Some(&a), now);
            u = [cmd.ux, cmd.uy];
            out.extend_from_slice(command_bytes(&cmd));
        }
        out
    };
    assert_eq!(run(), run());
}

/// A shm type from its bytes (any bit pattern is a value of a Pod type).
fn from_bytes<T: bytemuck::Pod>(b: &[u8]) -> T {
    bytemuck::pod_read_unaligned(b)
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(200))]

    /// Shared memory is outside input: arbitrary frame and advice bytes (NaN, infinities,
    /// huge counts, any flags and ids) never make the step panic, and the command it
    /// writes is finite.
    #[test]
    fn arbitrary_frames_and_advice_never_break_the_step(
        fb in proptest::collection::vec(proptest::prelude::any::<u8>(), std::mem::size_of::<TrafficFrame>()),
        ab in proptest::collection::vec(proptest::prelude::any::<u8>(), std::mem::size_of::<LambdaAdvice>()),
        age_ms in 0u64..200,
    ) {
        let c = cfg(3);
        let mut ctl = Controller::from_config(&c);
        let mut f: TrafficFrame = from_bytes(&fb);
        let a: LambdaAdvice = from_bytes(&ab);
        f.stamp_ns = NOW - age_ms * MS;
        let cmd = step(&mut ctl, Some(&f), Some(&a), NOW);
        proptest::prop_assert!(cmd.ux.is_finite() && cmd.uy.is_finite(), "{:?}", (cmd.ux, cmd.uy));
        proptest::prop_assert!(cmd.n_obstacles as usize <= MAX_OBSTACLES);
        // And a sane frame afterwards is handled normally.
        let good = frame(NOW, obj(0, 0.0, 2.0, 20.0), &[obj(1, 60.0, 6.0, 10.0)]);
        let cmd = step(&mut ctl, Some(&good), None, NOW);
        proptest::prop_assert_eq!(cmd.mode, MODE_NORMAL);
    }
}

#[test]
fn the_controllers_lambda_does_not_flip_on_measurement_noise() {
    // A middle-lane obstacle on 3 lanes sits at y = r_w / 2, exactly where the static rule
    // switches sides: millimetres of measurement noise flip the rules' lambda. Seen in
    // closed loop with the simulator (paper_3lane_7): the MPC, told left/right/left...,
    // drove straight into the obstacle. The controller keeps its previous choice.
    let c = cfg(3);
    let p = Params::from_config(&c);
    let rules_of = |oy: f64| {
        let ob = Obstacle {
            id: 4,
            x: 40.0,
            y: oy,
            vx: 13.0,
            ..Obstacle::default()
        };
        let mut r = [0i8];
        rules_lambda(&p, &[0.0, 6.0, 25.0, 0.0], &[ob], &mut r);
        r[0]
    };
    let noise = [0.004, -0.004];
    assert_ne!(
        rules_of(6.0 + noise[0]),
        rules_of(6.0 + noise[1]),
        "precondition: the rules flip with the noise"
    );
    let mut ctl = Controller::from_config(&c);
    let mut first = None;
    for k in 0..40u64 {
        let now = NOW + k * 10 * MS;
        let oy = 6.0 + noise[(k % 2) as usize];
        let f = frame(
            now,
            obj(0, 0.25 * k as f64, 6.0, 25.0),
            &[obj(4, 40.0 + 0.13 * k as f64, oy, 13.0)],
        );
        let cmd = step(&mut ctl, Some(&f), None, now);
        assert_eq!(cmd.mode, MODE_NORMAL);
        let l = cmd.lambda[0].lambda;
        assert_eq!(*first.get_or_insert(l), l, "cycle {k}: lambda flipped");
        assert_eq!(cmd.lambda[0].source, LAMBDA_SRC_RULES);
    }
    assert!(ctl.counters().lambda_held >= 15);
}

#[test]
fn a_held_lambda_that_becomes_infeasible_is_dropped() {
    // Ego in the top lane, one obstacle in the middle lane: the controller passes it above
    // (-1). Then a second obstacle appears in the top lane beside the first one: passing
    // above the first is now impossible and the held -1 must go.
    let c = cfg(3);
    let mut ctl = Controller::from_config(&c);
    let f = frame(NOW, obj(0, 0.0, 10.0, 20.0), &[obj(1, 50.0, 6.0, 10.0)]);
    let cmd = step(&mut ctl, Some(&f), None, NOW);
    let before = cmd.lambda[0].lambda;
    let f = frame(
        NOW + 10 * MS,
        obj(0, 0.2, 10.0, 20.0),
        &[obj(1, 50.1, 6.0, 10.0), obj(2, 50.1, 10.0, 10.0)],
    );
    let cmd = step(&mut ctl, Some(&f), None, NOW + 10 * MS);
    let p = Params::from_config(&c);
    let obs = [
        Obstacle {
            id: 1,
            x: 50.1,
            y: 6.0,
            vx: 10.0,
            ..Obstacle::default()
        },
        Obstacle {
            id: 2,
            x: 50.1,
            y: 10.0,
            vx: 10.0,
            ..Obstacle::default()
        },
    ];
    let used = [cmd.lambda[0].lambda as i8, cmd.lambda[1].lambda as i8];
    assert!(
        controller::lambda::check_lambda(&p, &[0.2, 10.0, 20.0, 0.0], &obs, &used).is_ok(),
        "kept an infeasible vector: before {before}, now {used:?}"
    );
}

/// Footprint overlap of the ego and an obstacle (the simulator's collision test).
fn overlaps(p: &Params, e: &[f64; 4], o: &[f64; 4]) -> bool {
    (o[0] - e[0]).abs() < (p.ego_length + p.obstacle_length) / 2.0
        && (o[1] - e[1]).abs() < (p.ego_width + p.obstacle_width) / 2.0
}

/// Closed loop of the step on constant-velocity traffic: the ego is a double integrator
/// driven by the command (held for the 10 ms period, integrated in 1 ms steps, a braking
/// ego stops instead of reversing). Returns the smallest footprint clearance seen (m,
/// negative: overlap) and whether any overlap occurred.
fn closed_loop_clearance(c: &Config, ego0: [f64; 4], obs0: &[(u32, [f64; 4])], secs: f64) -> f64 {
    let p = Params::from_config(c);
    let mut ctl = Controller::from_config(c);
    let mut e = ego0;
    let mut obs: Vec<(u32, [f64; 4])> = obs0.to_vec();
    let period = 10 * MS;
    let mut now = NOW;
    let mut min_clear = f64::INFINITY;
    let cycles = (secs / 0.01).round() as usize;
    for _ in 0..cycles {
        let objs: Vec<ObjectState> = obs
            .iter()
            .map(|&(id, s)| ObjectState {
                vy: s[3],
                ..obj(id, s[0], s[1], s[2])
            })
            .collect();
        let ego = ObjectState {
            vy: e[3],
            ..obj(0, e[0], e[1], e[2])
        };
        let cmd = step(&mut ctl, Some(&frame(now, ego, &objs)), None, now);
        for _ in 0..10 {
            let dt = 0.001;
            let ux = if e[2] <= 0.0 && cmd.ux < 0.0 {
                0.0
            } else {
                cmd.ux
            };
            e = [
                e[0] + e[2] * dt + ux * dt * dt / 2.0,
                e[1] + e[3] * dt + cmd.uy * dt * dt / 2.0,
                (e[2] + ux * dt).max(0.0),
                e[3] + cmd.uy * dt,
            ];
            for (_, s) in obs.iter_mut() {
                s[0] += s[2] * dt;
                s[1] += s[3] * dt;
            }
            for (_, s) in &obs {
                let cx = (s[0] - e[0]).abs() - (p.ego_length + p.obstacle_length) / 2.0;
                let cy = (s[1] - e[1]).abs() - (p.ego_width + p.obstacle_width) / 2.0;
                min_clear = min_clear.min(cx.max(cy));
                assert_eq!(overlaps(&p, &e, s), cx.max(cy) < 0.0);
            }
        }
        now += period;
    }
    min_clear
}

/// Generated scene 17 of `corra experiment` (seed 1) at t = 10.6 s, every car at constant
/// speed from there on: a 2-lane road, the ego at 27 m/s between the lanes, car 3 (lane 0,
/// 28 m ahead, 14.6 m/s: passed above) and car 5 (lane 1, 57 m ahead, 9.8 m/s: passed
/// below), then cars 4 and 6 in lane 0. Before the one-step lag compensation of the
/// corridor (`step::lag_compensate`) the closed loop slid into car 5's footprint (the
/// bound at the ego's stage position constrains only the next stage, 5 m closer at this
/// closing speed) with a converged, "feasible" plan every cycle.
#[test]
fn dense_two_lane_slalom_keeps_clear_of_every_footprint() {
    let c = cfg(2);
    let ego = [258.0, 5.12, 26.93, 0.30];
    let obs = [
        (3, [258.0 + 28.2, 2.0, 14.61, 0.0]),
        (5, [258.0 + 56.8, 6.0, 9.76, 0.0]),
        (4, [258.0 + 80.3, 2.0, 15.52, 0.0]),
        (6, [258.0 + 82.8, 2.0, 8.26, 0.0]),
    ];
    let clear = closed_loop_clearance(&c, ego, &obs, 6.0);
    assert!(clear > 0.0, "footprint overlap of {:.3} m", -clear);
}

/// The compensation shifts each obstacle by its closing distance over one stage and
/// nothing else.
#[test]
fn lag_compensation_shifts_by_the_closing_distance_over_one_stage() {
    use controller::supervisor::lag_compensate;
    let p = Params::from_config(&cfg(3));
    let ego = [10.0, 6.0, 25.0, 0.0];
    let obs = [
        Obstacle {
            id: 1,
            x: 50.0,
            y: 2.0,
            vx: 10.0,
            vy: 0.3,
            ax: 0.1,
        },
        Obstacle {
            id: 2,
            x: 30.0,
            y: 10.0,
            vx: 30.0,
            vy: 0.0,
            ax: 0.0,
        },
    ];
    let mut out = [Obstacle::default(); 2];
    lag_compensate(&p, &ego, &obs, &mut out);
    assert!((out[0].x - (50.0 - 15.0 * p.dt)).abs() < 1e-12);
    assert!((out[1].x - (30.0 + 5.0 * p.dt)).abs() < 1e-12);
    for (a, b) in out.iter().zip(&obs) {
        assert_eq!((a.id, a.y, a.vx, a.vy, a.ax), (b.id, b.y, b.vx, b.vy, b.ax));
    }
}

/// One step of the ego's double integrator under `u` (`ddp::dynamics`), its speed held
/// at 0 or above.
fn advance(s: &[f64; 4], u: &[f64; 2], dt: f64) -> [f64; 4] {
    let mut n = controller::ddp::dynamics(dt, s, u);
    n[2] = n[2].max(0.0);
    n
}

/// The built-in configuration's solver parameters and limits for `lanes` lanes (the
/// minimum-risk manoeuvre's tests).
fn mrm_setup(lanes: u32) -> (Params, Limits) {
    let c = cfg(lanes);
    (Params::from_config(&c), Limits::from_config(&c))
}

fn car(id: u32, x: f64, y: f64, vx: f64, ax: f64) -> Obstacle {
    Obstacle {
        id,
        x,
        y,
        vx,
        vy: 0.0,
        ax,
    }
}

/// The minimum-risk target: the nearest lane centre on an open road, with a car far ahead,
/// or with a follower in the ego's own lane (braking in lane is what it must expect); an
/// adjacent free lane when braking cannot stop behind the car ahead; the lane line when a
/// car is beside in that lane too.
#[test]
fn minimum_risk_target_evades_only_traffic_it_would_meet() {
    let (p, l) = mrm_setup(3);
    let (_, wid) = p.contact_half_extents();
    let ego = [100.0, 6.3, 25.0, 0.0];
    assert_eq!(mrm_target(&p, &l, &ego, &[], 0.0), (6.0, false));
    // 120 m ahead at 15 m/s: braking at the limit stops well behind it.
    let far = car(1, 220.0, 6.0, 15.0, 0.0);
    assert_eq!(mrm_clearance(&p, &l, &ego, 6.0, &[far], 0.0), f64::INFINITY);
    assert_eq!(mrm_target(&p, &l, &ego, &[far], 0.0), (6.0, false));
    // A faster follower 10 m behind in the ego's lane: not counted there.
    let follower = car(2, 90.0, 6.0, 30.0, 0.0);
    assert_eq!(mrm_target(&p, &l, &ego, &[follower], 0.0), (6.0, false));
    // 15 m ahead at 10 m/s: braking at 5 m/s^2 cannot stop behind it; both adjacent lanes
    // are free (equal clearance: the nearer centre, y = 2 and y = 10 are 4.3 and 3.7 m away).
    let near = car(3, 115.0, 6.0, 10.0, 0.0);
    assert!(mrm_clearance(&p, &l, &ego, 6.0, &[near], 0.0) < wid);
    assert_eq!(mrm_target(&p, &l, &ego, &[near], 0.0), (10.0, true));
    // The same with a car beside in the upper lane (and the same follower): the lower
    // lane.
    let beside = car(4, 101.0, 10.0, 25.0, 0.0);
    assert_eq!(
        mrm_target(&p, &l, &ego, &[near, beside, follower], 0.0),
        (2.0, true)
    );
    // And a car beside in the lower lane as well: the lane line nearer to the ego (2 m
    // from both cars it meets there: more than the contact width).
    let beside_low = car(5, 99.0, 2.0, 25.0, 0.0);
    let t = mrm_target(&p, &l, &ego, &[near, beside, beside_low], 0.0);
    assert_eq!(t, (8.0, true));
    assert!(mrm_clearance(&p, &l, &ego, t.0, &[near, beside, beside_low], 0.0) > wid);
}

/// The way to the target counts, not only the target: a car beside in the middle lane
/// blocks the far lane's centre (the ego would cross its lane), and a faster car coming
/// from behind in the upper lane (not in the ego's band, so not a follower) blocks the
/// upper lane line. Both times the lane line next to the ego is chosen.
#[test]
fn minimum_risk_target_does_not_cross_traffic_on_the_way() {
    let (p, l) = mrm_setup(3);
    let (_, wid) = p.contact_half_extents();
    let ego = [100.0, 2.0, 25.0, 0.0];
    let ahead = car(1, 125.0, 2.0, 10.0, 0.0);
    let beside = car(2, 100.0, 6.0, 22.0, 0.0);
    // At y = 10 the car beside is 4 m away, but the path there crosses its lane.
    assert_eq!(
        mrm_clearance(&p, &l, &ego, 10.0, &[ahead, beside], 0.0),
        0.0
    );
    assert_eq!(mrm_target(&p, &l, &ego, &[ahead, beside], 0.0), (4.0, true));

    let ego = [100.0, 6.3, 25.0, 0.0];
    let ahead = car(1, 125.0, 6.0, 10.0, 0.0);
    let beside_low = car(2, 99.0, 2.0, 25.0, 0.0);
    let fast_behind = car(3, 90.0, 9.2, 30.0, 0.0);
    let traffic = [ahead, beside_low, fast_behind];
    let at8 = mrm_clearance(&p, &l, &ego, 8.0, &traffic, 0.0);
    assert!((at8 - 1.2).abs() < 1e-9 && at8 < wid, "{at8}");
    assert_eq!(mrm_target(&p, &l, &ego, &traffic, 0.0), (4.0, true));
}

/// The closed-loop squeeze of the generated scene (experiment seed 2, scene 28): on two
/// lanes, the ego on the lane line passes a slower car in the lower lane while the car
/// ahead in the upper lane brakes at 9 m/s^2. Braking towards the nearest lane centre (the
/// upper lane, the law before the evasive target) runs into the braking car; the evasive
/// target is the lane line, and the ego touches neither car.
#[test]
fn minimum_risk_in_a_squeeze_holds_the_lane_line_and_touches_nothing() {
    let (p, l) = mrm_setup(2);
    let (len, wid) = p.contact_half_extents();
    let run = |evade: bool| -> f64 {
        let mut s = [392.95, 4.75, 23.28, -0.28];
        let mut low = car(1, 394.6, 2.0, 11.77, 0.0);
        let mut ahead = car(2, 411.17, 6.0, 9.04, -9.0);
        let target = if evade {
            let t = mrm_target(&p, &l, &s, &[low, ahead], 0.0);
            assert_eq!(t, (4.0, true));
            t
        } else {
            (p.lane_centre(nearest_lane(&p, s[1])), false)
        };
        let dt = 0.01;
        let mut min_gap = f64::INFINITY;
        for _ in 0..500 {
            let u = mrm_control(&p, &l, target, &s, &[low, ahead], 0.0);
            assert!(u[1].abs() <= -p.ux_min + 1e-12);
            s = advance(&s, &u, dt);
            for o in [&mut low, &mut ahead] {
                let v = (o.vx + o.ax * dt).max(if o.ax < 0.0 { 4.3 } else { 0.0 });
                o.x += 0.5 * (o.vx + v) * dt;
                o.vx = v;
                o.ax = if o.vx <= 4.3 { 0.0 } else { o.ax };
                // Footprint gap: the larger of the longitudinal and lateral ones.
                let g = ((o.x - s[0]).abs() - len).max((o.y - s[1]).abs() - wid);
                min_gap = min_gap.min(g);
            }
        }
        min_gap
    };
    let hold = run(false);
    let evade = run(true);
    eprintln!("minimum footprint gap: lane-centre target {hold:.3} m, evasive {evade:.3} m");
    assert!(
        hold < 0.0,
        "the lane-centre target should touch the braking car: {hold}"
    );
    assert!(
        evade > 0.0,
        "the lane line should touch neither car: {evade}"
    );
}

/// With `[vehicle] model = "bicycle"` every cycle's plan becomes a valid car command within
/// the car's limits, turning the way the plan turns; the point mass leaves it invalid; a
/// cycle without a frame (no plan) leaves it invalid too.
#[test]
fn a_configured_car_gets_its_command_from_each_plan_and_the_point_mass_none() {
    use controller::vehicle::CarParams;
    let mut c = cfg(3);
    c.vehicle.model = controller::config::VehicleModel::Bicycle;
    c.validate().unwrap();
    let car = CarParams::from_config(&c);
    let mut ctl = Controller::from_config(&c);
    // The ego in the right lane at 20 m/s behind a slow car in its lane: the plan moves
    // left (towards +y), so the car steers left.
    let mut cmd = ControlCommand::default();
    let mut turned_left = false;
    for k in 0..40u64 {
        let t = NOW + k * 10 * MS;
        let x = 20.0 * (k as f64) * 0.01;
        let f = frame(
            t,
            obj(0, x, 2.0, 20.0),
            &[obj(1, 40.0 + 8.0 * k as f64 * 0.01, 2.0, 8.0)],
        );
        cmd = step(&mut ctl, Some(&f), None, t);
        assert_eq!(cmd.mode, MODE_NORMAL, "cycle {k}");
        let cc = cmd.car;
        assert_eq!(cc.valid, 1, "cycle {k}: {cc:?}");
        assert!(
            cc.steer.abs() <= car.steer_limit(20.0) + 1e-12,
            "cycle {k}: {cc:?}"
        );
        assert!(
            cc.accel >= car.accel_min - 1e-12 && cc.accel <= car.accel_max + 1e-12,
            "cycle {k}: {cc:?}"
        );
        assert!(cc.speed.is_finite() && cc.speed >= 0.0, "cycle {k}: {cc:?}");
        if cmd.plan_states[8][1] > 2.5 {
            turned_left |= cc.steer > 1e-3;
            assert!(
                cc.steer > -1e-9,
                "cycle {k}: the plan goes left, steer {}",
                cc.steer
            );
        }
    }
    assert!(
        turned_left,
        "the plan never moved left: {:?}",
        cmd.plan_states[8]
    );
    // No frame: waiting, no plan, no valid car command.
    let w = step(&mut ctl, None, None, NOW);
    assert_eq!((w.mode, w.car.valid), (MODE_WAITING, 0));

    let mut pm = Controller::from_config(&cfg(3));
    let f = frame(NOW, obj(0, 0.0, 2.0, 20.0), &[obj(1, 40.0, 2.0, 8.0)]);
    let cmd = step(&mut pm, Some(&f), None, NOW);
    assert_eq!(
        (cmd.mode, cmd.car.valid),
        (MODE_NORMAL, 0),
        "point mass: no car command"
    );
}
