//! The report's plots, drawn with plotters into SVG and PNG from one drawing routine:
//! - `fig3_trajectories`: the road with the ego's and the obstacles' trajectories and the
//!   sigmoid corridor boundaries (from the obstacles and the lambdas the controller used)
//!   at t = 1, 5, 7, 10 s, as in the paper's Fig. 3;
//! - `fig4_profiles`: speed, lateral and longitudinal position and control profiles over
//!   time, as in its Fig. 4.
//!
//! The font lookup, the SVG + PNG writer and the legend pieces are `crate::plotting`'s
//! (shared with the experiment's plots). Without a font file the plots are drawn without
//! any text and a warning says so.

use super::corridor::{CorridorObstacle, boundaries};
use super::{FrameRec, Geometry, Recording};
use crate::plotting::{DResult, Figure, draw_legend, e, line_mark, page, write_figure};
use anyhow::{Context, Result};
use controller::Params;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Re-exported for `corra demo`, which checks for a font before drawing.
pub use crate::plotting::font;

/// Parses `--snapshots`: 1 to 8 comma-separated times in seconds, each finite and >= 0.
pub fn parse_snapshots(text: &str) -> std::result::Result<Vec<f64>, String> {
    let times: Vec<f64> = text
        .split(',')
        .map(|t| {
            t.trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v >= 0.0)
                .ok_or_else(|| format!("{t:?} is not a time in seconds (a finite number >= 0)"))
        })
        .collect::<std::result::Result<_, _>>()?;
    if times.is_empty() || times.len() > 8 {
        return Err(format!(
            "expected 1 to 8 comma-separated times, got {}",
            times.len()
        ));
    }
    Ok(times)
}

const EGO: RGBColor = RGBColor(31, 119, 180);
const OBST: RGBColor = RGBColor(214, 39, 40);
const UPPER: RGBColor = RGBColor(44, 160, 44);
const LOWER: RGBColor = RGBColor(255, 127, 14);
const LANE: RGBColor = RGBColor(170, 170, 170);

/// Everything the plots need from a run.
pub struct PlotInput<'a> {
    pub rec: &'a Recording,
    pub params: &'a Params,
    pub geometry: Geometry,
    pub title: &'a str,
    /// Times of the Fig. 3 panels, s.
    pub snapshots: &'a [f64],
}

/// Writes both figures into `dir`; returns the files written.
pub fn write_all(input: &PlotInput<'_>, dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let text = font().is_some();
    let mut out = Vec::new();
    let fig3 = Fig3 { input, text };
    out.extend(write_figure(dir, "fig3_trajectories", (1600, 1500), &fig3)?);
    let fig4 = Fig4 { input, text };
    out.extend(write_figure(dir, "fig4_profiles", (1400, 1500), &fig4)?);
    Ok(out)
}

struct Fig3<'a> {
    input: &'a PlotInput<'a>,
    text: bool,
}

/// The x range covering the whole run (ego and obstacles), with a margin.
fn x_range(rec: &Recording, g: &Geometry) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for f in &rec.frames {
        for o in std::iter::once(&f.ego).chain(f.obstacles.iter()) {
            if o.x.is_finite() {
                lo = lo.min(o.x);
                hi = hi.max(o.x);
            }
        }
    }
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 100.0);
    }
    let m = g.ego_length.max(g.obstacle_length) + 5.0;
    (lo - m, hi + m)
}

/// The x window of a snapshot: about 13 ego lengths (60 m at full scale) behind the ego to
/// the end of its plan, at least 45 ego lengths (200 m) ahead: the stretch of road the
/// controller was planning over. In ego lengths so that a 1:25 road looks the same.
fn window(rec: &Recording, g: &Geometry, f: &FrameRec, t: f64) -> (f64, f64) {
    if !f.ego.x.is_finite() {
        return x_range(rec, g);
    }
    let l = g.ego_length;
    let plan_end = rec
        .command_at(t)
        .and_then(|c| c.plan.last())
        .map_or(f64::NEG_INFINITY, |s| s[0]);
    let ahead = if plan_end.is_finite() {
        (plan_end + 4.5 * l).max(f.ego.x + 45.0 * l)
    } else {
        f.ego.x + 45.0 * l
    };
    (f.ego.x - 13.0 * l, ahead.min(f.ego.x + 450.0 * l))
}

/// The obstacles of a frame with the lambdas the controller used at that time (by id;
/// the static rule of the contract where the command has none for an obstacle).
pub fn corridor_obstacles(
    rec: &Recording,
    p: &Params,
    t: f64,
    frame: &FrameRec,
) -> Vec<CorridorObstacle> {
    let used: BTreeMap<u32, i32> = rec
        .command_at(t)
        .map(|c| c.lambdas.iter().map(|l| (l.id, l.lambda)).collect())
        .unwrap_or_default();
    frame
        .obstacles
        .iter()
        .filter(|o| o.x.is_finite() && o.y.is_finite())
        .map(|o| CorridorObstacle {
            x: o.x,
            y: o.y,
            lambda: used
                .get(&o.id)
                .copied()
                .unwrap_or(if o.y >= p.road_width / 2.0 { 1 } else { -1 }),
        })
        .collect()
}

fn rect_points(r: &super::geometry::Rect) -> Vec<(f64, f64)> {
    let c = r.corners();
    let mut v: Vec<(f64, f64)> = c.iter().map(|p| (p[0], p[1])).collect();
    v.push((c[0][0], c[0][1]));
    v
}

impl Figure for Fig3<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DResult {
        let PlotInput {
            rec,
            params: p,
            geometry: g,
            title,
            snapshots: times,
        } = *self.input;
        let heading = format!("{title}: trajectories and sigmoid corridor boundaries");
        let root = page(root, self.text.then_some(heading.as_str()))?;
        let whole = x_range(rec, &g);
        let panels = root.split_evenly((times.len().max(1), 1));
        let end_t = rec.frames.last().map_or(0.0, |f| f.t);
        // Margins in lane widths, so that a 1:25 road looks like a full-scale one.
        let ymargin = 0.125 * p.lane_width;
        for (panel, &t) in panels.iter().zip(times.iter()) {
            let (x0, x1) = rec.frame_at(t).map_or(whole, |f| window(rec, &g, f, t));
            let mut b = ChartBuilder::on(panel);
            b.margin(12)
                .x_label_area_size(if self.text { 36 } else { 0 });
            b.y_label_area_size(if self.text { 56 } else { 0 });
            if self.text {
                let cap = if t <= end_t {
                    format!("t = {} s", super::fmt_num(t))
                } else {
                    format!(
                        "t = {} s (the run ended at {end_t:.1} s)",
                        super::fmt_num(t)
                    )
                };
                b.caption(cap, ("sans-serif", 20));
            }
            let mut chart = b
                .build_cartesian_2d(x0..x1, -ymargin..g.road_width + ymargin)
                .map_err(e)?;
            if self.text {
                chart
                    .configure_mesh()
                    .disable_mesh()
                    .x_desc("x (m)")
                    .y_desc("y (m)")
                    .label_style(("sans-serif", 15))
                    .draw()
                    .map_err(e)?;
            } else {
                chart
                    .plotting_area()
                    .draw(&Rectangle::new(
                        [(x0, -ymargin), (x1, g.road_width + ymargin)],
                        BLACK.stroke_width(1),
                    ))
                    .map_err(e)?;
            }
            // Road edges and lane dividers.
            for j in 0..=p.n_lanes {
                let y = j as f64 * p.lane_width;
                let style = if j == 0 || j == p.n_lanes {
                    BLACK.stroke_width(2)
                } else {
                    LANE.stroke_width(1)
                };
                chart
                    .draw_series(LineSeries::new([(x0, y), (x1, y)], style))
                    .map_err(e)?;
            }
            let Some(frame) = rec.frame_at(t) else {
                continue;
            };
            // Corridor boundaries at this time.
            let obs = corridor_obstacles(rec, p, t, frame);
            let n = 600;
            let xs: Vec<f64> = (0..=n)
                .map(|i| x0 + (x1 - x0) * i as f64 / n as f64)
                .collect();
            let bounds: Vec<(f64, f64)> = xs.iter().map(|&x| boundaries(p, &obs, x)).collect();
            // (label, colour, upper?) of each boundary.
            let sides = [
                ("upper boundary y~l(x)", UPPER, true),
                ("lower boundary y~r(x)", LOWER, false),
            ];
            for (label, color, upper) in sides {
                let drawn = chart
                    .draw_series(LineSeries::new(
                        xs.iter()
                            .zip(&bounds)
                            .map(|(&x, b)| (x, if upper { b.1 } else { b.0 })),
                        color.stroke_width(2),
                    ))
                    .map_err(e)?;
                if self.text {
                    drawn.label(label).legend(line_mark(color, 2));
                }
            }
            // Only what lies inside the window is drawn (plotters would clamp the rest onto
            // the panel's edge).
            let inside = |x: f64, y: f64| x.is_finite() && y.is_finite() && x >= x0 && x <= x1;
            // Obstacle traces up to t and footprints at t.
            let mut traces: BTreeMap<u32, Vec<(f64, f64)>> = BTreeMap::new();
            for f in rec.frames.iter().take_while(|f| f.t <= t) {
                for o in &f.obstacles {
                    if inside(o.x, o.y) {
                        traces.entry(o.id).or_default().push((o.x, o.y));
                    }
                }
            }
            for tr in traces.values() {
                chart
                    .draw_series(LineSeries::new(
                        tr.iter().copied(),
                        OBST.mix(0.35).stroke_width(1),
                    ))
                    .map_err(e)?;
            }
            for o in frame.obstacles.iter().filter(|o| {
                inside(o.x - g.obstacle_length / 2.0, o.y)
                    && inside(o.x + g.obstacle_length / 2.0, o.y)
            }) {
                let r = g.obstacle_rect(o);
                chart
                    .draw_series(std::iter::once(Polygon::new(
                        rect_points(&r),
                        OBST.mix(0.6).filled(),
                    )))
                    .map_err(e)?;
                if self.text {
                    let lam = obs
                        .iter()
                        .find(|c| c.x == o.x && c.y == o.y)
                        .map_or(0, |c| c.lambda);
                    chart
                        .draw_series(std::iter::once(Text::new(
                            format!("{} ({:+})", o.id, lam),
                            (
                                o.x - g.obstacle_length / 2.0,
                                o.y + g.obstacle_width / 2.0 + 0.3 * p.lane_width,
                            ),
                            ("sans-serif", 14),
                        )))
                        .map_err(e)?;
                }
            }
            // The ego's trajectory up to t, its plan at t and its footprint.
            let traj: Vec<(f64, f64)> = rec
                .frames
                .iter()
                .take_while(|f| f.t <= t)
                .filter(|f| inside(f.ego.x, f.ego.y))
                .map(|f| (f.ego.x, f.ego.y))
                .collect();
            let s = chart
                .draw_series(LineSeries::new(traj, EGO.stroke_width(2)))
                .map_err(e)?;
            if self.text {
                s.label("ego trajectory").legend(line_mark(EGO, 2));
            }
            if let Some(c) = rec.command_at(t) {
                let plan: Vec<(f64, f64)> = c
                    .plan
                    .iter()
                    .filter(|s| inside(s[0], s[1]))
                    .map(|s| (s[0], s[1]))
                    .collect();
                if plan.len() > 1 {
                    let s = chart
                        .draw_series(
                            plan.iter()
                                .map(|&pt| Circle::new(pt, 2, EGO.mix(0.5).filled())),
                        )
                        .map_err(e)?;
                    if self.text {
                        s.label("plan at t")
                            .legend(|(x, y)| Circle::new((x + 10, y), 3, EGO.mix(0.5).filled()));
                    }
                }
            }
            if frame.ego.x.is_finite() && frame.ego.y.is_finite() {
                let r = g.ego_rect(&frame.ego);
                chart
                    .draw_series(std::iter::once(Polygon::new(rect_points(&r), EGO.filled())))
                    .map_err(e)?;
            }
            if self.text {
                draw_legend(&mut chart, SeriesLabelPosition::UpperRight, 0.85, Some(14))?;
            }
        }
        Ok(())
    }
}

struct Fig4<'a> {
    input: &'a PlotInput<'a>,
    text: bool,
}

/// One time series with a name and a colour.
struct Series {
    name: String,
    color: RGBColor,
    points: Vec<(f64, f64)>,
    width: u32,
}

fn palette(i: usize) -> RGBColor {
    const P: [RGBColor; 8] = [
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
        RGBColor(255, 152, 150),
    ];
    P[i % P.len()]
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    text: bool,
    caption: &str,
    y_desc: &str,
    t_end: f64,
    series: &[Series],
) -> DResult {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for s in series {
        for &(_, v) in &s.points {
            if v.is_finite() {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
    }
    if !(lo.is_finite() && hi.is_finite()) {
        lo = 0.0;
        hi = 1.0;
    }
    let pad = ((hi - lo) * 0.08).max(0.5);
    let mut b = ChartBuilder::on(area);
    b.margin(12)
        .x_label_area_size(if text { 36 } else { 0 })
        .y_label_area_size(if text { 64 } else { 0 });
    if text {
        b.caption(caption, ("sans-serif", 20));
    }
    let mut chart = b
        .build_cartesian_2d(0.0..t_end.max(1e-3), (lo - pad)..(hi + pad))
        .map_err(e)?;
    if text {
        chart
            .configure_mesh()
            .x_desc("t (s)")
            .y_desc(y_desc)
            .label_style(("sans-serif", 15))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(e)?;
    } else {
        chart
            .plotting_area()
            .draw(&Rectangle::new(
                [(0.0, lo - pad), (t_end.max(1e-3), hi + pad)],
                BLACK.stroke_width(1),
            ))
            .map_err(e)?;
    }
    for s in series {
        let color = s.color;
        let width = s.width;
        let drawn = chart
            .draw_series(LineSeries::new(
                s.points.iter().copied().filter(|p| p.1.is_finite()),
                color.stroke_width(width),
            ))
            .map_err(e)?;
        if text && !s.name.is_empty() {
            drawn.label(s.name.clone()).legend(line_mark(color, width));
        }
    }
    if text && !series.is_empty() {
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight, 0.85, Some(14))?;
    }
    Ok(())
}

impl Figure for Fig4<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DResult {
        let PlotInput {
            rec,
            geometry: g,
            title,
            ..
        } = *self.input;
        let heading = format!("{title}: speed and position profiles");
        let root = page(root, self.text.then_some(heading.as_str()))?;
        let t_end = rec.frames.last().map_or(1.0, |f| f.t);
        let ego = |f: fn(&super::ObjSample) -> f64| -> Vec<(f64, f64)> {
            rec.frames.iter().map(|fr| (fr.t, f(&fr.ego))).collect()
        };
        let obstacles = |f: fn(&super::ObjSample) -> f64| -> Vec<Series> {
            let mut by_id: BTreeMap<u32, Vec<(f64, f64)>> = BTreeMap::new();
            for fr in &rec.frames {
                for o in &fr.obstacles {
                    by_id.entry(o.id).or_default().push((fr.t, f(o)));
                }
            }
            by_id
                .into_iter()
                .enumerate()
                .map(|(i, (id, points))| Series {
                    name: format!("obstacle {id}"),
                    color: palette(i),
                    points,
                    width: 1,
                })
                .collect()
        };
        // A car (valid car commands) adds its steering angle and its tracking error.
        let car = rec.commands.iter().any(|c| c.car.is_some());
        let panels = root.split_evenly((if car { 6 } else { 4 }, 1));
        let [a, b, c, d, rest @ ..] = panels.as_slice() else {
            return Err("expected four panels".to_string());
        };

        let mut speed = vec![
            Series {
                name: "ego vx".into(),
                color: EGO,
                points: ego(|o| o.vx),
                width: 2,
            },
            Series {
                name: "desired speed".into(),
                color: BLACK,
                points: vec![(0.0, g.desired_speed), (t_end, g.desired_speed)],
                width: 1,
            },
        ];
        speed.extend(obstacles(|o| o.vx));
        draw_panel(a, self.text, "speed", "vx (m/s)", t_end, &speed)?;

        let mut lateral = vec![Series {
            name: "ego y".into(),
            color: EGO,
            points: ego(|o| o.y),
            width: 2,
        }];
        lateral.extend(obstacles(|o| o.y));
        lateral.push(Series {
            name: "road edges".into(),
            color: BLACK,
            points: vec![(0.0, 0.0), (t_end, 0.0)],
            width: 1,
        });
        lateral.push(Series {
            name: String::new(),
            color: BLACK,
            points: vec![(0.0, g.road_width), (t_end, g.road_width)],
            width: 1,
        });
        draw_panel(b, self.text, "lateral position", "y (m)", t_end, &lateral)?;

        let mut longitudinal = vec![Series {
            name: "ego x".into(),
            color: EGO,
            points: ego(|o| o.x),
            width: 2,
        }];
        longitudinal.extend(obstacles(|o| o.x));
        draw_panel(
            c,
            self.text,
            "longitudinal position",
            "x (m)",
            t_end,
            &longitudinal,
        )?;

        let controls = vec![
            Series {
                name: "ux".into(),
                color: EGO,
                points: rec.commands.iter().map(|c| (c.t, c.ux)).collect(),
                width: 2,
            },
            Series {
                name: "uy".into(),
                color: LOWER,
                points: rec.commands.iter().map(|c| (c.t, c.uy)).collect(),
                width: 2,
            },
        ];
        draw_panel(
            d,
            self.text,
            "commanded acceleration",
            "u (m/s^2)",
            t_end,
            &controls,
        )?;
        if let [e, f] = rest {
            let steering = vec![Series {
                name: "steering angle".into(),
                color: EGO,
                points: rec
                    .commands
                    .iter()
                    .filter_map(|c| c.car.map(|k| (c.t, k[1])))
                    .collect(),
                width: 2,
            }];
            draw_panel(e, self.text, "car: steering angle", "rad", t_end, &steering)?;
            let tracking = vec![Series {
                name: "lateral error to the plan".into(),
                color: LOWER,
                points: rec.tracking_errors(),
                width: 2,
            }];
            draw_panel(f, self.text, "car: tracking error", "m", t_end, &tracking)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::tests::obj;
    use crate::report::{CommandRec, LambdaRec};

    #[test]
    fn plots_are_written_as_svg_and_png_with_the_corridor() {
        let p = Params::default();
        let mut rec = Recording::default();
        for k in 0..=1100 {
            let t = k as f64 * 0.01;
            let ego_y = if (2.0..6.0).contains(&t) { 6.0 } else { 2.0 };
            rec.frames.push(FrameRec {
                t,
                seq: k + 1,
                ego: obj(0, 20.0 * t, ego_y, 20.0),
                obstacles: vec![
                    obj(1, 60.0 + 10.0 * t, 2.0, 10.0),
                    obj(2, 30.0 + 8.0 * t, 10.0, 8.0),
                ],
            });
            rec.commands.push(CommandRec {
                t,
                seq: k + 1,
                mode: shm_types::MODE_NORMAL,
                reason: 0,
                ux: 0.1,
                uy: -0.1,
                solve_us: 50.0,
                solve_status: 1,
                iterations: 2,
                lambdas: vec![
                    LambdaRec {
                        id: 1,
                        lambda: -1,
                        source: 2,
                        reason: 6,
                    },
                    LambdaRec {
                        id: 2,
                        lambda: 1,
                        source: 2,
                        reason: 6,
                    },
                ],
                plan: (0..10)
                    .map(|i| [20.0 * t + i as f64, ego_y, 20.0, 0.0])
                    .collect(),
                controls: Vec::new(),
                dt: 0.25,
                car: None,
            });
        }
        let dir = std::env::temp_dir().join(format!("corra-plots-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let input = PlotInput {
            rec: &rec,
            params: &p,
            geometry: Geometry::from_params(&p),
            title: "test",
            snapshots: &[1.0, 5.0, 7.0, 10.0],
        };
        let files = write_all(&input, &dir).expect("plots written");
        assert_eq!(files.len(), 4);
        for f in &files {
            let len = std::fs::metadata(f).expect("file exists").len();
            assert!(len > 1000, "{} is only {len} bytes", f.display());
        }
        let png = std::fs::read(dir.join("fig3_trajectories.png")).expect("png");
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let svg = std::fs::read_to_string(dir.join("fig3_trajectories.svg")).expect("svg");
        // The corridor colours are in the SVG: both boundaries were drawn.
        assert!(
            svg.contains("#2CA02C") && svg.contains("#FF7F0E"),
            "boundaries missing"
        );
        if font().is_some() {
            assert!(svg.contains("t = 10 s"));
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn snapshot_lists_are_parsed_or_refused_with_the_reason() {
        assert_eq!(parse_snapshots("1, 5,7.5"), Ok(vec![1.0, 5.0, 7.5]));
        assert!(parse_snapshots("1,x").is_err_and(|e| e.contains("\"x\"")));
        assert!(parse_snapshots("-1").is_err());
        assert!(parse_snapshots("NaN").is_err());
        assert!(parse_snapshots("1,2,3,4,5,6,7,8,9").is_err_and(|e| e.contains("1 to 8")));
    }

    #[test]
    fn corridor_obstacles_use_the_commanded_lambda_by_id_else_the_static_rule() {
        let p = Params::default();
        let mut rec = Recording::default();
        rec.commands.push(CommandRec {
            t: 0.0,
            seq: 1,
            mode: shm_types::MODE_NORMAL,
            reason: 0,
            ux: 0.0,
            uy: 0.0,
            solve_us: 0.0,
            solve_status: 1,
            iterations: 1,
            lambdas: vec![LambdaRec {
                id: 5,
                lambda: 1,
                source: 2,
                reason: 6,
            }],
            plan: vec![],
            controls: Vec::new(),
            dt: 0.25,
            car: None,
        });
        let frame = FrameRec {
            t: 0.0,
            seq: 1,
            ego: obj(0, 0.0, 2.0, 20.0),
            // id 5 sits low (static rule: -1) but the command says +1; id 6 has no entry.
            obstacles: vec![obj(6, 40.0, 10.0, 0.0), obj(5, 50.0, 2.0, 0.0)],
        };
        let obs = corridor_obstacles(&rec, &p, 0.5, &frame);
        assert_eq!(obs.iter().map(|o| o.lambda).collect::<Vec<_>>(), vec![1, 1]);
    }
}
