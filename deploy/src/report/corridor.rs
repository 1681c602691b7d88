//! The sigmoid corridor boundaries of `docs/ocp.md`, evaluated for plotting: the
//! upper boundary y~l(x) and lower boundary y~r(x) at the obstacles' recorded positions
//! (stage 0 of the horizon) and the lambdas the controller used. Written from the
//! contract's formulas, independently of the controller's implementation, so that the
//! plot also checks what the controller was given.

use controller::Params;

/// One obstacle as the corridor sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorridorObstacle {
    pub x: f64,
    pub y: f64,
    /// +1: the ego passes below (right of) it; -1: above (left of) it.
    pub lambda: i32,
}

fn sig(z: f64) -> f64 {
    // 1 / (1 + e^-z) without overflow for large |z|.
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

/// The pulse p(x) of an obstacle at `xo`: ~1 beside it, ~0 far from it.
pub fn pulse(p: &Params, xo: f64, x: f64) -> f64 {
    let swp1 = xo - p.d_rear;
    let swp2 = xo + p.d_front;
    sig(p.slope * (x - swp1)) - sig(p.slope * (x - swp2))
}

/// (lower y~r(x), upper y~l(x)) at longitudinal position `x`.
pub fn boundaries(p: &Params, obstacles: &[CorridorObstacle], x: f64) -> (f64, f64) {
    let (y_lo, y_hi) = (p.y_lo(), p.y_hi());
    let c = p.clearance;
    let mut upper = y_hi;
    let mut lower = y_lo;
    for o in obstacles {
        let pv = pulse(p, o.x, x);
        if o.lambda > 0 {
            upper = upper.min(y_hi - (y_hi - (o.y - c)) * pv);
        } else if o.lambda < 0 {
            lower = lower.max(y_lo + ((o.y + c) - y_lo) * pv);
        }
    }
    (lower, upper)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn far_from_obstacles_the_corridor_is_the_road_minus_margins() {
        let p = Params::default();
        let obs = [CorridorObstacle {
            x: 100.0,
            y: 6.0,
            lambda: 1,
        }];
        let (lo, hi) = boundaries(&p, &obs, -100.0);
        assert!((lo - p.y_lo()).abs() < 1e-12);
        assert!((hi - p.y_hi()).abs() < 1e-9);
    }

    #[test]
    fn beside_an_obstacle_the_boundary_is_its_lateral_position_minus_clearance() {
        // Full scale: e = 1.0, c = 2.3, y_hi = 11. Beside the obstacle (x = xo) the pulse
        // is sig(10) - sig(-10) = 0.999909, so y~l = 11 - (11 - 3.7) * 0.999909.
        let p = Params::default();
        let obs = [CorridorObstacle {
            x: 50.0,
            y: 6.0,
            lambda: 1,
        }];
        let (lo, hi) = boundaries(&p, &obs, 50.0);
        let pv = 1.0 / (1.0 + (-10.0f64).exp()) - 1.0 / (1.0 + 10.0f64.exp());
        assert!((hi - (11.0 - 7.3 * pv)).abs() < 1e-12);
        assert!((lo - 1.0).abs() < 1e-12);
        // lambda = -1 pushes the lower boundary up to y + c.
        let obs = [CorridorObstacle {
            x: 50.0,
            y: 6.0,
            lambda: -1,
        }];
        let (lo, hi) = boundaries(&p, &obs, 50.0);
        assert!((lo - (1.0 + 7.3 * pv)).abs() < 1e-12);
        assert!((hi - 11.0).abs() < 1e-12);
    }

    #[test]
    fn switch_points_are_at_half_amplitude() {
        // At x = xo - d_rear the pulse is sig(0) - sig(-20) = 0.5 - 2e-9.
        let p = Params::default();
        let v = pulse(&p, 50.0, 40.0);
        assert!((v - (0.5 - 1.0 / (1.0 + 20.0f64.exp()))).abs() < 1e-15);
        assert!(pulse(&p, 50.0, 1e6).abs() < 1e-12 && pulse(&p, 50.0, -1e6).abs() < 1e-12);
    }

    #[test]
    fn the_tightest_obstacle_defines_each_boundary() {
        let p = Params::default();
        let obs = [
            CorridorObstacle {
                x: 50.0,
                y: 10.0,
                lambda: 1,
            },
            CorridorObstacle {
                x: 50.0,
                y: 6.0,
                lambda: 1,
            },
            CorridorObstacle {
                x: 50.0,
                y: 2.0,
                lambda: -1,
            },
        ];
        let (lo, hi) = boundaries(&p, &obs, 50.0);
        let (_, hi6) = boundaries(&p, &obs[1..2], 50.0);
        let (lo2, _) = boundaries(&p, &obs[2..3], 50.0);
        assert_eq!(hi, hi6);
        assert_eq!(lo, lo2);
    }
}

#[cfg(test)]
mod cross_check {
    use super::*;
    use controller::Obstacle;
    use controller::corridor::Corridor;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// The plot's boundaries equal the controller's at stage 0 (two independent
        /// implementations of the same contract formulas).
        #[test]
        fn plot_boundaries_match_the_controllers_corridor(
            obs in proptest::collection::vec((0.0..200.0f64, 0.5..11.5f64, any::<bool>()), 0..6),
            x in -20.0..220.0f64,
        ) {
            let p = Params::default();
            let mine: Vec<CorridorObstacle> = obs
                .iter()
                .map(|&(x, y, up)| CorridorObstacle { x, y, lambda: if up { 1 } else { -1 } })
                .collect();
            let theirs: Vec<Obstacle> = obs
                .iter()
                .enumerate()
                .map(|(i, &(x, y, _))| Obstacle { id: i as u32 + 1, x, y, vx: 0.0, vy: 0.0, ax: 0.0 })
                .collect();
            let lambdas: Vec<i8> = obs.iter().map(|o| if o.2 { 1 } else { -1 }).collect();
            let mut c = Corridor::new(&p);
            c.build(&p, &theirs, &lambdas);
            let l = c.lateral(0, x);
            let (lo, hi) = boundaries(&p, &mine, x);
            prop_assert!((l.lower - lo).abs() < 1e-9, "lower {} vs {}", l.lower, lo);
            prop_assert!((l.upper - hi).abs() < 1e-9, "upper {} vs {}", l.upper, hi);
        }
    }
}
