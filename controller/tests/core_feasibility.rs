//! The feasibility test over every reachable speed profile (`controller::feasibility`):
//! its certificates and its phase-1 trajectories, checked by code independent of the
//! solver's bounds code (`core_common::check_independent`, `direct_boundaries`).
#![allow(clippy::needless_range_loop)]

mod core_common;

use controller::corridor::Corridor;
use controller::feasibility::{Feasibility, Verdict};
use controller::lambda::{LambdaIssue, check_lambda};
use controller::mpc::{phase1_start, phase1_start_with};
use controller::{Obstacle, Params, State};
use core_common::{check_independent, direct_boundaries, params};
use proptest::prelude::*;
use shm_types::rng::Rng;

/// A random scene: lanes, horizon, ego speed and lane, obstacles near the ego at lane
/// centres (jittered) with random lambdas (so that closed corridors are common).
#[derive(Debug, Clone)]
struct Scene {
    p: Params,
    ego: State,
    obs: Vec<Obstacle>,
    lam: Vec<i8>,
}

fn scene(
    lanes: u32,
    n: usize,
    v0: f64,
    ego_lane: u32,
    raw: &[(f64, u32, f64, f64, bool)],
) -> Scene {
    let p = params(lanes, n);
    let ego = [0.0, p.lane_centre(ego_lane.min(lanes - 1)), v0, 0.0];
    let obs: Vec<Obstacle> = raw
        .iter()
        .enumerate()
        .map(|(i, &(x, lane, jitter, vx, _))| Obstacle {
            id: 100 + i as u32,
            x,
            y: p.lane_centre(lane.min(lanes - 1)) + jitter,
            vx,
            vy: 0.0,
            ax: 0.0,
        })
        .collect();
    let lam = raw.iter().map(|r| if r.4 { 1 } else { -1 }).collect();
    Scene { p, ego, obs, lam }
}

/// A scene of [`scene`] drawn from `rnd`: 2-3 lanes, `N = n_lo + floor(rnd * n_span)`, 1-6
/// cars at 8-140 m ahead at 0-25 m/s, ego at 2-30 m/s.
fn random_scene(rnd: &mut impl FnMut() -> f64, n_lo: usize, n_span: usize) -> Scene {
    let lanes = 2 + (rnd() * 2.0) as u32;
    let n = n_lo + (rnd() * n_span as f64) as usize;
    let m = 1 + (rnd() * 6.0) as usize;
    let raw: Vec<_> = (0..m)
        .map(|_| {
            (
                8.0 + 132.0 * rnd(),
                (rnd() * 3.0) as u32,
                -0.6 + 1.2 * rnd(),
                25.0 * rnd(),
                rnd() < 0.5,
            )
        })
        .collect();
    scene(lanes, n, 2.0 + 28.0 * rnd(), (rnd() * 3.0) as u32, &raw)
}

fn scene_strategy() -> impl Strategy<Value = Scene> {
    (
        2u32..=3,
        8usize..=48,
        2.0f64..30.0,
        0u32..3,
        proptest::collection::vec(
            (
                8.0f64..140.0,
                0u32..3,
                -0.6f64..0.6,
                0.0f64..25.0,
                any::<bool>(),
            ),
            1..7,
        ),
    )
        .prop_map(|(lanes, n, v0, el, raw)| scene(lanes, n, v0, el, &raw))
}

/// Whether the longitudinal profile of `us` (clamped into the ux bounds as it goes) keeps
/// the directly computed corridor open (to 1e-9 m) at every stage `0..=last`.
fn keeps_open(sc: &Scene, us: impl Fn(usize) -> f64, last: usize) -> bool {
    let p = &sc.p;
    let (mut x, mut v) = (sc.ego[0], sc.ego[2]);
    for k in 0..=last {
        let (lo, hi) = direct_boundaries(p, &sc.obs, &sc.lam, k, x);
        if lo > hi + 1e-9 {
            return false;
        }
        let u = us(k).clamp((-v / p.dt).max(p.ux_min), p.ux_max);
        x += v * p.dt + 0.5 * u * p.dt * p.dt;
        v += u * p.dt;
    }
    true
}

/// Dense sampling of the reachable profiles: constant controls, one switch between two
/// controls at any stage, and random three-piece profiles. The first that keeps the
/// corridor open through `last`, if any.
fn sampled_open_profile(sc: &Scene, last: usize, seed: u64) -> Option<String> {
    let (lo, hi) = (sc.p.ux_min, sc.p.ux_max);
    let grid = |i: usize, m: usize| lo + (hi - lo) * i as f64 / (m - 1) as f64;
    for i in 0..65 {
        let u = grid(i, 65);
        if keeps_open(sc, |_| u, last) {
            return Some(format!("constant ux {u}"));
        }
    }
    for i in 0..13 {
        for j in 0..13 {
            for s in 0..=last {
                let (a, b) = (grid(i, 13), grid(j, 13));
                if keeps_open(sc, |k| if k < s { a } else { b }, last) {
                    return Some(format!("ux {a} before stage {s}, {b} after"));
                }
            }
        }
    }
    let mut rng = Rng::xorshift64(seed | 1);
    let mut rnd = move || rng.uniform();
    for _ in 0..400 {
        let s1 = (rnd() * (last + 1) as f64) as usize;
        let s2 = s1 + (rnd() * (last + 1 - s1.min(last)) as f64) as usize;
        let (a, b, c) = (
            lo + (hi - lo) * rnd(),
            lo + (hi - lo) * rnd(),
            lo + (hi - lo) * rnd(),
        );
        if keeps_open(
            sc,
            |k| {
                if k < s1 {
                    a
                } else if k < s2 {
                    b
                } else {
                    c
                }
            },
            last,
        ) {
            return Some(format!("ux {a} / {b} / {c} switching at {s1}, {s2}"));
        }
    }
    None
}

fn decide(sc: &Scene, f: &mut Feasibility, corr: &mut Corridor) -> Verdict {
    corr.build_within_reach(&sc.p, &sc.obs, &sc.lam, &sc.ego);
    f.decide(&sc.p, corr, &sc.ego)
}

/// A plan of the scene, checked independently (dynamics, ux bounds, corridor).
fn check_plan(sc: &Scene, plan: &controller::solution::Plan, tol: f64) -> Result<(), String> {
    let n = plan.n;
    check_independent(
        &sc.p,
        &sc.obs,
        &sc.lam,
        &sc.ego,
        &plan.states[..=n],
        &plan.controls[..n],
        tol,
    )
}

/// The phase-1 controls of a feasible verdict.
fn phase1_controls(sc: &Scene, f: &Feasibility, corr: &Corridor) -> Result<Vec<[f64; 2]>, String> {
    let mut us = vec![[0.0; 2]; shm_types::MAX_HORIZON];
    let (p, e) = (&sc.p, &sc.ego);
    if !phase1_start(p, corr, e, f.profile(), f.profile_states(), &mut us, p.n) {
        return Err("phase1_start failed on a feasible verdict".into());
    }
    Ok(us)
}

/// The phase-1 trajectory of a feasible verdict, checked independently.
fn check_phase1(sc: &Scene, f: &Feasibility, corr: &Corridor) -> Result<(), String> {
    let p = &sc.p;
    let n = p.n;
    let us = phase1_controls(sc, f, corr)?;
    let mut xs = vec![sc.ego];
    for k in 0..n {
        xs.push(controller::ddp::dynamics(p.dt, &xs[k], &us[k]));
    }
    check_independent(p, &sc.obs, &sc.lam, &sc.ego, &xs, &us[..n], 1e-9)
}

/// The interior-point solver from the phase-1 start of a feasible verdict: it starts (the
/// start is strictly feasible after its interior clamp) and its plan is feasible by the
/// independent check.
fn check_interior_point(sc: &Scene, f: &Feasibility, corr: &Corridor) -> Result<(), String> {
    let p = &sc.p;
    let n = p.n;
    let us = phase1_controls(sc, f, corr)?;
    let mut ip = controller::ipddp::Ipddp::new();
    let mut plan = controller::solution::Plan::default();
    let r = ip.solve(
        p,
        corr,
        &sc.ego,
        &us[..n],
        &mut plan,
        &controller::mpc::NoClock,
        u64::MAX,
    );
    if !r.started {
        return Err("the interior-point start is not strictly feasible".into());
    }
    check_independent(
        p,
        &sc.obs,
        &sc.lam,
        &sc.ego,
        &plan.states[..=n],
        &plan.controls[..n],
        1e-9,
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    /// Infeasible: no densely sampled reachable profile keeps the corridor open up to the
    /// certificate's stage; check_lambda refuses the vector at that stage (or earlier,
    /// as through an obstacle). Feasible: the phase-1 trajectory is feasible (dynamics,
    /// ux bounds, corridor recomputed from docs/ocp.md) and check_lambda does not call the
    /// vector infeasible; the interior-point solver from that start returns a feasible
    /// plan ([`check_interior_point`]).
    #[test]
    fn certificates_and_phase1_hold(sc in scene_strategy(), seed in any::<u64>()) {
        let mut f = Feasibility::new();
        let mut corr = Corridor::new(&sc.p);
        let v = decide(&sc, &mut f, &mut corr);
        let lam_check = check_lambda(&sc.p, &sc.ego, &sc.obs, &sc.lam);
        match v {
            Verdict::Infeasible { stage, .. } => {
                let found = sampled_open_profile(&sc, stage, seed);
                prop_assert!(found.is_none(), "certificate at stage {stage}, but {:?} keeps it open: {sc:?}", found);
                // check_lambda's own test (`Feasibility::certify`) prunes its outer
                // approximation differently, so its first empty stage may differ from
                // `decide`'s; each must be a certificate: sampling finds no profile open
                // up to its stage either.
                match lam_check {
                    Err(LambdaIssue::Infeasible { stage: s, .. }) => {
                        let found = sampled_open_profile(&sc, s, seed);
                        prop_assert!(found.is_none(), "check_lambda's certificate at stage {s}, but {:?} keeps it open: {sc:?}", found);
                    }
                    Err(LambdaIssue::ThroughObstacle { .. }) => {}
                    other => prop_assert!(false, "check_lambda {other:?} against the certificate at stage {stage}"),
                }
            }
            Verdict::Feasible => {
                let r = check_phase1(&sc, &f, &corr);
                prop_assert!(r.is_ok(), "{:?}: {sc:?}", r);
                let r = check_interior_point(&sc, &f, &corr);
                prop_assert!(r.is_ok(), "interior point: {:?}: {sc:?}", r);
                prop_assert!(!matches!(lam_check, Err(LambdaIssue::Infeasible { .. })), "{lam_check:?}");
            }
            Verdict::Undecided => {}
        }
    }
}

/// The scenes of the property test exercise both verdicts, and feasible ones where the
/// constant-speed rollout crosses the corridor (the case the test exists for); prints the
/// counts. A module that calls everything infeasible, or everything feasible, fails here
/// or in the property test.
#[test]
fn random_scenes_give_both_verdicts() {
    let mut rng = Rng::xorshift64(0x9e37_79b9_7f4a_7c15);
    let mut rnd = move || rng.uniform();
    let mut f = Feasibility::new();
    let (mut inf, mut feas, mut feas_crossing, mut und) = (0, 0, 0, 0);
    for _ in 0..300 {
        let sc = random_scene(&mut rnd, 8, 41);
        let n = sc.p.n;
        let mut corr = Corridor::new(&sc.p);
        match decide(&sc, &mut f, &mut corr) {
            Verdict::Infeasible { .. } => inf += 1,
            Verdict::Feasible => {
                feas += 1;
                let v0 = sc.ego[2];
                if !keeps_open(&sc, |_| 0.0, n - 1) && v0 > 0.0 {
                    feas_crossing += 1;
                }
                check_phase1(&sc, &f, &corr).unwrap();
            }
            Verdict::Undecided => und += 1,
        }
    }
    println!(
        "300 scenes: infeasible {inf}, feasible {feas} ({feas_crossing} where constant speed crosses), undecided {und}"
    );
    assert!(
        inf > 0 && feas > 0 && feas_crossing > 0,
        "{inf} {feas} {feas_crossing}"
    );
}

/// A closed corridor that constant speed meets but braking avoids: two cars side by
/// side ahead (one per lane of a two-lane road, lambdas that leave no room beside both),
/// slower than the ego. Braking keeps behind them for the horizon: feasible, with a
/// profile that brakes; at a horizon long enough that braking to a stop cannot stay
/// behind a stopped pair, infeasible.
#[test]
fn braking_behind_a_blocking_pair_is_found_and_a_stopped_pair_close_ahead_is_not_passable() {
    let mut p = params(2, 48);
    p.n = 48;
    let ego = [0.0, 2.0, 20.0, 0.0];
    let pair = |x: f64, vx: f64| {
        vec![
            Obstacle {
                id: 1,
                x,
                y: 2.0,
                vx,
                vy: 0.0,
                ax: 0.0,
            },
            Obstacle {
                id: 2,
                x,
                y: 6.0,
                vx,
                vy: 0.0,
                ax: 0.0,
            },
        ]
    };
    let lam = [-1i8, 1];
    let mut f = Feasibility::new();
    let mut corr = Corridor::new(&p);
    let obs = pair(60.0, 10.0);
    corr.build_within_reach(&p, &obs, &lam, &ego);
    assert_eq!(f.decide(&p, &corr, &ego), Verdict::Feasible);
    assert!(f.profile().iter().any(|&u| u < -1.0), "{:?}", f.profile());
    let sc = Scene {
        p,
        ego,
        obs,
        lam: lam.to_vec(),
    };
    check_phase1(&sc, &f, &corr).unwrap();
    // A stopped pair 30 m ahead at 20 m/s: braking at 5 m/s^2 needs 40 m.
    let obs = pair(30.0 + p.d_rear, 0.0);
    corr.build_within_reach(&p, &obs, &lam, &ego);
    assert!(
        matches!(
            f.decide(&p, &corr, &ego),
            Verdict::Infeasible { axis: 1, .. }
        ),
        "{:?}",
        f.decide(&p, &corr, &ego)
    );
}

/// A case the property test found: the ego 1.9 m/s faster than a car ahead in the other
/// lane, passing above it, which the road does not allow (`y_i + c > y_hi`). Braking at
/// `ux_min` keeps the corridor open (the car pulls away), but the stage-1 piece is a
/// segment (the start point's image), and clipping it at the strip's end once dropped its
/// inside end, leaving the cut point alone: stage 2 came out empty and a false certificate
/// was issued.
#[test]
fn a_segment_piece_cut_by_a_strip_keeps_its_inside_end() {
    let p = params(2, 8);
    let ego: State = [0.0, 2.0, 26.222510945164142, 0.0];
    let obs = [Obstacle {
        id: 100,
        x: 8.385265497719375,
        y: 5.440985565193667,
        vx: 24.346536420516625,
        vy: 0.0,
        ax: 0.0,
    }];
    let sc = Scene {
        p,
        ego,
        obs: obs.to_vec(),
        lam: vec![-1],
    };
    assert!(
        keeps_open(&sc, |_| p.ux_min, p.n - 1),
        "precondition: braking keeps it open"
    );
    let mut corr = Corridor::new(&p);
    corr.build_within_reach(&p, &sc.obs, &sc.lam, &ego);
    let mut f = Feasibility::new();
    assert_eq!(f.decide(&p, &corr, &ego), Verdict::Feasible);
    assert_eq!(check_phase1(&sc, &f, &corr), Ok(()));
}

/// Whether the lateral controls `uy(k)` (clamped into the box) keep `y_{k+1}` within the
/// directly computed corridor (to 1e-9 m) at the profile's `x_k`, stages `0..=last`.
fn lateral_keeps_inside(
    sc: &Scene,
    xs: &[[f64; 2]],
    uy: impl Fn(usize) -> f64,
    last: usize,
) -> bool {
    let p = &sc.p;
    let (mut y, mut v) = (sc.ego[1], sc.ego[3]);
    for k in 0..=last {
        let (lo, hi) = direct_boundaries(p, &sc.obs, &sc.lam, k, xs[k][0]);
        let u = uy(k).clamp(p.uy_min, p.uy_max);
        y += v * p.dt + 0.5 * u * p.dt * p.dt;
        v += u * p.dt;
        if y < lo - 1e-9 || y > hi + 1e-9 {
            return false;
        }
    }
    true
}

/// With a `uy` box, along a feasible verdict's profile: `Feasibility::lateral`'s controls
/// pass the independent check and the box, and `phase1_start_with` starts from them; when
/// it finds no lateral path for the profile, no sampled lateral control sequence in the
/// box (constant, bang-bang with one or two switches at any stages) keeps the corridor
/// through the stage it names. Prints the counts; fails unless the box made the lateral
/// law's phase 1 fail somewhere and the exact sets rescued it.
#[test]
fn a_uy_box_gets_exact_lateral_paths_along_the_profile() {
    let mut rng = Rng::xorshift64(0x5851_f42d_4c95_7f2d);
    let mut rnd = move || rng.uniform();
    let mut f = Feasibility::new();
    let (mut lat_ok, mut rescued, mut lat_err, mut feasible) = (0, 0, 0, 0);
    for _ in 0..400 {
        let mut sc = random_scene(&mut rnd, 8, 41);
        let n = sc.p.n;
        let b = 0.5 + 5.5 * rnd();
        sc.p.uy_min = -b;
        sc.p.uy_max = b;
        sc.ego[3] = (rnd() - 0.5) * 2.0;
        let mut corr = Corridor::new(&sc.p);
        if decide(&sc, &mut f, &mut corr) != Verdict::Feasible {
            continue;
        }
        feasible += 1;
        let (p, e) = (&sc.p, &sc.ego);
        let xs = f.profile_states().to_vec();
        let mut us = vec![[0.0; 2]; shm_types::MAX_HORIZON];
        let law = phase1_start(p, &corr, e, f.profile(), &xs, &mut us, n);
        match f.lateral(p, &corr, e) {
            Ok(()) => {
                lat_ok += 1;
                let lc = f.lateral_controls().to_vec();
                assert_eq!(lc.len(), n);
                for (k, u) in lc.iter().enumerate() {
                    assert!(
                        u[1].abs() <= b + 1e-12,
                        "stage {k}: uy {} outside +-{b}",
                        u[1]
                    );
                }
                let mut st = vec![sc.ego];
                for k in 0..n {
                    st.push(controller::ddp::dynamics(p.dt, &st[k], &lc[k]));
                }
                check_independent(p, &sc.obs, &sc.lam, e, &st, &lc, 1e-9)
                    .unwrap_or_else(|m| panic!("{m}: {sc:?}"));
                assert!(phase1_start_with(
                    p,
                    &corr,
                    e,
                    f.profile(),
                    &xs,
                    &lc,
                    &mut us,
                    n
                ));
                if !law {
                    rescued += 1;
                }
            }
            Err(stage) => {
                lat_err += 1;
                assert!(stage < n);
                let grid = |i: usize| -b + 2.0 * b * i as f64 / 8.0;
                for i in 0..9 {
                    let u = grid(i);
                    assert!(
                        !lateral_keeps_inside(&sc, &xs, |_| u, stage),
                        "constant uy {u} keeps the corridor through stage {stage}: {sc:?}"
                    );
                }
                for s1 in 0..=stage {
                    for s2 in s1..=stage {
                        for (a, c) in [(b, -b), (-b, b)] {
                            let seq = |k: usize| {
                                if k < s1 {
                                    a
                                } else if k < s2 {
                                    c
                                } else {
                                    0.0
                                }
                            };
                            assert!(
                                !lateral_keeps_inside(&sc, &xs, seq, stage),
                                "uy {a} to {s1}, {c} to {s2}, 0 after keeps stage {stage}: {sc:?}"
                            );
                        }
                    }
                }
            }
        }
    }
    println!(
        "400 scenes with a uy box: {feasible} feasible profiles, lateral path {lat_ok} \
         ({rescued} where the lateral law's phase 1 crossed), none {lat_err}"
    );
    assert!(
        rescued > 0 && lat_ok > 0,
        "{feasible} {lat_ok} {rescued} {lat_err}"
    );
}

/// `Mpc` with a uy box: a cold step that the lateral law's phase 1 leaves infeasible is
/// solved with `lateral_phase1` from the exact lateral path, and every plan it reports
/// feasible passes the independent check and the box. Fails unless some scene is
/// rescued that way.
#[test]
fn lateral_phase1_rescues_boxed_cold_steps() {
    let mut rng = Rng::xorshift64(0x2545_f491_4f6c_dd1d);
    let mut rnd = move || rng.uniform();
    let (mut rescued, mut checked) = (0, 0);
    for _ in 0..100 {
        let mut sc = random_scene(&mut rnd, 16, 33);
        let b = 1.0 + 4.0 * rnd();
        sc.p.uy_min = -b;
        sc.p.uy_max = b;
        let step = |lateral: bool| {
            let mut mpc = controller::mpc::Mpc::new(&sc.p);
            mpc.lateral_phase1 = lateral;
            let (_, info) = mpc.step(&sc.ego, &sc.obs, &sc.lam, 0.0, &controller::mpc::NoClock);
            (info.status, Box::new(*mpc.plan()))
        };
        let (off, _) = step(false);
        let (on, plan) = step(true);
        if matches!(on, controller::solution::SolveStatus::Infeasible { .. }) {
            continue;
        }
        checked += 1;
        let k = plan.n;
        check_plan(&sc, &plan, 1e-6).unwrap_or_else(|e| panic!("{on:?}: {e}: {sc:?}"));
        for u in &plan.controls[..k] {
            assert!(u[1].abs() <= b + 1e-9, "uy {} outside +-{b}", u[1]);
        }
        if matches!(off, controller::solution::SolveStatus::Infeasible { .. }) {
            rescued += 1;
        }
    }
    println!(
        "100 boxed cold steps: {checked} with a plan, {rescued} of them infeasible without lateral_phase1"
    );
    assert!(rescued > 0 && checked > 0, "{checked} {rescued}");
}

/// Warm MPC steps (`Mpc::certify_warm`, the default): over closed-loop drives in random
/// scenes (random lambdas, so that corridors close ahead of the plan), every warm step
/// reported infeasible carries a certificate that dense sampling of the reachable profiles
/// confirms (none keeps the corridor open up to its stage), and every warm step solved
/// again from the phase-1 start (its crossed solve had no certificate) returns a plan
/// that the independent check finds feasible. The drives exercise both paths; prints the
/// counts.
#[test]
fn warm_steps_report_infeasible_only_with_a_certificate() {
    let mut rng = Rng::xorshift64(0x5eed_cafe_f00d_0001);
    let mut rnd = move || rng.uniform();
    let (mut warm, mut certified, mut rescued) = (0u32, 0u32, 0u32);
    let dt_cmd = 0.05;
    for scene_i in 0..48 {
        let mut sc = random_scene(&mut rnd, 16, 17);
        sc.p.max_iterations = 50;
        let mut mpc = controller::mpc::Mpc::new(&sc.p);
        assert!(mpc.certify_warm, "the default certifies warm steps");
        // At this step every car changes speed (half of them stop dead, the others take
        // x0.2 to x1.6): what the constant-velocity prediction did not see can close the
        // corridor for every reachable profile.
        let change = 2 + (rnd() * 10.0) as usize;
        let factors: Vec<f64> = sc
            .obs
            .iter()
            .map(|_| if rnd() < 0.5 { 0.0 } else { 0.2 + 1.4 * rnd() })
            .collect();
        for step_i in 0..20 {
            if step_i == change {
                for (o, f) in sc.obs.iter_mut().zip(&factors) {
                    o.vx *= f;
                }
            }
            let elapsed = if step_i == 0 { 0.0 } else { dt_cmd };
            let (u, info) = mpc.step(
                &sc.ego,
                &sc.obs,
                &sc.lam,
                elapsed,
                &controller::mpc::NoClock,
            );
            let infeasible = matches!(
                info.status,
                controller::solution::SolveStatus::Infeasible { .. }
            );
            if step_i > 0 {
                warm += 1;
                if let controller::solution::SolveStatus::Infeasible { stage, .. } = info.status {
                    assert!(
                        matches!(mpc.verdict(), Some(Verdict::Infeasible { .. })),
                        "warm step {step_i} of scene {scene_i} reported infeasible without a \
                         certificate: {:?}, {info:?}: {sc:?}",
                        mpc.verdict()
                    );
                    certified += 1;
                    let found = sampled_open_profile(&sc, stage, scene_i as u64 + 1);
                    assert!(
                        found.is_none(),
                        "warm step {step_i} of scene {scene_i} reported infeasible at stage \
                         {stage}, but {found:?} keeps the corridor open: {sc:?}"
                    );
                } else if mpc.used_phase1() {
                    rescued += 1;
                    check_plan(&sc, mpc.plan(), 1e-9).unwrap_or_else(|e| {
                        panic!("phase-1 warm step {step_i} of scene {scene_i}: {e}: {sc:?}")
                    });
                }
            }
            if infeasible {
                // What the daemon's minimum-risk manoeuvre would leave: start over.
                break;
            }
            sc.ego = controller::ddp::dynamics(dt_cmd, &sc.ego, &u);
            for o in sc.obs.iter_mut() {
                o.x += o.vx * dt_cmd;
            }
        }
    }
    println!(
        "{warm} warm steps: {certified} infeasible with a certificate, {rescued} solved again from the phase-1 start"
    );
    assert!(
        certified > 0 && rescued > 0,
        "the drives must reach both paths: {certified} certified, {rescued} rescued"
    );
}
