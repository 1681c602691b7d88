//! A car under the plan: the kinematic bicycle model the simulator drives in place of the
//! point mass, the car's limits ([`CarParams`], two presets), and the tracking law
//! ([`Tracker`]) that turns the planner's double-integrator plan into a
//! [`shm_types::CarCommand`] (acceleration, steering angle, speed set-point) the car can
//! execute. No I/O, no allocation: [`Tracker::track`] and [`Bicycle::step`] only read their
//! arguments and write plain numbers. See `docs/vehicle.md`.
//!
//! Reference point: the **rear axle's midpoint**. Its velocity always points along the
//! heading (no side slip in the kinematic model), so it is the flat output of the bicycle:
//! a planned (x, y, vx, vy) trajectory gives the car's heading `atan2(vy, vx)`, speed
//! `|v|` and steering angle `atan(L * kappa)` with the path curvature
//! `kappa = (vx*ay - vy*ax) / |v|^3`, exactly. The state estimate (Vicon) is taken at the
//! same point: the Vicon object's origin is placed over the rear axle.

use shm_types::CarCommand;

/// A car's geometry and actuator limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarParams {
    /// Distance between the axles L, m.
    pub wheelbase: f64,
    /// Largest front-wheel steering angle (both sides), rad.
    pub steer_max: f64,
    /// Largest steering rate (both directions), rad/s.
    pub steer_rate_max: f64,
    /// Strongest braking (negative), m/s^2.
    pub accel_min: f64,
    /// Strongest acceleration, m/s^2.
    pub accel_max: f64,
    /// Largest lateral acceleration v^2 tan(steer) / L the tracking law commands, m/s^2.
    pub lat_accel_max: f64,
}

impl CarParams {
    /// A mid-size passenger car on the full-scale road of `configs/full_scale.toml`:
    ///
    /// - wheelbase 2.7 m: a 4.5 m long car (the `[ego]` length) has a wheelbase of about
    ///   60 % of its length (2.6-2.9 m for mid-size saloons);
    /// - front-wheel steering angle +-0.6 rad (34 deg): a road car's largest road-wheel
    ///   angle is 30-40 deg (turning circles of 10.5-12 m at this wheelbase);
    /// - steering rate 0.7 rad/s at the road wheels: about 10 rad/s (570 deg/s) at the
    ///   steering wheel with a 15:1 ratio, the fast end of a driver's or an electric power
    ///   steering's rate;
    /// - acceleration -5..3 m/s^2: the `[ego] ux_min / ux_max` the planner already uses;
    /// - lateral acceleration 4 m/s^2 (0.4 g): the comfort-and-margin limit of road-car
    ///   automation (the `uy_min / uy_max = -+4` suggested in `configs/full_scale.toml`);
    ///   a dry road's tyres give about 8 m/s^2.
    pub const fn full_scale() -> Self {
        Self {
            wheelbase: 2.7,
            steer_max: 0.6,
            steer_rate_max: 0.7,
            accel_min: -5.0,
            accel_max: 3.0,
            lat_accel_max: 4.0,
        }
    }

    /// The 1:25 robotic cars of the scaled city (`configs/scaled_city.toml`): the same
    /// kinematic scaling as the scaled road (lengths, speeds and accelerations / 25, time
    /// unchanged), so angles and rates keep their full-scale values and every manoeuvre is
    /// the full-scale one shrunk:
    ///
    /// - wheelbase 0.108 m = 2.7 / 25 (0.6 of the 0.18 m `[ego]` length);
    /// - steering +-0.6 rad and 0.7 rad/s as at full scale (a hobby servo is faster,
    ///   0.1-0.2 s per 60 deg: the limit is the scaled car's, not the servo's);
    /// - acceleration -0.2..0.12 m/s^2: the file's `[ego] ux_min / ux_max`;
    /// - lateral acceleration 0.16 m/s^2 = 4 / 25.
    pub const fn scale_1_25() -> Self {
        Self {
            wheelbase: 2.7 / 25.0,
            steer_max: 0.6,
            steer_rate_max: 0.7,
            accel_min: -0.2,
            accel_max: 0.12,
            lat_accel_max: 4.0 / 25.0,
        }
    }

    /// The largest steering angle at speed `v` (the steering limit and the lateral
    /// acceleration limit `v^2 tan(steer) / L <= lat_accel_max`), rad.
    pub fn steer_limit(&self, v: f64) -> f64 {
        let v2 = v * v;
        if v2 <= 0.0 {
            return self.steer_max;
        }
        (self.wheelbase * self.lat_accel_max / v2)
            .atan()
            .min(self.steer_max)
    }
}

#[cfg(feature = "config")]
impl CarParams {
    /// The car of `c.vehicle`: its preset with the keys the file sets (validated by
    /// `Config::load`).
    pub fn from_config(c: &corra_config::Config) -> Self {
        let v = &c.vehicle;
        let base = match v.preset {
            corra_config::VehiclePreset::FullScale => Self::full_scale(),
            corra_config::VehiclePreset::Scale1_25 => Self::scale_1_25(),
        };
        Self {
            wheelbase: v.wheelbase.unwrap_or(base.wheelbase),
            steer_max: v.steer_max.unwrap_or(base.steer_max),
            steer_rate_max: v.steer_rate_max.unwrap_or(base.steer_rate_max),
            accel_min: v.accel_min.unwrap_or(base.accel_min),
            accel_max: v.accel_max.unwrap_or(base.accel_max),
            lat_accel_max: v.lat_accel_max.unwrap_or(base.lat_accel_max),
        }
    }

    /// The plan's lateral acceleration box of `c`: `[ego] uy_min / uy_max` where set; with
    /// `vehicle.model = "bicycle"` and `vehicle.bound_lateral_acceleration` (off by default)
    /// the unset ones are `-+lat_accel_max`; otherwise unbounded.
    pub fn uy_box(c: &corra_config::Config) -> (f64, f64) {
        let lat = match c.vehicle.model {
            corra_config::VehicleModel::Bicycle if c.vehicle.bound_lateral_acceleration => {
                Self::from_config(c).lat_accel_max
            }
            _ => f64::INFINITY,
        };
        (c.ego.uy_min.unwrap_or(-lat), c.ego.uy_max.unwrap_or(lat))
    }
}

impl Default for CarParams {
    fn default() -> Self {
        Self::full_scale()
    }
}

/// The kinematic bicycle's state at the rear axle's midpoint.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CarState {
    /// Position in the road frame, m.
    pub x: f64,
    pub y: f64,
    /// Heading, rad (0 = along +x, positive = towards +y).
    pub yaw: f64,
    /// Speed along the heading, m/s (never negative: no reversing).
    pub v: f64,
    /// Front-wheel steering angle, rad (positive turns towards +y).
    pub steer: f64,
}

impl CarState {
    /// The road-frame velocity (v cos yaw, v sin yaw).
    pub fn velocity(&self) -> (f64, f64) {
        (self.v * self.yaw.cos(), self.v * self.yaw.sin())
    }
}

/// What limited the last [`Bicycle::step`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StepLimits {
    /// The steering rate limit held the steering angle back.
    pub steer_rate: bool,
    /// The steering angle limit clipped the command.
    pub steer_angle: bool,
    /// The acceleration limits clipped the command.
    pub accel: bool,
}

/// The kinematic bicycle: `x' = v cos yaw`, `y' = v sin yaw`, `yaw' = v tan(steer) / L`,
/// `v' = accel`, the steering angle driven towards its command at the rate limit.
///
/// Integration of one step: the steering actuator is a pure rate limit, applied at the
/// start of the step (the angle moves towards the clipped command by at most
/// `steer_rate_max * dt` and holds over the step); the acceleration (clipped to the limits)
/// is constant over the step, the speed stops at 0. With constant steering the path has
/// constant curvature `tan(steer) / L` whatever the speed profile, so the step is exact:
/// the arc length `s` from the speed, then the chord of the arc (a straight line at zero
/// steering).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bicycle {
    pub params: CarParams,
    pub state: CarState,
    last: StepLimits,
}

/// sin(u) / u, continuous at 0.
fn sinc(u: f64) -> f64 {
    if u.abs() < 1e-4 {
        1.0 - u * u / 6.0
    } else {
        u.sin() / u
    }
}

/// `a` wrapped into (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let w = a - tau * (a / tau).round();
    if w <= -std::f64::consts::PI {
        w + tau
    } else {
        w
    }
}

impl Bicycle {
    pub fn new(params: CarParams, state: CarState) -> Self {
        Self {
            params,
            state,
            last: StepLimits::default(),
        }
    }

    /// What limited the last step.
    pub fn last_limits(&self) -> StepLimits {
        self.last
    }

    /// Advances `dt` s with acceleration command `accel_cmd` (m/s^2) and steering command
    /// `steer_cmd` (rad), both clipped to the limits; non-finite commands count as 0.
    /// Returns the acceleration applied (after the stop at zero speed: the mean over the
    /// step).
    pub fn step(&mut self, dt: f64, accel_cmd: f64, steer_cmd: f64) -> f64 {
        let p = &self.params;
        let dt = if dt.is_finite() { dt.max(0.0) } else { 0.0 };
        let accel_cmd = if accel_cmd.is_finite() {
            accel_cmd
        } else {
            0.0
        };
        let steer_cmd = if steer_cmd.is_finite() {
            steer_cmd
        } else {
            0.0
        };
        let a = accel_cmd.clamp(p.accel_min, p.accel_max);
        let target = steer_cmd.clamp(-p.steer_max, p.steer_max);
        let max_move = p.steer_rate_max * dt;
        let want = target - self.state.steer;
        let moved = want.clamp(-max_move, max_move);
        self.last = StepLimits {
            steer_rate: want.abs() > max_move + 1e-12,
            steer_angle: target != steer_cmd,
            accel: a != accel_cmd,
        };
        let s = &mut self.state;
        s.steer = (s.steer + moved).clamp(-p.steer_max, p.steer_max);
        // Arc length and the new speed (stopping at 0 within the step).
        let (arc, v1) = if s.v + a * dt >= 0.0 {
            (s.v * dt + 0.5 * a * dt * dt, s.v + a * dt)
        } else {
            // a < 0 here; the car stops after v / |a|.
            (s.v * s.v / (-2.0 * a), 0.0)
        };
        let kappa = s.steer.tan() / p.wheelbase;
        let turn = kappa * arc;
        let chord = arc * sinc(turn / 2.0);
        let mid = s.yaw + turn / 2.0;
        s.x += chord * mid.cos();
        s.y += chord * mid.sin();
        s.yaw = wrap_angle(s.yaw + turn);
        let applied = if dt > 0.0 { (v1 - s.v) / dt } else { 0.0 };
        s.v = v1;
        applied
    }
}

/// Which feedback corrects the feedforward (`docs/vehicle.md` has the measured
/// comparison).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Feedback {
    /// Stanley-type: `-heading_error - atan(k e / (v_soft + v))` of the rear axle's
    /// cross-track error `e`, added to the curvature feedforward. (Stanley's original
    /// front-axle error and front-axle heading already steer the path's curvature, so with
    /// the feedforward added it steered twice the curve: 7 cm lateral error in the 3.5 m
    /// lane change against 1.3 cm at the rear axle.) Linearised at speed v:
    /// `e'' + (v/L) e' + (k v/L) e = 0`, at 20 m/s and k = 2: 5.4 rad/s, damping 0.68.
    #[default]
    Stanley,
    /// Pure pursuit: the arc through a point `lookahead` ahead along the plan (no
    /// feedforward: the arc already bends with the path).
    PurePursuit,
}

/// The tracking law's gains.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackGains {
    pub feedback: Feedback,
    /// Stanley cross-track gain k, 1/s.
    pub stanley_k: f64,
    /// Stanley softening speed, m/s (keeps the gain finite at standstill).
    pub stanley_soft_speed: f64,
    /// Pure-pursuit look-ahead: `max(lookahead_min, lookahead_time * v)`, s and m.
    pub lookahead_time: f64,
    pub lookahead_min: f64,
    /// Speed feedback: `accel = accel_ff + speed_k * (v_ref - v)`, 1/s.
    pub speed_k: f64,
}

impl TrackGains {
    /// The gains for `params`: speeds and lengths scale with the wheelbase (the same
    /// behaviour at 1:25 after kinematic scaling). Stanley k = 2/s (the loop's natural
    /// frequency sqrt(k v / L) = 5.4 rad/s at 20 m/s, damping 0.68), softening speed
    /// 1 m/s x scale; pure-pursuit look-ahead 0.8 s of travel, at least 2 wheelbases;
    /// speed gain 1/s.
    pub fn for_car(params: &CarParams) -> Self {
        let scale = params.wheelbase / CarParams::full_scale().wheelbase;
        Self {
            feedback: Feedback::Stanley,
            stanley_k: 2.0,
            stanley_soft_speed: 1.0 * scale,
            lookahead_time: 0.8,
            lookahead_min: 2.0 * params.wheelbase,
            speed_k: 1.0,
        }
    }
}

/// The reference on the plan nearest to a point.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Reference {
    /// Plan time of the reference point, s from the plan's first row.
    pub t: f64,
    /// Planned position, velocity and acceleration there.
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    pub ax: f64,
    pub ay: f64,
    /// Signed distance of the point from the planned path, m (positive = to the left of
    /// the direction of travel, towards +y on a road heading +x).
    pub lateral: f64,
}

impl Reference {
    pub fn speed(&self) -> f64 {
        self.vx.hypot(self.vy)
    }
}

/// The result of one [`Tracker::track`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Tracking {
    pub command: CarCommand,
    /// The car's (rear axle) signed distance from the planned path, m (0 when invalid).
    pub lateral_error: f64,
    /// Car heading minus the planned heading at the reference, wrapped, rad (0 when
    /// invalid or the planned speed is ~0).
    pub heading_error: f64,
}

/// Speeds below this (m/s x the car's scale) have no heading.
const STILL: f64 = 1e-3;

/// The tracking law: curvature and tangential-acceleration feedforward along the plan,
/// with Stanley (default) or pure-pursuit feedback; the command within [`CarParams`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tracker {
    pub params: CarParams,
    pub gains: TrackGains,
}

/// Whether a plan is usable: at least 2 states, one control per step, all finite, a
/// positive finite step.
fn plan_ok(states: &[[f64; 4]], controls: &[[f64; 2]], dt: f64) -> bool {
    states.len() >= 2
        && controls.len() + 1 >= states.len()
        && dt.is_finite()
        && dt > 0.0
        && states.iter().flatten().all(|v| v.is_finite())
        && controls
            .iter()
            .take(states.len() - 1)
            .flatten()
            .all(|v| v.is_finite())
}

/// The plan's state at time `tau` into segment `k` (exact for the double integrator).
fn on_segment(s: &[f64; 4], u: &[f64; 2], tau: f64) -> Reference {
    Reference {
        t: 0.0,
        x: s[0] + s[2] * tau + 0.5 * u[0] * tau * tau,
        y: s[1] + s[3] * tau + 0.5 * u[1] * tau * tau,
        vx: s[2] + u[0] * tau,
        vy: s[3] + u[1] * tau,
        ax: u[0],
        ay: u[1],
        lateral: 0.0,
    }
}

/// The point of the plan nearest to (px, py): the nearest point of the polyline of the
/// planned positions, refined on the segment's exact (quadratic) path; the signed distance
/// is measured from the refined point along the planned velocity's normal.
pub fn nearest(states: &[[f64; 4]], controls: &[[f64; 2]], dt: f64, px: f64, py: f64) -> Reference {
    let mut best = (f64::INFINITY, 0usize, 0.0f64);
    let segments = states.len().saturating_sub(1).min(controls.len());
    for (k, w) in states.windows(2).take(segments).enumerate() {
        let (a, b) = (&w[0], &w[1]);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len2 = dx * dx + dy * dy;
        let f = if len2 > 0.0 {
            (((px - a[0]) * dx + (py - a[1]) * dy) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (qx, qy) = (a[0] + f * dx, a[1] + f * dy);
        let d2 = (px - qx).powi(2) + (py - qy).powi(2);
        if d2 < best.0 {
            best = (d2, k, f);
        }
    }
    let (_, k, f) = best;
    let (Some(s), Some(u)) = (states.get(k), controls.get(k)) else {
        return Reference::default();
    };
    // One Newton step on the exact segment path (the polyline's parameter as the start).
    let mut tau = f * dt;
    let r = on_segment(s, u, tau);
    let (ex, ey) = (r.x - px, r.y - py);
    let g = ex * r.vx + ey * r.vy;
    let h = r.vx * r.vx + r.vy * r.vy + ex * r.ax + ey * r.ay;
    if h > 0.0 {
        tau = (tau - g / h).clamp(0.0, dt);
    }
    let mut r = on_segment(s, u, tau);
    r.t = k as f64 * dt + tau;
    let sp = r.speed();
    r.lateral = if sp > STILL {
        (r.vx * (py - r.y) - r.vy * (px - r.x)) / sp
    } else {
        0.0
    };
    r
}

/// The plan's state at plan time `t` (clamped to the plan), exact for the double
/// integrator.
pub fn at_time(states: &[[f64; 4]], controls: &[[f64; 2]], dt: f64, t: f64) -> Reference {
    let segments = states.len().saturating_sub(1).min(controls.len());
    if segments == 0 || dt.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return Reference::default();
    }
    let t = t.clamp(0.0, segments as f64 * dt);
    let k = ((t / dt).floor() as usize).min(segments - 1);
    let (Some(s), Some(u)) = (states.get(k), controls.get(k)) else {
        return Reference::default();
    };
    let mut r = on_segment(s, u, t - k as f64 * dt);
    r.t = t;
    r
}

impl Tracker {
    /// The tracker with [`TrackGains::for_car`].
    pub fn new(params: CarParams) -> Self {
        Self {
            params,
            gains: TrackGains::for_car(&params),
        }
    }

    /// The heading error of `car` against the plan at `r`, rad (0 when the plan stands).
    fn heading_error(car: &CarState, r: &Reference) -> f64 {
        if r.speed() > STILL {
            wrap_angle(car.yaw - r.vy.atan2(r.vx))
        } else {
            0.0
        }
    }

    /// The lateral and heading errors of `car` against the plan (nearest point), without a
    /// command: (m, rad). (0, 0) for an unusable plan.
    pub fn errors(
        &self,
        states: &[[f64; 4]],
        controls: &[[f64; 2]],
        dt: f64,
        car: &CarState,
    ) -> (f64, f64) {
        if !plan_ok(states, controls, dt) {
            return (0.0, 0.0);
        }
        let r = nearest(states, controls, dt, car.x, car.y);
        (r.lateral, Self::heading_error(car, &r))
    }

    /// The command for `car` to follow the plan (`states`: rows [x, y, vx, vy] 0..=N of the
    /// rear axle's planned motion; `controls`: [ux, uy] rows 0..N; step `dt`), within the
    /// limits of [`CarParams`]. `valid = 0` (and zero acceleration, steering held) when the
    /// plan has fewer than 2 rows, too few controls, a non-finite value or a bad step.
    ///
    /// Reference: the nearest point of the plan to the rear axle. Feedforward there:
    /// `steer_ff = atan(L kappa)`, `accel_ff` = the planned tangential acceleration.
    /// Feedback: [`Feedback`]; speed: `speed_k (v_ref - v)`. The steering is clipped to
    /// [`CarParams::steer_limit`] at the car's speed; `speed` is the planned speed one plan
    /// step after the reference.
    pub fn track(
        &self,
        states: &[[f64; 4]],
        controls: &[[f64; 2]],
        dt: f64,
        car: &CarState,
    ) -> Tracking {
        let p = &self.params;
        let g = &self.gains;
        let car_ok = [car.x, car.y, car.yaw, car.v, car.steer]
            .iter()
            .all(|v| v.is_finite());
        if !car_ok || !plan_ok(states, controls, dt) {
            return Tracking {
                command: CarCommand {
                    steer: if car.steer.is_finite() {
                        car.steer.clamp(-p.steer_max, p.steer_max)
                    } else {
                        0.0
                    },
                    ..CarCommand::default()
                },
                ..Tracking::default()
            };
        }
        let r = nearest(states, controls, dt, car.x, car.y);
        let v_ref = r.speed();
        let heading_error = Self::heading_error(car, &r);
        let (accel_ff, steer_ff) = if v_ref > STILL * p.wheelbase {
            let a_t = (r.vx * r.ax + r.vy * r.ay) / v_ref;
            let kappa = (r.vx * r.ay - r.vy * r.ax) / (v_ref * v_ref * v_ref);
            (a_t, (p.wheelbase * kappa).atan())
        } else {
            // A standing plan: its acceleration along the car's heading.
            (r.ax * car.yaw.cos() + r.ay * car.yaw.sin(), 0.0)
        };
        let v = car.v.max(0.0);
        let steer = match g.feedback {
            Feedback::Stanley => {
                steer_ff
                    - heading_error
                    - (g.stanley_k * r.lateral / (g.stanley_soft_speed + v)).atan()
            }
            Feedback::PurePursuit => {
                let ld = (g.lookahead_time * v).max(g.lookahead_min);
                let target = self.lookahead_point(states, controls, dt, &r, ld);
                let (dx, dy) = (target.0 - car.x, target.1 - car.y);
                let d = dx.hypot(dy);
                if d > 1e-9 {
                    let alpha = wrap_angle(dy.atan2(dx) - car.yaw);
                    (2.0 * p.wheelbase * alpha.sin() / d).atan()
                } else {
                    steer_ff
                }
            }
        };
        let lim = p.steer_limit(v);
        let steer = (if steer.is_finite() { steer } else { 0.0 }).clamp(-lim, lim);
        let accel = accel_ff + g.speed_k * (v_ref - v);
        let accel = (if accel.is_finite() { accel } else { 0.0 }).clamp(p.accel_min, p.accel_max);
        let ahead = at_time(states, controls, dt, r.t + dt);
        let speed = ahead.speed();
        Tracking {
            command: CarCommand {
                accel,
                steer,
                speed: if speed.is_finite() { speed } else { 0.0 },
                valid: 1,
                _pad: 0,
            },
            lateral_error: r.lateral,
            heading_error,
        }
    }

    /// The point `ld` m (straight-line distance from the reference point's projection,
    /// approximated by the planned arc length) ahead of `r` along the plan; the plan's last
    /// point if it is shorter.
    fn lookahead_point(
        &self,
        states: &[[f64; 4]],
        controls: &[[f64; 2]],
        dt: f64,
        r: &Reference,
        ld: f64,
    ) -> (f64, f64) {
        let segments = states.len().saturating_sub(1).min(controls.len());
        let end = segments as f64 * dt;
        // Walk in tenths of a plan step, summing chord lengths.
        let h = dt / 10.0;
        let (mut t, mut x, mut y, mut run) = (r.t, r.x, r.y, 0.0);
        while t < end {
            let t1 = (t + h).min(end);
            let q = at_time(states, controls, dt, t1);
            let step = (q.x - x).hypot(q.y - y);
            if run + step >= ld {
                let f = if step > 0.0 { (ld - run) / step } else { 0.0 };
                return (x + f * (q.x - x), y + f * (q.y - y));
            }
            run += step;
            (t, x, y) = (t1, q.x, q.y);
        }
        (x, y)
    }
}

#[cfg(test)]
mod tests;
