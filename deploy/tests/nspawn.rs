//! Behaviour of the deployment under a real systemd: boots a throwaway systemd in
//! `systemd-nspawn` (volatile root over the host's /usr) with the units of
//! `deploy/systemd/`, the real binaries on the built-in simulator and the scenario of
//! `tests/nspawn/scenario.sh`, then checks what it recorded:
//! 1. SIGKILL of the LLM bridge restarts only the bridge: the controller's PID stays and
//!    its command sequence keeps advancing while the bridge is down;
//! 2. a hung controller (SIGSTOP) is restarted by the systemd watchdog;
//! 3. stopping corra.target stops all three services.
//!
//! Needs root, `systemd-nspawn` (Debian `systemd-container`) and the binaries
//! `vicon-ingest`, `corra-controller`, `llm-bridge` (target/release, else target/debug;
//! build with `cargo build --release --workspace --bins`). When something is missing the
//! test prints SKIPPED with the reason, unless `CI` is set: then it fails.

/// Prints a skip notice straight to the process's stderr: the test harness captures
/// `eprintln!` of passing tests, and a skip must be visible without `--nocapture`.
macro_rules! skipped {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const SERVICES: [&str; 3] = [
    "corra-vicon-ingest.service",
    "corra-controller.service",
    "corra-llm-bridge.service",
];
const BINARIES: [&str; 3] = ["vicon-ingest", "corra-controller", "llm-bridge"];
/// The whole boot, scenario and power-off must finish within this.
const BOOT_TIMEOUT: Duration = Duration::from_secs(170);

fn skip_or_fail(test: &str, reason: &str) {
    if std::env::var_os("CI").is_some() {
        panic!("{test} cannot run but CI is set: {reason}");
    }
    skipped!("SKIPPED {test}: {reason}");
}

fn have(tool: &str) -> bool {
    Command::new("sh")
        .arg("-c")
        .arg(format!("command -v {tool} >/dev/null 2>&1"))
        .status()
        .is_ok_and(|s| s.success())
}

/// The directory holding all three daemon binaries: the release build if complete, else
/// the directory of the `corra` binary under test.
fn binary_dir() -> Option<PathBuf> {
    let corra = PathBuf::from(env!("CARGO_BIN_EXE_corra"));
    let profile_dir = corra.parent()?.to_path_buf();
    let release = profile_dir.parent()?.join("release");
    [release, profile_dir]
        .into_iter()
        .find(|d| BINARIES.iter().all(|b| d.join(b).is_file()))
}

fn copy_exe(from: &Path, to: &Path) {
    std::fs::copy(from, to).unwrap_or_else(|e| panic!("copy {}: {e}", from.display()));
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(to, std::fs::Permissions::from_mode(0o755)).expect("chmod");
}

/// The facts file as key -> value.
fn facts(out: &Path) -> BTreeMap<String, String> {
    std::fs::read_to_string(out.join("facts.txt"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| l.split_once('='))
        .map(|(k, v)| (k.to_string(), v.trim().to_string()))
        .collect()
}

fn snapshot(out: &Path, name: &str) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(out.join(format!("snap_{name}.json"))).ok()?;
    serde_json::from_str(&text).ok()
}

fn controller_pid(s: &serde_json::Value) -> Option<u64> {
    s["processes"]
        .as_array()?
        .iter()
        .find(|p| p["process"] == "corra-controller")?["pid"]
        .as_u64()
}

/// Boots a throwaway systemd (volatile root over the host's /usr) with `args` (binds etc.)
/// into `target`; returns the exit status, or None when it did not power off in time.
fn boot(stage: &Path, args: &[String], target: &str) -> Option<std::process::ExitStatus> {
    let mut child = Command::new("systemd-nspawn")
        .args([
            "-q",
            "-D",
            "/",
            "--volatile=yes",
            "--register=no",
            "--keep-unit",
        ])
        .args(["--console=read-only", "--capability=CAP_IPC_LOCK"])
        .args(args)
        .args([
            "-b",
            "--",
            &format!("systemd.unit={target}"),
            "systemd.firstboot=off",
        ])
        .stdout(std::fs::File::create(stage.join("console.log")).expect("log"))
        .stderr(std::fs::File::create(stage.join("console.err")).expect("log"))
        .spawn()
        .expect("systemd-nspawn starts");
    let started = Instant::now();
    loop {
        if let Some(s) = child.try_wait().expect("wait") {
            return Some(s);
        }
        if started.elapsed() > BOOT_TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Checks the preconditions of a behaviour test; None (after SKIPPED or a CI failure)
/// when it cannot run, else the directory of the daemon binaries.
fn preconditions(test: &str) -> Option<PathBuf> {
    if !have("systemd-nspawn") {
        skip_or_fail(
            test,
            "systemd-nspawn is not installed (Debian package systemd-container)",
        );
        return None;
    }
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        skip_or_fail(test, "systemd-nspawn needs root");
        return None;
    }
    let bins = binary_dir();
    if bins.is_none() {
        skip_or_fail(
            test,
            "vicon-ingest, corra-controller and llm-bridge are not built (cargo build --release --workspace --bins)",
        );
    }
    bins
}

#[test]
fn nspawn_install_sh_installs_starts_and_purges() {
    let Some(bins) = preconditions("nspawn_install_sh_installs_starts_and_purges") else {
        return;
    };
    let deploy = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let repo = deploy.parent().expect("repo").to_path_buf();
    let stage = std::env::temp_dir().join(format!("corra-nspawn-install-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&stage);
    let (units, bin, test, out) = (
        stage.join("units"),
        stage.join("bins"),
        stage.join("test"),
        stage.join("out"),
    );
    for d in [&units, &bin, &test, &out] {
        std::fs::create_dir_all(d).expect("stage dir");
    }
    for u in ["corra-install-test.target", "corra-install-test.service"] {
        std::fs::copy(deploy.join("tests/nspawn").join(u), units.join(u)).expect("test unit");
    }
    for b in BINARIES {
        copy_exe(&bins.join(b), &bin.join(b));
    }
    copy_exe(Path::new(env!("CARGO_BIN_EXE_corra")), &bin.join("corra"));
    copy_exe(
        &deploy.join("tests/nspawn/install_scenario.sh"),
        &test.join("install_scenario.sh"),
    );
    let bind = |host: &Path, guest: &str| format!("--bind-ro={}:{guest}", host.display());
    let args = vec![
        // The test's boot target lives in /run: /etc/systemd/system is install.sh's.
        bind(&units, "/run/systemd/system"),
        bind(&repo.join("deploy"), "/src/deploy"),
        bind(&repo.join("docs"), "/src/docs"),
        bind(&bin, "/opt/bins"),
        bind(&test, "/opt/test"),
        format!("--bind={}:/out", out.display()),
        // The vehicle config binds UDP 192.168.10.2:51001: the scenario gives the
        // container's own network that address, off the host's.
        "--private-network".to_string(),
    ];
    let status = boot(&stage, &args, "corra-install-test.target");
    let f = facts(&out);
    let log = |n: &str| std::fs::read_to_string(out.join(n)).unwrap_or_default();
    let context = format!(
        "facts: {f:#?}\ninstall1.log:\n{}\nuninstall.log:\n{}\nnspawn stderr:\n{}",
        log("install1.log"),
        log("uninstall.log"),
        std::fs::read_to_string(stage.join("console.err")).unwrap_or_default()
    );
    assert!(
        status.is_some(),
        "the container did not power off\n{context}"
    );
    let g = |k: &str| f.get(k).cloned().unwrap_or_default();
    assert_eq!(g("done"), "1", "scenario did not finish\n{context}");
    assert_eq!(g("install1_rc"), "0", "{context}");
    assert_eq!(g("vicon_addr"), "1", "the Vicon address on lo\n{context}");
    for s in SERVICES {
        assert_eq!(g(&format!("active1_{s}")), "active", "{s}\n{context}");
        assert_eq!(
            g(&format!("after_{s}")),
            "inactive",
            "{s} after uninstall\n{context}"
        );
    }
    assert_eq!(g("enabled"), "enabled", "{context}");
    assert_eq!(g("user"), "corra:/usr/sbin/nologin", "{context}");
    assert_eq!(g("run_dir"), "corra:corra 750", "{context}");
    assert_eq!(g("config"), "root:corra 640", "{context}");
    assert_eq!(g("credentials"), "root:root 700", "{context}");
    assert_eq!(
        g("exec_start"),
        "path=/opt/corra/bin/corra-controller",
        "{context}"
    );
    assert_eq!(g("ctl_user"), "corra", "{context}");
    assert_eq!(g("install2_rc"), "0", "{context}");
    assert_eq!(
        g("ctl_pid_same"),
        "yes",
        "a second install restarted the controller\n{context}"
    );
    assert_eq!(g("uninstall_rc"), "0", "{context}");
    assert_eq!(g("units_left"), "0", "{context}");
    assert_eq!(g("user_left"), "0", "{context}");
    assert_eq!(g("etc_left"), "no", "{context}");
    assert_eq!(g("bins_left"), "0", "{context}");
    let _ = std::fs::remove_dir_all(&stage);
}

#[test]
fn nspawn_restarts_watchdog_and_target_stop() {
    let Some(bins) = preconditions("nspawn_restarts_watchdog_and_target_stop") else {
        return;
    };
    eprintln!("nspawn test: binaries from {}", bins.display());

    let deploy = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let stage = std::env::temp_dir().join(format!("corra-nspawn-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&stage);
    let (units, bin, etc, out) = (
        stage.join("units"),
        stage.join("bin"),
        stage.join("etc-corra"),
        stage.join("out"),
    );
    for d in [&units, &bin, &etc.join("credentials"), &out] {
        std::fs::create_dir_all(d).expect("stage dir");
    }
    // Units with the prefix templated to /opt/corra, plus the scenario's boot target.
    for u in SERVICES.iter().chain(std::iter::once(&"corra.target")) {
        let text = std::fs::read_to_string(deploy.join("systemd").join(u)).expect("unit");
        std::fs::write(
            units.join(u),
            text.replace("/usr/local/bin/", "/opt/corra/bin/"),
        )
        .expect("unit");
    }
    for u in ["corra-test.target", "corra-test.service"] {
        std::fs::copy(deploy.join("tests/nspawn").join(u), units.join(u)).expect("test unit");
    }
    for b in BINARIES {
        copy_exe(&bins.join(b), &bin.join(b));
    }
    copy_exe(Path::new(env!("CARGO_BIN_EXE_corra")), &bin.join("corra"));
    copy_exe(
        &deploy.join("tests/nspawn/scenario.sh"),
        &bin.join("scenario.sh"),
    );
    // The vehicle config on the simulator (a free loopback port: the container shares the
    // host's network). It keeps `require_realtime = true`: the controller refuses to run
    // unless its unit grants SCHED_FIFO and mlockall.
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .expect("free port");
    let cfg = std::fs::read_to_string(deploy.join("corra.toml")).expect("deploy/corra.toml");
    let cfg = cfg
        .replace("source = \"udp\"", "source = \"sim\"")
        .replace(
            "bind = \"192.168.10.2:51001\"",
            &format!("bind = \"127.0.0.1:{port}\""),
        )
        .replace(
            "allowed_senders = [\"192.168.10.1\"]",
            "allowed_senders = []",
        );
    assert!(cfg.contains("source = \"sim\"") && cfg.contains(&port.to_string()));
    assert!(cfg.contains("allowed_senders = []"));
    assert!(cfg.contains("require_realtime = true"));
    std::fs::write(etc.join("corra.toml"), cfg).expect("config");
    for c in ["openai_api_key", "deepseek_api_key"] {
        std::fs::write(etc.join("credentials").join(c), "").expect("credential");
    }

    let bind = |host: &Path, guest: &str| format!("--bind-ro={}:{guest}", host.display());
    let args = vec![
        bind(&units, "/etc/systemd/system"),
        bind(&bin, "/opt/corra/bin"),
        bind(&etc, "/etc/corra"),
        bind(
            &deploy.join("systemd/corra-tmpfiles.conf"),
            "/etc/tmpfiles.d/corra.conf",
        ),
        bind(
            &deploy.join("systemd/corra-sysusers.conf"),
            "/etc/sysusers.d/corra.conf",
        ),
        format!("--bind={}:/out", out.display()),
    ];
    let started = Instant::now();
    let status = boot(&stage, &args, "corra-test.target");
    let f = facts(&out);
    let console = std::fs::read_to_string(stage.join("console.err")).unwrap_or_default();
    let context = format!(
        "facts: {f:#?}\nnspawn stderr:\n{console}\n(journal and snapshots in {})",
        out.display()
    );
    assert!(
        status.is_some(),
        "the container did not power off within {BOOT_TIMEOUT:?}\n{context}"
    );
    eprintln!(
        "nspawn test: container ran {:.1} s",
        started.elapsed().as_secs_f64()
    );
    assert_eq!(
        f.get("done").map(String::as_str),
        Some("1"),
        "scenario did not finish\n{context}"
    );
    for s in SERVICES {
        assert_eq!(
            f.get(&format!("started_{s}")).map(String::as_str),
            Some("active"),
            "{s}\n{context}"
        );
    }

    // 0. The controller unit grants real-time scheduling and memory locking.
    let start =
        snapshot(&out, "start").unwrap_or_else(|| panic!("snapshot start missing\n{context}"));
    let ctl_metrics = start["processes"]
        .as_array()
        .and_then(|a| a.iter().find(|p| p["process"] == "corra-controller"))
        .map(|p| p["metrics"].clone())
        .unwrap_or_default();
    eprintln!(
        "nspawn test: controller under its unit: rt_fifo={} rt_mlock={} wake_p99_us={}",
        ctl_metrics["rt_fifo"], ctl_metrics["rt_mlock"], ctl_metrics["wake_p99_us"]
    );
    assert_eq!(
        ctl_metrics["rt_fifo"], 1.0,
        "no SCHED_FIFO under the unit\n{start}"
    );
    assert_eq!(
        ctl_metrics["rt_mlock"], 1.0,
        "no mlockall under the unit\n{start}"
    );

    // 1. Bridge SIGKILL: only the bridge restarts; the controller keeps commanding.
    let g = |k: &str| f.get(k).cloned().unwrap_or_default();
    assert_ne!(
        g("bridge_pid_after"),
        g("bridge_pid_before"),
        "bridge not restarted\n{context}"
    );
    assert_ne!(
        g("bridge_pid_after"),
        "0",
        "bridge not running again\n{context}"
    );
    assert_eq!(g("bridge_nrestarts"), "1", "{context}");
    assert_eq!(
        g("ctl_pid_after_bridge_kill"),
        g("ctl_pid_before"),
        "controller restarted\n{context}"
    );
    assert_eq!(g("ctl_nrestarts_after_bridge_kill"), "0", "{context}");
    assert_eq!(
        g("ingest_pid_after_bridge_kill"),
        g("ingest_pid_before"),
        "ingest restarted\n{context}"
    );
    let ctl_pid: u64 = g("ctl_pid_before").parse().expect("controller pid");
    let mut last_seq = 0u64;
    for i in 1..=8 {
        let s = snapshot(&out, &format!("kill_{i}"))
            .unwrap_or_else(|| panic!("snapshot kill_{i} missing or not JSON\n{context}"));
        assert_eq!(
            controller_pid(&s),
            Some(ctl_pid),
            "kill_{i}: controller health pid\n{context}"
        );
        let seq = s["command"]["seq"]
            .as_u64()
            .unwrap_or_else(|| panic!("kill_{i}: no command\n{s}"));
        let age = s["command"]["age_ms"].as_f64().unwrap_or(f64::INFINITY);
        assert!(
            seq > last_seq,
            "kill_{i}: command seq {seq} after {last_seq}: interrupted\n{s}"
        );
        assert!(age < 200.0, "kill_{i}: newest command is {age} ms old\n{s}");
        last_seq = seq;
    }

    // 2. Watchdog: the stopped controller was replaced by a new process.
    assert_ne!(
        g("ctl_pid_after_hang"),
        g("ctl_pid_before"),
        "hung controller not restarted\n{context}"
    );
    assert_ne!(g("ctl_pid_after_hang"), "0", "{context}");
    assert_eq!(g("ctl_nrestarts_after_hang"), "1", "{context}");
    let journal = std::fs::read_to_string(out.join("journal.txt")).unwrap_or_default();
    assert!(
        journal.contains("corra-controller.service: Watchdog timeout"),
        "the restart was not the watchdog's\n{context}"
    );
    if let (Ok(a), Ok(b)) = (
        g("ctl_stopped_at").parse::<f64>(),
        g("ctl_restarted_at").parse::<f64>(),
    ) {
        eprintln!("nspawn test: watchdog restart {:.2} s after SIGSTOP", b - a);
    }
    let after =
        snapshot(&out, "after_hang").unwrap_or_else(|| panic!("after_hang missing\n{context}"));
    let new_pid: u64 = g("ctl_pid_after_hang").parse().expect("pid");
    assert_eq!(
        controller_pid(&after),
        Some(new_pid),
        "new controller publishes no health\n{after}"
    );
    assert!(
        after["command"]["age_ms"].as_f64().unwrap_or(f64::INFINITY) < 200.0,
        "{after}"
    );

    // 3. Target stop stops everything.
    for s in SERVICES {
        let state = g(&format!("stopped_{s}"));
        assert!(
            state == "inactive",
            "{s} is {state:?} after stopping corra.target\n{context}"
        );
    }
    let _ = std::fs::remove_dir_all(&stage);
}
