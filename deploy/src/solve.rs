//! `corra solve SCENARIO.toml`: one offline solve of the CorrA problem, printed as JSON.
//!
//! The scenario file is a corra config (any subset of its sections, same keys, same
//! validation) plus two tables of its own:
//!
//! ```toml
//! [state]              # the ego's state now (road frame)
//! x = 0.0
//! y = 2.0
//! vx = 20.0
//! vy = 0.0
//!
//! [[obstacle]]         # any number up to shm_types::MAX_OBSTACLES
//! id = 1
//! x = 45.0
//! y = 10.0
//! vx = 10.0
//! vy = 0.0             # optional, default 0
//! ax = 0.0             # optional, default 0 (used by the constant-acceleration prediction)
//! lambda = 1           # optional: +1 pass below, -1 pass above; missing = the rules decide
//! ```
//!
//! With `--config BASE.toml` the scenario's config sections override the base file key by key.

use anyhow::{Context, Result, anyhow, bail};
use controller::config::Config;
use controller::lambda::{check_lambda, rules_lambda};
use controller::mpc::{Clock, Mpc, NoClock, SolveStatus};
use controller::{Obstacle, Params, State};
use serde::Deserialize;
use serde_json::json;
use shm_types::MAX_OBSTACLES;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct SolveArgs {
    /// The scenario file (a corra config plus [state] and [[obstacle]] tables).
    #[arg(value_name = "SCENARIO.toml")]
    pub scenario: PathBuf,
    /// A base corra config the scenario's sections override.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Ignore the configured time budget (solve to convergence or the iteration cap).
    #[arg(long)]
    pub no_budget: bool,
    /// Print the JSON on one line.
    #[arg(long)]
    pub compact: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct StateToml {
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObstacleToml {
    id: u32,
    x: f64,
    y: f64,
    vx: f64,
    #[serde(default)]
    vy: f64,
    #[serde(default)]
    ax: f64,
    lambda: Option<i64>,
}

/// A parsed scenario.
#[derive(Debug)]
pub struct Scenario {
    pub config: Config,
    pub state: State,
    pub obstacles: Vec<Obstacle>,
    /// Given lambdas (None = the rules decide).
    pub lambdas: Vec<Option<i8>>,
}

/// Deep merge: values of `over` replace those of `base`, tables merge key by key.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Parses scenario text; `origin` names it in errors; `base` is an optional base config text.
pub fn parse_scenario(text: &str, origin: &str, base: Option<(&str, &str)>) -> Result<Scenario> {
    let mut table: toml::Table = toml::from_str(text)
        .map_err(|e| anyhow!("scenario {origin}: {}", e.to_string().trim_end()))?;
    let state = table
        .remove("state")
        .ok_or_else(|| anyhow!("scenario {origin}: missing [state] table with x, y, vx, vy (the ego's state, m and m/s)"))?;
    let state: StateToml = state.try_into().map_err(|e: toml::de::Error| {
        anyhow!("scenario {origin}: [state]: {}", e.to_string().trim_end())
    })?;
    let obstacles: Vec<ObstacleToml> = match table.remove("obstacle") {
        None => Vec::new(),
        Some(v) => v.try_into().map_err(|e: toml::de::Error| {
            anyhow!(
                "scenario {origin}: [[obstacle]]: {}",
                e.to_string().trim_end()
            )
        })?,
    };
    let mut merged = match base {
        Some((btext, borigin)) => {
            // Validate the base on its own first for clear errors.
            Config::from_toml_str(btext, borigin)?;
            toml::from_str::<toml::Table>(btext).map_err(|e| anyhow!("config {borigin}: {e}"))?
        }
        None => toml::Table::new(),
    };
    merge(&mut merged, table);
    let cfg_text =
        toml::to_string(&merged).context("re-serialising the scenario's config sections")?;
    let config = Config::from_toml_str(&cfg_text, origin)?;

    let st = [state.x, state.y, state.vx, state.vy];
    for (name, v) in ["x", "y", "vx", "vy"].iter().zip(st) {
        if !v.is_finite() {
            bail!("scenario {origin}: [state] {name} = {v}: expected a finite number");
        }
    }
    if obstacles.len() > MAX_OBSTACLES {
        bail!(
            "scenario {origin}: {} obstacles: expected at most {MAX_OBSTACLES}",
            obstacles.len()
        );
    }
    let mut obs = Vec::with_capacity(obstacles.len());
    let mut lams = Vec::with_capacity(obstacles.len());
    for (i, o) in obstacles.iter().enumerate() {
        for (name, v) in [
            ("x", o.x),
            ("y", o.y),
            ("vx", o.vx),
            ("vy", o.vy),
            ("ax", o.ax),
        ] {
            if !v.is_finite() {
                bail!(
                    "scenario {origin}: obstacle[{i}] (id {}) {name} = {v}: expected a finite number",
                    o.id
                );
            }
        }
        if obstacles.iter().take(i).any(|p| p.id == o.id) {
            bail!(
                "scenario {origin}: obstacle[{i}] id {} repeats an earlier id: expected unique ids",
                o.id
            );
        }
        let lam = match o.lambda {
            None => None,
            Some(1) => Some(1i8),
            Some(-1) => Some(-1i8),
            Some(v) => bail!(
                "scenario {origin}: obstacle[{i}] (id {}) lambda = {v}: expected 1 (pass below) or -1 (pass above), or leave it out for the rules",
                o.id
            ),
        };
        obs.push(Obstacle {
            id: o.id,
            x: o.x,
            y: o.y,
            vx: o.vx,
            vy: o.vy,
            ax: o.ax,
        });
        lams.push(lam);
    }
    Ok(Scenario {
        config,
        state: st,
        obstacles: obs,
        lambdas: lams,
    })
}

struct WallClock(Instant);

impl Clock for WallClock {
    fn now_ns(&self) -> u64 {
        self.0.elapsed().as_nanos() as u64
    }
}

fn status_name(s: &SolveStatus) -> &'static str {
    match s {
        SolveStatus::Converged => "converged",
        SolveStatus::IterationCap => "iteration_cap",
        SolveStatus::TimeBudget => "time_budget",
        SolveStatus::Infeasible { .. } => "infeasible",
    }
}

/// Solves a scenario and returns the JSON report.
pub fn solve_json(sc: &Scenario, no_budget: bool) -> serde_json::Value {
    let p = Params::from_config(&sc.config);
    let mut rules = vec![0i8; sc.obstacles.len()];
    rules_lambda(&p, &sc.state, &sc.obstacles, &mut rules);
    let lambdas: Vec<i8> = sc
        .lambdas
        .iter()
        .zip(&rules)
        .map(|(g, r)| g.unwrap_or(*r))
        .collect();
    let check = check_lambda(&p, &sc.state, &sc.obstacles, &lambdas);
    let mut mpc = Mpc::new(&p);
    let wall = WallClock(Instant::now());
    let clock: &dyn Clock = if no_budget { &NoClock } else { &wall };
    let t0 = Instant::now();
    let (_, info) = mpc.step(&sc.state, &sc.obstacles, &lambdas, 0.0, clock);
    let solve_us = t0.elapsed().as_secs_f64() * 1e6;
    let plan = mpc.plan();
    let n = plan.n;
    let mut status = json!({ "status": status_name(&info.status) });
    if let SolveStatus::Infeasible { stage, axis } = info.status {
        status["infeasible_stage"] = json!(stage);
        status["infeasible_axis"] = json!(if axis == 0 { "ux" } else { "uy" });
    }
    let lam_json: Vec<_> = sc
        .obstacles
        .iter()
        .zip(&lambdas)
        .zip(&sc.lambdas)
        .map(|((o, l), g)| {
            json!({ "id": o.id, "lambda": l, "source": if g.is_some() { "given" } else { "rules" } })
        })
        .collect();
    let mut out = json!({
        "status": status["status"],
        "iterations": info.iterations,
        "cost": info.cost,
        "solve_us": solve_us,
        "lambda": lam_json,
        "lambda_check": match check {
            Ok(()) => "ok".to_string(),
            Err(e) => format!("{e:?}"),
        },
        "dt": p.dt,
        "n": n,
        "states": plan.states.iter().take(n + 1).collect::<Vec<_>>(),
        "controls": plan.controls.iter().take(n).collect::<Vec<_>>(),
        "bounds": plan.bounds.iter().take(n).collect::<Vec<_>>(),
    });
    if let Some(v) = status.get("infeasible_stage") {
        out["infeasible_stage"] = v.clone();
        out["infeasible_axis"] = status["infeasible_axis"].clone();
    }
    out
}

pub fn run(args: &SolveArgs) -> Result<()> {
    let origin = args.scenario.display().to_string();
    let text = std::fs::read_to_string(&args.scenario)
        .with_context(|| format!("cannot read scenario file {origin}"))?;
    let base = match &args.config {
        Some(path) => Some((
            std::fs::read_to_string(path)
                .with_context(|| format!("cannot read config file {}", path.display()))?,
            path.display().to_string(),
        )),
        None => None,
    };
    let sc = parse_scenario(
        &text,
        &origin,
        base.as_ref().map(|(t, o)| (t.as_str(), o.as_str())),
    )?;
    let out = solve_json(&sc, args.no_budget);
    let s = if args.compact {
        serde_json::to_string(&out)?
    } else {
        serde_json::to_string_pretty(&out)?
    };
    println!("{s}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const CASE_B: &str = r#"
[road]
n_lanes = 3
[state]
x = 0.0
y = 10.0
vx = 20.0
vy = 0.0
[[obstacle]]
id = 1
x = 45.0
y = 2.0
vx = 10.0
[[obstacle]]
id = 2
x = 55.0
y = 6.0
vx = 10.0
"#;

    #[test]
    fn case_b_scenario_solves_with_the_rules_lambda() {
        let sc = parse_scenario(CASE_B, "case_b", None).unwrap();
        assert_eq!(sc.obstacles.len(), 2);
        let out = solve_json(&sc, true);
        assert_eq!(out["status"], "converged");
        assert_eq!(out["lambda"][1]["lambda"], -1);
        assert_eq!(out["lambda"][1]["source"], "rules");
        assert_eq!(out["states"].as_array().unwrap().len(), 49);
        assert_eq!(out["controls"].as_array().unwrap().len(), 48);
        assert_eq!(out["bounds"][0].as_array().unwrap().len(), 4);
    }

    #[test]
    fn errors_name_the_key() {
        let e = parse_scenario("[state]\nx=0\ny=1\nvx=1\n", "s", None).unwrap_err();
        assert!(format!("{e:#}").contains("vy"), "{e:#}");
        let e = parse_scenario(
            "[state]\nx=0.0\ny=1.0\nvx=1.0\nvy=0.0\nspeed=3\n",
            "s",
            None,
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("speed"), "{e:#}");
        let e = parse_scenario(
            "[road]\nlanes=3\n[state]\nx=0.0\ny=1.0\nvx=1.0\nvy=0.0\n",
            "s",
            None,
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("lanes"), "{e:#}");
        let e = parse_scenario(
            "[state]\nx=0.0\ny=1.0\nvx=1.0\nvy=0.0\n[[obstacle]]\nid=1\nx=1.0\ny=2.0\nvx=0.0\nlambda=2\n",
            "s",
            None,
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("lambda = 2"), "{e:#}");
        let e = parse_scenario(
            "[horizon]\nsteps=500\n[state]\nx=0.0\ny=1.0\nvx=1.0\nvy=0.0\n",
            "s",
            None,
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("horizon.steps"), "{e:#}");
        let e = parse_scenario("", "s", None).unwrap_err();
        assert!(format!("{e:#}").contains("[state]"), "{e:#}");
    }

    #[test]
    fn base_config_is_overridden_key_by_key() {
        let base = "[road]\nn_lanes = 2\nlane_width = 3.5\n";
        let sc = parse_scenario(
            "[road]\nn_lanes = 3\n[state]\nx=0.0\ny=1.0\nvx=1.0\nvy=0.0\n",
            "s",
            Some((base, "base")),
        )
        .unwrap();
        assert_eq!(sc.config.road.n_lanes, 3);
        assert_eq!(sc.config.road.lane_width, 3.5);
    }

    #[test]
    fn shipped_scenarios_parse_and_solve() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/solve");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let path = e.unwrap().path();
            if path.extension().and_then(|s| s.to_str()) != Some("toml") {
                continue;
            }
            let text = std::fs::read_to_string(&path).unwrap();
            let sc = parse_scenario(&text, &path.display().to_string(), None).unwrap();
            let out = solve_json(&sc, true);
            assert!(out["status"].is_string(), "{}", path.display());
            n += 1;
        }
        assert!(n >= 4, "only {n} scenarios in {}", dir.display());
    }

    proptest! {
        #[test]
        fn arbitrary_text_never_panics(s in "\\PC{0,300}") {
            let _ = parse_scenario(&s, "fuzz", None);
        }

        #[test]
        fn structured_garbage_never_panics(
            keys in proptest::collection::vec(
                (prop_oneof![Just("state"), Just("obstacle"), Just("road"), Just("horizon")],
                 prop_oneof![Just("x"), Just("y"), Just("vx"), Just("vy"), Just("id"), Just("lambda"), Just("steps"), Just("n_lanes")],
                 prop_oneof![Just("1"), Just("-1"), Just("1e400"), Just("nan"), Just("\"a\""), Just("0.5"), Just("99999999999")]),
                0..12)
        ) {
            let mut text = String::new();
            for (t, k, v) in keys {
                if t == "obstacle" {
                    text.push_str(&format!("[[{t}]]\n{k} = {v}\n"));
                } else {
                    text.push_str(&format!("[{t}]\n{k} = {v}\n"));
                }
            }
            if let Ok(sc) = parse_scenario(&text, "fuzz", None) {
                let _ = solve_json(&sc, true);
            }
        }
    }
}
