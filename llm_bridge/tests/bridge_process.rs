//! The real `llm-bridge` binary in a private iceoryx2 world: advice from the rules or from
//! a scripted provider, heartbeats that go on while the LLM hangs, fallbacks, health, the
//! decision log, and a prompt exit on SIGTERM even with a query in flight.

mod support;

use serde_json::{Value, json};
use shm_types::{
    ADVICE_FALLBACK, ADVICE_LLM, ADVICE_RULES, PROC_LLM_BRIDGE, REASON_LLM_INVALID_ANSWER,
    REASON_LLM_TIMEOUT, REASON_NO_LLM_CONFIGURED, REASON_OK, ascii_str,
};
use std::time::{Duration, Instant};
use support::{BRIDGE, Sandbox, World, scene_a};
use system_tests::fake_llm::{Act, completion, json_reply, serve};

fn pairs(a: &shm_types::LambdaAdvice) -> Vec<(u32, i32)> {
    a.entries()
        .iter()
        .map(|e| (e.obstacle_id, e.lambda))
        .collect()
}

/// The rules' vector for scene A, from the controller library.
fn rules_a() -> Vec<(u32, i32)> {
    let scene = llm_bridge::scene::Scene::from_frame(&scene_a(1));
    scene
        .rules_lambdas(&corra_core::Params::default())
        .into_iter()
        .map(|(i, l)| (i, i32::from(l)))
        .collect()
}

#[test]
fn rules_provider_publishes_rules_advice_with_heartbeats_and_stops_on_sigterm() {
    let mut sb = Sandbox::with_overrides(
        "rules",
        "[llm]\nprovider = \"rules\"\nheartbeat_hz = 20.0\nmin_period_ms = 100\n",
    );
    let world = World::new(&sb);
    sb.spawn_bin("llm-bridge", BRIDGE, &[], &[]);
    let t = Instant::now();
    let mut seq = 0;
    // Frames go out whether advice comes or not: there is none before the first decision.
    let (got, _) = world.advice_until_ticking(
        Duration::from_secs(10),
        || {
            if t.elapsed() > Duration::from_millis(200 * seq) {
                seq += 1;
                world.frames.send_copy(scene_a(seq)).unwrap();
            }
        },
        |a| a.decision_seq >= 1,
    );
    let a = got.unwrap_or_else(|| panic!("no rules advice; log:\n{}", sb.log("llm-bridge")));
    assert_eq!(a.source, ADVICE_RULES);
    assert_eq!(a.reason, REASON_NO_LLM_CONFIGURED);
    assert_eq!(pairs(&a), rules_a());
    assert_eq!(pairs(&a), vec![(1, 1), (2, 1), (3, -1)], "contract scene A");
    assert!(a.frame_seq >= 1 && a.vicon_frame == 1000 + a.frame_seq);

    // Heartbeats: seq and heartbeat_ns advance at ~20 Hz with no new frame; decision_seq holds.
    let first = a;
    std::thread::sleep(Duration::from_millis(500));
    let (later, _) = world.advice_until(Duration::from_secs(2), |_| true);
    let later = later.unwrap();
    assert_eq!(later.decision_seq, first.decision_seq);
    assert!(later.heartbeat_ns > first.heartbeat_ns);
    let beats = later.seq - first.seq;
    assert!(
        (5..=20).contains(&beats),
        "{beats} heartbeats in ~0.5 s at 20 Hz"
    );

    let h = world
        .health_until(Duration::from_secs(2), |h| {
            h.get("rules_decisions") >= Some(1.0)
        })
        .expect("health record");
    assert_eq!(h.state, shm_types::STATE_RUNNING);
    assert_eq!(h.process, PROC_LLM_BRIDGE);
    assert!(h.get("rules_decisions").unwrap() >= 1.0);
    assert_eq!(h.get("queries"), Some(0.0));
    assert!(h.get("latency_p99_ms").is_some() && h.get("rej_timeout").is_some());

    let (code, took) = sb.terminate("llm-bridge", Duration::from_secs(3));
    assert_eq!(
        code,
        Some(0),
        "exit after SIGTERM; log:\n{}",
        sb.log("llm-bridge")
    );
    assert!(took < Duration::from_secs(1), "{took:?}");
}

fn llm_config(base_url: &str, deadline_ms: u64, log: &str) -> String {
    format!(
        "[llm]\nprovider = \"fake\"\nheartbeat_hz = 20.0\nmin_period_ms = 100\ndeadline_ms = {deadline_ms}\n\
         connect_timeout_ms = 500\nmax_retries = 1\ndecision_log = \"{log}\"\n\n\
         [llm.providers.fake]\nbase_url = \"{base_url}\"\nmodel = \"recorded-model\"\ntemperature = 0.0\n\
         output = \"json_schema\"\napi_key_env = \"CORRA_TEST_KEY\"\n"
    )
}

#[test]
fn llm_advice_fallbacks_and_the_decision_log() {
    let good = completion(
        Value::String(
            json!({"lambdas": [{"id": 1, "lambda": 1}, {"id": 2, "lambda": -1}, {"id": 3, "lambda": -1}],
                   "reasoning": "recorded"})
            .to_string(),
        ),
        "stop",
    );
    let bad = completion(
        Value::String(json!({"lambdas": [{"id": 1, "lambda": 0}]}).to_string()),
        "stop",
    );
    let server = serve(vec![json_reply(200, &good), json_reply(200, &bad)]);
    let mut sb = Sandbox::with_overrides("llm", "");
    let log_path = sb.dir.join("decisions.jsonl");
    std::fs::write(
        &sb.config_path,
        format!(
            "{}\n{}",
            std::fs::read_to_string(&sb.config_path).unwrap(),
            llm_config(&server.base_url, 3000, &log_path.display().to_string())
        ),
    )
    .unwrap();
    let world = World::new(&sb);
    sb.spawn_bin(
        "llm-bridge",
        BRIDGE,
        &[],
        &[("CORRA_TEST_KEY", "sk-process-test")],
    );
    world.frames.send_copy(scene_a(1)).unwrap();
    let t = Instant::now();
    let mut next_seq = 2;
    let mut resend = |world: &World| {
        // Keep publishing new frames so the bridge queries again.
        if t.elapsed() > Duration::from_millis(150 * next_seq) {
            world.frames.send_copy(scene_a(next_seq)).unwrap();
            next_seq += 1;
        }
    };
    let (a, _) = world.advice_until_ticking(
        Duration::from_secs(10),
        || resend(&world),
        |a| a.source == ADVICE_LLM,
    );
    let a = a.unwrap_or_else(|| panic!("no LLM advice; log:\n{}", sb.log("llm-bridge")));
    assert_eq!(a.reason, REASON_OK);
    assert_eq!(
        pairs(&a),
        vec![(1, 1), (2, -1), (3, -1)],
        "the LLM's vector, not the rules'"
    );
    assert_eq!(ascii_str(&a.detail), "recorded-model");

    let (f, _) = world.advice_until_ticking(
        Duration::from_secs(10),
        || resend(&world),
        |a| a.source == ADVICE_FALLBACK,
    );
    let f = f.unwrap_or_else(|| panic!("no fallback; log:\n{}", sb.log("llm-bridge")));
    assert_eq!(f.reason, REASON_LLM_INVALID_ANSWER);
    assert!(
        ascii_str(&f.detail).starts_with("bad_value"),
        "{}",
        ascii_str(&f.detail)
    );
    assert_eq!(pairs(&f), rules_a(), "fallback publishes the rules' vector");
    // `seq` counts publications across decisions (it restarted at every decision).
    assert!(
        f.decision_seq > a.decision_seq && f.seq > a.seq,
        "seq {} -> {}",
        a.seq,
        f.seq
    );

    let h = world
        .health_until(Duration::from_secs(2), |h| {
            h.get("rej_bad_value") >= Some(1.0)
        })
        .expect("health counts the rejection");
    assert!(h.get("answers_ok").unwrap() >= 1.0);
    assert!(h.get("fallbacks").unwrap() >= 1.0);
    assert!(h.get("latency_p50_ms").unwrap() >= 1.0);
    assert_eq!(
        h.state,
        shm_types::STATE_DEGRADED,
        "the last decision fell back"
    );

    let (code, _) = sb.terminate("llm-bridge", Duration::from_secs(3));
    assert_eq!(code, Some(0));
    let text = std::fs::read_to_string(&log_path).unwrap();
    let recs: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(recs.len() >= 2);
    let ok = recs
        .iter()
        .find(|r| r["verdict"] == "ok")
        .expect("an ok record");
    assert_eq!(ok["model"], "recorded-model");
    assert_eq!(ok["reasoning"], "recorded");
    assert_eq!(ok["prompt_tokens"], 321);
    assert_eq!(ok["scene"]["obstacles"].as_array().unwrap().len(), 3);
    assert!(
        recs.iter()
            .any(|r| r["verdict"] == "bad_value" && r["source"] == "fallback")
    );
    assert!(!text.contains("sk-process-test") && !sb.log("llm-bridge").contains("sk-process-test"));
    // The key went in the Authorization header.
    let seen = server.seen.lock().unwrap();
    assert!(seen[0].head.contains("Bearer sk-process-test"));
    // Queries start no closer than llm.min_period_ms = 100 apart, even with instant answers.
    for w in seen.windows(2) {
        let gap = w[1].at - w[0].at;
        assert!(gap >= Duration::from_millis(95), "queries {gap:?} apart");
    }
}

fn good_answer() -> Act {
    json_reply(
        200,
        &completion(
            Value::String(
                json!({"lambdas": [{"id": 1, "lambda": 1}, {"id": 2, "lambda": -1}, {"id": 3, "lambda": -1}],
                       "reasoning": "recorded"})
                .to_string(),
            ),
            "stop",
        ),
    )
}

#[test]
fn heartbeats_go_on_while_the_llm_hangs_and_sigterm_does_not_wait_for_it() {
    // One answer, then every query hangs.
    let server = serve(vec![good_answer(), Act::Hang]);
    let mut sb = Sandbox::with_overrides("hang", "");
    std::fs::write(
        &sb.config_path,
        format!(
            "{}\n{}",
            std::fs::read_to_string(&sb.config_path).unwrap(),
            llm_config(&server.base_url, 2000, "")
        ),
    )
    .unwrap();
    let world = World::new(&sb);
    sb.spawn_bin("llm-bridge", BRIDGE, &[], &[("CORRA_TEST_KEY", "k")]);
    // The frame is republished (same seq) until the bridge's subscriber has connected.
    let (first, _) = world.advice_until_ticking(
        Duration::from_secs(10),
        || {
            world.frames.send_copy(scene_a(1)).unwrap();
        },
        |a| a.decision_seq >= 1,
    );
    let first =
        first.unwrap_or_else(|| panic!("no first decision; log:\n{}", sb.log("llm-bridge")));
    assert_eq!(first.source, ADVICE_LLM);

    // A new frame: the second query hangs (deadline 2 s); the heartbeat of the first
    // decision goes on at ~20 Hz.
    let (_, seen) = world.advice_until(Duration::from_millis(1500), |_| {
        world.frames.send_copy(scene_a(2)).unwrap();
        false
    });
    let n = seen.len();
    assert!(
        n >= 15,
        "only {n} heartbeats in 1.5 s while the LLM hangs; log:\n{}",
        sb.log("llm-bridge")
    );
    assert!(
        seen.iter()
            .all(|(_, a)| a.decision_seq == first.decision_seq)
    );
    assert!(seen.iter().all(|(_, a)| a.source == ADVICE_LLM));
    let gaps: Vec<Duration> = seen.windows(2).map(|w| w[1].0 - w[0].0).collect();
    let worst = gaps.iter().max().copied().unwrap_or_default();
    assert!(
        worst < Duration::from_millis(500),
        "heartbeat gap {worst:?}"
    );

    // Then the deadline: a timeout fallback with the rules.
    let (f, _) = world.advice_until(Duration::from_secs(5), |a| {
        world.frames.send_copy(scene_a(2)).unwrap();
        a.decision_seq > first.decision_seq
    });
    let f = f.unwrap_or_else(|| panic!("no timeout fallback; log:\n{}", sb.log("llm-bridge")));
    assert_eq!((f.source, f.reason), (ADVICE_FALLBACK, REASON_LLM_TIMEOUT));
    assert_eq!(pairs(&f), rules_a());

    // A third query is in flight (new frame); SIGTERM ends the process at once.
    world.frames.send_copy(scene_a(3)).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let (code, took) = sb.terminate("llm-bridge", Duration::from_secs(3));
    assert_eq!(code, Some(0), "log:\n{}", sb.log("llm-bridge"));
    assert!(
        took < Duration::from_millis(800),
        "took {took:?} with a query in flight"
    );
}

#[test]
fn no_advice_is_published_before_the_first_decision() {
    // A restarted bridge must not replace the advice of the bridge before it (still fresh
    // in the controller) with a placeholder while its first query runs.
    let server = serve(vec![Act::Hang]);
    let mut sb = Sandbox::with_overrides("first", "");
    std::fs::write(
        &sb.config_path,
        format!(
            "{}\n{}",
            std::fs::read_to_string(&sb.config_path).unwrap(),
            llm_config(&server.base_url, 1500, "")
        ),
    )
    .unwrap();
    let world = World::new(&sb);
    sb.spawn_bin("llm-bridge", BRIDGE, &[], &[("CORRA_TEST_KEY", "k")]);
    // The bridge is up, sees frames and has asked the LLM...
    let h = world
        .health_until(Duration::from_secs(5), |h| {
            world.frames.send_copy(scene_a(1)).unwrap();
            h.get("frames_seen") >= Some(1.0) && !server.seen.lock().unwrap().is_empty()
        })
        .unwrap_or_else(|| {
            panic!(
                "bridge not up or not asking; log:\n{}",
                sb.log("llm-bridge")
            )
        });
    assert_eq!(
        h.get("decision_seq"),
        Some(0.0),
        "the first query is still running"
    );
    assert!(
        h.detail().contains("first decision pending"),
        "{}",
        h.detail()
    );
    // ...and publishes no advice while the first query hangs.
    let (_, seen) = world.advice_until_ticking(
        Duration::from_millis(600),
        || {
            world.frames.send_copy(scene_a(1)).unwrap();
        },
        |_| false,
    );
    assert!(
        seen.is_empty(),
        "advice before the first decision: {:?}",
        seen.first()
            .map(|(_, a)| (a.source, a.reason, ascii_str(&a.detail).to_string()))
    );
    // The first decision (the deadline's fallback) is the first advice.
    let (f, _) = world.advice_until_ticking(
        Duration::from_secs(5),
        || {
            world.frames.send_copy(scene_a(1)).unwrap();
        },
        |_| true,
    );
    let f = f.unwrap_or_else(|| {
        panic!(
            "no advice after the deadline; log:\n{}",
            sb.log("llm-bridge")
        )
    });
    assert_eq!(f.decision_seq, 1);
    assert_eq!((f.source, f.reason), (ADVICE_FALLBACK, REASON_LLM_TIMEOUT));
    let (code, _) = sb.terminate("llm-bridge", Duration::from_secs(3));
    assert_eq!(code, Some(0));
}

/// A recognisable fake key for the secrets tests.
const FAKE_KEY: &str = "sk-FAKE-bridge-process-0123456789abcdef";

fn key_pieces(text: &str) -> Vec<&'static str> {
    (0..=FAKE_KEY.len() - 8)
        .map(|i| &FAKE_KEY[i..i + 8])
        .filter(|p| text.contains(p))
        .collect()
}

#[test]
fn the_key_reaches_neither_the_decision_log_nor_the_bridge_log() {
    // A 401 whose message has the key's last byte just past the 200-byte cut, then 2xx
    // answers whose content and reasoning echo the Authorization header.
    let pad = "x".repeat(200 - FAKE_KEY.len() + 1);
    let unauthorized = json_reply(
        401,
        &json!({"error": {"message": format!("{pad}{FAKE_KEY} is not a valid key"),
                          "type": "invalid_request_error"}}),
    );
    let echo = completion(
        Value::String(
            json!({"lambdas": [{"id": 1, "lambda": 1}, {"id": 2, "lambda": -1}, {"id": 3, "lambda": -1}],
                   "reasoning": format!("you sent Authorization: Bearer {FAKE_KEY}")})
            .to_string()
                + &format!(" trailing text with {}", &FAKE_KEY[3..20]),
        ),
        "stop",
    );
    let server = serve(vec![unauthorized, json_reply(200, &echo)]);
    let mut sb = Sandbox::with_overrides("secret", "");
    let log_path = sb.dir.join("decisions.jsonl");
    std::fs::write(
        &sb.config_path,
        format!(
            "{}\n{}",
            std::fs::read_to_string(&sb.config_path).unwrap(),
            llm_config(&server.base_url, 3000, &log_path.display().to_string())
                .replace("output = \"json_schema\"", "output = \"text\"")
        ),
    )
    .unwrap();
    let world = World::new(&sb);
    sb.spawn_bin(
        "llm-bridge",
        BRIDGE,
        &[],
        &[("CORRA_TEST_KEY", FAKE_KEY), ("RUST_LOG", "debug")],
    );
    let t = Instant::now();
    let mut next_seq = 1;
    let (a, _) = world.advice_until_ticking(
        Duration::from_secs(10),
        || {
            if t.elapsed() > Duration::from_millis(150 * next_seq) {
                world.frames.send_copy(scene_a(next_seq)).unwrap();
                next_seq += 1;
            }
        },
        |a| a.source == ADVICE_LLM,
    );
    a.unwrap_or_else(|| panic!("no LLM advice; log:\n{}", sb.log("llm-bridge")));
    let (code, _) = sb.terminate("llm-bridge", Duration::from_secs(3));
    assert_eq!(code, Some(0));
    assert!(
        server.seen.lock().unwrap()[0]
            .head
            .contains(&format!("Bearer {FAKE_KEY}")),
        "the key went in the Authorization header"
    );
    let text = std::fs::read_to_string(&log_path).unwrap();
    let recs: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let auth = recs
        .iter()
        .find(|r| r["verdict"] == "auth")
        .unwrap_or_else(|| panic!("no auth record: {text}"));
    let rejection = auth["rejection"].as_str().unwrap();
    assert!(rejection.starts_with("HTTP 401: xxx"), "{rejection}");
    assert!(rejection.contains("<redacted>"), "{rejection}");
    let ok = recs
        .iter()
        .find(|r| r["verdict"] == "ok")
        .unwrap_or_else(|| panic!("no ok record: {text}"));
    for field in ["answer", "reasoning"] {
        let v = ok[field].as_str().unwrap();
        assert!(v.contains("<redacted>"), "{field}: {v}");
    }
    assert!(key_pieces(&text).is_empty(), "decision log: {text}");
    let log = sb.log("llm-bridge");
    assert!(
        log.contains("<redacted>"),
        "the bridge logged the 401: {log}"
    );
    assert!(key_pieces(&log).is_empty(), "bridge log: {log}");
}

#[test]
fn bad_start_up_input_is_refused_with_what_was_expected() {
    let run = |sb: &mut Sandbox, args: &[&str]| {
        sb.spawn_bin("llm-bridge", BRIDGE, args, &[]);
        let code = sb
            .wait_exit("llm-bridge", Duration::from_secs(5))
            .expect("still running")
            .code();
        (code, sb.log("llm-bridge"))
    };
    let mut sb = Sandbox::with_overrides("badprov", "");
    let (code, log) = run(&mut sb, &["--provider", "nope"]);
    assert_ne!(code, Some(0));
    assert!(
        log.contains("--provider \"nope\": expected one of [\"rules\""),
        "{log}"
    );

    let mut sb = Sandbox::with_overrides("badtpl", "");
    let tpl = sb.dir.join("prompt.txt");
    std::fs::write(&tpl, "lanes: {lanes}\n").unwrap();
    let text = std::fs::read_to_string(&sb.config_path).unwrap();
    std::fs::write(
        &sb.config_path,
        format!("{text}\n[llm]\nprompt_template = \"{}\"\n", tpl.display()),
    )
    .unwrap();
    let (code, log) = run(&mut sb, &[]);
    assert_ne!(code, Some(0));
    assert!(log.contains("unknown placeholder {lanes}"), "{log}");
}

/// The files of this sandbox's prefix in /dev/shm.
fn shm_files(sb: &Sandbox) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().to_string())
                .filter(|n| n.starts_with(&sb.prefix))
                .collect()
        })
        .unwrap_or_default()
}

fn nodes(sb: &Sandbox) -> usize {
    let mut n = 0;
    let _ = iceoryx2::prelude::Node::<shm_types::ipc::Svc>::list(&sb.ipc_config(), |_| {
        n += 1;
        iceoryx2::prelude::CallbackProgression::Continue
    });
    n
}

#[test]
fn the_last_process_to_exit_cleanly_removes_the_global_management_segment() {
    let mut sb = Sandbox::with_overrides("gmgmt", "[llm]\nprovider = \"rules\"\n");
    let world = World::new(&sb);
    sb.spawn_bin("llm-bridge", BRIDGE, &[], &[]);
    world
        .health_until(Duration::from_secs(5), |h| h.process == PROC_LLM_BRIDGE)
        .unwrap_or_else(|| panic!("bridge not up; log:\n{}", sb.log("llm-bridge")));
    let global = |files: &[String]| files.iter().any(|f| f.ends_with(".global_mgmt"));
    assert!(global(&shm_files(&sb)), "{:?}", shm_files(&sb));
    // Not the last: the test's node still uses the domain, the segment stays.
    let (code, _) = sb.terminate("llm-bridge", Duration::from_secs(3));
    assert_eq!(code, Some(0));
    assert!(global(&shm_files(&sb)), "{:?}", shm_files(&sb));
    drop(world);
    // The last: nothing of the prefix is left in /dev/shm.
    sb.spawn_bin("llm-bridge", BRIDGE, &[], &[]);
    let t = Instant::now();
    while nodes(&sb) == 0 {
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "no bridge node; log:\n{}",
            sb.log("llm-bridge")
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(300));
    let (code, _) = sb.terminate("llm-bridge", Duration::from_secs(3));
    assert_eq!(code, Some(0), "log:\n{}", sb.log("llm-bridge"));
    assert_eq!(nodes(&sb), 0);
    assert!(
        shm_files(&sb).is_empty(),
        "left in /dev/shm: {:?}",
        shm_files(&sb)
    );
}
