//! Validation of a Chat Completions answer: nothing the provider sends is trusted.
//!
//! Accepted only: a JSON completion whose first choice finished with `stop`, has no
//! refusal, and whose content is a JSON object `{"lambdas": [{"id": ID, "lambda": +-1},
//! ...], "reasoning": "..."}` naming every current obstacle id exactly once with a value of
//! exactly 1 or -1. Everything else is a [`Rejection`] with a counted [`RejectKind`].
//! DeepSeek's `reasoning_content` is returned for the log, never used for the decision.

use crate::secret::Redactor;
use corra_config::OutputMode;
use serde_json::Value;

/// Why an answer (or a call) was rejected. The order is the metric order of the health
/// record; `name()` is the metric suffix and the decision log's verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RejectKind {
    /// The global deadline passed (connect, headers or body).
    Timeout,
    /// Connection refused/reset, DNS, protocol error.
    Transport,
    /// 401/403: the key is wrong (not retried).
    Auth,
    /// 402 or `insufficient_quota` (not retried).
    Quota,
    /// Any other non-2xx status (after retries where retryable).
    Http,
    /// The body exceeded `llm.max_body_bytes`.
    BodyTooLarge,
    /// The body is not a JSON chat completion.
    BadBody,
    /// `finish_reason` is `length`: truncated output.
    Truncated,
    /// `finish_reason` missing or other than `stop`/`length` (e.g. `content_filter`).
    FinishReason,
    /// The model refused (`message.refusal`).
    Refusal,
    /// Content null or blank.
    Blank,
    /// The content is not JSON.
    NotJson,
    /// JSON, but not `{"lambdas": [{"id", "lambda"}...]}`.
    Shape,
    /// Not one entry per current obstacle.
    WrongCount,
    /// An id that is not a current obstacle.
    UnknownId,
    /// An id given twice.
    DuplicateId,
    /// A value other than exactly 1 or -1.
    BadValue,
    /// No API key could be found for the provider.
    NoKey,
    /// The provider could not be asked at all (e.g. https without TLS support).
    Unsupported,
}

impl RejectKind {
    pub const ALL: [RejectKind; 19] = [
        Self::Timeout,
        Self::Transport,
        Self::Auth,
        Self::Quota,
        Self::Http,
        Self::BodyTooLarge,
        Self::BadBody,
        Self::Truncated,
        Self::FinishReason,
        Self::Refusal,
        Self::Blank,
        Self::NotJson,
        Self::Shape,
        Self::WrongCount,
        Self::UnknownId,
        Self::DuplicateId,
        Self::BadValue,
        Self::NoKey,
        Self::Unsupported,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Timeout => "timeout",
            Self::Transport => "transport",
            Self::Auth => "auth",
            Self::Quota => "quota",
            Self::Http => "http",
            Self::BodyTooLarge => "body_too_large",
            Self::BadBody => "bad_body",
            Self::Truncated => "truncated",
            Self::FinishReason => "finish_reason",
            Self::Refusal => "refusal",
            Self::Blank => "blank",
            Self::NotJson => "not_json",
            Self::Shape => "shape",
            Self::WrongCount => "wrong_count",
            Self::UnknownId => "unknown_id",
            Self::DuplicateId => "duplicate_id",
            Self::BadValue => "bad_value",
            Self::NoKey => "no_key",
            Self::Unsupported => "unsupported",
        }
    }

    /// Index in [`RejectKind::ALL`] (the health record's `last_verdict` is index + 1).
    pub fn index(self) -> usize {
        Self::ALL.iter().position(|k| *k == self).unwrap_or(0)
    }

    /// The `shm_types::REASON_*` code of advice that falls back because of this.
    pub fn reason_code(self) -> u32 {
        match self {
            Self::Timeout => shm_types::REASON_LLM_TIMEOUT,
            Self::Transport => shm_types::REASON_LLM_TRANSPORT,
            Self::Auth | Self::Quota | Self::Http => shm_types::REASON_LLM_HTTP_ERROR,
            Self::NoKey | Self::Unsupported => shm_types::REASON_NO_LLM_CONFIGURED,
            _ => shm_types::REASON_LLM_INVALID_ANSWER,
        }
    }
}

/// A rejection with a human-readable detail (no key material, bounded length).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejection {
    pub kind: RejectKind,
    pub detail: String,
}

impl Rejection {
    pub fn new(kind: RejectKind, detail: impl Into<String>) -> Self {
        let mut detail: String = detail.into();
        truncate_utf8(&mut detail, 300);
        Self { kind, detail }
    }
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.kind.name(), self.detail)
    }
}

/// Cuts a string to at most `max` bytes on a char boundary.
pub fn truncate_utf8(s: &mut String, max: usize) {
    if s.len() > max {
        let mut end = max;
        while end > 0 && !s.is_char_boundary(end) {
            end -= 1;
        }
        s.truncate(end);
    }
}

/// A valid decision: one value per current obstacle, in the order of the ids asked for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Decision {
    pub lambdas: Vec<(u32, i8)>,
    pub reasoning: String,
}

/// What the completion said besides the decision (for the decision log).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Meta {
    pub model: Option<String>,
    pub finish_reason: Option<String>,
    pub content: Option<String>,
    pub reasoning_content: Option<String>,
    pub prompt_tokens: Option<u64>,
    pub completion_tokens: Option<u64>,
}

/// Longest content / reasoning kept in [`Meta`] for the log, bytes.
pub const MAX_LOGGED_TEXT: usize = 8 * 1024;

fn logged(v: Option<&Value>) -> Option<String> {
    v.and_then(Value::as_str).map(|s| {
        let mut s = s.to_string();
        truncate_utf8(&mut s, MAX_LOGGED_TEXT);
        s
    })
}

/// Validates a 2xx Chat Completions body against the current obstacle ids.
pub fn validate_completion(
    body: &[u8],
    ids: &[u32],
    mode: OutputMode,
) -> (Result<Decision, Rejection>, Meta) {
    validate_completion_redacted(body, ids, mode, &Redactor::none())
}

/// [`validate_completion`], with every string of the body (and of the answer inside its
/// content) redacted before anything is kept, cut or quoted in a rejection.
pub fn validate_completion_redacted(
    body: &[u8],
    ids: &[u32],
    mode: OutputMode,
    redactor: &Redactor,
) -> (Result<Decision, Rejection>, Meta) {
    let mut meta = Meta::default();
    let mut v: Value = match serde_json::from_slice(body) {
        Ok(v) => v,
        Err(e) => {
            return (
                Err(Rejection::new(
                    RejectKind::BadBody,
                    format!("response body is not JSON ({e}), expected a chat completion"),
                )),
                meta,
            );
        }
    };
    redactor.apply_json(&mut v);
    meta.model = logged(v.get("model"));
    if let Some(u) = v.get("usage") {
        meta.prompt_tokens = u.get("prompt_tokens").and_then(Value::as_u64);
        meta.completion_tokens = u.get("completion_tokens").and_then(Value::as_u64);
    }
    let Some(choice) = v
        .get("choices")
        .and_then(Value::as_array)
        .and_then(|c| c.first())
    else {
        return (
            Err(Rejection::new(
                RejectKind::BadBody,
                "no choices[0] in the response, expected a chat completion",
            )),
            meta,
        );
    };
    let msg = choice.get("message");
    meta.finish_reason = logged(choice.get("finish_reason"));
    meta.content = logged(msg.and_then(|m| m.get("content")));
    meta.reasoning_content = logged(msg.and_then(|m| m.get("reasoning_content")));

    if let Some(r) = msg.and_then(|m| m.get("refusal"))
        && !r.is_null()
        && r.as_str() != Some("")
    {
        let text = r
            .as_str()
            .map(str::to_string)
            .unwrap_or_else(|| r.to_string());
        return (
            Err(Rejection::new(
                RejectKind::Refusal,
                format!("refusal: {text}"),
            )),
            meta,
        );
    }
    match meta.finish_reason.as_deref() {
        Some("stop") => {}
        Some("length") => {
            return (
                Err(Rejection::new(
                    RejectKind::Truncated,
                    "finish_reason \"length\": output truncated, expected \"stop\"",
                )),
                meta,
            );
        }
        other => {
            return (
                Err(Rejection::new(
                    RejectKind::FinishReason,
                    format!("finish_reason {other:?}, expected \"stop\""),
                )),
                meta,
            );
        }
    }
    let content = match msg.and_then(|m| m.get("content")).and_then(Value::as_str) {
        Some(c) if !c.trim().is_empty() => c,
        _ => {
            return (
                Err(Rejection::new(
                    RejectKind::Blank,
                    "message content is null or blank, expected a JSON object",
                )),
                meta,
            );
        }
    };
    (
        validate_content_redacted(content, ids, mode, redactor),
        meta,
    )
}

/// Strips one surrounding Markdown code fence (```json ... ```), if any.
fn strip_fence(s: &str) -> &str {
    let t = s.trim();
    let Some(rest) = t.strip_prefix("```") else {
        return t;
    };
    let rest = rest.strip_suffix("```").unwrap_or(rest);
    // Drop an info string such as "json" on the fence line.
    match rest.find('\n') {
        Some(nl) if rest.get(..nl).is_some_and(|l| !l.contains('{')) => {
            rest.get(nl + 1..).unwrap_or("").trim()
        }
        _ => rest.trim(),
    }
}

/// Validates the content string of a completion (the model's answer).
pub fn validate_content(
    content: &str,
    ids: &[u32],
    mode: OutputMode,
) -> Result<Decision, Rejection> {
    validate_content_redacted(content, ids, mode, &Redactor::none())
}

/// [`validate_content`], with the parsed answer's strings redacted (an escaped key such as
/// `\u0073k-...` in the content only appears once the content is parsed).
pub fn validate_content_redacted(
    content: &str,
    ids: &[u32],
    mode: OutputMode,
    redactor: &Redactor,
) -> Result<Decision, Rejection> {
    let text = strip_fence(content);
    let parsed: Result<Value, _> = serde_json::from_str(text);
    let v = match (parsed, mode) {
        (Ok(v), _) => v,
        (Err(e), OutputMode::Text) => {
            // Text mode: the model may wrap the object in prose; take the outermost braces.
            match (text.find('{'), text.rfind('}')) {
                (Some(a), Some(b)) if a < b => {
                    match text.get(a..=b).map(serde_json::from_str::<Value>) {
                        Some(Ok(v)) => v,
                        _ => {
                            return Err(Rejection::new(
                                RejectKind::NotJson,
                                format!("content holds no JSON object ({e})"),
                            ));
                        }
                    }
                }
                _ => {
                    return Err(Rejection::new(
                        RejectKind::NotJson,
                        format!("content holds no JSON object ({e})"),
                    ));
                }
            }
        }
        (Err(e), _) => {
            return Err(Rejection::new(
                RejectKind::NotJson,
                format!("content is not JSON ({e}), expected {{\"lambdas\": [...]}}"),
            ));
        }
    };
    let mut v = v;
    redactor.apply_json(&mut v);
    validate_answer(&v, ids)
}

/// Validates the answer object.
pub fn validate_answer(v: &Value, ids: &[u32]) -> Result<Decision, Rejection> {
    let Some(entries) = v.get("lambdas").and_then(Value::as_array) else {
        return Err(Rejection::new(
            RejectKind::Shape,
            "no \"lambdas\" array in the answer, expected {\"lambdas\": [{\"id\": ID, \"lambda\": 1 or -1}, ...]}",
        ));
    };
    let mut got: Vec<Option<i8>> = vec![None; ids.len()];
    for (k, e) in entries.iter().enumerate() {
        let Some(id_v) = e.get("id") else {
            return Err(Rejection::new(
                RejectKind::Shape,
                format!("lambdas[{k}] has no \"id\", expected {{\"id\": ID, \"lambda\": 1 or -1}}"),
            ));
        };
        let Some(id) = id_v.as_u64().and_then(|i| u32::try_from(i).ok()) else {
            return Err(Rejection::new(
                RejectKind::Shape,
                format!("lambdas[{k}].id = {id_v}, expected an integer obstacle id"),
            ));
        };
        let Some(pos) = ids.iter().position(|&i| i == id) else {
            return Err(Rejection::new(
                RejectKind::UnknownId,
                format!(
                    "lambdas[{k}].id = {id} is not a current obstacle, expected one of {ids:?}"
                ),
            ));
        };
        let value = match e.get("lambda") {
            Some(l) if l.as_i64() == Some(1) => 1i8,
            Some(l) if l.as_i64() == Some(-1) => -1i8,
            other => {
                let shown = other.map_or("nothing".to_string(), Value::to_string);
                return Err(Rejection::new(
                    RejectKind::BadValue,
                    format!("lambda for obstacle {id} is {shown}, expected exactly 1 or -1"),
                ));
            }
        };
        match got.get_mut(pos) {
            Some(slot @ None) => *slot = Some(value),
            _ => {
                return Err(Rejection::new(
                    RejectKind::DuplicateId,
                    format!("obstacle {id} appears more than once"),
                ));
            }
        }
    }
    if entries.len() != ids.len() {
        return Err(Rejection::new(
            RejectKind::WrongCount,
            format!(
                "{} values for {} obstacles, expected one per id in {ids:?}",
                entries.len(),
                ids.len()
            ),
        ));
    }
    let mut lambdas = Vec::with_capacity(ids.len());
    for (id, g) in ids.iter().zip(&got) {
        match g {
            Some(l) => lambdas.push((*id, *l)),
            None => {
                return Err(Rejection::new(
                    RejectKind::WrongCount,
                    format!("no value for obstacle {id}"),
                ));
            }
        }
    }
    let mut reasoning = v
        .get("reasoning")
        .and_then(Value::as_str)
        .unwrap_or("")
        .to_string();
    truncate_utf8(&mut reasoning, MAX_LOGGED_TEXT);
    Ok(Decision { lambdas, reasoning })
}

#[cfg(test)]
mod tests;
