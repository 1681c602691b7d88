use super::*;
use crate::datagram::name_from_str;
use crate::sim::seeded_rng;
use corra_config::ViconConfig;
use std::f64::consts::{FRAC_PI_2, PI};

fn tf(ox: f64, oy: f64, h: f64, scale: f64) -> Transform {
    Transform::new(&ViconTransform {
        origin_x_mm: ox,
        origin_y_mm: oy,
        heading_rad: h,
        scale,
    })
}

fn lim(window: usize) -> Limits {
    Limits {
        rate_hz: 100.0,
        fit_window: window,
        max_speed: 60.0,
        max_accel: 50.0,
        kalman: None,
    }
}

/// A raw object at road (x, y) m with road yaw, through an identity-heading mm transform.
fn raw(x: f64, y: f64, yaw: f64) -> RawObject {
    RawObject {
        name: name_from_str("o"),
        translation_mm: [x * 1000.0, y * 1000.0, 0.0],
        rotation_rad: [0.0, 0.0, yaw],
    }
}

#[test]
fn transform_known_values_and_round_trip() {
    // Road x axis along world +y, origin at (1000, 2000) mm, metres.
    let t = tf(1000.0, 2000.0, FRAC_PI_2, 0.001);
    let (x, y) = t.to_road(1000.0, 3000.0);
    assert!((x - 1.0).abs() < 1e-12 && y.abs() < 1e-12, "{x} {y}");
    let (x, y) = t.to_road(0.0, 2000.0); // 1 m along world -x = road +y
    assert!(x.abs() < 1e-12 && (y - 1.0).abs() < 1e-12, "{x} {y}");
    let t = tf(-350.0, 12.5, -2.3, 0.025);
    for &(wx, wy) in &[(0.0, 0.0), (1234.5, -987.0), (-5e5, 3e5)] {
        let (rx, ry) = t.to_road(wx, wy);
        let (bx, by) = t.to_world(rx, ry);
        assert!((bx - wx).abs() < 1e-6 && (by - wy).abs() < 1e-6);
    }
}

/// Heading of R e_x with R = Rx Ry Rz, computed by explicit matrix products.
fn heading_by_matrices(rx: f64, ry: f64, rz: f64) -> f64 {
    type M = [[f64; 3]; 3];
    let mul = |a: &M, b: &M| {
        let mut c = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                for k in 0..3 {
                    c[i][j] += a[i][k] * b[k][j];
                }
            }
        }
        c
    };
    let (sx, cx) = rx.sin_cos();
    let (sy, cy) = ry.sin_cos();
    let (sz, cz) = rz.sin_cos();
    let mx = [[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]];
    let my = [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]];
    let mz = [[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]];
    let r = mul(&mul(&mx, &my), &mz);
    r[1][0].atan2(r[0][0])
}

#[test]
fn yaw_matches_the_euler_xyz_rotation_matrix() {
    let t = tf(0.0, 0.0, 0.4, 0.001);
    let mut rng = seeded_rng(3);
    for _ in 0..500 {
        let rx = (rng.uniform() - 0.5) * 0.6;
        let ry = (rng.uniform() - 0.5) * 0.6;
        let rz = (rng.uniform() - 0.5) * 2.0 * PI;
        let want = wrap(heading_by_matrices(rx, ry, rz) - 0.4);
        let got = t.yaw_to_road(&[rx, ry, rz]);
        assert!(wrap(got - want).abs() < 1e-12, "{got} {want}");
    }
    // Level body: yaw = rz - heading, and yaw_to_world inverts it.
    assert!((t.yaw_to_road(&t.yaw_to_world(1.0)) - 1.0).abs() < 1e-12);
}

#[test]
fn yaw_is_unwrapped_across_pi() {
    let t = tf(0.0, 0.0, 0.0, 0.001);
    let l = lim(5);
    let mut track = Track::default();
    // Turning at 2 rad/s through +pi: the published yaw keeps growing.
    let mut prev = None;
    for k in 0..200u64 {
        let yaw_true = 2.5 + 2.0 * k as f64 / 100.0;
        let r = raw(k as f64 * 0.1, 0.0, wrap(yaw_true));
        assert_eq!(track.update(&r, k + 1, &t, &l), Update::Accepted);
        let y = track.estimate().unwrap().yaw;
        assert!((y - yaw_true).abs() < 1e-9, "k {k}: {y} vs {yaw_true}");
        if let Some(p) = prev {
            assert!(y > p);
        }
        prev = Some(y);
    }
    assert!(prev.unwrap() > 2.0 * PI);
}

#[test]
fn quadratic_trajectory_is_fitted_exactly_in_frame_number_time() {
    let t = tf(0.0, 0.0, 0.0, 0.001);
    let l = lim(5);
    let mut track = Track::default();
    // x = 1 + 2 t + 0.75 t^2, y = 3 - 0.5 t; frames with gaps (1, 2, 4, 7, 8, 9, 12).
    let pos = |time: f64| (1.0 + 2.0 * time + 0.75 * time * time, 3.0 - 0.5 * time);
    for &f in &[1u64, 2, 4, 7, 8, 9, 12] {
        let time = f as f64 / 100.0;
        let (x, y) = pos(time);
        assert_eq!(track.update(&raw(x, y, 0.0), f, &t, &l), Update::Accepted);
        let e = track.estimate().unwrap();
        if e.samples >= 3 {
            assert!(
                (e.vx - (2.0 + 1.5 * time)).abs() < 1e-6,
                "f {f}: vx {}",
                e.vx
            );
            assert!((e.ax - 1.5).abs() < 1e-4, "f {f}: ax {}", e.ax);
            assert!((e.vy + 0.5).abs() < 1e-6);
            assert!(e.ay.abs() < 1e-4);
        }
    }
}

/// Inverse of a small symmetric positive definite matrix by Gauss-Jordan (an independent
/// reference for the least-squares variance).
fn inverse(mut a: Vec<Vec<f64>>) -> Vec<Vec<f64>> {
    let n = a.len();
    let mut inv: Vec<Vec<f64>> = (0..n)
        .map(|i| (0..n).map(|j| if i == j { 1.0 } else { 0.0 }).collect())
        .collect();
    for c in 0..n {
        let p = a[c][c];
        for j in 0..n {
            a[c][j] /= p;
            inv[c][j] /= p;
        }
        for r in 0..n {
            if r != c {
                let f = a[r][c];
                for j in 0..n {
                    a[r][j] -= f * a[c][j];
                    inv[r][j] -= f * inv[c][j];
                }
            }
        }
    }
    inv
}

/// Standard deviation of the end-point velocity of a quadratic least-squares fit over
/// `w` samples at `rate`, for position noise `sigma`: sigma * rate * sqrt((A^T A)^-1_11).
fn theoretical_velocity_sigma(w: usize, rate: f64, sigma: f64) -> f64 {
    let mut ata = vec![vec![0.0; 3]; 3];
    for i in 0..w {
        let tau = -(i as f64);
        let row = [1.0, tau, tau * tau];
        for r in 0..3 {
            for c in 0..3 {
                ata[r][c] += row[r] * row[c];
            }
        }
    }
    sigma * rate * inverse(ata)[1][1].sqrt()
}

/// Same for the acceleration: 2 sigma rate^2 sqrt((A^T A)^-1_22).
fn theoretical_accel_sigma(w: usize, rate: f64, sigma: f64) -> f64 {
    let mut ata = vec![vec![0.0; 3]; 3];
    for i in 0..w {
        let tau = -(i as f64);
        let row = [1.0, tau, tau * tau];
        for r in 0..3 {
            for c in 0..3 {
                ata[r][c] += row[r] * row[c];
            }
        }
    }
    2.0 * sigma * rate * rate * inverse(ata)[2][2].sqrt()
}

/// Stated accuracy: with white position noise sigma per axis, the velocity error of the
/// fit is unbiased with standard deviation sigma_v = sigma * rate * sqrt((A^T A)^-1_11)
/// (window 5 at 100 Hz: 1.115 * sigma / 0.01 s, i.e. 0.223 m/s per 2 mm), and its RMS over a
/// long run stays within 10 % of that; no error exceeds 5.5 sigma_v.
#[test]
fn velocity_error_on_noisy_trajectories_meets_the_stated_bound() {
    for &(window, sigma, scale) in &[
        (5usize, 0.002, 0.001),
        (10, 0.002, 0.001),
        (5, 0.0003, 0.001),
    ] {
        let t = tf(500.0, -250.0, 0.3, scale);
        let l = Limits {
            rate_hz: 100.0,
            fit_window: window,
            max_speed: 60.0,
            max_accel: 500.0,
            kalman: None,
        };
        let mut track = Track::default();
        let mut rng = seeded_rng(window as u64 * 7 + 1);
        let sv = theoretical_velocity_sigma(window, 100.0, sigma);
        let sa = theoretical_accel_sigma(window, 100.0, sigma);
        let (mut sum2, mut n, mut worst, mut bias) = (0.0, 0usize, 0.0f64, 0.0);
        let mut acc2 = 0.0;
        for f in 1..20_000u64 {
            let time = f as f64 / 100.0;
            // Speed 10 m/s with a slow sinusoidal acceleration (the fit's model error is
            // far below the noise at this curvature).
            let x = 10.0 * time + 0.5 * (0.2 * time).sin();
            let vx = 10.0 + 0.1 * (0.2 * time).cos();
            let y = 6.0 + 0.05 * (0.3 * time).sin();
            let vy = 0.015 * (0.3 * time).cos();
            let ax = -0.02 * (0.2 * time).sin();
            let ay = -0.0045 * (0.3 * time).sin();
            let nx = x + sigma * rng.normal();
            let ny = y + sigma * rng.normal();
            let (wx, wy) = t.to_world(nx, ny);
            let r = RawObject {
                name: name_from_str("o"),
                translation_mm: [wx, wy, 0.0],
                rotation_rad: [0.0, 0.0, 0.3],
            };
            assert_eq!(track.update(&r, f, &t, &l), Update::Accepted);
            if f > window as u64 {
                let e = track.estimate().unwrap();
                let ex = e.vx - vx;
                let ey = e.vy - vy;
                sum2 += ex * ex + ey * ey;
                acc2 += (e.ax - ax).powi(2) + (e.ay - ay).powi(2);
                bias += ex;
                n += 2;
                worst = worst.max(ex.abs()).max(ey.abs());
            }
        }
        let rms = (sum2 / n as f64).sqrt();
        let mean = bias / (n as f64 / 2.0);
        println!(
            "window {window} sigma {sigma}: theory {sv:.4} m/s, rms {rms:.4}, worst {worst:.4}, bias {mean:.5}"
        );
        assert!((rms / sv - 1.0).abs() < 0.1, "rms {rms} vs theory {sv}");
        assert!(worst < 5.5 * sv, "worst {worst} vs {sv}");
        assert!(mean.abs() < 0.05 * sv, "bias {mean}");
        let arms = (acc2 / n as f64).sqrt();
        println!("  acceleration: theory {sa:.3} m/s^2, rms {arms:.3}");
        assert!(
            (arms / sa - 1.0).abs() < 0.1,
            "accel rms {arms} vs theory {sa}"
        );
    }
    // The figure quoted in docs/ingest.md.
    let s = theoretical_velocity_sigma(5, 100.0, 0.002);
    assert!((s - 0.223).abs() < 0.001, "{s}");
    let a = theoretical_accel_sigma(5, 100.0, 0.002);
    assert!((a - 10.69).abs() < 0.01, "{a}");
    assert!((a - 2.0 * 0.002 * 1e4 / 14f64.sqrt()).abs() < 1e-9);
}

#[test]
fn speed_outliers_are_rejected_and_a_real_jump_restarts_the_track() {
    let t = tf(0.0, 0.0, 0.0, 0.001);
    let l = lim(5);
    let mut track = Track::default();
    let mut f = 0u64;
    let mut feed = |track: &mut Track, x: f64| {
        f += 1;
        track.update(&raw(x, 2.0, 0.0), f, &t, &l)
    };
    for k in 0..10 {
        assert_eq!(feed(&mut track, k as f64 * 0.2), Update::Accepted);
    }
    // 1 m in 10 ms = 100 m/s > 60 m/s.
    assert_eq!(feed(&mut track, 2.0 + 1.0), Update::Outlier);
    let e = *track.estimate().unwrap();
    assert!(
        (e.x - 1.8).abs() < 1e-12,
        "the outlier is not published: {}",
        e.x
    );
    assert!((e.vx - 20.0).abs() < 1e-6);
    // Back on track (frame 12 at 20 m/s from x = 1.8 at frame 10).
    assert_eq!(feed(&mut track, 2.2), Update::Accepted);
    // The object really moved far away: after fit_window consecutive rejections the
    // track restarts there.
    let mut results = Vec::new();
    for k in 0..6 {
        results.push(feed(&mut track, 100.0 + k as f64 * 0.2));
    }
    assert_eq!(&results[..4], &[Update::Outlier; 4]);
    assert_eq!(results[4], Update::Accepted);
    assert_eq!(results[5], Update::Accepted);
    let e = track.estimate().unwrap();
    assert!((e.x - 101.0).abs() < 1e-9 && e.samples == 2, "{e:?}");
    assert!((e.vx - 20.0).abs() < 1e-6);
}

#[test]
fn acceleration_outliers_are_rejected() {
    let t = tf(0.0, 0.0, 0.0, 0.001);
    let l = lim(5);
    let mut track = Track::default();
    for f in 1..=10u64 {
        assert_eq!(
            track.update(&raw(f as f64 * 0.1, 2.0, 0.0), f, &t, &l),
            Update::Accepted
        );
    }
    // 5 cm sideways in one frame: 5 m/s implied speed (allowed) but a fitted acceleration
    // far above 50 m/s^2.
    assert_eq!(
        track.update(&raw(1.1, 2.05, 0.0), 11, &t, &l),
        Update::Outlier
    );
    assert_eq!(
        track.update(&raw(1.2, 2.0, 0.0), 12, &t, &l),
        Update::Accepted
    );
}

#[test]
fn repeated_pose_and_stale_frames() {
    let t = tf(0.0, 0.0, 0.0, 0.001);
    let l = lim(5);
    let mut track = Track::default();
    let r = raw(1.0, 2.0, 0.1);
    assert_eq!(track.update(&r, 5, &t, &l), Update::Accepted);
    assert_eq!(track.update(&r, 6, &t, &l), Update::Repeated);
    assert_eq!(track.update(&raw(1.1, 2.0, 0.1), 5, &t, &l), Update::Stale);
    assert_eq!(
        track.update(&raw(1.1, 2.0, 0.1), 7, &t, &l),
        Update::Accepted
    );
    // Velocity uses frame-number time: 0.1 m over 2 frames = 5 m/s.
    assert!((track.estimate().unwrap().vx - 5.0).abs() < 1e-9);
    assert!(track.warming_up(&l));
}

#[test]
fn wrap_is_in_range() {
    for k in -100..100 {
        let a = k as f64 * 0.37;
        let w = wrap(a);
        assert!(w > -PI - 1e-12 && w <= PI + 1e-12);
        assert!(
            ((a - w) / (2.0 * PI)).fract().abs() < 1e-9
                || ((a - w) / (2.0 * PI)).fract().abs() > 1.0 - 1e-9
        );
        assert!((unwrap_near(a, w) - a).abs() < 1e-9);
    }
}

// ---------------------------------------------------------------------------------------
// Kalman filter against the least-squares fit

fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            for k in 0..3 {
                c[i][j] += a[i][k] * b[k][j];
            }
        }
    }
    c
}

fn mat_t(a: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut t = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            t[j][i] = a[i][j];
        }
    }
    t
}

/// The Kalman filter's stated accuracy on an object with (nearly) no jerk: the steady
/// gain K from the Riccati recursion, then the error covariance of the estimate from the
/// measurement noise alone, Sigma = A Sigma A' + K r K' with A = (I - K H) F (iterated to
/// convergence). Returns (sigma_v, sigma_a): the velocity and acceleration error standard
/// deviations per axis. Written apart from the filter (same model, its own recursion).
fn kalman_theory(q: f64, sigma: f64, rate: f64) -> (f64, f64) {
    let dt = 1.0 / rate;
    let f = [[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]];
    let qm = process_noise(q, dt);
    let r = sigma * sigma;
    let mut p = [[1.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 100.0]];
    let mut k = [0.0; 3];
    for _ in 0..20_000 {
        let mut pp = mat_mul(&mat_mul(&f, &p), &mat_t(&f));
        for i in 0..3 {
            for j in 0..3 {
                pp[i][j] += qm[i][j];
            }
        }
        let s = pp[0][0] + r;
        k = [pp[0][0] / s, pp[1][0] / s, pp[2][0] / s];
        for i in 0..3 {
            for j in 0..3 {
                p[i][j] = pp[i][j] - k[i] * pp[0][j];
            }
        }
    }
    let mut ikh = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for i in 0..3 {
        ikh[i][0] -= k[i];
    }
    let a = mat_mul(&ikh, &f);
    let mut sig = [[0.0; 3]; 3];
    for _ in 0..20_000 {
        let mut n = mat_mul(&mat_mul(&a, &sig), &mat_t(&a));
        for i in 0..3 {
            for j in 0..3 {
                n[i][j] += k[i] * r * k[j];
            }
        }
        sig = n;
    }
    (sig[1][1].sqrt(), sig[2][2].sqrt())
}

/// A 4 m lane change over 3 s (cosine), starting at 1 s, at 20 m/s: (y, vy) at time t.
fn lane_change(t: f64) -> (f64, f64) {
    let u = ((t - 1.0) / 3.0).clamp(0.0, 1.0);
    let y = 2.0 + 2.0 * (1.0 - (PI * u).cos());
    let vy = if (0.0..1.0).contains(&u) {
        2.0 * PI / 3.0 * (PI * u).sin()
    } else {
        0.0
    };
    (y, vy)
}

/// Feeds 100 Hz samples of `truth(t) -> (x, y)` with position noise `sigma` (seed `seed`)
/// and returns the estimated (t, vx, vy) of every accepted frame.
fn run_estimator(
    l: &Limits,
    sigma: f64,
    seed: u64,
    frames: u64,
    truth: impl Fn(f64) -> (f64, f64),
) -> Vec<(f64, f64, f64)> {
    let t = tf(0.0, 0.0, 0.0, 0.001);
    let mut track = Track::default();
    let mut rng = seeded_rng(seed);
    let mut out = Vec::new();
    for f in 1..frames {
        let time = f as f64 / 100.0;
        let (x, y) = truth(time);
        let r = raw(x + sigma * rng.normal(), y + sigma * rng.normal(), 0.0);
        assert_eq!(track.update(&r, f, &t, l), Update::Accepted);
        let e = track.estimate().unwrap();
        out.push((time, e.vx, e.vy));
    }
    out
}

#[test]
fn kalman_filter_meets_its_stated_bound_and_beats_the_fit_on_noise_at_a_stated_lag() {
    let sigma = 0.002;
    let q = ViconConfig::default().kalman_jerk_psd;
    let kalman = Limits {
        kalman: Some(KalmanParams {
            jerk_psd: q,
            position_sigma: sigma,
        }),
        ..lim(5)
    };
    let lsq = lim(5);
    let (sv, sa) = kalman_theory(q, sigma, 100.0);
    // 1. The stated bound, on 20 000 noisy frames of a slowly accelerating object.
    let straight = |t: f64| {
        (
            10.0 * t + 0.5 * (0.2 * t).sin(),
            6.0 + 0.05 * (0.3 * t).sin(),
        )
    };
    let true_v = |t: f64| (10.0 + 0.1 * (0.2 * t).cos(), 0.015 * (0.3 * t).cos());
    let rms = |est: &[(f64, f64, f64)]| {
        let (mut s2, mut n, mut bias, mut worst) = (0.0, 0.0, 0.0, 0.0f64);
        for &(t, vx, vy) in est.iter().skip(200) {
            let (tx, ty) = true_v(t);
            s2 += (vx - tx).powi(2) + (vy - ty).powi(2);
            bias += vx - tx;
            worst = worst.max((vx - tx).abs()).max((vy - ty).abs());
            n += 2.0;
        }
        ((s2 / n).sqrt(), bias / (n / 2.0), worst)
    };
    let (k_rms, k_bias, k_worst) = rms(&run_estimator(&kalman, sigma, 5, 20_000, straight));
    let (l_rms, _, _) = rms(&run_estimator(&lsq, sigma, 5, 20_000, straight));
    println!(
        "2 mm noise, 100 Hz: Kalman (jerk psd {q}) velocity rms {k_rms:.4} m/s (theory {sv:.4}, \
         worst {k_worst:.4}, bias {k_bias:.5}); least squares (window 5) {l_rms:.4} m/s; \
         Kalman acceleration sigma {sa:.3} m/s^2"
    );
    assert!((k_rms / sv - 1.0).abs() < 0.1, "rms {k_rms} vs theory {sv}");
    assert!(k_worst < 5.5 * sv, "worst {k_worst} vs {sv}");
    assert!(k_bias.abs() < 0.05 * sv, "bias {k_bias}");
    assert!(
        k_rms < 0.5 * l_rms,
        "Kalman {k_rms} not below half the fit's {l_rms}"
    );
    // 2. Lag under a lane change, without noise: the delay that best aligns the estimated
    // vy with the true one; and the vy error during the manoeuvre with noise.
    let lc = |t: f64| (20.0 * t, lane_change(t).0);
    let lag_ms = |est: &[(f64, f64, f64)]| -> f64 {
        (0..200)
            .map(|d| {
                let tau = d as f64 * 1e-3;
                let e: f64 = est
                    .iter()
                    .filter(|(t, _, _)| (0.5..5.0).contains(t))
                    .map(|&(t, _, vy)| (vy - lane_change(t - tau).1).powi(2))
                    .sum();
                (e, d as f64)
            })
            .fold((f64::INFINITY, 0.0), |a, b| if b.0 < a.0 { b } else { a })
            .1
    };
    let manoeuvre_rms = |est: &[(f64, f64, f64)]| -> f64 {
        let v: Vec<f64> = est
            .iter()
            .filter(|(t, _, _)| (1.0..4.5).contains(t))
            .map(|&(t, _, vy)| (vy - lane_change(t).1).powi(2))
            .collect();
        (v.iter().sum::<f64>() / v.len() as f64).sqrt()
    };
    let (k_lag, l_lag) = (
        lag_ms(&run_estimator(&kalman, 0.0, 1, 600, lc)),
        lag_ms(&run_estimator(&lsq, 0.0, 1, 600, lc)),
    );
    let (k_m, l_m) = (
        manoeuvre_rms(&run_estimator(&kalman, sigma, 9, 600, lc)),
        manoeuvre_rms(&run_estimator(&lsq, sigma, 9, 600, lc)),
    );
    println!(
        "lane change (4 m in 3 s): lag Kalman {k_lag} ms, least squares {l_lag} ms; \
         vy rms during it with 2 mm noise: Kalman {k_m:.4} m/s, least squares {l_m:.4} m/s"
    );
    assert!(k_lag <= 60.0, "Kalman lag {k_lag} ms");
    assert!(
        k_m < l_m,
        "Kalman {k_m} vs least squares {l_m} during the lane change"
    );
}

/// The track's filter against a textbook Kalman filter written here (standard covariance
/// update, explicit matrices), on 3000 noisy frames with gaps of 1-4 frames: the same
/// velocities and accelerations to 1e-9 at every frame.
#[test]
fn kalman_filter_equals_a_textbook_filter_step_by_step() {
    let (q, sigma) = (20.0, 0.002);
    let l = Limits {
        kalman: Some(KalmanParams {
            jerk_psd: q,
            position_sigma: sigma,
        }),
        ..lim(5)
    };
    let t = tf(0.0, 0.0, 0.0, 0.001);
    let mut track = Track::default();
    let mut rng = seeded_rng(77);
    let r = sigma * sigma;
    // Textbook filter state, per axis, started like the track's (two-point velocity).
    let mut xs = [[0.0f64; 3]; 2];
    let mut p = [[0.0f64; 3]; 3];
    let mut last: Option<(u64, [f64; 2])> = None;
    let mut frame = 0u64;
    for k in 0..3000u64 {
        frame += 1 + (k * 7 % 11) / 8; // gaps of up to 2 frames now and then
        let time = frame as f64 / 100.0;
        let truth = [10.0 * time + 0.3 * time * time, 2.0 + (0.5 * time).sin()];
        let z = [
            truth[0] + sigma * rng.normal(),
            truth[1] + sigma * rng.normal(),
        ];
        assert_eq!(
            track.update(&raw(z[0], z[1], 0.0), frame, &t, &l),
            Update::Accepted
        );
        let e = *track.estimate().unwrap();
        match last {
            None => {}
            Some((f0, z0)) if k == 1 => {
                let dt = (frame - f0) as f64 / 100.0;
                for a in 0..2 {
                    xs[a] = [z[a], (z[a] - z0[a]) / dt, 0.0];
                }
                p = [
                    [r, r / dt, 0.0],
                    [r / dt, 2.0 * r / (dt * dt), 0.0],
                    [0.0, 0.0, 2500.0],
                ];
            }
            Some((f0, _)) => {
                let dt = (frame - f0) as f64 / 100.0;
                let f = [[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]];
                let qm = [
                    [
                        q * dt.powi(5) / 20.0,
                        q * dt.powi(4) / 8.0,
                        q * dt.powi(3) / 6.0,
                    ],
                    [
                        q * dt.powi(4) / 8.0,
                        q * dt.powi(3) / 3.0,
                        q * dt.powi(2) / 2.0,
                    ],
                    [q * dt.powi(3) / 6.0, q * dt.powi(2) / 2.0, q * dt],
                ];
                let mut pp = mat_mul(&mat_mul(&f, &p), &mat_t(&f));
                for i in 0..3 {
                    for j in 0..3 {
                        pp[i][j] += qm[i][j];
                    }
                }
                let s = pp[0][0] + r;
                let kg = [pp[0][0] / s, pp[1][0] / s, pp[2][0] / s];
                for a in 0..2 {
                    let mut pred = [0.0; 3];
                    for i in 0..3 {
                        pred[i] = (0..3).map(|j| f[i][j] * xs[a][j]).sum();
                    }
                    let innov = z[a] - pred[0];
                    for i in 0..3 {
                        xs[a][i] = pred[i] + kg[i] * innov;
                    }
                }
                for i in 0..3 {
                    for j in 0..3 {
                        p[i][j] = pp[i][j] - kg[i] * pp[0][j];
                    }
                }
            }
        }
        last = Some((frame, z));
        if k >= 1 {
            let want = [xs[0][1], xs[1][1], xs[0][2], xs[1][2]];
            let got = [e.vx, e.vy, e.ax, e.ay];
            for (g, w) in got.iter().zip(want) {
                assert!(
                    (g - w).abs() < 1e-9 * (1.0 + w.abs()),
                    "frame {frame}: {got:?} vs {want:?}"
                );
            }
        }
    }
}
