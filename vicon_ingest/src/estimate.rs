//! Per-object state estimation: Vicon world (mm, rad) to the road frame, yaw unwrapping,
//! velocity and acceleration from a least-squares quadratic fit over the last samples in
//! frame-number time, and outlier rejection by speed and acceleration.
//!
//! Fixed capacity, no allocation, no panics.

use crate::datagram::RawObject;
use corra_config::ViconTransform;

/// Most samples a fit window holds (`vicon.fit_window` is validated to 2..=32).
pub const MAX_WINDOW: usize = 32;

/// Vicon world to road frame: `road = scale * R(-heading) (world - origin)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    pub origin_x_mm: f64,
    pub origin_y_mm: f64,
    pub heading_rad: f64,
    pub scale: f64,
    cos_h: f64,
    sin_h: f64,
}

impl Transform {
    pub fn new(t: &ViconTransform) -> Self {
        Self {
            origin_x_mm: t.origin_x_mm,
            origin_y_mm: t.origin_y_mm,
            heading_rad: t.heading_rad,
            scale: t.scale,
            cos_h: t.heading_rad.cos(),
            sin_h: t.heading_rad.sin(),
        }
    }

    /// World (mm) to road (m).
    pub fn to_road(&self, x_mm: f64, y_mm: f64) -> (f64, f64) {
        let dx = x_mm - self.origin_x_mm;
        let dy = y_mm - self.origin_y_mm;
        (
            self.scale * (self.cos_h * dx + self.sin_h * dy),
            self.scale * (-self.sin_h * dx + self.cos_h * dy),
        )
    }

    /// Road (m) to world (mm): the inverse of [`Transform::to_road`].
    pub fn to_world(&self, x: f64, y: f64) -> (f64, f64) {
        let rx = x / self.scale;
        let ry = y / self.scale;
        (
            self.origin_x_mm + self.cos_h * rx - self.sin_h * ry,
            self.origin_y_mm + self.sin_h * rx + self.cos_h * ry,
        )
    }

    /// Heading of the body x axis in the road frame from Vicon Euler XYZ angles
    /// (R = Rx Ry Rz): the world heading of `R e_x`, minus the road's heading. Wrapped.
    pub fn yaw_to_road(&self, rot: &[f64; 3]) -> f64 {
        let [rx, ry, rz] = *rot;
        let hx = ry.cos() * rz.cos();
        let hy = rx.cos() * rz.sin() + rx.sin() * ry.sin() * rz.cos();
        wrap(hy.atan2(hx) - self.heading_rad)
    }

    /// Road yaw to the Vicon rotation vector of a level body (rx = ry = 0).
    pub fn yaw_to_world(&self, yaw: f64) -> [f64; 3] {
        [0.0, 0.0, wrap(yaw + self.heading_rad)]
    }
}

/// An angle wrapped to (-pi, pi].
pub fn wrap(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let mut w = a % tau;
    if w > std::f64::consts::PI {
        w -= tau;
    } else if w <= -std::f64::consts::PI {
        w += tau;
    }
    w
}

/// Unwraps `wrapped` (any branch) onto the branch nearest to `previous` (continuous yaw).
pub fn unwrap_near(previous: f64, wrapped: f64) -> f64 {
    previous + wrap(wrapped - previous)
}

/// The result of a least-squares polynomial fit at the newest sample.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Fit {
    pub vx: f64,
    pub vy: f64,
    pub ax: f64,
    pub ay: f64,
}

#[derive(Debug, Clone, Copy, Default)]
struct Sample {
    frame: u64,
    x: f64,
    y: f64,
}

/// Least-squares fit of `p(tau) = c0 + c1 tau + c2 tau^2` (degree 2 with 3 or more samples,
/// degree 1 with 2) where `tau` is the frame offset from the newest sample; returns velocity
/// and acceleration at the newest sample in SI units (`rate_hz` frames per second).
fn fit(samples: &[Sample], newest: u64, rate_hz: f64) -> Option<Fit> {
    let n = samples.len();
    if n < 2 {
        return None;
    }
    let mut s = [0.0f64; 5];
    let mut bx = [0.0f64; 3];
    let mut by = [0.0f64; 3];
    let (x0, y0) = samples.last().map(|l| (l.x, l.y))?;
    for smp in samples {
        let t = -((newest - smp.frame.min(newest)) as f64);
        let (dx, dy) = (smp.x - x0, smp.y - y0);
        let mut p = 1.0;
        for (k, sk) in s.iter_mut().enumerate() {
            *sk += p;
            if let (Some(bxk), Some(byk)) = (bx.get_mut(k), by.get_mut(k)) {
                *bxk += p * dx;
                *byk += p * dy;
            }
            p *= t;
        }
    }
    let [s0, s1, s2, s3, s4] = s;
    if n == 2 {
        // Line through two points: slope.
        let det = s0 * s2 - s1 * s1;
        if det.abs() < 1e-12 {
            return None;
        }
        let cx = (s0 * bx[1] - s1 * bx[0]) / det;
        let cy = (s0 * by[1] - s1 * by[0]) / det;
        return Some(Fit {
            vx: cx * rate_hz,
            vy: cy * rate_hz,
            ax: 0.0,
            ay: 0.0,
        });
    }
    let m = [[s0, s1, s2], [s1, s2, s3], [s2, s3, s4]];
    let cx = solve3(&m, &bx)?;
    let cy = solve3(&m, &by)?;
    let r2 = rate_hz * rate_hz;
    Some(Fit {
        vx: cx[1] * rate_hz,
        vy: cy[1] * rate_hz,
        ax: 2.0 * cx[2] * r2,
        ay: 2.0 * cy[2] * r2,
    })
}

/// Solves a 3x3 system by Cramer's rule; `None` when (nearly) singular.
fn solve3(m: &[[f64; 3]; 3], b: &[f64; 3]) -> Option<[f64; 3]> {
    let det = |a: &[[f64; 3]; 3]| {
        a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
    };
    let d = det(m);
    if !d.is_finite() || d.abs() < 1e-9 {
        return None;
    }
    let mut out = [0.0; 3];
    for (col, o) in out.iter_mut().enumerate() {
        let mut a = *m;
        for (row, r) in a.iter_mut().enumerate() {
            if let (Some(c), Some(v)) = (r.get_mut(col), b.get(row)) {
                *c = *v;
            }
        }
        *o = det(&a) / d;
    }
    Some(out)
}

/// What happened to one measurement offered to a [`Track`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Update {
    /// Accepted; the state is fresh.
    Accepted,
    /// Pose identical bit for bit to the previous one: treated as occluded.
    Repeated,
    /// Rejected as an outlier (implied speed or acceleration above the limits).
    Outlier,
    /// A frame number not newer than the last sample: ignored.
    Stale,
}

/// Estimation limits from `[vicon]`.
/// The Kalman filter's model: per axis a constant-acceleration state (position, velocity,
/// acceleration) driven by white jerk of spectral density `jerk_psd` (m^2/s^5), measured
/// in position with white noise of standard deviation `position_sigma` (road m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KalmanParams {
    pub jerk_psd: f64,
    pub position_sigma: f64,
}

/// 3x3 matrices of the filter.
type M3 = [[f64; 3]; 3];

fn mul(a: &M3, b: &M3) -> M3 {
    let bt = transpose(b);
    let mut c = [[0.0; 3]; 3];
    for (crow, arow) in c.iter_mut().zip(a) {
        for (cij, bcol) in crow.iter_mut().zip(&bt) {
            *cij = arow.iter().zip(bcol).map(|(x, y)| x * y).sum();
        }
    }
    c
}

fn transpose(a: &M3) -> M3 {
    [
        [a[0][0], a[1][0], a[2][0]],
        [a[0][1], a[1][1], a[2][1]],
        [a[0][2], a[1][2], a[2][2]],
    ]
}

/// The constant-acceleration transition over `dt` seconds.
pub fn transition(dt: f64) -> M3 {
    [[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]]
}

/// The process noise of white jerk of spectral density `q` over `dt` seconds.
pub fn process_noise(q: f64, dt: f64) -> M3 {
    let (d2, d3) = (dt * dt, dt * dt * dt);
    let (d4, d5) = (d3 * dt, d3 * d2);
    [
        [q * d5 / 20.0, q * d4 / 8.0, q * d3 / 6.0],
        [q * d4 / 8.0, q * d3 / 3.0, q * d2 / 2.0],
        [q * d3 / 6.0, q * d2 / 2.0, q * dt],
    ]
}

/// The Kalman filter of one track: both axes share the covariance (same model, same
/// measurement times, same noise), so one `p` serves x and y exactly.
#[derive(Debug, Clone, Copy, Default)]
struct Kalman {
    /// [x, vx, ax] and [y, vy, ay].
    state: [[f64; 3]; 2],
    p: M3,
    frame: u64,
    /// Samples taken since the (re)start: 0, 1, or 2 and more (the filter runs).
    samples: u8,
    started: bool,
}

impl Kalman {
    /// Feeds the position measured at `frame`; returns the filtered velocity and
    /// acceleration.
    fn step(&mut self, frame: u64, z: [f64; 2], lim: &Limits, k: &KalmanParams) -> Fit {
        let r = k.position_sigma * k.position_sigma;
        if !self.started || frame <= self.frame {
            // First sample: position only (velocity 0, as the fit gives for one sample).
            self.state = [[z[0], 0.0, 0.0], [z[1], 0.0, 0.0]];
            self.frame = frame;
            self.started = true;
            self.samples = 1;
            return Fit::default();
        }
        let dt = (frame - self.frame) as f64 / lim.rate_hz;
        self.frame = frame;
        if self.samples == 1 {
            // Second sample: the two-point velocity, acceleration unknown (its variance
            // from max_accel); exact from here on for a constant-velocity object.
            let [x, y] = self.state;
            let v = [(z[0] - x[0]) / dt, (z[1] - y[0]) / dt];
            self.state = [[z[0], v[0], 0.0], [z[1], v[1], 0.0]];
            let a2 = lim.max_accel * lim.max_accel;
            self.p = [
                [r, r / dt, 0.0],
                [r / dt, 2.0 * r / (dt * dt), 0.0],
                [0.0, 0.0, a2],
            ];
            self.samples = 2;
            return Fit {
                vx: v[0],
                vy: v[1],
                ax: 0.0,
                ay: 0.0,
            };
        }
        let f = transition(dt);
        let q = process_noise(k.jerk_psd, dt);
        let mut p = mul(&mul(&f, &self.p), &transpose(&f));
        for (row, qrow) in p.iter_mut().zip(q.iter()) {
            for (v, qv) in row.iter_mut().zip(qrow.iter()) {
                *v += qv;
            }
        }
        let s = p[0][0] + r;
        let gain = [p[0][0] / s, p[1][0] / s, p[2][0] / s];
        for (axis, x) in self.state.iter_mut().enumerate() {
            let pred = [
                x[0] + dt * x[1] + 0.5 * dt * dt * x[2],
                x[1] + dt * x[2],
                x[2],
            ];
            let innovation = z.get(axis).copied().unwrap_or(pred[0]) - pred[0];
            for ((xi, pi), gi) in x.iter_mut().zip(pred).zip(gain) {
                *xi = pi + gi * innovation;
            }
        }
        // Joseph form: (I - K H) P (I - K H)' + K r K', symmetric and positive for any gain.
        let a = [
            [1.0 - gain[0], 0.0, 0.0],
            [-gain[1], 1.0, 0.0],
            [-gain[2], 0.0, 1.0],
        ];
        let mut np = mul(&mul(&a, &p), &transpose(&a));
        for (row, gi) in np.iter_mut().zip(gain) {
            for (v, gj) in row.iter_mut().zip(gain) {
                *v += gi * r * gj;
            }
        }
        self.p = np;
        let [x, y] = self.state;
        Fit {
            vx: x[1],
            vy: y[1],
            ax: x[2],
            ay: y[2],
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub rate_hz: f64,
    pub fit_window: usize,
    pub max_speed: f64,
    pub max_accel: f64,
    /// Velocity and acceleration from the Kalman filter instead of the least-squares fit
    /// (None: the fit).
    pub kalman: Option<KalmanParams>,
}

/// The estimated state of one object.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Estimate {
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    pub ax: f64,
    pub ay: f64,
    /// Unwrapped road yaw, rad.
    pub yaw: f64,
    /// Vicon frame number of the last accepted measurement.
    pub frame: u64,
    /// Samples currently in the fit window.
    pub samples: usize,
}

/// One object's sample window and last estimate.
#[derive(Debug, Clone, Copy)]
pub struct Track {
    window: [Sample; MAX_WINDOW],
    len: usize,
    last_raw: Option<RawObject>,
    estimate: Option<Estimate>,
    /// Consecutive rejected outliers (a run of `fit_window` restarts the track).
    outlier_run: usize,
    kalman: Kalman,
}

impl Default for Track {
    fn default() -> Self {
        Self {
            window: [Sample::default(); MAX_WINDOW],
            len: 0,
            last_raw: None,
            estimate: None,
            outlier_run: 0,
            kalman: Kalman::default(),
        }
    }
}

impl Track {
    /// The last accepted estimate, if any.
    pub fn estimate(&self) -> Option<&Estimate> {
        self.estimate.as_ref()
    }

    /// True while the fit window is not yet full (velocity from few samples).
    pub fn warming_up(&self, lim: &Limits) -> bool {
        self.len < lim.fit_window.clamp(2, MAX_WINDOW)
    }

    fn samples(&self) -> &[Sample] {
        self.window.get(..self.len).unwrap_or(&[])
    }

    fn push(&mut self, s: Sample, cap: usize) {
        if self.len >= cap {
            self.window.copy_within(1..cap.min(MAX_WINDOW), 0);
            self.len = cap.saturating_sub(1);
        }
        if let Some(slot) = self.window.get_mut(self.len) {
            *slot = s;
            self.len += 1;
        }
    }

    /// Offers one measurement of frame `frame`.
    pub fn update(&mut self, raw: &RawObject, frame: u64, tf: &Transform, lim: &Limits) -> Update {
        let cap = lim.fit_window.clamp(2, MAX_WINDOW);
        if let Some(last) = self.samples().last()
            && frame <= last.frame
        {
            return Update::Stale;
        }
        if let Some(prev) = &self.last_raw
            && prev.same_pose_bits(raw)
        {
            return Update::Repeated;
        }
        self.last_raw = Some(*raw);
        let (x, y) = tf.to_road(raw.translation_mm[0], raw.translation_mm[1]);
        let yaw_w = tf.yaw_to_road(&raw.rotation_rad);
        // Samples too old for a meaningful fit (long occlusion) are dropped.
        let max_span = (4 * cap) as u64;
        let keep_from = self
            .window
            .get(..self.len)
            .unwrap_or(&[])
            .iter()
            .position(|s| frame - s.frame <= max_span)
            .unwrap_or(self.len);
        if keep_from > 0 {
            self.window.copy_within(keep_from..self.len, 0);
            self.len -= keep_from;
        }
        let sample = Sample { frame, x, y };
        if let Some(last) = self.samples().last().copied() {
            let dt = (frame - last.frame) as f64 / lim.rate_hz;
            let speed = (x - last.x).hypot(y - last.y) / dt;
            let mut outlier = speed > lim.max_speed;
            if !outlier && self.len + 1 >= cap.max(4) {
                // Acceleration check over the full window including the new sample.
                let mut tmp = [Sample::default(); MAX_WINDOW + 1];
                let n = self.len;
                if let (Some(dst), Some(src)) = (tmp.get_mut(..n), self.window.get(..n)) {
                    dst.copy_from_slice(src);
                }
                if let Some(slot) = tmp.get_mut(n) {
                    *slot = sample;
                }
                let start = (n + 1).saturating_sub(cap);
                if let Some(f) = tmp
                    .get(start..n + 1)
                    .and_then(|w| fit(w, frame, lim.rate_hz))
                    && f.ax.hypot(f.ay) > lim.max_accel
                {
                    outlier = true;
                }
            }
            if outlier {
                self.outlier_run += 1;
                if self.outlier_run >= cap {
                    // The object really moved (or the track was wrong): restart from here.
                    self.len = 0;
                    self.outlier_run = 0;
                    self.estimate = None;
                    self.kalman.started = false;
                } else {
                    return Update::Outlier;
                }
            }
        }
        self.outlier_run = 0;
        self.push(sample, cap);
        let f = match &lim.kalman {
            Some(k) => {
                if self.len == 1 {
                    self.kalman.started = false;
                }
                self.kalman.step(frame, [x, y], lim, k)
            }
            None => fit(self.samples(), frame, lim.rate_hz).unwrap_or_default(),
        };
        let yaw = match &self.estimate {
            Some(e) => unwrap_near(e.yaw, yaw_w),
            None => yaw_w,
        };
        self.estimate = Some(Estimate {
            x,
            y,
            vx: f.vx,
            vy: f.vy,
            ax: f.ax,
            ay: f.ay,
            yaw,
            frame,
            samples: self.len,
        });
        Update::Accepted
    }
}

#[cfg(test)]
mod tests;
