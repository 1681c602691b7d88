//! The constrained DDP against independent solves: the unconstrained LQ problem against a
//! dense KKT (Cholesky) solve, constrained scenarios against an SQP reference that solves
//! the bound-linearised QP subproblems with Clarabel; feasibility of every iterate; honest
//! statuses on infeasible corridors; the MPC warm start.
#![allow(clippy::needless_range_loop, clippy::field_reassign_with_default)]

mod core_common;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus};
use controller::corridor::Corridor;
use controller::ddp::Ddp;
use controller::mpc::{Mpc, NoClock, Plan, SolveInfo, SolveStatus};
use controller::{Obstacle, Params, State};
use core_common::{Dense, check_plan, dense_cost, obs, params};
use nalgebra::DVector;
use proptest::prelude::*;
use shm_types::rng::Rng;

fn solve(
    p: &Params,
    x0: &State,
    o: &[Obstacle],
    l: &[i8],
) -> (Corridor, Plan, controller::mpc::SolveInfo) {
    solve_sweeps(p, x0, o, l, 0)
}

/// [`solve`] with `Ddp::pin_sweeps = sweeps`.
fn solve_sweeps(
    p: &Params,
    x0: &State,
    o: &[Obstacle],
    l: &[i8],
    sweeps: u32,
) -> (Corridor, Plan, controller::mpc::SolveInfo) {
    let mut c = Corridor::new(p);
    c.build(p, o, l);
    let mut ddp = Ddp::new();
    ddp.settings.pin_sweeps = sweeps;
    let mut plan = Plan::default();
    let info = ddp.solve(p, &c, x0, &[], &mut plan, &NoClock);
    (c, plan, info)
}

#[test]
fn unconstrained_problem_is_the_dense_lq_solution_after_one_iteration() {
    for (n, x0) in [
        (24usize, [0.0, 6.0, 20.0, 0.4]),
        (48, [5.0, 5.0, 10.0, -0.3]),
        (33, [0.0, 6.5, 24.0, 0.0]),
    ] {
        let mut p = params(3, n);
        // Bounds inactive: wide longitudinal limits, no obstacles, lateral motion small.
        p.ux_min = -100.0;
        p.ux_max = 100.0;
        p.w_terminal_vx = 0.7;
        p.w_terminal_vy = 0.2;
        let d = Dense::new(&p, &x0);
        let (h, q) = d.cost_qp(&p);
        let u_ref = h
            .clone()
            .cholesky()
            .expect("H is positive definite")
            .solve(&(-q));

        p.max_iterations = 1;
        let (c, plan, info) = solve(&p, &x0, &[], &[]);
        assert_eq!(info.iterations, 1);
        for k in 0..n {
            for j in 0..2 {
                let (a, b) = (plan.controls[k][j], u_ref[2 * k + j]);
                assert!(
                    (a - b).abs() < 1e-9 * (1.0 + b.abs()),
                    "n {n} k {k} j {j}: ddp {a} dense {b}"
                );
            }
        }
        // The bounds really are inactive at the solution.
        for k in 0..n {
            let b = c.bounds(k, &plan.states[k]);
            let u = plan.controls[k];
            assert!(u[0] > b.lo[0] + 1e-3 && u[0] < b.hi[0] - 1e-3);
            assert!(u[1] > b.lo[1] + 1e-3 && u[1] < b.hi[1] - 1e-3);
        }
        let jref = dense_cost(&p, &d, &u_ref);
        assert!((info.cost - jref).abs() <= 1e-9 * jref.abs());
        // With the iteration cap lifted, the next iteration confirms convergence.
        p.max_iterations = 50;
        p.tolerance = 1e-8;
        let (_, _, info) = solve(&p, &x0, &[], &[]);
        assert_eq!(info.status, SolveStatus::Converged);
        assert_eq!(info.iterations, 2);
    }
}

/// SQP reference: at u_i, linearise every bound through the dense state map, solve the QP
/// with Clarabel (with a trust region while far), take the full step; repeat to convergence.
fn sqp_reference(
    p: &Params,
    c: &Corridor,
    x0: &State,
    u_start: &DVector<f64>,
) -> (DVector<f64>, f64) {
    let n = p.n;
    let d = Dense::new(p, x0);
    let (h, q) = d.cost_qp(p);
    // Upper triangle of H in CSC.
    let hrows: Vec<Vec<f64>> = (0..2 * n)
        .map(|r| {
            (0..2 * n)
                .map(|cc| if r <= cc { h[(r, cc)] } else { 0.0 })
                .collect()
        })
        .collect();
    let pm = CscMatrix::from(&hrows);
    let qv: Vec<f64> = q.iter().copied().collect();
    let mut u = u_start.clone();
    let mut radius = 2.0;
    for it in 0..500 {
        let xs = d.states(&u);
        let mut a_rows: Vec<Vec<f64>> = Vec::new();
        let mut b: Vec<f64> = Vec::new();
        for k in 0..n {
            let bd = c.bounds(k, &xs[k]);
            for j in 0..2 {
                // u_kj <= hi(s_k) + dhi G_k (u - u_i)
                let gh = nalgebra::RowDVector::from_row_slice(&bd.d_hi[j]) * &d.g[k];
                let gl = nalgebra::RowDVector::from_row_slice(&bd.d_lo[j]) * &d.g[k];
                let mut row_hi: Vec<f64> = (-&gh).iter().copied().collect();
                row_hi[2 * k + j] += 1.0;
                b.push(bd.hi[j] - (&gh * &u)[0]);
                a_rows.push(row_hi);
                let mut row_lo: Vec<f64> = gl.iter().copied().collect();
                row_lo[2 * k + j] -= 1.0;
                b.push(-bd.lo[j] + (&gl * &u)[0]);
                a_rows.push(row_lo);
            }
        }
        // Trust region |u - u_i|_inf <= radius.
        for i in 0..2 * n {
            let mut r = vec![0.0; 2 * n];
            r[i] = 1.0;
            a_rows.push(r.clone());
            b.push(u[i] + radius);
            r[i] = -1.0;
            a_rows.push(r);
            b.push(-u[i] + radius);
        }
        let am = CscMatrix::from(&a_rows);
        let cones = [NonnegativeConeT(b.len())];
        let settings = clarabel::solver::DefaultSettingsBuilder::default()
            .verbose(false)
            .tol_gap_abs(1e-12)
            .tol_gap_rel(1e-12)
            .tol_feas(1e-12)
            .max_iter(400)
            .build()
            .unwrap_or_else(|_| DefaultSettings::default());
        let mut solver = DefaultSolver::new(&pm, &qv, &am, &b, &cones, settings).expect("qp setup");
        solver.solve();
        assert!(
            matches!(
                solver.solution.status,
                SolverStatus::Solved | SolverStatus::AlmostSolved
            ),
            "SQP iteration {it}: QP status {:?}",
            solver.solution.status
        );
        let un = DVector::from_vec(solver.solution.x.clone());
        let step = (&un - &u).amax();
        u = un;
        if step < 0.5 * radius {
            radius = (radius * 2.0).min(50.0);
        }
        if step < 1e-11 {
            break;
        }
    }
    let j = dense_cost(p, &d, &u);
    (u, j)
}

struct Case {
    name: &'static str,
    lanes: u32,
    n: usize,
    x0: State,
    o: Vec<Obstacle>,
    l: Vec<i8>,
}

fn cases() -> Vec<Case> {
    vec![
        Case {
            name: "3-lane pass above one slow car",
            lanes: 3,
            n: 32,
            x0: [0.0, 2.0, 20.0, 0.0],
            o: vec![obs(1, 40.0, 2.0, 10.0)],
            l: vec![-1],
        },
        Case {
            name: "2-lane paper-like weave",
            lanes: 2,
            n: 48,
            x0: [0.0, 2.0, 20.0, 0.0],
            o: vec![obs(1, 30.0, 2.0, 12.0), obs(2, 110.0, 6.0, 14.0)],
            l: vec![-1, 1],
        },
        Case {
            name: "ocp.md case A",
            lanes: 3,
            n: 48,
            x0: [0.0, 2.0, 20.0, 0.0],
            o: vec![
                obs(1, 45.0, 10.0, 10.0),
                obs(2, 55.0, 6.0, 10.0),
                obs(3, 120.0, 2.0, 10.0),
            ],
            l: vec![1, 1, -1],
        },
        Case {
            name: "ocp.md case B after the efficiency check",
            lanes: 3,
            n: 40,
            x0: [0.0, 10.0, 20.0, 0.0],
            o: vec![obs(1, 45.0, 2.0, 10.0), obs(2, 55.0, 6.0, 10.0)],
            l: vec![-1, -1],
        },
        Case {
            name: "3-lane, 5 cars, middle-lane passage",
            lanes: 3,
            n: 40,
            x0: [0.0, 6.0, 22.0, 0.5],
            o: vec![
                obs(1, 35.0, 6.0, 12.0),
                obs(2, 60.0, 2.0, 11.0),
                obs(3, 70.0, 10.0, 13.0),
                obs(4, 140.0, 6.0, 10.0),
                obs(5, -30.0, 2.0, 25.0),
            ],
            l: vec![-1, -1, 1, 1, -1],
        },
    ]
}

#[test]
fn constrained_optimum_matches_sqp_reference() {
    for case in cases() {
        let p = params(case.lanes, case.n);
        let (c, plan, info) = solve(&p, &case.x0, &case.o, &case.l);
        assert_eq!(
            info.status,
            SolveStatus::Converged,
            "{}: {info:?}",
            case.name
        );
        assert_eq!(
            check_plan(&p, &c, &case.x0, &plan),
            Ok(None),
            "{}",
            case.name
        );
        // Some bound is active somewhere (otherwise the case tests nothing constrained).
        let active = (0..p.n)
            .filter(|&k| {
                let b = c.bounds(k, &plan.states[k]);
                let u = plan.controls[k];
                (u[1] - b.lo[1]).abs() < 1e-7
                    || (u[1] - b.hi[1]).abs() < 1e-7
                    || (u[0] - b.lo[0]).abs() < 1e-7
                    || (u[0] - b.hi[0]).abs() < 1e-7
            })
            .count();
        assert!(active > 0, "{}: no active bound", case.name);
        // Reference from the cold start the DDP uses (zero controls, clamped rollout).
        let start = {
            let mut p1 = p;
            p1.max_iterations = 1;
            p1.tolerance = 0.0;
            let mut ddp = Ddp::new();
            let mut pl = Plan::default();
            // zero iterations are not possible: take the clamped zero-control rollout directly
            let _ = ddp.solve(&p1, &c, &case.x0, &[], &mut pl, &NoClock);
            let mut s = case.x0;
            let mut u = DVector::zeros(2 * p.n);
            for k in 0..p.n {
                let (uk, _) = c.bounds(k, &s).clamp([0.0, 0.0]);
                u[2 * k] = uk[0];
                u[2 * k + 1] = uk[1];
                s = controller::ddp::dynamics(p.dt, &s, &uk);
            }
            u
        };
        let (u_ref, j_ref) = sqp_reference(&p, &c, &case.x0, &start);
        let rel = (info.cost - j_ref).abs() / j_ref.abs();
        let du = (0..p.n)
            .map(|k| {
                (plan.controls[k][0] - u_ref[2 * k])
                    .abs()
                    .max((plan.controls[k][1] - u_ref[2 * k + 1]).abs())
            })
            .fold(0.0, f64::max);
        eprintln!(
            "{}: ddp cost {} in {} it, sqp cost {j_ref}, rel {rel:e}, max |du| {du:e}, {active} active stages",
            case.name, info.cost, info.iterations
        );
        assert!(
            rel <= 1e-6,
            "{}: ddp {} vs sqp {j_ref} (rel {rel:e})",
            case.name,
            info.cost
        );
        // The same optimum with the active-set sweeps.
        let (c2, plan2, info2) =
            solve_sweeps(&p, &case.x0, &case.o, &case.l, controller::ddp::PIN_SWEEPS);
        assert_eq!(info2.status, SolveStatus::Converged, "{}", case.name);
        assert_eq!(check_plan(&p, &c2, &case.x0, &plan2), Ok(None));
        let rel2 = (info2.cost - j_ref).abs() / j_ref.abs();
        eprintln!(
            "{}: with sweeps ddp cost {} in {} it, rel {rel2:e}",
            case.name, info2.cost, info2.iterations
        );
        assert!(
            rel2 <= 1e-6,
            "{}: sweeps {} vs {j_ref}",
            case.name,
            info2.cost
        );
    }
}

#[test]
fn every_iterate_is_a_feasible_clamped_rollout() {
    for case in cases() {
        let mut p = params(case.lanes, case.n);
        let mut last_cost = f64::INFINITY;
        for cap in 1..=25 {
            p.max_iterations = cap;
            let (c, plan, info) = solve(&p, &case.x0, &case.o, &case.l);
            assert_eq!(
                check_plan(&p, &c, &case.x0, &plan),
                Ok(None),
                "{} cap {cap}",
                case.name
            );
            assert!(!matches!(info.status, SolveStatus::Infeasible { .. }));
            // Iterates are monotone in cost (the solver keeps the best).
            assert!(
                info.cost <= last_cost + 1e-12,
                "{} cap {cap}: {} after {last_cost}",
                case.name,
                info.cost
            );
            last_cost = info.cost;
            if info.status == SolveStatus::Converged {
                break;
            }
        }
    }
}

#[test]
fn crossed_corridor_is_reported_infeasible_never_converged() {
    // Two lanes, cars side by side right beside the ego, ego told to pass above the lower
    // one and below the upper one: y >= 4.3 and y <= 3.7 at stage 0.
    let p = params(2, 32);
    let x0 = [0.0, 4.0, 15.0, 0.0];
    let o = [obs(1, 2.0, 2.0, 15.0), obs(2, 2.0, 6.0, 15.0)];
    let (c, plan, info) = solve(&p, &x0, &o, &[-1, 1]);
    match info.status {
        SolveStatus::Infeasible { stage, axis } => {
            assert_eq!((stage, axis), (0, 1));
        }
        s => panic!("expected infeasible, got {s:?}"),
    }
    // Still a usable clamped rollout: feasible where the bounds do not cross, and the
    // crossed stages take the midpoint.
    let first = check_plan(&p, &c, &x0, &plan).expect("plan consistent");
    assert_eq!(first, Some((0, 1)));
    let b = c.bounds(0, &x0);
    assert!((plan.controls[0][1] - 0.5 * (b.lo[1] + b.hi[1])).abs() < 1e-12);
}

#[test]
fn mpc_warm_start_follows_a_moving_scenario() {
    let p = params(3, 48);
    let mut p = p;
    p.tolerance = 1e-4;
    p.max_iterations = 50;
    let mut mpc = Mpc::new(&p);
    let mut ego: State = [0.0, 2.0, 20.0, 0.0];
    let mut o = vec![
        obs(1, 40.0, 2.0, 10.0),
        obs(2, 80.0, 6.0, 12.0),
        obs(3, 60.0, 10.0, 14.0),
    ];
    let l = [-1i8, 1, 1];
    let dt = 0.05;
    let mut warm_iters = Vec::new();
    let mut cold_iters = Vec::new();
    // Cold solves from zero controls (the default; the optional corridor start,
    // `mpc::corridor_start`, needs fewer iterations than these warm steps on this scene:
    // 716 against 1209 in total).
    let mut cold = Mpc::new(&p);
    cold.cold_start = false;
    for step in 0..200 {
        let (u, info) = mpc.step(&ego, &o, &l, if step == 0 { 0.0 } else { dt }, &NoClock);
        let c = mpc.corridor().clone();
        assert_eq!(
            check_plan(&p, &c, &ego, mpc.plan()),
            Ok(None),
            "step {step}"
        );
        assert!(
            !matches!(info.status, SolveStatus::Infeasible { .. }),
            "step {step}: {info:?}"
        );
        assert_eq!(u, mpc.plan().controls[0]);
        if step > 0 {
            warm_iters.push(info.iterations);
            let (_, cinfo) = cold.step(&ego, &o, &l, 0.0, &NoClock);
            cold_iters.push(cinfo.iterations);
        }
        // Advance the world by dt with the applied control (zero-order hold).
        let h = 0.5 * dt * dt;
        ego = [
            ego[0] + ego[2] * dt + u[0] * h,
            ego[1] + ego[3] * dt + u[1] * h,
            ego[2] + u[0] * dt,
            ego[3] + u[1] * dt,
        ];
        for oi in o.iter_mut() {
            oi.x += oi.vx * dt;
        }
    }
    warm_iters.sort();
    cold_iters.sort();
    let p50 = warm_iters[warm_iters.len() / 2];
    let cold_sum: u32 = cold_iters.iter().sum();
    let warm_sum: u32 = warm_iters.iter().sum();
    eprintln!(
        "warm iterations p50 {p50}, max {}, total {warm_sum}; cold p50 {}, total {cold_sum}",
        warm_iters.last().unwrap(),
        cold_iters[cold_iters.len() / 2]
    );
    // The warm start helps: fewer iterations in total than cold solves of the same states.
    assert!(warm_sum < cold_sum, "warm {warm_sum} vs cold {cold_sum}");
    // And the ego passed obstacle 1 above it, never entering its footprint.
    assert!(
        ego[0] > o[0].x + 20.0,
        "ego at {ego:?}, obstacle 1 at {}",
        o[0].x
    );
}

#[test]
fn time_budget_stops_early_with_an_honest_status() {
    struct Tick(std::cell::Cell<u64>);
    impl controller::mpc::Clock for Tick {
        fn now_ns(&self) -> u64 {
            let v = self.0.get();
            self.0.set(v + 1000);
            v
        }
    }
    let case = &cases()[4];
    let mut p = params(case.lanes, case.n);
    p.time_budget_ns = 3500;
    let mut c = Corridor::new(&p);
    c.build(&p, &case.o, &case.l);
    let mut ddp = Ddp::new();
    let mut plan = Plan::default();
    let info = ddp.solve(
        &p,
        &c,
        &case.x0,
        &[],
        &mut plan,
        &Tick(std::cell::Cell::new(0)),
    );
    assert_eq!(info.status, SolveStatus::TimeBudget, "{info:?}");
    assert!(info.iterations >= 1 && info.iterations < 5);
    assert_eq!(check_plan(&p, &c, &case.x0, &plan), Ok(None));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    /// Random scenarios never panic, plans are clamped rollouts within every bound that
    /// does not cross, and the status is honest: Infeasible exactly when some stage of the
    /// returned plan has crossed bounds, never Converged with a crossing.
    #[test]
    fn random_scenarios_give_feasible_plans_and_honest_statuses(
        lanes in 2u32..4,
        n in 8usize..40,
        y0 in 0.5f64..11.5, vx0 in 0.0f64..30.0, vy0 in -2.0f64..2.0,
        ox in proptest::collection::vec((-30.0f64..200.0, 0.0f64..12.0, 0.0f64..25.0, any::<bool>()), 0..9),
        cap in 1u32..12,
    ) {
        let mut p = params(lanes, n);
        p.max_iterations = cap;
        p.tolerance = 1e-4;
        let o: Vec<Obstacle> = ox.iter().enumerate().map(|(i, t)| obs(i as u32, t.0, t.1, t.2)).collect();
        let l: Vec<i8> = ox.iter().map(|t| if t.3 { 1 } else { -1 }).collect();
        let x0 = [0.0, y0, vx0, vy0];
        let (c, plan, info) = solve(&p, &x0, &o, &l);
        let first = check_plan(&p, &c, &x0, &plan);
        prop_assert!(first.is_ok(), "{:?}", first);
        let first = first.unwrap();
        match info.status {
            SolveStatus::Infeasible { stage, axis } => prop_assert_eq!(first, Some((stage, axis))),
            _ => prop_assert_eq!(first, None),
        }
        prop_assert!(info.iterations >= 1 && info.iterations <= cap);
        prop_assert!(info.cost.is_finite());
    }
}

/// The backward pass's predicted first-order change of the cost, sum_k k' Q_u, equals the
/// slope of the clamped-rollout cost along the DDP direction (finite difference at a tiny
/// line-search step), at successive iterates of several constrained scenarios: the value
/// function recursion (with the active bounds' state dependence) carries exact gradients.
#[test]
fn backward_pass_slope_matches_the_rollout_cost() {
    let mut checked = 0;
    for case in cases() {
        let mut p = params(case.lanes, case.n);
        let mut c = Corridor::new(&p);
        c.build(&p, &case.o, &case.l);
        for cap in 1..8 {
            p.max_iterations = cap;
            let mut ddp = Ddp::new();
            let mut plan = Plan::default();
            ddp.solve(&p, &c, &case.x0, &[], &mut plan, &NoClock);
            assert!(ddp.relinearise(&p, &c));
            let slope = ddp.stats().predicted_slope;
            if slope.abs() < 1e-3 {
                continue;
            }
            let j0 = ddp.nominal_cost();
            let a = 1e-7;
            let ja = ddp.trial_cost(&p, &c, &case.x0, a);
            let ratio = (ja - j0) / (a * slope);
            assert!(
                (ratio - 1.0).abs() < 0.05,
                "{} iterate {cap}: predicted slope {slope}, rollout slope {}",
                case.name,
                (ja - j0) / a
            );
            checked += 1;
        }
    }
    assert!(checked >= 10, "only {checked} iterates checked");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]
    /// Outside input never panics the MPC step or the lambda functions: non-finite and
    /// extreme values, mismatched lambda lengths, invalid lambda values.
    #[test]
    fn mpc_step_survives_garbage(
        ego in proptest::array::uniform4(prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(-1e300), -50.0f64..250.0]),
        ox in proptest::collection::vec(proptest::array::uniform4(prop_oneof![Just(f64::NAN), Just(f64::NEG_INFINITY), Just(1e300), -50.0f64..250.0]), 0..20),
        lam in proptest::collection::vec(any::<i8>(), 0..20),
        elapsed in prop_oneof![Just(f64::NAN), Just(-1.0), Just(1e9), 0.0f64..1.0],
    ) {
        let mut p = params(3, 16);
        p.max_iterations = 3;
        let o: Vec<Obstacle> = ox.iter().enumerate().map(|(i, v)| Obstacle { id: i as u32, x: v[0], y: v[1], vx: v[2], vy: v[3], ax: 0.0 }).collect();
        let mut mpc = Mpc::new(&p);
        let _ = mpc.step(&ego, &o, &lam, 0.0, &NoClock);
        let _ = mpc.step(&ego, &o, &lam, elapsed, &NoClock);
        let mut out = vec![0i8; o.len()];
        controller::lambda::rules_lambda(&p, &ego, &o, &mut out);
        let _ = controller::lambda::check_lambda(&p, &ego, &o, &lam);
        let _ = controller::lambda::check_lambda(&p, &ego, &o, &out);
    }
}

/// `params(3, 48)` with the shipped convergence tolerance and iteration cap.
fn shipped_params() -> Params {
    let mut p = params(3, 48);
    let d = controller::config::Config::default();
    p.tolerance = d.solver.tolerance;
    p.max_iterations = d.solver.max_iterations;
    p
}

/// Scenes like `corra bench`'s (3 lanes at full scale, the ego in lane 0 at 20 m/s, 9
/// obstacles in random lanes 15-230 m ahead at 8-16 m/s, lambda by the rules), from a
/// small deterministic generator.
fn bench_like_scene(p: &Params, seed: u64) -> (State, Vec<Obstacle>, Vec<i8>) {
    let mut rng = Rng::xorshift64_star(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let mut next = move || rng.uniform();
    let o: Vec<Obstacle> = (0..9)
        .map(|i| {
            let lane = ((next() * 3.0).floor() as u32).min(2);
            let x = 15.0 + 215.0 * next();
            let vx = 8.0 + 8.0 * next();
            obs(i, x, p.lane_centre(lane), vx)
        })
        .collect();
    let x0 = [0.0, p.lane_centre(0), 20.0, 0.0];
    let mut l = vec![0i8; o.len()];
    controller::lambda::rules_lambda(p, &x0, &o, &mut l);
    (x0, o, l)
}

/// The MPC's last plan from `x0` is a feasible clamped rollout, and its status is honest:
/// `Infeasible` exactly at the plan's first crossed stage and axis, otherwise none crossed.
fn assert_honest_plan(p: &Params, mpc: &Mpc, x0: &State, info: SolveInfo, what: &str) {
    let first = check_plan(p, mpc.corridor(), x0, mpc.plan());
    assert!(first.is_ok(), "{what}: {first:?}");
    match info.status {
        SolveStatus::Infeasible { stage, axis } => {
            assert_eq!(first, Ok(Some((stage, axis))), "{what}")
        }
        _ => assert_eq!(first, Ok(None), "{what}"),
    }
}

/// The MPC's cold start inside the corridor (`mpc::corridor_start`) against zero controls
/// on bench-like scenes at the shipped limits (50 iterations): every plan is a feasible
/// clamped rollout with an honest status; it needs fewer iterations in all and at the
/// median, and its costs are not worse in the aggregate (geometric mean of the ratios; the
/// two starts may reach different local optima scene by scene, and the spread and the
/// solves at the cap are printed).
#[test]
fn corridor_cold_start_beats_zero_controls() {
    let p = shipped_params();
    let (mut it_c, mut it_z) = (Vec::new(), Vec::new());
    let (mut cap_c, mut cap_z) = (0, 0);
    let mut ratios = Vec::new();
    for seed in 0..60u64 {
        let (x0, o, l) = bench_like_scene(&p, seed);
        let mut res = Vec::new();
        for corridor in [true, false] {
            let mut mpc = Mpc::new(&p);
            // The active-set DDP's starts are compared: no interior-point polish.
            mpc.polish = false;
            mpc.cold_start = corridor;
            let (_, info) = mpc.step(&x0, &o, &l, 0.0, &NoClock);
            assert_honest_plan(
                &p,
                &mpc,
                &x0,
                info,
                &format!("seed {seed} corridor {corridor}"),
            );
            res.push(info);
        }
        let (c, z) = (res[0], res[1]);
        it_c.push(c.iterations);
        it_z.push(z.iterations);
        cap_c += usize::from(c.status == SolveStatus::IterationCap);
        cap_z += usize::from(z.status == SolveStatus::IterationCap);
        let feasible = |s: SolveStatus| !matches!(s, SolveStatus::Infeasible { .. });
        if feasible(c.status) && feasible(z.status) {
            ratios.push(c.cost / z.cost);
        }
    }
    ratios.sort_by(f64::total_cmp);
    it_c.sort_unstable();
    it_z.sort_unstable();
    let geo = (ratios.iter().map(|r| r.ln()).sum::<f64>() / ratios.len() as f64).exp();
    let (sum_c, sum_z): (u32, u32) = (it_c.iter().sum(), it_z.iter().sum());
    eprintln!(
        "iterations p50 {} vs {} (total {sum_c} vs {sum_z}), at the cap {cap_c} vs {cap_z}; \
         cost ratio corridor/zero over {} feasible pairs: min {:.3} p50 {:.3} max {:.3}, \
         geometric mean {geo:.4}, worse by > 1 % in {}",
        it_c[30],
        it_z[30],
        ratios.len(),
        ratios[0],
        ratios[ratios.len() / 2],
        ratios[ratios.len() - 1],
        ratios.iter().filter(|&&r| r > 1.01).count()
    );
    assert!(
        sum_c < sum_z && it_c[30] < it_z[30],
        "iterations {sum_c} vs {sum_z}"
    );
    assert!(
        geo <= 1.0,
        "corridor start's costs are worse on the whole: {geo}"
    );
}

/// `Ddp::solve_shifted` by one whole stage from the state the last plan reaches after one
/// stage, on the corridor one stage later: its first rollout is exactly that plan's tail
/// (the feedback acts on a zero state error) with the last control held, so its cost is
/// the open-loop cost of those controls. Without a last solve it starts from zero controls.
#[test]
fn shifted_policy_start_replays_the_last_plan_tail() {
    let mut p = params(3, 32);
    p.tolerance = 1e-4;
    p.max_iterations = 50;
    // Obstacles near the start only: the last stage's held control is not clamped.
    let o = [obs(1, 30.0, 2.0, 12.0), obs(2, 45.0, 10.0, 14.0)];
    let x0: State = [0.0, 2.0, 20.0, 0.0];
    let mut l = [0i8; 2];
    controller::lambda::rules_lambda(&p, &x0, &o, &mut l);
    let mut c = Corridor::new(&p);
    c.build(&p, &o, &l);
    let mut ddp = Ddp::new();
    let mut plan = Plan::default();
    let info = ddp.solve(&p, &c, &x0, &[], &mut plan, &NoClock);
    assert_eq!(info.status, SolveStatus::Converged, "{info:?}");
    assert!(check_plan(&p, &c, &x0, &plan) == Ok(None));

    let o1: Vec<Obstacle> = o
        .iter()
        .map(|oi| Obstacle {
            x: oi.x + oi.vx * p.dt,
            ..*oi
        })
        .collect();
    let mut c1 = Corridor::new(&p);
    c1.build(&p, &o1, &l);
    let x1 = plan.states[1];
    let mut tail: Vec<[f64; 2]> = plan.controls[1..p.n].to_vec();
    tail.push(plan.controls[p.n - 1]);
    let expected = controller::ddp::cost_of(&p, &x1, &tail);
    let mut out = Plan::default();
    let info1 = ddp.solve_shifted(&p, &c1, &x1, 1.0, &mut out, &NoClock);
    let start = ddp.stats().start_cost;
    assert!(
        (start - expected).abs() <= 1e-9 * expected.abs(),
        "start {start} vs tail {expected}"
    );
    assert!(info1.cost <= start, "{info1:?}");
    assert!(check_plan(&p, &c1, &x1, &out) == Ok(None));

    // No last solve: the same as zero controls.
    let mut fresh = Ddp::new();
    let a = fresh.solve_shifted(&p, &c1, &x1, 1.0, &mut out, &NoClock);
    let b = Ddp::new().solve(&p, &c1, &x1, &[], &mut plan, &NoClock);
    assert_eq!(
        (a.status, a.iterations, a.cost),
        (b.status, b.iterations, b.cost)
    );
}

/// Drives bench-like scene `seed` for `steps` MPC steps of 10 ms with `lead` (whose first
/// control the ego follows) and `other` side by side on the same states; checks that
/// every plan is a feasible clamped rollout with an honest status and hands each step's
/// two results to `per_step`.
fn drive_two(
    p: &Params,
    seed: u64,
    steps: usize,
    lead: &mut Mpc,
    other: &mut Mpc,
    mut per_step: impl FnMut(usize, &Mpc, controller::mpc::SolveInfo, &Mpc, controller::mpc::SolveInfo),
) {
    let dt = 0.01;
    let (mut ego, mut o, l) = bench_like_scene(p, seed);
    for step in 0..steps {
        let el = if step == 0 { 0.0 } else { dt };
        let (u, ia) = lead.step(&ego, &o, &l, el, &NoClock);
        let (_, ib) = other.step(&ego, &o, &l, el, &NoClock);
        for (m, info) in [(&*lead, ia), (&*other, ib)] {
            let first = check_plan(p, m.corridor(), &ego, m.plan());
            match info.status {
                SolveStatus::Infeasible { stage, axis } => {
                    assert_eq!(first, Ok(Some((stage, axis))), "seed {seed} step {step}")
                }
                _ => assert_eq!(first, Ok(None), "seed {seed} step {step}"),
            }
        }
        per_step(step, lead, ia, other, ib);
        ego = controller::ddp::dynamics(dt, &ego, &u);
        for oi in o.iter_mut() {
            oi.x += oi.vx * dt;
        }
    }
}

/// Warm MPC steps on bench-like scenes (100 Hz, 0.5 s each): starting from the shifted
/// policy (`Mpc::track`, off by default) needs fewer iterations in all than replaying the
/// shifted controls open loop, on the same states (the open-loop MPC is a shadow fed the
/// states the tracking one drives), its first rollouts cost less above the step's result
/// (geometric mean), and every plan of both is a consistent clamped rollout.
#[test]
fn shifted_policy_warm_start_beats_open_loop_controls() {
    let p = shipped_params();
    let (mut sum_t, mut sum_o) = (0u32, 0u32);
    let (mut start_t, mut start_o) = (0.0, 0.0);
    for seed in 0..12u64 {
        let mut track = Mpc::new(&p);
        track.track = true;
        let mut open = Mpc::new(&p);
        drive_two(
            &p,
            seed,
            50,
            &mut track,
            &mut open,
            |step, track, it, open, io| {
                if step > 0 {
                    sum_t += it.iterations;
                    sum_o += io.iterations;
                    start_t += track.solver().stats().start_cost.ln() - it.cost.ln();
                    start_o += open.solver().stats().start_cost.ln() - io.cost.ln();
                }
            },
        );
    }
    let steps = 12.0 * 49.0;
    eprintln!(
        "warm iterations: shifted policy {sum_t}, open-loop controls {sum_o}; start cost above \
         the step's result, geometric mean: {:.3} vs {:.3}",
        (start_t / steps).exp(),
        (start_o / steps).exp()
    );
    assert!(sum_t < sum_o, "iterations {sum_t} vs {sum_o}");
    // The feedback is what keeps the start near the last optimum.
    assert!(start_t < start_o, "start cost {start_t} vs {start_o}");
}

/// The active-set sweeps (`Ddp::pin_sweeps`) on the creeping case: no obstacle, the ego
/// drifting towards the road edge. From zero controls the first rollout runs into the edge
/// bound; stage by stage the solver then moves that contact one stage per iteration to the
/// end of the horizon (the optimum touches no bound). With the sweeps the linearised
/// problem's whole active set is found within an iteration: the same optimum (the dense
/// LQ solution) in a few iterations.
#[test]
fn active_set_sweeps_solve_a_road_edge_contact_at_once() {
    let mut p = params(3, 48);
    let d = controller::config::Config::default();
    p.max_iterations = d.solver.max_iterations;
    // At the desired speed (no longitudinal bound comes into play), 0.48 m/s towards
    // the edge 1 m away.
    let x0 = [0.0, 2.0, p.vdx, -0.48];
    let mut c = Corridor::new(&p);
    c.build(&p, &[], &[]);
    let mut res = Vec::new();
    for sweeps in [controller::ddp::PIN_SWEEPS, 0] {
        let mut ddp = Ddp::new();
        ddp.settings.pin_sweeps = sweeps;
        let mut plan = Plan::default();
        let info = ddp.solve(&p, &c, &x0, &[], &mut plan, &NoClock);
        assert_eq!(info.status, SolveStatus::Converged, "sweeps {sweeps}");
        assert_eq!(check_plan(&p, &c, &x0, &plan), Ok(None), "sweeps {sweeps}");
        res.push((info, plan));
    }
    let (on, off) = (res[0].0, res[1].0);
    // The optimum touches no bound: it is the unconstrained LQ solution (dense Cholesky
    // solve), which is feasible.
    let dense = Dense::new(&p, &x0);
    let (h, q) = dense.cost_qp(&p);
    let u_ref = h.cholesky().expect("H is positive definite").solve(&(-q));
    let j_ref = dense_cost(&p, &dense, &u_ref);
    let mut s = x0;
    for k in 0..p.n {
        let u = [u_ref[2 * k], u_ref[2 * k + 1]];
        let b = c.bounds(k, &s);
        assert!(u[1] > b.lo[1] + 1e-3 && u[1] < b.hi[1] - 1e-3, "stage {k}");
        assert!(u[0] > b.lo[0] + 1e-3 && u[0] < b.hi[0] - 1e-3, "stage {k}");
        s = controller::ddp::dynamics(p.dt, &s, &u);
    }
    eprintln!(
        "road edge: sweeps {} it cost {}, without {} it cost {}, dense LQ {j_ref}",
        on.iterations, on.cost, off.iterations, off.cost
    );
    assert!(on.iterations <= 3, "{on:?}");
    assert!(off.iterations >= 4 * on.iterations, "{off:?}");
    for j in [on.cost, off.cost] {
        assert!((j - j_ref).abs() <= 1e-9 * j_ref, "{j} vs {j_ref}");
    }
    // The first rollout does touch the edge: the case is constrained on the way.
    let mut s = x0;
    let touched = (0..p.n).any(|k| {
        let b = c.bounds(k, &s);
        let (u, tie) = b.clamp([0.0, 0.0]);
        s = controller::ddp::dynamics(p.dt, &s, &u);
        tie[1] != 0
    });
    assert!(touched);
}

/// Warm MPC steps on bench-like scenes with and without the active-set sweeps (the DDP
/// alone, no polish), both on the states the sweeping controller drives: every plan is a
/// feasible clamped rollout with an honest status, the sweeps need fewer iterations in
/// all, and where both converge their optima agree (geometric mean of the cost ratios;
/// the spread is printed).
#[test]
fn active_set_sweeps_cut_warm_iterations() {
    let p = shipped_params();
    let (mut sum_on, mut sum_off, mut max_on, mut max_off) = (0u32, 0u32, 0u32, 0u32);
    let mut ratios = Vec::new();
    for seed in 0..12u64 {
        let mut on = Mpc::new(&p);
        on.solver_mut().0.settings.pin_sweeps = controller::ddp::PIN_SWEEPS;
        let mut off = Mpc::new(&p);
        off.solver_mut().0.settings.pin_sweeps = 0;
        // The DDP's own answers: the polish of capped steps would compare the
        // interior-point solver's local optima from two capped plans instead.
        on.polish = false;
        off.polish = false;
        drive_two(
            &p,
            seed,
            50,
            &mut on,
            &mut off,
            |step, _, i_on, _, i_off| {
                if step > 0 {
                    sum_on += i_on.iterations;
                    sum_off += i_off.iterations;
                    max_on = max_on.max(i_on.iterations);
                    max_off = max_off.max(i_off.iterations);
                    if i_on.status == SolveStatus::Converged
                        && i_off.status == SolveStatus::Converged
                    {
                        ratios.push(i_on.cost / i_off.cost);
                    }
                }
            },
        );
    }
    ratios.sort_by(f64::total_cmp);
    let geo = (ratios.iter().map(|r| r.ln()).sum::<f64>() / ratios.len() as f64).exp();
    eprintln!(
        "warm iterations with sweeps {sum_on} (max {max_on}), without {sum_off} (max {max_off}); \
         cost ratio over {} steps both converged: min {:.6} p50 {:.6} max {:.6}, geometric mean {geo:.6}",
        ratios.len(),
        ratios[0],
        ratios[ratios.len() / 2],
        ratios[ratios.len() - 1],
    );
    assert!(sum_on < sum_off, "iterations {sum_on} vs {sum_off}");
    assert!(ratios.len() > 300, "{} steps both converged", ratios.len());
    assert!((geo - 1.0).abs() < 1e-3, "geometric mean cost ratio {geo}");
}

/// Active-set sweeps that run to their cap without settling are off for the rest of that
/// solve (`Ddp::pin_sweeps`): with a cap of 1 sweep, an unsettled sequence costs its one
/// partial backward pass and the stage-wise redo, once per solve at most, so no warm step
/// takes more than `iterations + 2` backward passes (without the bounds' curvature, whose
/// failed passes would be retried). The closed loop's capped warm steps ran the cap in
/// nearly every iteration before (~1100 backward passes per 50-iteration solve).
#[test]
fn unsettled_sweeps_stop_for_the_rest_of_the_solve() {
    let p = shipped_params();
    let (mut unsettled, mut worst) = (0u32, 0i64);
    for seed in 0..12u64 {
        let mut a = Mpc::new(&p);
        let mut b = Mpc::new(&p);
        for m in [&mut a, &mut b] {
            let ddp = m.solver_mut().0;
            ddp.settings.pin_sweeps = 1;
            ddp.settings.curvature = false;
        }
        drive_two(&p, seed, 50, &mut a, &mut b, |step, m, info, _, _| {
            if step == 0 {
                return;
            }
            let passes = i64::from(m.solver().stats().backward_passes);
            let extra = passes - i64::from(info.iterations);
            worst = worst.max(extra);
            if extra == 2 {
                unsettled += 1;
            }
            assert!(
                extra <= 2,
                "seed {seed} step {step}: {passes} backward passes in {} iterations",
                info.iterations
            );
        });
    }
    eprintln!(
        "warm steps with an unsettled sweep sequence: {unsettled}; most extra passes {worst}"
    );
    assert!(
        unsettled > 0,
        "no step ran its sweeps to the cap: the case is not exercised"
    );
}

/// After a failed line search the next one stops at `Ddp::retry_min_step` (the failed one
/// went down to `min_step` from the same nominal). On bench-like cold solves at the shipped
/// limits, with plain halving (`Ddp::ls_resume = 0`, so that only the retry floor differs): every
/// plan is a feasible clamped rollout with an honest status; each solve's rollouts are at
/// most what its trace accounts for with the shorter retries (so the test fails when a
/// retry searches as deep as a first search), fewer in all than with full-depth retries;
/// and the costs are not worse at the median, and by at most 0.5 % in geometric mean. A
/// few scenes end elsewhere, either way (printed): one (seed 9) is 33 % above the deep
/// retries' cost, both solves at the iteration cap and still descending; without it the
/// geometric mean is below 1. On the bench's 200 cold solves it is 1 - 2e-5
/// (`docs/core.md`).
#[test]
fn retried_line_searches_stop_at_the_retry_step() {
    let ab = cold_solves_against(|ddp, short| {
        ddp.settings.ls_resume = 0.0;
        if !short {
            ddp.settings.retry_min_step = ddp.settings.min_step;
        }
    });
    ab.print("short retries", "deep retries");
    assert!(ab.retries > 0, "no failed retry: the case is not exercised");
    ab.assert_fewer_rollouts_and_no_worse_cost();
}

/// After a failed full step the line search resumes at `min(1/2, ls_resume * alpha)`,
/// `alpha` the last accepted step, instead of halving from 1/2 (`Ddp::ls_resume`). On
/// bench-like cold solves at the shipped limits: every plan is a feasible clamped rollout
/// with an honest status; each solve's rollouts are at most what its trace accounts for
/// with that resume (so the test fails when the search halves from 1/2 after a small
/// step), fewer in all than with plain halving; and the costs are not worse at the
/// median, and by at most 0.5 % in geometric mean (as for the retries above; measured
/// here 1.0003, 2 scenes worse by up to 3.8 %, 4 better; on the bench's 200 cold solves
/// 0.994, `docs/core.md`).
#[test]
fn line_search_resumes_near_the_last_accepted_step() {
    let ab = cold_solves_against(|ddp, resume| {
        if !resume {
            ddp.settings.ls_resume = 0.0;
        }
    });
    ab.print("resuming", "halving");
    assert!(
        ab.resumed > 0,
        "no search resumed below 1/2: the case is not exercised"
    );
    ab.assert_fewer_rollouts_and_no_worse_cost();
}

/// Two solver settings on the same 60 bench-like cold solves (`set(ddp, true)` for the
/// first, `set(ddp, false)` for the second), at the shipped limits.
struct ColdAb {
    rollouts: [u64; 2],
    /// First setting: failed searches after an iteration without an accepted step, and
    /// iterations whose resume point is below 1/2 (see [`trials_accounted`]).
    retries: u32,
    resumed: u32,
    /// Cost ratios first / second over the scenes where neither is infeasible, sorted.
    ratios: Vec<f64>,
}

/// Runs [`ColdAb`]: every plan is checked ([`assert_honest_plan`]) and each of the first
/// setting's solves against what its trace accounts for ([`trials_accounted`]).
fn cold_solves_against(set: impl Fn(&mut Ddp, bool)) -> ColdAb {
    let p = shipped_params();
    let mut ab = ColdAb {
        rollouts: [0; 2],
        retries: 0,
        resumed: 0,
        ratios: Vec::new(),
    };
    for seed in 0..60u64 {
        let (x0, o, l) = bench_like_scene(&p, seed);
        let mut res = Vec::new();
        for (i, first) in [true, false].into_iter().enumerate() {
            let mut mpc = Mpc::new(&p);
            // The active-set DDP's own settings are compared: no interior-point polish.
            mpc.polish = false;
            set(mpc.solver_mut().0, first);
            let (_, info) = mpc.step(&x0, &o, &l, 0.0, &NoClock);
            assert_honest_plan(&p, &mpc, &x0, info, &format!("seed {seed} first {first}"));
            let d = mpc.solver();
            let rollouts = u64::from(d.stats().rollouts);
            if first {
                let (bound, retries, resumed) = trials_accounted(d, info.iterations);
                assert!(
                    rollouts <= bound,
                    "seed {seed}: {rollouts} rollouts, the trace accounts for {bound}"
                );
                ab.retries += retries;
                ab.resumed += resumed;
            }
            ab.rollouts[i] += rollouts;
            res.push(info);
        }
        let feasible = |s: SolveStatus| !matches!(s, SolveStatus::Infeasible { .. });
        if feasible(res[0].status) && feasible(res[1].status) {
            ab.ratios.push(res[0].cost / res[1].cost);
        }
    }
    ab.ratios.sort_by(f64::total_cmp);
    ab
}

impl ColdAb {
    fn geo(&self) -> f64 {
        (self.ratios.iter().map(|r| r.ln()).sum::<f64>() / self.ratios.len() as f64).exp()
    }

    fn median(&self) -> f64 {
        self.ratios[self.ratios.len() / 2]
    }

    fn print(&self, first: &str, second: &str) {
        let r = &self.ratios;
        eprintln!(
            "rollouts {} {first} against {} {second} ({} failed retries, {} iterations \
             would resume below 1/2); cost ratio over {} feasible pairs: min {:.4} p50 \
             {:.6} max {:.4}, geometric mean {:.5}, worse by > 1e-6 in {}, better in {}",
            self.rollouts[0],
            self.rollouts[1],
            self.retries,
            self.resumed,
            r.len(),
            r[0],
            self.median(),
            r[r.len() - 1],
            self.geo(),
            r.iter().filter(|&&x| x > 1.0 + 1e-6).count(),
            r.iter().filter(|&&x| x < 1.0 - 1e-6).count()
        );
    }

    /// Fewer rollouts in all, the cost ratio's median at most 1 and its geometric mean at
    /// most 1.005.
    fn assert_fewer_rollouts_and_no_worse_cost(&self) {
        let [a, b] = self.rollouts;
        assert!(a < b, "rollouts {a} vs {b}");
        let median = self.median();
        assert!(median <= 1.0 + 1e-9, "median cost ratio {median}");
        let geo = self.geo();
        assert!(
            geo <= 1.005,
            "the costs are worse on the whole: geometric mean {geo}"
        );
    }
}

/// The most rollouts a solve's trace accounts for: the first rollout, then per iteration
/// the full step and, when it is not accepted, the halvings from
/// `min(1/2, ls_resume * last accepted step)` (1/2 with `ls_resume = 0`) down to the
/// accepted step, or to the floor of a failed search (`min_step`, `retry_min_step` after an
/// iteration without an accepted step; alpha 0 in the trace). Also returns how many failed
/// searches followed an iteration without an accepted step, and how many iterations had
/// their resume point below 1/2.
fn trials_accounted(d: &Ddp, iterations: u32) -> (u64, u32, u32) {
    assert_eq!(
        d.settings.ls_start, 0.0,
        "the accounting assumes searches start at the full step"
    );
    assert!(
        iterations as usize <= d.trace.len(),
        "{iterations} iterations, trace too short"
    );
    // Halvings from `from` down to `to` inclusive (none when `to` is above `from`).
    let levels = |from: f64, to: f64| {
        if to > from {
            0
        } else {
            (from / to).log2().floor() as u64 + 1
        }
    };
    let (mut bound, mut retries, mut resumed) = (1u64, 0u32, 0u32);
    let (mut last, mut after_fail) = (1.0f64, false);
    for t in d.trace.iter().take(iterations as usize) {
        let start = if d.settings.ls_resume > 0.0 {
            (d.settings.ls_resume * last).min(0.5)
        } else {
            0.5
        };
        resumed += u32::from(start < 0.5);
        let floor = if after_fail {
            d.settings.retry_min_step.max(d.settings.min_step)
        } else {
            d.settings.min_step
        };
        bound += 1 + if t.2 == 1.0 {
            0
        } else if t.2 > 0.0 {
            levels(start, t.2)
        } else {
            retries += u32::from(after_fail);
            levels(start, floor)
        };
        if t.2 > 0.0 {
            last = t.2;
        }
        after_fail = t.2 == 0.0;
    }
    (bound, retries, resumed)
}

/// Warm MPC steps on bench-like scenes whose shifted start runs into a closed stretch of
/// the corridor (`SolverSettings::corridor_edges`): with the edges, a warm solve that ends
/// crossed is solved again from a start whose rollout moves the previous stage's `ux` to
/// the nearest open `x`. On the same states (the MPC without edges is a shadow fed the
/// states the one with them drives) fewer warm steps end infeasible, in fewer scenes, and
/// every plan of both is a consistent clamped rollout with an honest status (`drive_two`).
/// Both without the certificate test of crossed warm steps (`Mpc::certify_warm`), whose
/// phase-1 re-solve would rescue the steps of both.
#[test]
fn corridor_edges_keep_crossing_warm_starts_feasible() {
    let p = shipped_params();
    let (mut inf_on, mut inf_off, mut scenes_on, mut scenes_off) = (0u32, 0u32, 0u32, 0u32);
    let (mut retried, mut restarts) = (0u32, 0u32);
    for seed in 0..24u64 {
        let mut on = Mpc::new(&p);
        let mut off = Mpc::new(&p);
        on.certify_warm = false;
        off.certify_warm = false;
        off.solver_mut().0.settings.corridor_edges = false;
        let (mut n_on, mut n_off) = (0u32, 0u32);
        drive_two(&p, seed, 50, &mut on, &mut off, |step, m_on, ia, _, ib| {
            if step > 0 {
                n_on += u32::from(matches!(ia.status, SolveStatus::Infeasible { .. }));
                n_off += u32::from(matches!(ib.status, SolveStatus::Infeasible { .. }));
                retried += u32::from(m_on.solver().stats().edge_retry);
                restarts += m_on.solver().stats().edge_restarts;
            }
        });
        inf_on += n_on;
        inf_off += n_off;
        scenes_on += u32::from(n_on > 0);
        scenes_off += u32::from(n_off > 0);
    }
    eprintln!(
        "warm steps reported infeasible: with corridor edges {inf_on} in {scenes_on} scenes \
         ({retried} solved again with them, {restarts} restarts at an earlier stage), \
         without {inf_off} in {scenes_off}"
    );
    assert!(
        retried > 0 && restarts > 0,
        "retried {retried}, restarts {restarts}"
    );
    assert!(
        inf_on < inf_off,
        "infeasible with edges {inf_on}, without {inf_off}"
    );
    assert!(
        scenes_on < scenes_off,
        "scenes with edges {scenes_on}, without {scenes_off}"
    );
}

/// The stop of stalled warm solves (`SolverSettings::stall_patience`, default 1): on the
/// same states (the MPC without it is a shadow fed the states the one with it drives),
/// some warm solves stop stalled, the MPC with the stop spends fewer iterations in all,
/// every plan of both is a consistent clamped rollout with an honest status
/// (`drive_two`), and a stalled solve is never reported converged by the solver itself
/// (only the polish may converge it). Cold steps keep the whole cap: the setting is 0
/// during them.
#[test]
fn warm_solves_stop_when_stalled_and_cold_ones_do_not() {
    let p = shipped_params();
    assert_eq!(p.solver.stall_patience, controller::ddp::STALL_PATIENCE);
    let mut q = p;
    q.solver.stall_patience = 0;
    let (mut stalled, mut it_on, mut it_off) = (0u32, 0u64, 0u64);
    for seed in 0..24u64 {
        let mut on = Mpc::new(&p);
        let mut off = Mpc::new(&q);
        on.polish = false;
        off.polish = false;
        drive_two(
            &p,
            seed,
            60,
            &mut on,
            &mut off,
            |step, m_on, ia, m_off, ib| {
                let want = if step == 0 {
                    0
                } else {
                    p.solver.stall_patience
                };
                assert_eq!(m_on.solver().settings.stall_patience, want, "step {step}");
                assert_eq!(m_off.solver().settings.stall_patience, 0);
                if m_on.solver().stats().stalled {
                    stalled += 1;
                    assert_eq!(
                        ia.status,
                        SolveStatus::IterationCap,
                        "seed {seed} step {step}"
                    );
                }
                assert!(!m_off.solver().stats().stalled);
                if step > 0 {
                    it_on += u64::from(ia.iterations);
                    it_off += u64::from(ib.iterations);
                }
            },
        );
    }
    eprintln!(
        "warm solves stopped stalled: {stalled}; iterations with the stop {it_on}, without {it_off}"
    );
    assert!(stalled > 0, "no warm solve stalled");
    assert!(
        it_on < it_off,
        "iterations with the stop {it_on}, without {it_off}"
    );
}

/// The warm MPC inputs of `tests/data/closed_stretch_drive.txt`: `(elapsed, ego, obstacles,
/// lambdas)` per step.
fn closed_stretch_drive() -> Vec<(f64, State, Vec<Obstacle>, Vec<i8>)> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/closed_stretch_drive.txt"
    );
    let text = std::fs::read_to_string(path).expect("the drive's data");
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let f: Vec<f64> = l
                .split_whitespace()
                .map(|v| v.parse().expect("a number"))
                .collect();
            let n = f[6] as usize;
            let o = (0..n)
                .map(|i| {
                    let r = &f[7 + 6 * i..13 + 6 * i];
                    Obstacle {
                        id: r[0] as u32,
                        x: r[1],
                        y: r[2],
                        vx: r[3],
                        vy: r[4],
                        ax: r[5],
                    }
                })
                .collect();
            let l = f[7 + 6 * n..7 + 7 * n].iter().map(|&v| v as i8).collect();
            (f[1], [f[2], f[3], f[4], f[5]], o, l)
        })
        .collect()
}

/// The stop at a first-order stationary plan (`SolverSettings::stop_decrease`, warm steps
/// only) and the corridor edges tied with `ux_max` (`SolverSettings::edge_ties`), on a
/// drive of the experiment whose plans ride a closed stretch of the corridor at full
/// acceleration (`closed_stretch_drive`, every 50 ms). Three MPCs get the same inputs:
/// the defaults without the polish, the same with neither setting, and the latter with the
/// polish (the reference: the interior-point solve continues its capped solves to a KKT
/// point). With the defaults some warm solves stop stationary, each reported converged
/// from a plan within its bounds (checked), within 2 % of the reference's cost and within
/// 1e-3 in the geometric mean; fewer of its steps end at the iteration cap, and it spends
/// fewer iterations in all. The first (cold) step keeps the whole cap: the setting is 0
/// there.
#[test]
fn warm_solves_stop_at_a_stationary_plan_and_cold_ones_do_not() {
    let p = shipped_params();
    assert_eq!(p.solver.stop_decrease, controller::ddp::STOP_DECREASE);
    assert!(p.solver.stop_decrease > 0.0 && p.solver.edge_ties);
    let mut q = p;
    q.solver.stop_decrease = 0.0;
    q.solver.edge_ties = false;
    let mut on = Mpc::new(&p);
    let mut off = Mpc::new(&q);
    let mut reference = Mpc::new(&q);
    on.polish = false;
    off.polish = false;
    let (mut stops, mut capped_on, mut capped_off, mut it_on, mut it_off) =
        (0u32, 0, 0, 0u64, 0u64);
    let (mut log_ratio, mut worst) = (0.0f64, 0.0f64);
    for (step, (el, ego, o, l)) in closed_stretch_drive().into_iter().enumerate() {
        let el = if step == 0 { 0.0 } else { el };
        let (_, ia) = on.step(&ego, &o, &l, el, &NoClock);
        let (_, ib) = off.step(&ego, &o, &l, el, &NoClock);
        let (_, ir) = reference.step(&ego, &o, &l, el, &NoClock);
        assert_honest_plan(&p, &on, &ego, ia, &format!("step {step}"));
        let want = if step == 0 {
            0.0
        } else {
            p.solver.stop_decrease
        };
        assert_eq!(on.solver().settings.stop_decrease, want, "step {step}");
        assert!(!off.solver().stats().stationary);
        if on.solver().stats().stationary {
            stops += 1;
            assert_eq!(ia.status, SolveStatus::Converged, "step {step}");
            assert!(!on.solver().stats().stalled);
            if ir.status == SolveStatus::Converged {
                let r = ia.cost / ir.cost;
                log_ratio += r.ln();
                worst = worst.max(r);
            }
        }
        if step > 0 {
            capped_on += u32::from(ia.status == SolveStatus::IterationCap);
            capped_off += u32::from(ib.status == SolveStatus::IterationCap);
            it_on += u64::from(ia.iterations);
            it_off += u64::from(ib.iterations);
        }
    }
    let gmean = (log_ratio / f64::from(stops.max(1))).exp();
    eprintln!(
        "warm solves stopped stationary: {stops}; cost ratio to the polished reference: \
         geometric mean {gmean:.6}, worst {worst:.6}; at the cap {capped_on} against \
         {capped_off}; iterations {it_on} against {it_off}"
    );
    assert!(stops > 0, "no warm solve stopped stationary");
    assert!(gmean <= 1.0 + 1e-3, "geometric mean {gmean}");
    assert!(worst <= 1.02, "worst ratio {worst}");
    assert!(
        capped_on < capped_off,
        "at the cap {capped_on} against {capped_off}"
    );
    assert!(it_on < it_off, "iterations {it_on} against {it_off}");
}

/// What [`replay_two`] counts.
struct Replay {
    /// Iterations and steps at the cap of each MPC over the counted steps.
    iterations: [u64; 2],
    capped: [u32; 2],
    /// Over the counted steps where both ended converged (`both` of them): the geometric
    /// mean and the worst of `|cost a / cost b - 1|`.
    gmean: f64,
    worst: f64,
    both: u32,
    /// The two MPCs' first (cold) step.
    first: [SolveInfo; 2],
}

impl Replay {
    /// Prints the comparison and asserts that the first MPC spent fewer iterations, ended
    /// at the cap no more often, and where both converged agreed in cost to 1e-6 in the
    /// geometric mean and 1e-4 at worst.
    fn assert_fewer_iterations_same_costs(&self, what: &str) {
        let ([it_a, it_b], [capped_a, capped_b]) = (self.iterations, self.capped);
        let (gmean, worst, both) = (self.gmean, self.worst, self.both);
        eprintln!(
            "{what}: iterations {it_a} against {it_b}, at the cap {capped_a} against \
             {capped_b}; cost ratio where both converged ({both}): geometric mean \
             {gmean:.9}, worst {worst:.2e}"
        );
        assert!(both > 0);
        assert!(it_a < it_b, "iterations {it_a} against {it_b}");
        assert!(capped_a <= capped_b, "{capped_a} against {capped_b}");
        assert!((gmean - 1.0).abs() <= 1e-6, "geometric mean {gmean}");
        assert!(worst <= 1e-4, "worst {worst}");
    }
}

/// Replays `closed_stretch_drive` through an MPC with `a` and one with `b` (step 0 cold,
/// the rest warm), checks every plan of the first honest, and counts the steps from
/// `from` on.
fn replay_two(a: &Params, b: &Params, from: usize) -> Replay {
    let mut ma = Mpc::new(a);
    let mut mb = Mpc::new(b);
    let (mut it, mut capped, mut both) = ([0u64; 2], [0u32; 2], 0u32);
    let (mut log_ratio, mut worst) = (0.0f64, 0.0f64);
    let mut first = None;
    for (step, (el, ego, o, l)) in closed_stretch_drive().into_iter().enumerate() {
        let el = if step == 0 { 0.0 } else { el };
        let (_, ia) = ma.step(&ego, &o, &l, el, &NoClock);
        let (_, ib) = mb.step(&ego, &o, &l, el, &NoClock);
        assert_honest_plan(a, &ma, &ego, ia, &format!("step {step}"));
        first.get_or_insert([ia, ib]);
        if step < from {
            continue;
        }
        for (i, info) in [ia, ib].iter().enumerate() {
            it[i] += u64::from(info.iterations);
            capped[i] += u32::from(info.status == SolveStatus::IterationCap);
        }
        if ia.status == SolveStatus::Converged && ib.status == SolveStatus::Converged {
            both += 1;
            let r = ia.cost / ib.cost;
            log_ratio += r.ln();
            worst = worst.max((r - 1.0).abs());
        }
    }
    Replay {
        iterations: it,
        capped,
        gmean: (log_ratio / f64::from(both.max(1))).exp(),
        worst,
        both,
        first: first.expect("the drive has steps"),
    }
}

/// A warm step's polish stops at `polish_warm_tol` (1e-6), not at the cold steps' `ip.tol`
/// (1e-8): on the replayed closed stretch (`closed_stretch_drive`) no more warm steps end
/// at the iteration cap than with 1e-8 (0 against 11 with the warm barrier by probing, 0
/// against 0 by levels falling at 10 `mu`) and fewer iterations are spent, every step's plan is
/// honest, and where both end converged the costs agree to 1e-6 in the geometric mean and
/// 1e-4 at worst. The cold step keeps `ip.tol`: both runs are the same there.
#[test]
fn warm_polish_stops_at_its_own_tolerance_with_fewer_capped_steps() {
    let p = shipped_params();
    assert_eq!(p.solver.polish_warm_tol, controller::ddp::POLISH_WARM_TOL);
    assert!(p.solver.polish_warm_tol > p.solver.ip.tol);
    let mut q = p;
    q.solver.polish_warm_tol = p.solver.ip.tol;
    let r = replay_two(&p, &q, 1);
    assert_eq!(r.first[0], r.first[1], "the cold step");
    r.assert_fewer_iterations_same_costs("warm polish to 1e-6 against 1e-8");
}

/// The polish's barrier falls once the KKT error is at most `barrier_drop` (10, IPOPT's
/// `kappa_eps`) times `mu`, not 0.2 times it: on the replayed closed stretch
/// (`closed_stretch_drive`) the steps spend fewer iterations and end at the cap no more
/// often, every plan is honest, and where both end converged the costs agree to 1e-6 in
/// the geometric mean and 1e-4 at worst (each barrier level is a step on the way; the
/// final tolerance is the same).
#[test]
fn polish_barrier_falls_at_ipopts_kkt_multiple_in_fewer_iterations() {
    // The levels are the cold polish's barrier; the warm polish's probing is off here.
    let mut p = shipped_params();
    p.solver.polish_warm_probing = false;
    assert_eq!(p.solver.ip.barrier_drop, 10.0);
    let mut q = p;
    q.solver.ip.barrier_drop = 0.2;
    let r = replay_two(&p, &q, 0);
    r.assert_fewer_iterations_same_costs("barrier drop 10 against 0.2");
}

/// A warm step's polish sets its barrier by probing (`polish_warm_probing`, the default):
/// on the replayed closed stretch (`closed_stretch_drive`) the warm steps spend fewer
/// iterations than with the barrier by levels, end at the cap no more often, every plan
/// is honest, and where both end converged the costs agree to 1e-6 in the geometric mean
/// and 1e-4 at worst. The cold step keeps the levels: both runs are the same there.
#[test]
fn warm_polish_barrier_by_probing_takes_fewer_iterations() {
    let p = shipped_params();
    assert!(p.solver.polish_warm_probing);
    assert!(!p.solver.ip.probing);
    let mut q = p;
    q.solver.polish_warm_probing = false;
    let r = replay_two(&p, &q, 1);
    assert_eq!(r.first[0], r.first[1], "the cold step");
    r.assert_fewer_iterations_same_costs("warm polish by probing against levels");
}
