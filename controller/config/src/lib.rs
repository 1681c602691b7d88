//! The one configuration format of the whole system (TOML, read once at start-up).
//!
//! Every section has defaults (the full-scale values of `docs/ocp.md`), so a file
//! only needs what differs; unknown keys are refused (`deny_unknown_fields`), and
//! [`Config::validate`] checks every value against its allowed range, naming the key, the
//! value and the range on error. Shipped examples: `configs/full_scale.toml` and
//! `configs/scaled_city.toml`.

mod llm;
mod output;
mod vicon;

pub use llm::{LlmConfig, OutputMode, ProviderConfig};
pub use output::OutputConfig;
pub use vicon::{Estimator, ObstacleName, SourceKind, ViconConfig, ViconTransform};

use serde::Deserialize;
use shm_types::{MAX_HORIZON, MAX_OBSTACLES};
use std::path::Path;

/// A configuration that cannot be used, with what was wrong and what was expected.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {message}")]
    Read { path: String, message: String },
    #[error("config {path}: {message}")]
    Parse { path: String, message: String },
    #[error("config key `{key}` = {value}: expected {expected}")]
    Invalid {
        key: String,
        value: String,
        expected: String,
    },
    /// A file the configuration names (or the flag that overrides the key) is missing or
    /// cannot be used.
    #[error("config key `{key}`{flag} = {path:?}: {message}")]
    File {
        key: String,
        /// e.g. " (or --scenario)"; empty when no flag overrides the key.
        flag: String,
        path: String,
        message: String,
    },
}

impl ConfigError {
    /// A [`ConfigError::File`]: `flag` is the command-line flag that can override `key`
    /// (empty: none).
    pub fn file(key: &str, flag: &str, path: &str, message: impl std::fmt::Display) -> Self {
        Self::File {
            key: key.to_string(),
            flag: if flag.is_empty() {
                String::new()
            } else {
                format!(" (or {flag})")
            },
            path: path.to_string(),
            message: message.to_string(),
        }
    }
}

/// sysexits(3) `EX_CONFIG`: the exit code of every corra daemon for a configuration it
/// cannot use (the systemd units do not restart on it: `RestartPreventExitStatus=78`).
pub const EX_CONFIG: i32 = 78;

/// The exit code for `e`: [`EX_CONFIG`] when a [`ConfigError`] is anywhere in its chain,
/// else `other`.
pub fn exit_code(e: &anyhow::Error, other: i32) -> i32 {
    if e.chain().any(|c| c.downcast_ref::<ConfigError>().is_some()) {
        EX_CONFIG
    } else {
        other
    }
}

/// Prints `program: error: ` and the error's chain on one line (never a backtrace, even
/// with `RUST_BACKTRACE=1`) and exits with [`exit_code`].
pub fn exit_on_error(program: &str, e: &anyhow::Error, other: i32) -> ! {
    eprintln!("{program}: error: {e:#}");
    std::process::exit(exit_code(e, other))
}

/// Builds a [`ConfigError::Invalid`].
pub(crate) fn invalid(key: &str, value: impl std::fmt::Display, expected: &str) -> ConfigError {
    ConfigError::Invalid {
        key: key.to_string(),
        value: value.to_string(),
        expected: expected.to_string(),
    }
}

/// Checks `lo <= v <= hi` and finiteness.
pub(crate) fn in_range(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(invalid(key, v, &format!("a finite number in [{lo}, {hi}]")))
    }
}

/// Checks `0 < v <= hi` and finiteness.
pub(crate) fn positive(key: &str, v: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 && v <= hi {
        Ok(())
    } else {
        Err(invalid(key, v, &format!("a finite number in (0, {hi}]")))
    }
}

/// Checks an integer range.
pub(crate) fn int_range(key: &str, v: u64, lo: u64, hi: u64) -> Result<(), ConfigError> {
    if v >= lo && v <= hi {
        Ok(())
    } else {
        Err(invalid(key, v, &format!("an integer in [{lo}, {hi}]")))
    }
}

/// The whole system's configuration.
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub road: RoadConfig,
    pub ego: EgoConfig,
    pub obstacles: ObstacleConfig,
    pub cost: CostConfig,
    pub horizon: HorizonConfig,
    pub corridor: CorridorConfig,
    pub solver: SolverConfig,
    pub controller: ControllerConfig,
    pub ipc: IpcConfig,
    pub vicon: ViconConfig,
    pub llm: LlmConfig,
    pub output: OutputConfig,
    pub vehicle: VehicleConfig,
}

/// The road: straight, `n_lanes` lanes of `lane_width`, y measured from the right edge.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoadConfig {
    pub n_lanes: u32,
    /// m
    pub lane_width: f64,
    /// m/s
    pub speed_limit: f64,
}

impl Default for RoadConfig {
    fn default() -> Self {
        Self {
            n_lanes: 3,
            lane_width: 4.0,
            speed_limit: 30.0,
        }
    }
}

/// The ego vehicle: footprint, control limits and the desired speed.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EgoConfig {
    /// m
    pub length: f64,
    /// m
    pub width: f64,
    /// Longitudinal acceleration limits, m/s^2 (`ux_min < 0 < ux_max`).
    pub ux_min: f64,
    pub ux_max: f64,
    /// Optional physical lateral acceleration limits, m/s^2 (off by default, as in the paper).
    pub uy_min: Option<f64>,
    pub uy_max: Option<f64>,
    /// Desired longitudinal speed vdx, m/s.
    pub desired_speed: f64,
    /// Desired lateral speed vdy, m/s.
    pub desired_lateral_speed: f64,
}

impl Default for EgoConfig {
    fn default() -> Self {
        Self {
            length: 4.5,
            width: 1.8,
            ux_min: -5.0,
            ux_max: 3.0,
            uy_min: None,
            uy_max: None,
            desired_speed: 25.0,
            desired_lateral_speed: 0.0,
        }
    }
}

/// Obstacle footprint (all obstacles; used for clearance and collision checks).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObstacleConfig {
    pub length: f64,
    pub width: f64,
}

impl Default for ObstacleConfig {
    fn default() -> Self {
        Self {
            length: 4.5,
            width: 1.8,
        }
    }
}

/// Cost weights `w1..w4` of the contract and an optional terminal velocity term.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CostConfig {
    pub w_ux: f64,
    pub w_uy: f64,
    pub w_vx: f64,
    pub w_vy: f64,
    /// Terminal weights on (vx_N - vdx)^2/2 and (vy_N - vdy)^2/2; 0 = off (default).
    pub w_terminal_vx: f64,
    pub w_terminal_vy: f64,
}

impl Default for CostConfig {
    fn default() -> Self {
        Self {
            w_ux: 1.0,
            w_uy: 1.0,
            w_vx: 0.5,
            w_vy: 1.0,
            w_terminal_vx: 0.0,
            w_terminal_vy: 0.0,
        }
    }
}

/// Planning horizon: `steps` of `step` seconds.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HorizonConfig {
    /// T, s
    pub step: f64,
    /// N
    pub steps: u32,
}

impl Default for HorizonConfig {
    fn default() -> Self {
        Self {
            step: 0.25,
            steps: 48,
        }
    }
}

/// How the edge margin `e` and the lateral clearance `c` are derived.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ClearancePreset {
    /// `e = ego_width/2 + edge_gap`, `c = (ego_width + obstacle_width)/2 + lateral_gap`.
    #[default]
    Footprint,
    /// The paper's literal values `e = l_w/2`, `c = l_w` (zero-width corridors on 2 lanes).
    Paper,
}

/// Obstacle motion prediction over the horizon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PredictionModel {
    #[default]
    ConstantVelocity,
    /// Constant acceleration with the speed clipped at 0.
    ConstantAcceleration,
}

/// Sigmoid corridor parameters.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CorridorConfig {
    /// Sigmoid slope slp, 1/m.
    pub slope: f64,
    /// Switch point behind / in front of an obstacle, m.
    pub d_rear: f64,
    pub d_front: f64,
    /// Gap between the ego's side and the road edge, m.
    pub edge_gap: f64,
    /// Gap between the ego's side and an obstacle's side, m.
    pub lateral_gap: f64,
    pub preset: ClearancePreset,
    pub prediction: PredictionModel,
}

impl Default for CorridorConfig {
    fn default() -> Self {
        Self {
            slope: 1.0,
            d_rear: 10.0,
            d_front: 10.0,
            edge_gap: 0.1,
            lateral_gap: 0.5,
            preset: ClearancePreset::Footprint,
            prediction: PredictionModel::ConstantVelocity,
        }
    }
}

/// The solvers' limits and tunables (`[solver]`). The tunables reach the solver as a
/// `corra_core::solver::SolverSettings` (`SolverSettings::from_config`, through
/// `Params::from_config`); each key's default and the measured reason for it are
/// documented on the `SolverSettings` field it sets, and a test in the controller crate
/// checks that the defaults here are the solver's.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SolverConfig {
    /// Iteration cap per solve.
    pub max_iterations: u32,
    /// Wall-clock budget per solve, us (the MPC step must leave room in the period).
    pub time_budget_us: u64,
    /// Convergence: ||u - u_bar||_2 < tolerance (the paper's eps_1).
    pub tolerance: f64,
    /// Active-set sweeps per iteration in warm MPC steps
    /// (`SolverSettings::pin_sweeps`); 0 = off.
    pub active_set_sweeps: u32,
    /// A settled active set carries over to the next MPC step
    /// (`SolverSettings::pin_carry`).
    pub carry_active_set: bool,
    /// Consecutive iterations with crossed bounds after which a solve stops as
    /// infeasible (`SolverSettings::infeasible_patience`).
    pub infeasible_patience: u32,
    /// Consecutive failed line searches from a nominal that crosses no bound after which
    /// a solve stops, stalled (`SolverSettings::stall_patience`; 0 = off).
    pub stall_patience: u32,
    /// A failed line search of an iterate with crossed bounds stops the solve as
    /// infeasible at once (`SolverSettings::infeasible_on_fail`).
    pub stop_crossed_on_failed_search: bool,
    /// A solve that ends crossed is solved again with a first rollout that keeps the
    /// corridor open by the longitudinal control (`SolverSettings::corridor_edges`).
    pub corridor_edges: bool,
    /// Corridor edges tied with the contract's `ux` bound follow the edge in the backward
    /// pass where the step would cross it (`SolverSettings::edge_ties`).
    pub edge_ties: bool,
    /// A warm step's failed line search whose model promises at most this share of the
    /// cost ends the solve, converged to first order (`SolverSettings::stop_decrease`;
    /// 0 = off).
    pub stop_decrease: f64,
    /// Regularisation after the first failed line search (`SolverSettings::mu_start`).
    pub mu_start: f64,
    /// Regularisation growth factor after a failed line search
    /// (`SolverSettings::mu_grow`).
    pub mu_grow: f64,
    /// Regularisation shrink factor after a success (`SolverSettings::mu_shrink`).
    pub mu_shrink: f64,
    /// Smallest line-search step (`SolverSettings::min_step`).
    pub min_step: f64,
    /// Smallest step of a line search after a failed one
    /// (`SolverSettings::retry_min_step`).
    pub retry_min_step: f64,
    /// Line-search start factor on the last accepted step, 0 = the full step
    /// (`SolverSettings::ls_start`).
    pub line_search_start: f64,
    /// Where a line search resumes after a failed full step, in multiples of the last
    /// accepted step, 0 = halving (`SolverSettings::ls_resume`).
    pub line_search_resume: f64,
    /// The active bounds' curvature in the backward pass (`SolverSettings::curvature`).
    pub curvature: bool,
    /// Full-step length below which the curvature is used
    /// (`SolverSettings::curvature_step`).
    pub curvature_step: f64,
    /// The curvature after any accepted step, not only a full one
    /// (`SolverSettings::curvature_any_alpha`).
    pub curvature_after_any_step: bool,
    /// Feedback of free components on a bound follows the bound
    /// (`SolverSettings::follow_bounds`).
    pub follow_bounds: bool,
    /// A solve that stops at the iteration cap is continued by the interior-point solver
    /// within the time budget (`Mpc::polish`, default true).
    pub interior_point_polish: bool,
    /// A warm MPC step that ends with crossed bounds is solved again from the phase-1
    /// trajectory when the feasibility test finds a profile (`Mpc::phase1_warm`).
    pub phase1_warm: bool,
    /// A warm MPC step that ends with crossed bounds is reported infeasible only with the
    /// feasibility test's certificate; without one it is solved again from the phase-1
    /// trajectory (`Mpc::certify_warm`, default true).
    pub certify_warm: bool,
    /// A warm MPC step that ends with crossed bounds is solved again as a cold step
    /// (`Mpc::cold_retry`).
    pub cold_retry: bool,
    /// With a `uy` box, a phase-1 start whose lateral law crosses the corridor takes the
    /// exact lateral path along the profile instead (`Mpc::lateral_phase1`).
    pub lateral_phase1: bool,
    /// The interior-point polish's initial barrier parameter (`IpSettings::mu0`).
    pub interior_point_mu0: f64,
    /// Its KKT tolerance and final barrier parameter (`IpSettings::tol`).
    pub interior_point_tolerance: f64,
    /// Its tolerance in warm MPC steps (`SolverSettings::polish_warm_tol`).
    pub interior_point_warm_tolerance: f64,
    /// Where its start is clamped inside each bound, as a share of the bound's width
    /// (`IpSettings::interior`).
    pub interior_point_interior: f64,
    /// Its barrier in warm MPC steps set at every iteration from the affine-scaling step
    /// (`SolverSettings::polish_warm_probing`, default true); false: by levels, as in
    /// cold steps.
    pub interior_point_warm_probing: bool,
    /// Cold MPC steps start from `mpc::corridor_start` instead of zero controls
    /// (`Mpc::cold_start`, default false; the measured reason is given there).
    pub cold_start_from_corridor: bool,
    /// Warm MPC steps start from the last solve's policy, shifted (`Mpc::track`, default
    /// false; the measured reason is given there).
    pub warm_start_from_policy: bool,
}

impl Default for SolverConfig {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            time_budget_us: 4000,
            tolerance: 1e-4,
            active_set_sweeps: 48,
            carry_active_set: true,
            infeasible_patience: 4,
            stall_patience: 1,
            stop_crossed_on_failed_search: true,
            corridor_edges: true,
            edge_ties: true,
            stop_decrease: 1e-3,
            mu_start: 1e-6,
            mu_grow: 10.0,
            mu_shrink: 0.25,
            min_step: 1.0 / 65536.0,
            retry_min_step: 1.0 / 64.0,
            line_search_start: 0.0,
            line_search_resume: 8.0,
            curvature: true,
            curvature_step: 1.0,
            curvature_after_any_step: false,
            follow_bounds: false,
            interior_point_polish: true,
            phase1_warm: false,
            certify_warm: true,
            cold_retry: false,
            lateral_phase1: false,
            interior_point_mu0: 0.1,
            interior_point_tolerance: 1e-8,
            interior_point_warm_tolerance: 1e-6,
            interior_point_interior: 1e-3,
            interior_point_warm_probing: true,
            cold_start_from_corridor: false,
            warm_start_from_policy: false,
        }
    }
}

/// What the simulator drives as the ego and what the plan must suit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum VehicleModel {
    /// The planner's double integrator itself (the paper's setting).
    #[default]
    PointMass,
    /// A kinematic bicycle following the plan through the tracking law
    /// (`corra_core::vehicle`); the plan's `uy` box defaults to `+-lat_accel_max`.
    Bicycle,
}

/// The car's preset limits (`corra_core::vehicle::CarParams`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum VehiclePreset {
    /// A passenger car (wheelbase 2.7 m).
    #[default]
    FullScale,
    /// The 1:25 robotic cars of the scaled city.
    #[serde(rename = "scale_1_25")]
    Scale1_25,
}

/// The ego vehicle's model (`[vehicle]`): the preset's values, each optionally overridden.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleConfig {
    pub model: VehicleModel,
    pub preset: VehiclePreset,
    /// m
    pub wheelbase: Option<f64>,
    /// rad
    pub steer_max: Option<f64>,
    /// rad/s
    pub steer_rate_max: Option<f64>,
    /// m/s^2 (negative)
    pub accel_min: Option<f64>,
    /// m/s^2
    pub accel_max: Option<f64>,
    /// m/s^2
    pub lat_accel_max: Option<f64>,
    /// With the bicycle, bound the plan's lateral acceleration by `+-lat_accel_max` where
    /// `[ego] uy_min / uy_max` are not set (default false: with the corridor edges the car
    /// follows the unbounded plans with 0 collided runs at a speed deficit within 5 % of
    /// the point mass's, and the box costs 68-86 %; measured in `docs/vehicle.md`).
    pub bound_lateral_acceleration: bool,
}

impl VehicleConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if let Some(v) = self.wheelbase {
            positive("vehicle.wheelbase", v, 20.0)?;
        }
        if let Some(v) = self.steer_max {
            in_range("vehicle.steer_max", v, 1e-3, 1.5)?;
        }
        if let Some(v) = self.steer_rate_max {
            positive("vehicle.steer_rate_max", v, 100.0)?;
        }
        if let Some(v) = self.accel_min {
            in_range("vehicle.accel_min", v, -20.0, -1e-3)?;
        }
        if let Some(v) = self.accel_max {
            in_range("vehicle.accel_max", v, 1e-3, 20.0)?;
        }
        if let Some(v) = self.lat_accel_max {
            positive("vehicle.lat_accel_max", v, 50.0)?;
        }
        Ok(())
    }
}

/// The controller daemon's loop and safety limits.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// Loop period, us (default 10 000 = 100 Hz).
    pub period_us: u64,
    /// A traffic frame older than this is stale: minimum-risk manoeuvre, ms.
    pub frame_stale_ms: u64,
    /// Lambda advice whose heartbeat is older than this is stale: rules lambda, ms.
    pub advice_stale_ms: u64,
    /// Deceleration of the minimum-risk manoeuvre, m/s^2 (positive, at most -ego.ux_min).
    pub minimum_risk_decel: f64,
    /// mlockall(MCL_CURRENT | MCL_FUTURE).
    pub lock_memory: bool,
    /// SCHED_FIFO priority of the loop thread, 1..=99; 0 = normal scheduler.
    pub realtime_priority: u32,
    /// CPUs the loop thread is pinned to; empty = no pinning.
    pub cpu_affinity: Vec<usize>,
    /// Refuse to start when memory locking or real-time scheduling fails.
    pub require_realtime: bool,
    /// Health record rate, Hz.
    pub health_rate_hz: f64,
    /// Flight recording file (fixed-size records); empty = off.
    pub recorder_path: String,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            period_us: 10_000,
            frame_stale_ms: 50,
            advice_stale_ms: 1000,
            minimum_risk_decel: 3.0,
            lock_memory: true,
            realtime_priority: 0,
            cpu_affinity: Vec::new(),
            require_realtime: false,
            health_rate_hz: 10.0,
            recorder_path: String::new(),
        }
    }
}

/// Where the iceoryx2 services live.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IpcConfig {
    /// File prefix of all shared-memory objects.
    pub prefix: String,
    /// iceoryx2 root path (under /run on a vehicle: /tmp is aged by systemd-tmpfiles).
    pub root_path: String,
}

impl IpcConfig {
    /// Whether this host can use `root_path`: it is created if missing (as iceoryx2 would)
    /// and a file is created in it and removed again. A check of the host, not of the
    /// file: daemons call it at start-up, after [`Config::load`] (iceoryx2 itself reports
    /// an unusable root path only as an `InternalError` that names neither the path nor
    /// the key). Trying is the only reliable test: `access(2)` says yes to root for a
    /// read-only file system or `/proc`.
    pub fn check_root_path(&self) -> Result<(), ConfigError> {
        let root = Path::new(&self.root_path);
        let refuse = |why: String| {
            invalid(
                "ipc.root_path",
                format!("{:?}", self.root_path),
                &format!("a directory this user can create and write ({why})"),
            )
        };
        // The deepest existing ancestor names the culprit when creation fails.
        let mut existing = root;
        while !existing.exists() {
            match existing.parent() {
                Some(p) => existing = p,
                None => break,
            }
        }
        if !existing.is_dir() {
            return Err(refuse(format!("{} is not a directory", existing.display())));
        }
        std::fs::create_dir_all(root).map_err(|e| {
            refuse(format!(
                "cannot create {} in {}: {e}",
                root.display(),
                existing.display()
            ))
        })?;
        let probe = root.join(format!(".corra-write-check-{}", std::process::id()));
        std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&probe)
            .map_err(|e| refuse(format!("{} is not writable: {e}", root.display())))?;
        let _ = std::fs::remove_file(&probe);
        Ok(())
    }
}

impl Default for IpcConfig {
    fn default() -> Self {
        Self {
            prefix: "corra_".to_string(),
            root_path: "/tmp/iceoryx2/".to_string(),
        }
    }
}

impl Config {
    /// Reads, parses and validates a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and validates config text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every value against its allowed range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let r = &self.road;
        int_range("road.n_lanes", r.n_lanes as u64, 1, 8)?;
        positive("road.lane_width", r.lane_width, 20.0)?;
        positive("road.speed_limit", r.speed_limit, 100.0)?;

        let e = &self.ego;
        positive("ego.length", e.length, 30.0)?;
        positive("ego.width", e.width, 5.0)?;
        in_range("ego.ux_min", e.ux_min, -20.0, -1e-3)?;
        in_range("ego.ux_max", e.ux_max, 1e-3, 20.0)?;
        if let Some(v) = e.uy_min {
            in_range("ego.uy_min", v, -50.0, -1e-3)?;
        }
        if let Some(v) = e.uy_max {
            in_range("ego.uy_max", v, 1e-3, 50.0)?;
        }
        positive("ego.desired_speed", e.desired_speed, r.speed_limit)?;
        in_range(
            "ego.desired_lateral_speed",
            e.desired_lateral_speed,
            -10.0,
            10.0,
        )?;

        positive("obstacles.length", self.obstacles.length, 30.0)?;
        positive("obstacles.width", self.obstacles.width, 5.0)?;

        let c = &self.cost;
        in_range("cost.w_ux", c.w_ux, 1e-9, 1e6)?;
        in_range("cost.w_uy", c.w_uy, 1e-9, 1e6)?;
        in_range("cost.w_vx", c.w_vx, 0.0, 1e6)?;
        in_range("cost.w_vy", c.w_vy, 0.0, 1e6)?;
        in_range("cost.w_terminal_vx", c.w_terminal_vx, 0.0, 1e6)?;
        in_range("cost.w_terminal_vy", c.w_terminal_vy, 0.0, 1e6)?;

        in_range("horizon.step", self.horizon.step, 0.01, 1.0)?;
        int_range(
            "horizon.steps",
            self.horizon.steps as u64,
            2,
            MAX_HORIZON as u64,
        )?;

        let k = &self.corridor;
        positive("corridor.slope", k.slope, 1000.0)?;
        in_range("corridor.d_rear", k.d_rear, 0.0, 1000.0)?;
        in_range("corridor.d_front", k.d_front, 0.0, 1000.0)?;
        in_range("corridor.edge_gap", k.edge_gap, 0.0, 10.0)?;
        in_range("corridor.lateral_gap", k.lateral_gap, 0.0, 10.0)?;
        let road_width = r.n_lanes as f64 * r.lane_width;
        let edge = self.edge_margin();
        if 2.0 * edge >= road_width {
            return Err(invalid(
                "corridor.edge_gap",
                k.edge_gap,
                &format!(
                    "a gap that leaves a corridor: 2 * (ego.width/2 + edge_gap) = {:.3} must be below the road width {road_width:.3}",
                    2.0 * edge
                ),
            ));
        }

        let s = &self.solver;
        int_range("solver.max_iterations", s.max_iterations as u64, 1, 1000)?;
        int_range("solver.time_budget_us", s.time_budget_us, 10, 10_000_000)?;
        in_range("solver.tolerance", s.tolerance, 1e-12, 1.0)?;
        int_range(
            "solver.active_set_sweeps",
            s.active_set_sweeps as u64,
            0,
            1000,
        )?;
        int_range(
            "solver.infeasible_patience",
            s.infeasible_patience as u64,
            1,
            1000,
        )?;
        int_range("solver.stall_patience", s.stall_patience as u64, 0, 1000)?;
        in_range("solver.stop_decrease", s.stop_decrease, 0.0, 1.0)?;
        // The regularisation must grow after a failure and shrink after a success; the
        // line-search floors are steps in (0, 1]; the factors on the last accepted step
        // are 0 (off) or positive.
        in_range("solver.mu_start", s.mu_start, 1e-12, 1e3)?;
        in_range("solver.mu_grow", s.mu_grow, 1.01, 1e6)?;
        in_range("solver.mu_shrink", s.mu_shrink, 0.0, 0.99)?;
        in_range("solver.min_step", s.min_step, 1e-12, 1.0)?;
        in_range("solver.retry_min_step", s.retry_min_step, 1e-12, 1.0)?;
        in_range("solver.line_search_start", s.line_search_start, 0.0, 1e3)?;
        in_range("solver.line_search_resume", s.line_search_resume, 0.0, 1e3)?;
        in_range("solver.curvature_step", s.curvature_step, 0.0, 1e6)?;
        // The barrier starts above the tolerance it ends at; the start lies strictly
        // inside each bound, at most half its width in.
        in_range(
            "solver.interior_point_tolerance",
            s.interior_point_tolerance,
            1e-14,
            1e-2,
        )?;
        in_range(
            "solver.interior_point_warm_tolerance",
            s.interior_point_warm_tolerance,
            1e-14,
            1e-2,
        )?;
        in_range(
            "solver.interior_point_mu0",
            s.interior_point_mu0,
            s.interior_point_tolerance
                .max(s.interior_point_warm_tolerance),
            1e3,
        )?;
        in_range(
            "solver.interior_point_interior",
            s.interior_point_interior,
            1e-12,
            0.5,
        )?;

        let ct = &self.controller;
        int_range("controller.period_us", ct.period_us, 100, 1_000_000)?;
        int_range("controller.frame_stale_ms", ct.frame_stale_ms, 1, 10_000)?;
        int_range("controller.advice_stale_ms", ct.advice_stale_ms, 1, 600_000)?;
        in_range(
            "controller.minimum_risk_decel",
            ct.minimum_risk_decel,
            0.01,
            -e.ux_min,
        )?;
        int_range(
            "controller.realtime_priority",
            ct.realtime_priority as u64,
            0,
            99,
        )?;
        for (i, &cpu) in ct.cpu_affinity.iter().enumerate() {
            int_range(
                &format!("controller.cpu_affinity[{i}]"),
                cpu as u64,
                0,
                1023,
            )?;
        }
        positive("controller.health_rate_hz", ct.health_rate_hz, 1000.0)?;

        if self.ipc.prefix.is_empty()
            || !self
                .ipc
                .prefix
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.')
        {
            return Err(invalid(
                "ipc.prefix",
                format!("{:?}", self.ipc.prefix),
                "a non-empty file name of ASCII letters, digits, '_', '-', '.'",
            ));
        }
        if !self.ipc.root_path.starts_with('/') {
            return Err(invalid(
                "ipc.root_path",
                format!("{:?}", self.ipc.root_path),
                "an absolute path",
            ));
        }
        // iceoryx2 0.10 builds paths of the root path, the prefix and up to 131 bytes of
        // its own, at most 255 bytes: it panics when a connection's path is longer.
        let limit = shm_types::path_limits::MAX_ROOT_AND_PREFIX_LEN;
        let root_len = shm_types::path_limits::root_path_len(&self.ipc.root_path);
        let why = format!(
            "iceoryx2 0.10's paths are at most {} bytes and a connection's path adds {} bytes to the root path and the prefix, so both together are at most {limit} bytes",
            shm_types::path_limits::MAX_PATH_LEN,
            shm_types::path_limits::MAX_PATH_LEN - limit
        );
        if root_len >= limit {
            return Err(invalid(
                "ipc.root_path",
                format!("{:?} ({root_len} bytes)", self.ipc.root_path),
                &format!("a root path of fewer than {limit} bytes ({why})"),
            ));
        }
        if root_len + self.ipc.prefix.len() > limit {
            return Err(invalid(
                "ipc.prefix",
                format!("{:?} ({} bytes)", self.ipc.prefix, self.ipc.prefix.len()),
                &format!(
                    "at most {} bytes with ipc.root_path {:?} ({root_len} bytes; {why})",
                    limit - root_len,
                    self.ipc.root_path
                ),
            ));
        }

        self.vicon.validate()?;
        self.llm.validate()?;
        self.output.validate()?;
        self.vehicle.validate()?;
        Ok(())
    }

    /// Road width r_w = n_lanes * l_w.
    pub fn road_width(&self) -> f64 {
        self.road.n_lanes as f64 * self.road.lane_width
    }

    /// Edge margin e between the ego's centre and the road edge.
    pub fn edge_margin(&self) -> f64 {
        match self.corridor.preset {
            ClearancePreset::Footprint => self.ego.width / 2.0 + self.corridor.edge_gap,
            ClearancePreset::Paper => self.road.lane_width / 2.0,
        }
    }

    /// Lateral clearance c between the ego's centre and an obstacle's centre.
    pub fn lateral_clearance(&self) -> f64 {
        match self.corridor.preset {
            ClearancePreset::Footprint => {
                (self.ego.width + self.obstacles.width) / 2.0 + self.corridor.lateral_gap
            }
            ClearancePreset::Paper => self.road.lane_width,
        }
    }
}

/// Most obstacles a configuration may name (the shared-memory capacity).
pub const MAX_CONFIG_OBSTACLES: usize = MAX_OBSTACLES;

#[cfg(test)]
mod tests;
