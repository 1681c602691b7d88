//! `[llm]`: which lambda provider the bridge asks, and how.

use super::{ConfigError, int_range, invalid, positive};
use serde::Deserialize;
use std::collections::BTreeMap;

/// How the provider is asked for structured output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum OutputMode {
    /// `response_format: {type: "json_schema", strict: true}` (OpenAI, llama.cpp).
    #[default]
    JsonSchema,
    /// `response_format: {type: "json_object"}` (DeepSeek, Ollama).
    JsonObject,
    /// No response_format; the answer is parsed from the text.
    Text,
}

/// One OpenAI-compatible Chat Completions provider.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProviderConfig {
    /// e.g. "https://api.openai.com/v1", "http://127.0.0.1:8080/v1".
    pub base_url: String,
    pub model: String,
    /// Sent only when set (some reasoning models reject temperature).
    #[serde(default)]
    pub temperature: Option<f64>,
    #[serde(default)]
    pub output: OutputMode,
    /// Sent only when set ("low", "medium", "high").
    #[serde(default)]
    pub reasoning_effort: Option<String>,
    /// Sent only when set.
    #[serde(default)]
    pub max_completion_tokens: Option<u32>,
    /// Sent only when set, with `output = "json_schema"`: `maxLength` of the answer's
    /// `reasoning` string (keeps small models from rambling into `max_completion_tokens`;
    /// llama.cpp enforces it by grammar; not every hosted provider accepts the keyword).
    #[serde(default)]
    pub reasoning_max_length: Option<u32>,
    /// Key lookup order: `$CREDENTIALS_DIRECTORY/<credential>`, `api_key_file`, `api_key_env`.
    #[serde(default)]
    pub credential: Option<String>,
    #[serde(default)]
    pub api_key_file: Option<String>,
    #[serde(default)]
    pub api_key_env: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LlmConfig {
    /// The provider to ask: "rules" (no network) or a key of `providers`.
    pub provider: String,
    /// Minimum time between the starts of two queries, ms.
    pub min_period_ms: u64,
    /// Heartbeat republication rate of the current advice, Hz.
    pub heartbeat_hz: f64,
    pub connect_timeout_ms: u64,
    /// Global deadline of one call including retries, ms.
    pub deadline_ms: u64,
    /// Retries of retryable errors (408/409/429/5xx, transport), at most 5.
    pub max_retries: u32,
    /// Largest accepted response body, bytes.
    pub max_body_bytes: u64,
    /// Prompt template file; empty = the built-in template.
    pub prompt_template: String,
    /// Decision log (JSON lines); empty = off.
    pub decision_log: String,
    /// Size at which the decision log is rotated, bytes.
    pub decision_log_max_bytes: u64,
    pub providers: BTreeMap<String, ProviderConfig>,
}

impl Default for LlmConfig {
    fn default() -> Self {
        Self {
            provider: "rules".to_string(),
            min_period_ms: 500,
            heartbeat_hz: 10.0,
            connect_timeout_ms: 2000,
            deadline_ms: 20_000,
            max_retries: 2,
            max_body_bytes: 256 * 1024,
            prompt_template: String::new(),
            decision_log: String::new(),
            decision_log_max_bytes: 16 * 1024 * 1024,
            providers: BTreeMap::new(),
        }
    }
}

impl LlmConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.provider != "rules" && !self.providers.contains_key(&self.provider) {
            let known: Vec<&str> = std::iter::once("rules")
                .chain(self.providers.keys().map(String::as_str))
                .collect();
            return Err(invalid(
                "llm.provider",
                format!("{:?}", self.provider),
                &format!("one of {known:?}"),
            ));
        }
        int_range("llm.min_period_ms", self.min_period_ms, 0, 3_600_000)?;
        positive("llm.heartbeat_hz", self.heartbeat_hz, 1000.0)?;
        int_range(
            "llm.connect_timeout_ms",
            self.connect_timeout_ms,
            1,
            600_000,
        )?;
        int_range("llm.deadline_ms", self.deadline_ms, 1, 3_600_000)?;
        int_range("llm.max_retries", self.max_retries as u64, 0, 5)?;
        int_range(
            "llm.max_body_bytes",
            self.max_body_bytes,
            1024,
            64 * 1024 * 1024,
        )?;
        int_range(
            "llm.decision_log_max_bytes",
            self.decision_log_max_bytes,
            4096,
            1 << 40,
        )?;
        for (name, p) in &self.providers {
            let key = |f: &str| format!("llm.providers.{name}.{f}");
            if name == "rules" {
                return Err(invalid(
                    &format!("llm.providers.{name}"),
                    "a table",
                    "a provider name other than the built-in \"rules\"",
                ));
            }
            if let Err(why) = check_base_url(&p.base_url) {
                return Err(invalid(
                    &key("base_url"),
                    format!("{:?}", p.base_url),
                    &format!("an http:// or https:// URL with a host ({why})"),
                ));
            }
            if let Some(v) = &p.api_key_env
                && !is_env_name(v)
            {
                return Err(invalid(
                    &key("api_key_env"),
                    format!("{v:?}"),
                    "the name of an environment variable (ASCII letters, digits and '_', not starting with a digit), or no api_key_env at all",
                ));
            }
            if let Some(v) = &p.credential
                && (v.is_empty() || v.contains('/') || v == "." || v == "..")
            {
                return Err(invalid(
                    &key("credential"),
                    format!("{v:?}"),
                    "the name of a systemd credential (a file name in $CREDENTIALS_DIRECTORY, no '/'), or no credential at all",
                ));
            }
            if let Some(v) = &p.api_key_file
                && v.is_empty()
            {
                return Err(invalid(
                    &key("api_key_file"),
                    "\"\"",
                    "the path of a file holding the key, or no api_key_file at all",
                ));
            }
            if p.model.is_empty() {
                return Err(invalid(&key("model"), "\"\"", "a model name"));
            }
            if let Some(t) = p.temperature {
                super::in_range(&key("temperature"), t, 0.0, 2.0)?;
            }
            if let Some(r) = &p.reasoning_effort
                && !["minimal", "low", "medium", "high"].contains(&r.as_str())
            {
                return Err(invalid(
                    &key("reasoning_effort"),
                    format!("{r:?}"),
                    "one of \"minimal\", \"low\", \"medium\", \"high\"",
                ));
            }
            if let Some(m) = p.max_completion_tokens {
                int_range(&key("max_completion_tokens"), m as u64, 1, 1_000_000)?;
            }
            if let Some(m) = p.reasoning_max_length {
                int_range(&key("reasoning_max_length"), m as u64, 1, 100_000)?;
            }
        }
        Ok(())
    }
}

/// Why `url` is not a usable `http://` / `https://` base URL (`Ok`: it is one): a scheme, a
/// non-empty host, an optional port in 1..=65535, and no whitespace or control characters
/// (ureq would refuse them at the first query, long after start-up).
fn check_base_url(url: &str) -> Result<(), String> {
    let rest = url
        .strip_prefix("http://")
        .or_else(|| url.strip_prefix("https://"))
        .ok_or("no http:// or https:// scheme")?;
    if let Some(c) = url.chars().find(|c| c.is_whitespace() || c.is_control()) {
        return Err(format!("contains {c:?}"));
    }
    let authority = rest.split(['/', '?', '#']).next().unwrap_or("");
    let host_port = authority.rsplit('@').next().unwrap_or("");
    let (host, port) = if let Some(v6) = host_port.strip_prefix('[') {
        match v6.split_once(']') {
            Some((h, tail)) => (h, tail.strip_prefix(':')),
            None => return Err("an IPv6 host without its closing ']'".into()),
        }
    } else {
        match host_port.rsplit_once(':') {
            Some((h, p)) => (h, Some(p)),
            None => (host_port, None),
        }
    };
    if host.is_empty() {
        return Err("no host".into());
    }
    if let Some(p) = port
        && !matches!(p.parse::<u32>(), Ok(1..=65535))
    {
        return Err(format!("port {p:?} is not in 1..=65535"));
    }
    Ok(())
}

/// A POSIX-portable environment variable name.
fn is_env_name(v: &str) -> bool {
    let mut bytes = v.bytes();
    matches!(bytes.next(), Some(b) if b.is_ascii_alphabetic() || b == b'_')
        && bytes.all(|b| b.is_ascii_alphanumeric() || b == b'_')
}
