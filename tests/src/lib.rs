//! Harness for corra's system tests: each test gets a sandbox with its own iceoryx2 prefix
//! and root path (so tests run in parallel and leave nothing behind), a config file written
//! from a shipped config plus overrides, and helpers to start the real binaries and watch
//! the shared-memory services.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub use shm_types::ipc;

pub mod fake_llm;

/// The workspace root.
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// Path of a workspace binary: `target/release/NAME` if built (the README's test command
/// builds it first), else `target/debug/NAME`.
pub fn bin_path(name: &str) -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("target"));
    let release = target.join("release").join(name);
    if release.exists() {
        return release;
    }
    target.join("debug").join(name)
}

/// Deep-merges `over` into `base` (tables merge key by key, other values replace).
pub fn merge_toml(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_toml(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// A private world for one test: directory, iceoryx2 prefix/root, config file, children.
pub struct Sandbox {
    pub dir: PathBuf,
    pub prefix: String,
    pub root: PathBuf,
    pub config_path: PathBuf,
    children: Vec<(String, Child)>,
}

impl Sandbox {
    /// A sandbox whose config is `configs/<base>` with `overrides` (TOML text) merged in.
    pub fn new(tag: &str, base: &str, overrides: &str) -> Self {
        static COUNTER: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let unique = format!("corra_st{}_{n}_{tag}", std::process::id());
        let dir = std::env::temp_dir().join(&unique);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("sandbox dir");
        let root = dir.join("iox2");
        let base_text = std::fs::read_to_string(workspace_root().join("configs").join(base))
            .expect("base config");
        let mut cfg: toml::Table = toml::from_str(&base_text).expect("base config parses");
        merge_toml(
            &mut cfg,
            toml::from_str(overrides).expect("overrides parse"),
        );
        let ipc: toml::Table = toml::from_str(&format!(
            "[ipc]\nprefix = \"{unique}_\"\nroot_path = \"{}/\"\n",
            root.display()
        ))
        .expect("ipc table");
        merge_toml(&mut cfg, ipc);
        let config_path = dir.join("corra.toml");
        std::fs::write(&config_path, toml::to_string(&cfg).expect("config text"))
            .expect("write config");
        Self {
            dir,
            prefix: format!("{unique}_"),
            root,
            config_path,
            children: Vec::new(),
        }
    }

    /// The iceoryx2 config of this sandbox.
    pub fn ipc_config(&self) -> iceoryx2::prelude::Config {
        ipc::config(&self.prefix, &format!("{}/", self.root.display())).expect("ipc config")
    }

    /// Starts a workspace binary with `--config <sandbox config>` plus `args`; its output
    /// goes to `<dir>/<name>.log`.
    pub fn spawn(&mut self, name: &str, args: &[&str]) -> u32 {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.dir.join(format!("{name}.log")))
            .expect("log file");
        let err = log.try_clone().expect("log clone");
        let bin = bin_path(name);
        let child = Command::new(&bin)
            .args(args)
            .arg("--config")
            .arg(&self.config_path)
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", bin.display()));
        let pid = child.id();
        self.children.push((name.to_string(), child));
        pid
    }

    /// Sends `signal` to every running child named `name`.
    pub fn signal(&mut self, name: &str, signal: i32) {
        for (n, c) in &self.children {
            if n == name {
                // SAFETY: kill with a pid we started; no memory is touched.
                unsafe { libc::kill(c.id() as i32, signal) };
            }
        }
    }

    /// Kills (SIGKILL) and reaps every child named `name`.
    pub fn kill(&mut self, name: &str) {
        self.signal(name, libc::SIGKILL);
        self.reap(name, Duration::from_secs(5));
    }

    /// Waits up to `timeout` for children named `name` to exit; returns their exit codes.
    pub fn reap(&mut self, name: &str, timeout: Duration) -> Vec<Option<i32>> {
        let deadline = Instant::now() + timeout;
        let mut codes = Vec::new();
        let mut keep = Vec::new();
        for (n, mut c) in std::mem::take(&mut self.children) {
            if n != name {
                keep.push((n, c));
                continue;
            }
            loop {
                match c.try_wait() {
                    Ok(Some(status)) => {
                        codes.push(status.code());
                        break;
                    }
                    Ok(None) if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(20))
                    }
                    _ => {
                        let _ = c.kill();
                        let _ = c.wait();
                        codes.push(None);
                        break;
                    }
                }
            }
        }
        self.children = keep;
        codes
    }

    /// Whether a child named `name` is still running (reaps it if it has exited).
    pub fn is_running(&mut self, name: &str) -> bool {
        self.children
            .iter_mut()
            .any(|(n, c)| n == name && matches!(c.try_wait(), Ok(None)))
    }

    /// The log a child wrote so far.
    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.dir.join(format!("{name}.log"))).unwrap_or_default()
    }
}

impl Drop for Sandbox {
    fn drop(&mut self) {
        for (_, c) in &mut self.children {
            // SAFETY: signalling our own children.
            unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        }
        let deadline = Instant::now() + Duration::from_secs(3);
        for (_, c) in &mut self.children {
            while Instant::now() < deadline {
                if let Ok(Some(_)) = c.try_wait() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
        // Shared-memory files of this prefix.
        if let Ok(entries) = std::fs::read_dir("/dev/shm") {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy().starts_with(&self.prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        if std::env::var_os("CORRA_KEEP_SANDBOX").is_none() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// Polls `f` every 5 ms until it returns `Some` or `timeout` passes.
pub fn wait_for<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if Instant::now() >= deadline {
            return None;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}
