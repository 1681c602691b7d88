//! Feasibility of the corridor over every reachable speed profile (`docs/feasibility.md`).
//!
//! With no `uy` box (the contract's default) the lateral motion is unconstrained, so the
//! problem is feasible exactly when some longitudinal profile `(x_k, vx_k)` reachable under
//! the ux bounds keeps the corridor open, `y~r_k(x_k) <= y~l_k(x_k)`, at every stage
//! `k = 0..N-1`: a lateral path between the boundaries then always exists (see
//! [`crate::mpc::phase1_start`]).
//!
//! The set of reachable `(x, vx)` at stage `k` whose history kept the corridor open is
//! computed forward as a union of convex polygons ("pieces"):
//! - one step maps a piece `P` to `{(x + v T + u T^2/2, v + u T) : (x, v) in P,
//!   u in [ux_min, ux_max]}` (a shear and a Minkowski sum with a segment, both exact) cut
//!   by `v' >= 0` (which is exactly `u >= -v/T`) and by `v' >= -ux_max T` (the ux bounds of
//!   the next stage do not cross);
//! - each image is cut by the open intervals ("strips") of the next stage's corridor,
//!   every strip giving its own piece.
//!
//! The strips are an outer approximation of `{x : width_k(x) >= 0}`: an x interval is taken
//! as closed only when the width's Lipschitz bound proves it negative throughout
//! ([`Corridor::closing_regions`], bisection down to [`RESOLUTION`] / slope). Every other
//! approximation is outward too: a piece with more than [`KEEP_VERTS`] vertices loses one
//! vertex at a time by extending its neighbouring edges, and more than [`MAX_PIECES`]
//! pieces are merged into convex hulls. So when a stage has no piece left, no reachable
//! profile keeps the corridor open up to that stage: [`Verdict::Infeasible`] is a
//! certificate (up to floating-point rounding).
//!
//! When the last stage has a piece, a profile is extracted backwards (from a point of the
//! piece, the predecessor in the parent piece on the segment of points that reach it) and
//! checked by a forward rollout against the corridor itself: [`Verdict::Feasible`] comes
//! with that profile's ux sequence, verified. An outer approximation that does not yield a
//! verified profile gives [`Verdict::Undecided`] (neither claim is made).
//!
//! Fixed capacity, no heap: [`Feasibility`] holds the pieces of every stage (~270 KB, box
//! it); [`Feasibility::certify`] decides with two stages of pieces on the stack (~14 KB)
//! and extracts nothing.

#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use crate::corridor::Corridor;
use crate::problem::{Params, State};
use shm_types::MAX_HORIZON;

/// Pieces kept per stage; more are merged into convex hulls (outward).
pub const MAX_PIECES: usize = 6;
/// Vertices a piece keeps between stages; more are removed outward.
pub const KEEP_VERTS: usize = 40;
/// Vertex capacity during a stage's operations (a step adds at most 2, each cut 1).
const VCAP: usize = KEEP_VERTS + 8;
/// Strips per stage; more are joined across their narrowest closed gaps (outward).
const MAX_STRIPS: usize = 12;
/// Closing regions per stage (see [`Corridor::closing_regions`]).
const MAX_REGIONS: usize = 24;
/// The smallest cell of the bisection of the corridor's width, in units of 1 / slope (m at
/// slope 1 /m): a cell of this size whose sign the Lipschitz bound cannot decide is taken
/// as open.
pub const RESOLUTION: f64 = 1.0 / 64.0;
/// What [`Feasibility::lateral`] takes for an infinite side of the `uy` box, m/s^2.
const LATERAL_BIG: f64 = 1e4;
/// Parent index of a piece merged from several.
const MERGED: u8 = u8::MAX;

/// What [`Feasibility::decide`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// A verified profile keeps the corridor open at every stage
    /// ([`Feasibility::profile`]).
    Feasible,
    /// No profile reachable under the ux bounds keeps the corridor open up to `stage`:
    /// axis 0 when the ux bounds themselves cross there (the ego moves backwards faster
    /// than `ux_max T`), 1 when the corridor is closed at every reachable x.
    Infeasible { stage: usize, axis: u8 },
    /// The outer approximation is not empty but no profile was verified.
    Undecided,
}

/// A convex polygon in `(x, vx)`, counter-clockwise.
#[derive(Debug, Clone, Copy)]
struct Poly {
    n: usize,
    v: [[f64; 2]; VCAP],
    /// Index of the piece of the previous stage it came from ([`MERGED`]: several).
    parent: u8,
}

impl Poly {
    const EMPTY: Self = Self {
        n: 0,
        v: [[0.0; 2]; VCAP],
        parent: 0,
    };

    fn verts(&self) -> &[[f64; 2]] {
        self.v.get(..self.n).unwrap_or(&[])
    }

    fn push(&mut self, p: [f64; 2]) {
        if let Some(s) = self.v.get_mut(self.n) {
            *s = p;
            self.n += 1;
        }
    }

    fn x_range(&self) -> (f64, f64) {
        self.verts()
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p[0]), b.max(p[0]))
            })
    }
}

#[inline]
fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Removes repeated and collinear vertices (turns below rounding), in place.
fn clean(p: &mut Poly) {
    let n = p.n;
    if n <= 1 {
        return;
    }
    let mut out = Poly::EMPTY;
    out.parent = p.parent;
    let scale = p
        .verts()
        .iter()
        .fold(0.0f64, |m, q| m.max(q[0].abs()).max(q[1].abs()))
        .max(1.0);
    let tol = 1e-13 * scale * scale;
    let src = p.v;
    for &q in src.iter().take(n) {
        loop {
            let m = out.n;
            if m >= 1
                && let Some(&last) = out.v.get(m - 1)
                && (q[0] - last[0]).abs() <= 1e-12 * scale
                && (q[1] - last[1]).abs() <= 1e-12 * scale
            {
                // A repeat: drop q.
                break;
            }
            if m >= 2
                && let (Some(&a), Some(&b)) = (out.v.get(m - 2), out.v.get(m - 1))
                && cross(a, b, q) <= tol
            {
                out.n -= 1;
                continue;
            }
            out.push(q);
            break;
        }
    }
    // Close the loop: the first vertices against the last ones.
    loop {
        let m = out.n;
        if m < 3 {
            break;
        }
        let (Some(&a), Some(&b), Some(&c)) = (out.v.get(m - 2), out.v.get(m - 1), out.v.first())
        else {
            break;
        };
        if cross(a, b, c) <= tol
            || ((b[0] - c[0]).abs() <= 1e-12 * scale && (b[1] - c[1]).abs() <= 1e-12 * scale)
        {
            out.n -= 1;
            continue;
        }
        let (Some(&d), Some(&e)) = (out.v.get(m - 1), out.v.get(1)) else {
            break;
        };
        if cross(d, c, e) <= tol {
            // Drop the first vertex.
            out.v.copy_within(1..m, 0);
            out.n -= 1;
            continue;
        }
        break;
    }
    if out.n == 2
        && let (Some(&a), Some(&b)) = (out.v.first(), out.v.get(1))
        && (a[0] - b[0]).abs() <= 1e-12 * scale
        && (a[1] - b[1]).abs() <= 1e-12 * scale
    {
        out.n = 1;
    }
    *p = out;
}

/// One step of the longitudinal dynamics applied to a piece, for every u in `[lo, hi]`.
fn step_image(p: &Poly, t: f64, lo: f64, hi: f64, out: &mut Poly) {
    let h = 0.5 * t * t;
    out.n = 0;
    let n = p.n;
    // Shear and translate by the lower control.
    let mut sh = [[0.0; 2]; VCAP];
    for (d, s) in sh.iter_mut().zip(p.verts()) {
        *d = [s[0] + s[1] * t + lo * h, s[1] + lo * t];
    }
    let d = [(hi - lo) * h, (hi - lo) * t];
    let sh = sh.get(..n).unwrap_or(&[]);
    if n == 0 {
        return;
    }
    if n == 1 || hi.is_nan() || lo.is_nan() || hi <= lo {
        for &q in sh {
            out.push(q);
        }
        if hi > lo
            && let Some(&q) = sh.first()
        {
            out.push([q[0] + d[0], q[1] + d[1]]);
        }
        clean(out);
        return;
    }
    // Minkowski sum with the segment [0, d]: the chain from the vertex least along
    // perp(d) to the one most along it (counter-clockwise) is moved by d.
    let f = |q: &[f64; 2]| d[0] * q[1] - d[1] * q[0];
    let (mut ilo, mut ihi) = (0usize, 0usize);
    let (mut flo, mut fhi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (i, q) in sh.iter().enumerate() {
        let v = f(q);
        if v < flo {
            flo = v;
            ilo = i;
        }
        if v > fhi {
            fhi = v;
            ihi = i;
        }
    }
    let dd = (d[0] * d[0] + d[1] * d[1]).sqrt();
    let s0 = sh.first().copied().unwrap_or([0.0; 2]);
    let ext = sh.iter().fold(0.0f64, |m, q| {
        m.max((q[0] - s0[0]).abs()).max((q[1] - s0[1]).abs())
    });
    if fhi - flo <= 1e-13 * dd * ext.max(1.0) {
        // A segment along d: from its least point along d to its furthest one plus d.
        let g = |q: &[f64; 2]| d[0] * q[0] + d[1] * q[1];
        let (mut a, mut b) = (s0, s0);
        for q in sh {
            if g(q) < g(&a) {
                a = *q;
            }
            if g(q) > g(&b) {
                b = *q;
            }
        }
        out.push(a);
        out.push([b[0] + d[0], b[1] + d[1]]);
        clean(out);
        return;
    }
    if let Some(&q) = sh.get(ilo) {
        out.push(q);
    }
    let mut i = ilo;
    loop {
        if let Some(&q) = sh.get(i) {
            out.push([q[0] + d[0], q[1] + d[1]]);
        }
        if i == ihi {
            break;
        }
        i = (i + 1) % n;
    }
    let mut i = ihi;
    loop {
        if i == ilo {
            break;
        }
        if let Some(&q) = sh.get(i) {
            out.push(q);
        }
        i = (i + 1) % n;
    }
    clean(out);
}

/// Keeps the part of `p` with `a . q <= c` (Sutherland-Hodgman on a convex polygon).
fn clip(p: &mut Poly, a: [f64; 2], c: f64) {
    let n = p.n;
    if n == 0 {
        return;
    }
    let val = |q: &[f64; 2]| a[0] * q[0] + a[1] * q[1] - c;
    if p.verts().iter().all(|q| val(q) <= 0.0) {
        return;
    }
    if n == 2 {
        // A segment (the start point's image, cut): Sutherland-Hodgman would walk it as
        // cut point, inside end, cut point, and `clean` would take the inside end for a
        // collinear vertex between two equal points and drop it. The outside end moves to
        // the cut point instead.
        let (Some(&s), Some(&e)) = (p.v.first(), p.v.get(1)) else {
            return;
        };
        let (vs, ve) = (val(&s), val(&e));
        if vs > 0.0 && ve > 0.0 {
            p.n = 0;
            return;
        }
        let (inside, outside, vi, vo) = if vs <= 0.0 {
            (s, e, vs, ve)
        } else {
            (e, s, ve, vs)
        };
        let w = vi / (vi - vo);
        let mut q = [
            inside[0] + w * (outside[0] - inside[0]),
            inside[1] + w * (outside[1] - inside[1]),
        ];
        if a[1] == 0.0 && a[0] != 0.0 {
            q[0] = c / a[0];
        } else if a[0] == 0.0 && a[1] != 0.0 {
            q[1] = c / a[1];
        }
        let parent = p.parent;
        *p = Poly::EMPTY;
        p.parent = parent;
        p.push(inside);
        p.push(q);
        clean(p);
        return;
    }
    let mut out = Poly::EMPTY;
    out.parent = p.parent;
    let src = p.v;
    for i in 0..n {
        let (Some(&s), Some(&e)) = (src.get((i + n - 1) % n), src.get(i)) else {
            continue;
        };
        let (vs, ve) = (val(&s), val(&e));
        let cut = |out: &mut Poly| {
            let w = vs / (vs - ve);
            let mut q = [s[0] + w * (e[0] - s[0]), s[1] + w * (e[1] - s[1])];
            // Exactly on the line in the cut coordinate (x or v cuts here).
            if a[1] == 0.0 && a[0] != 0.0 {
                q[0] = c / a[0];
            } else if a[0] == 0.0 && a[1] != 0.0 {
                q[1] = c / a[1];
            }
            out.push(q);
        };
        if ve <= 0.0 {
            if vs > 0.0 {
                cut(&mut out);
            }
            out.push(e);
        } else if vs <= 0.0 {
            cut(&mut out);
        }
    }
    *p = out;
    clean(p);
}

/// Removes vertices outward until at most [`KEEP_VERTS`] are left: the edge whose two
/// ends are replaced by the meeting point of its neighbouring edges with the least added
/// area goes first. Falls back to the bounding box if no edge qualifies.
fn reduce(p: &mut Poly) {
    while p.n > KEEP_VERTS {
        let n = p.n;
        let mut best = (f64::INFINITY, usize::MAX, [0.0; 2]);
        for i in 0..n {
            let g = |j: usize| p.v.get((i + j) % n).copied().unwrap_or([0.0; 2]);
            let (a, b, c, d) = (g(n - 1), g(0), g(1), g(2));
            // Lines a->b and d->c (extended past b and c).
            let e1 = [b[0] - a[0], b[1] - a[1]];
            let e2 = [c[0] - d[0], c[1] - d[1]];
            let den = e1[0] * e2[1] - e1[1] * e2[0];
            // The extensions meet beyond b and c only when the two edges turn by less than
            // a half turn in all: cross(e1, d - c) > 0.
            let turn = e1[0] * (d[1] - c[1]) - e1[1] * (d[0] - c[0]);
            if turn.is_nan() || turn <= 0.0 || den == 0.0 {
                continue;
            }
            let s = ((d[0] - a[0]) * e2[1] - (d[1] - a[1]) * e2[0]) / den;
            if s.is_nan() || s < 1.0 {
                continue;
            }
            let q = [a[0] + s * e1[0], a[1] + s * e1[1]];
            let area = 0.5 * cross(b, q, c).abs();
            if area < best.0 {
                best = (area, i, q);
            }
        }
        let (_, i, q) = best;
        if i == usize::MAX {
            // Bounding box.
            let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
            for v in p.verts() {
                lo = [lo[0].min(v[0]), lo[1].min(v[1])];
                hi = [hi[0].max(v[0]), hi[1].max(v[1])];
            }
            p.n = 0;
            for v in [lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]] {
                p.push(v);
            }
            return;
        }
        // Vertices i (b) and i + 1 (c) are replaced by q.
        let j = (i + 1) % n;
        if let Some(s) = p.v.get_mut(i) {
            *s = q;
        }
        if j > i {
            p.v.copy_within(j + 1..n, j);
        } else {
            // j == 0: drop the first vertex.
            p.v.copy_within(1..n, 0);
        }
        p.n -= 1;
    }
}

/// The convex hull of two pieces into `a` (monotone chain), then [`reduce`]d; its
/// bounding box when the hull has more than [`VCAP`] vertices.
fn hull_into(a: &mut Poly, b: &Poly) {
    let mut pts = [[0.0; 2]; 2 * VCAP];
    let mut m = 0usize;
    for q in a.verts().iter().chain(b.verts()) {
        if let Some(s) = pts.get_mut(m) {
            *s = *q;
            m += 1;
        }
    }
    let pts = pts.get_mut(..m).unwrap_or(&mut []);
    pts.sort_unstable_by(|p, q| p[0].total_cmp(&q[0]).then(p[1].total_cmp(&q[1])));
    let mut h = [[0.0; 2]; 4 * VCAP + 2];
    let mut k = 0usize;
    // Lower chain left to right, then upper chain right to left (Andrew).
    for pass in 0..2 {
        let start = if pass == 0 { 0 } else { k.saturating_sub(1) };
        let lower_end = k;
        for i in 0..m {
            let idx = if pass == 0 { i } else { m - 1 - i };
            let Some(&q) = pts.get(idx) else {
                continue;
            };
            while k >= start + 2 {
                let (Some(&o), Some(&a1)) = (h.get(k - 2), h.get(k - 1)) else {
                    break;
                };
                if cross(o, a1, q) <= 0.0 {
                    k -= 1;
                } else {
                    break;
                }
            }
            if let Some(s) = h.get_mut(k) {
                *s = q;
                k += 1;
            }
        }
        let _ = lower_end;
    }
    // The last point repeats the first.
    let total = k.saturating_sub(1).max(usize::from(m > 0));
    let parent = a.parent;
    *a = Poly::EMPTY;
    a.parent = parent;
    if total > VCAP {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for v in h.iter().take(total) {
            lo = [lo[0].min(v[0]), lo[1].min(v[1])];
            hi = [hi[0].max(v[0]), hi[1].max(v[1])];
        }
        for v in [lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]] {
            a.push(v);
        }
        return;
    }
    for q in h.iter().take(total) {
        a.push(*q);
    }
    clean(a);
    reduce(a);
}

/// The feasibility test with the pieces of every stage (for the extraction).
pub struct Feasibility {
    pieces: Box<[[Poly; MAX_PIECES]; MAX_HORIZON]>,
    counts: [usize; MAX_HORIZON],
    /// The verified profile of the last [`Verdict::Feasible`]: ux per stage and the
    /// states it reaches (x, vx).
    ux: [f64; MAX_HORIZON],
    xv: [[f64; 2]; MAX_HORIZON + 1],
    n: usize,
    /// The `(y, vy)` reachable at each stage along the verified profile under a `uy` box
    /// ([`Feasibility::lateral`]), and the controls it extracted from them.
    lat: Box<[Poly; MAX_HORIZON + 1]>,
    lat_u: [[f64; 2]; MAX_HORIZON],
    lat_n: usize,
    /// Counters of the last call: strips evaluated (width evaluations) and whether any
    /// outward approximation (vertex reduction, hull merge, strip join) acted.
    pub evaluations: u32,
    pub approximated: bool,
}

impl Default for Feasibility {
    fn default() -> Self {
        Self::new()
    }
}

/// Where a stage's propagation ended.
enum StageEnd {
    Pieces(usize),
    Empty { axis: u8 },
}

/// The open strips of stage `k` within `[xa, xb]` into `out`; returns how many. Outer (see
/// the module docs), or with `inner` only cells proven open (a cell the bisection cannot
/// decide at [`RESOLUTION`] is taken as closed): every x of an inner strip is open.
#[allow(clippy::too_many_arguments)]
fn strips(
    corr: &Corridor,
    k: usize,
    xa: f64,
    xb: f64,
    slope: f64,
    inner: bool,
    out: &mut [(f64, f64); MAX_STRIPS],
    evals: &mut u32,
    approx: &mut bool,
) -> usize {
    let mut regions = [(0.0, 0.0); MAX_REGIONS];
    let (nr, lip) = corr.closing_regions(k, &mut regions);
    // Closed intervals, in order.
    let mut closed = [(0.0f64, 0.0f64); 2 * MAX_STRIPS];
    let mut nc = 0usize;
    let add_closed = |a: f64, b: f64, closed: &mut [(f64, f64)], nc: &mut usize| {
        if *nc > 0
            && let Some(last) = closed.get_mut(*nc - 1)
            && a <= last.1
        {
            last.1 = last.1.max(b);
            return;
        }
        if *nc < closed.len() {
            if let Some(s) = closed.get_mut(*nc) {
                *s = (a, b);
            }
            *nc += 1;
        } else if let Some(last) = closed.last_mut() {
            // No room: the gap to the last closed interval is forgotten (keeps it open).
            let _ = last;
        }
    };
    let hmin = RESOLUTION / slope.max(1e-12);
    for &(ra, rb) in regions.iter().take(nr) {
        let (a0, b0) = (ra.max(xa), rb.min(xb));
        if a0.is_nan() || b0.is_nan() || a0 > b0 {
            continue;
        }
        // Bisection with an explicit stack (cells are pushed right first, so they are
        // decided left to right).
        let mut stack = [(0.0f64, 0.0f64, 0.0f64, 0.0f64); 64];
        let ga = corr.width(k, a0);
        let gb = corr.width(k, b0);
        *evals += 2;
        stack[0] = (a0, b0, ga, gb);
        let mut sp = 1usize;
        while sp > 0 {
            sp -= 1;
            let Some(&(a, b, ga, gb)) = stack.get(sp) else {
                break;
            };
            let len = b - a;
            if 0.5 * (ga + gb - lip * len) >= 0.0 {
                continue; // open throughout
            }
            if 0.5 * (ga + gb + lip * len) < 0.0 {
                add_closed(a, b, &mut closed, &mut nc);
                continue;
            }
            if len <= hmin || sp + 2 > stack.len() {
                // Undecided at the resolution: open (outer), or closed (inner).
                if inner {
                    add_closed(a, b, &mut closed, &mut nc);
                }
                continue;
            }
            let m = 0.5 * (a + b);
            let gm = corr.width(k, m);
            *evals += 1;
            if let Some(s) = stack.get_mut(sp) {
                *s = (m, b, gm, gb);
            }
            if let Some(s) = stack.get_mut(sp + 1) {
                *s = (a, m, ga, gm);
            }
            sp += 2;
        }
    }
    // Strips: [xa, xb] minus the closed intervals.
    let mut ns = 0usize;
    let mut cur = xa;
    let mut push = |a: f64, b: f64, out: &mut [(f64, f64); MAX_STRIPS], ns: &mut usize| {
        if a <= b {
            if *ns < MAX_STRIPS {
                if let Some(s) = out.get_mut(*ns) {
                    *s = (a, b);
                }
                *ns += 1;
            } else {
                *approx = true;
                if let Some(last) = out.last_mut() {
                    last.1 = b;
                }
            }
        }
    };
    // Whether `cur` is the end of a closed cell (then a strip from it needs length).
    let mut cur_closed = false;
    for &(ca, cb) in closed.iter().take(nc) {
        if ca > cur {
            push(cur, ca, out, &mut ns);
        }
        if cb >= cur {
            cur = cb;
            cur_closed = true;
        }
    }
    if cur < xb || (cur == xb && !cur_closed) {
        push(cur, xb, out, &mut ns);
    }
    ns
}

/// Propagates one stage: pieces `prev` (stage k - 1) into `next` (stage k).
#[allow(clippy::too_many_arguments)]
fn propagate(
    p: &Params,
    corr: &Corridor,
    k: usize,
    prev: &[Poly],
    next: &mut [Poly; MAX_PIECES],
    inner: bool,
    evals: &mut u32,
    approx: &mut bool,
) -> StageEnd {
    let t = p.dt;
    let mut images = [Poly::EMPTY; MAX_PIECES];
    let mut ni = 0usize;
    let (mut xa, mut xb) = (f64::INFINITY, f64::NEG_INFINITY);
    let v_floor = (-p.ux_max * t).max(0.0);
    for (j, pc) in prev.iter().enumerate() {
        let Some(img) = images.get_mut(ni) else {
            break;
        };
        step_image(pc, t, p.ux_min, p.ux_max, img);
        img.parent = j as u8;
        // v' >= 0 (u >= -v/T) and the next stage's ux bounds not crossed.
        clip(img, [0.0, -1.0], -v_floor);
        if img.n == 0 {
            continue;
        }
        let (a, b) = img.x_range();
        xa = xa.min(a);
        xb = xb.max(b);
        ni += 1;
    }
    if ni == 0 {
        return StageEnd::Empty { axis: 0 };
    }
    let mut st = [(0.0, 0.0); MAX_STRIPS];
    let ns = strips(corr, k, xa, xb, p.slope, inner, &mut st, evals, approx);
    let mut nn = 0usize;
    for img in images.iter().take(ni) {
        let (ia, ib) = img.x_range();
        for &(sa, sb) in st.iter().take(ns) {
            if sb < ia || sa > ib {
                continue;
            }
            let mut c = *img;
            clip(&mut c, [-1.0, 0.0], -sa);
            clip(&mut c, [1.0, 0.0], sb);
            if c.n == 0 {
                continue;
            }
            if nn < MAX_PIECES {
                if let Some(s) = next.get_mut(nn) {
                    *s = c;
                }
                nn += 1;
            } else {
                // Merge into the piece of the same strip (or the nearest one).
                *approx = true;
                let (ca, cb) = c.x_range();
                let mut best = (f64::INFINITY, 0usize);
                for (i, q) in next.iter().enumerate().take(nn) {
                    let (qa, qb) = q.x_range();
                    let gap = (qa - cb).max(ca - qb).max(0.0);
                    if gap < best.0 {
                        best = (gap, i);
                    }
                }
                if let Some(q) = next.get_mut(best.1) {
                    hull_into(q, &c);
                    q.parent = MERGED;
                }
            }
        }
    }
    for q in next.iter_mut().take(nn) {
        if q.n > KEEP_VERTS {
            *approx = true;
            reduce(q);
        }
    }
    if nn == 0 {
        StageEnd::Empty { axis: 1 }
    } else {
        StageEnd::Pieces(nn)
    }
}

/// The start: a point, or the certificate at stage 0.
fn start(p: &Params, corr: &Corridor, ego: &State) -> Result<Poly, Verdict> {
    let mut p0 = Poly::EMPTY;
    p0.push([ego[0], ego[2]]);
    if !ego.iter().all(|v| v.is_finite()) {
        return Err(Verdict::Undecided);
    }
    if ego[2] < -p.ux_max * p.dt {
        return Err(Verdict::Infeasible { stage: 0, axis: 0 });
    }
    if corr.width(0, ego[0]) < 0.0 {
        return Err(Verdict::Infeasible { stage: 0, axis: 1 });
    }
    Ok(p0)
}

/// The v in `[va, vb]` whose point `(c - v T/2, v)` is nearest inside the piece `pc` (the
/// least largest violation of its edges' half-planes, a convex function of v: ternary
/// search), and that violation (m).
fn nearest_preimage(pc: &Poly, c: f64, t: f64, va: f64, vb: f64) -> (f64, f64) {
    let vs = pc.verts();
    let n = vs.len();
    let viol = |v: f64| -> f64 {
        let q = [c - 0.5 * t * v, v];
        match n {
            0 => f64::INFINITY,
            1 => vs.first().map_or(f64::INFINITY, |a| {
                (q[0] - a[0]).abs().max((q[1] - a[1]).abs())
            }),
            _ => {
                let mut m = 0.0f64;
                for i in 0..n {
                    let (Some(&a), Some(&b)) = (vs.get(i), vs.get((i + 1) % n)) else {
                        continue;
                    };
                    let e = [b[0] - a[0], b[1] - a[1]];
                    let len = (e[0] * e[0] + e[1] * e[1]).sqrt().max(1e-300);
                    m = m.max(-cross(a, b, q) / len);
                    if n == 2 {
                        let along = (e[0] * (q[0] - a[0]) + e[1] * (q[1] - a[1])) / len;
                        m = m.max(-along).max(along - len);
                    }
                }
                m
            }
        }
    };
    let (mut lo, mut hi) = (va, vb);
    for _ in 0..100 {
        let m1 = lo + (hi - lo) / 3.0;
        let m2 = hi - (hi - lo) / 3.0;
        if viol(m1) <= viol(m2) {
            hi = m2;
        } else {
            lo = m1;
        }
    }
    let v = 0.5 * (lo + hi);
    (v, viol(v))
}

/// The point of the piece `pc` nearest `r` (`r` itself when inside).
fn nearest_point(pc: &Poly, r: [f64; 2]) -> [f64; 2] {
    let vs = pc.verts();
    let n = vs.len();
    if n == 0 {
        return r;
    }
    if n >= 3
        && (0..n).all(|i| match (vs.get(i), vs.get((i + 1) % n)) {
            (Some(&a), Some(&b)) => cross(a, b, r) >= 0.0,
            _ => true,
        })
    {
        return r;
    }
    let mut best = (f64::INFINITY, r);
    for i in 0..n {
        let (Some(&a), Some(&b)) = (vs.get(i), vs.get((i + 1) % n)) else {
            continue;
        };
        let e = [b[0] - a[0], b[1] - a[1]];
        let l2 = e[0] * e[0] + e[1] * e[1];
        let s = if l2 > 0.0 {
            (((r[0] - a[0]) * e[0] + (r[1] - a[1]) * e[1]) / l2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let q = [a[0] + s * e[0], a[1] + s * e[1]];
        let d = (q[0] - r[0]).powi(2) + (q[1] - r[1]).powi(2);
        if d < best.0 {
            best = (d, q);
        }
    }
    best.1
}

/// The vertex average of a piece (inside it: the piece is convex).
fn centroid(pc: &Poly) -> [f64; 2] {
    let vs = pc.verts();
    let m = vs.len().max(1) as f64;
    vs.iter()
        .fold([0.0, 0.0], |a, q| [a[0] + q[0] / m, a[1] + q[1] / m])
}

/// `a <= b`, false when either is NaN.
#[inline]
fn ordered(a: f64, b: f64) -> bool {
    a <= b
}

/// The ux bounds at speed v, clamped as the solver clamps.
#[inline]
fn ux_clamp(p: &Params, v: f64, u: f64) -> f64 {
    let lo = (-v / p.dt).max(p.ux_min);
    if lo > p.ux_max {
        p.ux_max
    } else {
        u.clamp(lo, p.ux_max)
    }
}

/// The v interval (with a tolerance) of the points `(c - v T/2, v)`, `v in [va, vb]`,
/// inside the piece `pc`.
fn preimage(pc: &Poly, c: f64, t: f64, va: f64, vb: f64, rel_tol: f64) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = (va, vb);
    let q = |v: f64| [c - 0.5 * t * v, v];
    let vs = pc.verts();
    let scale = vs
        .iter()
        .fold(1.0f64, |m, q| m.max(q[0].abs()).max(q[1].abs()));
    let tol = rel_tol * scale;
    // Each constraint f(v) = alpha + beta v >= -tol.
    let mut cons = |alpha: f64, beta: f64| {
        if beta.abs() < 1e-300 {
            if alpha < -tol {
                lo = f64::INFINITY;
            }
        } else if beta > 0.0 {
            lo = lo.max((-tol - alpha) / beta);
        } else {
            hi = hi.min((-tol - alpha) / beta);
        }
    };
    let n = vs.len();
    match n {
        0 => return None,
        1 => {
            let a = vs.first().copied().unwrap_or([0.0; 2]);
            // Both coordinates within the tolerance: v = a.v and c - a.v T/2 = a.x.
            cons(-a[1], 1.0);
            cons(a[1], -1.0);
            let q0 = q(a[1]);
            if (q0[0] - a[0]).abs() > tol {
                return None;
            }
        }
        _ => {
            for i in 0..n {
                let (Some(&a), Some(&b)) = (vs.get(i), vs.get((i + 1) % n)) else {
                    continue;
                };
                // cross(b - a, q(v) - a) = e.x (q.v - a.v) - e.v (q.x - a.x), linear in v.
                let e = [b[0] - a[0], b[1] - a[1]];
                let len = (e[0] * e[0] + e[1] * e[1]).sqrt().max(1e-300);
                let f0 = e[0] * (0.0 - a[1]) - e[1] * (c - a[0]);
                let f1 = e[0] * 1.0 - e[1] * (-0.5 * t);
                cons(f0 / len, f1 / len);
                if n == 2 {
                    // A segment: also within its extent.
                    let g0 = e[0] * (c - a[0]) + e[1] * (0.0 - a[1]);
                    let g1 = e[0] * (-0.5 * t) + e[1];
                    cons(g0 / len, g1 / len);
                }
            }
        }
    }
    (lo <= hi).then_some((lo, hi))
}

impl Feasibility {
    /// Allocates the pieces of every stage (the only allocation).
    pub fn new() -> Self {
        Self {
            pieces: Box::new([[Poly::EMPTY; MAX_PIECES]; MAX_HORIZON]),
            counts: [0; MAX_HORIZON],
            ux: [0.0; MAX_HORIZON],
            xv: [[0.0; 2]; MAX_HORIZON + 1],
            n: 0,
            lat: Box::new([Poly::EMPTY; MAX_HORIZON + 1]),
            lat_u: [[0.0; 2]; MAX_HORIZON],
            lat_n: 0,
            evaluations: 0,
            approximated: false,
        }
    }

    /// The ux sequence of the last [`Verdict::Feasible`] (within the ux bounds at the states
    /// it reaches; empty otherwise).
    pub fn profile(&self) -> &[f64] {
        self.ux.get(..self.n).unwrap_or(&[])
    }

    /// The `(x, vx)` of the last verified profile, stages 0..=N.
    pub fn profile_states(&self) -> &[[f64; 2]] {
        self.xv
            .get(..self.n + usize::from(self.n > 0))
            .unwrap_or(&[])
    }

    /// Decides feasibility from `ego` with the corridor `corr` (stages `0..N-1`,
    /// `N = min(p.n, corr.stages())`) and, when feasible, extracts and verifies a profile.
    /// Allocation-free.
    pub fn decide(&mut self, p: &Params, corr: &Corridor, ego: &State) -> Verdict {
        self.decide_near(p, corr, ego, &[])
    }

    /// [`Feasibility::decide`] with the extracted profile kept near `reference`, the
    /// `(x, vx)` of a trajectory per stage `0..N-1` (a warm step's shifted plan, which may
    /// cross the corridor somewhere): the last stage's target is the point nearest the
    /// reference's last state (2 % of the way to the piece's centroid), and each
    /// predecessor takes the reference's speed, kept within the middle 96 % of its segment.
    /// An empty or short `reference` gives [`Feasibility::decide`]'s choices.
    pub fn decide_near(
        &mut self,
        p: &Params,
        corr: &Corridor,
        ego: &State,
        reference: &[[f64; 2]],
    ) -> Verdict {
        self.n = 0;
        self.lat_n = 0;
        self.evaluations = 0;
        self.approximated = false;
        let n = p.n.min(MAX_HORIZON).min(corr.stages());
        if n == 0 {
            return Verdict::Undecided;
        }
        let p0 = match start(p, corr, ego) {
            Ok(p0) => p0,
            Err(v) => return v,
        };
        // The outer propagation decides infeasibility; a profile is extracted from it, or,
        // when that fails, from the inner one (strips proven open only).
        for inner in [false, true] {
            if let Some(v) = self.propagate_all(p, corr, &p0, n, inner) {
                if inner {
                    return Verdict::Undecided;
                }
                return v;
            }
            if self.extract(p, corr, ego, n, reference) {
                return Verdict::Feasible;
            }
        }
        Verdict::Undecided
    }

    /// The pieces of every stage from `p0`; `Some(certificate)` when a stage has none.
    fn propagate_all(
        &mut self,
        p: &Params,
        corr: &Corridor,
        p0: &Poly,
        n: usize,
        inner: bool,
    ) -> Option<Verdict> {
        if let (Some(row), Some(c)) = (self.pieces.get_mut(0), self.counts.get_mut(0)) {
            row[0] = *p0;
            *c = 1;
        }
        let mut evals = self.evaluations;
        let mut approx = self.approximated;
        let mut end = None;
        for k in 1..n {
            let (done, rest) = self.pieces.split_at_mut(k);
            let (Some(prev), Some(next), Some(&np)) =
                (done.last(), rest.first_mut(), self.counts.get(k - 1))
            else {
                end = Some(Verdict::Undecided);
                break;
            };
            let prev = prev.get(..np).unwrap_or(&[]);
            match propagate(p, corr, k, prev, next, inner, &mut evals, &mut approx) {
                StageEnd::Pieces(m) => {
                    if let Some(c) = self.counts.get_mut(k) {
                        *c = m;
                    }
                }
                StageEnd::Empty { axis } => {
                    end = Some(Verdict::Infeasible { stage: k, axis });
                    break;
                }
            }
        }
        self.evaluations = evals;
        self.approximated = approx;
        end
    }

    /// Backward extraction and forward verification (see the module docs), from each
    /// piece of the last stage in turn (nearest the constant-speed reference first).
    fn extract(
        &mut self,
        p: &Params,
        corr: &Corridor,
        ego: &State,
        n: usize,
        reference: &[[f64; 2]],
    ) -> bool {
        let guide = reference.get(..n).filter(|r| r.len() == n);
        let last = n - 1;
        let np = self.counts.get(last).copied().unwrap_or(0);
        let x_ref = guide
            .and_then(|g| g.last())
            .map_or(ego[0] + ego[2] * last as f64 * p.dt, |q| q[0]);
        let mut order = [(0.0f64, 0usize); MAX_PIECES];
        for (i, o) in order.iter_mut().enumerate().take(np) {
            let c = self
                .pieces
                .get(last)
                .and_then(|r| r.get(i))
                .map_or([0.0; 2], centroid);
            *o = ((c[0] - x_ref).abs(), i);
        }
        let order = order.get_mut(..np).unwrap_or(&mut []);
        order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        for &(_, i) in order.iter() {
            if self.extract_from(p, corr, ego, n, i, guide) {
                return true;
            }
        }
        false
    }

    /// [`Feasibility::extract`] from the centroid of piece `first` of the last stage.
    fn extract_from(
        &mut self,
        p: &Params,
        corr: &Corridor,
        ego: &State,
        n: usize,
        first: usize,
        guide: Option<&[[f64; 2]]>,
    ) -> bool {
        let t = p.dt;
        let last = n - 1;
        let mut idx = first;
        // The point of the piece nearest the constant-speed state (x0 + vx0 t, vx0), moved a
        // tenth of the way to the centroid (inside): the profile changes speed only where
        // it must (the piece's centroid would brake by half the ux range throughout).
        let (reference, blend) = match guide.and_then(|g| g.last()) {
            Some(&q) => (q, 0.02),
            None => ([ego[0] + ego[2] * last as f64 * t, ego[2]], 0.5),
        };
        let Some(mut target) = self.pieces.get(last).and_then(|r| r.get(idx)).map(|pc| {
            let q = nearest_point(pc, reference);
            let c = centroid(pc);
            [q[0] + blend * (c[0] - q[0]), q[1] + blend * (c[1] - q[1])]
        }) else {
            return false;
        };
        if let Some(s) = self.xv.get_mut(last) {
            *s = target;
        }
        for k in (1..last.max(1)).rev() {
            // Stage k's point from stage k + 1's target.
            let Some(cur) = self.pieces.get(k + 1).and_then(|r| r.get(idx)) else {
                return false;
            };
            let parent = cur.parent;
            let c = target[0] - 0.5 * t * target[1];
            let (va, vb) = (target[1] - p.ux_max * t, target[1] - p.ux_min * t);
            let npk = self.counts.get(k).copied().unwrap_or(0);
            let Some(rowk) = self.pieces.get(k) else {
                return false;
            };
            let mut found = None;
            // Exactly inside first: the middle half of the segment inside the parent.
            for (j, pc) in rowk.iter().enumerate().take(npk) {
                if parent != MERGED && j != parent as usize {
                    continue;
                }
                if let Some((lo, hi)) = preimage(pc, c, t, va, vb, 0.0) {
                    let w = hi - lo;
                    let v = match guide.and_then(|g| g.get(k)) {
                        Some(r) => r[1].clamp(lo + 0.02 * w, hi - 0.02 * w),
                        None => target[1].clamp(lo + 0.25 * w, hi - 0.25 * w),
                    };
                    found = Some((j, [c - 0.5 * t * v, v]));
                    break;
                }
            }
            // A target off its piece by rounding (on a sliver of extreme controls the
            // segment meets the parent only at a vertex): the nearest predecessor. The
            // verifying rollout decides.
            if found.is_none() {
                let mut best = (f64::INFINITY, 0usize, 0.0);
                for (j, pc) in rowk.iter().enumerate().take(npk) {
                    if parent != MERGED && j != parent as usize {
                        continue;
                    }
                    let (v, viol) = nearest_preimage(pc, c, t, va, vb);
                    if viol < best.0 {
                        best = (viol, j, v);
                    }
                }
                let scale = 1.0 + target[0].abs() + target[1].abs();
                if best.0 <= 1e-6 * scale {
                    found = Some((best.1, [c - 0.5 * t * best.2, best.2]));
                }
            }
            let Some((j, pt)) = found else {
                return false;
            };
            idx = j;
            target = pt;
            if let Some(s) = self.xv.get_mut(k) {
                *s = target;
            }
        }
        if let Some(s) = self.xv.first_mut() {
            *s = [ego[0], ego[2]];
        }
        // Controls from the speeds, then the verifying rollout.
        let (mut x, mut v) = (ego[0], ego[2]);
        for k in 0..n {
            if corr.width(k, x) < 0.0 || v < -p.ux_max * t {
                return false;
            }
            let want = if k + 1 < n {
                let vn = self.xv.get(k + 1).map_or(v, |s| s[1]);
                (vn - v) / t
            } else {
                0.0
            };
            let u = ux_clamp(p, v, want);
            if let Some(s) = self.ux.get_mut(k) {
                *s = u;
            }
            if let Some(s) = self.xv.get_mut(k) {
                *s = [x, v];
            }
            x += v * t + 0.5 * u * t * t;
            v += u * t;
        }
        if let Some(s) = self.xv.get_mut(n) {
            *s = [x, v];
        }
        self.n = n;
        true
    }

    /// With a `uy` box: lateral controls along the last verified profile
    /// ([`Feasibility::profile_states`]) that keep `y_{k+1}` within the corridor of stage `k`
    /// at the profile's `x_k` and `uy_k` within `[uy_min, uy_max]`, at every stage. For a
    /// fixed profile this is exact: the `(y, vy)` reachable at stage `k + 1` is the image of
    /// stage `k`'s set under `uy in [uy_min, uy_max]` (a shear and a Minkowski sum with a
    /// segment, as for `(x, vx)`) cut by `y~r_k(x_k) <= y <= y~l_k(x_k)`. Returns the first
    /// stage whose set is empty as `Err(stage)` (no lateral path for *this* profile: not a
    /// certificate, another profile may have one), or `Ok(())` with the controls in
    /// [`Feasibility::lateral_controls`] (the profile's `ux`, the extracted `uy`), checked
    /// by a forward rollout against the corridor and the box. An infinite side of the box
    /// is taken as `+-1e4 m/s^2`. Allocation-free.
    pub fn lateral(&mut self, p: &Params, corr: &Corridor, ego: &State) -> Result<(), usize> {
        self.lat_n = 0;
        let n = self.n;
        let t = p.dt;
        if n == 0 || !(ego[1].is_finite() && ego[3].is_finite()) {
            return Err(0);
        }
        let (ulo, uhi) = (p.uy_min.max(-LATERAL_BIG), p.uy_max.min(LATERAL_BIG));
        if !ordered(ulo, uhi) {
            return Err(0);
        }
        let mut p0 = Poly::EMPTY;
        p0.push([ego[1], ego[3]]);
        if let Some(s) = self.lat.first_mut() {
            *s = p0;
        }
        for k in 0..n {
            let x = self.xv.get(k).map_or(ego[0], |q| q[0]);
            let (lo, hi) = corr.boundaries(k, x);
            let (done, rest) = self.lat.split_at_mut(k + 1);
            let (Some(prev), Some(next)) = (done.last(), rest.first_mut()) else {
                return Err(k);
            };
            step_image(prev, t, ulo, uhi, next);
            clip(next, [1.0, 0.0], hi);
            clip(next, [-1.0, 0.0], -lo);
            if next.n == 0 || !ordered(lo, hi) {
                return Err(k);
            }
            reduce(next);
        }
        // Backwards: the last stage's target halfway between the point nearest the start's
        // lateral position at rest and the set's centroid; each predecessor on the segment
        // of states that reach the target, with uy nearest 0 within its middle half.
        let Some(last) = self.lat.get(n) else {
            return Err(n);
        };
        let q = nearest_point(last, [ego[1], 0.0]);
        let c = centroid(last);
        let mut target = [0.5 * (q[0] + c[0]), 0.5 * (q[1] + c[1])];
        let mut yv = [[0.0f64; 2]; MAX_HORIZON + 1];
        if let Some(s) = yv.get_mut(n) {
            *s = target;
        }
        for k in (1..n).rev() {
            let Some(pc) = self.lat.get(k) else {
                return Err(k);
            };
            let cc = target[0] - 0.5 * t * target[1];
            let (va, vb) = (target[1] - uhi * t, target[1] - ulo * t);
            let v = match preimage(pc, cc, t, va, vb, 0.0) {
                Some((lo, hi)) => {
                    let w = hi - lo;
                    target[1].clamp(lo + 0.25 * w, hi - 0.25 * w)
                }
                None => {
                    let (v, viol) = nearest_preimage(pc, cc, t, va, vb);
                    if viol > 1e-6 * (1.0 + target[0].abs() + target[1].abs()) {
                        return Err(k);
                    }
                    v
                }
            };
            target = [cc - 0.5 * t * v, v];
            if let Some(s) = yv.get_mut(k) {
                *s = target;
            }
        }
        // Forward: uy from the speeds, clamped into the stage's own uy bounds (the
        // corridor's, clipped to the box) at the state reached, checked stage by stage.
        let (mut y, mut v) = (ego[1], ego[3]);
        let mut b = crate::corridor::StageBounds::default();
        for k in 0..n {
            let [x, vx] = self.xv.get(k).copied().unwrap_or([ego[0], ego[2]]);
            corr.values_into(k, &[x, y, vx, v], &mut b);
            let (u_lo, u_hi) = (b.lo[1], b.hi[1]);
            if !ordered(u_lo, u_hi) {
                return Err(k);
            }
            let want = (yv.get(k + 1).map_or(v, |s| s[1]) - v) / t;
            let u = want.clamp(u_lo, u_hi);
            if let Some(s) = self.lat_u.get_mut(k) {
                *s = [self.ux.get(k).copied().unwrap_or(0.0), u];
            }
            y += v * t + 0.5 * u * t * t;
            v += u * t;
        }
        self.lat_n = n;
        Ok(())
    }

    /// The controls of the last successful [`Feasibility::lateral`] (empty otherwise).
    pub fn lateral_controls(&self) -> &[[f64; 2]] {
        self.lat_u.get(..self.lat_n).unwrap_or(&[])
    }

    /// The certificate alone (no extraction, no history): `Some((stage, axis))` when no
    /// reachable profile keeps the corridor open up to `stage`, None otherwise (feasible or
    /// undecided). Two stages of pieces on the stack; allocation-free.
    pub fn certify(p: &Params, corr: &Corridor, ego: &State) -> Option<(usize, u8)> {
        let n = p.n.min(MAX_HORIZON).min(corr.stages());
        if n == 0 {
            return None;
        }
        let p0 = match start(p, corr, ego) {
            Ok(p0) => p0,
            Err(Verdict::Infeasible { stage, axis }) => return Some((stage, axis)),
            Err(_) => return None,
        };
        // A constant control (0, ux_min or ux_max, clamped) that keeps the corridor open is
        // a profile: no propagation needed (the common case, a few width evaluations).
        let open_at = |u: f64| {
            let (mut x, mut v) = (ego[0], ego[2]);
            for k in 0..n {
                if corr.width(k, x) < 0.0 || v < -p.ux_max * p.dt {
                    return false;
                }
                let u = ux_clamp(p, v, u);
                x += v * p.dt + 0.5 * u * p.dt * p.dt;
                v += u * p.dt;
            }
            true
        };
        if open_at(0.0) || open_at(p.ux_min) || open_at(p.ux_max) {
            return None;
        }
        let mut a = [Poly::EMPTY; MAX_PIECES];
        let mut b = [Poly::EMPTY; MAX_PIECES];
        a[0] = p0;
        let mut na = 1usize;
        let (mut evals, mut approx) = (0u32, false);
        for k in 1..n {
            match propagate(
                p,
                corr,
                k,
                a.get(..na).unwrap_or(&[]),
                &mut b,
                false,
                &mut evals,
                &mut approx,
            ) {
                StageEnd::Pieces(m) => na = m,
                StageEnd::Empty { axis } => return Some((k, axis)),
            }
            std::mem::swap(&mut a, &mut b);
        }
        None
    }
}

#[cfg(test)]
#[allow(clippy::indexing_slicing, clippy::unwrap_used)]
mod tests {
    use super::*;

    fn square() -> Poly {
        let mut p = Poly::EMPTY;
        for q in [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]] {
            p.push(q);
        }
        p
    }

    fn area(p: &Poly) -> f64 {
        let vs = p.verts();
        let n = vs.len();
        (0..n)
            .map(|i| {
                let (a, b) = (vs[i], vs[(i + 1) % n]);
                a[0] * b[1] - a[1] * b[0]
            })
            .sum::<f64>()
            * 0.5
    }

    /// The image of the unit square for u in [0, 1] at T = 1: the square sheared
    /// (x += v) then swept by (1/2, 1): area 1 (shear) + |cross((1/2, 1), extent)|.
    #[test]
    fn step_image_of_a_square_is_the_exact_minkowski_sum() {
        let mut out = Poly::EMPTY;
        step_image(&square(), 1.0, 0.0, 1.0, &mut out);
        // Sheared square: (0,0),(1,0),(2,1),(1,1): area 1; the sweep by d = (0.5, 1) adds
        // the parallelogram spanned by d and the shape's width across d.
        let a = area(&out);
        assert!(a > 1.0, "{a}");
        // Every vertex is an image point: x + v + u/2, v + u for a corner and u in {0, 1}.
        for q in out.verts() {
            let ok = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
                .iter()
                .any(|s| {
                    [0.0, 1.0].iter().any(|&u| {
                        (s[0] + s[1] + 0.5 * u - q[0]).abs() < 1e-12
                            && (s[1] + u - q[1]).abs() < 1e-12
                    })
                });
            assert!(ok, "{q:?} is not an image of a corner");
        }
        // Brute force: the area of the sampled image's hull equals the polygon's.
        let mut pts = Vec::new();
        for s in [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]] {
            for u in [0.0, 1.0] {
                pts.push([s[0] + s[1] + 0.5 * u, s[1] + u]);
            }
        }
        let mut h = Poly::EMPTY;
        let mut rest = Poly::EMPTY;
        for q in &pts {
            rest.push(*q);
        }
        hull_into(&mut h, &rest);
        assert!((area(&h) - a).abs() < 1e-12, "{} vs {a}", area(&h));
    }

    #[test]
    fn clip_and_reduce_are_outward_or_exact() {
        let mut p = square();
        clip(&mut p, [1.0, 0.0], 0.5);
        assert!((area(&p) - 0.5).abs() < 1e-15);
        // A 60-gon reduced to KEEP_VERTS vertices contains the original.
        let mut c = Poly::EMPTY;
        for i in 0..VCAP {
            let a = i as f64 / VCAP as f64 * std::f64::consts::TAU;
            c.push([a.cos(), a.sin()]);
        }
        let orig = c;
        reduce(&mut c);
        assert!(c.n <= KEEP_VERTS);
        for q in orig.verts() {
            let vs = c.verts();
            for i in 0..vs.len() {
                assert!(cross(vs[i], vs[(i + 1) % vs.len()], *q) >= -1e-12);
            }
        }
    }
}
