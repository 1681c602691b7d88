//! The experiment's plots (SVG + PNG from one drawing routine, with the scaffolding of
//! `crate::plotting`): speed profiles CorrA vs baseline for the first scenes, and the solve
//! time per horizon (p50 and p99 bars).

use super::RunResult;
use crate::plotting::{DResult, Figure, draw_legend, e, font, line_mark, page, write_figure};
use anyhow::Result;
use plotters::coord::Shift;
use plotters::prelude::*;
use serde_json::Value;
use std::path::{Path, PathBuf};

const CORRA: RGBColor = RGBColor(31, 119, 180);
const BASE: RGBColor = RGBColor(214, 39, 40);

struct Speeds<'a> {
    scenes: Vec<(usize, &'a RunResult, &'a RunResult)>,
    vdx: f64,
    text: bool,
}

impl Figure for Speeds<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DResult {
        let root = page(root, None)?;
        let rows = self.scenes.len().max(1);
        let panels = root.split_evenly((rows, 1));
        for (panel, (idx, c, b)) in panels.iter().zip(&self.scenes) {
            let t_end =
                c.t.last()
                    .copied()
                    .unwrap_or(1.0)
                    .max(b.t.last().copied().unwrap_or(1.0));
            let vmax = c.vx.iter().chain(&b.vx).fold(self.vdx, |m, v| m.max(*v)) + 2.0;
            let vmin =
                c.vx.iter()
                    .chain(&b.vx)
                    .fold(self.vdx, |m, v| m.min(*v))
                    .min(0.0_f64.max(self.vdx - 20.0))
                    - 1.0;
            let mut cb = ChartBuilder::on(panel);
            cb.margin(10);
            if self.text {
                cb.caption(
                    format!("scene {idx}: speed (m/s) over time (s)"),
                    ("sans-serif", 18),
                )
                .x_label_area_size(30)
                .y_label_area_size(45);
            }
            let mut ch = cb.build_cartesian_2d(0.0..t_end, vmin..vmax).map_err(e)?;
            if self.text {
                ch.configure_mesh().draw().map_err(e)?;
            }
            ch.draw_series(LineSeries::new(
                [(0.0, self.vdx), (t_end, self.vdx)],
                BLACK.mix(0.4),
            ))
            .map_err(e)?;
            let s = ch
                .draw_series(LineSeries::new(
                    c.t.iter().copied().zip(c.vx.iter().copied()),
                    CORRA.stroke_width(2),
                ))
                .map_err(e)?;
            if self.text {
                s.label("CorrA").legend(line_mark(CORRA, 2));
            }
            let s = ch
                .draw_series(LineSeries::new(
                    b.t.iter().copied().zip(b.vx.iter().copied()),
                    BASE.stroke_width(2),
                ))
                .map_err(e)?;
            if self.text {
                s.label("baseline (potential field)")
                    .legend(line_mark(BASE, 2));
                draw_legend(&mut ch, SeriesLabelPosition::LowerRight, 0.8, None)?;
            }
        }
        Ok(())
    }
}

struct SolveBars<'a> {
    rows: &'a [Value],
    text: bool,
}

impl Figure for SolveBars<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> DResult {
        let root = page(root, None)?;
        let panels = root.split_evenly((1, 2));
        for (panel, key) in panels.iter().zip(["p50_ms", "p99_ms"]) {
            let get = |planner: &str, n: usize| {
                self.rows
                    .iter()
                    .find(|r| r["planner"] == planner && r["n"] == n)
                    .and_then(|r| r[key].as_f64())
                    .unwrap_or(0.0)
            };
            let ymax = super::HORIZONS
                .iter()
                .flat_map(|n| [get("corra", *n), get("baseline", *n)])
                .fold(1e-6, f64::max)
                * 1.15;
            let mut cb = ChartBuilder::on(panel);
            cb.margin(15);
            if self.text {
                cb.caption(
                    format!(
                        "solve time {} (ms) by horizon N",
                        key.trim_end_matches("_ms")
                    ),
                    ("sans-serif", 18),
                )
                .x_label_area_size(35)
                .y_label_area_size(55);
            }
            let mut ch = cb.build_cartesian_2d(0.0..4.0, 0.0..ymax).map_err(e)?;
            if self.text {
                ch.configure_mesh()
                    .disable_x_mesh()
                    .x_labels(9)
                    .x_label_formatter(&|x: &f64| {
                        let i = x.floor();
                        if (x - i - 0.5).abs() > 1e-6 {
                            return String::new();
                        }
                        super::HORIZONS
                            .get(i as usize)
                            .map(|n| format!("N = {n}"))
                            .unwrap_or_default()
                    })
                    .draw()
                    .map_err(e)?;
            }
            for (i, n) in super::HORIZONS.iter().enumerate() {
                let x = i as f64;
                let c = get("corra", *n);
                let b = get("baseline", *n);
                ch.draw_series([Rectangle::new(
                    [(x + 0.15, 0.0), (x + 0.48, c)],
                    CORRA.filled(),
                )])
                .map_err(e)?;
                ch.draw_series([Rectangle::new(
                    [(x + 0.52, 0.0), (x + 0.85, b)],
                    BASE.filled(),
                )])
                .map_err(e)?;
            }
            if self.text {
                ch.draw_series([Text::new(
                    "blue: CorrA   red: baseline",
                    (0.1, ymax * 0.95),
                    ("sans-serif", 15),
                )])
                .map_err(e)?;
            }
        }
        Ok(())
    }
}

/// Writes `speed_profiles.{svg,png}` (up to 4 scenes) and `solve_times.{svg,png}`.
pub fn write(
    dir: &Path,
    runs: &[(usize, bool, RunResult)],
    solve: &[Value],
    vdx: f64,
) -> Result<Vec<PathBuf>> {
    let text = font().is_some();
    if !text {
        eprintln!(
            "corra experiment: no font file found (install fonts-dejavu-core): plots without text"
        );
    }
    let mut scenes = Vec::new();
    for (idx, corra, r) in runs.iter().filter(|r| r.1) {
        if let Some((_, _, b)) = runs.iter().find(|q| q.0 == *idx && !q.1) {
            let _ = corra;
            scenes.push((*idx, r, b));
        }
        if scenes.len() == 4 {
            break;
        }
    }
    let mut out = Vec::new();
    let h = 330 * scenes.len().max(1) as u32;
    out.extend(write_figure(
        dir,
        "speed_profiles",
        (1200, h),
        &Speeds { scenes, vdx, text },
    )?);
    out.extend(write_figure(
        dir,
        "solve_times",
        (1400, 600),
        &SolveBars { rows: solve, text },
    )?);
    Ok(out)
}
