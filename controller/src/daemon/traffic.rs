//! A small moving-traffic generator for `rt-bench` and the daemon's tests (the real
//! simulator lives in `vicon_ingest`, which this crate cannot depend on): the ego follows
//! the commands it is given (closed loop), obstacles drive at constant speeds on the lane
//! centres and are moved ahead again once the ego has passed them, so there is always
//! traffic to plan around. Deterministic for a given seed.

use crate::problem::{Control, Params, State};
use shm_types::rng::Rng;
use shm_types::{
    ADVICE_LLM, LambdaAdvice, LambdaEntry, MAX_OBSTACLES, OBJ_VALID, ObjectState, SCHEMA_VERSION,
    SOURCE_SIM, TrafficFrame,
};

/// The generator's world.
#[derive(Debug, Clone)]
pub struct TrafficGen {
    p: Params,
    pub ego: State,
    /// (id, x, y, vx)
    obstacles: [(u32, f64, f64, f64); MAX_OBSTACLES],
    n: usize,
    seq: u64,
    advice_seq: u64,
    rng: Rng,
}

impl TrafficGen {
    /// `n_obstacles` (at most `MAX_OBSTACLES`) spread over the lanes ahead of the ego.
    pub fn new(p: &Params, n_obstacles: usize, seed: u64) -> Self {
        let lw = p.lane_width;
        let ego_speed = 0.8 * p.vdx;
        let mut g = Self {
            p: *p,
            ego: [0.0, p.lane_centre(0), ego_speed, 0.0],
            obstacles: [(0, 0.0, 0.0, 0.0); MAX_OBSTACLES],
            n: n_obstacles.min(MAX_OBSTACLES),
            seq: 0,
            advice_seq: 0,
            rng: Rng::xorshift64(seed | 1),
        };
        // `n <= MAX_OBSTACLES`: the first n slots, no index to miss.
        for (i, o) in g.obstacles.iter_mut().enumerate().take(g.n) {
            let lane = (i as u32) % p.n_lanes.max(1);
            let x = 8.0 * lw * (i as f64 + 2.0);
            let v = ego_speed * (0.3 + 0.1 * (i % 4) as f64);
            *o = (i as u32 + 1, x, p.lane_centre(lane), v);
        }
        g
    }

    /// Advances the world by `dt` seconds with the ego's control `u` (non-finite controls
    /// count as zero; the ego stays on the road and never reverses).
    pub fn advance(&mut self, dt: f64, u: Control) {
        let ux = if u[0].is_finite() { u[0] } else { 0.0 };
        let uy = if u[1].is_finite() { u[1] } else { 0.0 };
        let [x, y, vx, vy] = self.ego;
        let nvx = (vx + ux * dt).max(0.0);
        let mut ny = y + vy * dt + uy * dt * dt / 2.0;
        let mut nvy = vy + uy * dt;
        let (lo, hi) = (self.p.y_lo(), self.p.y_hi());
        if ny < lo || ny > hi {
            ny = ny.clamp(lo, hi);
            nvy = 0.0;
        }
        self.ego = [x + (vx + nvx) / 2.0 * dt, ny, nvx, nvy];
        let lw = self.p.lane_width;
        let horizon_len = self.p.vdx * self.p.dt * self.p.n as f64;
        let ego_x = self.ego[0];
        for o in self.obstacles.iter_mut().take(self.n) {
            let r = self.rng.uniform();
            let lane = (r * self.p.n_lanes as f64) as u32;
            let yc = self
                .p
                .lane_centre(lane.min(self.p.n_lanes.saturating_sub(1)));
            o.1 += o.3 * dt;
            if o.1 < ego_x - 4.0 * lw {
                // Passed: reappear ahead, beyond the horizon, on a random lane.
                o.1 = ego_x + horizon_len.max(20.0 * lw) + 4.0 * lw * r;
                o.2 = yc;
            }
        }
    }

    /// The current world as a traffic frame stamped `stamp_ns`.
    pub fn frame(&mut self, stamp_ns: u64) -> TrafficFrame {
        self.seq += 1;
        let mut f = TrafficFrame {
            schema: SCHEMA_VERSION,
            n_obstacles: self.n as u32,
            seq: self.seq,
            stamp_ns,
            vicon_frame: self.seq,
            source: SOURCE_SIM,
            ..TrafficFrame::default()
        };
        let [x, y, vx, vy] = self.ego;
        f.ego = ObjectState {
            x,
            y,
            vx,
            vy,
            id: 0,
            flags: OBJ_VALID,
            ..ObjectState::default()
        };
        for (dst, &(id, x, y, vx)) in f
            .obstacles
            .iter_mut()
            .zip(self.obstacles.iter())
            .take(self.n)
        {
            *dst = ObjectState {
                x,
                y,
                vx,
                id,
                flags: OBJ_VALID,
                ..ObjectState::default()
            };
        }
        f
    }

    /// An LLM-sourced advice for `frame` with the static rule's values (the bridge's job in
    /// the real system), heartbeat at `now_ns`.
    pub fn advice(&mut self, frame: &TrafficFrame, now_ns: u64) -> LambdaAdvice {
        self.advice_seq += 1;
        let mut a = LambdaAdvice {
            seq: self.advice_seq,
            decision_seq: self.advice_seq,
            frame_seq: frame.seq,
            vicon_frame: frame.vicon_frame,
            decided_ns: now_ns,
            heartbeat_ns: now_ns,
            source: ADVICE_LLM,
            n: frame.n_obstacles,
            ..LambdaAdvice::default()
        };
        for (e, o) in a.entries.iter_mut().zip(frame.obstacles()) {
            *e = LambdaEntry {
                obstacle_id: o.id,
                lambda: if o.y >= self.p.road_width / 2.0 {
                    1
                } else {
                    -1
                },
            };
        }
        a
    }
}
