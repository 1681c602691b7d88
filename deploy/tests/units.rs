//! Offline checks of the deployment files in `deploy/`: `systemd-analyze verify` with no
//! output at all, `systemd-analyze security --offline` under stated thresholds, the rules
//! that shared memory and real time need on the unit contents (`RemoveIPC=no`, no
//! `PrivateTmp=`/`DynamicUser=`, no `Requires=` between services, the controller's
//! capabilities and memlock limit; `docs/deploy.md`), the consistency of the iceoryx2
//! root path across units, tmpfiles rule and configs, and a staged run of `install.sh`.
//!
//! Tools that are missing make a test print SKIPPED with the reason, unless the variable
//! `CI` is set: then a missing tool fails the test (CI installs `systemd`).

/// Prints a skip notice straight to the process's stderr: the test harness captures
/// `eprintln!` of passing tests, and a skip must be visible without `--nocapture`.
macro_rules! skipped {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

use iceoryx2::prelude::SemanticString;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Highest accepted `systemd-analyze security` exposure per service, in tenths (the unit of
/// `--threshold=`): 15 = 1.5 on the printed 0 (best) to 10 (worst) scale.
const THRESHOLDS: [(&str, u32); 3] = [
    ("corra-controller.service", 15),
    ("corra-vicon-ingest.service", 20),
    ("corra-llm-bridge.service", 20),
];
const SERVICES: [&str; 3] = [
    "corra-vicon-ingest.service",
    "corra-controller.service",
    "corra-llm-bridge.service",
];
const BINARIES: [&str; 3] = ["vicon-ingest", "corra-controller", "llm-bridge"];

fn deploy_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn have(tool: &str) -> bool {
    Command::new("sh")
        .arg("-c")
        .arg(format!("command -v {tool} >/dev/null 2>&1"))
        .status()
        .is_ok_and(|s| s.success())
}

/// True when `tool` exists; otherwise fails under CI and reports a skip elsewhere.
fn require(tool: &str, test: &str) -> bool {
    if have(tool) {
        return true;
    }
    if std::env::var_os("CI").is_some() {
        panic!(
            "{test}: `{tool}` is missing but CI is set (CI must install the Debian package `systemd`)"
        );
    }
    skipped!("SKIPPED {test}: `{tool}` is not installed (Debian package `systemd`)");
    false
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "corra-units-{tag}-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// The units with the install prefix templated to `dir/bin`, where stand-in executables
/// are created (verify refuses an ExecStart= binary that does not exist).
fn staged_units(dir: &Path) -> PathBuf {
    let bin = dir.join("bin");
    let units = dir.join("units");
    std::fs::create_dir_all(&bin).expect("bin dir");
    std::fs::create_dir_all(&units).expect("unit dir");
    for b in BINARIES {
        let p = bin.join(b);
        std::fs::write(&p, "#!/bin/sh\nexit 0\n").expect("stand-in");
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    }
    for u in SERVICES.iter().chain(std::iter::once(&"corra.target")) {
        let text = std::fs::read_to_string(deploy_dir().join("systemd").join(u)).expect("unit");
        let text = text.replace("/usr/local/bin/", &format!("{}/", bin.display()));
        std::fs::write(units.join(u), text).expect("write unit");
    }
    units
}

fn verify(units: &Path, files: &[&str]) -> (bool, String) {
    let out = Command::new("systemd-analyze")
        .arg("verify")
        .arg("--man=no")
        .args(files)
        .current_dir(units)
        .env("SYSTEMD_LOG_COLOR", "0")
        .output()
        .expect("systemd-analyze runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

#[test]
fn systemd_analyze_verify_prints_nothing() {
    if !require("systemd-analyze", "systemd_analyze_verify_prints_nothing") {
        return;
    }
    let dir = temp_dir("verify");
    let units = staged_units(&dir);
    let files: Vec<String> = std::iter::once("corra.target")
        .chain(SERVICES)
        .map(|u| format!("./{u}"))
        .collect();
    let refs: Vec<&str> = files.iter().map(String::as_str).collect();
    let (ok, text) = verify(&units, &refs);
    assert!(
        ok && text.trim().is_empty(),
        "systemd-analyze verify said:\n{text}"
    );

    // The check can fail: verify exits 0 on an unknown key but prints a warning, and this
    // test fails on any output.
    let bad = std::fs::read_to_string(units.join("corra-controller.service")).expect("unit")
        + "\nWatchdogSecs=1\n";
    std::fs::write(units.join("corra-bad.service"), bad).expect("write");
    let (_, text) = verify(&units, &["./corra-bad.service"]);
    assert!(
        text.contains("WatchdogSecs"),
        "verify did not warn on an unknown key: {text}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The overall exposure printed by `systemd-analyze security`.
fn exposure(text: &str) -> Option<f64> {
    let line = text
        .lines()
        .find(|l| l.contains("Overall exposure level"))?;
    let after = line.split(':').nth(1)?;
    after.split_whitespace().next()?.parse().ok()
}

#[test]
fn systemd_analyze_security_under_thresholds() {
    if !require(
        "systemd-analyze",
        "systemd_analyze_security_under_thresholds",
    ) {
        return;
    }
    let dir = temp_dir("security");
    let units = staged_units(&dir);
    for (unit, threshold) in THRESHOLDS {
        let out = Command::new("systemd-analyze")
            .args(["security", "--offline=true", "--no-pager"])
            .arg(format!("--threshold={threshold}"))
            .arg(format!("./{unit}"))
            .current_dir(&units)
            .env("SYSTEMD_COLORS", "0")
            .output()
            .expect("systemd-analyze runs");
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        let level = exposure(&text);
        let limit = f64::from(threshold) / 10.0;
        eprintln!("{unit}: exposure {level:?} (threshold {limit})");
        assert!(
            out.status.success(),
            "{unit} is above the exposure threshold {limit}:\n{text}"
        );
        let level = level.unwrap_or_else(|| panic!("no exposure level in:\n{text}"));
        assert!(level <= limit, "{unit}: {level} > {limit}");
        // The check can fail: a threshold below the level makes the command fail.
        let below = Command::new("systemd-analyze")
            .args(["security", "--offline=true", "--no-pager", "--threshold=0"])
            .arg(format!("./{unit}"))
            .current_dir(&units)
            .output()
            .expect("systemd-analyze runs");
        assert!(!below.status.success(), "{unit}: --threshold=0 passed");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A unit file as (section, key) -> values (repeated keys accumulate).
fn parse_unit(name: &str) -> BTreeMap<(String, String), Vec<String>> {
    let text = std::fs::read_to_string(deploy_dir().join("systemd").join(name)).expect("unit");
    let mut section = String::new();
    let mut out: BTreeMap<(String, String), Vec<String>> = BTreeMap::new();
    for line in text.lines().map(str::trim) {
        if line.is_empty() || line.starts_with('#') || line.starts_with(';') {
            continue;
        }
        if line.starts_with('[') {
            section = line.trim_matches(|c| c == '[' || c == ']').to_string();
            continue;
        }
        let (k, v) = line.split_once('=').expect("key=value");
        out.entry((section.clone(), k.trim().to_string()))
            .or_default()
            .push(v.trim().to_string());
    }
    out
}

fn get<'a>(
    u: &'a BTreeMap<(String, String), Vec<String>>,
    sec: &str,
    key: &str,
) -> Option<&'a str> {
    u.get(&(sec.to_string(), key.to_string()))
        .and_then(|v| v.last())
        .map(String::as_str)
}

#[test]
fn units_follow_the_realtime_notes() {
    let target = parse_unit("corra.target");
    let wants = get(&target, "Unit", "Wants").expect("target Wants=");
    for s in SERVICES {
        assert!(wants.contains(s), "corra.target must want {s}");
    }
    for k in ["Requires", "BindsTo", "Requisite"] {
        assert!(
            get(&target, "Unit", k).is_none(),
            "corra.target must not use {k}="
        );
    }
    for s in SERVICES {
        let u = parse_unit(s);
        assert_eq!(get(&u, "Unit", "PartOf"), Some("corra.target"), "{s}");
        assert_eq!(get(&u, "Service", "RemoveIPC"), Some("no"), "{s}");
        assert_eq!(get(&u, "Service", "User"), Some("corra"), "{s}");
        assert!(
            get(&u, "Service", "Restart").is_some(),
            "{s}: no restart policy"
        );
        // A configuration the daemon cannot use exits 78 (EX_CONFIG): no restart loop.
        assert_eq!(
            get(&u, "Service", "RestartPreventExitStatus"),
            Some("78"),
            "{s}"
        );
        for k in ["PrivateTmp", "DynamicUser"] {
            assert!(get(&u, "Service", k).is_none(), "{s} must not set {k}=");
        }
        assert_eq!(
            get(&u, "Service", "ReadWritePaths"),
            Some("/run/corra/iceoryx2"),
            "{s}"
        );
        // Nothing may make a service depend on another (a bridge crash must never stop
        // the controller).
        for k in ["Requires", "BindsTo", "Requisite"] {
            assert!(get(&u, "Unit", k).is_none(), "{s} must not use {k}=");
        }
    }
    let c = parse_unit("corra-controller.service");
    assert_eq!(get(&c, "Service", "Type"), Some("notify"));
    assert!(get(&c, "Service", "WatchdogSec").is_some());
    assert_eq!(get(&c, "Service", "Restart"), Some("always"));
    assert_eq!(get(&c, "Service", "PrivateNetwork"), Some("yes"));
    let caps = get(&c, "Service", "AmbientCapabilities").expect("caps");
    assert!(caps.contains("CAP_SYS_NICE") && caps.contains("CAP_IPC_LOCK"));
    assert_eq!(get(&c, "Service", "LimitMEMLOCK"), Some("infinity"));
    assert!(get(&c, "Service", "LimitRTPRIO").is_some());
    assert!(get(&c, "Service", "RestrictRealtime").is_none());
    assert!(get(&c, "Unit", "After").is_none_or(|a| !a.contains("llm-bridge")));

    let b = parse_unit("corra-llm-bridge.service");
    assert_eq!(get(&b, "Service", "RestrictRealtime"), Some("yes"));
    assert!(get(&b, "Service", "Nice").is_some_and(|n| n.parse::<i32>().is_ok_and(|n| n > 0)));
    assert!(get(&b, "Service", "MemoryMax").is_some());
    assert!(get(&b, "Service", "LoadCredential").is_some());
    assert_eq!(get(&b, "Service", "Restart"), Some("on-failure"));
    assert!(get(&b, "Service", "RestrictAddressFamilies").is_some_and(|f| f.contains("AF_INET")));
}

#[test]
fn the_iceoryx2_root_is_the_same_everywhere() {
    let root = "/run/corra/iceoryx2/";
    let tmpfiles = std::fs::read_to_string(deploy_dir().join("systemd/corra-tmpfiles.conf"))
        .expect("tmpfiles");
    assert!(
        tmpfiles
            .lines()
            .any(|l| l.starts_with("d /run/corra/iceoryx2 ") && l.contains("corra corra"))
    );
    let cfg = controller::config::Config::load(&deploy_dir().join("corra.toml"))
        .expect("deploy/corra.toml is valid");
    assert_eq!(cfg.ipc.root_path, root);
    let iox = iceoryx2::config::Config::from_file(
        &iceoryx2::prelude::FilePath::new(
            deploy_dir()
                .join("iceoryx2/iceoryx2.toml")
                .to_string_lossy()
                .as_bytes(),
        )
        .expect("path"),
    )
    .expect("deploy/iceoryx2/iceoryx2.toml parses as an iceoryx2 config");
    let ours = shm_types::ipc::config(&cfg.ipc.prefix, &cfg.ipc.root_path).expect("ipc config");
    assert_eq!(iox.global.root_path(), ours.global.root_path());
    assert_eq!(iox.global.prefix, ours.global.prefix);
}

fn run_install(args: &[&str]) -> (bool, String) {
    let out = Command::new("bash")
        .arg(deploy_dir().join("install.sh"))
        .args(args)
        .output()
        .expect("bash runs");
    (
        out.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

fn tree(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("read dir").flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).expect("prefix").to_path_buf();
                out.insert(rel, std::fs::read(&p).unwrap_or_default());
            }
        }
    }
    out
}

#[test]
fn install_sh_is_idempotent_and_uninstalls() {
    if !(have("systemd-sysusers") || have("useradd")) {
        if std::env::var_os("CI").is_some() {
            panic!("install test: neither systemd-sysusers nor useradd is installed but CI is set");
        }
        skipped!("SKIPPED install_sh_is_idempotent_and_uninstalls: no systemd-sysusers/useradd");
        return;
    }
    let dir = temp_dir("install");
    let bins = dir.join("bins");
    std::fs::create_dir_all(&bins).expect("bins");
    for b in BINARIES.iter().chain(std::iter::once(&"corra")) {
        let p = bins.join(b);
        std::fs::write(&p, format!("#!/bin/sh\necho {b}\n")).expect("stand-in");
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    }
    let root = dir.join("root");
    let root_s = root.to_string_lossy().to_string();
    let bins_s = bins.to_string_lossy().to_string();
    let args = [
        "--destdir",
        &root_s,
        "--bin-dir",
        &bins_s,
        "--prefix",
        "/opt/corra",
    ];
    let (ok, text) = run_install(&args);
    assert!(ok, "install failed:\n{text}");
    let first = tree(&root);
    for f in [
        "opt/corra/bin/corra-controller",
        "opt/corra/bin/corra",
        "etc/systemd/system/corra.target",
        "etc/systemd/system/corra-controller.service",
        "etc/tmpfiles.d/corra.conf",
        "etc/sysusers.d/corra.conf",
        "etc/iceoryx2/iceoryx2.toml",
        "etc/corra/corra.toml",
        "etc/corra/credentials/openai_api_key",
    ] {
        assert!(
            first.contains_key(Path::new(f)),
            "{f} not installed; tree: {:?}",
            first.keys()
        );
    }
    let unit =
        String::from_utf8_lossy(&first[Path::new("etc/systemd/system/corra-controller.service")])
            .to_string();
    assert!(
        unit.contains("ExecStart=/opt/corra/bin/corra-controller --config /etc/corra/corra.toml"),
        "{unit}"
    );
    let passwd = String::from_utf8_lossy(&first[Path::new("etc/passwd")]).to_string();
    assert_eq!(
        passwd.lines().filter(|l| l.starts_with("corra:")).count(),
        1
    );

    // Second run: the same tree. An edited config survives.
    std::fs::write(root.join("etc/corra/corra.toml"), "# edited\n").expect("edit");
    let (ok, text) = run_install(&args);
    assert!(ok, "second install failed:\n{text}");
    let mut second = tree(&root);
    assert_eq!(
        second.remove(Path::new("etc/corra/corra.toml")),
        Some(b"# edited\n".to_vec())
    );
    let mut first_wo = first.clone();
    first_wo.remove(Path::new("etc/corra/corra.toml"));
    assert_eq!(first_wo, second, "the second install changed files");

    // Bad input is refused with a message naming it.
    let (ok, text) = run_install(&["--destdir", &root_s, "--bin-dir", "/nonexistent"]);
    assert!(!ok && text.contains("/nonexistent/"), "{text}");
    let (ok, text) = run_install(&["--frobnicate"]);
    assert!(!ok && text.contains("--frobnicate"), "{text}");

    // Uninstall keeps config and user; purge removes them.
    let (ok, text) = run_install(&[
        "--destdir",
        &root_s,
        "--prefix",
        "/opt/corra",
        "--uninstall",
    ]);
    assert!(ok, "uninstall failed:\n{text}");
    let after = tree(&root);
    assert!(
        !after
            .keys()
            .any(|k| k.starts_with("opt") || k.starts_with("etc/systemd")),
        "{:?}",
        after.keys()
    );
    assert!(after.contains_key(Path::new("etc/corra/corra.toml")));
    let (ok, text) = run_install(&[
        "--destdir",
        &root_s,
        "--prefix",
        "/opt/corra",
        "--uninstall",
        "--purge",
    ]);
    assert!(ok, "purge failed:\n{text}");
    let after = tree(&root);
    assert!(
        !after.keys().any(|k| k.starts_with("etc/corra")),
        "{:?}",
        after.keys()
    );
    let passwd = std::fs::read_to_string(root.join("etc/passwd")).unwrap_or_default();
    assert!(!passwd.contains("corra:"), "{passwd}");
    let _ = std::fs::remove_dir_all(&dir);
}
