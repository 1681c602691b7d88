//! A private world for one test: a temp directory unique per test (pid, counter and tag),
//! its own iceoryx2 prefix and root path (so tests run in parallel), a config file, the
//! child processes it started and their logs. Dropping it stops the children and removes
//! the directory and the prefix's files in /dev/shm, iceoryx2's global management segment
//! included.

use crate::{bin_path, ipc, merge_toml, workspace_root};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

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
        let base_text = std::fs::read_to_string(workspace_root().join("configs").join(base))
            .expect("base config");
        Self::build(
            tag,
            toml::from_str(&base_text).expect("base config parses"),
            overrides,
        )
    }

    /// A sandbox whose config is its `[ipc]` table plus `overrides` (TOML text); every
    /// other setting has the config format's default.
    pub fn with_overrides(tag: &str, overrides: &str) -> Self {
        Self::build(tag, toml::Table::new(), overrides)
    }

    fn build(tag: &str, mut cfg: toml::Table, overrides: &str) -> Self {
        static COUNTER: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let unique = format!("corra_st{}_{n}_{tag}", std::process::id());
        let dir = std::env::temp_dir().join(&unique);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("sandbox dir");
        let sb = Self {
            root: dir.join("iox2"),
            config_path: dir.join("corra.toml"),
            prefix: format!("{unique}_"),
            dir,
            children: Vec::new(),
        };
        merge_toml(
            &mut cfg,
            toml::from_str(overrides).expect("overrides parse"),
        );
        merge_toml(&mut cfg, toml::from_str(&sb.ipc_toml()).expect("ipc table"));
        std::fs::write(&sb.config_path, toml::to_string(&cfg).expect("config text"))
            .expect("write config");
        sb
    }

    /// The iceoryx2 root path as the config writes it (with a trailing `/`).
    pub fn root_path(&self) -> String {
        format!("{}/", self.root.display())
    }

    /// The `[ipc]` table of this sandbox as TOML text, for configs a test writes itself.
    pub fn ipc_toml(&self) -> String {
        format!(
            "[ipc]\nprefix = \"{}\"\nroot_path = \"{}\"\n",
            self.prefix,
            self.root_path()
        )
    }

    /// The iceoryx2 config of this sandbox.
    pub fn ipc_config(&self) -> iceoryx2::prelude::Config {
        ipc::config(&self.prefix, &self.root_path()).expect("ipc config")
    }

    /// An iceoryx2 node named `name` in this sandbox.
    pub fn node(&self, name: &str) -> iceoryx2::prelude::Node<ipc::Svc> {
        ipc::node(name, &self.ipc_config()).expect("ipc node")
    }

    /// Writes `text` to `<dir>/<name>` and returns the path.
    pub fn write(&self, name: &str, text: &str) -> PathBuf {
        let p = self.dir.join(name);
        std::fs::write(&p, text).expect("write sandbox file");
        p
    }

    /// Starts the workspace binary `name` (see [`bin_path`]) with `args` plus
    /// `--config <sandbox config>`; its output goes to [`Sandbox::log_path`].
    pub fn spawn(&mut self, name: &str, args: &[&str]) -> u32 {
        self.spawn_bin(name, bin_path(name), args, &[])
    }

    /// Starts the binary at `bin` under the name `name`, with `args` plus `--config
    /// <sandbox config>` and the extra environment `envs`; its output goes to
    /// [`Sandbox::log_path`] of `name`.
    pub fn spawn_bin(
        &mut self,
        name: &str,
        bin: impl AsRef<Path>,
        args: &[&str],
        envs: &[(&str, &str)],
    ) -> u32 {
        let bin = bin.as_ref();
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.log_path(name))
            .expect("log file");
        let err = log.try_clone().expect("log clone");
        let child = Command::new(bin)
            .args(args)
            .arg("--config")
            .arg(&self.config_path)
            .envs(envs.iter().copied())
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

    /// Waits up to `timeout` for children named `name` to exit; returns their exit codes
    /// (None: killed after the timeout).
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

    /// Waits up to `timeout` for the first child named `name` to exit and forgets it;
    /// `None` when there is no such child or it is still running (it stays running).
    pub fn wait_exit(&mut self, name: &str, timeout: Duration) -> Option<ExitStatus> {
        let i = self.children.iter().position(|(n, _)| n == name)?;
        let t = Instant::now();
        loop {
            if let Ok(Some(status)) = self.children[i].1.try_wait() {
                self.children.remove(i);
                return Some(status);
            }
            if t.elapsed() >= timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// SIGTERM to the first child named `name`, then its exit code and how long the exit
    /// took (None: no such child or not exited within `timeout`).
    pub fn terminate(&mut self, name: &str, timeout: Duration) -> (Option<i32>, Duration) {
        let Some((_, c)) = self.children.iter().find(|(n, _)| n == name) else {
            return (None, Duration::ZERO);
        };
        // SAFETY: signalling our own child.
        unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        let t = Instant::now();
        let status = self.wait_exit(name, timeout);
        (status.and_then(|s| s.code()), t.elapsed())
    }

    /// Whether a child named `name` is still running (reaps it if it has exited).
    pub fn is_running(&mut self, name: &str) -> bool {
        self.children
            .iter_mut()
            .any(|(n, c)| n == name && matches!(c.try_wait(), Ok(None)))
    }

    /// The file the children named `name` write their output to.
    pub fn log_path(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.log"))
    }

    /// The log the children named `name` wrote so far.
    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.log_path(name)).unwrap_or_default()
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
        // iceoryx2's global management segment, once no node of the sandbox is left, then
        // whatever else a killed process left under the prefix.
        if let Ok(cfg) = ipc::config(&self.prefix, &self.root_path()) {
            let _ = ipc::remove_global_mgmt_if_unused(&cfg);
        }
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
