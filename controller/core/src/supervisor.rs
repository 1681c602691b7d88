#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

//! The supervisor, the controller's pure step function: newest frame + newest advice +
//! time -> command. It chooses the lambda vector (the LLM's when it passes the checks,
//! else the rules', with hysteresis), runs the MPC step, and enters the minimum-risk
//! manoeuvre when no plan exists.
//!
//! No I/O, no clock reads of its own (the time comes in as `now_ns`, the solver's time
//! budget reads the [`Clock`] it is given), no allocation: everything lives in the
//! preallocated [`Controller`]. The flight recorder and `replay` rely on this: the same
//! inputs in the same order give the same command, byte for byte.

use crate::lambda::{LambdaIssue, check_lambda, free_space, rules_lambda};
use crate::mpc::{Clock, Mpc, Plan, SolveInfo, SolveStatus};
use crate::problem::{Control, Obstacle, Params, State};
use crate::vehicle::{CarParams, CarState, Tracker};
#[cfg(feature = "config")]
use corra_config::Config;
use shm_types::OBJ_WARMING_UP;
use shm_types::{
    ADVICE_LLM, CMD_REASON_INFEASIBLE, CMD_REASON_INVALID_EGO, CMD_REASON_NO_FRAME, CMD_REASON_OK,
    CMD_REASON_STALE_FRAME, CarCommand, ControlCommand, LAMBDA_SRC_LLM, LAMBDA_SRC_RULES,
    LREASON_ID_MISMATCH, LREASON_INFEASIBLE, LREASON_NO_ADVICE, LREASON_NOT_LLM, LREASON_STALE,
    LREASON_UNSAFE, LREASON_USED, LambdaAdvice, LambdaUsed, MAX_HORIZON, MAX_OBSTACLES,
    MODE_MINIMUM_RISK, MODE_NORMAL, MODE_WAITING, ObjectState, SOLVE_INFEASIBLE, SOLVE_NOT_RUN,
    TrafficFrame,
};

/// Natural frequency of the minimum-risk lane-hold law, rad/s (critically damped).
pub const MRM_LATERAL_WN: f64 = 1.0;

/// Natural frequency of the minimum-risk law when it evades (its target is not the nearest
/// lane centre because traffic it would meet is there, [`mrm_target`]), rad/s: a 0.7 m
/// move within about 1 s (the lane-hold law takes about 3 s), within the same comfort cap.
pub const MRM_EVASIVE_WN: f64 = 3.0;

/// How far ahead [`mrm_target`] looks for traffic the braking ego would meet, s.
pub const MRM_LOOKAHEAD_S: f64 = 3.0;

/// Longitudinal margin of "meeting" in [`mrm_target`] beyond the footprints' contact
/// distance, as a fraction of it (1.125 m at full scale; it scales with the footprints).
pub const MRM_MEET_MARGIN: f64 = 0.25;

/// The rules' new vector replaces the previous cycle's choice only when it leaves this
/// much more free space (relative, `lambda::free_space`), or when the previous choice no
/// longer passes `check_lambda`.
pub const LAMBDA_SWITCH_GAIN: f64 = 0.10;

/// An occluded obstacle (no `OBJ_VALID`) is kept, predicted forward from its last valid
/// state, while its age is at most this many times `controller.frame_stale_ms`; older, it
/// is dropped from the corridor (and counted).
pub const OCCLUDED_KEEP_FACTOR: u64 = 20;

/// The step's limits, derived from the configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub frame_stale_ns: u64,
    pub advice_stale_ns: u64,
    pub occluded_keep_ns: u64,
    /// Positive, m/s^2.
    pub mrm_decel: f64,
    pub mrm_wn: f64,
    /// The car the command is for (`[vehicle] model = "bicycle"`): the tracking law turns
    /// every plan into its [`CarCommand`]. None (the point mass): the car command stays
    /// invalid.
    pub car: Option<CarParams>,
}

#[cfg(feature = "config")]
impl Limits {
    /// The limits of configuration `c` (`[controller]`).
    pub fn from_config(c: &Config) -> Self {
        let frame_stale_ns = c.controller.frame_stale_ms.saturating_mul(1_000_000);
        Self {
            frame_stale_ns,
            advice_stale_ns: c.controller.advice_stale_ms.saturating_mul(1_000_000),
            occluded_keep_ns: frame_stale_ns.saturating_mul(OCCLUDED_KEEP_FACTOR),
            mrm_decel: c.controller.minimum_risk_decel,
            mrm_wn: MRM_LATERAL_WN,
            car: match c.vehicle.model {
                corra_config::VehicleModel::Bicycle => Some(CarParams::from_config(c)),
                corra_config::VehicleModel::PointMass => None,
            },
        }
    }
}

/// Counters of the step's decisions (cycles), for the health record.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StepCounters {
    pub cycles: u64,
    pub normal: u64,
    pub waiting: u64,
    pub minimum_risk: u64,
    pub stale_frame: u64,
    pub invalid_ego: u64,
    pub infeasible: u64,
    /// Cycles that used the LLM's lambda.
    pub lambda_llm: u64,
    /// Cycles with advice present whose values were not used (stale, mismatch, unsafe...).
    pub lambda_fallback: u64,
    /// Cycles with no advice at all.
    pub no_advice: u64,
    /// Cycles where the LLM's lambda passed the check but the solver found the corridor
    /// infeasible and the rules' lambda was solved instead.
    pub llm_resolved_by_rules: u64,
    /// Obstacle entries dropped (occluded too long, non-finite, or declared by a frame
    /// beyond the `MAX_OBSTACLES` it holds), summed over cycles.
    pub obstacles_dropped: u64,
    /// Cycles where the controller's own vector kept the previous choice for some
    /// obstacle instead of the rules' new one (hysteresis).
    pub lambda_held: u64,
}

/// The controller's state between cycles (preallocated; `step` never allocates).
pub struct Controller {
    params: Params,
    limits: Limits,
    mpc: Mpc,
    /// The tracking law of `limits.car`.
    tracker: Option<Tracker>,
    /// The steering angle last commanded (the car's steering is not measured).
    last_steer: f64,
    seq: u64,
    /// `now_ns` of the previous MPC solve (None: next solve is cold).
    prev_solve_ns: Option<u64>,
    /// Lateral target of the minimum-risk manoeuvre and whether it is an evasive one
    /// ([`mrm_target`]), latched at its start and kept while it stays clear.
    mrm_aim: Option<(f64, bool)>,
    /// Dead-reckoning estimate: state, its time, and the control commanded since.
    est: Option<(State, u64, Control)>,
    obstacles: [Obstacle; MAX_OBSTACLES],
    /// How many of `obstacles` the last fresh frame gave, and the time they are predicted
    /// to (for the minimum-risk manoeuvre's lead-vehicle braking).
    n_obstacles: usize,
    obstacles_ns: u64,
    /// The obstacles as handed to the solver (see [`lag_compensate`]).
    solver_obs: [Obstacle; MAX_OBSTACLES],
    ids_seen: [bool; MAX_OBSTACLES],
    rules: [i8; MAX_OBSTACLES],
    llm: [i8; MAX_OBSTACLES],
    /// The previous cycle's lambda per obstacle id (for the hysteresis).
    held: [(u32, i8); MAX_OBSTACLES],
    n_held: usize,
    held_rules: [i8; MAX_OBSTACLES],
    /// The plan of the chosen vector while the rules' own is solved (see `solve`).
    kept: Box<Plan>,
    counters: StepCounters,
}

/// Positions beyond this many metres from the origin are not believed (the road frame of
/// a test track or a city block is far smaller; f64 precision of the solver is not).
pub const MAX_ABS_POSITION_M: f64 = 1.0e6;
/// Speeds beyond this are not believed, m/s.
pub const MAX_ABS_SPEED: f64 = 200.0;

/// Finite and physically plausible (see the two limits above).
fn finite(s: &ObjectState) -> bool {
    s.x.is_finite()
        && s.y.is_finite()
        && s.vx.is_finite()
        && s.vy.is_finite()
        && s.x.abs() <= MAX_ABS_POSITION_M
        && s.y.abs() <= MAX_ABS_POSITION_M
        && s.vx.abs() <= MAX_ABS_SPEED
        && s.vy.abs() <= MAX_ABS_SPEED
}

/// Constant-velocity prediction by `dt` seconds.
fn predict(s: &ObjectState, dt: f64) -> State {
    [s.x + s.vx * dt, s.y + s.vy * dt, s.vx, s.vy]
}

fn ns_to_s(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

/// Integrates the contract's double integrator over `dt` with control `u`; a braking
/// vehicle stops instead of reversing.
fn integrate(s: &State, u: &Control, dt: f64) -> State {
    let [x, y, vx, vy] = *s;
    let mut ux = u[0];
    if ux < 0.0 && vx > 0.0 && vx + ux * dt < 0.0 {
        // Stops within dt: integrate only up to the stop.
        let t = -vx / ux;
        return [
            x + vx * t / 2.0,
            y + vy * dt + u[1] * dt * dt / 2.0,
            0.0,
            vy + u[1] * dt,
        ];
    }
    if vx <= 0.0 && ux < 0.0 {
        ux = 0.0;
    }
    [
        x + vx * dt + ux * dt * dt / 2.0,
        y + vy * dt + u[1] * dt * dt / 2.0,
        vx + ux * dt,
        vy + u[1] * dt,
    ]
}

impl Controller {
    pub fn new(params: &Params, limits: &Limits) -> Self {
        Self {
            params: *params,
            limits: *limits,
            mpc: Mpc::new(params),
            tracker: limits.car.map(Tracker::new),
            last_steer: 0.0,
            seq: 0,
            prev_solve_ns: None,
            mrm_aim: None,
            est: None,
            obstacles: [Obstacle::default(); MAX_OBSTACLES],
            n_obstacles: 0,
            obstacles_ns: 0,
            solver_obs: [Obstacle::default(); MAX_OBSTACLES],
            ids_seen: [false; MAX_OBSTACLES],
            rules: [0; MAX_OBSTACLES],
            llm: [0; MAX_OBSTACLES],
            held: [(0, 0); MAX_OBSTACLES],
            n_held: 0,
            held_rules: [0; MAX_OBSTACLES],
            kept: Box::default(),
            counters: StepCounters::default(),
        }
    }

    /// The supervisor of configuration `c`.
    #[cfg(feature = "config")]
    pub fn from_config(c: &Config) -> Self {
        Self::new(&Params::from_config(c), &Limits::from_config(c))
    }

    pub fn params(&self) -> &Params {
        &self.params
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    pub fn counters(&self) -> &StepCounters {
        &self.counters
    }

    /// The MPC, for its settings (e.g. [`Mpc::phase1_warm`]).
    pub fn mpc_mut(&mut self) -> &mut Mpc {
        &mut self.mpc
    }

    /// The cycle's plan and point-mass command (every field of `out` but the car's).
    fn plan_step(
        &mut self,
        frame: Option<&TrafficFrame>,
        advice: Option<&LambdaAdvice>,
        now_ns: u64,
        clock: &dyn Clock,
        out: &mut ControlCommand,
    ) {
        self.start_command(advice, now_ns, out);
        let Some((frame, frame_age, ego)) = self.check_frame(frame, now_ns, out) else {
            return;
        };
        let n = self.take_obstacles(frame, frame_age, &ego, now_ns, out);
        let choice = self.choose_lambda(&ego, n, advice, now_ns, out);
        let solved = self.solve(&ego, n, choice, now_ns, clock, out);
        if self.fall_back_without_plan(&ego, &solved, now_ns, out) {
            return;
        }
        self.write_plan(&ego, &solved, now_ns, out);
    }

    /// One control cycle. `frame` / `advice` are the newest ones received so far (None:
    /// never received), `now_ns` the cycle's start on CLOCK_MONOTONIC. Writes every field
    /// of `out`: the plan and its point-mass command, then, with a car configured
    /// (`Limits::car`), the car's command from the plan written (normal or minimum-risk) by
    /// the tracking law.
    pub fn step(
        &mut self,
        frame: Option<&TrafficFrame>,
        advice: Option<&LambdaAdvice>,
        now_ns: u64,
        clock: &dyn Clock,
        out: &mut ControlCommand,
    ) {
        self.plan_step(frame, advice, now_ns, clock, out);
        self.track_plan(frame, out);
    }

    /// The car's command from `out`'s plan: the car is where the plan starts (the ego
    /// estimate predicted to the cycle's start), with the heading the frame measured
    /// (the plan's heading when it has none) and the steering angle last commanded.
    /// No plan (waiting) leaves the command invalid.
    fn track_plan(&mut self, frame: Option<&TrafficFrame>, out: &mut ControlCommand) {
        let Some(tracker) = self.tracker.as_ref() else {
            return;
        };
        let n = (out.horizon as usize).min(MAX_HORIZON);
        let (Some(states), Some(controls)) =
            (out.plan_states.get(..=n), out.plan_controls.get(..n))
        else {
            return;
        };
        let Some(s0) = states.first().filter(|_| n > 0) else {
            return;
        };
        let yaw = frame
            .map(|f| f.ego.yaw)
            .filter(|y| y.is_finite())
            .unwrap_or_else(|| s0[3].atan2(s0[2]));
        let car = CarState {
            x: s0[0],
            y: s0[1],
            yaw,
            v: s0[2].hypot(s0[3]),
            steer: self.last_steer,
        };
        let t = tracker.track(states, controls, out.dt, &car);
        out.car = t.command;
        if t.command.valid == 1 {
            self.last_steer = t.command.steer;
        }
    }

    /// Resets `out` and stamps it with the cycle's sequence number, time, step and advice age.
    fn start_command(
        &mut self,
        advice: Option<&LambdaAdvice>,
        now_ns: u64,
        out: &mut ControlCommand,
    ) {
        *out = ControlCommand::default();
        // The car's command, set in this one place: none (valid = 0 and zeros, so a
        // receiver stops the car). The tracking law fills it from the plan when a vehicle
        // is configured.
        out.car = CarCommand {
            accel: 0.0,
            steer: 0.0,
            speed: 0.0,
            valid: 0,
            _pad: 0,
        };
        self.seq += 1;
        self.counters.cycles += 1;
        out.seq = self.seq;
        out.stamp_ns = now_ns;
        out.dt = self.params.dt;
        if let Some(a) = advice {
            out.advice_seq = a.seq;
            out.advice_age_ns = now_ns.saturating_sub(a.heartbeat_ns);
        }
    }

    /// Checks the frame's presence, age and ego estimate: returns the frame, its age and
    /// the ego predicted to `now_ns`, or writes the waiting or minimum-risk command and
    /// returns None.
    fn check_frame<'f>(
        &mut self,
        frame: Option<&'f TrafficFrame>,
        now_ns: u64,
        out: &mut ControlCommand,
    ) -> Option<(&'f TrafficFrame, u64, State)> {
        let Some(frame) = frame else {
            self.counters.waiting += 1;
            out.mode = MODE_WAITING;
            out.reason = CMD_REASON_NO_FRAME;
            out.solve_status = SOLVE_NOT_RUN;
            return None;
        };
        out.frame_seq = frame.seq;
        let frame_age = now_ns.saturating_sub(frame.stamp_ns);
        out.frame_age_ns = frame_age;

        if frame_age > self.limits.frame_stale_ns {
            self.counters.stale_frame += 1;
            self.minimum_risk(now_ns, None, CMD_REASON_STALE_FRAME, out);
            return None;
        }
        // A warming-up ego estimate is not used: its velocity comes from too few samples
        // (vicon-ingest restarts its estimator with vx = 0 after an outlier).
        if !frame.ego.is_valid() || frame.ego.flags & OBJ_WARMING_UP != 0 || !finite(&frame.ego) {
            self.counters.invalid_ego += 1;
            self.minimum_risk(now_ns, None, CMD_REASON_INVALID_EGO, out);
            return None;
        }
        Some((frame, frame_age, predict(&frame.ego, ns_to_s(frame_age))))
    }

    /// Collects the frame's obstacles and their lag-compensated copies for the solver
    /// ([`lag_compensate`]); returns how many.
    fn take_obstacles(
        &mut self,
        frame: &TrafficFrame,
        frame_age: u64,
        ego: &State,
        now_ns: u64,
        out: &mut ControlCommand,
    ) -> usize {
        let n = self.collect_obstacles(frame, frame_age);
        self.n_obstacles = n;
        self.obstacles_ns = now_ns;
        out.n_obstacles = n as u32;
        lag_compensate(
            &self.params,
            ego,
            head(&self.obstacles, n),
            head_mut(&mut self.solver_obs, n),
        );
        n
    }

    /// Chooses the cycle's lambda vector: the LLM's when its advice passes the checks, else
    /// the rules' with hysteresis on the previous cycle's choice ([`hold_previous`]); writes
    /// it into `out.lambda` and returns which one it is.
    fn choose_lambda(
        &mut self,
        ego: &State,
        n: usize,
        advice: Option<&LambdaAdvice>,
        now_ns: u64,
        out: &mut ControlCommand,
    ) -> Choice {
        let p = &self.params;
        let obs = head(&self.obstacles, n);
        let rules = head_mut(&mut self.rules, n);
        rules_lambda(p, ego, obs, rules);
        let llm = head_mut(&mut self.llm, n);
        let reason = llm_reason(
            p,
            &self.limits,
            ego,
            obs,
            advice,
            now_ns,
            llm,
            &mut self.ids_seen,
        );
        let use_llm = reason == LREASON_USED;
        match reason {
            LREASON_USED => self.counters.lambda_llm += 1,
            LREASON_NO_ADVICE => self.counters.no_advice += 1,
            _ => self.counters.lambda_fallback += 1,
        }
        let held_rules = head_mut(&mut self.held_rules, n);
        let holding = hold_previous(
            p,
            ego,
            obs,
            rules,
            head(&self.held, self.n_held),
            held_rules,
        );
        if holding {
            self.counters.lambda_held += 1;
        }
        let (choice, chosen, source): (Choice, &[i8], u32) = if use_llm {
            (Choice::Llm, llm, LAMBDA_SRC_LLM)
        } else if holding {
            (Choice::Held, held_rules, LAMBDA_SRC_RULES)
        } else {
            (Choice::Rules, rules, LAMBDA_SRC_RULES)
        };
        write_lambda(out, obs, chosen, source, reason);
        choice
    }

    /// Runs the MPC on the chosen vector and, when that one is infeasible and is not the
    /// rules' own, a cold solve on the rules' vector; remembers the solved vector per
    /// obstacle id for the hysteresis.
    fn solve(
        &mut self,
        ego: &State,
        n: usize,
        choice: Choice,
        now_ns: u64,
        clock: &dyn Clock,
        out: &mut ControlCommand,
    ) -> Solved {
        let obs = head(&self.obstacles, n);
        let sobs = head(&self.solver_obs, n);
        let rules = head(&self.rules, n);
        let chosen = match choice {
            Choice::Llm => head(&self.llm, n),
            Choice::Held => head(&self.held_rules, n),
            Choice::Rules => rules,
        };
        let elapsed = match self.prev_solve_ns {
            Some(t) => ns_to_s(now_ns.saturating_sub(t)),
            None => 0.0,
        };
        let (mut u, mut info) = self.mpc.step(ego, sobs, chosen, elapsed, clock);
        let mut solve_ns = info.solve_ns;
        let mut iterations = info.iterations;
        let mut final_lambda: &[i8] = chosen;
        let infeasible = matches!(info.status, SolveStatus::Infeasible { .. });
        // A plan whose start ran into a closed stretch of the corridor and was kept open
        // only by the corridor edges (`SolverSettings::corridor_edges`) waits behind (or
        // keeps ahead of) that stretch: the vector that closed it is no longer the road's
        // best, so the rules' own vector is solved as well, and its plan is used when it has
        // one (as for an infeasible one); otherwise the kept plan is.
        let edged = !infeasible && self.mpc.solver().stats().edge_retry;
        if (infeasible || edged) && chosen != rules {
            // The LLM's (or the held) vector passed the check but the solver still found
            // no corridor (or only the edges kept it open): the rules' own vector gets its
            // own (cold) solve.
            let kept = (u, info);
            if edged {
                *self.kept = *self.mpc.plan();
            }
            self.mpc.reset();
            (u, info) = self.mpc.step(ego, sobs, rules, 0.0, clock);
            solve_ns = solve_ns.saturating_add(info.solve_ns);
            iterations = iterations.saturating_add(info.iterations);
            if edged && matches!(info.status, SolveStatus::Infeasible { .. }) {
                self.mpc.restore(&self.kept);
                (u, info) = kept;
            } else {
                if matches!(choice, Choice::Llm) {
                    self.counters.llm_resolved_by_rules += 1;
                }
                write_lambda(out, obs, rules, LAMBDA_SRC_RULES, LREASON_INFEASIBLE);
                final_lambda = rules;
            }
        }
        // Remember this cycle's choice per obstacle id for the hysteresis.
        let mut k = 0;
        for (slot, (o, &l)) in self.held.iter_mut().zip(obs.iter().zip(final_lambda)) {
            *slot = (o.id, l);
            k += 1;
        }
        self.n_held = k;
        out.solve_ns = solve_ns;
        out.iterations = iterations;
        out.cost = info.cost;
        info.solve_ns = solve_ns;
        info.iterations = iterations;
        Solved { u, info }
    }

    /// Enters the minimum-risk manoeuvre when the solve gave no usable plan (a non-finite
    /// control or an infeasible corridor); returns whether it did.
    fn fall_back_without_plan(
        &mut self,
        ego: &State,
        solved: &Solved,
        now_ns: u64,
        out: &mut ControlCommand,
    ) -> bool {
        let Solved { u, info } = *solved;
        if !(u[0].is_finite() && u[1].is_finite()) {
            // Never hand a non-finite control on: treat it as "no usable plan".
            self.counters.infeasible += 1;
            self.mpc.reset();
            self.minimum_risk(now_ns, Some(*ego), CMD_REASON_INFEASIBLE, out);
            out.solve_status = info.status.code();
            out.solve_ns = info.solve_ns;
            out.iterations = info.iterations;
            return true;
        }
        if let SolveStatus::Infeasible { stage, .. } = info.status {
            self.counters.infeasible += 1;
            self.minimum_risk(now_ns, Some(*ego), CMD_REASON_INFEASIBLE, out);
            out.solve_status = SOLVE_INFEASIBLE;
            out.infeasible_stage = stage as u32;
            out.solve_ns = info.solve_ns;
            out.iterations = info.iterations;
            out.cost = info.cost;
            return true;
        }
        false
    }

    /// Writes the normal-mode command: the solved control and the MPC's plan.
    fn write_plan(&mut self, ego: &State, solved: &Solved, now_ns: u64, out: &mut ControlCommand) {
        let Solved { u, info } = *solved;
        self.counters.normal += 1;
        self.mrm_aim = None;
        self.prev_solve_ns = Some(now_ns);
        out.mode = MODE_NORMAL;
        out.reason = CMD_REASON_OK;
        out.solve_status = info.status.code();
        out.ux = u[0];
        out.uy = u[1];
        let plan = self.mpc.plan();
        let steps = plan.n.min(MAX_HORIZON);
        out.horizon = steps as u32;
        for (dst, src) in out
            .plan_states
            .iter_mut()
            .zip(plan.states.iter())
            .take(steps + 1)
        {
            *dst = *src;
        }
        for (dst, src) in out
            .plan_controls
            .iter_mut()
            .zip(plan.controls.iter())
            .take(steps)
        {
            *dst = *src;
        }
        self.est = Some((*ego, now_ns, u));
    }

    /// Fills `self.obstacles` from the frame; returns how many. Entries a frame declares
    /// beyond the `MAX_OBSTACLES` it can hold (its count comes from shared memory) are
    /// counted as dropped.
    fn collect_obstacles(&mut self, frame: &TrafficFrame, frame_age: u64) -> usize {
        let declared = frame.n_obstacles as usize;
        let held = frame.obstacles();
        self.counters.obstacles_dropped += declared.saturating_sub(held.len()) as u64;
        let mut n = 0;
        for o in held {
            let age = o.age_ns.saturating_add(frame_age);
            let keep = finite(o) && (o.is_valid() || age <= self.limits.occluded_keep_ns);
            if !keep {
                self.counters.obstacles_dropped += 1;
                continue;
            }
            let dt = if o.is_valid() {
                ns_to_s(frame_age)
            } else {
                ns_to_s(age)
            };
            let [x, y, vx, vy] = predict(o, dt);
            if let Some(slot) = self.obstacles.get_mut(n) {
                *slot = Obstacle {
                    id: o.id,
                    x,
                    y,
                    vx,
                    vy,
                    ax: if o.ax.is_finite() { o.ax } else { 0.0 },
                };
                n += 1;
            } else {
                // Unreachable: a frame holds at most `MAX_OBSTACLES` entries, as many as
                // `self.obstacles`.
                debug_assert!(false, "frame holds more obstacles than MAX_OBSTACLES");
                self.counters.obstacles_dropped += 1;
            }
        }
        n
    }

    /// The minimum-risk manoeuvre: brake at `minimum_risk_decel` or more (not past
    /// standstill, [`mrm_control`]) towards the lateral target chosen when the manoeuvre
    /// began ([`mrm_target`]: the nearest lane centre unless traffic would be met there),
    /// kept while it stays clear of the traffic and chosen again when it does not. `ego`:
    /// the measured state (None: dead-reckon from the last valid state and the commands
    /// since).
    fn minimum_risk(
        &mut self,
        now_ns: u64,
        ego: Option<State>,
        reason: u32,
        out: &mut ControlCommand,
    ) {
        self.counters.minimum_risk += 1;
        self.prev_solve_ns = None;
        self.mpc.reset();
        out.mode = MODE_MINIMUM_RISK;
        out.reason = reason;
        out.solve_status = SOLVE_NOT_RUN;
        let est = ego.or_else(|| {
            self.est
                .map(|(s, t, u)| integrate(&s, &u, ns_to_s(now_ns.saturating_sub(t))))
        });
        let Some(s) = est else {
            // Nothing known about the ego: brake, no lateral command.
            out.ux = -self.limits.mrm_decel;
            out.uy = 0.0;
            return;
        };
        let p = &self.params;
        // The last fresh frame's obstacles, and how far ahead of their time `now` is.
        let traffic = head(&self.obstacles, self.n_obstacles);
        let age = ns_to_s(now_ns.saturating_sub(self.obstacles_ns));
        // The held target stays while it is clear, and also while no other one is clearer
        // (no chatter between equally blocked targets).
        let clear = |y: f64| mrm_clearance(p, &self.limits, &s, y, traffic, age);
        let target = match self.mrm_aim {
            Some(h) => {
                let held = clear(h.0);
                if held >= p.contact_half_extents().1 {
                    h
                } else {
                    let t = mrm_target(p, &self.limits, &s, traffic, age);
                    if clear(t.0) > held { t } else { h }
                }
            }
            None => mrm_target(p, &self.limits, &s, traffic, age),
        };
        self.mrm_aim = Some(target);
        let u = mrm_control(p, &self.limits, target, &s, traffic, age);
        out.ux = u[0];
        out.uy = u[1];
        // The manoeuvre's plan: the same law rolled out over the horizon.
        let steps = p.n.min(MAX_HORIZON);
        out.horizon = steps as u32;
        let mut x = s;
        if let Some(first) = out.plan_states.first_mut() {
            *first = x;
        }
        for k in 0..steps {
            let uk = mrm_control(p, &self.limits, target, &x, traffic, age + k as f64 * p.dt);
            x = integrate(&x, &uk, p.dt);
            if let Some(c) = out.plan_controls.get_mut(k) {
                *c = uk;
            }
            if let Some(st) = out.plan_states.get_mut(k + 1) {
                *st = x;
            }
        }
        self.est = Some((s, now_ns, u));
    }
}

/// Which lambda vector a cycle hands the solver first.
#[derive(Debug, Clone, Copy)]
enum Choice {
    /// The LLM's advice (`Controller::llm`).
    Llm,
    /// The rules' vector with the previous cycle's values kept (`Controller::held_rules`).
    Held,
    /// The rules' vector of this cycle (`Controller::rules`).
    Rules,
}

/// A cycle's solve: the control and the last solve's report, with `solve_ns` and
/// `iterations` summed over the cycle's solves.
#[derive(Debug, Clone, Copy)]
struct Solved {
    u: Control,
    info: SolveInfo,
}

/// The first `n` entries of `a`. Every caller's `n` counts entries written into `a`
/// itself, so `n <= a.len()` is an invariant: asserted in debug builds, clamped otherwise.
fn head<T>(a: &[T], n: usize) -> &[T] {
    debug_assert!(n <= a.len(), "count {n} beyond the array's {}", a.len());
    a.split_at(n.min(a.len())).0
}

/// [`head`], mutable.
fn head_mut<T>(a: &mut [T], n: usize) -> &mut [T] {
    debug_assert!(n <= a.len(), "count {n} beyond the array's {}", a.len());
    let len = a.len();
    a.split_at_mut(n.min(len)).0
}

/// One-step lag compensation of the corridor (copies `obs` into `out`, shifted).
///
/// The contract's lateral bounds are evaluated at the stage's own position and bound the
/// NEXT state: `y_{k+1} >= y~r_k(x_k)` with the obstacle at `x_i(t_k)`. In the frame of an
/// obstacle the ego closes in by `(vx - vx_i) T` per stage (5 m at 20 m/s closing and
/// `T = 0.25 s`), so the state that is beside the rising edge of the pulse is only
/// constrained one stage later: in closed loop, re-solved every cycle, the ego may sit
/// inside the forbidden region as long as the next stage is outside it, and the generated
/// dense scenes showed footprint overlaps of 0.01-0.4 m while the solver reported a
/// converged, feasible plan. Shifting each obstacle by its closing distance over one step,
/// `x_i - (vx - vx_i) T` (ego speed of this cycle), makes the bound on `y_{k+1}` the one
/// at the position the ego has at stage `k+1` relative to the obstacle's position at
/// `t_{k+1}` (exact for constant speeds), on both edges of the pulse.
pub fn lag_compensate(p: &Params, ego: &State, obs: &[Obstacle], out: &mut [Obstacle]) {
    let vx = ego[2];
    for (dst, o) in out.iter_mut().zip(obs) {
        *dst = *o;
        let shift = (vx - o.vx) * p.dt;
        if shift.is_finite() {
            dst.x = o.x - shift;
        }
    }
}

/// The lane whose centre is nearest to `y` (clamped to the road).
pub fn nearest_lane(p: &Params, y: f64) -> u32 {
    let j = (y / p.lane_width).floor();
    if j.is_nan() || j < 0.0 {
        0
    } else {
        (j as u32).min(p.n_lanes.saturating_sub(1))
    }
}

/// The lateral clearance at lateral target `y` to the traffic the ego would meet while
/// braking (infinite when it meets none).
///
/// Obstacle `i` is met when, within [`MRM_LOOKAHEAD_S`] (sampled every 0.05 s), its
/// centre comes within the footprints' contact distance, plus [`MRM_MEET_MARGIN`] of it,
/// of the ego's: `|x_i(tau) - x_e(tau)| < (1 + margin) (ego_length + obstacle_length) / 2`.
/// Its motion is predicted at constant longitudinal velocity, `t` s ahead of its
/// measurement, with its lateral position held, as in the contract. The ego brakes at the
/// braking limit `-ux_min` for vehicles ahead (what [`lead_decel`] may ask) and at
/// `minimum_risk_decel` for the others.
///
/// Its clearance from a met obstacle depends on whether that obstacle is in the ego's own
/// lateral band (`|y_i - y_ego|` below the contact width):
/// - in the band and ahead: `|y - y_i|` at the target, since the ego moves away from it;
/// - in the band and behind: not counted, since braking in lane is what a follower must
///   expect;
/// - outside the band: the distance from `y_i` to the lateral path `[y_ego, y]`, since
///   the ego must not cross its lane on the way.
pub fn mrm_clearance(
    p: &Params,
    l: &Limits,
    s: &State,
    y: f64,
    traffic: &[Obstacle],
    t: f64,
) -> f64 {
    let [x, ye, vx, _] = *s;
    let vx = vx.max(0.0);
    let (len, wid) = p.contact_half_extents();
    let reach = len * (1.0 + MRM_MEET_MARGIN);
    let (path_lo, path_hi) = if ye <= y { (ye, y) } else { (y, ye) };
    let mut clear = f64::INFINITY;
    for o in traffic {
        let (ox, ov) = (o.x + o.vx * t, o.vx);
        let ahead = ox - x >= len;
        let in_band = (o.y - ye).abs() < wid;
        if in_band && ox - x <= -len {
            continue;
        }
        let decel = if ahead { -p.ux_min } else { l.mrm_decel }.max(1e-6);
        let t_stop = vx / decel;
        let met = (0..=(MRM_LOOKAHEAD_S / 0.05) as usize).any(|k| {
            let tau = k as f64 * 0.05;
            let tb = tau.min(t_stop);
            let xe = x + vx * tb - 0.5 * decel * tb * tb;
            (ox + ov * tau - xe).abs() < reach
        });
        if !met {
            continue;
        }
        let c = if in_band {
            (y - o.y).abs()
        } else {
            (path_lo - o.y).max(o.y - path_hi).max(0.0)
        };
        clear = clear.min(c);
    }
    clear
}

/// The lateral target of the minimum-risk manoeuvre: the nearest lane centre (`false`: no
/// evasion) unless the ego would meet traffic there ([`mrm_clearance`] below the contact
/// width); then the lane centre or lane line (within the road-edge margins) with the
/// largest clearance up to the corridor's lateral clearance `c`, lane centres first and
/// then the nearest to the ego on ties (`true`: evasive). Between two vehicles in adjacent lanes the lane line between them is the
/// position that touches neither.
pub fn mrm_target(p: &Params, l: &Limits, s: &State, traffic: &[Obstacle], t: f64) -> (f64, bool) {
    let y = s[1];
    let (_, wid) = p.contact_half_extents();
    let on_road = |v: f64| v.clamp(p.y_lo(), p.y_hi().max(p.y_lo()));
    let near = on_road(p.lane_centre(nearest_lane(p, y)));
    if mrm_clearance(p, l, s, near, traffic, t) >= wid {
        return (near, false);
    }
    let mut best = (near, f64::NEG_INFINITY, false, f64::INFINITY);
    for j in 1..2 * p.n_lanes.max(1) {
        let yc = on_road(j as f64 * 0.5 * p.lane_width);
        // Clearance beyond the corridor's own is not better (then the nearer one wins).
        let c = mrm_clearance(p, l, s, yc, traffic, t).min(p.clearance.max(wid));
        let centre = j % 2 == 1;
        let dist = (yc - y).abs();
        let (_, bc, bcentre, bdist) = best;
        let better = if (c - bc).abs() > 1e-9 {
            c > bc
        } else if centre != bcentre {
            centre
        } else {
            dist < bdist
        };
        if better {
            best = (yc, c, centre, dist);
        }
    }
    (best.0, (best.0 - near).abs() > 1e-9)
}

/// The minimum-risk control at state `s` towards the lateral target `(yc, evasive)`
/// ([`mrm_target`]): ux brakes at the configured deceleration (more for a closing vehicle
/// in the path, [`lead_decel`]) but never past standstill within one step (`ux >= -vx/T`,
/// the contract's bound) and within `[ux_min, ux_max]`; uy is a critically damped law to
/// `yc` ([`MRM_LATERAL_WN`], [`MRM_EVASIVE_WN`] when evasive) within a comfort cap of
/// `-ux_min`, within the road-edge bounds of the contract (which may exceed the cap) and
/// always within the physical limits `[uy_min, uy_max]` when configured.
pub fn mrm_control(
    p: &Params,
    l: &Limits,
    target: (f64, bool),
    s: &State,
    traffic: &[Obstacle],
    t: f64,
) -> Control {
    let [_, y, vx, vy] = *s;
    let stop = -(vx.max(0.0)) / p.dt;
    let (yc, evasive) = target;
    let brake = l.mrm_decel.max(lead_decel(p, s, yc, traffic, t));
    let ux = (-brake).max(stop).clamp(p.ux_min, p.ux_max);
    let wn = if evasive { MRM_EVASIVE_WN } else { l.mrm_wn };
    let mut uy = -wn * wn * (y - yc) - 2.0 * wn * vy;
    // A comfort cap at the braking limit's magnitude; the road-edge bounds of the contract
    // may exceed it (staying on the road wins), the physical limits never.
    let cap = -p.ux_min;
    uy = uy.clamp(-cap, cap);
    let t2 = p.dt * p.dt;
    let hi = 2.0 * ((p.y_hi() - y) - vy * p.dt) / t2;
    let lo = 2.0 * ((p.y_lo() - y) - vy * p.dt) / t2;
    if lo <= hi {
        uy = uy.clamp(lo, hi);
    }
    if p.uy_min <= p.uy_max {
        uy = uy.clamp(p.uy_min, p.uy_max);
    }
    if !uy.is_finite() {
        uy = 0.0;
    }
    [ux, uy]
}

/// Standstill gap kept to a lead vehicle by the minimum-risk manoeuvre, m (bumper to
/// bumper).
pub const MRM_LEAD_GAP_M: f64 = 2.0;

/// The deceleration (m/s^2, >= 0) the minimum-risk manoeuvre needs for the nearest vehicle
/// ahead in its path: among `traffic`, predicted `t` s ahead at constant velocity, those
/// ahead of the ego whose footprint overlaps laterally the ego's or the manoeuvre's lateral
/// target's (`|y_i - y| < (ego_width + obstacle_width) / 2`). Closing at `dv` with the bumper gap
/// `g`, stopping the closing within `g - MRM_LEAD_GAP_M` takes `dv^2 / (2 (g -
/// MRM_LEAD_GAP_M))` (the lead assumed to keep its speed); 0 when nothing is closing, and
/// infinite once the margin is gone (the caller clamps to the braking limit).
pub fn lead_decel(p: &Params, s: &State, lane_y: f64, traffic: &[Obstacle], t: f64) -> f64 {
    let [x, y, vx, _] = *s;
    let (len, wid) = p.contact_half_extents();
    let mut need = 0.0f64;
    for o in traffic {
        let ox = o.x + o.vx * t;
        let in_path = (o.y - y).abs() < wid || (o.y - lane_y).abs() < wid;
        let gap = ox - x - len;
        let dv = vx - o.vx;
        if !(in_path && ox > x && dv > 0.0) {
            continue;
        }
        let room = gap - MRM_LEAD_GAP_M;
        let a = if room > 0.0 {
            dv * dv / (2.0 * room)
        } else {
            f64::INFINITY
        };
        need = need.max(a);
    }
    need
}

/// Hysteresis on the controller's own lambda: with an obstacle exactly in the middle of the
/// road (or an ego centred behind one), the rules' efficiency choice can flip from one cycle
/// to the next on measurement noise, and an MPC that is told "pass left", "pass right",
/// "pass left"... drives straight on. So the previous cycle's value is kept for every
/// obstacle still present (new obstacles take the rules' value) while that vector passes
/// `check_lambda` and the rules' vector does not leave `LAMBDA_SWITCH_GAIN` more free
/// space. Writes the held vector into `out` and returns true when it differs from `rules`
/// and is to be used.
fn hold_previous(
    p: &Params,
    ego: &State,
    obs: &[Obstacle],
    rules: &[i8],
    held: &[(u32, i8)],
    out: &mut [i8],
) -> bool {
    let mut differs = false;
    for ((o, &r), slot) in obs.iter().zip(rules).zip(out.iter_mut()) {
        let prev = held.iter().find(|(id, _)| *id == o.id).map(|&(_, l)| l);
        *slot = prev.unwrap_or(r);
        differs |= *slot != r;
    }
    if !differs || check_lambda(p, ego, obs, out).is_err() {
        return false;
    }
    if check_lambda(p, ego, obs, rules).is_err() {
        return true;
    }
    let (f_new, _) = free_space(p, ego, obs, rules);
    let (f_old, _) = free_space(p, ego, obs, out);
    f_new.is_finite() && f_old.is_finite() && f_new <= f_old + LAMBDA_SWITCH_GAIN * f_old.abs()
}

fn write_lambda(
    out: &mut ControlCommand,
    obs: &[Obstacle],
    lambdas: &[i8],
    source: u32,
    reason: u32,
) {
    for ((dst, o), &l) in out.lambda.iter_mut().zip(obs).zip(lambdas) {
        *dst = LambdaUsed {
            obstacle_id: o.id,
            lambda: l as i32,
            source,
            reason,
        };
    }
}

/// Whether the LLM's advice can be used (`LREASON_USED`, with its vector in `llm`) or why
/// not (`LREASON_*`).
#[allow(clippy::too_many_arguments)]
fn llm_reason(
    p: &Params,
    limits: &Limits,
    ego: &State,
    obs: &[Obstacle],
    advice: Option<&LambdaAdvice>,
    now_ns: u64,
    llm: &mut [i8],
    seen: &mut [bool; MAX_OBSTACLES],
) -> u32 {
    let Some(a) = advice else {
        return LREASON_NO_ADVICE;
    };
    if a.source != ADVICE_LLM {
        return LREASON_NOT_LLM;
    }
    if now_ns.saturating_sub(a.heartbeat_ns) > limits.advice_stale_ns {
        return LREASON_STALE;
    }
    // Exactly the frame's ids: same count, every frame id exactly once in the advice.
    if a.entries().len() != obs.len() {
        return LREASON_ID_MISMATCH;
    }
    *seen = [false; MAX_OBSTACLES];
    for e in a.entries() {
        let Some(i) = obs.iter().position(|o| o.id == e.obstacle_id) else {
            return LREASON_ID_MISMATCH;
        };
        match seen.get_mut(i) {
            Some(s) if !*s => *s = true,
            _ => return LREASON_ID_MISMATCH,
        }
        let v = match e.lambda {
            1 => 1i8,
            -1 => -1i8,
            _ => return LREASON_UNSAFE,
        };
        if let Some(slot) = llm.get_mut(i) {
            *slot = v;
        }
    }
    match check_lambda(p, ego, obs, llm) {
        Ok(()) => LREASON_USED,
        Err(LambdaIssue::Infeasible { .. }) => LREASON_INFEASIBLE,
        Err(LambdaIssue::ThroughObstacle { .. })
        | Err(LambdaIssue::InvalidValue { .. })
        | Err(LambdaIssue::WrongLength) => LREASON_UNSAFE,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::NoClock;
    use shm_types::OBJ_VALID;

    /// A frame whose count (from shared memory) exceeds `MAX_OBSTACLES` is read up to
    /// `MAX_OBSTACLES` entries and the excess is counted as dropped.
    #[test]
    fn declared_obstacles_beyond_capacity_are_counted() {
        let p = Params::default();
        let limits = Limits {
            frame_stale_ns: 100_000_000,
            advice_stale_ns: 500_000_000,
            occluded_keep_ns: 2_000_000_000,
            mrm_decel: 3.0,
            mrm_wn: MRM_LATERAL_WN,
            car: None,
        };
        let mut ctl = Controller::new(&p, &limits);
        // Every held entry is occluded for too long, so each is dropped too.
        let lost = ObjectState {
            age_ns: u64::MAX,
            ..ObjectState::default()
        };
        let frame = TrafficFrame {
            stamp_ns: 1_000,
            n_obstacles: (MAX_OBSTACLES + 4) as u32,
            ego: ObjectState {
                flags: OBJ_VALID,
                y: p.lane_centre(0),
                vx: 10.0,
                ..ObjectState::default()
            },
            obstacles: [lost; MAX_OBSTACLES],
            ..TrafficFrame::default()
        };
        let mut out = ControlCommand::default();
        ctl.step(Some(&frame), None, 1_000, &NoClock, &mut out);
        assert_eq!(out.n_obstacles, 0);
        assert_eq!(ctl.counters().obstacles_dropped, (MAX_OBSTACLES + 4) as u64);
    }
}
