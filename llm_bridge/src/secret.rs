//! The provider API key: looked up once, kept in a type that never prints it.
//!
//! Lookup order (what daemons commonly follow): a systemd credential
//! `$CREDENTIALS_DIRECTORY/<credential>` (`LoadCredential=`), then `api_key_file`, then the
//! environment variable `api_key_env`. The key never goes on a command line, never into a
//! log line: `Debug` and `Display` print `<redacted>`.

use corra_config::ProviderConfig;
use std::fmt;
use std::path::Path;

/// A secret string (an API key). `Debug`/`Display` never show it.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    pub fn new(s: impl Into<String>) -> Self {
        Self(s.into())
    }

    /// The secret itself, for the one place that needs it (the Authorization header).
    pub fn expose(&self) -> &str {
        &self.0
    }
}

impl fmt::Debug for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Secret(<redacted>)")
    }
}

impl fmt::Display for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("<redacted>")
    }
}

/// The shortest piece of a key that is redacted wherever it appears (bytes): a server
/// that echoes the key cut, wrapped or split still cannot put 8 of its characters in a
/// row into a log.
pub const MIN_REDACTED_PIECE: usize = 8;

/// What replaces a redacted piece of the key.
pub const REDACTED: &str = "<redacted>";

/// Removes a key, and every piece of it of [`MIN_REDACTED_PIECE`] or more bytes, from text
/// that came from a server. Apply it before any truncation (a key cut at a length limit
/// no longer matches the whole key, and its head would survive).
#[derive(Clone, Default)]
pub struct Redactor {
    /// Every window of `width` bytes of the key.
    windows: std::collections::HashSet<Vec<u8>>,
    /// min(key length, MIN_REDACTED_PIECE); 0: nothing to redact.
    width: usize,
}

impl fmt::Debug for Redactor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "Redactor({} windows of {} bytes)",
            self.windows.len(),
            self.width
        )
    }
}

impl Redactor {
    /// Redacts nothing (no key).
    pub fn none() -> Self {
        Self::default()
    }

    pub fn new(key: Option<&Secret>) -> Self {
        let Some(k) = key.map(|k| k.expose().as_bytes()).filter(|k| !k.is_empty()) else {
            return Self::none();
        };
        let width = k.len().min(MIN_REDACTED_PIECE);
        Self {
            windows: k.windows(width).map(<[u8]>::to_vec).collect(),
            width,
        }
    }

    /// `text` with every byte that lies in a key window replaced: each run of such bytes
    /// (widened to character boundaries) becomes one [`REDACTED`].
    pub fn apply(&self, text: &str) -> String {
        let b = text.as_bytes();
        if self.width == 0 || b.len() < self.width {
            return text.to_string();
        }
        // Runs of bytes covered by key windows, widened to character boundaries and merged.
        let mut runs: Vec<(usize, usize)> = Vec::new();
        for (i, w) in b.windows(self.width).enumerate() {
            if !self.windows.contains(w) {
                continue;
            }
            let (mut a, mut z) = (i, i + self.width);
            while a > 0 && !text.is_char_boundary(a) {
                a -= 1;
            }
            while z < b.len() && !text.is_char_boundary(z) {
                z += 1;
            }
            match runs.last_mut() {
                Some(r) if a <= r.1 => r.1 = r.1.max(z),
                _ => runs.push((a, z)),
            }
        }
        if runs.is_empty() {
            return text.to_string();
        }
        let mut out = String::with_capacity(text.len());
        let mut at = 0usize;
        for (a, z) in runs {
            out.push_str(text.get(at..a).unwrap_or(""));
            out.push_str(REDACTED);
            at = z;
        }
        out.push_str(text.get(at..).unwrap_or(""));
        out
    }

    /// [`Redactor::apply`] to every string (and object key) of a JSON value.
    pub fn apply_json(&self, v: &mut serde_json::Value) {
        use serde_json::Value;
        if self.width == 0 {
            return;
        }
        match v {
            Value::String(s) => *s = self.apply(s),
            Value::Array(a) => a.iter_mut().for_each(|x| self.apply_json(x)),
            Value::Object(m) => {
                let old = std::mem::take(m);
                for (k, mut x) in old {
                    self.apply_json(&mut x);
                    m.insert(self.apply(&k), x);
                }
            }
            _ => {}
        }
    }
}

/// Where a key was found (for the start-up log; never the key itself).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum KeySource {
    Credential(String),
    File(String),
    Env(String),
}

impl fmt::Display for KeySource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Credential(p) => write!(f, "systemd credential {p}"),
            Self::File(p) => write!(f, "key file {p}"),
            Self::Env(v) => write!(f, "environment variable {v}"),
        }
    }
}

/// A key could not be had from any configured source.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("no API key for provider {provider:?}: tried {tried}")]
pub struct KeyError {
    pub provider: String,
    /// What was tried and why each failed (no key material).
    pub tried: String,
}

/// Looks the provider's key up. `Ok(None)`: the provider configures no key source at all
/// (e.g. a local server without a key); `Err`: sources are configured but none gave a key.
/// `env` reads an environment variable (injected for tests).
pub fn resolve_key(
    name: &str,
    p: &ProviderConfig,
    env: &dyn Fn(&str) -> Option<String>,
) -> Result<Option<(Secret, KeySource)>, KeyError> {
    if p.credential.is_none() && p.api_key_file.is_none() && p.api_key_env.is_none() {
        return Ok(None);
    }
    let mut tried: Vec<String> = Vec::new();
    if let Some(cred) = &p.credential {
        match env("CREDENTIALS_DIRECTORY") {
            Some(dir) if !dir.is_empty() => {
                let path = Path::new(&dir).join(cred);
                match read_key_file(&path) {
                    Ok(k) => {
                        return Ok(Some((k, KeySource::Credential(path.display().to_string()))));
                    }
                    Err(why) => tried.push(format!("credential {}: {why}", path.display())),
                }
            }
            _ => tried.push(format!(
                "credential {cred:?}: $CREDENTIALS_DIRECTORY is not set"
            )),
        }
    }
    if let Some(file) = &p.api_key_file {
        match read_key_file(Path::new(file)) {
            Ok(k) => return Ok(Some((k, KeySource::File(file.clone())))),
            Err(why) => tried.push(format!("key file {file}: {why}")),
        }
    }
    if let Some(var) = &p.api_key_env {
        match env(var).map(|v| v.trim().to_string()) {
            Some(v) if !v.is_empty() => {
                return Ok(Some((Secret::new(v), KeySource::Env(var.clone()))));
            }
            Some(_) => tried.push(format!("${var}: empty")),
            None => tried.push(format!("${var}: not set")),
        }
    }
    Err(KeyError {
        provider: name.to_string(),
        tried: tried.join("; "),
    })
}

/// Largest key file accepted (a key is ~50-200 bytes).
const MAX_KEY_FILE: u64 = 16 * 1024;

fn read_key_file(path: &Path) -> Result<Secret, String> {
    let meta = std::fs::metadata(path).map_err(|e| e.to_string())?;
    if meta.len() > MAX_KEY_FILE {
        return Err(format!(
            "{} bytes, expected a key of at most {MAX_KEY_FILE}",
            meta.len()
        ));
    }
    let text = std::fs::read_to_string(path).map_err(|e| e.to_string())?;
    let key = text.trim();
    if key.is_empty() {
        return Err("empty".to_string());
    }
    if key.bytes().any(|b| !(0x21..0x7f).contains(&b)) {
        return Err("contains whitespace or non-printable bytes, expected one key".to_string());
    }
    Ok(Secret::new(key))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn provider() -> ProviderConfig {
        ProviderConfig {
            base_url: "http://127.0.0.1:1/v1".into(),
            model: "m".into(),
            temperature: None,
            output: Default::default(),
            reasoning_effort: None,
            max_completion_tokens: None,
            reasoning_max_length: None,
            credential: None,
            api_key_file: None,
            api_key_env: None,
        }
    }

    fn tmpdir(tag: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("corra-secret-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn debug_and_display_redact() {
        let s = Secret::new("sk-very-secret");
        assert!(!format!("{s:?}").contains("sk-very"));
        assert!(!format!("{s}").contains("sk-very"));
        assert_eq!(s.expose(), "sk-very-secret");
    }

    const KEY: &str = "sk-FAKE-0123456789abcdefXYZ";

    /// Every piece of `KEY` of 8 bytes that `text` contains.
    fn pieces_in(text: &str) -> Vec<&'static str> {
        (0..=KEY.len() - 8)
            .map(|i| &KEY[i..i + 8])
            .filter(|p| text.contains(p))
            .collect()
    }

    #[test]
    fn redactor_removes_the_key_and_every_piece_of_eight_or_more() {
        let r = Redactor::new(Some(&Secret::new(KEY)));
        let t = format!("Authorization: Bearer {KEY} end");
        assert_eq!(r.apply(&t), "Authorization: Bearer <redacted> end");
        // Pieces: a head, a tail, a middle, two overlapping halves, glued to other text.
        let head = &KEY[..KEY.len() - 1];
        let t = format!(
            "a{head}|{}|x{}y|{}{}",
            &KEY[5..],
            &KEY[3..11],
            &KEY[..14],
            &KEY[9..]
        );
        let out = r.apply(&t);
        assert!(pieces_in(&out).is_empty(), "{out}");
        assert_eq!(out, "a<redacted>|<redacted>|x<redacted>y|<redacted>");
        // Seven bytes of the key are not a piece; the text around pieces is kept.
        assert_eq!(r.apply(&KEY[2..9]), &KEY[2..9]);
        assert_eq!(r.apply("nothing secret"), "nothing secret");
        // Multi-byte text next to a piece stays valid UTF-8.
        let out = r.apply(&format!("é{}ü", &KEY[..10]));
        assert_eq!(out, "é<redacted>ü");
        // No key: nothing changes.
        assert_eq!(Redactor::none().apply(&t), t);
        assert_eq!(Redactor::new(None).apply(&t), t);
        // A key shorter than a piece is redacted whole.
        let short = Redactor::new(Some(&Secret::new("abc")));
        assert_eq!(short.apply("xabcx ab"), "x<redacted>x ab");
    }

    #[test]
    fn redactor_reaches_every_string_of_a_json_value() {
        let r = Redactor::new(Some(&Secret::new(KEY)));
        let mut v = serde_json::json!({
            "content": format!("echo {KEY}"),
            "nested": [1, {"reasoning": &KEY[4..20]}],
            KEY: "as a key",
            "n": 12,
        });
        r.apply_json(&mut v);
        let text = v.to_string();
        assert!(pieces_in(&text).is_empty(), "{text}");
        assert_eq!(v["content"], "echo <redacted>");
        assert_eq!(v["nested"][1]["reasoning"], "<redacted>");
        assert_eq!(v["<redacted>"], "as a key");
        assert_eq!(v["n"], 12);
    }

    #[test]
    fn order_is_credential_then_file_then_env() {
        let dir = tmpdir("order");
        std::fs::write(dir.join("cred"), "from-cred\n").unwrap();
        std::fs::write(dir.join("keyfile"), "from-file\n").unwrap();
        let mut p = provider();
        p.credential = Some("cred".into());
        p.api_key_file = Some(dir.join("keyfile").display().to_string());
        p.api_key_env = Some("K".into());
        let mut vars = HashMap::new();
        vars.insert("CREDENTIALS_DIRECTORY", dir.display().to_string());
        vars.insert("K", "from-env".to_string());
        let env = |k: &str| vars.get(k).cloned();
        let (k, src) = resolve_key("p", &p, &env).unwrap().unwrap();
        assert_eq!(k.expose(), "from-cred");
        assert!(matches!(src, KeySource::Credential(_)));

        std::fs::remove_file(dir.join("cred")).unwrap();
        let (k, src) = resolve_key("p", &p, &env).unwrap().unwrap();
        assert_eq!(k.expose(), "from-file");
        assert!(matches!(src, KeySource::File(_)));

        std::fs::remove_file(dir.join("keyfile")).unwrap();
        let (k, src) = resolve_key("p", &p, &env).unwrap().unwrap();
        assert_eq!(k.expose(), "from-env");
        assert_eq!(src, KeySource::Env("K".into()));

        vars.remove("K");
        let env = |k: &str| vars.get(k).cloned();
        let e = resolve_key("p", &p, &env).unwrap_err();
        assert!(e.tried.contains("credential"), "{e}");
        assert!(e.tried.contains("key file"), "{e}");
        assert!(e.tried.contains("$K: not set"), "{e}");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn no_source_configured_is_no_key() {
        assert_eq!(resolve_key("p", &provider(), &|_| None), Ok(None));
    }

    #[test]
    fn bad_key_files_are_refused_without_echoing_them() {
        let dir = tmpdir("bad");
        let mut p = provider();
        let f = dir.join("k");
        p.api_key_file = Some(f.display().to_string());
        std::fs::write(&f, "two words\n").unwrap();
        let e = resolve_key("p", &p, &|_| None).unwrap_err();
        assert!(e.tried.contains("whitespace"), "{e}");
        assert!(!e.to_string().contains("two words"));
        std::fs::write(&f, "   \n").unwrap();
        assert!(
            resolve_key("p", &p, &|_| None)
                .unwrap_err()
                .tried
                .contains("empty")
        );
        let _ = std::fs::remove_dir_all(dir);
    }
}
