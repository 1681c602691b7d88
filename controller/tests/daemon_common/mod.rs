//! Helpers shared by the daemon step tests (each test binary uses a subset).
#![allow(dead_code)]

use controller::State;
use controller::mpc::NoClock;
use controller::supervisor::Controller;
use shm_types::*;

/// A valid tracked object at state `s` = `[x, y, vx, vy]`.
pub fn obj(id: u32, s: State) -> ObjectState {
    ObjectState {
        x: s[0],
        y: s[1],
        vx: s[2],
        vy: s[3],
        id,
        flags: OBJ_VALID,
        ..ObjectState::default()
    }
}

/// A traffic frame with the ego and `(id, state)` obstacles.
pub fn frame(stamp_ns: u64, ego: State, obstacles: &[(u32, State)]) -> TrafficFrame {
    let mut f = TrafficFrame {
        seq: 1,
        stamp_ns,
        n_obstacles: obstacles.len() as u32,
        ego: obj(0, ego),
        ..TrafficFrame::default()
    };
    for (dst, &(id, s)) in f.obstacles.iter_mut().zip(obstacles) {
        *dst = obj(id, s);
    }
    f
}

/// One controller step (no clock), returning the command.
pub fn step(
    c: &mut Controller,
    f: Option<&TrafficFrame>,
    a: Option<&LambdaAdvice>,
    now: u64,
) -> ControlCommand {
    let mut out = ControlCommand::default();
    c.step(f, a, now, &NoClock, &mut out);
    out
}

/// `(obstacle id, lambda, source, reason)` of every lambda the command used.
pub fn used(cmd: &ControlCommand) -> Vec<(u32, i32, u32, u32)> {
    cmd.lambda[..cmd.n_obstacles as usize]
        .iter()
        .map(|l| (l.obstacle_id, l.lambda, l.source, l.reason))
        .collect()
}
