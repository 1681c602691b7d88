//! `[vicon]`: where motion capture comes from and how it maps onto the road.

use super::{ConfigError, in_range, int_range, invalid, positive};
use serde::Deserialize;

/// Which source the ingest reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    /// The built-in traffic simulator, emitting Vicon datagrams over loopback UDP.
    #[default]
    Sim,
    /// Live Vicon Tracker UDP object stream.
    Udp,
    /// A recorded datagram log.
    Replay,
}

/// How the ingest estimates velocity and acceleration from the positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Estimator {
    /// Least-squares quadratic over the last `fit_window` samples.
    LeastSquares,
    /// Kalman filter, constant acceleration driven by white jerk (`kalman_jerk_psd`),
    /// position noise `kalman_position_sigma_m`.
    #[default]
    Kalman,
}

/// Vicon world (mm, rad) to road frame (m): `road = scale * R(-heading) (world - origin)`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ViconTransform {
    /// Road-frame origin in Vicon world coordinates, mm.
    pub origin_x_mm: f64,
    pub origin_y_mm: f64,
    /// Direction of the road's x axis in the Vicon world frame, rad.
    pub heading_rad: f64,
    /// Road metres per Vicon millimetre (0.001 for a road in real metres).
    pub scale: f64,
}

impl Default for ViconTransform {
    fn default() -> Self {
        Self {
            origin_x_mm: 0.0,
            origin_y_mm: 0.0,
            heading_rad: 0.0,
            scale: 0.001,
        }
    }
}

/// A Vicon object that is an obstacle, with its stable id.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleName {
    pub name: String,
    pub id: u32,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ViconConfig {
    pub source: SourceKind,
    /// UDP bind address of the live source (and the simulator's loopback target).
    pub bind: String,
    /// Senders accepted by the live source (IP addresses); empty = any.
    pub allowed_senders: Vec<String>,
    /// Nominal Vicon frame rate, Hz (frame-number time = frame / rate).
    pub rate_hz: f64,
    /// Vicon object name of the ego vehicle.
    pub ego: String,
    /// Obstacles by Vicon name with stable ids; empty = objects whose name matches
    /// `obstacle_pattern` and that pass the plausibility test, ids by promotion order
    /// starting at 1.
    pub obstacles: Vec<ObstacleName>,
    /// With an empty `obstacles` list: the names that may be obstacles, a glob over the
    /// whole name (`*` any run of characters, `?` one character). Default `"*"`.
    pub obstacle_pattern: String,
    /// With an empty `obstacles` list: consecutive frames an object must be seen valid,
    /// inside the road and within `max_speed`, before it is published as an obstacle.
    /// Default 3.
    pub confirm_frames: u32,
    /// With an empty `obstacles` list: when every obstacle id is taken, an obstacle not
    /// measured for this long (s) gives its id up to a new one. Default 1.0 s.
    pub evict_after_s: f64,
    pub transform: ViconTransform,
    /// Outlier rejection: a sample implying more than this speed (m/s) is rejected.
    pub max_speed: f64,
    /// Outlier rejection: a sample implying more than this acceleration (m/s^2) is rejected.
    pub max_accel: f64,
    /// Samples in the least-squares velocity/acceleration fit; also the warm-up length and
    /// the outlier run that restarts a track. Default 5.
    pub fit_window: u32,
    /// Velocity and acceleration estimator. Default `"kalman"`.
    pub estimator: Estimator,
    /// Kalman filter: spectral density of the white jerk driving each axis, m^2/s^5.
    /// Default 20 (full scale).
    pub kalman_jerk_psd: f64,
    /// Kalman filter: standard deviation of the measured position per axis, road m.
    /// Default 0.002.
    pub kalman_position_sigma_m: f64,
    /// Replay source: the datagram log to read.
    pub replay_file: String,
    /// Simulator: the scenario file (empty = the built-in default scenario).
    pub scenario: String,
}

impl Default for ViconConfig {
    fn default() -> Self {
        Self {
            source: SourceKind::Sim,
            bind: "127.0.0.1:51001".to_string(),
            allowed_senders: Vec::new(),
            rate_hz: 100.0,
            ego: "ego".to_string(),
            obstacles: Vec::new(),
            obstacle_pattern: "*".to_string(),
            confirm_frames: 3,
            evict_after_s: 1.0,
            transform: ViconTransform::default(),
            max_speed: 60.0,
            max_accel: 50.0,
            fit_window: 5,
            estimator: Estimator::default(),
            kalman_jerk_psd: 20.0,
            kalman_position_sigma_m: 0.002,
            replay_file: String::new(),
            scenario: String::new(),
        }
    }
}

impl ViconConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.bind.parse::<std::net::SocketAddr>().is_err() {
            return Err(invalid(
                "vicon.bind",
                format!("{:?}", self.bind),
                "an IP socket address such as \"0.0.0.0:51001\"",
            ));
        }
        for (i, s) in self.allowed_senders.iter().enumerate() {
            if s.parse::<std::net::IpAddr>().is_err() {
                return Err(invalid(
                    &format!("vicon.allowed_senders[{i}]"),
                    format!("{s:?}"),
                    "an IP address",
                ));
            }
        }
        positive("vicon.rate_hz", self.rate_hz, 2000.0)?;
        check_name("vicon.ego", &self.ego)?;
        if self.obstacles.len() > super::MAX_CONFIG_OBSTACLES {
            return Err(invalid(
                "vicon.obstacles",
                self.obstacles.len(),
                &format!("at most {} obstacles", super::MAX_CONFIG_OBSTACLES),
            ));
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            check_name(&format!("vicon.obstacles[{i}].name"), &o.name)?;
            if o.name == self.ego {
                return Err(invalid(
                    &format!("vicon.obstacles[{i}].name"),
                    format!("{:?}", o.name),
                    "a name other than the ego's",
                ));
            }
            int_range(
                &format!("vicon.obstacles[{i}].id"),
                o.id as u64,
                1,
                u32::MAX as u64,
            )?;
            if self.obstacles.iter().take(i).any(|p| p.id == o.id) {
                return Err(invalid(
                    &format!("vicon.obstacles[{i}].id"),
                    o.id,
                    "an id no other obstacle has",
                ));
            }
            if self.obstacles.iter().take(i).any(|p| p.name == o.name) {
                return Err(invalid(
                    &format!("vicon.obstacles[{i}].name"),
                    format!("{:?}", o.name),
                    "a name no other obstacle has",
                ));
            }
        }
        check_name("vicon.obstacle_pattern", &self.obstacle_pattern)?;
        int_range("vicon.confirm_frames", self.confirm_frames as u64, 1, 100)?;
        positive("vicon.evict_after_s", self.evict_after_s, 3600.0)?;
        let t = &self.transform;
        in_range("vicon.transform.origin_x_mm", t.origin_x_mm, -1e9, 1e9)?;
        in_range("vicon.transform.origin_y_mm", t.origin_y_mm, -1e9, 1e9)?;
        in_range(
            "vicon.transform.heading_rad",
            t.heading_rad,
            -std::f64::consts::TAU,
            std::f64::consts::TAU,
        )?;
        positive("vicon.transform.scale", t.scale, 1.0)?;
        positive("vicon.max_speed", self.max_speed, 1000.0)?;
        positive("vicon.max_accel", self.max_accel, 10_000.0)?;
        int_range("vicon.fit_window", self.fit_window as u64, 2, 32)?;
        positive("vicon.kalman_jerk_psd", self.kalman_jerk_psd, 1e9)?;
        positive(
            "vicon.kalman_position_sigma_m",
            self.kalman_position_sigma_m,
            10.0,
        )?;
        if self.source == SourceKind::Replay && self.replay_file.is_empty() {
            return Err(invalid(
                "vicon.replay_file",
                "\"\"",
                "a file path when vicon.source = \"replay\"",
            ));
        }
        Ok(())
    }
}

/// A Vicon object name: 1..=24 bytes (the datagram's name field), printable ASCII.
fn check_name(key: &str, name: &str) -> Result<(), ConfigError> {
    if name.is_empty() || name.len() > 24 || !name.bytes().all(|b| (0x20..0x7f).contains(&b)) {
        return Err(invalid(
            key,
            format!("{name:?}"),
            "1 to 24 printable ASCII characters",
        ));
    }
    Ok(())
}
