use super::*;

/// A valid object sample at (x, y) moving along x at `vx` (also used by `plots`' tests).
pub(super) fn obj(id: u32, x: f64, y: f64, vx: f64) -> ObjSample {
    ObjSample {
        id,
        x,
        y,
        vx,
        vy: 0.0,
        yaw: 0.0,
        valid: true,
    }
}

fn geometry() -> Geometry {
    Geometry {
        ego_length: 4.5,
        ego_width: 1.8,
        obstacle_length: 4.5,
        obstacle_width: 1.8,
        road_width: 12.0,
        desired_speed: 25.0,
    }
}

/// Ego at 20 m/s from x = 0 in the lane at `ego_y`; one obstacle at 10 m/s from x = 50 at
/// `obs_y`; 100 Hz for `secs` seconds.
fn straight_run(ego_y: f64, obs_y: f64, secs: f64) -> Recording {
    let mut rec = Recording::default();
    let n = (secs * 100.0) as usize;
    for k in 0..=n {
        let t = k as f64 * 0.01;
        rec.frames.push(FrameRec {
            t,
            seq: k as u64 + 1,
            ego: obj(0, 20.0 * t, ego_y, 20.0),
            obstacles: vec![obj(7, 50.0 + 10.0 * t, obs_y, 10.0)],
        });
    }
    rec
}

#[test]
fn a_rear_end_run_has_one_collision_at_the_computed_time() {
    // Bumper gap 50 - 4.5 = 45.5 m closes at 10 m/s: contact at t = 4.55 s; the footprints
    // overlap until the ego's rear passes the obstacle's front, 20t - 2.25 > 50 + 10t + 2.25,
    // t > 5.45 s. Overlap lasts 0.9 s.
    let rec = straight_run(2.0, 2.0, 8.0);
    let m = compute(&rec, &geometry());
    assert_eq!(m.collisions, 1);
    assert!(
        (m.collision_time_s - 0.9).abs() < 0.015,
        "{}",
        m.collision_time_s
    );
    assert_eq!(m.min_gap_m, Some(0.0));
    assert_eq!(m.min_gap_obstacle, Some(7));
    let ttp = m.time_to_pass_s.expect("passed");
    assert!(ttp > 5.45 && ttp < 5.47, "{ttp}");
    assert!((m.mean_speed_mps.expect("speed") - 20.0).abs() < 1e-12);
    assert!((m.speed_ratio.expect("ratio") - 0.8).abs() < 1e-12);
    assert_eq!(m.off_road_frames, 0);
}

#[test]
fn passing_in_the_next_lane_keeps_the_lateral_gap() {
    // Lane centres 2 and 6, widths 1.8: the sides are 4 - 1.8 = 2.2 m apart.
    let rec = straight_run(2.0, 6.0, 8.0);
    let m = compute(&rec, &geometry());
    assert_eq!(m.collisions, 0);
    assert_eq!(m.collision_time_s, 0.0);
    assert!((m.min_gap_m.expect("gap") - 2.2).abs() < 1e-9);
    assert!(m.time_to_pass_s.is_some());
}

#[test]
fn a_run_that_never_passes_reports_none_and_off_road_frames_are_counted() {
    let rec = straight_run(0.5, 6.0, 3.0);
    let m = compute(&rec, &geometry());
    assert_eq!(m.time_to_pass_s, None);
    // y = 0.5 with width 1.8: the right side is at -0.4, off the road in every frame.
    assert_eq!(m.off_road_frames, rec.frames.len());
}

fn cmd(t: f64, seq: u64, lambdas: &[(u32, i32, u32, u32)]) -> CommandRec {
    CommandRec {
        t,
        seq,
        mode: MODE_NORMAL,
        reason: 0,
        ux: 0.0,
        uy: 0.0,
        solve_us: 100.0 * seq as f64,
        solve_status: 1,
        iterations: 3,
        lambdas: lambdas
            .iter()
            .map(|&(id, lambda, source, reason)| LambdaRec {
                id,
                lambda,
                source,
                reason,
            })
            .collect(),
        plan: vec![],
        controls: Vec::new(),
        dt: 0.25,
        car: None,
    }
}

#[test]
fn lambda_segments_sequence_gaps_and_resets() {
    use shm_types::{LREASON_NOT_LLM, LREASON_USED};
    let rec = Recording {
        commands: vec![
            cmd(
                0.0,
                1,
                &[
                    (1, 1, LAMBDA_SRC_RULES, LREASON_NOT_LLM),
                    (2, -1, LAMBDA_SRC_RULES, LREASON_NOT_LLM),
                ],
            ),
            cmd(
                1.0,
                2,
                &[
                    (1, 1, LAMBDA_SRC_RULES, LREASON_NOT_LLM),
                    (2, -1, LAMBDA_SRC_RULES, LREASON_NOT_LLM),
                ],
            ),
            cmd(
                2.0,
                5,
                &[
                    (1, -1, LAMBDA_SRC_LLM, LREASON_USED),
                    (2, -1, LAMBDA_SRC_RULES, LREASON_NOT_LLM),
                ],
            ),
            cmd(3.0, 1, &[(1, -1, LAMBDA_SRC_LLM, LREASON_USED)]),
        ],
        ..Default::default()
    };
    let m = compute(&rec, &geometry());
    assert_eq!(m.commands_missed, 2);
    assert_eq!(m.controller_seq_resets, 1);
    let segs: Vec<(u32, f64, f64, i32, &str)> = m
        .lambda_segments
        .iter()
        .map(|s| {
            (
                s.obstacle_id,
                s.t_start,
                s.t_end,
                s.lambda,
                s.source.as_str(),
            )
        })
        .collect();
    assert_eq!(
        segs,
        vec![
            (1, 0.0, 1.0, 1, "rules"),
            (1, 2.0, 3.0, -1, "llm"),
            (2, 0.0, 2.0, -1, "rules"),
        ]
    );
    assert_eq!(m.mode_time_s.get("normal"), Some(&3.0));
    assert_eq!(m.solve_us_max, Some(500.0));
    let text = summary_text(&m);
    assert!(
        text.contains("obstacle 1: +1 rules (not_llm) 0.0-1.0 s; -1 llm (used) 2.0-3.0 s"),
        "{text}"
    );
}

#[test]
fn non_finite_samples_are_ignored_not_fatal() {
    let mut rec = straight_run(2.0, 6.0, 1.0);
    if let Some(f) = rec.frames.get_mut(3) {
        f.ego.x = f64::NAN;
    }
    if let Some(f) = rec.frames.get_mut(4) {
        f.obstacles.push(obj(9, f64::INFINITY, 2.0, 0.0));
    }
    let m = compute(&rec, &geometry());
    assert_eq!(m.collisions, 0);
    assert!(m.min_gap_m.expect("gap").is_finite());
}

#[test]
fn command_and_frame_lookup_by_time() {
    let rec = straight_run(2.0, 6.0, 1.0);
    assert_eq!(rec.frame_at(0.505).map(|f| f.seq), Some(51));
    assert!(rec.frame_at(-1.0).is_none());
    let rec = Recording {
        commands: vec![cmd(0.0, 1, &[]), cmd(0.5, 2, &[])],
        ..Default::default()
    };
    assert_eq!(rec.command_at(0.7).map(|c| c.seq), Some(2));
    assert_eq!(rec.command_at(0.49).map(|c| c.seq), Some(1));
}

#[test]
fn controller_loop_figures_are_grouped_in_the_summary() {
    let mut rec = straight_run(2.0, 6.0, 1.0);
    let h: BTreeMap<String, f64> = [
        ("wake_p50_us", 77.25),
        ("wake_p99_us", 913.9),
        ("wake_max_us", 7970.8),
        ("deadline_misses", 0.0),
        ("rt_allocs", 0.0),
        ("cycles", 1493.0),
        ("rt_fifo", -1.0),
        ("rt_mlock", 0.0),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    rec.health.insert("corra-controller".into(), h);
    let text = summary_text(&compute(&rec, &geometry()));
    assert!(
        text.contains("wake-up latency p50 77.250 / p99 913.9 / p99.9 ? / max 7970.8 us"),
        "{text}"
    );
    assert!(
        text.contains("cycles 1493, deadline misses 0, allocations in the loop 0"),
        "{text}"
    );
    assert!(!text.contains("compute time"), "{text}");
    assert!(
        text.contains("SCHED_FIFO not requested, mlockall FAILED"),
        "{text}"
    );
}

/// The car's figures: the tracking error is the ego's signed distance from the plan of the
/// newest command with a valid car command (before it: none), and the summary names the
/// largest steering angle and the error's p99; without car commands there are none.
#[test]
fn car_figures_follow_the_plan_of_the_newest_valid_car_command() {
    let mut rec = Recording::default();
    // The plan runs along y = 2 at 20 m/s; the ego drives 0.3 m to its left, then 0.1 m to
    // its right once the second command is in force.
    let plan = |y: f64| -> (Vec<[f64; 4]>, Vec<[f64; 2]>) {
        (
            (0..=8).map(|k| [5.0 * k as f64, y, 20.0, 0.0]).collect(),
            vec![[0.0, 0.0]; 8],
        )
    };
    for k in 0..100u64 {
        let t = k as f64 * 0.01;
        let y = if t < 0.5 { 2.3 } else { 1.9 };
        rec.frames.push(FrameRec {
            t,
            seq: k + 1,
            ego: obj(0, 20.0 * t, y, 20.0),
            obstacles: vec![],
        });
    }
    let mut c0 = cmd(0.05, 1, &[]);
    (c0.plan, c0.controls) = plan(2.0);
    c0.car = Some([0.0, -0.02, 20.0]);
    let mut c1 = cmd(0.5, 2, &[]);
    (c1.plan, c1.controls) = plan(2.0);
    c1.car = Some([0.0, 0.01, 20.0]);
    rec.commands = vec![c0, c1];
    let e = rec.tracking_errors();
    assert_eq!(
        e.len(),
        95,
        "no error before the first car command (t = 0.05)"
    );
    for &(t, lat) in &e {
        let want = if t < 0.5 { 0.3 } else { -0.1 };
        assert!((lat - want).abs() < 1e-9, "t = {t}: {lat} against {want}");
    }
    let m = compute(&rec, &geometry());
    assert_eq!(m.car_steer_abs_max, Some(0.02));
    assert!((m.tracking_lateral_p99_m.expect("car") - 0.3).abs() < 1e-9);
    assert!(
        summary_text(&m).contains("steering |max| 0.020 rad"),
        "{}",
        summary_text(&m)
    );

    rec.commands.iter_mut().for_each(|c| c.car = None);
    let m = compute(&rec, &geometry());
    assert_eq!(
        (m.car_steer_abs_max, m.tracking_lateral_p99_m),
        (None, None)
    );
    assert!(!summary_text(&m).contains("car:"));
}
