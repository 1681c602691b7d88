//! Harness for corra's system tests, and the test support of the other crates' tests (a
//! dev-dependency of controller, vicon_ingest, llm_bridge and deploy): each test gets a
//! [`Sandbox`] with its own iceoryx2 prefix and root path (so tests run in parallel and
//! leave nothing behind), a config file written from a shipped config plus overrides, and
//! helpers to start the real binaries and watch the shared-memory services; [`fake_llm`]
//! is the fake OpenAI-compatible server. The library depends on corra_core, not on the
//! daemon crates, so their tests link one copy of each crate.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub use shm_types::ipc;

pub mod fake_llm;
mod sandbox;

pub use sandbox::Sandbox;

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
