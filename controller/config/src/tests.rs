use super::*;

fn err_of(text: &str) -> ConfigError {
    Config::from_toml_str(text, "test.toml").expect_err("config must be refused")
}

#[test]
fn empty_file_gives_the_full_scale_defaults() {
    let c = Config::from_toml_str("", "empty").expect("defaults are valid");
    assert_eq!(c.road.lane_width, 4.0);
    assert_eq!(c.horizon.steps, 48);
    assert!((c.edge_margin() - 1.0).abs() < 1e-12);
    assert!((c.lateral_clearance() - 2.3).abs() < 1e-12);
}

#[test]
fn shipped_configs_parse() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).expect("configs/ exists") {
        let path = entry.expect("dir entry").path();
        if path.extension().is_some_and(|e| e == "toml") {
            Config::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            n += 1;
        }
    }
    assert!(
        n >= 2,
        "expected at least the full-scale and scaled-city configs, found {n}"
    );
}

#[test]
fn scaled_city_scales_lengths_by_1_25() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let full = Config::load(&dir.join("full_scale.toml")).expect("full");
    let city = Config::load(&dir.join("scaled_city.toml")).expect("city");
    assert!((full.road.lane_width / city.road.lane_width - 25.0).abs() < 1e-9);
    assert!((full.corridor.d_rear / city.corridor.d_rear - 25.0).abs() < 1e-9);
    assert!((city.corridor.slope / full.corridor.slope - 25.0).abs() < 1e-9);
}

#[test]
fn typo_in_a_key_is_refused_naming_it() {
    let e = err_of("[road]\nlane_widht = 3.5\n");
    let msg = e.to_string();
    assert!(msg.contains("lane_widht"), "{msg}");
    assert!(
        msg.contains("lane_width"),
        "message should list the expected keys: {msg}"
    );
    let e = err_of("[roda]\n");
    assert!(e.to_string().contains("roda"), "{e}");
}

#[test]
fn out_of_range_value_is_refused_naming_key_value_and_range() {
    let e = err_of("[horizon]\nsteps = 500\n");
    assert_eq!(
        e,
        ConfigError::Invalid {
            key: "horizon.steps".into(),
            value: "500".into(),
            expected: format!("an integer in [2, {MAX_HORIZON}]"),
        }
    );
    let msg = err_of("[ego]\nux_min = 2.0\n").to_string();
    assert!(
        msg.contains("ego.ux_min") && msg.contains('2') && msg.contains("[-20"),
        "{msg}"
    );
    let msg = err_of("[road]\nlane_width = nan\n").to_string();
    assert!(
        msg.contains("road.lane_width") && msg.contains("NaN"),
        "{msg}"
    );
}

#[test]
fn wrong_type_is_refused() {
    let msg = err_of("[horizon]\nsteps = \"many\"\n").to_string();
    assert!(msg.contains("steps"), "{msg}");
}

#[test]
fn desired_speed_above_limit_is_refused() {
    let msg = err_of("[road]\nspeed_limit = 20.0\n[ego]\ndesired_speed = 25.0\n").to_string();
    assert!(msg.contains("ego.desired_speed"), "{msg}");
}

#[test]
fn unknown_llm_provider_is_refused() {
    let msg = err_of("[llm]\nprovider = \"gpt\"\n").to_string();
    assert!(
        msg.contains("llm.provider") && msg.contains("rules"),
        "{msg}"
    );
    let ok = "[llm]\nprovider = \"local\"\n[llm.providers.local]\nbase_url = \"http://127.0.0.1:8080/v1\"\nmodel = \"smollm2\"\n";
    assert!(Config::from_toml_str(ok, "t").is_ok());
    let bad_url = ok.replace("http://127", "ftp://127");
    assert!(
        err_of(&bad_url)
            .to_string()
            .contains("llm.providers.local.base_url")
    );
}

#[test]
fn vicon_section_is_checked() {
    let msg = err_of("[vicon]\nbind = \"nowhere\"\n").to_string();
    assert!(msg.contains("vicon.bind"), "{msg}");
    let dup = "[vicon]\nobstacles = [{name = \"a\", id = 1}, {name = \"b\", id = 1}]\n";
    assert!(err_of(dup).to_string().contains("vicon.obstacles[1].id"));
    let ego = "[vicon]\nego = \"car\"\nobstacles = [{name = \"car\", id = 1}]\n";
    assert!(err_of(ego).to_string().contains("vicon.obstacles[0].name"));
    for (text, key) in [
        ("obstacle_pattern = \"\"", "vicon.obstacle_pattern"),
        (
            "obstacle_pattern = \"car_\\u0001\"",
            "vicon.obstacle_pattern",
        ),
        (
            "obstacle_pattern = \"a_pattern_longer_than_24_bytes\"",
            "vicon.obstacle_pattern",
        ),
        ("confirm_frames = 0", "vicon.confirm_frames"),
        ("confirm_frames = 101", "vicon.confirm_frames"),
        ("evict_after_s = 0.0", "vicon.evict_after_s"),
        ("evict_after_s = -1.0", "vicon.evict_after_s"),
    ] {
        let msg = err_of(&format!("[vicon]\n{text}\n")).to_string();
        assert!(
            msg.contains(key) && msg.contains("expected"),
            "{text}: {msg}"
        );
    }
    let ok = "[vicon]\nobstacle_pattern = \"car_*\"\nconfirm_frames = 5\nevict_after_s = 2.5\n";
    let c = Config::from_toml_str(ok, "ok").expect("valid");
    assert_eq!(
        (
            c.vicon.obstacle_pattern.as_str(),
            c.vicon.confirm_frames,
            c.vicon.evict_after_s
        ),
        ("car_*", 5, 2.5)
    );
}

#[test]
fn paper_preset_uses_the_literal_values() {
    let c = Config::from_toml_str("[corridor]\npreset = \"paper\"\n", "t").expect("valid");
    assert_eq!(c.edge_margin(), 2.0);
    assert_eq!(c.lateral_clearance(), 4.0);
}

#[test]
fn provider_urls_and_key_sources_are_checked_naming_key_value_and_expectation() {
    let with = |extra: &str| format!("[llm.providers.p]\nmodel = \"m\"\n{extra}\n");
    for (url, why) in [
        ("http://", "no host"),
        ("https://", "no host"),
        ("http:///v1", "no host"),
        ("http://:8080/v1", "no host"),
        ("http://api.example.com /v1", "contains ' '"),
        ("http://api.example.com/v1\t", "contains '\\t'"),
        ("http://host:0/v1", "port \"0\""),
        ("http://host:99999/v1", "port \"99999\""),
        ("http://host:/v1", "port \"\""),
        ("http://[::1/v1", "IPv6"),
        ("api.example.com/v1", "no http:// or https:// scheme"),
    ] {
        let msg = err_of(&with(&format!("base_url = {url:?}"))).to_string();
        assert!(msg.contains("llm.providers.p.base_url"), "{url}: {msg}");
        assert!(msg.contains(&format!("{url:?}")), "{url}: {msg}");
        assert!(
            msg.contains("an http:// or https:// URL with a host"),
            "{url}: {msg}"
        );
        assert!(msg.contains(why), "{url}: {why} not in {msg}");
    }
    for url in [
        "http://127.0.0.1:8080/v1",
        "https://api.openai.com/v1",
        "http://[::1]:8080/v1",
        "http://user@localhost/v1",
        "http://localhost",
    ] {
        Config::from_toml_str(&with(&format!("base_url = {url:?}")), "t")
            .unwrap_or_else(|e| panic!("{url}: {e}"));
    }
    let ok = "base_url = \"http://127.0.0.1:1/v1\"\n";
    for (extra, key) in [
        ("api_key_env = \"\"", "llm.providers.p.api_key_env"),
        ("api_key_env = \"1KEY\"", "llm.providers.p.api_key_env"),
        ("api_key_env = \"MY KEY\"", "llm.providers.p.api_key_env"),
        ("credential = \"\"", "llm.providers.p.credential"),
        ("credential = \"a/b\"", "llm.providers.p.credential"),
        ("api_key_file = \"\"", "llm.providers.p.api_key_file"),
    ] {
        let msg = err_of(&with(&format!("{ok}{extra}"))).to_string();
        assert!(msg.contains(key), "{extra}: {msg}");
        assert!(msg.contains("expected"), "{extra}: {msg}");
    }
    let msg = err_of(&with(&format!("{ok}api_key_env = \"\""))).to_string();
    assert!(
        msg.contains("= \"\": expected the name of an environment variable"),
        "{msg}"
    );
    Config::from_toml_str(&with(&format!("{ok}api_key_env = \"OPENAI_API_KEY\"")), "t")
        .expect("a variable name");
}

#[test]
fn ipc_prefix_and_root_path_lengths_are_iceoryx2s_limits() {
    let ipc = |prefix: &str, root: &str| {
        format!("[ipc]\nprefix = \"{prefix}\"\nroot_path = \"{root}\"\n")
    };
    let limit = shm_types::path_limits::MAX_ROOT_AND_PREFIX_LEN;
    assert_eq!(limit, 124);
    let root = "/tmp/x/"; // 7 bytes
    Config::from_toml_str(&ipc(&"p".repeat(limit - 7), root), "t").expect("at the limit");
    for n in [limit - 6, 300] {
        let msg = err_of(&ipc(&"p".repeat(n), root)).to_string();
        assert!(msg.contains("config key `ipc.prefix`"), "{msg}");
        assert!(msg.contains(&format!("({n} bytes)")), "{msg}");
        assert!(
            msg.contains(&format!(
                "expected at most {} bytes with ipc.root_path \"/tmp/x/\"",
                limit - 7
            )),
            "{msg}"
        );
        assert!(msg.contains(&format!("at most {limit} bytes")), "{msg}");
    }
    // A root path without its trailing '/' counts one byte more (iceoryx2 adds it).
    let msg = err_of(&ipc(&"p".repeat(limit - 7), "/tmp/xy")).to_string();
    assert!(msg.contains("ipc.prefix"), "{msg}");
    // A root path that leaves no room for any prefix.
    let long_root = format!("/{}/", "r".repeat(limit - 2));
    let msg = err_of(&ipc("corra_", &long_root)).to_string();
    assert!(msg.contains("config key `ipc.root_path`"), "{msg}");
    assert!(msg.contains(&format!("({limit} bytes)")), "{msg}");
    assert!(msg.contains(&format!("fewer than {limit} bytes")), "{msg}");
}

#[test]
fn an_unusable_root_path_is_refused_naming_the_key() {
    let dir = std::env::temp_dir().join(format!("corra-cfg-root-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let ipc = |root: String| IpcConfig {
        prefix: "corra_".into(),
        root_path: root,
    };
    // Exists and writable; does not exist but can be created.
    ipc(format!("{}/", dir.display()))
        .check_root_path()
        .expect("writable");
    ipc(format!("{}/a/b/iceoryx2/", dir.display()))
        .check_root_path()
        .expect("creatable");
    // Under a regular file: cannot be created.
    let file = dir.join("file");
    std::fs::write(&file, "x").expect("file");
    for root in [
        format!("{}/iceoryx2/", file.display()),
        format!("{}", file.display()),
    ] {
        let msg = ipc(root.clone())
            .check_root_path()
            .expect_err("under a file")
            .to_string();
        assert!(msg.contains("ipc.root_path"), "{msg}");
        assert!(msg.contains(&format!("{root:?}")), "{msg}");
        assert!(msg.contains("not a directory"), "{msg}");
        assert!(
            msg.contains("expected a directory this user can create and write"),
            "{msg}"
        );
    }
    // Where nothing can be created, even by root.
    let msg = ipc("/proc/corra-no-such-dir/iceoryx2/".into())
        .check_root_path()
        .expect_err("under /proc")
        .to_string();
    assert!(
        msg.contains("ipc.root_path") && msg.contains("cannot create"),
        "{msg}"
    );
    // An existing directory without write permission (root may write there: not checked
    // as root).
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        use std::os::unix::fs::PermissionsExt;
        let ro = dir.join("ro");
        std::fs::create_dir_all(&ro).expect("ro");
        std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o555)).expect("chmod");
        let msg = ipc(format!("{}/", ro.display()))
            .check_root_path()
            .expect_err("not writable")
            .to_string();
        assert!(
            msg.contains("ipc.root_path") && msg.contains("not writable"),
            "{msg}"
        );
        std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn output_udp_is_off_by_default_and_checked_naming_the_key() {
    let c = Config::from_toml_str("", "empty").expect("defaults are valid");
    assert!(!c.output.udp_enabled());
    assert_eq!(c.output.bind, "0.0.0.0:0");
    let c = Config::from_toml_str("[output]\nudp = \"\"\n", "off").expect("empty is off");
    assert!(!c.output.udp_enabled());
    for ok in [
        "127.0.0.1:5005",
        "car.local:5005",
        "[::1]:5005",
        "[fe80::1]:65535",
    ] {
        let c = Config::from_toml_str(&format!("[output]\nudp = \"{ok}\"\n"), "ok")
            .unwrap_or_else(|e| panic!("{ok}: {e}"));
        assert!(c.output.udp_enabled());
        assert_eq!(c.output.udp, ok);
    }
    assert_eq!(
        err_of("[output]\nudp = \"foo\"\n").to_string(),
        "config key `output.udp` = \"foo\": expected host:port, such as \"192.168.1.20:5005\" \
         or \"[fe80::1]:5005\", or empty for off (no port)"
    );
    for (bad, why) in [
        (":5005", "no host"),
        ("host:0", "port \"0\" is not in 1..=65535"),
        ("host:70000", "port \"70000\" is not in 1..=65535"),
        ("host:", "port \"\" is not in 1..=65535"),
        ("::1:5005", "an IPv6 host must be in brackets"),
        ("[::1:5005", "an IPv6 host without its closing ']'"),
        ("[nope]:5005", "\"nope\" is not an IPv6 address"),
        ("car local:5005", "whitespace or control characters"),
    ] {
        let msg = err_of(&format!("[output]\nudp = \"{bad}\"\n")).to_string();
        assert!(
            msg.starts_with(&format!(
                "config key `output.udp` = {bad:?}: expected host:port"
            )) && msg.ends_with(&format!("({why})")),
            "{bad}: {msg}"
        );
    }
    let msg = err_of("[output]\nudp = \"127.0.0.1:5005\"\nbind = \"any\"\n").to_string();
    assert_eq!(
        msg,
        "config key `output.bind` = \"any\": expected an IP socket address such as \"0.0.0.0:0\""
    );
    assert!(
        err_of("[output]\nudpp = \"x:1\"\n")
            .to_string()
            .contains("udpp")
    );
}

#[test]
fn vehicle_section_is_parsed_and_checked() {
    let c = Config::from_toml_str("", "empty").expect("defaults");
    assert_eq!(c.vehicle.model, VehicleModel::PointMass);
    assert_eq!(c.vehicle.preset, VehiclePreset::FullScale);
    let c = Config::from_toml_str(
        "[vehicle]\nmodel = \"bicycle\"\npreset = \"scale_1_25\"\nwheelbase = 0.1\nlat_accel_max = 0.2\n",
        "t",
    )
    .expect("valid");
    assert_eq!(c.vehicle.model, VehicleModel::Bicycle);
    assert_eq!(c.vehicle.preset, VehiclePreset::Scale1_25);
    assert_eq!(c.vehicle.wheelbase, Some(0.1));
    assert_eq!(c.vehicle.lat_accel_max, Some(0.2));
    assert_eq!(c.vehicle.steer_max, None);
    assert_eq!(
        err_of("[vehicle]\nwheelbase = -1\n").to_string(),
        "config key `vehicle.wheelbase` = -1: expected a finite number in (0, 20]"
    );
    for (key, bad) in [
        ("steer_max", "2.0"),
        ("steer_rate_max", "0"),
        ("accel_min", "1.0"),
        ("accel_max", "-1.0"),
        ("lat_accel_max", "nan"),
    ] {
        let msg = err_of(&format!("[vehicle]\n{key} = {bad}\n")).to_string();
        assert!(msg.contains(&format!("vehicle.{key}")), "{msg}");
    }
    let msg = err_of("[vehicle]\nmodel = \"tricycle\"\n").to_string();
    assert!(msg.contains("tricycle") && msg.contains("bicycle"), "{msg}");
    let msg = err_of("[vehicle]\nwheel_base = 2.0\n").to_string();
    assert!(msg.contains("wheel_base"), "{msg}");
}
