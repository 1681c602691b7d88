//! `corra demo` with the real binaries on the simulator: the bridge is SIGKILLed during the
//! run (the demo must restart it), then the demo gets SIGINT (Ctrl-C): it must stop all
//! three processes, print the summary and write the report folder.
//!
//! Needs `vicon-ingest`, `corra-controller`, `llm-bridge` in target/release (else
//! target/debug); without them it prints SKIPPED, or fails when `CI` is set.

/// Prints a skip notice straight to the process's stderr: the test harness captures
/// `eprintln!` of passing tests, and a skip must be visible without `--nocapture`.
macro_rules! skipped {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BINARIES: [&str; 3] = ["vicon-ingest", "corra-controller", "llm-bridge"];

fn binary_dir() -> Option<PathBuf> {
    let corra = PathBuf::from(env!("CARGO_BIN_EXE_corra"));
    let profile_dir = corra.parent()?.to_path_buf();
    let release = profile_dir.parent()?.join("release");
    [release, profile_dir]
        .into_iter()
        .find(|d| BINARIES.iter().all(|b| d.join(b).is_file()))
}

/// `corra top --once --json` on the demo's config (written into its report folder).
fn top(config: &Path) -> Option<serde_json::Value> {
    let out = Command::new(env!("CARGO_BIN_EXE_corra"))
        .args(["top", "--once", "--json", "--config"])
        .arg(config)
        .output()
        .ok()?;
    serde_json::from_slice(&out.stdout).ok()
}

fn pid_of(snap: &serde_json::Value, process: &str) -> Option<i32> {
    snap["processes"]
        .as_array()?
        .iter()
        .find(|p| p["process"] == process)?["pid"]
        .as_i64()
        .and_then(|p| i32::try_from(p).ok())
}

fn alive(pid: i32) -> bool {
    // SAFETY: signal 0 only checks for existence.
    unsafe { libc::kill(pid, 0) == 0 }
}

#[test]
fn demo_restarts_the_bridge_and_reports_after_ctrl_c() {
    let Some(bins) = binary_dir() else {
        let reason = "the daemon binaries are not built (cargo build --release --workspace --bins)";
        if std::env::var_os("CI").is_some() {
            panic!("demo test: {reason}");
        }
        skipped!("SKIPPED demo test: {reason}");
        return;
    };
    let out = std::env::temp_dir().join(format!("corra-demo-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let mut demo = Command::new(env!("CARGO_BIN_EXE_corra"))
        .arg("demo")
        .arg("--bin-dir")
        .arg(&bins)
        .arg("--out")
        .arg(&out)
        .args(["--seconds", "60", "--after-pass", "-1", "--record"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("corra demo starts");
    let config = out.join("config.toml");

    // Wait until all three publish, then kill the bridge.
    let started = Instant::now();
    let snap = loop {
        if let Some(s) = top(&config).filter(|s| s["all_fresh"] == true) {
            break s;
        }
        if let Ok(Some(status)) = demo.try_wait() {
            let mut err = String::new();
            if let Some(mut e) = demo.stderr.take() {
                use std::io::Read;
                let _ = e.read_to_string(&mut err);
            }
            panic!("the demo exited early ({status}):\n{err}");
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the demo's processes did not come up"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    let pids: Vec<i32> = ["vicon-ingest", "corra-controller", "llm-bridge"]
        .iter()
        .map(|p| pid_of(&snap, p).expect("pid"))
        .collect();
    let bridge = pids[2];
    // SAFETY: kill(2) on the bridge's pid read from its own health record.
    unsafe { libc::kill(bridge, libc::SIGKILL) };
    // The demo restarts it: a new bridge pid appears.
    let new_bridge = loop {
        if let Some(p) = top(&config)
            .and_then(|s| pid_of(&s, "llm-bridge"))
            .filter(|&p| p != bridge)
        {
            break p;
        }
        assert!(
            started.elapsed() < Duration::from_secs(45),
            "the bridge was not restarted"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    std::thread::sleep(Duration::from_secs(1));

    // Ctrl-C.
    let demo_pid = i32::try_from(demo.id()).expect("pid");
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(demo_pid, libc::SIGINT) };
    let output = demo.wait_with_output().expect("demo finishes");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success(),
        "demo failed\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    for p in [pids[0], pids[1], new_bridge] {
        assert!(!alive(p), "process {p} still runs after the demo ended");
    }
    assert!(stdout.contains("== corra demo summary"), "{stdout}");
    assert!(
        stdout.contains(&format!("report: {}", out.display())),
        "{stdout}"
    );
    assert!(stderr.contains("llm-bridge exited"), "{stderr}");

    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("metrics.json")).expect("metrics.json"),
    )
    .expect("metrics JSON");
    assert!(m["bridge_restarts"].as_u64() >= Some(1), "{m}");
    assert_eq!(m["controller_seq_resets"], 0, "{m}");
    assert!(m["frames"].as_u64() > Some(50), "{m}");
    assert!(m["commands"].as_u64() > Some(50), "{m}");
    assert!(m["duration_s"].as_f64() < Some(60.0), "{m}");
    assert!(m["collisions"].is_u64() && m["min_gap_m"].is_f64(), "{m}");
    assert!(m["health"]["corra-controller"].is_object(), "{m}");
    for f in ["fig3_trajectories", "fig4_profiles"] {
        let png = std::fs::read(out.join(format!("{f}.png"))).expect("png");
        assert_eq!(png.get(..8), Some(&b"\x89PNG\r\n\x1a\n"[..]));
        let svg = std::fs::read_to_string(out.join(format!("{f}.svg"))).expect("svg");
        assert!(svg.starts_with("<svg") && svg.len() > 10_000, "{f}.svg");
    }
    for f in [
        "frames.csv",
        "commands.csv",
        "summary.txt",
        "vicon-ingest.log",
        "llm-bridge.log",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }

    // The flight recording of the same run gives the same kind of report.
    let plot = Command::new(env!("CARGO_BIN_EXE_corra"))
        .arg("plot")
        .arg(out.join("flight.rec"))
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(out.join("plot"))
        .output()
        .expect("corra plot runs");
    assert!(
        plot.status.success(),
        "corra plot failed: {}",
        String::from_utf8_lossy(&plot.stderr)
    );
    let pm: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("plot/metrics.json")).expect("plot metrics.json"),
    )
    .expect("plot metrics JSON");
    assert!(pm["frames"].as_u64() > Some(50), "{pm}");
    // The controller never restarted, so its recording holds (almost) every command the
    // demo's recorder saw.
    let (demo_cmds, rec_cmds) = (
        m["commands"].as_u64().unwrap_or(0),
        pm["commands"].as_u64().unwrap_or(0),
    );
    assert!(
        rec_cmds + 20 >= demo_cmds,
        "recording has {rec_cmds} commands, the demo saw {demo_cmds}"
    );
    assert!(out.join("plot/fig3_trajectories.png").is_file());
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn demo_reports_at_the_end_of_the_scenario_and_keeps_to_its_restart_limit() {
    let Some(bins) = binary_dir() else {
        let reason = "the daemon binaries are not built (cargo build --release --workspace --bins)";
        if std::env::var_os("CI").is_some() {
            panic!("demo test: {reason}");
        }
        skipped!("SKIPPED demo test: {reason}");
        return;
    };
    let out = std::env::temp_dir().join(format!("corra-demo-end-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).expect("out dir");
    // A 10 s scenario, shorter than --seconds: with --after-pass -1 the scenario's end
    // (vicon-ingest exits 0) is what ends the demo.
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let text =
        std::fs::read_to_string(repo.join("scenarios/sim/paper_2lane_5.toml")).expect("scenario");
    assert!(text.contains("duration_s = 40.0"));
    let scenario = out.join("short.toml");
    std::fs::write(
        &scenario,
        text.replace("duration_s = 40.0", "duration_s = 10.0"),
    )
    .expect("write scenario");
    let report = out.join("report");
    let demo = Command::new(env!("CARGO_BIN_EXE_corra"))
        .arg("demo")
        .arg("--bin-dir")
        .arg(&bins)
        .arg("--out")
        .arg(&report)
        .arg("--scenario")
        .arg(&scenario)
        .args([
            "--seconds",
            "60",
            "--after-pass",
            "-1",
            "--max-bridge-restarts",
            "0",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("corra demo starts");
    let config = report.join("config.toml");
    let started = Instant::now();
    let snap = loop {
        if let Some(s) = top(&config).filter(|s| s["all_fresh"] == true) {
            break s;
        }
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the demo's processes did not come up"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    let bridge = pid_of(&snap, "llm-bridge").expect("bridge pid");
    // SAFETY: kill(2) on the bridge's pid read from its own health record.
    unsafe { libc::kill(bridge, libc::SIGKILL) };
    let output = demo.wait_with_output().expect("demo finishes");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success(),
        "demo failed\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    assert!(stderr.contains("the scenario ended"), "{stderr}");
    assert!(
        stderr.contains("no more restarts") && stderr.contains("--max-bridge-restarts 0"),
        "{stderr}"
    );
    assert!(stdout.contains("== corra demo summary"), "{stdout}");
    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(report.join("metrics.json")).expect("metrics.json"),
    )
    .expect("metrics JSON");
    assert_eq!(m["bridge_restarts"], 0, "{m}");
    assert!(m["frames"].as_u64() > Some(50), "{m}");
    let _ = std::fs::remove_dir_all(&out);
}
