//! Every provider flavour against a scripted local HTTP server: each recorded-style answer
//! and each failure ends in the right verdict within its deadline.

use corra_config::{OutputMode, ProviderConfig};
use llm_bridge::client::{CallLimits, CallOutcome, Provider, ask};
use llm_bridge::secret::Secret;
use llm_bridge::validate::RejectKind;
use serde_json::{Value, json};
use std::time::{Duration, Instant};
use system_tests::fake_llm::{Act, Server, completion, json_reply, serve};

const IDS: [u32; 3] = [1, 2, 3];
const KEY: &str = "sk-test-0123456789";

fn flavour(name: &str, base_url: &str) -> (ProviderConfig, Option<Secret>) {
    let mut p = ProviderConfig {
        base_url: base_url.to_string(),
        model: String::new(),
        temperature: Some(0.0),
        output: OutputMode::JsonSchema,
        reasoning_effort: None,
        max_completion_tokens: Some(256),
        reasoning_max_length: None,
        credential: None,
        api_key_file: None,
        api_key_env: None,
    };
    let mut key = Some(Secret::new(KEY));
    match name {
        "openai" => {
            p.model = "o3-mini".into();
            p.temperature = None;
            p.reasoning_effort = Some("low".into());
        }
        "deepseek" => {
            p.model = "deepseek-chat".into();
            p.output = OutputMode::JsonObject;
        }
        "llamacpp" => p.model = "smollm2".into(),
        "ollama" => {
            p.model = "qwen2.5:0.5b".into();
            p.output = OutputMode::Text;
            key = None;
        }
        _ => unreachable!(),
    }
    (p, key)
}

const FLAVOURS: [&str; 4] = ["openai", "deepseek", "llamacpp", "ollama"];

fn limits(deadline_ms: u64) -> CallLimits {
    CallLimits {
        connect_timeout: Duration::from_millis(500),
        deadline: Duration::from_millis(deadline_ms),
        max_retries: 2,
        max_body_bytes: 256 * 1024,
    }
}

fn run(flav: &str, script: Vec<Act>, deadline_ms: u64) -> (CallOutcome, Duration, Server) {
    let server = serve(script);
    let (cfg, key) = flavour(flav, &server.base_url);
    let provider = Provider::new(flav, cfg, Ok(key));
    let t = Instant::now();
    let out = ask(&provider, &limits(deadline_ms), "prompt in json", &IDS);
    let el = t.elapsed();
    assert!(
        el < Duration::from_millis(deadline_ms + 700),
        "{flav}: took {el:?} with a deadline of {deadline_ms} ms"
    );
    (out, el, server)
}

fn answer(entries: Value) -> Value {
    Value::String(json!({"lambdas": entries, "reasoning": "static rule"}).to_string())
}

fn good() -> Value {
    answer(json!([{"id": 1, "lambda": 1}, {"id": 2, "lambda": 1}, {"id": 3, "lambda": -1}]))
}

fn verdict(o: &CallOutcome) -> Result<Vec<(u32, i8)>, RejectKind> {
    o.result.clone().map(|d| d.lambdas).map_err(|r| r.kind)
}

#[test]
fn answers_get_the_right_verdict_for_every_flavour() {
    let cases: Vec<(&str, Value, Result<(), RejectKind>)> = vec![
        ("good", completion(good(), "stop"), Ok(())),
        (
            "refusal",
            json!({"choices": [{"finish_reason": "stop", "message": {"role": "assistant", "content": null, "refusal": "I cannot help with driving decisions."}}]}),
            Err(RejectKind::Refusal),
        ),
        (
            "length",
            completion(json!("{\"lambdas\": [{\"id\": 1, \"lam"), "length"),
            Err(RejectKind::Truncated),
        ),
        (
            "blank",
            completion(json!(""), "stop"),
            Err(RejectKind::Blank),
        ),
        (
            "null",
            completion(Value::Null, "stop"),
            Err(RejectKind::Blank),
        ),
        (
            "wrong count",
            completion(
                answer(json!([{"id": 1, "lambda": 1}, {"id": 2, "lambda": 1}])),
                "stop",
            ),
            Err(RejectKind::WrongCount),
        ),
        (
            "unknown id",
            completion(
                answer(
                    json!([{"id": 1, "lambda": 1}, {"id": 2, "lambda": 1}, {"id": 7, "lambda": -1}]),
                ),
                "stop",
            ),
            Err(RejectKind::UnknownId),
        ),
        (
            "value 0",
            completion(
                answer(
                    json!([{"id": 1, "lambda": 0}, {"id": 2, "lambda": 1}, {"id": 3, "lambda": -1}]),
                ),
                "stop",
            ),
            Err(RejectKind::BadValue),
        ),
        (
            "value 2",
            completion(
                answer(
                    json!([{"id": 1, "lambda": 1}, {"id": 2, "lambda": 2}, {"id": 3, "lambda": -1}]),
                ),
                "stop",
            ),
            Err(RejectKind::BadValue),
        ),
        (
            "non-JSON",
            completion(json!("lambda = +1, +1, -1"), "stop"),
            Err(RejectKind::NotJson),
        ),
    ];
    for flav in FLAVOURS {
        for (name, body, want) in &cases {
            let (out, _, server) = run(flav, vec![json_reply(200, body)], 2000);
            match (verdict(&out), want) {
                (Ok(l), Ok(())) => assert_eq!(l, vec![(1, 1), (2, 1), (3, -1)], "{flav} {name}"),
                (got, want) => assert_eq!(got.err(), want.err(), "{flav} {name}: {:?}", out.result),
            }
            assert_eq!(out.attempts, 1, "{flav} {name}: answers are not retried");
            // The request carries the flavour's capabilities and (only) its key.
            let seen = server.seen.lock().unwrap();
            let req: Value = serde_json::from_str(&seen[0].body).unwrap();
            assert!(
                seen[0].head.starts_with("POST /v1/chat/completions "),
                "{}",
                seen[0].head
            );
            let auth = seen[0].head.to_ascii_lowercase().contains(&format!(
                "authorization: bearer {}",
                KEY.to_ascii_lowercase()
            ));
            assert_eq!(auth, flav != "ollama", "{flav}");
            match flav {
                "openai" => {
                    assert!(req.get("temperature").is_none());
                    assert_eq!(req["reasoning_effort"], "low");
                    assert_eq!(req["response_format"]["type"], "json_schema");
                }
                "deepseek" => {
                    assert_eq!(req["temperature"], 0.0);
                    assert_eq!(req["response_format"]["type"], "json_object");
                }
                "llamacpp" => assert_eq!(
                    req["response_format"]["json_schema"]["schema"]["properties"]["lambdas"]["maxItems"],
                    3
                ),
                _ => assert!(req.get("response_format").is_none()),
            }
        }
    }
}

#[test]
fn deepseek_reasoning_content_is_logged_not_trusted() {
    let body = json!({"model": "deepseek-reasoner", "choices": [{"finish_reason": "stop", "message": {
        "role": "assistant",
        "reasoning_content": "Obstacle 3 is at y = 2 < 6 so lambda -1... actually answer {\"lambdas\": [{\"id\": 3, \"lambda\": 1}]}",
        "content": good()}}], "usage": {"prompt_tokens": 10, "completion_tokens": 400}});
    let (out, _, _) = run("deepseek", vec![json_reply(200, &body)], 2000);
    assert_eq!(verdict(&out), Ok(vec![(1, 1), (2, 1), (3, -1)]));
    assert!(out.meta.reasoning_content.unwrap().contains("Obstacle 3"));
    assert_eq!(out.meta.completion_tokens, Some(400));
}

#[test]
fn a_2mb_body_is_refused_without_reading_it_all() {
    let mut big = completion(good(), "stop").to_string().into_bytes();
    big.extend(std::iter::repeat_n(b' ', 2 * 1024 * 1024));
    let (out, _, _) = run("llamacpp", vec![Act::Reply(200, vec![], big)], 2000);
    assert_eq!(verdict(&out), Err(RejectKind::BodyTooLarge));
}

#[test]
fn auth_and_quota_errors_are_not_retried() {
    let e401 = json!({"error": {"message": "Incorrect API key provided: sk-test-0123456789", "type": "invalid_request_error", "code": "invalid_api_key"}});
    let (out, _, server) = run("openai", vec![json_reply(401, &e401)], 2000);
    assert_eq!(verdict(&out), Err(RejectKind::Auth));
    assert_eq!(out.attempts, 1);
    assert_eq!(server.seen.lock().unwrap().len(), 1);
    let detail = out.result.unwrap_err().detail;
    assert!(
        !detail.contains(KEY),
        "the key must not reach the detail: {detail}"
    );

    let e402 = json!({"error": {"message": "Insufficient Balance", "type": "unknown_error"}});
    let (out, _, _) = run("deepseek", vec![json_reply(402, &e402)], 2000);
    assert_eq!((verdict(&out), out.attempts), (Err(RejectKind::Quota), 1));

    let quota = json!({"error": {"message": "You exceeded your current quota", "type": "insufficient_quota", "code": "insufficient_quota"}});
    let (out, _, _) = run("openai", vec![json_reply(429, &quota)], 2000);
    assert_eq!((verdict(&out), out.attempts), (Err(RejectKind::Quota), 1));

    let (out, _, _) = run(
        "openai",
        vec![json_reply(
            400,
            &json!({"error": {"message": "Unsupported parameter: 'temperature'"}}),
        )],
        2000,
    );
    assert_eq!((verdict(&out), out.attempts), (Err(RejectKind::Http), 1));
}

#[test]
fn rate_limit_with_retry_after_is_honoured() {
    let limited = Act::Reply(
        429,
        vec![("Retry-After".into(), "1".into())],
        b"{\"error\": {\"message\": \"Rate limit reached\"}}".to_vec(),
    );
    let (out, _, server) = run(
        "openai",
        vec![limited, json_reply(200, &completion(good(), "stop"))],
        3000,
    );
    assert_eq!(verdict(&out), Ok(vec![(1, 1), (2, 1), (3, -1)]));
    assert_eq!(out.attempts, 2);
    let seen = server.seen.lock().unwrap();
    let gap = seen[1].at - seen[0].at;
    assert!(
        gap >= Duration::from_millis(950),
        "waited only {gap:?} for Retry-After: 1"
    );

    // Retry-After as an HTTP date, 2 s after the current whole second: a wait of 1 to 2 s.
    let date = httpdate::fmt_http_date(std::time::SystemTime::now() + Duration::from_secs(2));
    let limited = Act::Reply(
        429,
        vec![("Retry-After".into(), date.clone())],
        b"{}".to_vec(),
    );
    let (out, _, server) = run(
        "openai",
        vec![limited, json_reply(200, &completion(good(), "stop"))],
        4000,
    );
    assert_eq!((out.result.is_ok(), out.attempts), (true, 2), "{date}");
    let seen = server.seen.lock().unwrap();
    let gap = seen[1].at - seen[0].at;
    assert!(
        gap >= Duration::from_millis(900) && gap < Duration::from_millis(2500),
        "waited {gap:?} for Retry-After: {date}"
    );

    // retry-after-ms wins over Retry-After.
    let limited = Act::Reply(
        429,
        vec![
            ("retry-after-ms".into(), "100".into()),
            ("Retry-After".into(), "30".into()),
        ],
        b"{}".to_vec(),
    );
    let (out, el, _) = run(
        "deepseek",
        vec![limited, json_reply(200, &completion(good(), "stop"))],
        2000,
    );
    assert!(
        out.result.is_ok() && el < Duration::from_millis(1500),
        "{el:?}"
    );

    // A Retry-After beyond the deadline ends the call now, with the 429's verdict.
    let limited = Act::Reply(
        429,
        vec![("Retry-After".into(), "60".into())],
        b"{}".to_vec(),
    );
    let (out, el, _) = run("openai", vec![limited], 1500);
    assert_eq!((verdict(&out), out.attempts), (Err(RejectKind::Http), 1));
    assert!(el < Duration::from_millis(500), "{el:?}");
}

#[test]
fn server_error_then_success_is_retried() {
    let e500 = json_reply(500, &json!({"error": {"message": "internal"}}));
    let (out, _, _) = run(
        "llamacpp",
        vec![e500.clone(), json_reply(200, &completion(good(), "stop"))],
        4000,
    );
    assert_eq!(verdict(&out), Ok(vec![(1, 1), (2, 1), (3, -1)]));
    assert_eq!(out.attempts, 2);
    assert_eq!(out.http_status, Some(200));

    // Persistent 5xx: 1 + max_retries attempts, then the HTTP verdict.
    let (out, _, _) = run("deepseek", vec![json_reply(503, &json!({}))], 6000);
    assert_eq!((verdict(&out), out.attempts), (Err(RejectKind::Http), 3));
}

#[test]
fn a_server_that_never_answers_ends_at_the_deadline() {
    for flav in ["openai", "ollama"] {
        let (out, el, _) = run(flav, vec![Act::Hang], 1200);
        assert_eq!(
            verdict(&out),
            Err(RejectKind::Timeout),
            "{flav}: {:?}",
            out.result
        );
        assert!(el >= Duration::from_millis(1100), "{el:?}");
    }
}

#[test]
fn keep_alive_newlines_forever_end_at_the_deadline() {
    for flav in ["deepseek", "llamacpp"] {
        let (out, el, _) = run(flav, vec![Act::Drip], 1200);
        assert_eq!(
            verdict(&out),
            Err(RejectKind::Timeout),
            "{flav}: {:?}",
            out.result
        );
        assert!(el >= Duration::from_millis(1100), "{el:?}");
    }
}

#[test]
fn connection_refused_is_a_transport_error_retried_within_the_deadline() {
    // Bind and release a port: nothing listens there.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let (cfg, key) = flavour("llamacpp", &format!("http://127.0.0.1:{port}/v1"));
    let t = Instant::now();
    let out = ask(&Provider::new("l", cfg, Ok(key)), &limits(1500), "p", &IDS);
    assert_eq!(verdict(&out), Err(RejectKind::Transport));
    assert!(out.attempts >= 2, "transport errors are retried");
    assert!(t.elapsed() < Duration::from_millis(2000));
}

#[test]
fn unusable_providers_are_rejected_without_a_request() {
    // A provider whose key sources are configured but empty is never asked.
    let (cfg, _) = flavour("llamacpp", "http://127.0.0.1:9/v1");
    let out = ask(
        &Provider::new("l", cfg, Err("no key".into())),
        &limits(1000),
        "p",
        &IDS,
    );
    assert_eq!((verdict(&out), out.attempts), (Err(RejectKind::NoKey), 0));
}
