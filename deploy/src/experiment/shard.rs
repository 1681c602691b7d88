//! Sharded sweeps: `corra experiment --shard I/N` writes, next to its usual outputs, the
//! per-scene records a merge needs (`shard_records.json`: every closed loop's per-command
//! series, the Table II samples, the Table I outcomes); `corra experiment merge` checks
//! that the shards form one whole sweep and writes the outputs of the unsharded run from
//! the union of their records (`report`, the function the unsharded run uses).
//!
//! Floating-point values are stored as their shortest round-trip decimal text (Rust's
//! `Display`, parsed back exactly by `str::parse`), so the merged figures are bit-identical
//! to the unsharded run's; JSON numbers would go through serde_json's float parser, which
//! can be one ulp off.

use super::{
    LambdaOutcome, MergeArgs, ProviderOutcomes, RunResult, SceneRecord, Shard, StepCounts, Sweep,
    TrackingStats, fnv1a, report, write_outputs,
};
use anyhow::{Context, Result, anyhow, bail};
use serde_json::{Map, Value, json};
use std::path::{Path, PathBuf};

/// The records file of a shard, in its output folder.
pub const RECORDS: &str = "shard_records.json";
const FORMAT: &str = "corra-experiment-shard-records-1";

fn f(v: f64) -> Value {
    Value::String(v.to_string())
}

fn fs(v: &[f64]) -> Value {
    Value::Array(v.iter().map(|x| f(*x)).collect())
}

fn field<'a>(v: &'a Value, key: &str) -> Result<&'a Value> {
    v.get(key).ok_or_else(|| anyhow!("missing field {key:?}"))
}

fn get_f(v: &Value, key: &str) -> Result<f64> {
    parse_f(field(v, key)?).with_context(|| format!("field {key:?}"))
}

fn parse_f(v: &Value) -> Result<f64> {
    v.as_str()
        .and_then(|t| t.parse::<f64>().ok())
        .ok_or_else(|| anyhow!("expected a number as text, found {v}"))
}

fn get_fs(v: &Value, key: &str) -> Result<Vec<f64>> {
    array(v, key)?
        .iter()
        .map(parse_f)
        .collect::<Result<_>>()
        .with_context(|| format!("field {key:?}"))
}

fn get_u(v: &Value, key: &str) -> Result<u64> {
    field(v, key)?
        .as_u64()
        .ok_or_else(|| anyhow!("field {key:?}: expected an integer >= 0"))
}

fn get_us(v: &Value, key: &str) -> Result<Vec<u64>> {
    array(v, key)?
        .iter()
        .map(|x| {
            x.as_u64()
                .ok_or_else(|| anyhow!("field {key:?}: expected integers >= 0"))
        })
        .collect()
}

fn get_b(v: &Value, key: &str) -> Result<bool> {
    field(v, key)?
        .as_bool()
        .ok_or_else(|| anyhow!("field {key:?}: expected true or false"))
}

fn get_s<'a>(v: &'a Value, key: &str) -> Result<&'a str> {
    field(v, key)?
        .as_str()
        .ok_or_else(|| anyhow!("field {key:?}: expected a string"))
}

fn array<'a>(v: &'a Value, key: &str) -> Result<&'a Vec<Value>> {
    field(v, key)?
        .as_array()
        .ok_or_else(|| anyhow!("field {key:?}: expected an array"))
}

fn u32s(v: &[u64], key: &str) -> Result<Vec<u32>> {
    v.iter()
        .map(|x| u32::try_from(*x).map_err(|_| anyhow!("field {key:?}: {x} is not a u32")))
        .collect()
}

fn sweep_to_json(s: &Sweep) -> Value {
    json!({
        "runs": s.runs, "seed": s.seed, "providers": s.providers, "duration_s": f(s.duration),
        "period_s": f(s.period), "table2_every": s.table2_every, "llm_scenes": s.llm_scenes,
        "hold_s": f(s.hold), "dt": f(s.dt), "n": s.n, "desired_speed": f(s.vdx),
        "identity": s.identity,
    })
}

fn sweep_from_json(v: &Value) -> Result<Sweep> {
    Ok(Sweep {
        runs: get_u(v, "runs")? as usize,
        seed: get_u(v, "seed")?,
        providers: array(v, "providers")?
            .iter()
            .map(|p| p.as_str().map(String::from))
            .collect::<Option<_>>()
            .ok_or_else(|| anyhow!("field \"providers\": expected strings"))?,
        duration: get_f(v, "duration_s")?,
        period: get_f(v, "period_s")?,
        table2_every: get_u(v, "table2_every")? as usize,
        llm_scenes: get_u(v, "llm_scenes")? as usize,
        hold: get_f(v, "hold_s")?,
        dt: get_f(v, "dt")?,
        n: get_u(v, "n")? as usize,
        vdx: get_f(v, "desired_speed")?,
        identity: get_s(v, "identity")?.to_string(),
    })
}

fn run_to_json(r: &RunResult) -> Value {
    json!({
        "t": fs(&r.t), "x": fs(&r.x), "y": fs(&r.y), "vx": fs(&r.vx), "solve_s": fs(&r.solve_s),
        "iterations": r.iterations, "status": r.status, "mrm": r.mrm,
        "infeasible_steps": r.infeasible_steps, "cap_steps": r.cap_steps, "mrm_steps": r.mrm_steps,
        "first_collision": r.first_collision.map(|c| json!({"t": f(c.0), "obstacle": c.1, "from_behind": c.2})),
        "collision_steps": r.collision_steps, "min_gap": f(r.min_gap),
        "time_to_pass": r.time_to_pass.map(f),
        "mean_speed_deficit": f(r.mean_speed_deficit), "mean_speed": f(r.mean_speed),
        "tracking": r.tracking.map(|t| json!({
            "lateral_p99": f(t.lateral_p99), "heading_p99": f(t.heading_p99),
            "lateral_max": f(t.lateral_max), "steer_rate_share": f(t.steer_rate_share),
            "invalid_commands": t.invalid_commands,
        })),
    })
}

fn run_from_json(v: &Value) -> Result<RunResult> {
    let first_collision = match field(v, "first_collision")? {
        Value::Null => None,
        c => Some((
            get_f(c, "t")?,
            u32s(&[get_u(c, "obstacle")?], "obstacle")?[0],
            get_b(c, "from_behind")?,
        )),
    };
    let time_to_pass = match field(v, "time_to_pass")? {
        Value::Null => None,
        t => Some(parse_f(t).context("field \"time_to_pass\"")?),
    };
    Ok(RunResult {
        t: get_fs(v, "t")?,
        x: get_fs(v, "x")?,
        y: get_fs(v, "y")?,
        vx: get_fs(v, "vx")?,
        solve_s: get_fs(v, "solve_s")?,
        iterations: u32s(&get_us(v, "iterations")?, "iterations")?,
        status: u32s(&get_us(v, "status")?, "status")?,
        mrm: array(v, "mrm")?
            .iter()
            .map(Value::as_bool)
            .collect::<Option<_>>()
            .ok_or_else(|| anyhow!("field \"mrm\": expected true or false"))?,
        infeasible_steps: get_u(v, "infeasible_steps")?,
        cap_steps: get_u(v, "cap_steps")?,
        mrm_steps: get_u(v, "mrm_steps")?,
        first_collision,
        collision_steps: get_u(v, "collision_steps")?,
        min_gap: get_f(v, "min_gap")?,
        time_to_pass,
        mean_speed_deficit: get_f(v, "mean_speed_deficit")?,
        mean_speed: get_f(v, "mean_speed")?,
        tracking: match v.get("tracking") {
            None | Some(Value::Null) => None,
            Some(t) => Some(TrackingStats {
                lateral_p99: get_f(t, "lateral_p99")?,
                heading_p99: get_f(t, "heading_p99")?,
                lateral_max: get_f(t, "lateral_max")?,
                steer_rate_share: get_f(t, "steer_rate_share")?,
                invalid_commands: get_u(t, "invalid_commands")?,
            }),
        },
    })
}

fn scene_to_json(s: &SceneRecord) -> Value {
    json!({
        "index": s.index, "lanes": s.lanes, "obstacles": s.obstacles, "density": s.density,
        "corra": run_to_json(&s.corra), "baseline": run_to_json(&s.baseline),
        "horizon_counts": s.horizon_counts.iter().map(|(n, c)| json!({
            "n": n, "commands": c.commands, "iteration_cap": c.iteration_cap,
            "infeasible": c.infeasible, "minimum_risk": c.minimum_risk,
        })).collect::<Vec<_>>(),
        "shadow_times": s.shadow_times.iter().map(|t| fs(t)).collect::<Vec<_>>(),
        "shadow_iters": s.shadow_iters,
    })
}

fn scene_from_json(v: &Value) -> Result<SceneRecord> {
    let index = get_u(v, "index")? as usize;
    let inner = || -> Result<SceneRecord> {
        Ok(SceneRecord {
            index,
            lanes: u32s(&[get_u(v, "lanes")?], "lanes")?[0],
            obstacles: get_u(v, "obstacles")? as usize,
            density: get_s(v, "density")?.to_string(),
            corra: run_from_json(field(v, "corra")?).context("corra")?,
            baseline: run_from_json(field(v, "baseline")?).context("baseline")?,
            horizon_counts: array(v, "horizon_counts")?
                .iter()
                .map(|c| {
                    Ok((
                        get_u(c, "n")? as usize,
                        StepCounts {
                            commands: get_u(c, "commands")?,
                            iteration_cap: get_u(c, "iteration_cap")?,
                            infeasible: get_u(c, "infeasible")?,
                            minimum_risk: get_u(c, "minimum_risk")?,
                        },
                    ))
                })
                .collect::<Result<_>>()?,
            shadow_times: array(v, "shadow_times")?
                .iter()
                .map(|t| {
                    t.as_array()
                        .ok_or_else(|| anyhow!("field \"shadow_times\": expected arrays"))?
                        .iter()
                        .map(parse_f)
                        .collect::<Result<_>>()
                })
                .collect::<Result<_>>()?,
            shadow_iters: array(v, "shadow_iters")?
                .iter()
                .map(|t| {
                    let w: Vec<u64> = t
                        .as_array()
                        .and_then(|a| a.iter().map(Value::as_u64).collect())
                        .ok_or_else(|| anyhow!("field \"shadow_iters\": expected integers"))?;
                    u32s(&w, "shadow_iters")
                })
                .collect::<Result<_>>()?,
        })
    };
    inner().with_context(|| format!("scene {index}"))
}

fn outcome_to_json(scene: usize, o: &LambdaOutcome) -> Value {
    json!({
        "scene": scene, "lanes": o.lanes, "obstacles": o.obstacles, "valid": o.valid,
        "latency_ms": f(o.latency_ms), "agrees": o.agrees, "check_ok": o.check_ok,
        "collisions": o.collisions, "reason": o.reason,
    })
}

fn outcome_from_json(v: &Value) -> Result<(usize, LambdaOutcome)> {
    let collisions = match field(v, "collisions")? {
        Value::Null => None,
        c => Some(
            c.as_u64()
                .ok_or_else(|| anyhow!("field \"collisions\": expected an integer >= 0"))?,
        ),
    };
    Ok((
        get_u(v, "scene")? as usize,
        LambdaOutcome {
            lanes: get_u(v, "lanes")? as usize,
            obstacles: get_u(v, "obstacles")? as usize,
            valid: get_b(v, "valid")?,
            latency_ms: get_f(v, "latency_ms")?,
            agrees: get_b(v, "agrees")?,
            check_ok: get_b(v, "check_ok")?,
            collisions,
            reason: get_s(v, "reason")?.to_string(),
        },
    ))
}

/// Writes the shard's records into `dir` and returns the `shard` object of its
/// results.json: which shard of which sweep, its scenes, and the records file with the
/// FNV-1a hash of its text (a merge refuses a records file that does not match it).
pub fn write_records(
    dir: &Path,
    sweep: &Sweep,
    shard: Shard,
    records: &[SceneRecord],
    lambda: &[ProviderOutcomes],
) -> Result<Value> {
    let body = json!({
        "format": FORMAT,
        "sweep": sweep_to_json(sweep),
        "shard": {"index": shard.index, "count": shard.count},
        "scenes": records.iter().map(scene_to_json).collect::<Vec<_>>(),
        "lambda": lambda.iter().map(|p| json!({
            "provider": p.provider,
            "outcomes": p.outcomes.iter().map(|(i, o)| outcome_to_json(*i, o)).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
    })
    .to_string();
    let path = dir.join(RECORDS);
    std::fs::write(&path, &body).with_context(|| format!("writing {}", path.display()))?;
    Ok(json!({
        "index": shard.index,
        "count": shard.count,
        "scenes": records.iter().map(|s| s.index).collect::<Vec<_>>(),
        "sweep": sweep.identity,
        "records": RECORDS,
        "records_fnv1a": format!("{:016x}", fnv1a(body.as_bytes())),
    }))
}

/// One shard's folder, read back.
struct Loaded {
    dir: PathBuf,
    shard: Shard,
    /// results.json's `settings`, to name what differs between sweeps.
    settings: Value,
    sweep: Sweep,
    scenes: Vec<SceneRecord>,
    lambda: Vec<ProviderOutcomes>,
}

fn load(dir: &Path) -> Result<Loaded> {
    let rpath = dir.join("results.json");
    let text = std::fs::read_to_string(&rpath)
        .with_context(|| format!("reading {} (a shard's output folder)", rpath.display()))?;
    let results: Value = serde_json::from_str(&text)
        .with_context(|| format!("{}: expected JSON", rpath.display()))?;
    let sh = results.get("shard").filter(|v| v.is_object()).ok_or_else(|| {
        anyhow!(
            "{}: not a shard's results (no \"shard\" object; expected the output of corra experiment --shard I/N)",
            rpath.display()
        )
    })?;
    let meta = || -> Result<(Shard, String, String, String)> {
        Ok((
            Shard {
                index: get_u(sh, "index")? as usize,
                count: get_u(sh, "count")? as usize,
            },
            get_s(sh, "sweep")?.to_string(),
            get_s(sh, "records")?.to_string(),
            get_s(sh, "records_fnv1a")?.to_string(),
        ))
    };
    let (shard, identity, records, fnv) =
        meta().with_context(|| format!("{}: shard", rpath.display()))?;
    if records.contains(['/', '\\']) || records.starts_with('.') {
        bail!(
            "{}: shard.records {records:?}: expected a file name in the same folder",
            rpath.display()
        );
    }
    let path = dir.join(&records);
    let body =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let actual = format!("{:016x}", fnv1a(body.as_bytes()));
    if actual != fnv {
        bail!(
            "{}: FNV-1a {actual}, but {} names {fnv}: the records file was changed or comes from another run",
            path.display(),
            rpath.display()
        );
    }
    let v: Value = serde_json::from_str(&body)
        .with_context(|| format!("{}: expected JSON", path.display()))?;
    let parse = || -> Result<Loaded> {
        if get_s(&v, "format")? != FORMAT {
            bail!("format {:?}: expected {FORMAT:?}", get_s(&v, "format")?);
        }
        let sweep = sweep_from_json(field(&v, "sweep")?).context("sweep")?;
        let s = field(&v, "shard")?;
        let inner = Shard {
            index: get_u(s, "index")? as usize,
            count: get_u(s, "count")? as usize,
        };
        if sweep.identity != identity || inner != shard {
            bail!("its sweep or shard differs from results.json's");
        }
        let scenes = array(&v, "scenes")?
            .iter()
            .map(scene_from_json)
            .collect::<Result<Vec<_>>>()?;
        let lambda = array(&v, "lambda")?
            .iter()
            .map(|p| {
                Ok(ProviderOutcomes {
                    provider: get_s(p, "provider")?.to_string(),
                    outcomes: array(p, "outcomes")?
                        .iter()
                        .map(outcome_from_json)
                        .collect::<Result<_>>()?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Loaded {
            dir: dir.to_path_buf(),
            shard,
            settings: results.get("settings").cloned().unwrap_or(Value::Null),
            sweep,
            scenes,
            lambda,
        })
    };
    parse().with_context(|| format!("{}", path.display()))
}

/// The keys of two results.json `settings` that differ.
fn differing(a: &Value, b: &Value) -> Vec<String> {
    let empty = Map::new();
    let (a, b) = (
        a.as_object().unwrap_or(&empty),
        b.as_object().unwrap_or(&empty),
    );
    let mut keys: Vec<String> = a
        .keys()
        .chain(b.keys())
        .filter(|k| a.get(*k) != b.get(*k))
        .cloned()
        .collect();
    keys.sort();
    keys.dedup();
    keys
}

/// `corra experiment merge`: checks that the folders are the N shards of one sweep, each
/// once, and writes the unsharded outputs into `--out`. Returns the tables' text.
pub fn merge(m: &MergeArgs) -> Result<String> {
    let shards = m.dirs.iter().map(|d| load(d)).collect::<Result<Vec<_>>>()?;
    let Some(first) = shards.first() else {
        bail!("merge: expected the output folders of the shards");
    };
    for s in &shards {
        if s.sweep.identity != first.sweep.identity {
            let keys = differing(&first.settings, &s.settings);
            let what = if keys.is_empty() {
                "the same settings, so the config or the generated scenes differ".to_string()
            } else {
                format!("settings differ: {}", keys.join(", "))
            };
            bail!(
                "{} and {} are shards of different sweeps ({} vs {}; {what}): expected the shards of one corra experiment with the same seed, runs, options and config",
                first.dir.display(),
                s.dir.display(),
                first.sweep.identity,
                s.sweep.identity
            );
        }
        if s.shard.count != first.shard.count {
            bail!(
                "{} is shard {}/{} but {} is shard {}/{}: expected one shard count",
                first.dir.display(),
                first.shard.index,
                first.shard.count,
                s.dir.display(),
                s.shard.index,
                s.shard.count
            );
        }
    }
    let count = first.shard.count;
    let mut seen: Vec<Option<&Path>> = vec![None; count];
    for s in &shards {
        match seen.get_mut(s.shard.index) {
            Some(Some(prev)) => bail!(
                "shard {}/{count} given twice: {} and {}",
                s.shard.index,
                prev.display(),
                s.dir.display()
            ),
            Some(slot) => *slot = Some(&s.dir),
            None => bail!(
                "{}: shard {}/{count}: expected an index below {count}",
                s.dir.display(),
                s.shard.index
            ),
        }
    }
    let missing: Vec<String> = seen
        .iter()
        .enumerate()
        .filter(|(_, d)| d.is_none())
        .map(|(i, _)| format!("{i}/{count}"))
        .collect();
    if !missing.is_empty() {
        bail!(
            "missing shard(s) {} of sweep {}: expected all of 0/{count} .. {}/{count}",
            missing.join(", "),
            first.sweep.identity,
            count - 1
        );
    }
    let providers: Vec<&str> = first.lambda.iter().map(|p| p.provider.as_str()).collect();
    for s in &shards {
        let mine: Vec<&str> = s.lambda.iter().map(|p| p.provider.as_str()).collect();
        if mine != providers {
            bail!(
                "{} ran the lambda providers {mine:?} but {} ran {providers:?} (a provider skipped on one host?): expected the same on every shard",
                s.dir.display(),
                first.dir.display()
            );
        }
    }

    let sweep = first.sweep.clone();
    let mut scenes: Vec<SceneRecord> = Vec::new();
    let mut lambda: Vec<ProviderOutcomes> = providers
        .iter()
        .map(|p| ProviderOutcomes {
            provider: p.to_string(),
            outcomes: Vec::new(),
        })
        .collect();
    for s in shards.iter() {
        for r in &s.scenes {
            if !s.shard.has(r.index) {
                bail!(
                    "{}: scene {} is not in shard {}/{count}",
                    s.dir.display(),
                    r.index,
                    s.shard.index
                );
            }
        }
        scenes.extend(s.scenes.iter().cloned());
        for (all, mine) in lambda.iter_mut().zip(&s.lambda) {
            all.outcomes.extend(mine.outcomes.iter().cloned());
        }
    }
    scenes.sort_by_key(|s| s.index);
    let indices: Vec<usize> = scenes.iter().map(|s| s.index).collect();
    if indices != (0..sweep.runs).collect::<Vec<_>>() {
        bail!(
            "the shards hold scenes {indices:?}: expected each of 0..{} once",
            sweep.runs
        );
    }
    for p in &mut lambda {
        p.outcomes.sort_by_key(|(i, _)| *i);
    }

    // A folder that does not exist yet is no shard's.
    let out_abs = m.out.canonicalize().ok();
    for s in &shards {
        if out_abs.is_some() && s.dir.canonicalize().ok() == out_abs {
            bail!(
                "--out {}: is the shard folder {}; expected a folder of its own",
                m.out.display(),
                s.dir.display()
            );
        }
    }
    std::fs::create_dir_all(m.out.join("scenarios"))
        .with_context(|| format!("creating {}", m.out.display()))?;
    for s in &shards {
        for r in &s.scenes {
            let name = format!("scene_{:03}.toml", r.index);
            let from = s.dir.join("scenarios").join(&name);
            let to = m.out.join("scenarios").join(&name);
            std::fs::copy(&from, &to)
                .with_context(|| format!("copying {} to {}", from.display(), to.display()))?;
        }
    }
    let footer = format!("merged from {count} shards of sweep {}", sweep.identity);
    write_outputs(&m.out, report(&sweep, &scenes, &lambda), &footer)
}
