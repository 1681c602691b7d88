//! Lambda (+1 pass below / -1 pass above, per obstacle): the paper's static rules, the
//! efficiency check for more than two lanes, and the feasibility check of a vector.
//!
//! SKELETON: signatures fixed for the other crates; the bodies are being written (issue 8).

use crate::problem::{Obstacle, Params, State};

/// Why a lambda vector is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LambdaIssue {
    /// `lambdas.len() != obstacles.len()`.
    WrongLength,
    /// Value at this index is neither +1 nor -1.
    InvalidValue { index: usize },
    /// The corridor's bounds cross at this stage (lower > upper) because of this obstacle.
    Infeasible { stage: usize, obstacle_id: u32 },
    /// The corridor would force the ego through this obstacle's footprint.
    ThroughObstacle { obstacle_id: u32 },
}

/// The static rule: `+1` if `y_i >= r_w / 2`, else `-1`, written into `out[i]`.
pub fn static_rule(p: &Params, obstacles: &[Obstacle], out: &mut [i8]) {
    let _ = (p, obstacles, out);
    todo!("issue 8")
}

/// The rules' decision: the static rule, then (more than two lanes) the efficiency check
/// over the undecided middle-lane obstacles. Writes `out[i]` for `obstacles[i]`.
pub fn rules_lambda(p: &Params, ego: &State, obstacles: &[Obstacle], out: &mut [i8]) {
    let _ = (p, ego, obstacles, out);
    todo!("issue 8")
}

/// Checks a lambda vector from the ego's current state: values, length, feasibility of the
/// corridor over the horizon, and that it never forces the ego through an obstacle.
pub fn check_lambda(
    p: &Params,
    ego: &State,
    obstacles: &[Obstacle],
    lambdas: &[i8],
) -> Result<(), LambdaIssue> {
    let _ = (p, ego, obstacles, lambdas);
    todo!("issue 8")
}
