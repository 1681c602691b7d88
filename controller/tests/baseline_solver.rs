//! The potential-field baseline (`controller::baseline`): derivatives by finite
//! differences, the obstacle-free case against CorrA's MPC (the same LQ problem), monotone
//! cost over iterations, bounds, garbage input, and a closed-loop overtake.

use controller::baseline::{Baseline, FieldParams, edge_penalty, potential};
use controller::mpc::{Mpc, NoClock, SolveStatus};
use controller::{Obstacle, Params};
use nalgebra::{Matrix4, SymmetricEigen};
use proptest::prelude::*;

fn params() -> Params {
    Params::default()
}

fn obstacles() -> Vec<Obstacle> {
    vec![
        Obstacle {
            id: 1,
            x: 40.0,
            y: 2.0,
            vx: 10.0,
            ..Default::default()
        },
        Obstacle {
            id: 2,
            x: 70.0,
            y: 6.0,
            vx: 12.0,
            ..Default::default()
        },
        Obstacle {
            id: 3,
            x: 25.0,
            y: 10.0,
            vx: 15.0,
            ..Default::default()
        },
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    /// Gradient and Hessian of one potential against central differences.
    #[test]
    fn potential_derivatives_match_finite_differences(dx in -25.0f64..25.0, dy in -6.0f64..6.0) {
        let f = FieldParams::from_params(&params());
        let h = 1e-5;
        let (_, g, hs) = potential(&f, dx, dy);
        let v = |a: f64, b: f64| potential(&f, a, b).0;
        let gx = (v(dx + h, dy) - v(dx - h, dy)) / (2.0 * h);
        let gy = (v(dx, dy + h) - v(dx, dy - h)) / (2.0 * h);
        let gr = |a: f64, b: f64| potential(&f, a, b).1;
        let hxx = (gr(dx + h, dy)[0] - gr(dx - h, dy)[0]) / (2.0 * h);
        let hxy = (gr(dx, dy + h)[0] - gr(dx, dy - h)[0]) / (2.0 * h);
        let hyx = (gr(dx + h, dy)[1] - gr(dx - h, dy)[1]) / (2.0 * h);
        let hyy = (gr(dx, dy + h)[1] - gr(dx, dy - h)[1]) / (2.0 * h);
        let scale = f.amplitude;
        let tol = 1e-6 * scale;
        prop_assert!((g[0] - gx).abs() < tol, "d/dx {} vs fd {}", g[0], gx);
        prop_assert!((g[1] - gy).abs() < tol, "d/dy {} vs fd {}", g[1], gy);
        prop_assert!((hs[0] - hxx).abs() < tol, "xx {} vs {}", hs[0], hxx);
        prop_assert!((hs[1] - hxy).abs() < tol && (hs[1] - hyx).abs() < tol, "xy {} vs {} / {}", hs[1], hxy, hyx);
        prop_assert!((hs[2] - hyy).abs() < tol, "yy {} vs {}", hs[2], hyy);
    }

    /// The solver's state terms (potentials of several predicted obstacles, edge penalty,
    /// velocity cost): gradient and exact Hessian by finite differences; the Gauss-Newton
    /// Hessian is positive semidefinite and equals the exact one where that is.
    #[test]
    fn state_terms_match_finite_differences(
        k in 0usize..48,
        x in -10.0f64..150.0,
        y in -1.0f64..13.0,
        vx in 0.0f64..30.0,
        vy in -3.0f64..3.0,
    ) {
        let p = params();
        let mut b = Baseline::new(&p);
        b.set_obstacles(&obstacles());
        let s = [x, y, vx, vy];
        // Stay clear of the edge penalty's kinks (C1 there, no second derivative).
        prop_assume!((y - p.y_lo()).abs() > 1e-3 && (y - p.y_hi()).abs() > 1e-3);
        let t = b.state_terms(k, &s);
        let h = 1e-5;
        let scale = b.field().amplitude.max(b.field().edge_weight);
        for i in 0..4 {
            let mut sp = s;
            let mut sm = s;
            sp[i] += h;
            sm[i] -= h;
            let tp = b.state_terms(k, &sp);
            let tm = b.state_terms(k, &sm);
            let g = (tp.value - tm.value) / (2.0 * h);
            prop_assert!((t.grad[i] - g).abs() < 1e-5 * scale, "grad[{}] {} vs {}", i, t.grad[i], g);
            for j in 0..4 {
                let hij = (tp.grad[j] - tm.grad[j]) / (2.0 * h);
                prop_assert!((t.hess[i][j] - hij).abs() < 1e-5 * scale, "hess[{}][{}] {} vs {}", i, j, t.hess[i][j], hij);
            }
        }
        let exact = Matrix4::from_fn(|i, j| t.hess[i][j]);
        let psd = Matrix4::from_fn(|i, j| t.hess_psd[i][j]);
        let e = SymmetricEigen::new(psd).eigenvalues;
        prop_assert!(e.iter().all(|l| *l >= -1e-9 * scale), "not PSD: {e:?}");
        let ee = SymmetricEigen::new(exact).eigenvalues;
        if ee.iter().all(|l| *l >= 0.0) {
            prop_assert!((exact - psd).norm() <= 1e-9 * scale);
        }
    }

    /// Arbitrary (also non-finite) inputs: no panic, finite output or the documented
    /// fallback, ux always within its bounds.
    #[test]
    fn garbage_input_never_panics(
        ego in prop::array::uniform4(prop_oneof![any::<f64>(), -100.0f64..100.0]),
        ox in prop_oneof![any::<f64>(), -100.0f64..100.0],
        oy in prop_oneof![any::<f64>(), -5.0f64..15.0],
    ) {
        let mut p = params();
        p.n = 16;
        p.max_iterations = 5;
        let mut b = Baseline::new(&p);
        let obs = [Obstacle { id: 1, x: ox, y: oy, vx: 10.0, ..Default::default() }];
        let (u, info) = b.step(&ego, &obs, 0.0, &NoClock);
        if ego.iter().all(|v| v.is_finite()) {
            let plan = b.plan();
            for k in 0..plan.n {
                let c = plan.controls[k];
                let bd = plan.bounds[k];
                prop_assert!(c[0] >= bd[0].min(bd[1]) - 1e-9 && c[0] <= bd[1] + 1e-9);
            }
            let infeasible = matches!(info.status, SolveStatus::Infeasible { .. });
            prop_assert!(!infeasible, "{:?}", info);
        } else {
            prop_assert_eq!(u, [p.ux_min, 0.0]);
        }
    }
}

#[test]
fn edge_penalty_derivatives() {
    let p = params();
    let f = FieldParams::from_params(&p);
    let h = 1e-6;
    for y in [-0.5, 0.3, 0.9, 2.0, 6.0, 11.1, 11.8, 13.0] {
        let (v, d1, d2) = edge_penalty(&f, &p, y);
        let fd1 = (edge_penalty(&f, &p, y + h).0 - edge_penalty(&f, &p, y - h).0) / (2.0 * h);
        let fd2 = (edge_penalty(&f, &p, y + h).1 - edge_penalty(&f, &p, y - h).1) / (2.0 * h);
        assert!(
            (d1 - fd1).abs() < 1e-4 * f.edge_weight,
            "y {y}: {d1} vs {fd1}"
        );
        assert!(
            (d2 - fd2).abs() < 1e-4 * f.edge_weight,
            "y {y}: {d2} vs {fd2}"
        );
        let inside = y >= p.y_lo() && y <= p.y_hi();
        assert_eq!(v == 0.0, inside, "y {y}: {v}");
    }
}

/// With no obstacle both planners solve the same LQ problem (the ego stays inside the road,
/// no bound is active): plans agree.
#[test]
fn obstacle_free_equals_corra_mpc() {
    for (y, vx, vy) in [
        (2.0, 20.0, 0.0),
        (6.0, 24.0, 0.2),
        (6.0, 27.0, -0.3),
        (10.0, 15.0, 0.0),
    ] {
        let mut p = params();
        p.max_iterations = 100;
        p.tolerance = 1e-10;
        let ego = [0.0, y, vx, vy];
        let mut mpc = Mpc::new(&p);
        let (_, im) = mpc.step(&ego, &[], &[], 0.0, &NoClock);
        let mut b = Baseline::new(&p);
        let (_, ib) = b.step(&ego, &[], 0.0, &NoClock);
        assert_eq!(ib.status, SolveStatus::Converged, "{ib:?}");
        assert!(
            ib.iterations <= 5 * (1 + p.n_lanes),
            "LQ: a Newton step and the check per start: {ib:?}"
        );
        let (pm, pb) = (mpc.plan(), b.plan());
        assert_eq!(pm.n, pb.n);
        let mut max_du: f64 = 0.0;
        for k in 0..pm.n {
            for j in 0..2 {
                max_du = max_du.max((pm.controls[k][j] - pb.controls[k][j]).abs());
            }
        }
        assert!(
            max_du < 1e-5,
            "case y={y} vx={vx}: controls differ by {max_du}"
        );
        assert!(
            (im.cost - ib.cost).abs() <= 1e-8 * im.cost.abs().max(1.0),
            "costs {} vs {}",
            im.cost,
            ib.cost
        );
        // The plan really is inside the road (the premise of the comparison).
        assert!(
            pb.states[..=pb.n]
                .iter()
                .all(|s| s[1] >= p.y_lo() && s[1] <= p.y_hi())
        );
    }
}

/// An active ux bound: the obstacle-free optimum with a low ux_max is still equal to
/// CorrA's (the ux bound is the same constraint in both).
#[test]
fn obstacle_free_with_active_ux_bound_equals_corra_mpc() {
    let mut p = params();
    p.ux_max = 0.5;
    p.max_iterations = 200;
    p.tolerance = 1e-10;
    let ego = [0.0, 6.0, 15.0, 0.0];
    let mut mpc = Mpc::new(&p);
    let (_, im) = mpc.step(&ego, &[], &[], 0.0, &NoClock);
    let mut b = Baseline::new(&p);
    let (_, ib) = b.step(&ego, &[], 0.0, &NoClock);
    let active = b.plan().controls[..p.n]
        .iter()
        .filter(|u| u[0] >= p.ux_max - 1e-12)
        .count();
    assert!(active > 0, "the bound should be active");
    assert!(
        (im.cost - ib.cost).abs() <= 1e-6 * im.cost.abs(),
        "costs {} vs {} ({ib:?})",
        im.cost,
        ib.cost
    );
}

/// Every extra iteration lowers (never raises) the cost, and the solve improves on the
/// initial rollout.
#[test]
fn cost_decreases_per_iteration() {
    let ego = [0.0, 2.0, 22.0, 0.0];
    let mut p = params();
    let b0 = {
        let mut b = Baseline::new(&p);
        b.set_obstacles(&obstacles());
        b.cost_of(&ego, &[[0.0; 2]; 48])
    };
    let mut prev = b0;
    let mut strictly_lower = 0;
    for cap in 1..=25 {
        p.max_iterations = cap;
        let mut b = Baseline::new(&p);
        let (_, info) = b.step(&ego, &obstacles(), 0.0, &NoClock);
        // The reported cost is the cost of the plan.
        let plan = *b.plan();
        let recomputed = b.cost_of(&ego, &plan.controls[..plan.n]);
        assert!((recomputed - info.cost).abs() <= 1e-9 * info.cost.abs().max(1.0));
        assert!(
            info.cost <= prev + 1e-12 * prev.abs(),
            "cap {cap}: {} > {prev}",
            info.cost
        );
        if info.cost < prev {
            strictly_lower += 1;
        }
        prev = info.cost;
    }
    assert!(
        strictly_lower >= 3,
        "the solver should make progress ({strictly_lower})"
    );
    assert!(prev < 0.9 * b0, "{prev} vs initial {b0}");
}

/// Closed loop on the planner's own model: a slower car ahead in the ego's lane on three
/// lanes is overtaken without an overlap of the footprints, and the ego gets faster.
#[test]
fn closed_loop_overtakes_without_collision() {
    let p = params();
    let mut b = Baseline::new(&p);
    let mut ego = [0.0, 2.0, 20.0, 0.0];
    let mut car = Obstacle {
        id: 1,
        x: 50.0,
        y: 2.0,
        vx: 10.0,
        ..Default::default()
    };
    let dt = 0.05;
    let half_len = (p.ego_length + p.obstacle_length) / 2.0;
    let half_wid = (p.ego_width + p.obstacle_width) / 2.0;
    let mut min_gap = f64::INFINITY;
    for step in 0..400 {
        let (u, _) = b.step(&ego, &[car], if step == 0 { 0.0 } else { dt }, &NoClock);
        let h = 0.5 * dt * dt;
        ego = [
            ego[0] + ego[2] * dt + u[0] * h,
            ego[1] + ego[3] * dt + u[1] * h,
            (ego[2] + u[0] * dt).max(0.0),
            ego[3] + u[1] * dt,
        ];
        car.x += car.vx * dt;
        let gap = ((car.x - ego[0]).abs() - half_len).max((car.y - ego[1]).abs() - half_wid);
        min_gap = min_gap.min(gap);
    }
    assert!(min_gap > 0.0, "footprints overlapped: min gap {min_gap}");
    assert!(
        ego[0] > car.x + 20.0,
        "not overtaken: ego {} car {}",
        ego[0],
        car.x
    );
    assert!(
        ego[1] >= p.y_lo() - 0.5 && ego[1] <= p.y_hi() + 0.5,
        "left the road: {}",
        ego[1]
    );
}
