use super::*;
use crate::assemble::Assembler;
use crate::datagram::{Datagram, Item};
use corra_config::ObstacleName;

fn base_cfg() -> Config {
    Config::default()
}

fn scenario(extra: &str, obstacles: &str) -> Scenario {
    let duration = if extra.contains("duration_s") {
        ""
    } else {
        "duration_s = 30.0\n"
    };
    let text = format!(
        "{duration}seed = 5\n{extra}\n[road]\nn_lanes = 3\nlane_width = 4.0\n[ego]\nx = 0.0\nlane = 0\nspeed = 20.0\n{obstacles}"
    );
    Scenario::from_toml_str(&text, "test").unwrap()
}

const TWO: &str = r#"
[[obstacles]]
name = "car_1"
id = 4
x = 60.0
lane = 1
speed = 10.0
[[obstacles]]
name = "car_2"
id = 9
x = 120.0
lane = 2
speed = 12.0
behaviour = { kind = "lane_change", at_s = 1.0, to_lane = 1, duration_s = 2.0 }
"#;

fn cfg_with_ids(s: &Scenario) -> Config {
    let mut c = base_cfg();
    c.vicon.obstacles = s
        .obstacles
        .iter()
        .map(|o| ObstacleName {
            name: o.name.clone(),
            id: o.id,
        })
        .collect();
    c
}

/// 400 frames of scenario `TWO` (with `extra` keys) emitted, parsed and assembled: every
/// frame equals the truth; returns the assembler's counters.
fn round_trip_to_the_truth(extra: &str) -> crate::assemble::Stats {
    let s = scenario(extra, TWO);
    let mut cfg = cfg_with_ids(&s);
    // The fit is exact for the quadratic pieces of the lane change (the bounds below);
    // the Kalman filter has its own test in estimate::tests.
    cfg.vicon.estimator = corra_config::Estimator::LeastSquares;
    // A non-trivial Vicon placement of the road.
    cfg.vicon.transform.origin_x_mm = 12_345.0;
    cfg.vicon.transform.origin_y_mm = -6_789.0;
    cfg.vicon.transform.heading_rad = 0.7;
    let mut sim = Simulator::new(&s, &cfg).unwrap();
    let mut asm = Assembler::new(&cfg.vicon, shm_types::SOURCE_SIM);
    let mut now = 0u64;
    for k in 0..400 {
        let truth = *sim.truth();
        let mut frames = Vec::new();
        sim.emit(&mut |d| asm.datagram(d, now, &mut |f| frames.push(*f)));
        assert_eq!(frames.len(), 1, "one complete frame per emitted frame");
        let f = frames[0];
        assert_eq!(f.vicon_frame, truth.vicon_frame);
        assert_eq!(f.n_obstacles, 2);
        for (got, want) in
            std::iter::once((&f.ego, &truth.ego)).chain(f.obstacles().iter().zip(truth.obstacles()))
        {
            assert_eq!(got.id, want.id);
            assert!(got.is_valid());
            assert!(
                (got.x - want.x).abs() < 1e-9 && (got.y - want.y).abs() < 1e-9,
                "{got:?} {want:?}"
            );
            // The lane change (1 s .. 3 s) is a cosine profile whose acceleration steps at
            // its start and end: the 40 ms fit lags there for one window.
            let near_step = (100..106).contains(&k) || (300..306).contains(&k);
            if k > 5 && !near_step {
                assert!(
                    (got.vx - want.vx).abs() < 1e-6,
                    "k {k}: {} vs {}",
                    got.vx,
                    want.vx
                );
                assert!(
                    (got.vy - want.vy).abs() < 5e-3,
                    "k {k}: {} vs {}",
                    got.vy,
                    want.vy
                );
                assert!((wrap(got.yaw - want.yaw)).abs() < 1e-9);
            }
        }
        sim.step(None);
        now += 10_000_000;
    }
    assert_eq!(asm.stats().rejects.total(), 0);
    *asm.stats()
}

#[test]
fn emitted_datagrams_round_trip_through_the_parser_to_the_truth() {
    let st = round_trip_to_the_truth("");
    assert_eq!((st.frames, st.frames_missing, st.restarts), (400, 0, 0));
    assert_eq!(st.frame_wraps, 0);
}

#[test]
fn the_round_trip_holds_across_the_u32_frame_number_wrap() {
    // 196 frames before the wrap: frames 0xFFFF_FF3C ..= 0xFFFF_FFFF, then 0, 1, ...
    let first = u32::MAX - 195;
    let s = scenario(&format!("first_frame = {first}"), TWO);
    let mut sim = Simulator::new(&s, &base_cfg()).unwrap();
    assert_eq!(sim.frame(), u64::from(first));
    let mut numbers = Vec::new();
    for _ in 0..198 {
        sim.emit(&mut |d| numbers.push(Datagram::parse(d).unwrap().frame));
        sim.step(None);
    }
    numbers.dedup();
    assert_eq!(
        numbers[195..],
        [u32::MAX, 0, 1],
        "the datagrams wrap like the Tracker's"
    );
    assert_eq!(
        sim.frame(),
        (1u64 << 32) + 2,
        "the truth's frame count goes on"
    );
    // Positions, velocities (frame-number time across the wrap) and the extended
    // vicon_frame all equal the truth; no gap, no restart, one wrap.
    let st = round_trip_to_the_truth(&format!("first_frame = {first}"));
    assert_eq!((st.frames, st.frames_missing, st.gap_events), (400, 0, 0));
    assert_eq!((st.restarts, st.frame_wraps), (0, 1));
}

#[test]
fn ego_follows_the_double_integrator_and_holds_the_last_command() {
    let s = scenario("", "");
    let cfg = base_cfg();
    let mut sim = Simulator::new(&s, &cfg).unwrap();
    let dt = sim.dt();
    // Before any command: zero acceleration.
    for _ in 0..10 {
        sim.step(None);
    }
    let e = sim.truth().ego;
    assert!((e.x - 20.0 * 10.0 * dt).abs() < 1e-9 && e.vx == 20.0);
    let cmd = ControlCommand {
        seq: 1,
        ux: 1.5,
        uy: 0.4,
        ..ControlCommand::default()
    };
    let (x0, y0) = (e.x, e.y);
    // The same command passed again is held (not new), within the timeout of 0.5 s.
    for _ in 0..40 {
        sim.step(Some(&cmd));
    }
    let t = 40.0 * dt;
    let e = sim.truth().ego;
    assert!(
        (e.x - (x0 + 20.0 * t + 1.5 * t * t / 2.0)).abs() < 1e-9,
        "{}",
        e.x
    );
    assert!((e.y - (y0 + 0.4 * t * t / 2.0)).abs() < 1e-9);
    assert!((e.vx - (20.0 + 1.5 * t)).abs() < 1e-9);
    assert!((e.vy - 0.4 * t).abs() < 1e-9);
    assert_eq!((e.ax, e.ay), (1.5, 0.4));
}

#[test]
fn silent_controller_means_gentle_braking_to_a_stop() {
    let s = scenario("[command]\ntimeout_s = 0.2\ntimeout_decel = 2.0", "");
    let mut sim = Simulator::new(&s, &base_cfg()).unwrap();
    let cmd = ControlCommand {
        seq: 7,
        ux: 0.0,
        uy: 0.0,
        ..ControlCommand::default()
    };
    sim.step(Some(&cmd));
    for _ in 0..20 {
        sim.step(Some(&cmd));
    }
    assert!(
        (sim.truth().ego.vx - 20.0).abs() < 1e-9,
        "within the timeout"
    );
    for _ in 0..100 {
        sim.step(None);
    }
    let v = sim.truth().ego.vx;
    assert!(
        v < 20.0 - 1.5 && v > 20.0 - 2.5,
        "braking at 2 m/s^2 for ~1 s: {v}"
    );
    for _ in 0..2000 {
        sim.step(None);
    }
    assert_eq!(sim.truth().ego.vx, 0.0, "stops, never reverses");
    // A new command (new seq) takes over again.
    let go = ControlCommand {
        seq: 8,
        ux: 1.0,
        ..ControlCommand::default()
    };
    sim.step(Some(&go));
    assert!((sim.truth().ego.vx - sim.dt()).abs() < 1e-12);
}

#[test]
fn actuation_lag_is_first_order() {
    let s = scenario("[noise]\nactuation_lag_s = 0.2", "");
    let mut sim = Simulator::new(&s, &base_cfg()).unwrap();
    let cmd = ControlCommand {
        seq: 1,
        ux: 2.0,
        ..ControlCommand::default()
    };
    for _ in 0..20 {
        sim.step(Some(&cmd));
    }
    // After one time constant: 1 - e^-1 of the step.
    let a = sim.applied_command().0;
    assert!((a - 2.0 * (1.0 - (-1.0f64).exp())).abs() < 1e-9, "{a}");
}

#[test]
fn idm_follower_slows_behind_a_slow_leader_without_collision() {
    let obstacles = r#"
[[obstacles]]
name = "slow"
id = 1
x = 100.0
lane = 1
speed = 8.0
[[obstacles]]
name = "idm"
id = 2
x = 40.0
lane = 1
speed = 14.0
behaviour = { kind = "idm", desired_speed = 14.0 }
"#;
    let s = scenario("duration_s = 60.0", obstacles);
    let cfg = base_cfg();
    let mut sim = Simulator::new(&s, &cfg).unwrap();
    let mut min_gap = f64::INFINITY;
    for _ in 0..6000 {
        let t = sim.step(None);
        let (lead, f) = (t.obstacles[0], t.obstacles[1]);
        min_gap = min_gap.min(lead.x - f.x - cfg.obstacles.length);
    }
    let t = sim.truth();
    assert!(
        (t.obstacles[1].vx - 8.0).abs() < 0.05,
        "follows at the leader's speed: {}",
        t.obstacles[1].vx
    );
    // Steady-state IDM gap: (s0 + v T) / sqrt(1 - (v/v0)^4).
    let v: f64 = 8.0;
    let want = (2.0 + v * 1.5) / (1.0 - (v / 14.0).powi(4)).sqrt();
    let gap = t.obstacles[0].x - t.obstacles[1].x - cfg.obstacles.length;
    assert!((gap - want).abs() < 0.5, "gap {gap} vs {want}");
    assert!(min_gap > 2.0, "never closer than s0: {min_gap}");
    // Free road: accelerates to the desired speed.
    assert!((idm_accel(14.0, None, 14.0, 1.5, 2.0, 1.0, 1.5)).abs() < 1e-12);
    assert!(idm_accel(10.0, None, 14.0, 1.5, 2.0, 1.0, 1.5) > 0.0);
}

#[test]
fn lane_change_moves_smoothly_to_the_target_lane() {
    let s = scenario("", TWO);
    let mut sim = Simulator::new(&s, &cfg_with_ids(&s)).unwrap();
    let mut y_int = sim.truth().obstacles[1].y;
    let mut max_vy: f64 = 0.0;
    for _ in 0..400 {
        let vy0 = sim.truth().obstacles[1].vy;
        let t = sim.step(None);
        let o = t.obstacles[1];
        y_int += 0.5 * (vy0 + o.vy) * 0.01;
        max_vy = max_vy.max(o.vy.abs());
    }
    let o = sim.truth().obstacles[1];
    assert!((o.y - 6.0).abs() < 1e-12 && o.vy == 0.0);
    // vy is the derivative of y: its integral reaches the same place.
    assert!((y_int - 6.0).abs() < 1e-3, "{y_int}");
    // Peak of the cosine profile: pi * 4 m / (2 * 2 s).
    assert!((max_vy - std::f64::consts::PI).abs() < 0.01, "{max_vy}");
}

#[test]
fn noise_dropouts_frame_loss_and_datagram_splitting() {
    let mut obstacles = String::new();
    for i in 0..5 {
        obstacles.push_str(&format!(
            "[[obstacles]]\nname = \"c{i}\"\nid = {}\nx = {}\nlane = 1\nspeed = 10.0\n",
            i + 1,
            50 + 40 * i
        ));
    }
    let s = scenario(
        "datagram_bytes = 256\n[noise]\nposition_m = 0.01\ndropout = 0.1\nframe_loss = 0.05",
        &obstacles,
    );
    let mut sim = Simulator::new(&s, &base_cfg()).unwrap();
    let (mut frames_with_data, mut objects, mut err2, mut datagrams) = (0, 0usize, 0.0, 0);
    let tf = Transform::new(&base_cfg().vicon.transform);
    let n_frames = 4000;
    for _ in 0..n_frames {
        let truth = *sim.truth();
        let mut got_any = false;
        sim.emit(&mut |d| {
            datagrams += 1;
            got_any = true;
            assert!(d.len() <= 256);
            let dg = Datagram::parse(d).unwrap();
            assert_eq!(dg.frame as u64, truth.vicon_frame);
            for it in dg.items() {
                let Item::Object(o) = it else { panic!() };
                objects += 1;
                let (x, _) = tf.to_road(o.translation_mm[0], o.translation_mm[1]);
                let name = crate::datagram::name_str(&o.name);
                let want = if name == "ego" {
                    truth.ego.x
                } else {
                    truth.obstacles[name[1..].parse::<usize>().unwrap()].x
                };
                err2 += (x - want).powi(2);
            }
        });
        if got_any {
            frames_with_data += 1;
        }
        sim.step(None);
    }
    let loss = 1.0 - frames_with_data as f64 / n_frames as f64;
    assert!((loss - 0.05).abs() < 0.015, "frame loss {loss}");
    let per_frame = objects as f64 / frames_with_data as f64;
    assert!(
        (per_frame - 6.0 * 0.9).abs() < 0.1,
        "objects per frame {per_frame}"
    );
    let sigma = (err2 / objects as f64).sqrt();
    assert!((sigma - 0.01).abs() < 0.001, "noise {sigma}");
    // 256-byte datagrams hold 3 objects: ~2 datagrams per frame.
    assert!(datagrams as f64 / frames_with_data as f64 > 1.7);
}

#[test]
fn road_mismatch_is_refused() {
    let s = scenario("", "");
    let mut cfg = base_cfg();
    cfg.road.n_lanes = 2;
    assert!(Simulator::new(&s, &cfg).is_err());
}

#[test]
fn rng_is_deterministic_and_normal() {
    let mut a = seeded_rng(1);
    let mut b = seeded_rng(1);
    let (mut s1, mut s2) = (0.0, 0.0);
    for _ in 0..100_000 {
        let x = a.normal();
        assert_eq!(x, b.normal());
        s1 += x;
        s2 += x * x;
    }
    assert!((s1 / 1e5).abs() < 0.01 && (s2 / 1e5 - 1.0).abs() < 0.02);
}

#[test]
fn collisions_with_the_ground_truth_are_counted() {
    // Obstacle 30 m ahead in the ego's lane at 10 m/s; ego at 20 m/s holding speed: the
    // footprints (4.5 m long) touch when the centre distance is 4.5 m, after 2.55 s.
    let obstacles = "[[obstacles]]\nname = \"c\"\nid = 1\nx = 30.0\nlane = 0\nspeed = 10.0\n";
    let s = scenario("", obstacles);
    let mut sim = Simulator::new(&s, &base_cfg()).unwrap();
    assert!((sim.gap() - (30.0 - 4.5)).abs() < 1e-9);
    for _ in 0..250 {
        sim.step(None);
    }
    assert_eq!(sim.collision_steps(), 0);
    assert!(
        (sim.min_gap() - (25.5 - 25.0)).abs() < 1e-6,
        "{}",
        sim.min_gap()
    );
    for _ in 0..10 {
        sim.step(None);
    }
    assert_eq!(sim.collision_steps(), 5, "steps 256..=260 overlap");
    assert!(sim.min_gap() < 0.0);
    // A neighbour in the next lane (4 m away laterally, 1.8 m wide cars) never collides.
    let obstacles = "[[obstacles]]\nname = \"c\"\nid = 1\nx = 30.0\nlane = 1\nspeed = 10.0\n";
    let mut sim = Simulator::new(&scenario("", obstacles), &base_cfg()).unwrap();
    for _ in 0..1000 {
        sim.step(None);
    }
    assert_eq!(sim.collision_steps(), 0);
    assert!((sim.min_gap() - (4.0 - 1.8)).abs() < 1e-9);
}

fn bicycle_cfg() -> Config {
    let mut c = base_cfg();
    c.vehicle.model = corra_config::VehicleModel::Bicycle;
    c
}

#[test]
fn the_bicycle_ego_drives_the_commanded_arc_and_emits_its_state() {
    let s = scenario("[command]\ntimeout_s = 60.0", "");
    let mut sim = Simulator::new(&s, &bicycle_cfg()).unwrap();
    assert!(sim.is_car());
    let p = sim.car_params().unwrap();
    let dt = sim.dt();
    let delta = 0.05;
    let cmd = CarCommand {
        accel: 0.0,
        steer: delta,
        speed: 20.0,
        valid: 1,
        _pad: 0,
    };
    sim.step_car(Some(&cmd));
    // The steering reaches 0.05 rad at 0.7 rad/s after 8 steps of 10 ms.
    for _ in 0..9 {
        sim.step_car(None);
    }
    assert_eq!(sim.steer_rate_limited_steps(), 7);
    let c0 = sim.car_state().unwrap();
    assert_eq!(c0.steer, delta);
    for _ in 0..200 {
        sim.step_car(None);
    }
    let c1 = sim.car_state().unwrap();
    // Heading change over 2 s: v t tan(delta) / L.
    let turn = 20.0 * 200.0 * dt * delta.tan() / p.wheelbase;
    assert!((c1.yaw - (c0.yaw + turn)).abs() < 1e-9, "{c1:?}");
    let e = sim.truth().ego;
    assert_eq!((e.x, e.y, e.yaw), (c1.x, c1.y, c1.yaw));
    assert!((e.vx - 20.0 * c1.yaw.cos()).abs() < 1e-12);
    assert!((e.vy - 20.0 * c1.yaw.sin()).abs() < 1e-12);
    // Centripetal acceleration v^2 tan(delta) / L, normal to the heading.
    let lat = 400.0 * delta.tan() / p.wheelbase;
    assert!((e.ax + lat * c1.yaw.sin()).abs() < 1e-9);
    assert!((e.ay - lat * c1.yaw.cos()).abs() < 1e-9);
}

#[test]
fn the_bicycle_brakes_on_an_invalid_or_missing_command() {
    let s = scenario("[command]\ntimeout_s = 0.2\ntimeout_decel = 2.0", "");
    let mut sim = Simulator::new(&s, &bicycle_cfg()).unwrap();
    let go = CarCommand {
        accel: 1.0,
        steer: 0.0,
        speed: 21.0,
        valid: 1,
        _pad: 0,
    };
    for _ in 0..10 {
        sim.step_car(Some(&go));
    }
    assert!((sim.car_state().unwrap().v - 20.1).abs() < 1e-9);
    // Silence: the command is held for 0.2 s, then braking at 2 m/s^2.
    for _ in 0..20 {
        sim.step_car(None);
    }
    assert!((sim.car_state().unwrap().v - 20.3).abs() < 1e-9);
    for _ in 0..100 {
        sim.step_car(None);
    }
    let v = sim.car_state().unwrap().v;
    assert!(v < 20.3 - 1.7 && v > 20.3 - 2.1, "{v}");
    // An invalid command brakes at once; the car stops, never reverses.
    let stop = CarCommand {
        valid: 0,
        accel: 3.0,
        ..go
    };
    sim.step_car(Some(&stop));
    assert!(sim.car_state().unwrap().v < v);
    for _ in 0..2000 {
        sim.step_car(None);
    }
    assert_eq!(sim.car_state().unwrap().v, 0.0);
    assert_eq!(sim.truth().ego.vx, 0.0);
}

#[test]
fn the_bicycle_follows_the_controllers_plan_through_step() {
    // A plan of a 4 m lane change over 4 s at 20 m/s, sent every 10 ms as the controller
    // would (re-planned from the car's position along the same path), with the car command
    // its tracking law computes from it at the car's state.
    let tracker = corra_core::vehicle::Tracker::new(corra_core::vehicle::CarParams::full_scale());
    let s = scenario("[command]\ntimeout_s = 60.0", "");
    let mut sim = Simulator::new(&s, &bicycle_cfg()).unwrap();
    let y0 = sim.truth().ego.y;
    let path = |t: f64| {
        let u = (t / 4.0).clamp(0.0, 1.0);
        let pi = std::f64::consts::PI;
        let inside = t > 0.0 && t < 4.0;
        (
            y0 + 4.0 * (1.0 - (pi * u).cos()) / 2.0,
            if inside {
                4.0 * pi * (pi * u).sin() / 8.0
            } else {
                0.0
            },
        )
    };
    let mut cmd = ControlCommand {
        horizon: 48,
        dt: 0.25,
        ..ControlCommand::default()
    };
    let mut worst = 0.0f64;
    for k in 0..600u64 {
        let t = k as f64 * sim.dt();
        cmd.seq = k + 1;
        for i in 0..=48 {
            let ti = t + i as f64 * 0.25;
            let (y, vy) = path(ti);
            cmd.plan_states[i] = [20.0 * ti, y, 20.0, vy];
        }
        for i in 0..48 {
            cmd.plan_controls[i] = [
                0.0,
                (cmd.plan_states[i + 1][3] - cmd.plan_states[i][3]) / 0.25,
            ];
        }
        let car = sim.car_state().expect("a bicycle");
        cmd.car = tracker
            .track(
                &cmd.plan_states[..=48],
                &cmd.plan_controls[..48],
                0.25,
                &car,
            )
            .command;
        let e = sim.step(Some(&cmd)).ego;
        let (y, _) = path((k + 1) as f64 * sim.dt());
        worst = worst.max((e.y - y).abs());
    }
    let e = sim.truth().ego;
    assert!(
        (e.y - (y0 + 4.0)).abs() < 0.02,
        "ends in the next lane: {e:?}"
    );
    assert!(worst < 0.05, "lateral error {worst}");
    assert!(e.yaw.abs() < 0.005);
}

#[test]
fn a_car_command_moves_the_point_mass_along_its_heading() {
    let s = scenario("", "");
    let mut sim = Simulator::new(&s, &base_cfg()).unwrap();
    assert!(!sim.is_car() && sim.car_state().is_none());
    let c = CarCommand {
        accel: 1.0,
        steer: 0.0,
        speed: 20.0,
        valid: 1,
        _pad: 0,
    };
    sim.step_car(Some(&c));
    let e = sim.truth().ego;
    assert!((e.vx - (20.0 + sim.dt())).abs() < 1e-12 && e.vy == 0.0);
}
