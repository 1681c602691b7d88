//! A private iceoryx2 world (prefix + root path) with a config file and the real
//! `llm-bridge` binary as a child process.

#![allow(dead_code)]

use shm_types::ipc::{self, Pub, Sub};
use shm_types::{Health, LambdaAdvice, OBJ_VALID, ObjectState, TrafficFrame, service};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub struct Sandbox {
    pub dir: PathBuf,
    pub prefix: String,
    pub root: PathBuf,
    pub config_path: PathBuf,
    pub child: Option<Child>,
}

impl Sandbox {
    /// `extra` is appended to the config (TOML: `[llm]` and its providers, etc.).
    pub fn new(tag: &str, extra: &str) -> Self {
        let unique = format!("corra_lb{}_{tag}", std::process::id());
        let dir = std::env::temp_dir().join(&unique);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let root = dir.join("iox2");
        let config_path = dir.join("corra.toml");
        let text = format!(
            "[ipc]\nprefix = \"{unique}_\"\nroot_path = \"{}/\"\n\n{extra}\n",
            root.display()
        );
        std::fs::write(&config_path, text).unwrap();
        Self {
            dir,
            prefix: format!("{unique}_"),
            root,
            config_path,
            child: None,
        }
    }

    pub fn ipc_config(&self) -> iceoryx2::prelude::Config {
        ipc::config(&self.prefix, &format!("{}/", self.root.display())).unwrap()
    }

    pub fn log_path(&self) -> PathBuf {
        self.dir.join("llm-bridge.log")
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(self.log_path()).unwrap_or_default()
    }

    pub fn spawn_bridge(&mut self, args: &[&str], envs: &[(&str, &str)]) {
        let log = std::fs::File::create(self.log_path()).unwrap();
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_llm-bridge"));
        cmd.arg("--config")
            .arg(&self.config_path)
            .args(args)
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log);
        for (k, v) in envs {
            cmd.env(k, v);
        }
        self.child = Some(cmd.spawn().unwrap());
    }

    /// SIGTERM, then the exit code and how long the exit took (None: not within `timeout`).
    pub fn terminate(&mut self, timeout: Duration) -> (Option<i32>, Duration) {
        let Some(c) = self.child.as_mut() else {
            return (None, Duration::ZERO);
        };
        // SAFETY: signalling our own child.
        unsafe { libc::kill(c.id() as i32, libc::SIGTERM) };
        let t = Instant::now();
        while t.elapsed() < timeout {
            if let Ok(Some(status)) = c.try_wait() {
                self.child = None;
                return (status.code(), t.elapsed());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        (None, t.elapsed())
    }
}

impl Drop for Sandbox {
    fn drop(&mut self) {
        if let Some(c) = self.child.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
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

/// The test's side of the shared memory: publishes frames, reads advice and health.
pub struct World {
    _node: iceoryx2::node::Node<ipc::Svc>,
    pub frames: Pub<TrafficFrame>,
    pub advice: Sub<LambdaAdvice>,
    pub health: Sub<Health>,
}

impl World {
    pub fn new(sb: &Sandbox) -> Self {
        let node = ipc::node("llm-bridge-test", &sb.ipc_config()).unwrap();
        let frames = ipc::publisher::<TrafficFrame>(&node, service::TRAFFIC_FRAME).unwrap();
        let advice = ipc::subscriber::<LambdaAdvice>(&node, service::LAMBDA_ADVICE).unwrap();
        let health = ipc::subscriber::<Health>(&node, service::HEALTH).unwrap();
        Self {
            _node: node,
            frames,
            advice,
            health,
        }
    }

    /// Waits up to `timeout` for advice satisfying `pred`; returns every sample seen.
    pub fn advice_until(
        &self,
        timeout: Duration,
        pred: impl FnMut(&LambdaAdvice) -> bool,
    ) -> (Option<LambdaAdvice>, Vec<(Instant, LambdaAdvice)>) {
        self.advice_until_ticking(timeout, || {}, pred)
    }

    /// [`World::advice_until`], calling `tick` every 5 ms whether advice came or not (to
    /// publish frames: the bridge publishes no advice before its first decision).
    pub fn advice_until_ticking(
        &self,
        timeout: Duration,
        mut tick: impl FnMut(),
        mut pred: impl FnMut(&LambdaAdvice) -> bool,
    ) -> (Option<LambdaAdvice>, Vec<(Instant, LambdaAdvice)>) {
        let t = Instant::now();
        let mut seen = Vec::new();
        while t.elapsed() < timeout {
            tick();
            if let Some(a) = ipc::take_latest(&self.advice) {
                seen.push((Instant::now(), a));
                if pred(&a) {
                    return (Some(a), seen);
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        (None, seen)
    }

    /// Waits up to `timeout` for a health record satisfying `pred`.
    pub fn health_until(
        &self,
        timeout: Duration,
        pred: impl Fn(&Health) -> bool,
    ) -> Option<Health> {
        let t = Instant::now();
        while t.elapsed() < timeout {
            if let Some(h) = ipc::take_latest(&self.health)
                && pred(&h)
            {
                return Some(h);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }
}

/// The contract's scene A: ego bottom lane at 20 m/s; obstacles 1 (45, 10), 2 (55, 6),
/// 3 (120, 2) at 10 m/s. The rules give (+1, +1, -1).
pub fn scene_a(seq: u64) -> TrafficFrame {
    let o = |id, x, y| ObjectState {
        id,
        x,
        y,
        vx: 10.0,
        flags: OBJ_VALID,
        ..Default::default()
    };
    let mut f = TrafficFrame {
        seq,
        vicon_frame: 1000 + seq,
        stamp_ns: ipc::monotonic_ns(),
        n_obstacles: 3,
        ego: ObjectState {
            x: 0.0,
            y: 2.0,
            vx: 20.0,
            flags: OBJ_VALID,
            ..Default::default()
        },
        ..Default::default()
    };
    f.obstacles[0] = o(1, 45.0, 10.0);
    f.obstacles[1] = o(2, 55.0, 6.0);
    f.obstacles[2] = o(3, 120.0, 2.0);
    f
}
