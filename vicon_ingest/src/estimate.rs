//! Per-object state estimation: Vicon world (mm, rad) to the road frame, yaw unwrapping,
//! velocity and acceleration from a least-squares quadratic fit over the last samples in
//! frame-number time, and outlier rejection by speed and acceleration.
//!
//! Fixed capacity, no allocation, no panics.

#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use crate::datagram::RawObject;
use controller::config::ViconTransform;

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
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub rate_hz: f64,
    pub fit_window: usize,
    pub max_speed: f64,
    pub max_accel: f64,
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
}

impl Default for Track {
    fn default() -> Self {
        Self {
            window: [Sample::default(); MAX_WINDOW],
            len: 0,
            last_raw: None,
            estimate: None,
            outlier_run: 0,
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
                } else {
                    return Update::Outlier;
                }
            }
        }
        self.outlier_run = 0;
        self.push(sample, cap);
        let f = fit(self.samples(), frame, lim.rate_hz).unwrap_or_default();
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
