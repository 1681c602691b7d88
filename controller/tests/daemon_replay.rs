//! Determinism: a recorded run of the real loop on moving traffic replays through the
//! same step function with every command identical byte for byte; a tampered recording
//! is reported as different (library and `corra-controller replay` exit codes).

use controller::config::Config;
use controller::daemon::recorder::{HEADER_LEN, RECORD_LEN, Record, replay_file};
use controller::daemon::{InputKind, RunOptions, run};
use std::path::{Path, PathBuf};
use std::process::Command;

const CONFIG_TOML: &str = r#"
[horizon]
steps = 12

[solver]
max_iterations = 10
time_budget_us = 1500

[controller]
period_us = 2000
lock_memory = false
frame_stale_ms = 100
"#;

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("corra-daemon-replay-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn record_run(cfg: &Config, path: &Path, cycles: u64) {
    let mut opts = RunOptions::new(InputKind::Generated {
        n_obstacles: 6,
        seed: 3,
        frame_period_us: 5000,
        advice_period_ms: 40,
    });
    opts.publish = false;
    opts.record = Some(path.to_path_buf());
    opts.max_cycles = Some(cycles);
    let s = run(cfg, &opts).unwrap();
    assert_eq!(s.cycles, cycles);
    assert_eq!(s.records_dropped, 0);
    assert_eq!(s.records_written, cycles);
    // The run had real work in it: frames, LLM advice, normal solves.
    assert!(s.frames_received > 50 && s.advices_received > 5, "{s:?}");
    assert!(s.counters.normal > cycles / 2, "{:?}", s.counters);
}

/// Byte offset of field `off` of record `i`'s command.
fn command_offset(i: usize) -> usize {
    let cmd_in_record = std::mem::offset_of!(Record, command);
    HEADER_LEN + i * RECORD_LEN + cmd_in_record
}

fn flip(path: &Path, out: &Path, at: usize) {
    let mut b = std::fs::read(path).unwrap();
    b[at] ^= 0x01;
    std::fs::write(out, b).unwrap();
}

#[test]
fn a_recorded_run_replays_identically_and_tampering_is_reported() {
    let cfg = Config::from_toml_str(CONFIG_TOML, "test").unwrap();
    let d = dir("lib");
    let rec = d.join("run.rec");
    record_run(&cfg, &rec, 400);
    let len = std::fs::metadata(&rec).unwrap().len() as usize;
    assert_eq!(len, HEADER_LEN + 400 * RECORD_LEN);

    let r = replay_file(&cfg, &rec).unwrap();
    assert_eq!(r.records, 400);
    assert!(r.is_identical(), "{r:?}");
    assert_eq!(r.identical, 400);
    assert_eq!(r.clock_mismatches, 0);

    // An output byte changed (the low byte of record 200's ux): exactly that record differs.
    let ux = command_offset(200) + std::mem::offset_of!(shm_types::ControlCommand, ux);
    let bad = d.join("bad_output.rec");
    flip(&rec, &bad, ux);
    let r = replay_file(&cfg, &bad).unwrap();
    assert!(!r.is_identical());
    assert_eq!(r.differing, 1, "{r:?}");
    assert_eq!(r.differences[0].cycle, 200);
    assert_eq!(r.differences[0].fields, "ux");
    assert_eq!(r.differences[0].bytes_differing, 1);

    // An input changed (record 100's ego x, by about 1 mm): that command and later ones
    // (warm start) differ.
    let x = HEADER_LEN
        + 100 * RECORD_LEN
        + std::mem::offset_of!(Record, frame)
        + std::mem::offset_of!(shm_types::TrafficFrame, ego)
        + 5; // a middle byte of the f64
    let bad_in = d.join("bad_input.rec");
    flip(&rec, &bad_in, x);
    let r = replay_file(&cfg, &bad_in).unwrap();
    assert!(r.differing >= 1, "{r:?}");
    assert_eq!(r.differences[0].cycle, 100);

    // Another configuration is refused, naming the cause.
    let mut other = cfg.clone();
    other.controller.minimum_risk_decel = 2.0;
    let e = replay_file(&other, &rec).unwrap_err();
    assert!(
        e.to_string().contains("another controller configuration"),
        "{e}"
    );

    // A truncated file reports the partial record.
    let short = d.join("short.rec");
    let b = std::fs::read(&rec).unwrap();
    std::fs::write(&short, &b[..b.len() - 10]).unwrap();
    let r = replay_file(&cfg, &short).unwrap();
    assert!(!r.is_identical() && r.trailing_bytes == RECORD_LEN - 10);

    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn the_replay_command_exits_0_when_identical_and_1_when_different() {
    let cfg = Config::from_toml_str(CONFIG_TOML, "test").unwrap();
    let d = dir("bin");
    let cfg_path = d.join("c.toml");
    std::fs::write(&cfg_path, CONFIG_TOML).unwrap();
    let rec = d.join("run.rec");
    record_run(&cfg, &rec, 150);
    let bin = env!("CARGO_BIN_EXE_corra-controller");
    let out = Command::new(bin)
        .arg("replay")
        .arg(&rec)
        .arg("--config")
        .arg(&cfg_path)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{text}");
    assert!(text.contains("150 identical"), "{text}");

    let bad = d.join("bad.rec");
    flip(
        &rec,
        &bad,
        command_offset(3) + std::mem::offset_of!(shm_types::ControlCommand, uy),
    );
    let out = Command::new(bin)
        .arg("replay")
        .arg(&bad)
        .arg("--config")
        .arg(&cfg_path)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{text}");
    assert!(
        text.contains("cycle 3") && text.contains("uy") && text.contains("DIFFER"),
        "{text}"
    );

    let out = Command::new(bin)
        .arg("replay")
        .arg(d.join("missing.rec"))
        .arg("--config")
        .arg(&cfg_path)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot open recording"));
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn solves_cut_by_the_time_budget_replay_identically_too() {
    // A 10 us budget at N = 48 stops most solves on the clock (a warm step there takes
    // about 10-30 us, one iteration 5-10 us): replay must feed the solver the recorded
    // clock reads to reproduce them. (At the other tests' N = 12 a faster solver or
    // machine leaves too few cut solves.)
    let text = CONFIG_TOML
        .replace("time_budget_us = 1500", "time_budget_us = 10")
        .replace("steps = 12", "steps = 48");
    let cfg = Config::from_toml_str(&text, "test").unwrap();
    let d = dir("budget");
    let rec = d.join("run.rec");
    record_run(&cfg, &rec, 200);
    let b = std::fs::read(&rec).unwrap();
    let budget_cut = (0..200)
        .filter(|&i| {
            let r = Record::from_bytes(&b[HEADER_LEN + i * RECORD_LEN..][..RECORD_LEN]).unwrap();
            r.command.solve_status == shm_types::SOLVE_TIME_BUDGET
        })
        .count();
    // How many solves the 10 us budget cuts depends on the machine's speed; a handful is
    // enough to exercise replay.
    assert!(
        budget_cut >= 5,
        "only {budget_cut} solves hit the budget: the test would not exercise budget-cut replay"
    );
    let r = replay_file(&cfg, &rec).unwrap();
    assert!(r.is_identical(), "{r:?}");
    std::fs::remove_dir_all(&d).unwrap();
}
