//! Lambda rules and checks: the reference cases A and B of ocp.md, static rule, checks.
#![allow(clippy::needless_range_loop, clippy::field_reassign_with_default)]

use controller::lambda::{LambdaIssue, check_lambda, free_space, rules_lambda, static_rule};
use controller::{Obstacle, Params};

fn obs(id: u32, x: f64, y: f64) -> Obstacle {
    Obstacle {
        id,
        x,
        y,
        vx: 10.0,
        vy: 0.0,
        ax: 0.0,
    }
}

#[test]
fn case_a_keeps_static_rule() {
    let p = Params::default();
    assert_eq!(p.n_lanes, 3);
    let ego = [0.0, 2.0, 20.0, 0.0];
    let o = [obs(1, 45.0, 10.0), obs(2, 55.0, 6.0), obs(3, 120.0, 2.0)];
    let mut st = [0i8; 3];
    static_rule(&p, &o, &mut st);
    assert_eq!(st, [1, 1, -1]);
    let mut l = [0i8; 3];
    rules_lambda(&p, &ego, &o, &mut l);
    assert_eq!(l, [1, 1, -1]);
    assert_eq!(check_lambda(&p, &ego, &o, &l), Ok(()));
    // Passing above obstacle 2 squeezes the ego between 1 and 2: the corridor closes
    // along the constant-speed reference, so only braking behind them keeps it open.
    let squeeze = [1, -1, -1];
    assert!(free_space(&p, &ego, &o, &squeeze).1 > 0.0);
    assert_eq!(check_lambda(&p, &ego, &o, &squeeze), Ok(()));
    assert!(brakes_to_keep_open(&p, &ego, &o, &squeeze));
    // With the two cars stopped 30 m closer no speed profile keeps it open.
    let stopped = [stop(o[0], -30.0), stop(o[1], -30.0), o[2]];
    assert!(matches!(
        check_lambda(&p, &ego, &stopped, &squeeze),
        Err(LambdaIssue::Infeasible { .. })
    ));
}

/// The obstacle stopped and moved by `dx`.
fn stop(o: Obstacle, dx: f64) -> Obstacle {
    Obstacle {
        x: o.x + dx,
        vx: 0.0,
        ..o
    }
}

/// Whether the feasibility test finds a profile for the vector and it slows the ego down
/// (below 15 m/s from 20) on the way.
fn brakes_to_keep_open(p: &Params, ego: &controller::State, o: &[Obstacle], l: &[i8]) -> bool {
    let mut c = controller::corridor::Corridor::new(p);
    c.build(p, o, l);
    let mut f = controller::feasibility::Feasibility::new();
    f.decide(p, &c, ego) == controller::feasibility::Verdict::Feasible
        && f.profile_states().iter().any(|s| s[1] < 15.0)
}

#[test]
fn case_b_efficiency_check_flips_obstacle_2() {
    let p = Params::default();
    let ego = [0.0, 10.0, 20.0, 0.0];
    let o = [obs(1, 45.0, 2.0), obs(2, 55.0, 6.0)];
    let mut st = [0i8; 2];
    static_rule(&p, &o, &mut st);
    assert_eq!(st, [-1, 1]);
    // The static rule leaves no room where the windows overlap: the constant-speed
    // reference crosses the corridor there, braking behind the two cars keeps it open.
    assert!(free_space(&p, &ego, &o, &st).1 > 0.0);
    assert_eq!(check_lambda(&p, &ego, &o, &st), Ok(()));
    assert!(brakes_to_keep_open(&p, &ego, &o, &st));
    // Stopped 25 m ahead of where they are (the overlap at x 25-35): the ego needs 40 m
    // to stop from 20 m/s and cannot jump the closed stretch, so no profile keeps the
    // corridor open; the certificate names the stage where the ego must be in it.
    let stopped = [stop(o[0], -20.0), stop(o[1], -20.0)];
    match check_lambda(&p, &ego, &stopped, &st) {
        Err(LambdaIssue::Infeasible { stage, obstacle_id }) => {
            // Braking at 5 m/s^2 reaches x = 25 after ~1.6 s; accelerating at 3 m/s^2
            // after ~1.15 s: stages 4-7 at T = 0.25.
            assert!((3..=8).contains(&stage), "stage {stage}");
            assert!(obstacle_id == 1 || obstacle_id == 2);
        }
        other => panic!("the stopped pair should be infeasible in case B, got {other:?}"),
    }
    let mut l = [0i8; 2];
    rules_lambda(&p, &ego, &o, &mut l);
    assert_eq!(l, [-1, -1]);
    assert_eq!(check_lambda(&p, &ego, &o, &l), Ok(()));
    let (free, crossing) = free_space(&p, &ego, &o, &l);
    assert!(free > 0.0 && crossing == 0.0);
}

#[test]
fn two_lanes_use_static_rule_only() {
    let mut cfg = controller::config::Config::default();
    cfg.road.n_lanes = 2;
    let p = Params::from_config(&cfg);
    let ego = [0.0, 2.0, 20.0, 0.0];
    let o = [obs(7, 40.0, 2.0), obs(9, 80.0, 6.0)];
    let mut l = [0i8; 2];
    rules_lambda(&p, &ego, &o, &mut l);
    assert_eq!(l, [-1, 1]);
}

#[test]
fn check_refuses_bad_vectors() {
    let p = Params::default();
    let ego = [0.0, 2.0, 20.0, 0.0];
    let o = [obs(1, 45.0, 10.0), obs(2, 55.0, 6.0)];
    assert_eq!(
        check_lambda(&p, &ego, &o, &[1]),
        Err(LambdaIssue::WrongLength)
    );
    assert_eq!(
        check_lambda(&p, &ego, &o, &[1, 0]),
        Err(LambdaIssue::InvalidValue { index: 1 })
    );
    // Ego beside obstacle 5 (overlapping longitudinally), on its right: passing above is
    // through the obstacle, passing below is fine.
    let beside = [obs(5, 1.0, 6.0)];
    assert_eq!(
        check_lambda(&p, &ego, &beside, &[-1]),
        Err(LambdaIssue::ThroughObstacle { obstacle_id: 5 })
    );
    assert_eq!(check_lambda(&p, &ego, &beside, &[1]), Ok(()));
}

fn car(id: u32, x: f64, y: f64, vx: f64) -> Obstacle {
    Obstacle {
        id,
        x,
        y,
        vx,
        vy: 0.0,
        ax: 0.0,
    }
}

/// Seed 6, scene 11 of `corra experiment` at t = 4.26 s (the daemon's inputs, rounded to
/// mm): the ego (lane 0, 21.8 m/s) is passing car 1 (lane 1, 9.2 m/s, 6.1 m ahead) on its
/// right, car 3 has just ended a lane change into lane 1 ahead of car 2 (lane 0). The last
/// vector (+1, -1, +1, ...) asks for y >= 4.3 beside car 2 and y <= 3.8 beside car 3, whose
/// windows overlap: infeasible, so the daemon took the rules' vector, and the efficiency
/// check alone passes everything on the left, car 1 included. That needs the far side of
/// car 1 within a stage: the ego swerved through it (193 m/s^2 lateral command). Car 1
/// must keep +1.
#[test]
fn rules_keep_the_side_of_a_car_being_passed() {
    let p = Params::default();
    let ego = [92.091, 2.237, 21.788, 0.065];
    let o = [
        car(1, 98.235, 6.0, 9.21),
        car(2, 146.564, 2.0, 15.808),
        car(3, 149.856, 6.058, 11.87),
        car(4, 171.243, 6.0, 10.78),
        car(5, 212.086, 6.0, 15.37),
        car(6, 202.369, 10.0, 9.42),
        car(7, 237.016, 2.148, 11.56),
        car(8, 268.171, 10.0, 12.12),
        car(9, 303.035, 6.0, 13.79),
    ];
    assert_eq!(controller::lambda::committed_side(&p, &ego, &o[0]), Some(1));
    let mut l = [0i8; 9];
    rules_lambda(&p, &ego, &o, &mut l);
    assert_eq!(l[0], 1, "{l:?}");
    assert_eq!(check_lambda(&p, &ego, &o, &l), Ok(()));
    // Why the efficiency check alone wanted -1: more free space along the reference rollout.
    let mut left = l;
    left[0] = -1;
    let (f_left, _) = free_space(&p, &ego, &o, &left);
    let (f_keep, _) = free_space(&p, &ego, &o, &l);
    assert!(f_left > f_keep, "{f_left} {f_keep}");
    assert_eq!(
        check_lambda(&p, &ego, &o, &left),
        Err(LambdaIssue::ThroughObstacle { obstacle_id: 1 })
    );
}

#[test]
fn committed_side_window() {
    let p = Params::default();
    let len = (p.ego_length + p.obstacle_length) / 2.0;
    let wid = (p.ego_width + p.obstacle_width) / 2.0;
    let o = car(4, 50.0, 6.0, 10.0);
    let at = |x: f64, y: f64| controller::lambda::committed_side(&p, &[x, y, 20.0, 0.0], &o);
    // Below it (lane 0) and above it (lane 2), from d_rear + L behind to d_front + L ahead.
    for x in [
        50.0 - p.d_rear - len + 1e-9,
        45.0,
        50.0,
        50.0 + p.d_front + len - 1e-9,
    ] {
        assert_eq!(at(x, 2.0), Some(1), "x {x}");
        assert_eq!(at(x, 10.0), Some(-1), "x {x}");
    }
    // Outside the window, or laterally overlapping (same lane): not committed.
    assert_eq!(at(50.0 - p.d_rear - len - 0.01, 2.0), None);
    assert_eq!(at(50.0 + p.d_front + len + 0.01, 2.0), None);
    assert_eq!(at(45.0, 6.0 - wid + 0.01), None);
    assert_eq!(at(45.0, 6.0 + wid - 0.01), None);
    assert_eq!(at(45.0, 6.0 - wid - 0.01), Some(1));
    assert_eq!(at(f64::NAN, 2.0), None);
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(400))]
    /// Whatever the efficiency check prefers, the rules keep every committed side, and
    /// `check_lambda` refuses the vector with any committed sign flipped.
    #[test]
    fn rules_never_flip_a_committed_side(
        lanes in 2u32..=4,
        ego_y in 0.02f64..0.98,
        ego_v in 5.0f64..30.0,
        cars in proptest::collection::vec((-30.0f64..120.0, 0u32..4, 0.0f64..20.0), 1..9),
    ) {
        let mut cfg = controller::config::Config::default();
        cfg.road.n_lanes = lanes;
        let p = Params::from_config(&cfg);
        let ego = [0.0, ego_y * p.road_width, ego_v, 0.0];
        let o: Vec<Obstacle> = cars
            .iter()
            .enumerate()
            .map(|(i, &(x, lane, v))| car(i as u32 + 1, x, p.lane_centre(lane.min(lanes - 1)), v))
            .collect();
        let mut l = vec![0i8; o.len()];
        rules_lambda(&p, &ego, &o, &mut l);
        for (i, oi) in o.iter().enumerate() {
            if let Some(side) = controller::lambda::committed_side(&p, &ego, oi) {
                proptest::prop_assert_eq!(l[i], side, "obstacle {} of {:?}", i, l);
                let mut flipped = l.clone();
                flipped[i] = -side;
                let refused = matches!(
                    check_lambda(&p, &ego, &o, &flipped),
                    Err(LambdaIssue::ThroughObstacle { .. })
                );
                proptest::prop_assert!(refused, "flipped {:?} accepted", flipped);
            }
        }
    }
}
