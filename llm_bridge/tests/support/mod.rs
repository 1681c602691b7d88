//! The llm_bridge tests' side of the shared memory (frames out, advice and health in) and
//! the contract's scene A; the sandbox and the scripted fake server are system_tests'.

#![allow(dead_code)]
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing,
    reason = "test helpers: a failed setup step fails the test"
)]

use shm_types::ipc::{self, Pub, Sub};
use shm_types::{Health, LambdaAdvice, OBJ_VALID, ObjectState, TrafficFrame, service};
use std::time::{Duration, Instant};
pub use system_tests::Sandbox;

/// Path of the `llm-bridge` binary this crate built.
pub const BRIDGE: &str = env!("CARGO_BIN_EXE_llm-bridge");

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
