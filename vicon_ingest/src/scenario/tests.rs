use super::*;

fn repo(p: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(p)
}

fn full_scale(n_lanes: u32) -> Config {
    let mut c = Config::load(&repo("configs/full_scale.toml")).unwrap();
    c.road.n_lanes = n_lanes;
    c
}

const PAPER: [(&str, u32, usize); 6] = [
    ("paper_2lane_5", 2, 5),
    ("paper_2lane_7", 2, 7),
    ("paper_2lane_9", 2, 9),
    ("paper_3lane_5", 3, 5),
    ("paper_3lane_7", 3, 7),
    ("paper_3lane_9", 3, 9),
];

#[test]
fn shipped_paper_scenarios_load_match_the_config_and_keep_overtaking_possible() {
    for (name, lanes, n) in PAPER {
        let s = Scenario::load(&repo(&format!("scenarios/sim/{name}.toml"))).unwrap();
        s.check_against(&full_scale(lanes)).unwrap();
        assert_eq!(s.name, name);
        assert_eq!((s.road.n_lanes, s.obstacles.len()), (lanes, n));
        assert_eq!(s.road.lane_width, 4.0);
        assert_eq!((s.ego.lane, s.ego.speed), (0, 20.0));
        for o in &s.obstacles {
            assert!((8.0..=15.0).contains(&o.speed), "{name} {}", o.name);
            assert!((100.0..=400.0).contains(&o.x), "{name} {}", o.name);
        }
        // Over the whole run (constant speeds): no two obstacles in one lane come closer
        // than 25 m, and on two lanes no two obstacles run side by side within 35 m, so a
        // gap to pass through always exists.
        for (i, a) in s.obstacles.iter().enumerate() {
            for b in &s.obstacles[i + 1..] {
                let mut t = 0.0;
                while t <= s.duration_s {
                    let dx = ((a.x + a.speed * t) - (b.x + b.speed * t)).abs();
                    if a.lane == b.lane {
                        assert!(dx >= 25.0, "{name}: {} and {} at t={t}", a.name, b.name);
                    } else if lanes == 2 {
                        assert!(dx >= 35.0, "{name}: {} and {} at t={t}", a.name, b.name);
                    }
                    t += 0.1;
                }
            }
        }
    }
}

#[test]
fn builtin_default_is_the_3_lane_5_obstacle_case() {
    let s = Scenario::builtin_default().unwrap();
    assert_eq!(s.name, "paper_3lane_5");
    let cfg = full_scale(3);
    assert_eq!(Scenario::for_config(&cfg).unwrap(), s);
}

#[test]
fn scaled_city_matches_its_config() {
    let cfg = Config::load(&repo("configs/scaled_city.toml")).unwrap();
    let s = Scenario::load(&repo("scenarios/sim/scaled_city.toml")).unwrap();
    s.check_against(&cfg).unwrap();
    assert!(
        s.obstacles
            .iter()
            .any(|o| matches!(o.behaviour, Behaviour::Idm { .. }))
    );
    assert!(
        s.obstacles
            .iter()
            .any(|o| matches!(o.behaviour, Behaviour::LaneChange { .. }))
    );
}

const MINIMAL: &str = r#"
duration_s = 10.0
[road]
n_lanes = 3
lane_width = 4.0
[ego]
lane = 0
speed = 20.0
[[obstacles]]
name = "car_1"
id = 1
x = 50.0
lane = 1
speed = 10.0
"#;

fn err(text: &str) -> String {
    Scenario::from_toml_str(text, "t.toml")
        .unwrap_err()
        .to_string()
}

#[test]
fn defaults_of_a_minimal_scenario() {
    let s = Scenario::from_toml_str(MINIMAL, "t").unwrap();
    assert_eq!(s.obstacles[0].behaviour, Behaviour::Constant);
    assert_eq!(s.datagram_bytes, 1024);
    assert_eq!(s.first_frame, 1);
    assert_eq!(s.noise, ScenarioNoise::default());
    assert_eq!(s.lane_centre(1), 6.0);
}

#[test]
fn bad_scenarios_name_the_key_and_the_expectation() {
    let e = err(&MINIMAL.replace("lane = 1", "lane = 3"));
    assert!(
        e.contains("obstacles[0].lane") && e.contains("[0, 2]"),
        "{e}"
    );
    let e = err(&format!(
        "{MINIMAL}\n[[obstacles]]\nname = \"car_2\"\nid = 1\nx = 1.0\nlane = 0\nspeed = 1.0\n"
    ));
    assert!(
        e.contains("obstacles[1].id") && e.contains("no other obstacle"),
        "{e}"
    );
    let e = err(&MINIMAL.replace(
        "speed = 10.0",
        "speed = 10.0\nbehaviour = { kind = \"teleport\" }",
    ));
    assert!(e.contains("t.toml") && e.contains("teleport"), "{e}");
    let e = err(&MINIMAL.replace("duration_s = 10.0", "duration_s = 10.0\nfoo = 1"));
    assert!(e.contains("foo"), "{e}");
    let e = err(&MINIMAL.replace("speed = 10.0", "speed = nan"));
    assert!(e.contains("obstacles[0].speed"), "{e}");
    let e = err(&MINIMAL.replace(
        "speed = 10.0",
        "speed = 10.0\nbehaviour = { kind = \"lane_change\", at_s = 1.0, to_lane = 9 }",
    ));
    assert!(e.contains("behaviour.to_lane"), "{e}");
    let e = err(&MINIMAL.replace(
        "duration_s = 10.0",
        "duration_s = 10.0\ndatagram_bytes = 40",
    ));
    assert!(e.contains("datagram_bytes"), "{e}");
    for bad in ["-1", "4294967296", "1.5"] {
        let e = err(&MINIMAL.replace(
            "duration_s = 10.0",
            &format!("duration_s = 10.0\nfirst_frame = {bad}"),
        ));
        assert!(e.contains("first_frame") && e.contains("u32"), "{bad}: {e}");
    }
    let s = Scenario::from_toml_str(
        &MINIMAL.replace(
            "duration_s = 10.0",
            "duration_s = 10.0\nfirst_frame = 4294967295",
        ),
        "t",
    )
    .unwrap();
    assert_eq!(s.first_frame, u32::MAX);
    let e = err(&MINIMAL.replace("name = \"car_1\"", "name = \"\""));
    assert!(e.contains("obstacles[0].name"), "{e}");
}

#[test]
fn mismatch_with_the_config_is_refused() {
    let s = Scenario::from_toml_str(MINIMAL, "t").unwrap();
    let e = s.check_against(&full_scale(2)).unwrap_err().to_string();
    assert!(e.contains("road.n_lanes") && e.contains("= 2"), "{e}");
    let mut cfg = full_scale(3);
    cfg.road.lane_width = 3.5;
    assert!(
        s.check_against(&cfg)
            .unwrap_err()
            .to_string()
            .contains("road.lane_width")
    );
    let mut cfg = full_scale(3);
    cfg.vicon.obstacles = vec![corra_config::ObstacleName {
        name: "car_1".into(),
        id: 4,
    }];
    let e = s.check_against(&cfg).unwrap_err().to_string();
    assert!(e.contains("obstacles[0].id") && e.contains("4"), "{e}");
    cfg.vicon.obstacles[0].name = "other".into();
    assert!(
        s.check_against(&cfg)
            .unwrap_err()
            .to_string()
            .contains("vicon.obstacles")
    );
    let mut cfg = full_scale(3);
    cfg.vicon.ego = "car_1".into();
    assert!(
        s.check_against(&cfg)
            .unwrap_err()
            .to_string()
            .contains("ego")
    );
    assert!(matches!(
        Scenario::load(Path::new("/nonexistent/x.toml")),
        Err(ScenarioError::Read { .. })
    ));
}

mod fuzz {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(500))]

        /// Scenario files are outside input: arbitrary edits of a valid file and arbitrary
        /// values in every numeric field give a scenario or an error, never a panic.
        #[test]
        fn edited_scenarios_never_panic(at in any::<proptest::sample::Index>(), len in 0usize..20, insert in "[ -~\n]{0,20}") {
            let i = at.index(MINIMAL.len());
            let j = (i + len).min(MINIMAL.len());
            if MINIMAL.is_char_boundary(i) && MINIMAL.is_char_boundary(j) {
                let text = format!("{}{}{}", &MINIMAL[..i], insert, &MINIMAL[j..]);
                if let Ok(s) = Scenario::from_toml_str(&text, "fuzz") {
                    let _ = s.check_against(&full_scale(3));
                }
            }
        }

        #[test]
        fn any_numbers_are_validated(
            d in any::<f64>(), x in any::<f64>(), v in any::<f64>(), lane in any::<u32>(),
            noise in any::<f64>(), bytes in any::<u64>(),
        ) {
            let num = |f: f64| if f.is_nan() { "nan".to_string() } else if f.is_infinite() { if f > 0.0 { "inf".into() } else { "-inf".into() } } else { format!("{f:e}") };
            let text = format!(
                "duration_s = {}\ndatagram_bytes = {}\n[road]\nn_lanes = 3\nlane_width = 4.0\n[ego]\nlane = 0\nspeed = {}\n[noise]\nposition_m = {}\n[[obstacles]]\nname = \"c\"\nid = 1\nx = {}\nlane = {lane}\nspeed = 1.0\n",
                num(d), bytes, num(v), num(noise), num(x)
            );
            if let Ok(s) = Scenario::from_toml_str(&text, "fuzz") {
                prop_assert!(s.duration_s.is_finite() && s.duration_s > 0.0);
                prop_assert!(s.obstacles[0].x.is_finite() && s.obstacles[0].lane < 3);
                prop_assert!(s.ego.speed.is_finite() && s.ego.speed >= 0.0);
                prop_assert!(s.noise.position_m.is_finite());
            }
        }
    }
}
