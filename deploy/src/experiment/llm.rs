//! Table I's LLM providers: the local llama.cpp model (scripts/local_llm/serve.py from the
//! venv of scripts/local_llm/setup.sh) and the providers of `[llm.providers]`, asked through
//! `llm_bridge::client::ask` with the shipped (or configured) prompt template.

use anyhow::{Context, Result, anyhow};
use controller::config::{Config, OutputMode, ProviderConfig};
use llm_bridge::client::{CallLimits, Provider, ask};
use llm_bridge::prompt::{Road, Template};
use llm_bridge::scene::Scene as LlmScene;
use llm_bridge::secret::{Secret, resolve_key};
use shm_types::TrafficFrame;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub const NO_VENV: &str =
    "no local LLM venv (target/llm-venv or $CORRA_LLM_VENV; run scripts/local_llm/setup.sh)";

fn venv_python() -> Option<PathBuf> {
    let venv = std::env::var_os("CORRA_LLM_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("target/llm-venv"));
    let py = venv.join("bin/python");
    py.exists().then_some(py)
}

fn serve_script() -> PathBuf {
    let here = PathBuf::from("scripts/local_llm/serve.py");
    if here.exists() {
        return here;
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../scripts/local_llm/serve.py")
}

/// The local model's server, stopped (SIGTERM, then SIGKILL) when dropped.
pub struct LocalServer {
    child: Child,
    port: u16,
    key: String,
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        // SAFETY: signalling our own child process by its pid.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(3) {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl LocalServer {
    /// Starts the server; `Ok(None)` when there is no venv.
    pub fn start(out: &Path) -> Result<Option<Self>> {
        let Some(py) = venv_python() else {
            return Ok(None);
        };
        let key = format!("corra-experiment-{}", std::process::id());
        let key_file = out.join("local_llm.key");
        std::fs::write(&key_file, format!("{key}\n"))
            .with_context(|| format!("writing {}", key_file.display()))?;
        let port = std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port();
        let mut child = Command::new(&py)
            .arg(serve_script())
            .args(["--port", &port.to_string(), "--key-file"])
            .arg(&key_file)
            .args(["--ready-timeout", "90"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {} serve.py", py.display()))?;
        let stdout = child
            .stdout
            .take()
            .ok_or_else(|| anyhow!("serve.py: no stdout"))?;
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if line.starts_with("READY") {
                    let _ = tx.send(());
                }
            }
        });
        let server = LocalServer { child, port, key };
        eprintln!("corra experiment: starting the local LLM server (up to 120 s)");
        rx.recv_timeout(Duration::from_secs(120))
            .map_err(|_| anyhow!("the local LLM server was not ready within 120 s"))?;
        Ok(Some(server))
    }

    pub fn asker(&self, cfg: &Config) -> Result<Asker> {
        let pc = ProviderConfig {
            base_url: format!("http://127.0.0.1:{}/v1", self.port),
            model: "smollm2".into(),
            temperature: Some(0.0),
            output: OutputMode::JsonSchema,
            reasoning_effort: None,
            max_completion_tokens: Some(256),
            reasoning_max_length: Some(150),
            credential: None,
            api_key_file: None,
            api_key_env: None,
        };
        Ok(Asker {
            provider: Provider::new("local", pc, Ok(Some(Secret::new(self.key.clone())))),
            limits: CallLimits {
                connect_timeout: Duration::from_secs(2),
                deadline: Duration::from_secs(90),
                max_retries: 1,
                max_body_bytes: 256 * 1024,
            },
            template: Template::load(&cfg.llm.prompt_template)
                .map_err(|e| anyhow!("llm.prompt_template: {e}"))?,
        })
    }
}

/// One provider, ready to be asked.
pub struct Asker {
    provider: Provider,
    limits: CallLimits,
    template: Template,
}

impl Asker {
    /// A provider of `[llm.providers]`, with its key looked up as the bridge does.
    pub fn configured(cfg: &Config, name: &str) -> Result<Self> {
        let pc = cfg
            .llm
            .providers
            .get(name)
            .ok_or_else(|| anyhow!("provider {name:?} is not in [llm.providers]"))?;
        let key = match resolve_key(name, pc, &|k| std::env::var(k).ok()) {
            Ok(Some((k, _))) => Ok(Some(k)),
            Ok(None) => Ok(None),
            Err(e) => Err(e.to_string()),
        };
        let template = Template::load(&cfg.llm.prompt_template)
            .map_err(|e| anyhow!("llm.prompt_template: {e}"))?;
        Ok(Self {
            provider: Provider::new(name, pc.clone(), key),
            limits: CallLimits::from_config(&cfg.llm),
            template,
        })
    }

    /// Asks for the lambdas of `frame`: (validated vector or None, latency ms, reason).
    pub fn ask(&self, cfg: &Config, frame: &TrafficFrame) -> (Option<Vec<(u32, i8)>>, f64, String) {
        let scene = LlmScene::from_frame(frame);
        let ids = scene.ids();
        let prompt = self.template.render(&Road::from_config(cfg), &scene);
        let out = ask(&self.provider, &self.limits, &prompt, &ids);
        let ms = out.latency.as_secs_f64() * 1e3;
        match out.result {
            Ok(d) => (Some(d.lambdas), ms, String::new()),
            Err(r) => (None, ms, r.to_string()),
        }
    }
}
