//! `llm-bridge --config FILE [--provider NAME]`: lambda advice from the configured LLM
//! provider (or the rules), validated, republished as a heartbeat. Stops on SIGTERM/SIGINT.

use anyhow::Context;
use clap::Parser;
use corra_config::Config;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

#[derive(Parser, Debug)]
#[command(
    name = "llm-bridge",
    version,
    about = "corra LLM bridge: lambda advice from an LLM, validated, never blocking"
)]
struct Args {
    /// corra TOML config (see configs/full_scale.toml).
    #[arg(long)]
    config: PathBuf,
    /// Provider to ask instead of `llm.provider`: "rules" or a key of [llm.providers].
    #[arg(long)]
    provider: Option<String>,
}

fn main() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let args = Args::parse();
    // A configuration it cannot use: 78 (EX_CONFIG); any other failure: 1. The error's
    // chain is printed on one line, never a backtrace.
    if let Err(e) = run(&args) {
        corra_config::exit_on_error("llm-bridge", &e, 1);
    }
}

fn run(args: &Args) -> anyhow::Result<()> {
    let cfg = Config::load(&args.config)?;
    cfg.ipc.check_root_path()?;
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, stop.clone())
            .with_context(|| format!("installing the handler for signal {sig}"))?;
    }
    let decider = llm_bridge::daemon::build_decider(&cfg, args.provider.as_deref())?;
    llm_bridge::daemon::run(&cfg, decider, stop)?;
    // The last process of the domain removes iceoryx2's global management segment.
    match shm_types::ipc::release_on_clean_exit(&cfg.ipc.prefix, &cfg.ipc.root_path) {
        Ok(removed) => tracing::debug!("iceoryx2 global management segment removed: {removed}"),
        Err(e) => tracing::warn!(
            "iceoryx2 global management segment: {:#}",
            anyhow::Error::from(e)
        ),
    }
    Ok(())
}
