//! The problem parameters of `docs/ocp.md`. [`Params::default`] holds the contract's
//! full-scale values; with the `config` feature, [`Params::from_config`] derives them from
//! the configuration file (a test in the controller crate checks that the two agree on the
//! file's defaults).

use crate::solver::SolverSettings;

/// Obstacle motion prediction over the horizon (config `corridor.prediction`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PredictionModel {
    #[default]
    ConstantVelocity,
    /// Constant acceleration with the speed clipped at 0.
    ConstantAcceleration,
}

/// Everything the corridor, the lambda rules and the solver need, as plain numbers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Params {
    /// Step T, s.
    pub dt: f64,
    /// Horizon steps N (<= shm_types::MAX_HORIZON).
    pub n: usize,
    pub w_ux: f64,
    pub w_uy: f64,
    pub w_vx: f64,
    pub w_vy: f64,
    pub w_terminal_vx: f64,
    pub w_terminal_vy: f64,
    /// Desired speeds vdx, vdy.
    pub vdx: f64,
    pub vdy: f64,
    pub ux_min: f64,
    pub ux_max: f64,
    /// Physical lateral limits; -inf / +inf when off.
    pub uy_min: f64,
    pub uy_max: f64,
    pub n_lanes: u32,
    pub lane_width: f64,
    /// r_w = n_lanes * lane_width.
    pub road_width: f64,
    /// Edge margin e: y_lo = e, y_hi = r_w - e.
    pub edge_margin: f64,
    /// Lateral clearance c between the ego's and an obstacle's centres.
    pub clearance: f64,
    /// Sigmoid slope slp, 1/m.
    pub slope: f64,
    pub d_rear: f64,
    pub d_front: f64,
    pub prediction: PredictionModel,
    /// Footprints, for collision checks.
    pub ego_length: f64,
    pub ego_width: f64,
    pub obstacle_length: f64,
    pub obstacle_width: f64,
    pub max_iterations: u32,
    pub tolerance: f64,
    pub time_budget_ns: u64,
    /// The solvers' tunables from `[solver]` ([`SolverSettings::from_config`] with the
    /// `config` feature),
    /// given to the solvers by [`crate::mpc::Mpc::new`].
    pub solver: SolverSettings,
    /// `solver.interior_point_polish`, `solver.phase1_warm`,
    /// `solver.cold_start_from_corridor` and `solver.warm_start_from_policy`, applied by
    /// [`crate::mpc::Mpc::new`].
    pub interior_point_polish: bool,
    pub phase1_warm: bool,
    /// `solver.certify_warm`, applied by [`crate::mpc::Mpc::new`].
    pub certify_warm: bool,
    /// `solver.cold_retry`, applied by [`crate::mpc::Mpc::new`].
    pub cold_retry: bool,
    /// `solver.lateral_phase1`, applied by [`crate::mpc::Mpc::new`].
    pub lateral_phase1: bool,
    pub cold_start_from_corridor: bool,
    pub warm_start_from_policy: bool,
}

impl Params {
    /// Lower lateral limit with no obstacle, y_lo = e.
    pub fn y_lo(&self) -> f64 {
        self.edge_margin
    }

    /// Upper lateral limit with no obstacle, y_hi = r_w - e.
    pub fn y_hi(&self) -> f64 {
        self.road_width - self.edge_margin
    }

    /// Centre of lane j (0 = rightmost).
    pub fn lane_centre(&self, j: u32) -> f64 {
        (j as f64 + 0.5) * self.lane_width
    }

    /// Half the sums of the ego's and an obstacle's lengths and widths: the centre
    /// distances (longitudinal, lateral) below which their footprints overlap.
    pub fn contact_half_extents(&self) -> (f64, f64) {
        (
            (self.ego_length + self.obstacle_length) / 2.0,
            (self.ego_width + self.obstacle_width) / 2.0,
        )
    }
}

impl Default for Params {
    /// The full-scale defaults of the contract (`docs/ocp.md`; `configs/full_scale.toml`):
    /// 3 lanes of 4 m, a 4.5 x 1.8 m ego and obstacles, ux in [-5, 3] m/s^2, vdx 25 m/s,
    /// N = 48 steps of 0.25 s, e = 0.9 + 0.1 m and c = 1.8 + 0.5 m.
    fn default() -> Self {
        let (n_lanes, lane_width, ego_width, obstacle_width) = (3, 4.0, 1.8, 1.8);
        Self {
            dt: 0.25,
            n: 48,
            w_ux: 1.0,
            w_uy: 1.0,
            w_vx: 0.5,
            w_vy: 1.0,
            w_terminal_vx: 0.0,
            w_terminal_vy: 0.0,
            vdx: 25.0,
            vdy: 0.0,
            ux_min: -5.0,
            ux_max: 3.0,
            uy_min: f64::NEG_INFINITY,
            uy_max: f64::INFINITY,
            n_lanes,
            lane_width,
            road_width: n_lanes as f64 * lane_width,
            edge_margin: ego_width / 2.0 + 0.1,
            clearance: (ego_width + obstacle_width) / 2.0 + 0.5,
            slope: 1.0,
            d_rear: 10.0,
            d_front: 10.0,
            prediction: PredictionModel::ConstantVelocity,
            ego_length: 4.5,
            ego_width,
            obstacle_length: 4.5,
            obstacle_width,
            max_iterations: 50,
            tolerance: 1e-4,
            time_budget_ns: 4_000_000,
            solver: SolverSettings::default(),
            interior_point_polish: true,
            phase1_warm: false,
            certify_warm: true,
            cold_retry: false,
            lateral_phase1: false,
            cold_start_from_corridor: false,
            warm_start_from_policy: false,
        }
    }
}

#[cfg(feature = "config")]
mod from_config {
    use super::{Params, PredictionModel, SolverSettings};
    use corra_config::{Config, SolverConfig};

    impl Params {
        /// The parameters of configuration `c` (its validation is the caller's: `Config::load`
        /// validates).
        pub fn from_config(c: &Config) -> Self {
            Self {
                dt: c.horizon.step,
                n: c.horizon.steps as usize,
                w_ux: c.cost.w_ux,
                w_uy: c.cost.w_uy,
                w_vx: c.cost.w_vx,
                w_vy: c.cost.w_vy,
                w_terminal_vx: c.cost.w_terminal_vx,
                w_terminal_vy: c.cost.w_terminal_vy,
                vdx: c.ego.desired_speed,
                vdy: c.ego.desired_lateral_speed,
                ux_min: c.ego.ux_min,
                ux_max: c.ego.ux_max,
                uy_min: crate::vehicle::CarParams::uy_box(c).0,
                uy_max: crate::vehicle::CarParams::uy_box(c).1,
                n_lanes: c.road.n_lanes,
                lane_width: c.road.lane_width,
                road_width: c.road_width(),
                edge_margin: c.edge_margin(),
                clearance: c.lateral_clearance(),
                slope: c.corridor.slope,
                d_rear: c.corridor.d_rear,
                d_front: c.corridor.d_front,
                prediction: match c.corridor.prediction {
                    corra_config::PredictionModel::ConstantVelocity => {
                        PredictionModel::ConstantVelocity
                    }
                    corra_config::PredictionModel::ConstantAcceleration => {
                        PredictionModel::ConstantAcceleration
                    }
                },
                ego_length: c.ego.length,
                ego_width: c.ego.width,
                obstacle_length: c.obstacles.length,
                obstacle_width: c.obstacles.width,
                max_iterations: c.solver.max_iterations,
                tolerance: c.solver.tolerance,
                time_budget_ns: c.solver.time_budget_us.saturating_mul(1000),
                solver: SolverSettings::from_config(&c.solver),
                interior_point_polish: c.solver.interior_point_polish,
                phase1_warm: c.solver.phase1_warm,
                certify_warm: c.solver.certify_warm,
                cold_retry: c.solver.cold_retry,
                lateral_phase1: c.solver.lateral_phase1,
                cold_start_from_corridor: c.solver.cold_start_from_corridor,
                warm_start_from_policy: c.solver.warm_start_from_policy,
            }
        }
    }

    impl SolverSettings {
        /// The solver's settings: the defaults with the tunables of `[solver]`.
        pub fn from_config(c: &SolverConfig) -> Self {
            Self {
                pin_sweeps: c.active_set_sweeps,
                pin_carry: c.carry_active_set,
                infeasible_patience: c.infeasible_patience,
                stall_patience: c.stall_patience,
                infeasible_on_fail: c.stop_crossed_on_failed_search,
                corridor_edges: c.corridor_edges,
                edge_ties: c.edge_ties,
                stop_decrease: c.stop_decrease,
                mu_start: c.mu_start,
                mu_grow: c.mu_grow,
                mu_shrink: c.mu_shrink,
                min_step: c.min_step,
                retry_min_step: c.retry_min_step,
                ls_start: c.line_search_start,
                ls_resume: c.line_search_resume,
                curvature: c.curvature,
                curvature_step: c.curvature_step,
                curvature_any_alpha: c.curvature_after_any_step,
                follow_bounds: c.follow_bounds,
                polish_warm_tol: c.interior_point_warm_tolerance,
                polish_warm_probing: c.interior_point_warm_probing,
                ip: crate::solver::IpSettings {
                    mu0: c.interior_point_mu0,
                    tol: c.interior_point_tolerance,
                    interior: c.interior_point_interior,
                    ..crate::solver::IpSettings::default()
                },
                ..Self::default()
            }
        }
    }
}

/// Ego state [x, y, vx, vy] in the road frame.
pub type State = [f64; 4];

/// Control [ux, uy].
pub type Control = [f64; 2];

/// An obstacle as the algorithm sees it: measured state now, keyed by a stable id.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Obstacle {
    pub id: u32,
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    /// Longitudinal acceleration estimate (used by the constant-acceleration prediction).
    pub ax: f64,
}

impl From<&shm_types::ObjectState> for Obstacle {
    /// The object as measured (no prediction to another time, fields copied as they are).
    fn from(o: &shm_types::ObjectState) -> Self {
        Self {
            id: o.id,
            x: o.x,
            y: o.y,
            vx: o.vx,
            vy: o.vy,
            ax: o.ax,
        }
    }
}
