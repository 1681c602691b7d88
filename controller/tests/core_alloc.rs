//! Zero heap allocations inside `Ddp::solve`, `Mpc::step`, `rules_lambda` and
//! `check_lambda`, counted by a global allocator over thousands of calls (this test binary
//! only: each integration test file is its own binary).
#![allow(clippy::needless_range_loop, clippy::field_reassign_with_default)]

mod core_common;

use controller::corridor::Corridor;
use controller::ddp::Ddp;
use controller::lambda::{check_lambda, rules_lambda};
use controller::mpc::{Mpc, NoClock, Plan};
use controller::{Obstacle, State};
use core_common::{obs, params};
use shm_types::alloc_count::{CountingAlloc, count_thread};
use shm_types::rng::Rng;

/// Only the allocations of the thread inside `count_thread` are counted (tests run in parallel
/// threads; another test's allocations never leak in).
#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// Thousands of calls in all; the solver is unoptimised in test builds, so the counts are
/// sized to keep this test near a minute there.
const STEPS: usize = 2000;
const COLD: usize = 1000;

fn traffic() -> Vec<Obstacle> {
    vec![
        obs(1, 40.0, 2.0, 10.0),
        obs(2, 80.0, 6.0, 12.0),
        obs(3, 60.0, 10.0, 14.0),
        obs(4, 130.0, 2.0, 11.0),
        obs(5, 170.0, 6.0, 9.0),
        obs(6, 210.0, 10.0, 13.0),
        obs(7, -20.0, 6.0, 26.0),
        obs(8, 250.0, 2.0, 12.0),
        obs(9, 300.0, 6.0, 10.0),
    ]
}

#[test]
fn counter_sees_allocations() {
    // The instrument works: a Vec allocates.
    let (_, n) = count_thread(|| vec![1u8; 100]);
    assert!(n >= 1);
}

#[test]
fn mpc_step_and_lambda_rules_do_not_allocate() {
    let mut p = params(3, 48);
    p.tolerance = 1e-4;
    p.max_iterations = 50;
    let mut mpc = Mpc::new(&p);
    let mut ego: State = [0.0, 2.0, 20.0, 0.0];
    let mut o = traffic();
    let mut lam = vec![0i8; o.len()];
    let dt = 0.1;
    let mut total = 0u64;
    let mut iterations = 0u64;
    for step in 0..STEPS {
        // Both warm starts: the shifted controls and the shifted policy (`Mpc::track`),
        // each with and without the active-set sweeps.
        mpc.track = (step / 250) % 2 == 1;
        mpc.solver_mut().0.settings.pin_sweeps = if (step / 500) % 2 == 1 {
            controller::ddp::PIN_SWEEPS
        } else {
            0
        };
        let (u, n) = count_thread(|| {
            rules_lambda(&p, &ego, &o, &mut lam);
            let _ = check_lambda(&p, &ego, &o, &lam);
            let (u, info) = mpc.step(
                &ego,
                &o,
                &lam,
                if step % 500 == 0 { 0.0 } else { dt },
                &NoClock,
            );
            iterations += u64::from(info.iterations);
            u
        });
        total += n;
        let h = 0.5 * dt * dt;
        ego = [
            ego[0] + ego[2] * dt + u[0] * h,
            ego[1] + ego[3] * dt + u[1] * h,
            ego[2] + u[0] * dt,
            ego[3] + u[1] * dt,
        ];
        for oi in o.iter_mut() {
            oi.x += oi.vx * dt;
            // Recycle obstacles left far behind to keep traffic ahead.
            if oi.x < ego[0] - 60.0 {
                oi.x = ego[0] + 250.0;
            }
        }
    }
    assert!(
        iterations > STEPS as u64,
        "the solver did work: {iterations} iterations"
    );
    assert_eq!(total, 0, "{total} heap allocations in {STEPS} MPC steps");
}

#[test]
fn cold_solves_do_not_allocate() {
    let mut p = params(3, 48);
    p.tolerance = 1e-4;
    p.max_iterations = 30;
    let o = traffic();
    let mut c = Corridor::new(&p);
    let mut ddp = Ddp::new();
    let mut plan = Plan::default();
    let mut total = 0;
    for i in 0..COLD {
        let x0 = [0.0, 2.0 + (i % 9) as f64, 10.0 + (i % 17) as f64, 0.0];
        let lam = [-1i8, 1, 1, -1, 1, 1, -1, -1, 1];
        let (_, n) = count_thread(|| {
            c.build(&p, &o, &lam);
            ddp.solve(&p, &c, &x0, &[], &mut plan, &NoClock)
        });
        total += n;
    }
    assert_eq!(total, 0);
}

/// The feasibility test, its phase 1 and the MPC steps that take the phase-1 path (a solve
/// ending crossed, then the test and a second solve), on scenes with random lambdas where
/// all verdicts occur.
#[test]
fn feasibility_and_phase1_steps_do_not_allocate() {
    use controller::feasibility::{Feasibility, Verdict};
    let mut p = params(3, 48);
    p.tolerance = 1e-4;
    p.max_iterations = 30;
    let o = traffic();
    let mut c = Corridor::new(&p);
    let mut f = Feasibility::new();
    let mut mpc = Mpc::new(&p);
    let mut out = [[0.0; 2]; shm_types::MAX_HORIZON];
    let mut seen = [0usize; 4];
    let mut total = 0;
    let mut rng = Rng::xorshift64(0x2545_f491_4f6c_dd1d);
    for i in 0..200 {
        let st = rng.next_u64();
        let lam: Vec<i8> = (0..o.len())
            .map(|j| if (st >> j) & 1 == 1 { 1 } else { -1 })
            .collect();
        let mut x0 = [0.0, 2.0 + (i % 9) as f64, 10.0 + (i % 17) as f64, 0.0];
        // Every fourth scene: two cars stopped side by side ahead (certified infeasible).
        let blocked = [obs(1, 25.0, 2.0, 0.0), obs(2, 35.0, 6.0, 0.0)];
        let (o, lam) = if i % 4 == 0 {
            x0 = [0.0, 10.0, 20.0, 0.0];
            (&blocked[..], &[-1i8, 1][..])
        } else {
            (&o[..], &lam[..])
        };
        let (v, n) = count_thread(|| {
            c.build_within_reach(&p, o, lam, &x0);
            let v = f.decide(&p, &c, &x0);
            if v == Verdict::Feasible {
                let _ = controller::mpc::phase1_start(
                    &p,
                    &c,
                    &x0,
                    f.profile(),
                    f.profile_states(),
                    &mut out,
                    p.n,
                );
            }
            mpc.reset();
            let _ = mpc.step(&x0, o, lam, 0.0, &NoClock);
            v
        });
        total += n;
        seen[match v {
            Verdict::Feasible => 0,
            Verdict::Infeasible { .. } => 1,
            Verdict::Undecided => 2,
        }] += 1;
        seen[3] += usize::from(mpc.used_phase1());
    }
    assert!(seen[0] > 0 && seen[1] > 0 && seen[3] > 0, "{seen:?}");
    assert_eq!(total, 0);
}

/// Capped MPC steps continued by the interior-point polish (a low iteration cap makes
/// every crowded cold step stop at it) allocate nothing; the polish is seen to run.
#[test]
fn interior_point_polish_does_not_allocate() {
    let mut p = params(3, 48);
    p.max_iterations = 5;
    let o = traffic();
    let mut mpc = Mpc::new(&p);
    let (mut total, mut polished) = (0, 0);
    for i in 0..40 {
        let x0 = [0.0, 2.0 + (i % 9) as f64, 10.0 + (i % 17) as f64, 0.0];
        let lam = [-1i8, 1, 1, -1, 1, 1, -1, -1, 1];
        mpc.reset();
        let (info, n) = count_thread(|| mpc.step(&x0, &o, &lam, 0.0, &NoClock).1);
        total += n;
        polished += usize::from(info.iterations > p.max_iterations);
    }
    assert!(polished > 0, "no step reached the polish");
    assert_eq!(total, 0, "{total} heap allocations in 40 polished steps");
}
