#![allow(clippy::indexing_slicing, clippy::unwrap_used)]

use super::*;
use shm_types::alloc_count::{CountingAlloc, thread_allocations};
use shm_types::rng::Rng;
use std::f64::consts::PI;

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

fn car_at(steer: f64, v: f64, yaw: f64) -> Bicycle {
    Bicycle::new(
        CarParams::full_scale(),
        CarState {
            x: 1.0,
            y: -2.0,
            yaw,
            v,
            steer,
        },
    )
}

#[test]
fn constant_steering_drives_the_closed_form_arc() {
    for &(delta, v, yaw0) in &[(0.1, 10.0, 0.0), (-0.25, 5.0, 0.7), (0.55, 2.0, -2.0)] {
        let mut b = car_at(delta, v, yaw0);
        let (x0, y0) = (b.state.x, b.state.y);
        let p = b.params;
        let r = p.wheelbase / f64::tan(delta);
        // Centre of the circle: to the left of the heading for delta > 0.
        let (cx, cy) = (x0 - r * yaw0.sin(), y0 + r * yaw0.cos());
        let (dt, n) = (0.01, 300);
        for _ in 0..n {
            b.step(dt, 0.0, delta);
        }
        let t = dt * n as f64;
        let yaw1 = yaw0 + v * t * delta.tan() / p.wheelbase;
        assert!(
            wrap_angle(b.state.yaw - yaw1).abs() < 1e-9,
            "heading {} vs {yaw1}",
            b.state.yaw
        );
        let (ex, ey) = (cx + r * yaw1.sin(), cy - r * yaw1.cos());
        assert!(
            (b.state.x - ex).abs() < 1e-9 && (b.state.y - ey).abs() < 1e-9,
            "end ({}, {}) vs ({ex}, {ey})",
            b.state.x,
            b.state.y
        );
        let radius = (b.state.x - cx).hypot(b.state.y - cy);
        assert!((radius - r.abs()).abs() < 1e-9);
        assert!((b.state.v - v).abs() < 1e-12);
    }
}

#[test]
fn zero_steering_is_a_straight_line_and_accelerates_exactly() {
    let mut b = car_at(0.0, 10.0, 0.3);
    for _ in 0..100 {
        b.step(0.01, 2.0, 0.0);
    }
    // s = v t + a t^2 / 2 = 10 + 1 along yaw 0.3.
    let s = 11.0;
    assert!((b.state.x - (1.0 + s * 0.3f64.cos())).abs() < 1e-9);
    assert!((b.state.y - (-2.0 + s * 0.3f64.sin())).abs() < 1e-9);
    assert!((b.state.v - 12.0).abs() < 1e-9);
    assert!((b.state.yaw - 0.3).abs() < 1e-12);
}

#[test]
fn an_accelerating_arc_stays_on_the_circle() {
    // The curvature does not depend on the speed: with constant steering the path is the
    // same circle whatever the acceleration; heading change = s tan(delta) / L.
    let delta = 0.2;
    let mut b = car_at(delta, 3.0, 0.0);
    let p = b.params;
    let r = p.wheelbase / delta.tan();
    for _ in 0..200 {
        b.step(0.01, 1.5, delta);
    }
    let s = 3.0 * 2.0 + 0.5 * 1.5 * 4.0;
    assert!((b.state.yaw - s / r).abs() < 1e-9);
    let (cx, cy) = (1.0, -2.0 + r);
    assert!(((b.state.x - cx).hypot(b.state.y - cy) - r).abs() < 1e-9);
}

#[test]
fn left_and_right_are_mirror_images() {
    let mut l = car_at(0.0, 8.0, 0.0);
    let mut r = car_at(0.0, 8.0, 0.0);
    for k in 0..400 {
        let cmd = 0.5 * (k as f64 * 0.02).sin();
        let a = if k < 200 { 1.0 } else { -2.0 };
        l.step(0.01, a, cmd);
        r.step(0.01, a, -cmd);
        assert!((l.state.x - r.state.x).abs() < 1e-12);
        assert!(((l.state.y + 2.0) + (r.state.y + 2.0)).abs() < 1e-12);
        assert!((l.state.yaw + r.state.yaw).abs() < 1e-12);
        assert!((l.state.steer + r.state.steer).abs() < 1e-12);
    }
}

#[test]
fn limits_hold() {
    let mut b = car_at(0.0, 1.0, 0.0);
    let p = b.params;
    let dt = 0.01;
    // The steering rate: 0.007 rad per 10 ms step towards a far command.
    let mut last = 0.0;
    for _ in 0..200 {
        b.step(dt, 0.0, 5.0);
        let d = b.state.steer - last;
        assert!(d <= p.steer_rate_max * dt + 1e-12 && d >= 0.0);
        assert!(b.state.steer <= p.steer_max);
        last = b.state.steer;
    }
    assert_eq!(b.state.steer, p.steer_max);
    assert!(b.last_limits().steer_angle && !b.last_limits().steer_rate);
    b.step(dt, 0.0, -p.steer_max);
    assert!(b.last_limits().steer_rate);
    // Acceleration clipped; the speed stops at 0 (no reversing): 1 m/s at -5 m/s^2 stops
    // after 0.1 m.
    let mut c = car_at(0.0, 1.0, 0.0);
    let applied = c.step(1.0, -50.0, 0.0);
    assert!(c.last_limits().accel);
    assert_eq!(c.state.v, 0.0);
    assert!((c.state.x - 1.1).abs() < 1e-12);
    assert!((applied + 1.0).abs() < 1e-12);
    c.step(1.0, -5.0, 0.0);
    assert_eq!(c.state.v, 0.0);
    assert!((c.state.x - 1.1).abs() < 1e-12);
    let mut d = car_at(0.0, 0.0, 0.0);
    d.step(1.0, 50.0, f64::NAN);
    assert_eq!(d.state.v, p.accel_max);
    assert_eq!(d.state.steer, 0.0);
}

#[test]
fn presets_are_consistent() {
    let f = CarParams::full_scale();
    let s = CarParams::scale_1_25();
    assert!((s.wheelbase * 25.0 - f.wheelbase).abs() < 1e-12);
    assert!((s.lat_accel_max * 25.0 - f.lat_accel_max).abs() < 1e-12);
    assert_eq!(
        (s.steer_max, s.steer_rate_max),
        (f.steer_max, f.steer_rate_max)
    );
    // The same steering limit at the scaled speed (kinematic scaling).
    assert!((f.steer_limit(20.0) - s.steer_limit(0.8)).abs() < 1e-12);
    assert_eq!(f.steer_limit(0.0), f.steer_max);
    assert!(f.steer_limit(30.0) < 0.02);
}

/// A smooth (cosine) lane change of `width` m over `dur` s at `v` m/s, starting at t = 1 s:
/// position, velocity, acceleration at time t.
fn lane_change(width: f64, dur: f64, v: f64, t: f64) -> [f64; 6] {
    let s = ((t - 1.0) / dur).clamp(0.0, 1.0);
    let inside = t > 1.0 && t < 1.0 + dur;
    let y = width * (1.0 - (PI * s).cos()) / 2.0;
    let vy = if inside {
        width * PI * (PI * s).sin() / (2.0 * dur)
    } else {
        0.0
    };
    let ay = if inside {
        width * PI * PI * (PI * s).cos() / (2.0 * dur * dur)
    } else {
        0.0
    };
    [v * t, y, v, vy, 0.0, ay]
}

/// The plan a replanning controller would hand over at `t`: N = 48 rows of T = 0.25 s of
/// the lane change, controls consistent with the rows' velocities.
fn plan_at(width: f64, dur: f64, v: f64, t: f64) -> ([[f64; 4]; 49], [[f64; 2]; 48]) {
    let dt = 0.25;
    let mut states = [[0.0; 4]; 49];
    let mut controls = [[0.0; 2]; 48];
    for (k, s) in states.iter_mut().enumerate() {
        let r = lane_change(width, dur, v, t + k as f64 * dt);
        *s = [r[0], r[1], r[2], r[3]];
    }
    for k in 0..48 {
        controls[k] = [
            (states[k + 1][2] - states[k][2]) / dt,
            (states[k + 1][3] - states[k][3]) / dt,
        ];
    }
    (states, controls)
}

#[derive(Debug)]
struct Run {
    lateral_max: f64,
    heading_max: f64,
    /// After the first 2 s (the initial offset's transient).
    lateral_settled: f64,
}

/// Drives the bicycle along the lane change with the tracker at 100 Hz, a new plan every
/// 10 ms (a fixed reference: the plan does not restart from the car), the car starting
/// `offset` m to the left and `yaw0` rad off the path. Asserts the limits on every command.
fn drive(p: CarParams, fb: Feedback, width: f64, v: f64, offset: f64, yaw0: f64) -> Run {
    let mut tracker = Tracker::new(p);
    tracker.gains.feedback = fb;
    let mut car = Bicycle::new(
        p,
        CarState {
            x: 0.0,
            y: offset,
            yaw: yaw0,
            v,
            steer: 0.0,
        },
    );
    let dt = 0.01;
    let mut run = Run {
        lateral_max: 0.0,
        heading_max: 0.0,
        lateral_settled: 0.0,
    };
    for k in 0..800 {
        let t = k as f64 * dt;
        let (states, controls) = plan_at(width, 4.0, v, t);
        let tr = tracker.track(&states, &controls, 0.25, &car.state);
        let c = tr.command;
        assert_eq!(c.valid, 1);
        assert!(c.steer.abs() <= p.steer_limit(car.state.v) + 1e-12);
        assert!(c.accel >= p.accel_min && c.accel <= p.accel_max);
        run.lateral_max = run.lateral_max.max(tr.lateral_error.abs());
        run.heading_max = run.heading_max.max(tr.heading_error.abs());
        if t >= 2.0 {
            run.lateral_settled = run.lateral_settled.max(tr.lateral_error.abs());
        }
        let before = car.state.steer;
        car.step(dt, c.accel, c.steer);
        assert!((car.state.steer - before).abs() <= p.steer_rate_max * dt + 1e-12);
    }
    run
}

#[test]
fn tracks_a_full_scale_lane_change() {
    // 3.5 m at 20 m/s over 4 s: peak lateral acceleration 1.08 m/s^2.
    let r = drive(
        CarParams::full_scale(),
        Feedback::Stanley,
        3.5,
        20.0,
        0.0,
        0.0,
    );
    assert!(r.lateral_max < 0.02, "{r:?}");
    assert!(r.heading_max < 0.006, "{r:?}");
    // From 0.5 m and 0.05 rad off: back within 5 cm after 2 s, never more than 0.7 m off (0.64 m measured: the initial heading points away).
    let r = drive(
        CarParams::full_scale(),
        Feedback::Stanley,
        3.5,
        20.0,
        0.5,
        0.05,
    );
    assert!(r.lateral_settled < 0.05, "{r:?}");
    assert!(r.lateral_max < 0.7, "{r:?}");
}

#[test]
fn tracks_the_scaled_lane_change() {
    // The 1:25 analogue: 0.14 m at 0.8 m/s over 4 s; errors scale by 1/25.
    let p = CarParams::scale_1_25();
    let r = drive(p, Feedback::Stanley, 0.14, 0.8, 0.0, 0.0);
    assert!(r.lateral_max < 0.02 / 25.0, "{r:?}");
    assert!(r.heading_max < 0.006, "{r:?}");
    let r = drive(p, Feedback::Stanley, 0.14, 0.8, 0.02, 0.05);
    assert!(r.lateral_settled < 0.05 / 25.0, "{r:?}");
    assert!(r.lateral_max < 0.7 / 25.0, "{r:?}");
}

#[test]
fn stanley_tracks_better_than_pure_pursuit() {
    // The measurement behind the default feedback (docs/vehicle.md).
    let p = CarParams::full_scale();
    for &(offset, yaw0) in &[(0.0, 0.0), (0.5, 0.05)] {
        let s = drive(p, Feedback::Stanley, 3.5, 20.0, offset, yaw0);
        let q = drive(p, Feedback::PurePursuit, 3.5, 20.0, offset, yaw0);
        eprintln!("offset {offset} yaw {yaw0}: stanley {s:?}, pure pursuit {q:?}");
        assert!(s.lateral_settled < q.lateral_settled, "{s:?} vs {q:?}");
    }
}

#[test]
fn an_unusable_plan_gives_an_invalid_command() {
    let t = Tracker::new(CarParams::full_scale());
    let car = CarState {
        v: 10.0,
        steer: 0.1,
        ..CarState::default()
    };
    let (mut states, controls) = plan_at(3.5, 4.0, 20.0, 0.0);
    assert_eq!(t.track(&states, &controls, 0.25, &car).command.valid, 1);
    assert_eq!(
        t.track(&states[..1], &controls, 0.25, &car).command.valid,
        0
    );
    assert_eq!(t.track(&[], &[], 0.25, &car).command.valid, 0);
    assert_eq!(
        t.track(&states, &controls[..3], 0.25, &car).command.valid,
        0
    );
    assert_eq!(t.track(&states, &controls, 0.0, &car).command.valid, 0);
    states[7][1] = f64::NAN;
    let c = t.track(&states, &controls, 0.25, &car).command;
    assert_eq!((c.valid, c.accel, c.steer), (0, 0.0, 0.1));
}

#[test]
fn tracking_does_not_allocate() {
    let t = Tracker::new(CarParams::full_scale());
    let (states, controls) = plan_at(3.5, 4.0, 20.0, 1.5);
    let car = CarState {
        x: 30.0,
        y: 0.5,
        v: 19.0,
        ..CarState::default()
    };
    let mut pp = t;
    pp.gains.feedback = Feedback::PurePursuit;
    let mut b = Bicycle::new(t.params, car);
    let before = thread_allocations();
    let a = t.track(&states, &controls, 0.25, &car);
    let c = pp.track(&states, &controls, 0.25, &car);
    b.step(0.01, a.command.accel, c.command.steer);
    assert_eq!(thread_allocations(), before);
    assert_eq!(a.command.valid, 1);
}

#[test]
fn commands_are_finite_and_within_limits_for_random_plans() {
    let mut rng = Rng::splitmix64(23);
    for case in 0..3000 {
        let p = if case % 2 == 0 {
            CarParams::full_scale()
        } else {
            CarParams::scale_1_25()
        };
        let mut t = Tracker::new(p);
        if case % 3 == 0 {
            t.gains.feedback = Feedback::PurePursuit;
        }
        let n = 2 + rng.below(47);
        let mut states = [[0.0; 4]; 49];
        let mut controls = [[0.0; 2]; 48];
        let scale = 10f64.powf(rng.range(-3.0, 3.0));
        for s in states.iter_mut().take(n + 1) {
            for v in s.iter_mut() {
                *v = scale * rng.range(-1.0, 1.0);
            }
        }
        // Some plans stand still or repeat a point.
        if case % 7 == 0 {
            states[1] = states[0];
        }
        for c in controls.iter_mut().take(n) {
            for v in c.iter_mut() {
                *v = scale * rng.range(-1.0, 1.0);
            }
        }
        let car = CarState {
            x: scale * rng.range(-1.0, 1.0),
            y: scale * rng.range(-1.0, 1.0),
            yaw: rng.range(-4.0, 4.0),
            v: scale * rng.range(0.0, 1.0),
            steer: rng.range(-p.steer_max, p.steer_max),
        };
        let dt = rng.range(0.01, 1.0);
        let tr = t.track(&states[..=n], &controls[..n], dt, &car);
        let c = tr.command;
        assert_eq!(c.valid, 1, "case {case}");
        for v in [
            c.accel,
            c.steer,
            c.speed,
            tr.lateral_error,
            tr.heading_error,
        ] {
            assert!(v.is_finite(), "case {case}: {tr:?}");
        }
        assert!(c.steer.abs() <= p.steer_limit(car.v) + 1e-12, "case {case}");
        assert!(
            c.accel >= p.accel_min && c.accel <= p.accel_max,
            "case {case}"
        );
        assert!(c.speed >= 0.0);
        assert!(tr.heading_error.abs() <= PI + 1e-12);
    }
}

#[test]
fn errors_measure_the_offset_from_the_path() {
    let t = Tracker::new(CarParams::full_scale());
    let (states, controls) = plan_at(3.5, 4.0, 20.0, 0.0);
    // Straight section before the change: 0.3 m left of the path, heading 0.02 rad left.
    let car = CarState {
        x: 10.0,
        y: 0.3,
        yaw: 0.02,
        v: 20.0,
        steer: 0.0,
    };
    let (lat, head) = t.errors(&states, &controls, 0.25, &car);
    assert!((lat - 0.3).abs() < 1e-9 && (head - 0.02).abs() < 1e-9);
    let right = CarState {
        y: -0.3,
        yaw: -0.02,
        ..car
    };
    let (lat, head) = t.errors(&states, &controls, 0.25, &right);
    assert!((lat + 0.3).abs() < 1e-9 && (head + 0.02).abs() < 1e-9);
}
