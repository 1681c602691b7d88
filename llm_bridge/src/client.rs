//! One query to an OpenAI-compatible Chat Completions provider, bounded in time and size.
//!
//! - The whole call, retries and waits included, ends by `llm.deadline_ms` (ureq's
//!   `timeout_global` per attempt is the time left, so a server that accepts and never
//!   answers, or drips keep-alive newlines forever, still ends at the deadline).
//! - Bodies are read with a limit (`llm.max_body_bytes`), never unbounded.
//! - Retryable: transport errors, 408, 409, 429 (not `insufficient_quota`), 5xx; at most
//!   `llm.max_retries` retries, exponential backoff with jitter, `retry-after-ms` /
//!   `Retry-After` (seconds or an HTTP date) honoured when they fit in the deadline. Not retried: 400, 401, 402,
//!   403, 422, other 4xx, timeouts.

use crate::secret::{Redactor, Secret};
use crate::validate::{
    Decision, Meta, RejectKind, Rejection, truncate_utf8, validate_completion_redacted,
};
use corra_config::{LlmConfig, OutputMode, ProviderConfig};
use serde_json::{Value, json};
use std::time::{Duration, Instant};

/// A configured provider with its key (if any).
#[derive(Debug, Clone)]
pub struct Provider {
    pub name: String,
    pub cfg: ProviderConfig,
    pub key: Option<Secret>,
    /// Why the provider cannot be asked (no key): every query is rejected with it.
    pub unusable: Option<Rejection>,
    /// Takes the key (and every 8-byte piece of it) out of whatever the server sends,
    /// before anything is cut, logged or stored.
    pub redactor: Redactor,
}

impl Provider {
    pub fn new(name: &str, cfg: ProviderConfig, key: Result<Option<Secret>, String>) -> Self {
        let mut unusable = None;
        let key = match key {
            Ok(k) => k,
            Err(why) => {
                unusable = Some(Rejection::new(RejectKind::NoKey, why));
                None
            }
        };
        Self {
            name: name.to_string(),
            cfg,
            redactor: Redactor::new(key.as_ref()),
            key,
            unusable,
        }
    }

    pub fn url(&self) -> String {
        format!(
            "{}/chat/completions",
            self.cfg.base_url.trim_end_matches('/')
        )
    }
}

/// Limits of one call.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CallLimits {
    pub connect_timeout: Duration,
    pub deadline: Duration,
    pub max_retries: u32,
    pub max_body_bytes: u64,
}

impl CallLimits {
    pub fn from_config(c: &LlmConfig) -> Self {
        Self {
            connect_timeout: Duration::from_millis(c.connect_timeout_ms),
            deadline: Duration::from_millis(c.deadline_ms),
            max_retries: c.max_retries,
            max_body_bytes: c.max_body_bytes,
        }
    }
}

/// What one call gave.
#[derive(Debug, Clone)]
pub struct CallOutcome {
    pub result: Result<Decision, Rejection>,
    pub meta: Meta,
    /// HTTP requests sent (1 + retries).
    pub attempts: u32,
    /// Status of the last response, if any.
    pub http_status: Option<u16>,
    pub latency: Duration,
}

/// The request body for this provider's capabilities.
pub fn request_body(p: &ProviderConfig, prompt: &str, ids: &[u32]) -> Value {
    let mut body = serde_json::Map::new();
    body.insert("model".into(), json!(p.model));
    body.insert(
        "messages".into(),
        json!([{"role": "user", "content": prompt}]),
    );
    body.insert("stream".into(), json!(false));
    if let Some(t) = p.temperature {
        body.insert("temperature".into(), json!(t));
    }
    if let Some(r) = &p.reasoning_effort {
        body.insert("reasoning_effort".into(), json!(r));
    }
    if let Some(m) = p.max_completion_tokens {
        body.insert("max_completion_tokens".into(), json!(m));
    }
    let format = match p.output {
        OutputMode::JsonSchema => Some(json!({
            "type": "json_schema",
            "json_schema": {
                "name": "lambda_advice",
                "strict": true,
                "schema": crate::prompt::answer_schema(ids, p.reasoning_max_length),
            }
        })),
        OutputMode::JsonObject => Some(json!({"type": "json_object"})),
        OutputMode::Text => None,
    };
    if let Some(f) = format {
        body.insert("response_format".into(), f);
    }
    Value::Object(body)
}

/// Asks the provider once (with retries) for the lambda vector of `ids`.
pub fn ask(provider: &Provider, limits: &CallLimits, prompt: &str, ids: &[u32]) -> CallOutcome {
    let start = Instant::now();
    let mut out = CallOutcome {
        result: Err(Rejection::new(RejectKind::Timeout, "not asked")),
        meta: Meta::default(),
        attempts: 0,
        http_status: None,
        latency: Duration::ZERO,
    };
    if let Some(why) = &provider.unusable {
        out.result = Err(why.clone());
        return out;
    }
    let body = request_body(&provider.cfg, prompt, ids).to_string();
    let deadline = start + limits.deadline;
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_connect(Some(limits.connect_timeout))
        .user_agent("corra-llm-bridge")
        // https:// through the host's TLS library (OpenSSL on Debian) and its CA store.
        .tls_config(
            ureq::tls::TlsConfig::builder()
                .provider(ureq::tls::TlsProvider::NativeTls)
                .build(),
        )
        .build()
        .into();
    let url = provider.url();
    let redactor = &provider.redactor;
    let redact = |s: String| redactor.apply(&s);
    loop {
        let remaining = deadline.saturating_duration_since(Instant::now());
        if remaining.is_zero() {
            out.result = Err(Rejection::new(
                RejectKind::Timeout,
                format!("deadline of {} ms passed", limits.deadline.as_millis()),
            ));
            break;
        }
        out.attempts += 1;
        let mut req = agent
            .post(&url)
            .header("Content-Type", "application/json")
            .header("Accept", "application/json");
        if let Some(k) = &provider.key {
            req = req.header("Authorization", format!("Bearer {}", k.expose()));
        }
        let req = req.config().timeout_global(Some(remaining)).build();
        let (rejection, retryable, wait_hint) = match req.send(body.as_bytes()) {
            Err(e) => {
                let (kind, retry) = classify_error(&e);
                (Rejection::new(kind, redact(format!("{e}"))), retry, None)
            }
            Ok(mut resp) => {
                let status = resp.status().as_u16();
                out.http_status = Some(status);
                let hint = retry_after(resp.headers());
                let read = resp
                    .body_mut()
                    .with_config()
                    .limit(limits.max_body_bytes)
                    .read_to_vec();
                match read {
                    Err(ureq::Error::BodyExceedsLimit(n)) => {
                        out.result = Err(Rejection::new(
                            RejectKind::BodyTooLarge,
                            format!(
                                "HTTP {status} body exceeds llm.max_body_bytes = {n} bytes, expected a short completion"
                            ),
                        ));
                        break;
                    }
                    Err(e) => {
                        let (kind, retry) = classify_error(&e);
                        (
                            Rejection::new(
                                kind,
                                redact(format!("HTTP {status}, reading the body: {e}")),
                            ),
                            retry,
                            None,
                        )
                    }
                    Ok(bytes) if (200..300).contains(&status) => {
                        let (r, meta) = validate_completion_redacted(
                            &bytes,
                            ids,
                            provider.cfg.output,
                            redactor,
                        );
                        out.result = r;
                        out.meta = meta;
                        break;
                    }
                    Ok(bytes) => {
                        let (kind, retry, text) = classify_status(status, &bytes, redactor);
                        (Rejection::new(kind, text), retry, hint)
                    }
                }
            }
        };
        if !retryable || out.attempts > limits.max_retries {
            out.result = Err(rejection);
            break;
        }
        let wait = wait_hint.unwrap_or_else(|| backoff(out.attempts));
        let left = deadline.saturating_duration_since(Instant::now());
        if wait >= left {
            let mut r = rejection;
            r.detail = format!(
                "{} (retry in {} ms would pass the deadline)",
                r.detail,
                wait.as_millis()
            );
            truncate_utf8(&mut r.detail, 300);
            out.result = Err(r);
            break;
        }
        std::thread::sleep(wait);
    }
    out.latency = start.elapsed();
    out
}

/// (kind, retryable) of a ureq error.
fn classify_error(e: &ureq::Error) -> (RejectKind, bool) {
    match e {
        ureq::Error::Timeout(_) => (RejectKind::Timeout, false),
        ureq::Error::Io(io) if io.kind() == std::io::ErrorKind::TimedOut => {
            (RejectKind::Timeout, false)
        }
        ureq::Error::BodyExceedsLimit(_) => (RejectKind::BodyTooLarge, false),
        ureq::Error::BadUri(_) | ureq::Error::Http(_) => (RejectKind::Unsupported, false),
        _ => (RejectKind::Transport, true),
    }
}

/// (kind, retryable, detail) of a non-2xx response. The server's text is redacted before
/// it is cut to 200 bytes (cut first, a key straddling the cut would keep its head).
fn classify_status(status: u16, body: &[u8], redactor: &Redactor) -> (RejectKind, bool, String) {
    let mut v: Option<Value> = serde_json::from_slice(body).ok();
    if let Some(v) = v.as_mut() {
        redactor.apply_json(v);
    }
    let err = v.as_ref().and_then(|v| v.get("error"));
    let field = |k: &str| {
        err.and_then(|e| e.get(k))
            .and_then(Value::as_str)
            .unwrap_or("")
            .to_string()
    };
    let code = field("code");
    let etype = field("type");
    let mut message = field("message");
    if message.is_empty() {
        message = redactor
            .apply(&String::from_utf8_lossy(body))
            .trim()
            .to_string();
    }
    truncate_utf8(&mut message, 200);
    let text = format!("HTTP {status}: {message}");
    let quota = code == "insufficient_quota" || etype == "insufficient_quota";
    match status {
        401 | 403 => (RejectKind::Auth, false, text),
        402 => (RejectKind::Quota, false, text),
        429 if quota => (RejectKind::Quota, false, text),
        408 | 409 | 429 | 500..=599 => (RejectKind::Http, true, text),
        _ => (RejectKind::Http, false, text),
    }
}

/// The server's requested wait: `retry-after-ms` (ms, may be fractional), else
/// `Retry-After` in seconds or as an HTTP date in any of RFC 9110's three forms, parsed
/// by the `httpdate` crate (the time from now until then; zero for a date in the past).
/// A wait of more than an hour, a negative number or garbage gives `None` (use the
/// backoff).
pub fn retry_after(h: &ureq::http::HeaderMap) -> Option<Duration> {
    retry_after_at(h, std::time::SystemTime::now())
}

/// [`retry_after`] with the wall clock's `now` given (HTTP dates are wall-clock times).
pub fn retry_after_at(h: &ureq::http::HeaderMap, now: std::time::SystemTime) -> Option<Duration> {
    const MAX_WAIT: Duration = Duration::from_secs(3600);
    let get = |k: &str| h.get(k).and_then(|v| v.to_str().ok()).map(str::trim);
    if let Some(ms) = get("retry-after-ms").and_then(|s| s.parse::<f64>().ok())
        && ms.is_finite()
        && (0.0..=3.6e6).contains(&ms)
    {
        return Some(Duration::from_secs_f64(ms / 1000.0));
    }
    let value = get("retry-after")?;
    if let Ok(s) = value.parse::<f64>() {
        return (s.is_finite() && (0.0..=MAX_WAIT.as_secs_f64()).contains(&s))
            .then(|| Duration::from_secs_f64(s));
    }
    until_http_date(value, now).filter(|d| *d <= MAX_WAIT)
}

/// How long from `now` until the HTTP date `s`: zero for a date in the past, `None` when
/// `s` is not an HTTP date. HTTP dates are whole seconds, so `now`'s fraction of a second
/// is dropped: the wait may be up to a second longer than exact, never shorter.
fn until_http_date(s: &str, now: std::time::SystemTime) -> Option<Duration> {
    let at = httpdate::parse_http_date(s).ok()?;
    let now = match now.duration_since(std::time::UNIX_EPOCH) {
        Ok(d) => std::time::UNIX_EPOCH + Duration::from_secs(d.as_secs()),
        Err(_) => now,
    };
    Some(at.duration_since(now).unwrap_or(Duration::ZERO))
}

/// Exponential backoff with jitter: 0.5 s * 2^(n-1), capped at 8 s, times [0.5, 1).
pub fn backoff(attempt: u32) -> Duration {
    let base = 0.5 * f64::from(1u32 << attempt.saturating_sub(1).min(4));
    Duration::from_secs_f64(base * (0.5 + 0.5 * jitter()))
}

/// A number in [0, 1) that differs between calls and processes (not cryptographic).
fn jitter() -> f64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static STATE: AtomicU64 = AtomicU64::new(0);
    let seed = shm_types::ipc::monotonic_ns() ^ (u64::from(std::process::id()) << 32);
    // One splitmix64 draw from a state that a process-wide counter advances per call and
    // the clock and the process id perturb.
    let state = STATE.fetch_add(0x9E37_79B9_7F4A_7C15, Ordering::Relaxed) ^ seed;
    shm_types::rng::Rng::splitmix64(state).uniform()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reasoning_max_length_is_configured_and_checked() {
        use corra_config::Config;
        let base = "[llm.providers.l]\nbase_url = \"http://127.0.0.1:8080/v1\"\nmodel = \"m\"\n";
        let c = Config::from_toml_str(&format!("{base}reasoning_max_length = 150\n"), "t").unwrap();
        let p = &c.llm.providers["l"];
        assert_eq!(p.reasoning_max_length, Some(150));
        let b = request_body(p, "x", &[1]);
        let schema = &b["response_format"]["json_schema"]["schema"];
        assert_eq!(schema["properties"]["reasoning"]["maxLength"], 150);
        let e = Config::from_toml_str(&format!("{base}reasoning_max_length = 0\n"), "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("llm.providers.l.reasoning_max_length"), "{e}");
    }

    /// A provider config with `model = "m"` and every optional setting off.
    fn test_config(
        base_url: &str,
        output: OutputMode,
        api_key_env: Option<&str>,
    ) -> ProviderConfig {
        ProviderConfig {
            base_url: base_url.to_string(),
            model: "m".into(),
            temperature: None,
            output,
            reasoning_effort: None,
            max_completion_tokens: None,
            reasoning_max_length: None,
            credential: None,
            api_key_file: None,
            api_key_env: api_key_env.map(String::from),
        }
    }

    #[test]
    fn provider_debug_does_not_show_the_key() {
        let cfg = test_config("http://127.0.0.1:1/v1", OutputMode::Text, Some("K"));
        let p = Provider::new("p", cfg, Ok(Some(Secret::new("sk-abcdef123456"))));
        let text = format!("{p:?}");
        assert!(!text.contains("sk-abcdef"), "{text}");
        assert!(p.unusable.is_none());
        assert_eq!(p.url(), "http://127.0.0.1:1/v1/chat/completions");
    }

    const FAKE_KEY: &str = "sk-FAKE-corra-redaction-test-0123456789";

    /// The 8-byte pieces of `FAKE_KEY` that `text` holds (none may reach a log).
    fn key_pieces(text: &str) -> Vec<&'static str> {
        (0..=FAKE_KEY.len() - 8)
            .map(|i| &FAKE_KEY[i..i + 8])
            .filter(|p| text.contains(p))
            .collect()
    }

    /// Serves one request on loopback: `reply(authorization header value)` gives the status
    /// and body, so the server can echo the key it was sent.
    fn echo_server(
        reply: impl FnOnce(&str) -> (u16, String) + Send + 'static,
    ) -> (String, std::thread::JoinHandle<()>) {
        use std::io::{BufRead, BufReader, Read, Write};
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = listener.local_addr().expect("addr").port();
        let h = std::thread::spawn(move || {
            let Ok((s, _)) = listener.accept() else {
                return;
            };
            let mut r = BufReader::new(s);
            let (mut auth, mut len) = (String::new(), 0usize);
            loop {
                let mut line = String::new();
                if r.read_line(&mut line).unwrap_or(0) == 0 || line.trim().is_empty() {
                    break;
                }
                let lower = line.to_ascii_lowercase();
                if let Some(v) = lower.strip_prefix("content-length:") {
                    len = v.trim().parse().unwrap_or(0);
                }
                if lower.starts_with("authorization:") {
                    auth = line["authorization:".len()..].trim().to_string();
                }
            }
            let mut body = vec![0u8; len];
            let _ = r.read_exact(&mut body);
            let (status, text) = reply(&auth);
            let mut s = r.into_inner();
            let _ = write!(
                s,
                "HTTP/1.1 {status} X\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{text}",
                text.len()
            );
        });
        (format!("http://127.0.0.1:{port}/v1"), h)
    }

    fn keyed_provider(base_url: &str) -> Provider {
        let cfg = test_config(base_url, OutputMode::JsonSchema, Some("K"));
        Provider::new("fake", cfg, Ok(Some(Secret::new(FAKE_KEY))))
    }

    fn quick() -> CallLimits {
        CallLimits {
            connect_timeout: Duration::from_secs(2),
            deadline: Duration::from_secs(5),
            max_retries: 0,
            max_body_bytes: 64 * 1024,
        }
    }

    #[test]
    fn a_401_message_is_redacted_before_it_is_cut() {
        // The key's last byte falls just past the 200-byte cut of the message: cut first,
        // all but one byte of the key would stay in the detail.
        let (url, h) = echo_server(|auth| {
            let key = auth.strip_prefix("Bearer ").unwrap_or(auth).to_string();
            let pad = "x".repeat(200 - key.len() + 1);
            let msg = format!("{pad}{key} is not a valid key");
            (
                401,
                json!({"error": {"message": msg, "type": "invalid_request_error"}}).to_string(),
            )
        });
        let out = ask(&keyed_provider(&url), &quick(), "p", &[1]);
        h.join().expect("server");
        let r = out.result.expect_err("401");
        assert_eq!(r.kind, RejectKind::Auth, "{r:?}");
        assert!(key_pieces(&r.detail).is_empty(), "{}", r.detail);
        assert!(r.detail.starts_with("HTTP 401: xxx"), "{}", r.detail);

        // Only the key's first 7 bytes before the cut: cut first, those 7 bytes (too short
        // to be a redacted piece on their own) would stay.
        let (url, h) = echo_server(|auth| {
            let key = auth.strip_prefix("Bearer ").unwrap_or(auth).to_string();
            let msg = format!("{}{key} is not a valid key", "x".repeat(200 - 7));
            (401, json!({"error": {"message": msg}}).to_string())
        });
        let out = ask(&keyed_provider(&url), &quick(), "p", &[1]);
        h.join().expect("server");
        let r = out.result.expect_err("401");
        assert!(!r.detail.contains(&FAKE_KEY[..7]), "{}", r.detail);
        assert!(r.detail.ends_with("xxx<redact"), "{}", r.detail);

        // The same for a body that is not JSON (cut from the raw text).
        let (url, h) = echo_server(|auth| (403, format!("{}{auth}", "y".repeat(180))));
        let out = ask(&keyed_provider(&url), &quick(), "p", &[1]);
        h.join().expect("server");
        let r = out.result.expect_err("403");
        assert!(key_pieces(&r.detail).is_empty(), "{}", r.detail);
        assert!(r.detail.contains("<redacted>"), "{}", r.detail);
    }

    #[test]
    fn a_2xx_answer_echoing_the_authorization_header_is_stored_redacted() {
        let (url, h) = echo_server(|auth| {
            let content = json!({
                "lambdas": [{"id": 1, "lambda": 1}],
                "reasoning": format!("you sent Authorization: {auth}; half of it: {}", &auth[7..27]),
            })
            .to_string();
            let body = json!({
                "model": format!("m {auth}"),
                "choices": [{"finish_reason": "stop", "message": {
                    "content": content,
                    "reasoning_content": format!("thinking about {auth}"),
                }}],
            });
            (200, body.to_string())
        });
        let out = ask(&keyed_provider(&url), &quick(), "p", &[1]);
        h.join().expect("server");
        let d = out.result.expect("a valid answer");
        assert_eq!(d.lambdas, vec![(1, 1)]);
        for (what, text) in [
            ("reasoning", d.reasoning.as_str()),
            ("content", out.meta.content.as_deref().unwrap_or("")),
            (
                "reasoning_content",
                out.meta.reasoning_content.as_deref().unwrap_or(""),
            ),
            ("model", out.meta.model.as_deref().unwrap_or("")),
        ] {
            assert!(key_pieces(text).is_empty(), "{what}: {text}");
            assert!(text.contains("<redacted>"), "{what}: {text}");
        }

        // Escaped in the content's JSON (visible only once the content is parsed), and in
        // a rejected answer's quoted value.
        let (url, h) = echo_server(|auth| {
            let key = auth.strip_prefix("Bearer ").unwrap_or(auth);
            let escaped: String = key
                .chars()
                .map(|c| format!("\\u{:04x}", c as u32))
                .collect();
            let content = format!(
                "{{\"lambdas\": [{{\"id\": 1, \"lambda\": \"{escaped}\"}}], \"reasoning\": \"{escaped}\"}}"
            );
            let body = json!({"choices": [{"finish_reason": "stop",
                                           "message": {"content": content}}]});
            (200, body.to_string())
        });
        let out = ask(&keyed_provider(&url), &quick(), "p", &[1]);
        h.join().expect("server");
        let r = out.result.expect_err("a string lambda is a bad value");
        assert_eq!(r.kind, RejectKind::BadValue, "{r:?}");
        assert!(key_pieces(&r.detail).is_empty(), "{}", r.detail);
        assert!(r.detail.contains("<redacted>"), "{}", r.detail);
    }

    #[test]
    fn https_goes_through_tls() {
        // A plain-HTTP server on an https:// URL: the TLS handshake must fail (transport
        // error), which shows the request really went through the TLS provider.
        let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = listener.local_addr().expect("addr").port();
        let server = std::thread::spawn(move || {
            use std::io::{Read, Write};
            if let Ok((mut s, _)) = listener.accept() {
                let mut buf = [0u8; 512];
                let _ = s.read(&mut buf);
                let _ = s.write_all(b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\n\r\n{}");
            }
        });
        let cfg = test_config(
            &format!("https://127.0.0.1:{port}/v1"),
            OutputMode::JsonSchema,
            None,
        );
        let p = Provider::new("tls", cfg, Ok(None));
        assert!(p.unusable.is_none(), "https providers are usable");
        let limits = CallLimits {
            connect_timeout: Duration::from_secs(2),
            deadline: Duration::from_secs(3),
            max_retries: 0,
            max_body_bytes: 4096,
        };
        let out = ask(&p, &limits, "prompt", &[1]);
        let err = out
            .result
            .expect_err("a plain-HTTP peer cannot complete a TLS handshake");
        assert_eq!(err.kind, RejectKind::Transport, "{err:?}");
        let _ = server.join();
    }

    #[test]
    fn backoff_grows_and_stays_jittered_within_bounds() {
        for n in 1..8 {
            let cap = 0.5 * f64::from(1u32 << (n - 1).min(4));
            for _ in 0..50 {
                let b = backoff(n).as_secs_f64();
                assert!(b >= cap * 0.5 - 1e-9 && b < cap + 1e-9, "{n}: {b}");
            }
        }
        let distinct: std::collections::BTreeSet<u128> =
            (0..20).map(|_| backoff(2).as_nanos()).collect();
        assert!(distinct.len() > 10, "jitter must vary");
    }

    #[test]
    fn retry_after_headers() {
        let mut h = ureq::http::HeaderMap::new();
        assert_eq!(retry_after(&h), None);
        h.insert("retry-after", "2".parse().unwrap());
        assert_eq!(retry_after(&h), Some(Duration::from_secs(2)));
        h.insert("retry-after-ms", "150.5".parse().unwrap());
        assert_eq!(retry_after(&h), Some(Duration::from_micros(150_500)));
        let mut h = ureq::http::HeaderMap::new();
        h.insert("retry-after", "-3".parse().unwrap());
        assert_eq!(retry_after(&h), None);
        h.insert("retry-after", "3601".parse().unwrap());
        assert_eq!(retry_after(&h), None);
        h.insert("retry-after", "in a while".parse().unwrap());
        assert_eq!(retry_after(&h), None);
        // A date in the past: retry now.
        h.insert(
            "retry-after",
            "Wed, 21 Oct 2015 07:28:00 GMT".parse().unwrap(),
        );
        assert_eq!(retry_after(&h), Some(Duration::ZERO));
    }

    #[test]
    fn retry_after_http_dates_are_the_time_left() {
        // 2015-10-21 07:28:00 UTC.
        let now = std::time::UNIX_EPOCH + Duration::from_secs(1_445_412_480);
        let wait = |v: &str| {
            let mut h = ureq::http::HeaderMap::new();
            h.insert("retry-after", v.parse().unwrap());
            retry_after_at(&h, now)
        };
        assert_eq!(
            wait("Wed, 21 Oct 2015 07:28:07 GMT"),
            Some(Duration::from_secs(7))
        );
        // The obsolete forms of RFC 9110, same instant.
        assert_eq!(
            wait("Wednesday, 21-Oct-15 07:28:07 GMT"),
            Some(Duration::from_secs(7))
        );
        assert_eq!(
            wait("Wed Oct 21 07:28:07 2015"),
            Some(Duration::from_secs(7))
        );
        assert_eq!(wait("Wed, 21 Oct 2015 07:27:00 GMT"), Some(Duration::ZERO));
        assert_eq!(wait("Wed, 21 Oct 2015 07:28:00 GMT"), Some(Duration::ZERO));
        // A fraction of a second on the clock: the wait is counted from the whole second.
        let mut h = ureq::http::HeaderMap::new();
        h.insert(
            "retry-after",
            "Wed, 21 Oct 2015 07:28:01 GMT".parse().unwrap(),
        );
        assert_eq!(
            retry_after_at(&h, now + Duration::from_millis(400)),
            Some(Duration::from_secs(1))
        );
        // An hour at most, as for seconds.
        assert_eq!(
            wait("Wed, 21 Oct 2015 08:28:00 GMT"),
            Some(Duration::from_secs(3600))
        );
        assert_eq!(wait("Wed, 21 Oct 2015 08:28:01 GMT"), None);
        // Not a date (wrong day name): the backoff decides.
        assert_eq!(wait("Thu, 21 Oct 2015 07:28:07 GMT"), None);
        // retry-after-ms still wins.
        let mut h = ureq::http::HeaderMap::new();
        h.insert(
            "retry-after",
            "Wed, 21 Oct 2015 07:28:07 GMT".parse().unwrap(),
        );
        h.insert("retry-after-ms", "20".parse().unwrap());
        assert_eq!(retry_after_at(&h, now), Some(Duration::from_millis(20)));
    }

    proptest::proptest! {
        /// A provider's header is outside input: no value panics, and a wait is never
        /// more than an hour.
        #[test]
        fn no_retry_after_value_panics(
            v in "\\PC{0,40}",
            ms in proptest::option::of("\\PC{0,12}"),
            now_s in 0u64..300_000_000_000,
        ) {
            let mut h = ureq::http::HeaderMap::new();
            if let Ok(v) = ureq::http::HeaderValue::from_str(&v) {
                h.insert("retry-after", v);
            }
            if let Some(Ok(ms)) = ms.map(|m| ureq::http::HeaderValue::from_str(&m)) {
                h.insert("retry-after-ms", ms);
            }
            let now = std::time::UNIX_EPOCH + Duration::from_secs(now_s);
            if let Some(d) = retry_after_at(&h, now) {
                proptest::prop_assert!(d <= Duration::from_secs(3600), "{d:?}");
            }
        }
    }

    #[test]
    fn status_classes() {
        let none = Redactor::none();
        let q = br#"{"error": {"message": "You exceeded your current quota", "type": "insufficient_quota", "code": "insufficient_quota"}}"#;
        assert_eq!(classify_status(429, q, &none).0, RejectKind::Quota);
        assert!(!classify_status(429, q, &none).1);
        assert!(classify_status(429, b"{}", &none).1);
        for s in [408, 409, 500, 502, 503] {
            assert!(classify_status(s, b"", &none).1, "{s}");
        }
        for s in [400, 401, 402, 403, 404, 422] {
            assert!(!classify_status(s, b"", &none).1, "{s}");
        }
        assert_eq!(classify_status(401, b"", &none).0, RejectKind::Auth);
        assert_eq!(classify_status(402, b"", &none).0, RejectKind::Quota);
    }

    #[test]
    fn request_body_follows_capabilities() {
        let mut p = ProviderConfig {
            base_url: "http://x/v1".into(),
            model: "o3-mini".into(),
            temperature: None,
            output: OutputMode::JsonSchema,
            reasoning_effort: Some("low".into()),
            max_completion_tokens: Some(300),
            reasoning_max_length: None,
            credential: None,
            api_key_file: None,
            api_key_env: None,
        };
        let b = request_body(&p, "hi", &[1, 2]);
        assert!(b.get("temperature").is_none());
        assert_eq!(b["reasoning_effort"], "low");
        assert_eq!(b["max_completion_tokens"], 300);
        assert!(b.get("max_tokens").is_none());
        assert_eq!(b["response_format"]["type"], "json_schema");
        assert_eq!(b["response_format"]["json_schema"]["strict"], true);
        p.temperature = Some(0.0);
        p.output = OutputMode::JsonObject;
        p.reasoning_effort = None;
        let b = request_body(&p, "json please", &[1]);
        assert_eq!(b["temperature"], 0.0);
        assert_eq!(b["response_format"], json!({"type": "json_object"}));
        assert!(b.get("reasoning_effort").is_none());
        p.output = OutputMode::Text;
        assert!(request_body(&p, "x", &[1]).get("response_format").is_none());
    }
}
