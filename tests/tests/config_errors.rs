//! A configuration the daemons cannot use: each of the three binaries exits with 78
//! (sysexits' `EX_CONFIG`, which the systemd units do not restart on), names the key, the
//! value and the limit or what was expected, and prints no backtrace even with
//! `RUST_BACKTRACE=1`. Other failures keep their own codes.

use controller::config::EX_CONFIG;
use shm_types::ipc::MAX_ROOT_AND_PREFIX_LEN;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use system_tests::{Sandbox, bin_path};

const DAEMONS: [&str; 3] = ["corra-controller", "vicon-ingest", "llm-bridge"];

/// Runs `name --config <sandbox config> args` with `RUST_BACKTRACE=1`; (exit code, stderr).
/// A daemon still running after 20 s has accepted the config: it is killed and the test
/// fails.
fn run(sb: &Sandbox, name: &str, args: &[&str]) -> (Option<i32>, String) {
    let err_path = sb.dir.join(format!("{name}.stderr"));
    let err = std::fs::File::create(&err_path).expect("stderr file");
    let mut child = Command::new(bin_path(name))
        .arg("--config")
        .arg(&sb.config_path)
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(err)
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
    let t = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        if t.elapsed() > Duration::from_secs(20) {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "{name} {args:?} still runs: the config was accepted\n{}",
                std::fs::read_to_string(&err_path).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    (
        status.code(),
        std::fs::read_to_string(&err_path).unwrap_or_default(),
    )
}

/// A sandbox whose config is the shipped full-scale one with `edit` applied last (after
/// the sandbox's own `[ipc]`).
fn sandbox(tag: &str, edit: impl FnOnce(&mut toml::Table)) -> Sandbox {
    let sb = Sandbox::new(tag, "full_scale.toml", "");
    let mut t: toml::Table = std::fs::read_to_string(&sb.config_path)
        .expect("config")
        .parse()
        .expect("toml");
    edit(&mut t);
    std::fs::write(&sb.config_path, toml::to_string(&t).expect("text")).expect("write");
    sb
}

fn section<'a>(t: &'a mut toml::Table, name: &str) -> &'a mut toml::Table {
    t.entry(name)
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        .as_table_mut()
        .expect("table")
}

fn assert_config_error(
    name: &str,
    case: &str,
    (code, err): &(Option<i32>, String),
    needles: &[&str],
) {
    assert_eq!(
        *code,
        Some(EX_CONFIG),
        "{name} {case}: exit code; stderr:\n{err}"
    );
    for n in needles {
        assert!(
            err.contains(n),
            "{name} {case}: {n:?} not named; stderr:\n{err}"
        );
    }
    assert!(
        !err.to_lowercase().contains("backtrace"),
        "{name} {case}: a backtrace; stderr:\n{err}"
    );
}

#[test]
fn every_daemon_exits_78_naming_key_value_and_limit_without_a_backtrace() {
    let long_prefix = "p".repeat(300);
    let limit = format!("at most {MAX_ROOT_AND_PREFIX_LEN} bytes");
    let sb = sandbox("prefix", |t| {
        section(t, "ipc").insert("prefix".into(), long_prefix.clone().into());
    });
    for name in DAEMONS {
        let r = run(&sb, name, &[]);
        assert_config_error(
            name,
            "300-byte prefix",
            &r,
            &["ipc.prefix", "300 bytes", &limit],
        );
    }

    // Root path and prefix together over iceoryx2's path limit.
    let sb = sandbox("rootlen", |t| {
        let root = format!("/tmp/{}/", "r".repeat(MAX_ROOT_AND_PREFIX_LEN));
        section(t, "ipc").insert("root_path".into(), root.into());
    });
    let limit = format!("fewer than {MAX_ROOT_AND_PREFIX_LEN} bytes");
    for name in DAEMONS {
        let r = run(&sb, name, &[]);
        assert_config_error(name, "long root path", &r, &["ipc.root_path", &limit]);
    }

    // A root path that cannot be created: its parent is a regular file.
    let sb = Sandbox::new("rootfile", "full_scale.toml", "");
    let file = sb.dir.join("a-file");
    std::fs::write(&file, "x").expect("file");
    let root = format!("{}/iceoryx2/", file.display());
    let mut t: toml::Table = std::fs::read_to_string(&sb.config_path)
        .expect("config")
        .parse()
        .expect("toml");
    section(&mut t, "ipc").insert("root_path".into(), root.clone().into());
    std::fs::write(&sb.config_path, toml::to_string(&t).expect("text")).expect("write");
    for name in DAEMONS {
        let r = run(&sb, name, &[]);
        assert_config_error(
            name,
            "root under a file",
            &r,
            &["ipc.root_path", &root, "not a directory"],
        );
    }

    let sb = sandbox("baseurl", |t| {
        let llm = section(t, "llm");
        let providers = section(llm, "providers");
        let mut p = toml::Table::new();
        p.insert("base_url".into(), "http://".into());
        p.insert("model".into(), "m".into());
        providers.insert("x".into(), toml::Value::Table(p));
    });
    for name in DAEMONS {
        let r = run(&sb, name, &[]);
        assert_config_error(
            name,
            "base_url http://",
            &r,
            &["llm.providers.x.base_url", "\"http://\"", "no host"],
        );
    }
}

#[test]
fn missing_files_name_their_key_and_flag() {
    let sb = sandbox("files", |t| {
        section(t, "llm").insert("prompt_template".into(), "/nonexistent/prompt.txt".into());
    });
    let r = run(&sb, "llm-bridge", &[]);
    assert_config_error(
        "llm-bridge",
        "missing template",
        &r,
        &["llm.prompt_template", "/nonexistent/prompt.txt"],
    );

    let sb = sandbox("scenario", |_| {});
    let r = run(
        &sb,
        "vicon-ingest",
        &["--source", "sim", "--scenario", "/nonexistent/scn.toml"],
    );
    assert_config_error(
        "vicon-ingest",
        "missing scenario",
        &r,
        &["vicon.scenario", "--scenario", "/nonexistent/scn.toml"],
    );
    let r = run(&sb, "vicon-ingest", &["--replay", "/nonexistent/log.vrl"]);
    assert_config_error(
        "vicon-ingest",
        "missing replay",
        &r,
        &["vicon.replay_file", "--replay", "/nonexistent/log.vrl"],
    );

    // An output that cannot be created is a run-time failure: its own code (2), but named.
    let r = run(
        &sb,
        "corra-controller",
        &["--record", "/nonexistent/dir/flight.rec"],
    );
    assert_eq!(r.0, Some(2), "recorder: {}", r.1);
    assert!(
        r.1.contains("controller.recorder_path (or --record)")
            && r.1.contains("/nonexistent/dir/flight.rec"),
        "{}",
        r.1
    );
    // So is an unknown provider on the command line (1).
    let r = run(&sb, "llm-bridge", &["--provider", "nope"]);
    assert_eq!(r.0, Some(1), "unknown provider: {}", r.1);
    assert!(!r.1.to_lowercase().contains("backtrace"), "{}", r.1);
}
