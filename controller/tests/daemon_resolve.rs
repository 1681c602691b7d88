//! The daemon path "the LLM's vector passes `check_lambda`, the solver then finds its
//! corridor infeasible, so the rules' vector is solved instead" (`supervisor`, step 7 in
//! docs/controller.md).
//!
//! How a vector that passes the check can be infeasible for the solver: `check_lambda`
//! judges it over every speed profile within the `ux` bounds, with the obstacles as
//! measured, and with no lateral limits (the shipped configs) the `uy` bounds only ask for
//! the corridor to have width. What differs is
//! - the one-step lag compensation: the solver sees the obstacles one stage further on;
//! - the physical lateral limits `ego.uy_min` / `ego.uy_max`: a lateral move the ego
//!   cannot make in time from its lateral velocity is infeasible for every control
//!   sequence, which the tests show independently of the solver (reachable sets) before
//!   asserting what the daemon does; the check does not decide it (`docs/feasibility.md`).
//!
//! Two scenes with the shipped config that used to reach the path through a false
//! `infeasible` (the lag-compensated corridor met at the horizon's end, a warm start that
//! accelerates into a car the constant-speed reference never meets) are now solved with
//! the LLM's vector: the solve that ends crossed is followed by the feasibility test and a
//! solve from its phase-1 start.

use controller::config::Config;
use controller::corridor::Corridor;
use controller::lambda::{check_lambda, rules_lambda};
use controller::mpc::{Mpc, NoClock, SolveInfo, SolveStatus};
use controller::supervisor::{Controller, lag_compensate};
use controller::{Control, Obstacle, Params, State};
use shm_types::*;

mod daemon_common;
use daemon_common::{frame, used};

const NOW: u64 = 1_000_000_000_000;
const MS: u64 = 1_000_000;

/// Full-scale 3 lanes with the physical lateral limits of `configs/full_scale.toml`'s
/// commented example (+-4 m/s^2).
fn cfg() -> Config {
    let mut c = Config::default();
    c.ego.uy_min = Some(-4.0);
    c.ego.uy_max = Some(4.0);
    c.validate().unwrap();
    c
}

fn llm_advice(heartbeat_ns: u64, entries: &[(u32, i8)]) -> LambdaAdvice {
    let mut a = LambdaAdvice {
        seq: 9,
        source: ADVICE_LLM,
        heartbeat_ns,
        decided_ns: heartbeat_ns,
        n: entries.len() as u32,
        ..LambdaAdvice::default()
    };
    for (e, &(id, l)) in a.entries.iter_mut().zip(entries) {
        *e = LambdaEntry {
            obstacle_id: id,
            lambda: l as i32,
        };
    }
    a
}

fn step(
    c: &mut Controller,
    f: &TrafficFrame,
    a: Option<&LambdaAdvice>,
    now: u64,
) -> ControlCommand {
    let mut out = ControlCommand::default();
    c.step(Some(f), a, now, &NoClock, &mut out);
    out
}

fn obstacles(scene: &[(u32, State)]) -> Vec<Obstacle> {
    scene
        .iter()
        .map(|&(id, s)| Obstacle {
            id,
            x: s[0],
            y: s[1],
            vx: s[2],
            vy: s[3],
            ax: 0.0,
        })
        .collect()
}

/// A cold solve of `lambdas` as the daemon does it: fresh MPC, lag-compensated obstacles.
fn cold_solve(
    p: &Params,
    ego: &State,
    obs: &[Obstacle],
    lambdas: &[i8],
) -> (Control, SolveInfo, Mpc) {
    let mut shifted = vec![Obstacle::default(); obs.len()];
    lag_compensate(p, ego, obs, &mut shifted);
    let mut mpc = Mpc::new(p);
    let (u, info) = mpc.step(ego, &shifted, lambdas, 0.0, &NoClock);
    (u, info, mpc)
}

/// A stage k at which the corridor of `lambdas` (lag-compensated, as the solver sees it)
/// leaves no room for ANY control sequence within the contract's `ux` bounds and
/// `[uy_min, uy_max]`: at every x the ego can reach at stage k, the lower boundary lies
/// above the highest `y_{k+1}` it can reach, or the upper one below the lowest. Independent
/// of the solver: reachable sets of the double integrator, boundaries from
/// `Corridor::lateral` on a 1 cm grid (their slope is at most amplitude * slope / 4 =
/// 2.6 m per m here, so the grid's error is below 1.3 cm; the margin asked for is 5 cm).
fn structurally_infeasible_stage(
    p: &Params,
    ego: &State,
    obs: &[Obstacle],
    lambdas: &[i8],
) -> Option<usize> {
    let mut shifted = vec![Obstacle::default(); obs.len()];
    lag_compensate(p, ego, obs, &mut shifted);
    let mut corr = Corridor::new(p);
    corr.build(p, &shifted, lambdas);
    let t = p.dt;
    let (mut x_lo, mut v_lo) = (ego[0], ego[2]);
    let (mut x_hi, mut v_hi) = (ego[0], ego[2]);
    for k in 0..p.n {
        let tn = (k + 1) as f64 * t;
        let y_max = ego[1] + ego[3] * tn + 0.5 * p.uy_max * tn * tn;
        let y_min = ego[1] + ego[3] * tn + 0.5 * p.uy_min * tn * tn;
        let cells = ((x_hi - x_lo) / 0.01).ceil().max(1.0) as usize;
        let blocked = (0..=cells).all(|i| {
            let x = x_lo + (x_hi - x_lo) * i as f64 / cells as f64;
            let l = corr.lateral(k, x);
            l.lower > y_max + 0.05 || l.upper < y_min - 0.05
        });
        if blocked {
            return Some(k);
        }
        // Least x: the lower ux bound max(-vx/T, ux_min) every step; largest: ux_max.
        let u_lo = (-v_lo / t).max(p.ux_min);
        x_lo += v_lo * t + 0.5 * u_lo * t * t;
        v_lo += u_lo * t;
        x_hi += v_hi * t + 0.5 * p.ux_max * t * t;
        v_hi += p.ux_max * t;
    }
    None
}

/// The daemon's first cycle with the LLM's `llm` (whose cold solve gave `llm_info`,
/// infeasible) on `scene`: the rules' vector is solved instead and its plan commanded.
/// Returns the command.
fn assert_resolved_by_rules(
    c: &Config,
    ego: &State,
    scene: &[(u32, State)],
    rules: &[i8],
    llm: &[i8],
    llm_info: &SolveInfo,
) -> ControlCommand {
    let p = Params::from_config(c);
    let obs = obstacles(scene);
    assert_ne!(rules, llm);
    let (u_rules, rules_info, rules_mpc) = cold_solve(&p, ego, &obs, rules);
    assert!(
        !matches!(rules_info.status, SolveStatus::Infeasible { .. }),
        "the rules' corridor must be solvable: {rules_info:?}"
    );

    // The daemon's step (fresh advice, 20 ms old).
    let mut ctl = Controller::from_config(c);
    let f = frame(NOW, *ego, scene);
    let entries: Vec<(u32, i8)> = scene.iter().zip(llm).map(|(s, &l)| (s.0, l)).collect();
    let a = llm_advice(NOW - 20 * MS, &entries);
    let cmd = step(&mut ctl, &f, Some(&a), NOW);

    // Rules' vector, every entry marked as replacing an infeasible choice; normal control.
    let expected: Vec<_> = scene
        .iter()
        .zip(rules)
        .map(|(s, &l)| (s.0, l as i32, LAMBDA_SRC_RULES, LREASON_INFEASIBLE))
        .collect();
    assert_eq!(used(&cmd), expected);
    assert_eq!(
        (cmd.mode, cmd.reason),
        (MODE_NORMAL, CMD_REASON_OK),
        "{cmd:?}"
    );
    assert_eq!(cmd.solve_status, rules_info.status.code());
    assert_ne!(cmd.solve_status, SOLVE_INFEASIBLE);
    assert_eq!(cmd.infeasible_stage, 0);
    // The command is the rules' cold solve, bit for bit (same inputs, same solver), and
    // the reported work is both solves.
    assert_eq!([cmd.ux, cmd.uy], u_rules);
    assert_eq!(cmd.cost, rules_info.cost);
    assert_eq!(cmd.iterations, llm_info.iterations + rules_info.iterations);
    let plan = rules_mpc.plan();
    assert_eq!(cmd.horizon as usize, plan.n);
    assert_eq!(&cmd.plan_states[..=plan.n], &plan.states[..=plan.n]);
    assert_eq!(&cmd.plan_controls[..plan.n], &plan.controls[..plan.n]);
    // No infeasible command: every stage of the plan sent is within its bounds (which
    // include the physical lateral limits when configured).
    for (k, (u, b)) in plan
        .controls
        .iter()
        .zip(&plan.bounds)
        .take(plan.n)
        .enumerate()
    {
        assert!(b[0] <= b[1] && b[2] <= b[3], "stage {k} crossed: {b:?}");
        assert!(
            u[0] >= b[0] - 1e-9 && u[0] <= b[1] + 1e-9,
            "stage {k}: {u:?} {b:?}"
        );
        assert!(
            u[1] >= b[2] - 1e-9 && u[1] <= b[3] + 1e-9,
            "stage {k}: {u:?} {b:?}"
        );
        assert!(u[1] >= p.uy_min - 1e-9 && u[1] <= p.uy_max + 1e-9);
    }

    let n = ctl.counters();
    assert_eq!(
        (
            n.lambda_llm,
            n.llm_resolved_by_rules,
            n.normal,
            n.infeasible,
            n.minimum_risk
        ),
        (1, 1, 1, 0, 0)
    );
    cmd
}

/// Ego in the middle lane halfway into a lane change to the right (vy = -2 m/s); a slow car
/// 20 m ahead in the middle lane, 0.2 m left of its centre. The rules pass it below
/// (+1, the side the ego is already moving to, which leaves the wider corridor); the LLM
/// says above (-1). Along the reference rollout both leave a corridor (check passes), but
/// with |uy| <= 4 m/s^2 the ego cannot turn its lateral velocity round and gain the 2.5 m
/// to the left before it is beside the car, however it brakes.
const EGO: State = [0.0, 6.0, 20.0, -2.0];
const CAR: (u32, State) = (1, [20.0, 6.2, 5.0, 0.0]);

#[test]
fn llm_vector_that_passes_the_check_but_is_infeasible_is_resolved_with_the_rules() {
    let c = cfg();
    let p = Params::from_config(&c);
    let scene = [CAR];
    let obs = obstacles(&scene);
    let mut rules = [0i8];
    rules_lambda(&p, &EGO, &obs, &mut rules);
    let llm = [-rules[0]];

    // Preconditions: the scene exercises the path.
    assert_eq!(rules, [1], "the rules should pass the car below");
    assert_eq!(
        check_lambda(&p, &EGO, &obs, &llm),
        Ok(()),
        "the LLM's vector must pass check_lambda"
    );
    let k_bad = structurally_infeasible_stage(&p, &EGO, &obs, &llm);
    assert!(
        k_bad.is_some(),
        "the LLM's corridor must be infeasible for every control"
    );
    assert_eq!(structurally_infeasible_stage(&p, &EGO, &obs, &rules), None);
    let (u_llm, llm_info, _) = cold_solve(&p, &EGO, &obs, &llm);
    assert!(
        matches!(llm_info.status, SolveStatus::Infeasible { .. }),
        "the solver must report the LLM's corridor infeasible: {llm_info:?} (structurally blocked at stage {k_bad:?})"
    );
    let cmd = assert_resolved_by_rules(&c, &EGO, &scene, &rules, &llm, &llm_info);
    assert_ne!([cmd.ux, cmd.uy], u_llm);
}

/// With the shipped configuration (no lateral limits) the one-step lag compensation used
/// to reach this path with a false `infeasible`: the LLM says "pass above" a slow car in
/// the top lane, a side the road does not have (`y_i + c > y_hi`: no room wherever the
/// car's pulse is high). At constant speed the ego meets the car's window only at stage N,
/// and the solver, which sees the obstacles one stage further on (`lag_compensate`),
/// meets it at stage N-1 along its zero-control start. A feasible plan exists (gentle
/// braking keeps the ego out of the window, shown below), and the feasibility test over
/// every speed profile finds it: the solve ends on a plan within every bound. The solve
/// again with the corridor edges finds it too (the braking needed is spread over the
/// stages before the closed one: `docs/core.md`, step 5), so the plan is one kept open
/// only by the edges, and the daemon solves the rules' vector as well and uses its plan
/// (as for every vector whose plan waits behind a closed stretch: `Controller::solve`),
/// in normal mode. (Replaces the test that asserted the resolve by the rules after that
/// false `infeasible`; the uy-limited tests above still reach the path.)
#[test]
fn shipped_config_a_side_without_room_met_at_the_horizon_end_is_not_called_infeasible() {
    let c = Config::default();
    let p = Params::from_config(&c);
    assert!(p.uy_min == f64::NEG_INFINITY && p.uy_max == f64::INFINITY && p.n_lanes == 3);
    let ego: State = [0.0, 6.0, 20.0, 0.0];
    // 186 m ahead at 5 m/s: closing 15 m/s, 3.75 m per stage.
    let scene = [(1, [186.0, 10.0, 5.0, 0.0])];
    let obs = obstacles(&scene);
    let mut rules = [0i8];
    rules_lambda(&p, &ego, &obs, &mut rules);
    let llm = [-1i8];

    // Preconditions: the scene is the one described above.
    assert_eq!(rules, [1], "the rules should pass the car below");
    assert!(
        obs[0].y + p.clearance > p.y_hi(),
        "passing above must have no room"
    );
    assert_eq!(
        check_lambda(&p, &ego, &obs, &llm),
        Ok(()),
        "the LLM's vector must pass check_lambda"
    );
    let n = p.n;
    let width = |corr: &Corridor, k: usize| {
        let l = corr.lateral(k, ego[0] + ego[2] * k as f64 * p.dt);
        l.upper - l.lower
    };
    let mut plain = Corridor::new(&p);
    plain.build(&p, &obs, &llm);
    let mut shifted_obs = vec![Obstacle::default(); 1];
    lag_compensate(&p, &ego, &obs, &mut shifted_obs);
    let mut shifted = Corridor::new(&p);
    shifted.build(&p, &shifted_obs, &llm);
    assert!(width(&plain, n - 1) > 0.0 && width(&plain, n) < 0.0);
    assert!(width(&shifted, n - 1) < 0.0);
    // A feasible plan: constant braking at 0.1 m/s^2, no lateral control, every stage
    // within the solver's (lag-compensated) bounds.
    let mut s = ego;
    for k in 0..n {
        let b = shifted.bounds(k, &s);
        let u = [-0.1, 0.0];
        assert!(
            b.lo[0] <= u[0] && u[0] <= b.hi[0] && b.lo[1] <= u[1] && u[1] <= b.hi[1],
            "stage {k}: {b:?}"
        );
        s = controller::ddp::dynamics(p.dt, &s, &u);
    }

    let (_, llm_info, mpc) = cold_solve(&p, &ego, &obs, &llm);
    assert!(
        !matches!(llm_info.status, SolveStatus::Infeasible { .. }),
        "{llm_info:?}"
    );
    assert!(mpc.solver().stats().edge_retry && !mpc.used_phase1());
    let plan = mpc.plan();
    for k in 0..plan.n {
        let b = shifted.bounds(k, &plan.states[k]);
        let u = plan.controls[k];
        let tol = 1e-9 * (1.0 + b.hi[1].abs().max(b.lo[1].abs()));
        assert!(
            b.lo[0] - 1e-12 <= u[0]
                && u[0] <= b.hi[0] + 1e-12
                && b.lo[1] - tol <= u[1]
                && u[1] <= b.hi[1] + tol,
            "stage {k}: {u:?} outside {b:?}"
        );
        assert_eq!(
            plan.states[k + 1],
            controller::ddp::dynamics(p.dt, &plan.states[k], &u)
        );
    }

    let mut ctl = Controller::from_config(&c);
    let a = llm_advice(NOW - 20 * MS, &[(1, -1)]);
    let cmd = step(&mut ctl, &frame(NOW, ego, &scene), Some(&a), NOW);
    let cn = ctl.counters();
    assert_eq!((cn.lambda_llm, cn.llm_resolved_by_rules), (1, 1));
    assert_eq!(
        used(&cmd),
        vec![(1, 1, LAMBDA_SRC_RULES, LREASON_INFEASIBLE)]
    );
    assert_eq!((cmd.mode, cmd.reason), (MODE_NORMAL, CMD_REASON_OK));
}

/// With the shipped configuration the path is also reached through the warm start, and
/// commonly: the controller's plan accelerates towards the desired speed, so it meets cars
/// that the constant-speed reference of `check_lambda` never reaches within the horizon.
/// Two lanes; the ego in lane 0 at 20 m/s (desired 25), a car in lane 1 40 m ahead at
/// 21 m/s. After 20 cycles under the rules (+1, pass below: the ego stays in its lane) the
/// LLM advises passing above the car (-1), which the road does not allow (`y_i + c >
/// y_hi`). At the ego's current speed the car stays ahead, so the check passes; warm
/// started from the accelerating plan the solver ends `Infeasible`, though a cold solve of
/// the same vector from the same state is not (it stays behind the car). By default
/// (`Mpc::certify_warm`) the warm step's crossed solve has no certificate (a profile stays
/// behind the car), so it is solved again from the phase-1 start and the LLM's vector is
/// kept, as with `Mpc::phase1_warm` (the full test) and `Mpc::cold_retry`; without the
/// certificate test the crossed solve is reported infeasible and the rules' vector gets
/// its cold solve.
#[test]
fn shipped_config_a_warm_start_that_reaches_a_car_the_check_never_meets_is_kept_with_warm_phase1() {
    let mut c = Config::default();
    c.road.n_lanes = 2;
    c.validate().unwrap();
    let p = Params::from_config(&c);
    assert!(p.uy_max == f64::INFINITY);
    let mut e: State = [0.0, 2.0, 20.0, 0.0];
    let mut car: State = [40.0, 6.0, 21.0, 0.0];
    let mut ctl = Controller::from_config(&c);
    let mut ctl_off = Controller::from_config(&c);
    let mut ctl_retry = Controller::from_config(&c);
    let mut ctl_p1 = Controller::from_config(&c);
    ctl_p1.mpc_mut().phase1_warm = true;
    ctl_retry.mpc_mut().cold_retry = true;
    ctl_off.mpc_mut().certify_warm = false;
    assert!(
        ctl.mpc_mut().certify_warm,
        "the default certifies warm steps"
    );
    let mut now = NOW;
    for cycle in 0..20 {
        let cmd = step(&mut ctl, &frame(now, e, &[(1, car)]), None, now);
        let cmd_off = step(&mut ctl_off, &frame(now, e, &[(1, car)]), None, now);
        let cmd_retry = step(&mut ctl_retry, &frame(now, e, &[(1, car)]), None, now);
        let cmd_p1 = step(&mut ctl_p1, &frame(now, e, &[(1, car)]), None, now);
        assert_eq!((cmd_p1.ux, cmd_p1.uy), (cmd.ux, cmd.uy), "cycle {cycle}");
        assert_eq!(
            (cmd_retry.ux, cmd_retry.uy),
            (cmd.ux, cmd.uy),
            "cycle {cycle}"
        );
        assert_eq!((cmd_off.ux, cmd_off.uy), (cmd.ux, cmd.uy), "cycle {cycle}");
        assert_eq!(
            (cmd.mode, cmd.lambda[0].lambda),
            (MODE_NORMAL, 1),
            "cycle {cycle}"
        );
        let dt = 0.01;
        e = controller::ddp::dynamics(dt, &e, &[cmd.ux, cmd.uy]);
        car[0] += car[2] * dt;
        now += 10 * MS;
    }
    let scene = [(1, car)];
    let obs = obstacles(&scene);
    let (rules, llm) = ([1i8], [-1i8]);

    // Preconditions.
    let mut r = [0i8];
    rules_lambda(&p, &e, &obs, &mut r);
    assert_eq!(r, rules);
    assert!(
        obs[0].y + p.clearance > p.y_hi(),
        "passing above must have no room"
    );
    assert!(
        e[2] < car[2],
        "at its current speed the ego must stay behind the car"
    );
    assert_eq!(check_lambda(&p, &e, &obs, &llm), Ok(()));
    let (_, cold_llm, _) = cold_solve(&p, &e, &obs, &llm);
    assert!(
        !matches!(cold_llm.status, SolveStatus::Infeasible { .. }),
        "precondition: a cold solve of the LLM's vector is not infeasible here: {cold_llm:?}"
    );
    let (u_rules, rules_info, rules_mpc) = cold_solve(&p, &e, &obs, &rules);
    assert!(!matches!(rules_info.status, SolveStatus::Infeasible { .. }));

    let _ = (u_rules, rules_mpc);
    let a = llm_advice(now - 20 * MS, &[(1, -1)]);
    let cmd = step(&mut ctl, &frame(now, e, &scene), Some(&a), now);
    let n = ctl.counters();
    // The warm start (the accelerating plan) crosses the LLM's corridor; the solve from it
    // ends crossed, no certificate exists (the profile that stays behind the car) and the
    // solve from the phase-1 start keeps the LLM's vector.
    assert_eq!((n.lambda_llm, n.llm_resolved_by_rules), (1, 0));
    assert_eq!(used(&cmd), vec![(1, -1, LAMBDA_SRC_LLM, LREASON_USED)]);
    assert_eq!((cmd.mode, cmd.reason), (MODE_NORMAL, CMD_REASON_OK));
    assert!(cmd.solve_status != SOLVE_INFEASIBLE);
    assert_eq!((n.infeasible, n.minimum_risk), (0, 0));
    assert!(
        ctl.mpc_mut().used_phase1(),
        "the plan comes from the phase-1 start"
    );
    // The full test on every crossed warm step (`phase1_warm`) does the same.
    let cmd = step(&mut ctl_p1, &frame(now, e, &scene), Some(&a), now);
    let n = ctl_p1.counters();
    assert_eq!((n.lambda_llm, n.llm_resolved_by_rules), (1, 0));
    assert_eq!(used(&cmd), vec![(1, -1, LAMBDA_SRC_LLM, LREASON_USED)]);
    assert!(cmd.solve_status != SOLVE_INFEASIBLE);
    // With `cold_retry` the crossed warm step is solved again cold (it stays behind the
    // car): the LLM's vector is kept too.
    let cmd = step(&mut ctl_retry, &frame(now, e, &scene), Some(&a), now);
    let n = ctl_retry.counters();
    assert_eq!((n.lambda_llm, n.llm_resolved_by_rules), (1, 0));
    assert_eq!(used(&cmd), vec![(1, -1, LAMBDA_SRC_LLM, LREASON_USED)]);
    assert!(cmd.solve_status != SOLVE_INFEASIBLE);
    assert_eq!((n.infeasible, n.minimum_risk), (0, 0));
    // Without the certificate test: the warm step's crossed solve counts as infeasible and
    // the rules' vector is solved cold instead.
    let cmd = step(&mut ctl_off, &frame(now, e, &scene), Some(&a), now);
    let n = ctl_off.counters();
    assert_eq!((n.lambda_llm, n.llm_resolved_by_rules), (1, 1));
    assert_eq!(used(&cmd)[0].2, LAMBDA_SRC_RULES);
    assert_eq!(cmd.mode, MODE_NORMAL);
}

/// When the rules' vector is infeasible too, the re-solve does not rescue the cycle: the
/// minimum-risk manoeuvre is commanded, never a control of either crossed corridor.
#[test]
fn when_the_rules_vector_is_infeasible_too_the_minimum_risk_manoeuvre_is_commanded() {
    let c = cfg();
    let p = Params::from_config(&c);
    // The same car only 10 m ahead, the ego in its lane with no lateral speed: neither side
    // can be reached in time (check_lambda still passes: no longitudinal overlap yet, and
    // the corridor has width on both sides along the reference rollout).
    let ego: State = [0.0, 6.0, 20.0, 0.0];
    let scene = [(1, [10.0, 6.2, 5.0, 0.0])];
    let obs = obstacles(&scene);
    let mut rules = [0i8];
    rules_lambda(&p, &ego, &obs, &mut rules);
    let llm = [-rules[0]];
    assert_eq!(check_lambda(&p, &ego, &obs, &llm), Ok(()));
    assert!(structurally_infeasible_stage(&p, &ego, &obs, &llm).is_some());
    assert!(structurally_infeasible_stage(&p, &ego, &obs, &rules).is_some());
    let (_, llm_info, _) = cold_solve(&p, &ego, &obs, &llm);
    let (_, rules_info, _) = cold_solve(&p, &ego, &obs, &rules);
    assert!(
        matches!(llm_info.status, SolveStatus::Infeasible { .. }),
        "{llm_info:?}"
    );
    let SolveStatus::Infeasible { stage, .. } = rules_info.status else {
        panic!("the rules' corridor must be infeasible too: {rules_info:?}");
    };

    let mut ctl = Controller::from_config(&c);
    let a = llm_advice(NOW, &[(1, llm[0])]);
    let cmd = step(&mut ctl, &frame(NOW, ego, &scene), Some(&a), NOW);
    assert_eq!(
        used(&cmd),
        vec![(1, rules[0] as i32, LAMBDA_SRC_RULES, LREASON_INFEASIBLE)]
    );
    assert_eq!(
        (cmd.mode, cmd.reason),
        (MODE_MINIMUM_RISK, CMD_REASON_INFEASIBLE)
    );
    assert_eq!(cmd.solve_status, SOLVE_INFEASIBLE);
    assert_eq!(cmd.infeasible_stage as usize, stage);
    assert_eq!(cmd.iterations, llm_info.iterations + rules_info.iterations);
    // The manoeuvre: brake at the limit (the car 10 m ahead, closing at 15 m/s, is nearer
    // than a stop at the configured deceleration: `lead_decel`), and since braking cannot
    // stop behind it, evade to a free adjacent lane (`mrm_target`; both are free and 4 m
    // away, the lower one comes first) at the physical lateral limit (4 m/s^2 here, below
    // the comfort cap of 5).
    assert!(c.controller.minimum_risk_decel < -p.ux_min);
    assert_eq!(cmd.ux, p.ux_min);
    assert_eq!(cmd.uy, p.uy_min, "towards y = 2 at the limit");
    let last = cmd.plan_states[cmd.horizon as usize];
    assert!((last[1] - 2.0).abs() < 1e-3, "{last:?}");
    let n = ctl.counters();
    assert_eq!(
        (
            n.lambda_llm,
            n.llm_resolved_by_rules,
            n.infeasible,
            n.minimum_risk
        ),
        (1, 1, 1, 1)
    );
}

/// Closed loop: the LLM keeps advising to pass above. Until the ego is past the car's
/// centre, every cycle either re-solves with the rules (the LLM's vector passes the check,
/// its corridor is infeasible) or refuses the advice outright (the ego beside the car on
/// the other side); the LLM's vector is used only once the car is behind. The commands are
/// always normal, feasible and within the physical limits, and the ego passes the car
/// without touching its footprint.
#[test]
fn closed_loop_with_a_persistently_infeasible_llm_vector_passes_the_car() {
    let c = cfg();
    let p = Params::from_config(&c);
    let mut ctl = Controller::from_config(&c);
    let mut e = EGO;
    let mut car = CAR.1;
    let mut min_clear = f64::INFINITY;
    let (mut resolved, mut refused, mut used_llm) = (0u64, 0u64, 0u64);
    for cycle in 0..300u64 {
        let now = NOW + cycle * 10 * MS;
        let a = llm_advice(now - 20 * MS, &[(1, -1)]);
        let cmd = step(&mut ctl, &frame(now, e, &[(1, car)]), Some(&a), now);
        assert_eq!(cmd.mode, MODE_NORMAL, "cycle {cycle}: {cmd:?}");
        assert_ne!(cmd.solve_status, SOLVE_INFEASIBLE, "cycle {cycle}");
        assert!(
            cmd.uy >= p.uy_min - 1e-9 && cmd.uy <= p.uy_max + 1e-9,
            "cycle {cycle}"
        );
        let l = cmd.lambda[0];
        match (l.source, l.reason) {
            (LAMBDA_SRC_RULES, LREASON_INFEASIBLE) => resolved += 1,
            (LAMBDA_SRC_RULES, LREASON_UNSAFE) => refused += 1,
            // Passing above is fine once the car is behind the ego's front: then the
            // solver finds the LLM's corridor feasible and uses it.
            (LAMBDA_SRC_LLM, LREASON_USED) if e[0] > car[0] => used_llm += 1,
            other => panic!("cycle {cycle}: ego {e:?}, car {car:?}: {other:?}"),
        }
        // The ego follows the command for the period (1 ms substeps; never reverses).
        for _ in 0..10 {
            let dt = 0.001;
            let ux = if e[2] <= 0.0 && cmd.ux < 0.0 {
                0.0
            } else {
                cmd.ux
            };
            e = [
                e[0] + e[2] * dt + 0.5 * ux * dt * dt,
                e[1] + e[3] * dt + 0.5 * cmd.uy * dt * dt,
                (e[2] + ux * dt).max(0.0),
                e[3] + cmd.uy * dt,
            ];
            car[0] += car[2] * dt;
            let cx = (car[0] - e[0]).abs() - (p.ego_length + p.obstacle_length) / 2.0;
            let cy = (car[1] - e[1]).abs() - (p.ego_width + p.obstacle_width) / 2.0;
            min_clear = min_clear.min(cx.max(cy));
        }
    }
    assert!(
        e[0] > car[0] + p.ego_length,
        "the ego did not pass the car: {e:?} {car:?}"
    );
    assert!(min_clear > 0.0, "footprint overlap of {:.3} m", -min_clear);
    assert_eq!(ctl.counters().llm_resolved_by_rules, resolved);
    assert!(resolved >= 1, "no cycle took the re-solve path");
    println!(
        "re-solved with the rules in {resolved} cycles, advice refused in {refused}, used in {used_llm} (car behind)"
    );
}
