//! The reference set: 60 problems of the contract (2-4 lanes, 0-9 obstacles, N = 24..48,
//! static-rule lambda) with IPOPT's answers (CasADi 3.8.2, tol 1e-9, multiple shooting,
//! started from the zero-control rollout), in `tests/data/reference/{scenarios,ref}`.
//!
//! Every problem is solved cold as `corra solve --no-budget` solves it (`Mpc::step` with no
//! previous plan and no clock), and the result is checked:
//! - the status: converged, or one of [`KNOWN_CAPPED`] at the iteration cap; never
//!   `infeasible` where IPOPT returned a feasible plan (and not for `l2_o9_N40` either,
//!   which IPOPT could not solve: the feasibility test finds a profile for it);
//! - the plan's feasibility, by code independent of the solver's bounds code
//!   (`core_common::check_independent`: dynamics, ux bounds, corridor from `docs/ocp.md`);
//! - its cost at most IPOPT's `* (1 + 1e-6)`, except [`KNOWN_ABOVE`].
#![allow(clippy::needless_range_loop)]

mod core_common;

use controller::mpc::{Mpc, NoClock, SolveStatus};
use controller::{Obstacle, Params};
use core_common::check_independent;
use serde_json::Value;
use std::path::PathBuf;

/// Problems that stop at the iteration cap on a feasible plan, with the reason.
const KNOWN_CAPPED: &[(&str, &str)] = &[(
    "l2_o9_N40",
    "IPOPT fails on it; the zero start crosses, and from the phase-1 start the polish stops at its cap with a plan 88 % cheaper than IPOPT's last iterate",
)];
/// Problems whose cost is above IPOPT's by more than 1e-6 relative, with the reason.
const KNOWN_ABOVE: &[(&str, &str)] = &[];

fn data() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/reference")
}

fn f(v: &Value, what: &str) -> f64 {
    v.as_f64()
        .unwrap_or_else(|| panic!("{what}: expected a number, got {v}"))
}

/// The problem of a scenario file: the contract's defaults with its values.
fn problem(s: &Value) -> (Params, [f64; 4], Vec<Obstacle>, Vec<i8>) {
    let road = &s["road"];
    let lanes = road["lanes"].as_u64().expect("road.lanes") as u32;
    let n = s["N"].as_u64().expect("N") as usize;
    let mut cfg = controller::config::Config::default();
    cfg.road.n_lanes = lanes;
    cfg.horizon.steps = n as u32;
    let mut p = Params::from_config(&cfg);
    p.dt = f(&s["T"], "T");
    p.n = n;
    let w = &s["weights"];
    (p.w_ux, p.w_uy, p.w_vx, p.w_vy) = (
        f(&w[0], "w1"),
        f(&w[1], "w2"),
        f(&w[2], "w3"),
        f(&w[3], "w4"),
    );
    p.w_terminal_vx = 0.0;
    p.w_terminal_vy = 0.0;
    (p.vdx, p.vdy) = (f(&s["vd"][0], "vdx"), f(&s["vd"][1], "vdy"));
    (p.ux_min, p.ux_max) = (
        f(&s["ux_bounds"][0], "ux_min"),
        f(&s["ux_bounds"][1], "ux_max"),
    );
    assert!(
        s.get("uy_bounds").is_none_or(|v| v.is_null()),
        "uy_bounds not supported here"
    );
    p.lane_width = f(&road["lane_width"], "lane_width");
    p.road_width = lanes as f64 * p.lane_width;
    p.edge_margin = f(&road["edge_margin"], "edge_margin");
    p.clearance = f(&road["clearance"], "clearance");
    let c = &s["corridor"];
    (p.slope, p.d_rear, p.d_front) = (
        f(&c["slp"], "slp"),
        f(&c["d_rear"], "d_rear"),
        f(&c["d_front"], "d_front"),
    );
    let x0 = [0, 1, 2, 3].map(|i| f(&s["x0"][i], "x0"));
    let mut obs = Vec::new();
    let mut lam = Vec::new();
    for o in s["obstacles"].as_array().expect("obstacles") {
        obs.push(Obstacle {
            id: o["id"].as_u64().expect("id") as u32,
            x: f(&o["x"], "x"),
            y: f(&o["y"], "y"),
            vx: f(&o["vx"], "vx"),
            vy: 0.0,
            ax: 0.0,
        });
        lam.push(o["lambda"].as_i64().expect("lambda") as i8);
    }
    (p, x0, obs, lam)
}

#[test]
fn reference_set_matches_or_beats_ipopt() {
    let mut names: Vec<String> = std::fs::read_dir(data().join("scenarios"))
        .expect("scenarios")
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".json"))
        .collect();
    names.sort();
    assert_eq!(names.len(), 60, "the reference set has 60 problems");
    let mut failures = Vec::new();
    let (mut capped_names, mut above_names) = (Vec::new(), Vec::new());
    let (mut matched, mut cheaper, mut capped, mut infeasible, mut phase1) = (0, 0, 0, 0, 0);
    for name in &names {
        let read = |dir: &str| -> Value {
            serde_json::from_str(&std::fs::read_to_string(data().join(dir).join(name)).unwrap())
                .unwrap()
        };
        let (s, r) = (read("scenarios"), read("ref"));
        let stem = name.trim_end_matches(".json");
        let (p, x0, obs, lam) = problem(&s);
        let mut mpc = Mpc::new(&p);
        let (_, info) = mpc.step(&x0, &obs, &lam, 0.0, &NoClock);
        let plan = mpc.plan();
        let ipopt_ok = r["success"].as_bool().unwrap_or(false);
        let ipopt = f(&r["cost"], "cost");
        let rel = (info.cost - ipopt) / ipopt.abs().max(1e-12);
        phase1 += usize::from(mpc.used_phase1());
        println!(
            "{stem}: {:?} {} iterations, cost {:.9e} (IPOPT {:.9e}{}, relative {rel:+.2e}){}",
            info.status,
            info.iterations,
            info.cost,
            ipopt,
            if ipopt_ok { "" } else { ", IPOPT failed" },
            if mpc.used_phase1() {
                ", phase-1 start"
            } else {
                ""
            }
        );
        match info.status {
            SolveStatus::Infeasible { .. } => {
                infeasible += 1;
                if ipopt_ok {
                    failures.push(format!(
                        "{stem}: infeasible where IPOPT has a feasible plan"
                    ));
                }
                continue;
            }
            SolveStatus::Converged => {}
            SolveStatus::IterationCap => {
                capped += 1;
                capped_names.push(stem.to_string());
                if !KNOWN_CAPPED.iter().any(|(n, _)| *n == stem) {
                    failures.push(format!("{stem}: at the iteration cap"));
                }
            }
            SolveStatus::TimeBudget => failures.push(format!("{stem}: time budget with no clock")),
        }
        let n = plan.n;
        if let Err(e) = check_independent(
            &p,
            &obs,
            &lam,
            &x0,
            &plan.states[..=n],
            &plan.controls[..n],
            1e-6,
        ) {
            failures.push(format!("{stem}: plan not feasible: {e}"));
        }
        if !ipopt_ok {
            continue;
        }
        if rel <= 1e-6 {
            if rel < -1e-6 {
                cheaper += 1;
            } else {
                matched += 1;
            }
        } else {
            above_names.push(stem.to_string());
            if !KNOWN_ABOVE.iter().any(|(n, _)| *n == stem) {
                failures.push(format!("{stem}: cost {rel:+.2e} relative above IPOPT's"));
            }
        }
    }
    println!(
        "reference set: {matched} match IPOPT to 1e-6, {cheaper} cheaper, {capped} at the cap, {infeasible} infeasible, {phase1} from the phase-1 start"
    );
    for (n, why) in KNOWN_CAPPED.iter().chain(KNOWN_ABOVE) {
        println!("known: {n}: {why}");
    }
    // A known failure that no longer fails is stale: the list says what holds.
    for (n, _) in KNOWN_CAPPED {
        if !capped_names.iter().any(|c| c == n) {
            failures.push(format!("{n}: listed as capped but not at the cap"));
        }
    }
    for (n, _) in KNOWN_ABOVE {
        if !above_names.iter().any(|c| c == n) {
            failures.push(format!("{n}: listed as above IPOPT but not above"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Problems on which the interior-point solver alone, from the phase-1 start, ends above
/// IPOPT's cost, with the reason.
const IP_KNOWN_ABOVE: &[(&str, &str)] = &[
    (
        "l2_o7_N48",
        "a local optimum 2.5x IPOPT's, reached from the phase-1 profile; not converged in 200 iterations",
    ),
    (
        "l3_o9_N40",
        "converges to a local optimum 2x IPOPT's from the phase-1 profile (the active-set DDP from zero controls finds IPOPT's)",
    ),
];

/// The interior-point solver on its own ([`controller::ipddp`], the feasible variant) from
/// the phase-1 start of every problem of the reference set: it converges, its plan is
/// feasible by the independent check, and its cost is at most IPOPT's (1 + 1e-6) except
/// [`IP_KNOWN_ABOVE`]. Prints iterations and rollouts per problem.
#[test]
fn interior_point_from_phase1_matches_ipopt() {
    use controller::corridor::Corridor;
    use controller::feasibility::{Feasibility, Verdict};
    use controller::ipddp::Ipddp;
    use controller::mpc::{Plan, phase1_start};
    let mut names: Vec<String> = std::fs::read_dir(data().join("scenarios"))
        .expect("scenarios")
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".json"))
        .collect();
    names.sort();
    let mut ip = Ipddp::new();
    let mut feas = Feasibility::new();
    let mut plan = Plan::default();
    let mut failures = Vec::new();
    let mut above_names = Vec::new();
    let (mut iters, mut solved, mut rollouts) = (Vec::new(), 0, 0u64);
    for name in &names {
        let read = |dir: &str| -> Value {
            serde_json::from_str(&std::fs::read_to_string(data().join(dir).join(name)).unwrap())
                .unwrap()
        };
        let (s, r) = (read("scenarios"), read("ref"));
        let stem = name.trim_end_matches(".json");
        let (p, x0, obs, lam) = problem(&s);
        let mut corr = Corridor::new(&p);
        corr.build_within_reach(&p, &obs, &lam, &x0);
        let v = feas.decide(&p, &corr, &x0);
        assert_eq!(
            v,
            Verdict::Feasible,
            "{stem}: every reference problem is feasible"
        );
        let mut init = vec![[0.0; 2]; p.n];
        assert!(
            phase1_start(
                &p,
                &corr,
                &x0,
                feas.profile(),
                feas.profile_states(),
                &mut init,
                p.n
            ),
            "{stem}: phase-1 start"
        );
        let info = ip.solve(&p, &corr, &x0, &init, &mut plan, &NoClock, u64::MAX);
        let ipopt_ok = r["success"].as_bool().unwrap_or(false);
        let ipopt = f(&r["cost"], "cost");
        let rel = (info.cost - ipopt) / ipopt.abs().max(1e-12);
        println!(
            "{stem}: converged {} after {} iterations, {} rollouts, cost {:.9e} (IPOPT {:.9e}, relative {rel:+.2e}), barrier {:.1e}, KKT error {:.1e}",
            info.converged, info.iterations, info.rollouts, info.cost, ipopt, info.mu, info.kkt
        );
        if !info.started {
            failures.push(format!(
                "{stem}: the phase-1 start is not strictly feasible"
            ));
            continue;
        }
        if let Err(e) = check_independent(
            &p,
            &obs,
            &lam,
            &x0,
            &plan.states[..=plan.n],
            &plan.controls[..plan.n],
            1e-6,
        ) {
            failures.push(format!("{stem}: plan not feasible: {e}"));
        }
        let known = IP_KNOWN_ABOVE.iter().any(|(n, _)| *n == stem);
        if info.converged {
            solved += 1;
            iters.push(info.iterations);
            rollouts += u64::from(info.rollouts);
        } else if !known {
            failures.push(format!("{stem}: not converged"));
        }
        if ipopt_ok && rel > 1e-6 {
            above_names.push(stem.to_string());
            if !known {
                failures.push(format!("{stem}: cost {rel:+.2e} relative above IPOPT's"));
            }
        }
    }
    iters.sort_unstable();
    let total: u64 = iters.iter().map(|&i| u64::from(i)).sum();
    println!(
        "interior point from phase 1: {solved} of {} converged, iterations p50 {} max {}, \
         {rollouts} rollouts in {total} iterations",
        names.len(),
        iters.get(iters.len() / 2).copied().unwrap_or(0),
        iters.last().copied().unwrap_or(0)
    );
    // The line search starts at the fraction-to-boundary step of the linear model, so
    // nearly every forward pass is one rollout (halving from 1, with the barrier falling at
    // 0.2 mu, the converged solves took 2.8 rollouts per iteration); the barrier's updates
    // are backward passes alone.
    assert!(
        rollouts <= total + total / 8,
        "{rollouts} rollouts in {total} iterations"
    );
    for (n, _) in IP_KNOWN_ABOVE {
        if !above_names.iter().any(|c| c == n) {
            failures.push(format!("{n}: listed as above IPOPT but not above"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
