//! The scene a decision is about: the ego and the obstacles of one traffic frame, in the
//! terms of the controller library, plus the rules' lambda vector for it.

use corra_core::{Obstacle, Params, State};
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

    /// The scene with the obstacles the controller also uses: finite states, and measured
    /// in this frame or occluded for at most `occluded_keep_ns` (the controller's
    /// `occluded_keep_ns`, so that the advice names exactly the controller's obstacles).
    pub fn from_frame_kept(f: &TrafficFrame, occluded_keep_ns: u64) -> Self {
        let mut s = Self::from_frame(f);
        s.obstacles.retain(|o| {
            let finite = [o.x, o.y, o.vx, o.vy].iter().all(|v| v.is_finite());
            finite && (o.is_valid() || o.age_ns <= occluded_keep_ns)
        });
        // Non-finite accelerations are stated as 0 (as the controller does).
        for o in &mut s.obstacles {
            if !o.ax.is_finite() {
                o.ax = 0.0;
            }
            if !o.ay.is_finite() {
                o.ay = 0.0;
            }
        }
        s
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
        corra_core::lambda::rules_lambda(p, &self.ego_state(), &obs, &mut out);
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
        corra_core::lambda::check_lambda(p, &self.ego_state(), &obs, &v)
            .map_err(|e| format!("{e:?}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::{OBJ_OCCLUDED, OBJ_VALID};

    #[test]
    fn kept_obstacles_match_the_controllers_rule() {
        let mut f = TrafficFrame {
            n_obstacles: 4,
            ..Default::default()
        };
        let o = |id, flags, age_ns, x: f64| ObjectState {
            id,
            x,
            y: 2.0,
            flags,
            age_ns,
            ax: f64::NAN,
            ..Default::default()
        };
        f.obstacles[0] = o(1, OBJ_VALID, 0, 10.0);
        f.obstacles[1] = o(2, OBJ_OCCLUDED, 100, 20.0);
        f.obstacles[2] = o(3, OBJ_OCCLUDED, 5_000, 30.0);
        f.obstacles[3] = o(4, OBJ_VALID, 0, f64::NAN);
        let s = Scene::from_frame_kept(&f, 1_000);
        assert_eq!(s.ids(), vec![1, 2]);
        assert!(s.obstacles.iter().all(|o| o.ax == 0.0));
        assert_eq!(Scene::from_frame(&f).ids(), vec![1, 2, 3, 4]);
    }
}
