//! Table I's LLM providers: the local llama.cpp model (started by
//! `llm_bridge::local_server`: scripts/local_llm/serve.py from the venv of
//! scripts/local_llm/setup.sh) and the providers of `[llm.providers]`, asked through
//! `llm_bridge::client::ask` with the shipped (or configured) prompt template.

use anyhow::{Context, Result, anyhow};
use controller::config::{Config, OutputMode};
use llm_bridge::client::{CallLimits, Provider, ask};
use llm_bridge::local_server;
use llm_bridge::prompt::{Road, Template};
use llm_bridge::scene::Scene as LlmScene;
use llm_bridge::secret::resolve_key;
use shm_types::TrafficFrame;
use std::path::Path;
use std::time::Duration;

pub const NO_VENV: &str =
    "no local LLM venv (target/llm-venv or $CORRA_LLM_VENV; run scripts/local_llm/setup.sh)";

/// The local model's server (`llm_bridge::local_server`), stopped when dropped.
pub struct LocalServer(local_server::LocalServer);

impl LocalServer {
    /// Starts the server, its key file in `out`; `Ok(None)` when there is no venv.
    pub fn start(out: &Path) -> Result<Option<Self>> {
        let Some(py) = local_server::venv_python() else {
            return Ok(None);
        };
        let key = format!("corra-experiment-{}", std::process::id());
        eprintln!(
            "corra experiment: starting the local LLM server (up to {} s)",
            local_server::START_TIMEOUT_S
        );
        let server = local_server::LocalServer::start(&py, &key, &out.join("local_llm.key"))
            .context("the local LLM (provider local)")?;
        Ok(Some(Self(server)))
    }

    pub fn asker(&self, cfg: &Config) -> Result<Asker> {
        Ok(Asker {
            provider: Provider::new(
                "local",
                self.0.provider_config(OutputMode::JsonSchema),
                Ok(Some(self.0.key())),
            ),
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
