//! Corridor geometry: finite-difference checks of every derivative, the contract's formulas
//! evaluated independently, saturation and extreme slopes.
#![allow(clippy::needless_range_loop, clippy::field_reassign_with_default)]

mod core_common;

use controller::config::Config;
use controller::corridor::{Corridor, predict_x};
use controller::problem::PredictionModel;
use controller::{Obstacle, Params};
use core_common::obs;
use proptest::prelude::*;

/// Independent evaluation of y~l_k(x), y~r_k(x) straight from ocp.md (two sigmoids each,
/// computed in a stable way), for comparison.
fn reference_lateral(p: &Params, o: &[Obstacle], lam: &[i8], k: usize, x: f64) -> (f64, f64) {
    let sig = |z: f64| {
        if z >= 0.0 {
            1.0 / (1.0 + (-z).exp())
        } else {
            z.exp() / (1.0 + z.exp())
        }
    };
    let t = k as f64 * p.dt;
    let (mut up, mut lo) = (p.y_hi(), p.y_lo());
    for (oi, &l) in o.iter().zip(lam) {
        let xi = predict_x(p, oi, t);
        let pulse = sig(p.slope * (x - (xi - p.d_rear))) - sig(p.slope * (x - (xi + p.d_front)));
        if l > 0 {
            up = up.min(p.y_hi() - (p.y_hi() - (oi.y - p.clearance)) * pulse);
        } else {
            lo = lo.max(p.y_lo() + ((oi.y + p.clearance) - p.y_lo()) * pulse);
        }
    }
    (up, lo)
}

fn scenario() -> (Vec<Obstacle>, Vec<i8>) {
    (
        vec![
            obs(1, 30.0, 2.0, 10.0),
            obs(2, 50.0, 6.0, 12.0),
            obs(3, 80.0, 10.0, 15.0),
            obs(4, 20.0, 6.0, 22.0),
        ],
        vec![-1, 1, 1, -1],
    )
}

#[test]
fn lateral_matches_contract_formula() {
    for slope in [0.3, 1.0, 5.0, 25.0] {
        let mut p = Params::default();
        p.slope = slope;
        let (o, l) = scenario();
        let mut c = Corridor::new(&p);
        c.build(&p, &o, &l);
        for k in [0, 5, 20, 47] {
            for i in 0..400 {
                let x = -20.0 + i as f64 * 0.75;
                let got = c.lateral(k, x);
                let (up, lo) = reference_lateral(&p, &o, &l, k, x);
                assert!(
                    (got.upper - up).abs() < 1e-9 && (got.lower - lo).abs() < 1e-9,
                    "slope {slope} k {k} x {x}: got ({}, {}), want ({up}, {lo})",
                    got.upper,
                    got.lower
                );
            }
        }
    }
}

fn fd_check(p: &Params, o: &[Obstacle], l: &[i8], k: usize, s: [f64; 4]) {
    let mut c = Corridor::new(p);
    c.build(p, o, l);
    let b = c.bounds(k, &s);
    let lat = c.lateral(k, s[0]);
    for i in 0..4 {
        let h = 1e-6 * (1.0 + s[i].abs());
        let (mut sp, mut sm) = (s, s);
        sp[i] += h;
        sm[i] -= h;
        // Skip points where a min/max or the ux kink switches inside the difference.
        let (lp, lm) = (c.lateral(k, sp[0]), c.lateral(k, sm[0]));
        if lp.upper_by != lat.upper_by || lm.upper_by != lat.upper_by {
            continue;
        }
        if lp.lower_by != lat.lower_by || lm.lower_by != lat.lower_by {
            continue;
        }
        let (bp, bm) = (c.bounds(k, &sp), c.bounds(k, &sm));
        for j in 0..2 {
            for (name, vp, vm, an) in [
                ("lo", bp.lo[j], bm.lo[j], b.d_lo[j][i]),
                ("hi", bp.hi[j], bm.hi[j], b.d_hi[j][i]),
            ] {
                let fd = (vp - vm) / (2.0 * h);
                let tol = 1e-5 * (1.0 + an.abs().max(fd.abs()));
                // ux lower bound kink at -vx/T = ux_min.
                if j == 0 && i == 2 && ((-s[2] / p.dt) - p.ux_min).abs() < 2.0 * h / p.dt {
                    continue;
                }
                assert!(
                    (fd - an).abs() <= tol,
                    "d {name}[{j}]/ds[{i}] at k {k} s {s:?}: analytic {an}, fd {fd}"
                );
            }
        }
        if i == 0 {
            // Second derivatives of the uy bounds w.r.t. x (the only non-zero ones).
            for (name, vp, vm, an) in [
                ("lo", bp.d_lo[1][0], bm.d_lo[1][0], b.dd_lo_x[1]),
                ("hi", bp.d_hi[1][0], bm.d_hi[1][0], b.dd_hi_x[1]),
            ] {
                let fd = (vp - vm) / (2.0 * h);
                assert!(
                    (fd - an).abs() <= 1e-4 * (1.0 + an.abs().max(fd.abs())),
                    "d2 {name}/dx2 at k {k} s {s:?}: analytic {an}, fd {fd}"
                );
            }
            let fdu = (lp.upper - lm.upper) / (2.0 * h);
            let fdl = (lp.lower - lm.lower) / (2.0 * h);
            assert!((fdu - lat.d_upper).abs() <= 1e-6 * (1.0 + fdu.abs()));
            assert!((fdl - lat.d_lower).abs() <= 1e-6 * (1.0 + fdl.abs()));
        }
    }
}

#[test]
fn derivatives_match_finite_differences_on_a_grid() {
    for slope in [0.5, 1.0, 4.0] {
        for pred in [
            PredictionModel::ConstantVelocity,
            PredictionModel::ConstantAcceleration,
        ] {
            let mut p = Params::default();
            p.slope = slope;
            p.prediction = pred;
            let (mut o, l) = scenario();
            o[1].ax = -2.0;
            for k in [0, 3, 17, 40] {
                for xi in 0..120 {
                    let x = -10.0 + xi as f64 * 1.3;
                    fd_check(&p, &o, &l, k, [x, 5.0, 20.0, 0.3]);
                    fd_check(&p, &o, &l, k, [x, 3.0, 0.01, -0.5]);
                }
            }
        }
    }
}

#[test]
fn physical_lateral_limits_clip_with_zero_gradient() {
    let mut cfg = Config::default();
    cfg.ego.uy_min = Some(-2.0);
    cfg.ego.uy_max = Some(2.0);
    let p = Params::from_config(&cfg);
    let mut c = Corridor::new(&p);
    c.build(&p, &[], &[]);
    // In the middle of the road with no lateral speed the corridor allows far more than 2.
    let b = c.bounds(0, &[0.0, 6.0, 20.0, 0.0]);
    assert_eq!((b.lo[1], b.hi[1]), (-2.0, 2.0));
    assert_eq!(b.d_hi[1], [0.0; 4]);
    fd_check(&p, &[], &[], 0, [0.0, 6.0, 20.0, 0.0]);
    fd_check(&p, &[], &[], 0, [0.0, 1.05, 20.0, 0.0]);
}

#[test]
fn extreme_slopes_and_far_obstacles_stay_finite() {
    for slope in [1e-3, 1.0, 40.0, 1000.0] {
        let mut p = Params::default();
        p.slope = slope;
        let o = [
            obs(1, 1e6, 2.0, 0.0),
            obs(2, -1e6, 6.0, 30.0),
            obs(3, 0.0, 10.0, 0.0),
        ];
        let mut c = Corridor::new(&p);
        c.build(&p, &o, &[-1, 1, 1]);
        for xi in -200..200 {
            let x = xi as f64 * 0.37;
            let b = c.bounds(0, &[x, 5.0, 10.0, 0.0]);
            for v in
                b.lo.iter()
                    .chain(b.hi.iter())
                    .chain(b.d_lo.iter().flatten())
                    .chain(b.d_hi.iter().flatten())
            {
                assert!(v.is_finite(), "slope {slope} x {x}: {b:?}");
            }
        }
    }
}

#[test]
fn saturated_pulse_beside_obstacle_reaches_the_clearance_level() {
    let p = Params::default();
    let o = [obs(1, 100.0, 6.0, 0.0)];
    let mut c = Corridor::new(&p);
    c.build(&p, &o, &[1]);
    let lat = c.lateral(0, 100.0);
    // p = sig(10) - sig(-10) ~ 0.99991
    assert!((lat.upper - (6.0 - p.clearance)).abs() < 1e-3);
    assert_eq!(lat.upper_by, 0);
    c.build(&p, &o, &[-1]);
    let lat = c.lateral(0, 100.0);
    assert!((lat.lower - (6.0 + p.clearance)).abs() < 1e-3);
    // Far behind: no effect at all.
    let lat = c.lateral(0, -1000.0);
    assert_eq!((lat.upper, lat.lower), (p.y_hi(), p.y_lo()));
}

#[test]
fn constant_acceleration_prediction_stops_at_zero_speed() {
    let mut p = Params::default();
    p.prediction = PredictionModel::ConstantAcceleration;
    let o = Obstacle {
        id: 1,
        x: 10.0,
        y: 2.0,
        vx: 8.0,
        vy: 0.0,
        ax: -2.0,
    };
    assert!((predict_x(&p, &o, 1.0) - (10.0 + 8.0 - 1.0)).abs() < 1e-12);
    // Stops at t = 4 after 16 m and stays.
    assert!((predict_x(&p, &o, 4.0) - 26.0).abs() < 1e-12);
    assert!((predict_x(&p, &o, 9.0) - 26.0).abs() < 1e-12);
    p.prediction = PredictionModel::ConstantVelocity;
    assert!((predict_x(&p, &o, 9.0) - 82.0).abs() < 1e-12);
}

proptest! {
    #[test]
    fn random_points_match_finite_differences(
        x in -50.0f64..200.0, y in 0.0f64..12.0, vx in 0.0f64..30.0, vy in -3.0f64..3.0,
        k in 0usize..48, slope in 0.2f64..3.0,
        ox in proptest::collection::vec((-20.0f64..150.0, 0.0f64..12.0, 0.0f64..25.0, any::<bool>()), 0..9),
    ) {
        let mut p = Params::default();
        p.slope = slope;
        let o: Vec<Obstacle> = ox.iter().enumerate().map(|(i, t)| obs(i as u32, t.0, t.1, t.2)).collect();
        let l: Vec<i8> = ox.iter().map(|t| if t.3 { 1 } else { -1 }).collect();
        fd_check(&p, &o, &l, k, [x, y, vx, vy]);
    }
}

proptest! {
    /// Restricting the evaluated obstacles to the ego's reach changes nothing at states a
    /// rollout from the ego can reach (any controls within the ux bounds).
    #[test]
    fn restriction_to_reach_is_exact_on_rollouts(
        vx0 in 0.0f64..30.0, y0 in 1.0f64..11.0,
        ux in proptest::collection::vec(-6.0f64..4.0, 48),
        uy in proptest::collection::vec(-3.0f64..3.0, 48),
        ox in proptest::collection::vec((-80.0f64..300.0, 0.0f64..12.0, 0.0f64..25.0, any::<bool>()), 0..12),
        slope in 0.3f64..3.0,
    ) {
        let mut p = Params::default();
        p.slope = slope;
        let o: Vec<Obstacle> = ox.iter().enumerate().map(|(i, t)| obs(i as u32, t.0, t.1, t.2)).collect();
        let l: Vec<i8> = ox.iter().map(|t| if t.3 { 1 } else { -1 }).collect();
        let mut full = Corridor::new(&p);
        full.build(&p, &o, &l);
        let mut narrow = full.clone();
        let mut s = [0.0, y0, vx0, 0.0];
        narrow.restrict_to_reach(&s);
        // The one-pass build (what `Mpc::step` uses) gives the restricted corridor, bit for
        // bit, at any state, reachable or not.
        let mut once = Corridor::new(&p);
        once.build_within_reach(&p, &o, &l, &s);
        for k in 0..p.n {
            let b = full.bounds(k, &s);
            prop_assert_eq!(b, narrow.bounds(k, &s), "stage {}", k);
            for x in [s[0] - 150.0, s[0], s[0] + 150.0] {
                let q = [x, s[1], s[2], s[3]];
                prop_assert_eq!(narrow.bounds(k, &q), once.bounds(k, &q), "stage {} x {}", k, x);
            }
            let (u, _) = b.clamp([ux[k], uy[k]]);
            s = controller::ddp::dynamics(p.dt, &s, &u);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(4000))]
    /// The pruned search for the deepest pulse (bounds from the exponent-free keys, see
    /// `Corridor::deepest`) returns exactly what evaluating every pulse returns: the same
    /// depth bit for bit and the same defining obstacle, on clustered obstacles (many
    /// pulses within reach of one x), over slopes from gentle to the 1:25 scale's.
    #[test]
    fn pruned_deepest_pulse_is_exact(
        dx in -50.0f64..50.0, k in 0usize..48, slope in 0.05f64..40.0,
        d in 0.2f64..15.0, centre in -20.0f64..200.0,
        ox in proptest::collection::vec((-40.0f64..40.0, 0.0f64..12.0, 0.0f64..25.0, any::<bool>()), 0..16),
        same_y in any::<bool>(),
    ) {
        let mut p = Params::default();
        p.slope = slope;
        p.d_rear = d;
        p.d_front = d;
        let o: Vec<Obstacle> = ox
            .iter()
            .enumerate()
            .map(|(i, t)| obs(i as u32, centre + t.0, if same_y { 6.0 } else { t.1 }, t.2))
            .collect();
        let l: Vec<i8> = ox.iter().map(|t| if t.3 { 1 } else { -1 }).collect();
        let mut c = Corridor::new(&p);
        c.build(&p, &o, &l);
        // Near the cluster as it is predicted at stage k (mean obstacle speed ~12 m/s).
        let x = centre + dx + 12.0 * k as f64 * p.dt;
        let pruned = c.depths(k, x, true);
        let full = c.depths(k, x, false);
        for side in 0..2 {
            prop_assert_eq!(pruned[side].0.to_bits(), full[side].0.to_bits(), "side {} depth", side);
            prop_assert_eq!(pruned[side].1, full[side].1, "side {} defining obstacle", side);
        }
    }
}

/// Equal pulses (obstacles at the same place and lateral position): the pruned search
/// keeps the first in list order, as the exhaustive one does.
#[test]
fn pruned_deepest_pulse_breaks_ties_like_list_order() {
    let p = Params::default();
    let o = vec![
        obs(0, 80.0, 6.0, 10.0),
        obs(1, 40.0, 6.0, 10.0),
        obs(2, 40.0, 6.0, 10.0),
    ];
    let mut c = Corridor::new(&p);
    c.build(&p, &o, &[1, 1, 1]);
    for x in [20.0, 35.0, 40.0, 45.0] {
        let pruned = c.depths(0, x, true);
        assert_eq!(pruned, c.depths(0, x, false), "x {x}");
        assert_eq!(
            pruned[0].1, 1,
            "x {x}: the first of the two equal pulses defines it"
        );
    }
}

/// With an unusable ego state the one-pass build lists every obstacle, as `build` does.
#[test]
fn build_within_reach_of_a_non_finite_ego_is_the_full_build() {
    let p = Params::default();
    let o = [obs(1, 40.0, 6.0, 10.0), obs(2, 400.0, 2.0, 10.0)];
    let l = [1i8, -1];
    let mut full = Corridor::new(&p);
    full.build(&p, &o, &l);
    let mut once = Corridor::new(&p);
    once.build_within_reach(&p, &o, &l, &[f64::NAN, 2.0, 20.0, 0.0]);
    for k in 0..p.n {
        for x in [0.0, 40.0, 400.0] {
            let q = [x, 2.0, 20.0, 0.0];
            assert_eq!(full.bounds(k, &q), once.bounds(k, &q), "stage {k} x {x}");
        }
    }
    // And from a real ego the far obstacle is left out where it cannot be reached.
    let mut near = Corridor::new(&p);
    near.build_within_reach(&p, &o, &l, &[0.0, 2.0, 20.0, 0.0]);
    assert_ne!(
        full.bounds(0, &[400.0, 2.0, 20.0, 0.0]),
        near.bounds(0, &[400.0, 2.0, 20.0, 0.0])
    );
}
