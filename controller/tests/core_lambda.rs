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
    // Passing above obstacle 2 squeezes the ego between 1 and 2.
    assert!(matches!(
        check_lambda(&p, &ego, &o, &[1, -1, -1]),
        Err(LambdaIssue::Infeasible { .. })
    ));
}

#[test]
fn case_b_efficiency_check_flips_obstacle_2() {
    let p = Params::default();
    let ego = [0.0, 10.0, 20.0, 0.0];
    let o = [obs(1, 45.0, 2.0), obs(2, 55.0, 6.0)];
    let mut st = [0i8; 2];
    static_rule(&p, &o, &mut st);
    assert_eq!(st, [-1, 1]);
    match check_lambda(&p, &ego, &o, &st) {
        Err(LambdaIssue::Infeasible { stage, obstacle_id }) => {
            // The windows overlap first when the ego (20 m/s) reaches x_1 - d_rear + 10:
            // t ~ 4.5 s, stage ~ 18 at T = 0.25.
            assert!((14..=22).contains(&stage), "stage {stage}");
            assert!(obstacle_id == 1 || obstacle_id == 2);
        }
        other => panic!("static rule should be infeasible in case B, got {other:?}"),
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
