//! Rectangular footprints in the road frame: overlap (separating axis test) and the
//! minimum distance between two rectangles, for the demo's collision and gap figures.

/// A rectangle: centre, heading (rad, 0 = along the road), length along the heading and
/// width across it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
}

type P = [f64; 2];

impl Rect {
    /// The four corners, counter-clockwise.
    pub fn corners(&self) -> [P; 4] {
        let (s, c) = self.yaw.sin_cos();
        let (hl, hw) = (self.length / 2.0, self.width / 2.0);
        let pt = |a: f64, b: f64| [self.x + a * c - b * s, self.y + a * s + b * c];
        [pt(hl, hw), pt(-hl, hw), pt(-hl, -hw), pt(hl, -hw)]
    }
}

fn sub(a: P, b: P) -> P {
    [a[0] - b[0], a[1] - b[1]]
}

fn dot(a: P, b: P) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// True when the two rectangles overlap (touching counts as overlap).
pub fn overlap(a: &Rect, b: &Rect) -> bool {
    let (ca, cb) = (a.corners(), b.corners());
    // The candidate separating axes are the edge normals of both rectangles: two each.
    for r in [a, b] {
        let (s, c) = r.yaw.sin_cos();
        for axis in [[c, s], [-s, c]] {
            let proj = |pts: &[P; 4]| {
                pts.iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                        let d = dot(*p, axis);
                        (lo.min(d), hi.max(d))
                    })
            };
            let (alo, ahi) = proj(&ca);
            let (blo, bhi) = proj(&cb);
            if ahi < blo || bhi < alo {
                return false;
            }
        }
    }
    true
}

fn point_segment_distance(p: P, a: P, b: P) -> f64 {
    let ab = sub(b, a);
    let len2 = dot(ab, ab);
    let t = if len2 > 0.0 {
        (dot(sub(p, a), ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let q = [a[0] + t * ab[0], a[1] + t * ab[1]];
    let d = sub(p, q);
    dot(d, d).sqrt()
}

/// The smallest distance between the two rectangles' outlines; 0 when they overlap.
pub fn distance(a: &Rect, b: &Rect) -> f64 {
    if overlap(a, b) {
        return 0.0;
    }
    // For disjoint convex polygons the closest pair involves a vertex of one and an edge
    // of the other.
    let (ca, cb) = (a.corners(), b.corners());
    let mut best = f64::INFINITY;
    for (pts, other) in [(&ca, &cb), (&cb, &ca)] {
        for p in pts.iter() {
            for i in 0..4 {
                let (e0, e1) = (other[i], other[(i + 1) % 4]);
                best = best.min(point_segment_distance(*p, e0, e1));
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn r(x: f64, y: f64, yaw: f64) -> Rect {
        Rect {
            x,
            y,
            yaw,
            length: 4.0,
            width: 2.0,
        }
    }

    #[test]
    fn aligned_rectangles_known_gaps() {
        // Side by side: centres 3 m apart laterally, widths 2: gap 1 m.
        assert!((distance(&r(0.0, 0.0, 0.0), &r(0.0, 3.0, 0.0)) - 1.0).abs() < 1e-12);
        // Nose to tail: centres 10 m apart, lengths 4: gap 6 m.
        assert!((distance(&r(0.0, 0.0, 0.0), &r(10.0, 0.0, 0.0)) - 6.0).abs() < 1e-12);
        // Diagonal: corner (2, 1) to corner (5, 5): 5 m.
        assert!((distance(&r(0.0, 0.0, 0.0), &r(7.0, 6.0, 0.0)) - 5.0).abs() < 1e-12);
        assert!(overlap(&r(0.0, 0.0, 0.0), &r(3.9, 1.9, 0.0)));
        assert!(!overlap(&r(0.0, 0.0, 0.0), &r(4.1, 0.0, 0.0)));
    }

    #[test]
    fn rotation_matters() {
        // A rectangle turned by 90 degrees is 2 long and 4 wide: at 3.5 m ahead they
        // overlap only when turned... the aligned one reaches x = 2 + 2 = 4 > 3.5.
        assert!(overlap(&r(0.0, 0.0, 0.0), &r(3.5, 0.0, 0.0)));
        // Turned: reaches only x = 3.5 - 1 = 2.5 > 2: apart by 0.5 m.
        let d = distance(&r(0.0, 0.0, 0.0), &r(3.5, 0.0, std::f64::consts::FRAC_PI_2));
        assert!((d - 0.5).abs() < 1e-9, "{d}");
        // 45 degrees: the corner of the turned one reaches 3.5 - sqrt(5) cos(atan(2)-pi/4)...
        // checked against a brute-force sampling of both outlines below instead.
    }

    fn sampled_distance(a: &Rect, b: &Rect) -> f64 {
        let outline = |r: &Rect| {
            let c = r.corners();
            let mut v = Vec::new();
            for i in 0..4 {
                let (p, q) = (c[i], c[(i + 1) % 4]);
                for k in 0..=400 {
                    let t = k as f64 / 400.0;
                    v.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
                }
            }
            v
        };
        let (oa, ob) = (outline(a), outline(b));
        let mut best = f64::INFINITY;
        for p in &oa {
            for q in &ob {
                best = best.min(((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt());
            }
        }
        best
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn distance_matches_sampled_outlines(
            x in -12.0..12.0f64, y in -8.0..8.0f64, yaw in -3.2..3.2f64, yaw0 in -0.5..0.5f64
        ) {
            let a = r(0.0, 0.0, yaw0);
            let b = r(x, y, yaw);
            let d = distance(&a, &b);
            if overlap(&a, &b) {
                prop_assert_eq!(d, 0.0);
                // Overlap means some point of b lies in a or the outlines cross: the sampled
                // outline distance is then (near) zero or one contains the other's centre.
                let s = sampled_distance(&a, &b);
                let inside = |p: [f64; 2], r: &Rect| {
                    let (sn, cs) = r.yaw.sin_cos();
                    let (dx, dy) = (p[0] - r.x, p[1] - r.y);
                    (dx * cs + dy * sn).abs() <= r.length / 2.0 + 1e-9
                        && (-dx * sn + dy * cs).abs() <= r.width / 2.0 + 1e-9
                };
                prop_assert!(s < 0.03 || inside([b.x, b.y], &a) || inside([a.x, a.y], &b));
            } else {
                let s = sampled_distance(&a, &b);
                // Sampling only overestimates, by at most half a sample spacing (0.01 m).
                prop_assert!(d <= s + 1e-9, "exact {} > sampled {}", d, s);
                prop_assert!(s - d < 0.011, "exact {} sampled {}", d, s);
            }
        }
    }
}
