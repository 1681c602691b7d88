//! `corra-controller`: the fixed-period DDP-MPC daemon, its flight-recording replay and its
//! real-time benchmark. See `docs/controller.md`.

use anyhow::{Context, Result, anyhow};
use clap::{Parser, Subcommand};
use controller::config::Config;
use controller::daemon::bench::{
    cyclictest_available, finish_cyclictest, run_cyclictest, spawn_cyclictest, wake_table,
};
use controller::daemon::notify::Notifier;
use controller::daemon::recorder::replay_file;
use controller::daemon::{InputKind, RunOptions, RunSummary, run};
use shm_types::alloc_count::CountingAlloc;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

#[derive(Parser, Debug)]
#[command(
    name = "corra-controller",
    version,
    about = "CorrA DDP-MPC controller daemon"
)]
struct Cli {
    /// corra TOML config (see configs/full_scale.toml).
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// Flight-record every cycle to FILE (overrides controller.recorder_path; run and
    /// rt-bench).
    #[arg(long, global = true)]
    record: Option<PathBuf>,
    #[command(subcommand)]
    cmd: Option<Cmd>,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run a flight recording through the step function; exit 1 if any output differs.
    Replay {
        /// The recording.
        file: PathBuf,
    },
    /// Run the loop for a while on generated moving traffic and print its latency
    /// figures next to cyclictest's (when installed) at the same period and priority.
    RtBench {
        /// Seconds to run (each of the loop and cyclictest).
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// SCHED_FIFO priority (overrides controller.realtime_priority; 0 = normal).
        #[arg(long)]
        priority: Option<u32>,
        /// Obstacles in the generated traffic.
        #[arg(long, default_value_t = 5)]
        obstacles: usize,
        /// Do not run cyclictest even if installed.
        #[arg(long)]
        no_cyclictest: bool,
        /// Run cyclictest after the loop instead of at the same time.
        #[arg(long)]
        sequential: bool,
    },
}

fn load(path: &Option<PathBuf>) -> Result<Config> {
    let p = path
        .as_ref()
        .ok_or_else(|| anyhow!("--config FILE is required (a corra TOML config)"))?;
    // The ConfigError stays in the chain: it makes the exit code EX_CONFIG.
    Ok(Config::load(p)?)
}

fn main() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    let cli = Cli::parse();
    let code = match &cli.cmd {
        None => daemon(&cli).map(|()| 0),
        Some(Cmd::Replay { file }) => replay(&cli, file),
        Some(Cmd::RtBench {
            seconds,
            priority,
            obstacles,
            no_cyclictest,
            sequential,
        }) => rt_bench(
            &cli,
            *seconds,
            *priority,
            *obstacles,
            *no_cyclictest,
            *sequential,
        )
        .map(|()| 0),
    };
    match code {
        Ok(c) => std::process::exit(c),
        // A configuration it cannot use: 78 (EX_CONFIG); any other failure: 2.
        Err(e) => controller::config::exit_on_error("corra-controller", &e, 2),
    }
}

fn daemon(cli: &Cli) -> Result<()> {
    let cfg = load(&cli.config)?;
    cfg.ipc.check_root_path()?;
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, stop.clone())
            .with_context(|| format!("installing the handler for signal {sig}"))?;
    }
    let mut opts = RunOptions::new(InputKind::Ipc);
    opts.record = cli.record.clone();
    opts.stop = stop;
    opts.notifier = Notifier::from_env();
    tracing::info!(
        "corra-controller: period {} us, frame stale {} ms, advice stale {} ms, iceoryx2 prefix {:?} root {:?}",
        cfg.controller.period_us,
        cfg.controller.frame_stale_ms,
        cfg.controller.advice_stale_ms,
        cfg.ipc.prefix,
        cfg.ipc.root_path
    );
    let s = run(&cfg, &opts)?;
    tracing::info!("stopped: {}", summary_line(&s));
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

fn summary_line(s: &RunSummary) -> String {
    format!(
        "{} cycles, wake p50/p99/max {:.1}/{:.1}/{:.1} us, compute p50/p99/max {:.1}/{:.1}/{:.1} us, {} deadline misses, {} skipped periods, {} rt allocations after warm-up, {} rt minor faults, {} records written ({} dropped), {} commands published, {} car command datagrams sent ({} failed, {} skipped)",
        s.cycles,
        s.wake.p50 as f64 / 1e3,
        s.wake.p99 as f64 / 1e3,
        s.wake.max as f64 / 1e3,
        s.compute.p50 as f64 / 1e3,
        s.compute.p99 as f64 / 1e3,
        s.compute.max as f64 / 1e3,
        s.deadline_misses,
        s.skipped_periods,
        s.rt_allocs_after_warmup,
        s.rt_minflt,
        s.records_written,
        s.records_dropped,
        s.commands_published,
        s.udp_sent,
        s.udp_failed,
        s.udp_skipped
    )
}

fn replay(cli: &Cli, file: &std::path::Path) -> Result<i32> {
    let cfg = load(&cli.config)?;
    let r = replay_file(&cfg, file)?;
    println!(
        "replayed {} records: {} identical, {} differing",
        r.records, r.identical, r.differing
    );
    for d in &r.differences {
        println!(
            "  cycle {} (command seq {}): {} bytes differ from byte {}; fields: {}",
            d.cycle, d.seq, d.bytes_differing, d.first_byte, d.fields
        );
    }
    for (want, got) in &r.gaps {
        println!(
            "  gap: expected cycle {want}, found {got} (records were dropped while recording)"
        );
    }
    if r.clock_mismatches > 0 {
        println!(
            "  {} records' solves read the clock more often than recorded",
            r.clock_mismatches
        );
    }
    if r.trailing_bytes > 0 {
        println!(
            "  {} trailing bytes (a truncated last record)",
            r.trailing_bytes
        );
    }
    if r.is_identical() {
        println!("outputs identical");
        Ok(0)
    } else {
        println!("outputs DIFFER");
        Ok(1)
    }
}

fn rt_bench(
    cli: &Cli,
    seconds: f64,
    priority: Option<u32>,
    obstacles: usize,
    no_cyclictest: bool,
    sequential: bool,
) -> Result<()> {
    let mut cfg = load(&cli.config)?;
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= 86_400.0) {
        return Err(anyhow!(
            "--seconds {seconds}: expected a number in (0, 86400]"
        ));
    }
    if let Some(p) = priority {
        if p > 99 {
            return Err(anyhow!("--priority {p}: expected 0..=99"));
        }
        cfg.controller.realtime_priority = p;
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, stop.clone())?;
    }
    let cc = &cfg.controller;
    let mut opts = RunOptions::new(InputKind::Generated {
        n_obstacles: obstacles,
        seed: 1,
        frame_period_us: 10_000,
        advice_period_ms: 100,
    });
    opts.publish = false;
    opts.record = cli.record.clone();
    opts.duration = Some(Duration::from_secs_f64(seconds));
    opts.stop = stop;
    println!(
        "rt-bench: period {} us, priority {} ({}), affinity {:?}, mlockall {}, {} obstacles, horizon {} x {} s, {} s",
        cc.period_us,
        cc.realtime_priority,
        if cc.realtime_priority > 0 {
            "SCHED_FIFO"
        } else {
            "SCHED_OTHER"
        },
        cc.cpu_affinity,
        cc.lock_memory,
        obstacles,
        cfg.horizon.steps,
        cfg.horizon.step,
        seconds
    );
    let use_cyclictest = if no_cyclictest {
        false
    } else if cyclictest_available() {
        true
    } else {
        println!("cyclictest not installed (Debian package rt-tests): corra figures only");
        false
    };
    let loops = ((seconds * 1e6) / cc.period_us as f64).ceil().max(1.0) as u64;
    // By default cyclictest measures over the same time window as the loop, so that both
    // see the same machine (on a shared VM the noise changes from minute to minute).
    let concurrent = if use_cyclictest && !sequential {
        match spawn_cyclictest(cc.period_us, cc.realtime_priority, loops, &cc.cpu_affinity) {
            Ok(c) => Some(c),
            Err(e) => {
                println!("cyclictest: {e}");
                None
            }
        }
    } else {
        None
    };
    let s = run(&cfg, &opts)?;
    if let Some(f) = s.setup.failures() {
        println!("REAL-TIME SET-UP FAILED: {f}");
    }
    let cyc_result = match concurrent {
        Some(child) => Some(finish_cyclictest(child)),
        None if use_cyclictest && sequential => Some(run_cyclictest(
            cc.period_us,
            cc.realtime_priority,
            loops,
            &cc.cpu_affinity,
        )),
        None => None,
    };
    let cyc = match cyc_result {
        Some(Ok(r)) => {
            println!(
                "cyclictest ran {} ({} wake-ups)",
                if sequential {
                    "after the loop"
                } else {
                    "at the same time"
                },
                r.samples
            );
            Some(r)
        }
        Some(Err(e)) => {
            println!("cyclictest: {e}");
            None
        }
        None => None,
    };
    println!();
    print!("{}", wake_table(&s.wake, cyc.as_ref()));
    println!();
    println!("{:<10} {:>12}", "compute", "corra (us)");
    for (n, v) in [
        ("min", s.compute.min),
        ("p50", s.compute.p50),
        ("p99", s.compute.p99),
        ("p99.9", s.compute.p999),
        ("max", s.compute.max),
    ] {
        println!("{n:<10} {:>12.1}", v as f64 / 1e3);
    }
    println!();
    println!("cycles                      {}", s.cycles);
    let cyc_miss = cyc
        .as_ref()
        .map(|c| c.overflows.to_string())
        .unwrap_or_else(|| "-".into());
    println!(
        "deadline misses             {} (cyclictest wake-ups later than one period: {cyc_miss})",
        s.deadline_misses
    );
    println!("skipped periods             {}", s.skipped_periods);
    println!(
        "rt allocations after warm-up {}{}",
        s.rt_allocs_after_warmup,
        if s.alloc_counting {
            ""
        } else {
            " (counting allocator not active!)"
        }
    );
    println!(
        "rt page faults after warm-up {} minor, {} major",
        s.rt_minflt, s.rt_majflt
    );
    println!(
        "step modes                  {} normal, {} minimum-risk ({} infeasible), {} llm lambda, {} fallback",
        s.counters.normal,
        s.counters.minimum_risk,
        s.counters.infeasible,
        s.counters.lambda_llm,
        s.counters.lambda_fallback
    );
    if let Some(c) = &cyc {
        let ratio = s.wake.p99 as f64 / 1e3 / (c.p99_us.max(1) as f64);
        println!(
            "wake p99 ratio corra/cyclictest {ratio:.2} (goal <= 1.5): {}",
            if ratio <= 1.5 { "met" } else { "NOT met" }
        );
    }
    Ok(())
}
