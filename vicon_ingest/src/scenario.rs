//! Simulator scenario files (TOML): road, ego start, obstacles with scripts, noise, seed,
//! duration. Format documented in `docs/ingest.md`; shipped files in `scenarios/sim/`.

use corra_config::Config;
use serde::Deserialize;
use std::path::Path;

/// A scenario that cannot be used, naming what was wrong and what was expected.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ScenarioError {
    #[error("cannot read scenario file {path}: {message}")]
    Read { path: String, message: String },
    #[error("scenario {path}: {message}")]
    Parse { path: String, message: String },
    #[error("scenario key `{key}` = {value}: expected {expected}")]
    Invalid {
        key: String,
        value: String,
        expected: String,
    },
}

fn invalid(key: &str, value: impl std::fmt::Display, expected: &str) -> ScenarioError {
    ScenarioError::Invalid {
        key: key.to_string(),
        value: value.to_string(),
        expected: expected.to_string(),
    }
}

fn range(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), ScenarioError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(invalid(key, v, &format!("a finite number in [{lo}, {hi}]")))
    }
}

/// The road of a scenario (must equal the corra config's `[road]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioRoad {
    pub n_lanes: u32,
    /// m
    pub lane_width: f64,
}

/// Ego start.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioEgo {
    /// Longitudinal start, m.
    #[serde(default)]
    pub x: f64,
    /// Start lane (0 = rightmost); its centre is the start y.
    pub lane: u32,
    /// Start speed, m/s.
    pub speed: f64,
}

/// How an obstacle moves.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum Behaviour {
    /// Constant speed in its lane.
    Constant,
    /// Constant speed; at `at_s` moves to lane `to_lane` over `duration_s` (smooth
    /// cosine profile).
    LaneChange {
        at_s: f64,
        to_lane: u32,
        #[serde(default = "default_lc_duration")]
        duration_s: f64,
    },
    /// Intelligent Driver Model car-following behind the nearest vehicle ahead in its
    /// lane (ego included). Parameters default to full-scale values.
    Idm {
        desired_speed: f64,
        /// Desired time headway, s.
        #[serde(default = "default_headway")]
        time_headway_s: f64,
        /// Minimum gap (bumper to bumper), m.
        #[serde(default = "default_min_gap")]
        min_gap: f64,
        /// Maximum acceleration, m/s^2.
        #[serde(default = "default_idm_accel")]
        accel: f64,
        /// Comfortable deceleration, m/s^2.
        #[serde(default = "default_idm_decel")]
        decel: f64,
    },
}

fn default_lc_duration() -> f64 {
    3.0
}
fn default_headway() -> f64 {
    1.5
}
fn default_min_gap() -> f64 {
    2.0
}
fn default_idm_accel() -> f64 {
    1.0
}
fn default_idm_decel() -> f64 {
    1.5
}

/// One obstacle.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioObstacle {
    /// Vicon object name.
    pub name: String,
    /// Stable id (>= 1).
    pub id: u32,
    /// Longitudinal start, m.
    pub x: f64,
    /// Start lane (0 = rightmost).
    pub lane: u32,
    /// Start speed, m/s.
    pub speed: f64,
    #[serde(default = "default_behaviour")]
    pub behaviour: Behaviour,
}

fn default_behaviour() -> Behaviour {
    Behaviour::Constant
}

/// Measurement, actuation and transport imperfections.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioNoise {
    /// Gaussian position noise, standard deviation in road metres.
    pub position_m: f64,
    /// Gaussian yaw noise, rad.
    pub yaw_rad: f64,
    /// Probability that an object is missing from a frame (occlusion).
    pub dropout: f64,
    /// Probability that a whole frame (all its datagrams) is lost.
    pub frame_loss: f64,
    /// Gaussian noise added to the applied ego acceleration, m/s^2.
    pub actuation_noise: f64,
    /// First-order actuation lag time constant, s (0 = none).
    pub actuation_lag_s: f64,
}

impl Default for ScenarioNoise {
    fn default() -> Self {
        Self {
            position_m: 0.0,
            yaw_rad: 0.0,
            dropout: 0.0,
            frame_loss: 0.0,
            actuation_noise: 0.0,
            actuation_lag_s: 0.0,
        }
    }
}

/// The simulator's behaviour when the controller goes silent.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioCommand {
    /// After a command was received, no new one for this long: brake gently, s.
    pub timeout_s: f64,
    /// Gentle braking deceleration (positive), m/s^2.
    pub timeout_decel: f64,
}

impl Default for ScenarioCommand {
    fn default() -> Self {
        Self {
            timeout_s: 0.5,
            timeout_decel: 2.0,
        }
    }
}

/// A whole scenario.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    #[serde(default)]
    pub name: String,
    /// Seed of every random draw (noise, dropouts).
    #[serde(default)]
    pub seed: u64,
    /// Length of the run, s.
    pub duration_s: f64,
    /// Vicon datagram size limit, bytes (Tracker setting: 256, 512 or 1024).
    #[serde(default = "default_datagram_bytes")]
    pub datagram_bytes: usize,
    /// Vicon frame number of the first simulated frame (u32, default 1). The simulator's
    /// numbers wrap from 0xFFFF_FFFF to 0 like the Tracker's: a value just below the wrap
    /// exercises it.
    #[serde(default = "default_first_frame")]
    pub first_frame: u32,
    pub road: ScenarioRoad,
    pub ego: ScenarioEgo,
    #[serde(default)]
    pub obstacles: Vec<ScenarioObstacle>,
    #[serde(default)]
    pub noise: ScenarioNoise,
    #[serde(default)]
    pub command: ScenarioCommand,
}

fn default_datagram_bytes() -> usize {
    1024
}

fn default_first_frame() -> u32 {
    1
}

/// The built-in default: the paper's 3-lane, 5-obstacle case.
pub const DEFAULT_SCENARIO: &str = include_str!("../../scenarios/sim/paper_3lane_5.toml");

impl Scenario {
    /// Reads, parses and validates a scenario file (structure only; see
    /// [`Scenario::check_against`] for the config match).
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Read {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// The built-in default scenario.
    pub fn builtin_default() -> Result<Self, ScenarioError> {
        Self::from_toml_str(DEFAULT_SCENARIO, "<built-in paper_3lane_5>")
    }

    /// The scenario named by `vicon.scenario` (empty: built-in default), checked against
    /// the config.
    pub fn for_config(cfg: &Config) -> Result<Self, ScenarioError> {
        let s = if cfg.vicon.scenario.is_empty() {
            Self::builtin_default()?
        } else {
            Self::load(Path::new(&cfg.vicon.scenario))?
        };
        s.check_against(cfg)?;
        Ok(s)
    }

    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let s: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            path: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        s.validate()?;
        Ok(s)
    }

    fn validate(&self) -> Result<(), ScenarioError> {
        range("duration_s", self.duration_s, 0.01, 86_400.0)?;
        if !(crate::datagram::HEADER_LEN + crate::datagram::OBJECT_ITEM_LEN..=65_507)
            .contains(&self.datagram_bytes)
        {
            return Err(invalid(
                "datagram_bytes",
                self.datagram_bytes,
                "80..=65507 bytes (room for at least one object)",
            ));
        }
        let r = &self.road;
        if !(1..=8).contains(&r.n_lanes) {
            return Err(invalid("road.n_lanes", r.n_lanes, "an integer in [1, 8]"));
        }
        range("road.lane_width", r.lane_width, 1e-3, 20.0)?;
        let lane = |key: &str, l: u32| {
            if l < r.n_lanes {
                Ok(())
            } else {
                Err(invalid(
                    key,
                    l,
                    &format!("a lane index in [0, {}]", r.n_lanes - 1),
                ))
            }
        };
        lane("ego.lane", self.ego.lane)?;
        range("ego.x", self.ego.x, -1e6, 1e6)?;
        range("ego.speed", self.ego.speed, 0.0, 100.0)?;
        if self.obstacles.len() > shm_types::MAX_OBSTACLES {
            return Err(invalid(
                "obstacles",
                self.obstacles.len(),
                &format!("at most {} obstacles", shm_types::MAX_OBSTACLES),
            ));
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            let k = |f: &str| format!("obstacles[{i}].{f}");
            if o.name.is_empty()
                || o.name.len() > 24
                || !o.name.bytes().all(|b| (0x20..0x7f).contains(&b))
            {
                return Err(invalid(
                    &k("name"),
                    format!("{:?}", o.name),
                    "1 to 24 printable ASCII characters",
                ));
            }
            if o.id == 0 {
                return Err(invalid(&k("id"), 0, "an id >= 1 (0 is the ego)"));
            }
            let before = self.obstacles.get(..i).unwrap_or_default();
            if before.iter().any(|p| p.id == o.id) {
                return Err(invalid(&k("id"), o.id, "an id no other obstacle has"));
            }
            if before.iter().any(|p| p.name == o.name) {
                return Err(invalid(
                    &k("name"),
                    format!("{:?}", o.name),
                    "a name no other obstacle has",
                ));
            }
            lane(&k("lane"), o.lane)?;
            range(&k("x"), o.x, -1e6, 1e6)?;
            range(&k("speed"), o.speed, 0.0, 100.0)?;
            match &o.behaviour {
                Behaviour::Constant => {}
                Behaviour::LaneChange {
                    at_s,
                    to_lane,
                    duration_s,
                } => {
                    range(&k("behaviour.at_s"), *at_s, 0.0, 86_400.0)?;
                    lane(&k("behaviour.to_lane"), *to_lane)?;
                    range(&k("behaviour.duration_s"), *duration_s, 0.1, 60.0)?;
                }
                Behaviour::Idm {
                    desired_speed,
                    time_headway_s,
                    min_gap,
                    accel,
                    decel,
                } => {
                    range(&k("behaviour.desired_speed"), *desired_speed, 1e-3, 100.0)?;
                    range(&k("behaviour.time_headway_s"), *time_headway_s, 0.0, 10.0)?;
                    range(&k("behaviour.min_gap"), *min_gap, 0.0, 100.0)?;
                    range(&k("behaviour.accel"), *accel, 1e-3, 20.0)?;
                    range(&k("behaviour.decel"), *decel, 1e-3, 20.0)?;
                }
            }
        }
        let n = &self.noise;
        range("noise.position_m", n.position_m, 0.0, 10.0)?;
        range("noise.yaw_rad", n.yaw_rad, 0.0, 1.0)?;
        range("noise.dropout", n.dropout, 0.0, 1.0)?;
        range("noise.frame_loss", n.frame_loss, 0.0, 1.0)?;
        range("noise.actuation_noise", n.actuation_noise, 0.0, 10.0)?;
        range("noise.actuation_lag_s", n.actuation_lag_s, 0.0, 5.0)?;
        range("command.timeout_s", self.command.timeout_s, 0.001, 60.0)?;
        range(
            "command.timeout_decel",
            self.command.timeout_decel,
            0.0,
            20.0,
        )?;
        Ok(())
    }

    /// Checks the scenario against a corra config: same road, obstacle names and ids that
    /// match `[vicon] obstacles` when that list is given, names different from the ego's.
    pub fn check_against(&self, cfg: &Config) -> Result<(), ScenarioError> {
        if self.road.n_lanes != cfg.road.n_lanes {
            return Err(invalid(
                "road.n_lanes",
                self.road.n_lanes,
                &format!("the config's road.n_lanes = {}", cfg.road.n_lanes),
            ));
        }
        if (self.road.lane_width - cfg.road.lane_width).abs() > 1e-9 * cfg.road.lane_width.max(1.0)
        {
            return Err(invalid(
                "road.lane_width",
                self.road.lane_width,
                &format!("the config's road.lane_width = {}", cfg.road.lane_width),
            ));
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            if o.name == cfg.vicon.ego {
                return Err(invalid(
                    &format!("obstacles[{i}].name"),
                    format!("{:?}", o.name),
                    &format!(
                        "a name other than the ego's vicon.ego = {:?}",
                        cfg.vicon.ego
                    ),
                ));
            }
            if !cfg.vicon.obstacles.is_empty() {
                match cfg.vicon.obstacles.iter().find(|c| c.name == o.name) {
                    Some(c) if c.id == o.id => {}
                    Some(c) => {
                        return Err(invalid(
                            &format!("obstacles[{i}].id"),
                            o.id,
                            &format!("the id {} that vicon.obstacles gives {:?}", c.id, o.name),
                        ));
                    }
                    None => {
                        return Err(invalid(
                            &format!("obstacles[{i}].name"),
                            format!("{:?}", o.name),
                            "a name listed in the config's vicon.obstacles",
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// Centre of lane `j`, m.
    pub fn lane_centre(&self, lane: u32) -> f64 {
        (lane as f64 + 0.5) * self.road.lane_width
    }
}

#[cfg(test)]
mod tests;
