//! `corra experiment --quick`: the outputs exist and agree with each other (JSON vs CSV,
//! tables vs per-run rows), counts are sane, the generated scenes load with the simulator's
//! parser, and bad options are refused with a message naming them.

use serde_json::Value;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn corra() -> Command {
    Command::new(env!("CARGO_BIN_EXE_corra"))
}

fn csv(path: &Path) -> Vec<HashMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let head: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    lines
        .map(|l| {
            // Only the last column (lambda.csv's reason) may be quoted text with commas.
            let mut cells: Vec<String> = l.splitn(head.len(), ',').map(String::from).collect();
            assert_eq!(cells.len(), head.len(), "{}: {l}", path.display());
            let last = cells.pop().unwrap();
            cells.push(last.trim_matches('"').to_string());
            head.iter().cloned().zip(cells).collect()
        })
        .collect()
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

/// serde_json's float parsing is correct to about 1 ulp, not exactly round-trip.
fn same(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= 4.0 * f64::EPSILON * a.abs().max(b.abs())
}

#[test]
fn quick_experiment_outputs_are_consistent() {
    let out = std::env::temp_dir().join(format!("corra-experiment-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let res = corra()
        .args(["experiment", "--quick", "--seed", "7", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&res.stdout);
    assert!(
        res.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&res.stderr)
    );
    for t in ["Table I", "Table II", "Fig. 4"] {
        assert!(stdout.contains(t), "{t} missing from:\n{stdout}");
    }
    for f in [
        "runs.csv",
        "solve_times.csv",
        "lambda.csv",
        "profiles.csv",
        "results.json",
        "tables.txt",
        "speed_profiles.svg",
        "speed_profiles.png",
        "solve_times.svg",
        "solve_times.png",
    ] {
        let p = out.join(f);
        let len = std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
        assert!(len > 0, "{} missing or empty", p.display());
    }
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let runs_n = json["settings"]["runs"].as_u64().unwrap() as usize;
    assert_eq!(runs_n, 2);

    // Generated scenes: loadable by the simulator's parser, within the generator's ranges.
    let mut lanes_of = HashMap::new();
    for i in 0..runs_n {
        let p: PathBuf = out.join("scenarios").join(format!("scene_{i:03}.toml"));
        let s = vicon_ingest::scenario::Scenario::load(&p).unwrap();
        assert!((2..=4).contains(&s.road.n_lanes), "{}", p.display());
        assert!((5..=9).contains(&s.obstacles.len()), "{}", p.display());
        lanes_of.insert(i.to_string(), s.road.n_lanes);
    }

    // Per-run rows: CSV == JSON, integer collision counts, both planners on every scene.
    let rows = csv(&out.join("runs.csv"));
    let jruns = json["runs"].as_array().unwrap();
    assert_eq!(rows.len(), 2 * runs_n);
    assert_eq!(jruns.len(), rows.len());
    for (r, j) in rows.iter().zip(jruns) {
        assert_eq!(r["scene"], j["scene"].to_string());
        assert_eq!(r["planner"], j["planner"].as_str().unwrap());
        assert_eq!(r["lanes"], lanes_of[&r["scene"]].to_string());
        for k in [
            "mean_speed_deficit",
            "mean_speed",
            "min_gap",
            "solve_p50_ms",
        ] {
            let c: f64 = r[k].parse().unwrap();
            assert!(same(c, num(&j[k])), "{k}: csv {c} json {}", j[k]);
        }
        let steps: u64 = r["collision_steps"].parse().expect("an integer >= 0");
        assert_eq!(Some(steps), j["collision_steps"].as_u64());
        assert_eq!(r["collided"], (steps > 0).to_string());
        let deficit: f64 = r["mean_speed_deficit"].parse().unwrap();
        assert!(deficit >= 0.0 && deficit.is_finite());
    }
    for scene in 0..runs_n {
        for planner in ["corra", "baseline"] {
            assert_eq!(
                rows.iter()
                    .filter(|r| r["scene"] == scene.to_string() && r["planner"] == planner)
                    .count(),
                1
            );
        }
    }

    // Fig. 4 summary from the rows.
    for f in json["fig4"].as_array().unwrap() {
        let planner = f["planner"].as_str().unwrap();
        let mine: Vec<_> = rows.iter().filter(|r| r["planner"] == planner).collect();
        let collided = mine.iter().filter(|r| r["collided"] == "true").count() as u64;
        assert_eq!(f["collided_runs"].as_u64(), Some(collided), "{planner}");
        let steps: u64 = mine
            .iter()
            .map(|r| r["collision_steps"].parse::<u64>().unwrap())
            .sum();
        assert_eq!(f["collision_steps"].as_u64(), Some(steps));
        let mean = mine
            .iter()
            .map(|r| r["mean_speed_deficit"].parse::<f64>().unwrap())
            .sum::<f64>()
            / mine.len() as f64;
        assert!((num(&f["mean_speed_deficit"]) - mean).abs() <= 1e-12 * mean.max(1.0));
    }

    // Table I: the rules' success is computed from the per-scene checks.
    let lrows = csv(&out.join("lambda.csv"));
    let rules: Vec<_> = lrows.iter().filter(|r| r["provider"] == "rules").collect();
    assert_eq!(rules.len(), runs_n);
    let t1 = json["table1_lambda"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["provider"] == "rules")
        .unwrap();
    let success = rules.iter().filter(|r| r["success"] == "true").count() as u64;
    assert_eq!(t1["success"].as_u64(), Some(success));
    assert_eq!(t1["scenes"].as_u64(), Some(runs_n as u64));
    let (valid, check) = (
        t1["valid"].as_u64().unwrap(),
        t1["check_ok"].as_u64().unwrap(),
    );
    assert!(success <= check && check <= valid && valid <= runs_n as u64);
    assert!((num(&t1["success_rate"]) - success as f64 / runs_n as f64).abs() < 1e-12);
    for r in &rules {
        // Success means: checked ok and the held-vector closed loop had no collision.
        let ok = r["check_ok"] == "true" && r["collision_steps"] == "0";
        assert_eq!(r["success"], ok.to_string(), "{r:?}");
    }

    // Table II: 4 horizons x 2 planners, CSV == JSON, ordered quantiles.
    let srows = csv(&out.join("solve_times.csv"));
    let js = json["table2_solve"].as_array().unwrap();
    assert_eq!(srows.len(), 8);
    for r in &srows {
        let j = js
            .iter()
            .find(|j| {
                j["planner"] == r["planner"].as_str() && j["n"] == r["n"].parse::<u64>().unwrap()
            })
            .unwrap();
        let (p50, p99, mx): (f64, f64, f64) = (
            r["p50_ms"].parse().unwrap(),
            r["p99_ms"].parse().unwrap(),
            r["max_ms"].parse().unwrap(),
        );
        assert!(same(p50, num(&j["p50_ms"])), "{p50} vs {}", j["p50_ms"]);
        assert!(0.0 < p50 && p50 <= p99 && p99 <= mx, "{r:?}");
        let (i50, i99): (f64, f64) = (
            r["iterations_p50"].parse().unwrap(),
            r["iterations_p99"].parse().unwrap(),
        );
        assert!(1.0 <= i50 && i50 <= i99, "{r:?}");
        assert!(
            same(i99, num(&j["iterations_p99"])),
            "{i99} vs {}",
            j["iterations_p99"]
        );
        assert!(r["samples"].parse::<u64>().unwrap() > 0);
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn bad_options_are_refused_by_name() {
    for (args, needle) in [
        (vec!["--runs", "0"], "--runs"),
        (vec!["--providers", "nonesuch"], "nonesuch"),
        (vec!["--duration", "nan"], "--duration"),
        (vec!["--period-ms", "0.5"], "--period-ms"),
        (vec!["--threads", "0"], "--threads"),
        (vec!["--runs", "3", "--shard", "3/3"], "--shard"),
        (vec!["--runs", "3", "--shard", "0/4"], "--shard"),
        (vec!["--shard", "1"], "--shard"),
        (vec!["--shard", "a/2"], "--shard"),
    ] {
        let res = corra().arg("experiment").args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&res.stderr);
        assert!(!res.status.success(), "{args:?} accepted");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

/// The same scenes on one thread and on three give the same results: every closed-loop
/// figure, row for row, and the fingerprint `corra experiment` prints (over results.json
/// without its wall-clock `_ms` figures).
#[test]
fn results_do_not_depend_on_the_thread_count() {
    let run = |threads: &str| -> (Value, String, Vec<HashMap<String, String>>) {
        let out = std::env::temp_dir().join(format!(
            "corra-experiment-threads-{threads}-{}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&out);
        let res = corra()
            .args(["experiment", "--quick", "--runs", "3", "--seed", "11"])
            .args(["--threads", threads, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            res.status.success(),
            "{}",
            String::from_utf8_lossy(&res.stderr)
        );
        let json: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap())
                .unwrap();
        let lambda = std::fs::read_to_string(out.join("lambda.csv")).unwrap();
        let runs = csv(&out.join("runs.csv"));
        let _ = std::fs::remove_dir_all(&out);
        (json, lambda, runs)
    };
    let (j1, l1, r1) = run("1");
    let (j3, l3, r3) = run("3");
    let fp = |j: &Value| j["fingerprint"].as_str().unwrap_or("").to_string();
    assert_eq!(fp(&j1).len(), 16, "{j1}");
    assert_eq!(fp(&j1), fp(&j3));
    assert_eq!(l1, l3);
    assert_eq!(r1.len(), r3.len());
    for (a, b) in r1.iter().zip(&r3) {
        for (k, v) in a {
            if !k.ends_with("_ms") {
                assert_eq!(Some(v), b.get(k), "runs.csv column {k}");
            }
        }
    }
    assert_eq!(j1["runs"].as_array().map(Vec::len), Some(6));
}

/// A small sweep (3 scenes of 4 s, Table I held 1 s, seed 11 unless `extra` names one)
/// into `out` with `extra` options; returns results.json and stdout.
fn small_sweep(out: &Path, extra: &[&str]) -> (Value, String) {
    let seed = if extra.contains(&"--seed") {
        &[][..]
    } else {
        &["--seed", "11"][..]
    };
    let _ = std::fs::remove_dir_all(out);
    let res = corra()
        .args(["experiment", "--quick", "--runs", "3", "--duration", "4"])
        .args(["--hold", "1"])
        .args(seed)
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(
        res.status.success(),
        "{extra:?}: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    (json, String::from_utf8_lossy(&res.stdout).into_owned())
}

fn merge(dirs: &[&Path], out: &Path) -> std::process::Output {
    let _ = std::fs::remove_dir_all(out);
    corra()
        .args(["experiment", "merge"])
        .args(dirs)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("corra-experiment-{name}-{}", std::process::id()))
}

/// Two shards of a sweep, merged (given in either order), give the unsharded run's
/// results: the same fingerprint, the same closed-loop rows, lambda rows, per-command
/// profiles and scene files.
#[test]
fn sharded_runs_merge_to_the_unsharded_results() {
    let (whole, s0, s1, merged) = (tmp("whole"), tmp("shard0"), tmp("shard1"), tmp("merged"));
    let (jw, _) = small_sweep(&whole, &[]);
    let (j0, _) = small_sweep(&s0, &["--shard", "0/2"]);
    let (j1, _) = small_sweep(&s1, &["--shard", "1/2"]);
    assert!(
        jw.get("shard").is_none(),
        "an unsharded run is marked as a shard"
    );
    for (j, index, scenes) in [(&j0, 0, vec![0, 2]), (&j1, 1, vec![1])] {
        let sh = &j["shard"];
        assert_eq!(sh["index"], index, "{sh}");
        assert_eq!(sh["count"], 2, "{sh}");
        assert_eq!(sh["scenes"], serde_json::json!(scenes), "{sh}");
        assert_eq!(sh["sweep"], j0["shard"]["sweep"]);
        // A shard's tables cover its scenes only; its settings are the whole sweep's.
        assert_eq!(j["runs"].as_array().map(Vec::len), Some(2 * scenes.len()));
        assert_eq!(j["settings"], jw["settings"]);
    }
    let res = merge(&[&s1, &s0], &merged);
    assert!(
        res.status.success(),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    let jm: Value =
        serde_json::from_str(&std::fs::read_to_string(merged.join("results.json")).unwrap())
            .unwrap();
    let fp = |j: &Value| j["fingerprint"].as_str().unwrap_or("").to_string();
    assert_eq!(fp(&jw).len(), 16, "{jw}");
    assert_eq!(fp(&jm), fp(&jw));
    assert_ne!(
        fp(&j0),
        fp(&jw),
        "a shard alone has the whole sweep's fingerprint"
    );
    assert!(jm.get("shard").is_none());
    assert_eq!(jm["closed_loop_status"], jw["closed_loop_status"]);
    for f in ["lambda.csv", "profiles.csv"] {
        let a = std::fs::read_to_string(whole.join(f)).unwrap();
        let b = std::fs::read_to_string(merged.join(f)).unwrap();
        assert!(a == b, "{f} differs");
    }
    let (rw, rm) = (csv(&whole.join("runs.csv")), csv(&merged.join("runs.csv")));
    assert_eq!(rw.len(), 6);
    assert_eq!(rw.len(), rm.len());
    for (a, b) in rw.iter().zip(&rm) {
        for (k, v) in a {
            if !k.ends_with("_ms") {
                assert_eq!(Some(v), b.get(k), "runs.csv column {k}");
            }
        }
    }
    for i in 0..3 {
        let name = format!("scenarios/scene_{i:03}.toml");
        assert_eq!(
            std::fs::read_to_string(whole.join(&name)).unwrap(),
            std::fs::read_to_string(merged.join(&name)).unwrap(),
            "{name}"
        );
    }
    for f in [
        "tables.txt",
        "solve_times.csv",
        "speed_profiles.svg",
        "solve_times.png",
    ] {
        assert!(merged.join(f).is_file(), "{f} missing from the merge");
    }
    for d in [&whole, &s0, &s1, &merged] {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// A merge refuses, naming the problem: a missing shard, a shard given twice, shards of
/// sweeps with different seeds or shard counts, an unsharded folder, and a records file
/// that does not match its results.json.
#[test]
fn merge_refuses_incomplete_or_mixed_shards() {
    let (a0, a1, b1, c0, whole, out) = (
        tmp("a0"),
        tmp("a1"),
        tmp("b1"),
        tmp("c0"),
        tmp("unsharded"),
        tmp("refused"),
    );
    small_sweep(&a0, &["--shard", "0/2"]);
    small_sweep(&a1, &["--shard", "1/2"]);
    small_sweep(&b1, &["--shard", "1/2", "--seed", "12"]);
    small_sweep(&c0, &["--shard", "0/3"]);
    small_sweep(&whole, &[]);
    let cases: [(Vec<&Path>, &[&str]); 6] = [
        (vec![&a0], &["missing shard", "1/2"]),
        (vec![&a0, &a0, &a1], &["given twice", "0/2"]),
        (vec![&a0, &b1], &["different sweeps", "seed"]),
        (vec![&a0, &c0], &["0/3", "one shard count"]),
        (vec![&a0, &whole], &["not a shard", "results.json"]),
        (vec![&a1], &["missing shard", "0/2"]),
    ];
    for (dirs, needles) in &cases {
        let res = merge(dirs, &out);
        let err = String::from_utf8_lossy(&res.stderr);
        assert!(!res.status.success(), "{dirs:?} merged");
        for n in *needles {
            assert!(err.contains(n), "{dirs:?}: {n:?} not in: {err}");
        }
        assert!(!out.join("results.json").exists(), "{dirs:?} wrote results");
    }
    // The same shards merge once nothing is wrong, and not after a records file changed.
    assert!(merge(&[&a0, &a1], &out).status.success());
    let records = a1.join("shard_records.json");
    let text = std::fs::read_to_string(&records).unwrap();
    std::fs::write(&records, text.replacen("\"index\":1", "\"index\":2", 1)).unwrap();
    let res = merge(&[&a0, &a1], &out);
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        !res.status.success() && err.contains("shard_records.json"),
        "{err}"
    );
    for d in [&a0, &a1, &b1, &c0, &whole, &out] {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// The per-horizon counts of CorrA's closed-loop commands at the iteration cap, reported
/// infeasible and in the minimum-risk manoeuvre: at the Fig. 4 loop's N they equal an
/// independent count over profiles.csv's per-command records and the sums of the per-run
/// rows; at every horizon they are within the commands, with shares = count / commands,
/// and printed in the table.
#[test]
fn closed_loop_status_counts_match_the_per_command_records() {
    let out = tmp("status");
    // Seed 20: its scenes reach the iteration cap (33 capped commands over the four
    // horizons); with the certificate test of crossed warm steps none of the small sweeps
    // at seeds 1-45 reaches the manoeuvre any more.
    let (json, stdout) = small_sweep(&out, &["--seed", "20"]);
    let rows = json["closed_loop_status"].as_array().unwrap();
    let ns: Vec<u64> = rows.iter().map(|r| r["n"].as_u64().unwrap()).collect();
    assert_eq!(ns, [24, 32, 40, 48]);
    let profiles = csv(&out.join("profiles.csv"));
    let corra: Vec<_> = profiles
        .iter()
        .filter(|r| r["planner"] == "corra")
        .collect();
    let count =
        |f: &dyn Fn(&HashMap<String, String>) -> bool| corra.iter().filter(|r| f(r)).count() as u64;
    let runs: Vec<_> = json["runs"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["planner"] == "corra")
        .collect();
    let run_sum = |k: &str| runs.iter().map(|r| r[k].as_u64().unwrap()).sum::<u64>();
    let fig4_n = json["settings"]["n"].as_u64().unwrap();
    let mut any = 0;
    for r in rows {
        let commands = r["commands"].as_u64().unwrap();
        // Every horizon runs the same scenes for the same time at the same period.
        assert_eq!(commands, corra.len() as u64, "{r}");
        for k in ["iteration_cap", "infeasible", "minimum_risk"] {
            let c = r[k].as_u64().unwrap();
            any += c;
            assert!(c <= commands, "{r}");
            let share = num(&r[&format!("{k}_share")]);
            assert!((share - c as f64 / commands as f64).abs() < 1e-12, "{r}");
        }
        let line = format!("{} s", num(&r["horizon_s"]));
        assert!(
            stdout.lines().any(|l| l.starts_with(&line)
                && l.contains(&format!(
                    " {} ({:.2} %)",
                    r["minimum_risk"],
                    100.0 * num(&r["minimum_risk_share"])
                ))),
            "{line} row missing:\n{stdout}"
        );
        if r["n"] == fig4_n {
            let cap = count(&|p| p["solve_status"] == "iteration_cap");
            let inf = count(&|p| p["solve_status"] == "infeasible");
            let mrm = count(&|p| p["minimum_risk"] == "true");
            assert_eq!(r["iteration_cap"].as_u64(), Some(cap), "{r}");
            assert_eq!(r["infeasible"].as_u64(), Some(inf), "{r}");
            assert_eq!(r["minimum_risk"].as_u64(), Some(mrm), "{r}");
            assert_eq!(run_sum("cap_steps"), cap);
            assert_eq!(run_sum("infeasible_steps"), inf);
            assert_eq!(run_sum("mrm_steps"), mrm);
        }
    }
    // These scenes do reach the cap, so zero counts would be caught.
    assert!(any > 0, "{rows:?}");
    assert!(stdout.contains("minimum risk"), "{stdout}");
    let _ = std::fs::remove_dir_all(&out);
}
