//! The built-in traffic simulator: obstacles with scripts (constant speed, lane change,
//! IDM car-following), the ego integrated from the controller's command with the contract's
//! double integrator, and an emitter of real Vicon-format datagrams with noise and dropouts.
//!
//! One [`Simulator::step`] advances one Vicon period (`1 / vicon.rate_hz`). After
//! construction nothing allocates; nothing panics.
//!
//! The ego is the point mass (`[vehicle] model = "point_mass"`, the default) or a kinematic
//! bicycle (`"bicycle"`, `corra_core::vehicle`): the bicycle takes a car command
//! ([`Simulator::step_car`]), or, through [`Simulator::step`], the controller's command
//! whose plan the simulator's own tracking law turns into a car command (the car's
//! on-board controller).

use crate::datagram::{Encoder, Name, RawObject, name_from_str};
use crate::estimate::{Transform, wrap};
use crate::scenario::{Behaviour, Scenario, ScenarioError};
use corra_config::{Config, VehicleModel};
use corra_core::vehicle::{Bicycle, CarParams, CarState};
use shm_types::rng::Rng;
use shm_types::{
    CarCommand, ControlCommand, MAX_OBSTACLES, OBJ_VALID, ObjectState, SOURCE_SIM, TrafficFrame,
};

/// Most bytes of one emitted datagram.
pub const MAX_DATAGRAM_BYTES: usize = 65_507;

/// The simulator's generator for a scenario seed: splitmix64 started at
/// `seed ^ 0x9e37_79b9_7f4a_7c15` (the scenes and noise of a seed depend on this exact
/// sequence).
pub fn seeded_rng(seed: u64) -> Rng {
    Rng::splitmix64(seed ^ 0x9e37_79b9_7f4a_7c15)
}

#[derive(Debug, Clone, Copy)]
struct Vehicle {
    name: Name,
    id: u32,
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
    ax: f64,
    ay: f64,
    yaw: f64,
    length: f64,
}

impl Vehicle {
    fn state(&self) -> ObjectState {
        ObjectState {
            x: self.x,
            y: self.y,
            vx: self.vx,
            vy: self.vy,
            ax: self.ax,
            ay: self.ay,
            yaw: self.yaw,
            age_ns: 0,
            id: self.id,
            flags: OBJ_VALID,
        }
    }
}

#[derive(Debug, Clone)]
struct Obstacle {
    v: Vehicle,
    behaviour: Behaviour,
    /// y where a lane change starts (set at its start).
    lc_from: f64,
}

/// The bicycle ego and its last car command.
#[derive(Debug, Clone, Copy)]
struct Car {
    bicycle: Bicycle,
    /// The last car command and when it came.
    cmd: Option<CarCommand>,
    cmd_t: f64,
    steer_rate_steps: u64,
}

/// The traffic simulator.
pub struct Simulator {
    scenario: Scenario,
    dt: f64,
    step_count: u64,
    frame: u64,
    tf: Transform,
    rng: Rng,
    ego: Vehicle,
    obstacles: Vec<Obstacle>,
    /// Last new command (ux, uy) and when it came.
    cmd: Option<(f64, f64)>,
    cmd_seq: Option<u64>,
    cmd_t: f64,
    applied: (f64, f64),
    truth: TrafficFrame,
    buf: Vec<u8>,
    /// Footprint half-sums (ego + obstacle): (length, width) / 2.
    half_len: f64,
    half_wid: f64,
    collision_steps: u64,
    min_gap: f64,
    /// The bicycle ego (`[vehicle] model = "bicycle"`); `None`: the point mass.
    car: Option<Car>,
}

const EGO_ID: u32 = 0;

impl Simulator {
    /// A simulator of `scenario` under `cfg` (road checked against the config; the Vicon
    /// rate, transform and ego name come from `[vicon]`, footprints from `[ego]` and
    /// `[obstacles]`).
    pub fn new(scenario: &Scenario, cfg: &Config) -> Result<Self, ScenarioError> {
        scenario.check_against(cfg)?;
        let dt = 1.0 / cfg.vicon.rate_hz;
        let ego = Vehicle {
            name: name_from_str(&cfg.vicon.ego),
            id: EGO_ID,
            x: scenario.ego.x,
            y: scenario.lane_centre(scenario.ego.lane),
            vx: scenario.ego.speed,
            vy: 0.0,
            ax: 0.0,
            ay: 0.0,
            yaw: 0.0,
            length: cfg.ego.length,
        };
        let obstacles = scenario
            .obstacles
            .iter()
            .map(|o| Obstacle {
                v: Vehicle {
                    name: name_from_str(&o.name),
                    id: o.id,
                    x: o.x,
                    y: scenario.lane_centre(o.lane),
                    vx: o.speed,
                    vy: 0.0,
                    ax: 0.0,
                    ay: 0.0,
                    yaw: 0.0,
                    length: cfg.obstacles.length,
                },
                behaviour: o.behaviour.clone(),
                lc_from: scenario.lane_centre(o.lane),
            })
            .collect();
        let mut sim = Self {
            scenario: scenario.clone(),
            dt,
            step_count: 0,
            frame: u64::from(scenario.first_frame),
            tf: Transform::new(&cfg.vicon.transform),
            rng: seeded_rng(scenario.seed),
            ego,
            obstacles,
            cmd: None,
            cmd_seq: None,
            cmd_t: 0.0,
            applied: (0.0, 0.0),
            truth: TrafficFrame {
                source: SOURCE_SIM,
                ..TrafficFrame::default()
            },
            buf: vec![0u8; scenario.datagram_bytes.min(MAX_DATAGRAM_BYTES)],
            half_len: (cfg.ego.length + cfg.obstacles.length) / 2.0,
            half_wid: (cfg.ego.width + cfg.obstacles.width) / 2.0,
            collision_steps: 0,
            min_gap: f64::INFINITY,
            car: (cfg.vehicle.model == VehicleModel::Bicycle).then(|| {
                let params = CarParams::from_config(cfg);
                Car {
                    bicycle: Bicycle::new(
                        params,
                        CarState {
                            x: ego.x,
                            y: ego.y,
                            yaw: 0.0,
                            v: ego.vx,
                            steer: 0.0,
                        },
                    ),
                    cmd: None,
                    cmd_t: 0.0,
                    steer_rate_steps: 0,
                }
            }),
        };
        sim.fill_truth();
        Ok(sim)
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.step_count as f64 * self.dt
    }

    /// Vicon frame number of the current state, extended past 2^32 (the datagrams carry
    /// its low 32 bits, as the Tracker's counter wraps).
    pub fn frame(&self) -> u64 {
        self.frame
    }

    /// The step, s (one Vicon period).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// True once the scenario's duration has elapsed.
    pub fn done(&self) -> bool {
        self.time_s() >= self.scenario.duration_s
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Ground truth of the current state (road frame, ids, all `OBJ_VALID`; `seq` and
    /// `vicon_frame` are the frame number, `stamp_ns` is simulated time).
    pub fn truth(&self) -> &TrafficFrame {
        &self.truth
    }

    /// Footprint gap between the ego and the nearest obstacle now, m (axis-aligned
    /// rectangles of the `[ego]` and `[obstacles]` sizes: the larger of the longitudinal and
    /// lateral gaps; negative = overlap). Infinite without obstacles.
    pub fn gap(&self) -> f64 {
        self.obstacles
            .iter()
            .map(|o| {
                let dx = (o.v.x - self.ego.x).abs() - self.half_len;
                let dy = (o.v.y - self.ego.y).abs() - self.half_wid;
                dx.max(dy)
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// Smallest [`Simulator::gap`] seen after any step so far, m.
    pub fn min_gap(&self) -> f64 {
        self.min_gap
    }

    /// Steps after which the ego overlapped an obstacle (ground truth).
    pub fn collision_steps(&self) -> u64 {
        self.collision_steps
    }

    /// The acceleration applied to the ego in the last step (after lag and noise).
    pub fn applied_command(&self) -> (f64, f64) {
        self.applied
    }

    /// Whether the ego is the bicycle.
    pub fn is_car(&self) -> bool {
        self.car.is_some()
    }

    /// The bicycle's state (`None` for the point mass).
    pub fn car_state(&self) -> Option<CarState> {
        self.car.map(|c| c.bicycle.state)
    }

    /// The bicycle's parameters (`None` for the point mass).
    pub fn car_params(&self) -> Option<CarParams> {
        self.car.map(|c| c.bicycle.params)
    }

    /// Steps in which the bicycle's steering rate limit held the steering back (0 for the
    /// point mass).
    pub fn steer_rate_limited_steps(&self) -> u64 {
        self.car.map_or(0, |c| c.steer_rate_steps)
    }

    /// Steps simulated so far.
    pub fn steps(&self) -> u64 {
        self.step_count
    }

    /// Advances one Vicon period. `command` is the controller's newest command, if any (the
    /// same command may be passed again: a new one is recognised by its `seq`).
    ///
    /// Point mass: zero acceleration before the first command; afterwards the last command
    /// is held; when no new command came for `command.timeout_s`, it brakes at
    /// `command.timeout_decel` to a stop and damps its lateral speed. The speed never goes
    /// below zero (no reversing).
    ///
    /// Bicycle: a new command's car command (`ControlCommand::car`, which the controller's
    /// tracking law computed from its plan) is applied as by [`Simulator::step_car`]; one
    /// with validity 0 makes the car brake.
    pub fn step(&mut self, command: Option<&ControlCommand>) -> &TrafficFrame {
        let t = self.time_s();
        if self.car.is_some() {
            let mut new = None;
            if let Some(c) = command
                && self.cmd_seq != Some(c.seq)
            {
                self.cmd_seq = Some(c.seq);
                new = Some(c.car);
            }
            return self.step_car(new.as_ref());
        }
        let dt = self.dt;
        if let Some(c) = command
            && self.cmd_seq != Some(c.seq)
            && c.ux.is_finite()
            && c.uy.is_finite()
        {
            self.cmd_seq = Some(c.seq);
            self.cmd = Some((c.ux, c.uy));
            self.cmd_t = t;
        }
        let target = match self.cmd {
            None => (0.0, 0.0),
            Some(u) if t - self.cmd_t <= self.scenario.command.timeout_s => u,
            Some(_) => {
                let b = self.scenario.command.timeout_decel;
                (
                    -(self.ego.vx / dt).min(b).max(0.0),
                    (-self.ego.vy / dt).clamp(-b, b),
                )
            }
        };
        let lag = self.scenario.noise.actuation_lag_s;
        if lag > 0.0 {
            let k = 1.0 - (-dt / lag).exp();
            self.applied.0 += (target.0 - self.applied.0) * k;
            self.applied.1 += (target.1 - self.applied.1) * k;
        } else {
            self.applied = target;
        }
        let sigma = self.scenario.noise.actuation_noise;
        let (mut ux, mut uy) = self.applied;
        if sigma > 0.0 {
            ux += sigma * self.rng.normal();
            uy += sigma * self.rng.normal();
        }

        self.step_obstacles(t);

        // Ego: the contract's double integrator, no reversing.
        let e = &mut self.ego;
        if e.vx + ux * dt < 0.0 {
            ux = -e.vx / dt;
        }
        e.x += e.vx * dt + ux * dt * dt / 2.0;
        e.y += e.vy * dt + uy * dt * dt / 2.0;
        e.vx += ux * dt;
        e.vy += uy * dt;
        e.ax = ux;
        e.ay = uy;
        if e.vx.hypot(e.vy) > 1e-6 {
            e.yaw = e.vy.atan2(e.vx);
        }
        self.finish_step()
    }

    /// Advances one Vicon period with the bicycle ego. `command` is a car command received
    /// in this period (`None`: nothing new). The command is held; before the first one the
    /// car keeps its speed and steering; when the command is invalid (`valid = 0`) or no
    /// new one came for `command.timeout_s`, it brakes at `command.timeout_decel` to a stop
    /// with the steering held. The acceleration goes through the scenario's actuation lag
    /// and noise (as the point mass's `ux`); the steering through the car's rate and angle
    /// limits (its actuator, no added noise).
    ///
    /// With the point mass a car command is applied as the acceleration along the heading
    /// plus the lateral acceleration `v^2 tan(steer) / L` of the full-scale wheelbase (a
    /// point mass has no wheelbase) through [`Simulator::step`]'s model.
    pub fn step_car(&mut self, command: Option<&CarCommand>) -> &TrafficFrame {
        let t = self.time_s();
        let dt = self.dt;
        let Some(mut car) = self.car else {
            return self.step_point_mass_with_car(command);
        };
        if let Some(c) = command {
            car.cmd = Some(*c);
            car.cmd_t = t;
        }
        let s = car.bicycle.state;
        let usable = |c: &CarCommand| c.valid == 1 && c.accel.is_finite() && c.steer.is_finite();
        let (accel, steer) = match car.cmd {
            None => (0.0, s.steer),
            Some(c) if usable(&c) && t - car.cmd_t <= self.scenario.command.timeout_s => {
                (c.accel, c.steer)
            }
            Some(_) => {
                let b = self.scenario.command.timeout_decel;
                (-(s.v / dt).min(b).max(0.0), s.steer)
            }
        };
        let lag = self.scenario.noise.actuation_lag_s;
        if lag > 0.0 {
            let k = 1.0 - (-dt / lag).exp();
            self.applied.0 += (accel - self.applied.0) * k;
        } else {
            self.applied.0 = accel;
        }
        self.applied.1 = 0.0;
        let sigma = self.scenario.noise.actuation_noise;
        let mut a = self.applied.0;
        if sigma > 0.0 {
            a += sigma * self.rng.normal();
        }

        self.step_obstacles(t);

        let a = car.bicycle.step(dt, a, steer);
        car.steer_rate_steps += u64::from(car.bicycle.last_limits().steer_rate);
        let s = car.bicycle.state;
        let p = car.bicycle.params;
        let (vx, vy) = s.velocity();
        let lat = s.v * s.v * s.steer.tan() / p.wheelbase;
        let (c, sn) = (s.yaw.cos(), s.yaw.sin());
        let e = &mut self.ego;
        e.x = s.x;
        e.y = s.y;
        e.vx = vx;
        e.vy = vy;
        e.ax = a * c - lat * sn;
        e.ay = a * sn + lat * c;
        e.yaw = s.yaw;
        self.car = Some(car);
        self.finish_step()
    }

    fn step_point_mass_with_car(&mut self, command: Option<&CarCommand>) -> &TrafficFrame {
        let Some(c) = command else {
            return self.step(None);
        };
        let e = &self.ego;
        let v2 = e.vx * e.vx + e.vy * e.vy;
        let lat = v2 * c.steer.tan() / CarParams::full_scale().wheelbase;
        let (cy, sy) = (e.yaw.cos(), e.yaw.sin());
        let cmd = ControlCommand {
            seq: self.cmd_seq.map_or(1, |s| s.wrapping_add(1)),
            ux: if c.valid == 1 {
                c.accel * cy - lat * sy
            } else {
                f64::NAN
            },
            uy: if c.valid == 1 {
                c.accel * sy + lat * cy
            } else {
                f64::NAN
            },
            ..ControlCommand::default()
        };
        self.step(Some(&cmd))
    }

    /// The step's end: counters, collision check, the truth frame.
    fn finish_step(&mut self) -> &TrafficFrame {
        self.step_count += 1;
        self.frame += 1;
        let gap = self.gap();
        self.min_gap = self.min_gap.min(gap);
        if gap < 0.0 {
            self.collision_steps += 1;
        }
        self.fill_truth();
        &self.truth
    }

    /// The obstacles' step from time `t`.
    fn step_obstacles(&mut self, t: f64) {
        let dt = self.dt;
        // Obstacles: accelerations from the state at the start of the step.
        let mut snapshot = [(0.0f64, 0.0f64, 0.0f64, 0.0f64); MAX_OBSTACLES + 1];
        let n = self.obstacles.len().min(MAX_OBSTACLES);
        if let Some(s) = snapshot.get_mut(0) {
            *s = (self.ego.x, self.ego.y, self.ego.vx, self.ego.length);
        }
        for (s, o) in snapshot.iter_mut().skip(1).zip(self.obstacles.iter()) {
            *s = (o.v.x, o.v.y, o.v.vx, o.v.length);
        }
        let lane_w = self.scenario.road.lane_width;
        let t_next = t + dt;
        for (i, o) in self.obstacles.iter_mut().enumerate().take(n) {
            let v = &mut o.v;
            match &o.behaviour {
                Behaviour::Constant => {
                    v.ax = 0.0;
                    v.x += v.vx * dt;
                }
                Behaviour::LaneChange {
                    at_s,
                    to_lane,
                    duration_s,
                } => {
                    v.ax = 0.0;
                    v.x += v.vx * dt;
                    let y1 = (*to_lane as f64 + 0.5) * lane_w;
                    if t < *at_s {
                        o.lc_from = v.y;
                    }
                    let s = ((t_next - at_s) / duration_s).clamp(0.0, 1.0);
                    let pi = std::f64::consts::PI;
                    let y0 = o.lc_from;
                    let new_y = y0 + (y1 - y0) * (1.0 - (pi * s).cos()) / 2.0;
                    let in_change = t_next > *at_s && s < 1.0;
                    v.vy = if in_change {
                        (y1 - y0) * pi * (pi * s).sin() / (2.0 * duration_s)
                    } else {
                        0.0
                    };
                    v.ay = if in_change {
                        (y1 - y0) * pi * pi * (pi * s).cos() / (2.0 * duration_s * duration_s)
                    } else {
                        0.0
                    };
                    v.y = new_y;
                }
                Behaviour::Idm {
                    desired_speed,
                    time_headway_s,
                    min_gap,
                    accel,
                    decel,
                } => {
                    // Nearest vehicle ahead in the same lane (ego at index 0).
                    let mut lead: Option<(f64, f64)> = None;
                    for (j, &(x, y, vx, len)) in snapshot.iter().enumerate().take(n + 1) {
                        if j == i + 1 || (y - v.y).abs() >= lane_w / 2.0 || x <= v.x {
                            continue;
                        }
                        let gap = x - v.x - (len + v.length) / 2.0;
                        if lead.is_none_or(|(g, _)| gap < g) {
                            lead = Some((gap, vx));
                        }
                    }
                    let a = idm_accel(
                        v.vx,
                        lead,
                        *desired_speed,
                        *time_headway_s,
                        *min_gap,
                        *accel,
                        *decel,
                    );
                    let v_new = (v.vx + a * dt).max(0.0);
                    v.ax = (v_new - v.vx) / dt;
                    v.x += 0.5 * (v.vx + v_new) * dt;
                    v.vx = v_new;
                }
            }
            if v.vx.hypot(v.vy) > 1e-6 {
                v.yaw = v.vy.atan2(v.vx);
            }
        }
    }

    fn fill_truth(&mut self) {
        self.truth.ego = self.ego.state();
        let mut n = 0;
        for (slot, o) in self.truth.obstacles.iter_mut().zip(self.obstacles.iter()) {
            *slot = o.v.state();
            n += 1;
        }
        self.truth.n_obstacles = n as u32;
        self.truth.seq = self.frame;
        self.truth.vicon_frame = self.frame;
        self.truth.stamp_ns = (self.time_s() * 1e9) as u64;
    }

    /// Emits the current state as Vicon datagrams (ego first, then obstacles, split into
    /// datagrams of at most `datagram_bytes`), with the scenario's measurement noise,
    /// per-object dropouts and frame loss. Each datagram is passed to `sink`.
    pub fn emit(&mut self, sink: &mut impl FnMut(&[u8])) {
        let noise = self.scenario.noise.clone();
        if noise.frame_loss > 0.0 && self.rng.uniform() < noise.frame_loss {
            return;
        }
        // The Tracker's u32 counter: wraps from 0xFFFF_FFFF to 0 (truncation intended).
        let frame = self.frame as u32;
        let mut objects = [None::<RawObject>; MAX_OBSTACLES + 1];
        let vehicles = std::iter::once(&self.ego).chain(self.obstacles.iter().map(|o| &o.v));
        for (slot, v) in objects.iter_mut().zip(vehicles) {
            if noise.dropout > 0.0 && self.rng.uniform() < noise.dropout {
                continue;
            }
            let (mut x, mut y, mut yaw) = (v.x, v.y, v.yaw);
            if noise.position_m > 0.0 {
                x += noise.position_m * self.rng.normal();
                y += noise.position_m * self.rng.normal();
            }
            if noise.yaw_rad > 0.0 {
                yaw = wrap(yaw + noise.yaw_rad * self.rng.normal());
            }
            let (wx, wy) = self.tf.to_world(x, y);
            *slot = Some(RawObject {
                name: v.name,
                translation_mm: [wx, wy, 0.0],
                rotation_rad: self.tf.yaw_to_world(yaw),
            });
        }
        let mut pending = objects.iter().flatten().peekable();
        while pending.peek().is_some() {
            let Some(mut enc) = Encoder::new(&mut self.buf, frame) else {
                return;
            };
            while let Some(o) = pending.peek() {
                if !enc.push_object(o) {
                    break;
                }
                pending.next();
            }
            if enc.is_empty() {
                return;
            }
            sink(enc.finish());
        }
    }
}

/// IDM acceleration for speed `v` behind `lead` = (bumper gap, leader speed).
pub fn idm_accel(
    v: f64,
    lead: Option<(f64, f64)>,
    v0: f64,
    headway: f64,
    s0: f64,
    a: f64,
    b: f64,
) -> f64 {
    let free = 1.0 - (v / v0).powi(4);
    let interaction = match lead {
        None => 0.0,
        Some((gap, _)) if gap <= 1e-3 => return -9.0,
        Some((gap, vl)) => {
            let s_star = s0 + (v * headway + v * (v - vl) / (2.0 * (a * b).sqrt())).max(0.0);
            (s_star / gap).powi(2)
        }
    };
    (a * (free - interaction)).max(-9.0)
}

#[cfg(test)]
mod tests;
