//! The scene a decision is about: the ego and the obstacles of one traffic frame, in the
//! terms of the controller library, plus the rules' lambda vector for it.

#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use controller::{Obstacle, Params, State};
use shm_types::{MAX_OBSTACLES, ObjectState, TrafficFrame};

/// One traffic frame's content as the bridge uses it.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub frame_seq: u64,
    pub vicon_frame: u64,
    pub stamp_ns: u64,
    pub ego: ObjectState,
    /// The frame's used obstacle entries, in frame order (at most `MAX_OBSTACLES`).
    pub obstacles: Vec<ObjectState>,
}

impl Scene {
    pub fn from_frame(f: &TrafficFrame) -> Self {
        Self {
            frame_seq: f.seq,
            vicon_frame: f.vicon_frame,
            stamp_ns: f.stamp_ns,
            ego: f.ego,
            obstacles: f.obstacles().iter().take(MAX_OBSTACLES).copied().collect(),
        }
    }

    /// The obstacle ids, in frame order.
    pub fn ids(&self) -> Vec<u32> {
        self.obstacles.iter().map(|o| o.id).collect()
    }

    pub fn ego_state(&self) -> State {
        [self.ego.x, self.ego.y, self.ego.vx, self.ego.vy]
    }

    pub fn problem_obstacles(&self) -> Vec<Obstacle> {
        self.obstacles
            .iter()
            .map(|o| Obstacle {
                id: o.id,
                x: o.x,
                y: o.y,
                vx: o.vx,
                vy: o.vy,
                ax: o.ax,
            })
            .collect()
    }

    /// The rules' decision (static rule + efficiency check), as `(id, lambda)` pairs.
    pub fn rules_lambdas(&self, p: &Params) -> Vec<(u32, i8)> {
        let obs = self.problem_obstacles();
        let mut out = vec![0i8; obs.len()];
        controller::lambda::rules_lambda(p, &self.ego_state(), &obs, &mut out);
        obs.iter().map(|o| o.id).zip(out).collect()
    }

    /// The controller library's feasibility check of a vector (ordered as `obstacles`).
    pub fn check(&self, p: &Params, lambdas: &[(u32, i8)]) -> Result<(), String> {
        let obs = self.problem_obstacles();
        let mut v = Vec::with_capacity(obs.len());
        for o in &obs {
            match lambdas.iter().find(|(id, _)| *id == o.id) {
                Some((_, l)) => v.push(*l),
                None => return Err(format!("no value for obstacle {}", o.id)),
            }
        }
        controller::lambda::check_lambda(p, &self.ego_state(), &obs, &v)
            .map_err(|e| format!("{e:?}"))
    }
}
