//! `corra top`: a live view of the health records of the three processes (and of the
//! newest frame, advice and command), read from shared memory. `--once --json` prints one
//! machine-readable snapshot for scripts; when stdout is not a terminal the live view
//! prints plain lines instead of redrawing the screen.

use anyhow::{Context, Result};
use controller::config::Config;
use serde::Serialize;
use shm_types::ipc::{self, Sub};
use shm_types::{
    ControlCommand, Health, LambdaAdvice, PROC_CONTROLLER, PROC_LLM_BRIDGE, PROC_VICON_INGEST,
    STATE_DEGRADED, STATE_RUNNING, STATE_STARTING, STATE_STOPPING, TrafficFrame, service,
};
use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// A health record older than this is shown as stale.
pub const STALE_AFTER: Duration = Duration::from_millis(1000);

#[derive(Debug, clap::Args)]
pub struct TopArgs {
    /// The corra config whose [ipc] prefix and root path name the services to watch.
    #[arg(long, value_name = "FILE", default_value = "/etc/corra/corra.toml")]
    pub config: PathBuf,
    /// Print one snapshot and exit (exit status 2 when a process has no fresh record).
    #[arg(long)]
    pub once: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// How long `--once` listens for records, ms (records come at ~10 Hz).
    #[arg(long, default_value_t = 1500, value_name = "MS")]
    pub listen_ms: u64,
}

pub fn process_name(code: u32) -> &'static str {
    match code {
        PROC_VICON_INGEST => "vicon-ingest",
        PROC_CONTROLLER => "corra-controller",
        PROC_LLM_BRIDGE => "llm-bridge",
        _ => "unknown",
    }
}

pub fn state_name(code: u32) -> &'static str {
    match code {
        STATE_STARTING => "starting",
        STATE_RUNNING => "running",
        STATE_DEGRADED => "degraded",
        STATE_STOPPING => "stopping",
        _ => "unknown",
    }
}

/// The three processes every view expects.
pub const EXPECTED: [u32; 3] = [PROC_VICON_INGEST, PROC_CONTROLLER, PROC_LLM_BRIDGE];

/// Subscribers on all four services and the newest sample of each.
pub struct Watcher {
    health_sub: Sub<Health>,
    frame_sub: Sub<TrafficFrame>,
    advice_sub: Sub<LambdaAdvice>,
    command_sub: Sub<ControlCommand>,
    /// Newest health record per process code, with its arrival time.
    pub health: BTreeMap<u32, Health>,
    pub frame: Option<TrafficFrame>,
    pub advice: Option<LambdaAdvice>,
    pub command: Option<ControlCommand>,
    // The node must outlive the ports.
    _node: iceoryx2::node::Node<ipc::Svc>,
}

impl Watcher {
    pub fn new(cfg: &Config, node_name: &str) -> Result<Self> {
        let icfg = ipc::config(&cfg.ipc.prefix, &cfg.ipc.root_path)?;
        let node = ipc::node(node_name, &icfg)?;
        Ok(Self {
            health_sub: ipc::subscriber(&node, service::HEALTH)?,
            frame_sub: ipc::subscriber(&node, service::TRAFFIC_FRAME)?,
            advice_sub: ipc::subscriber(&node, service::LAMBDA_ADVICE)?,
            command_sub: ipc::subscriber(&node, service::CONTROL_COMMAND)?,
            health: BTreeMap::new(),
            frame: None,
            advice: None,
            command: None,
            _node: node,
        })
    }

    /// Takes everything new. Returns the new frame, advice and command (if any) so that a
    /// recorder sees each sample once.
    pub fn poll(&mut self) -> Polled {
        // Health has one publisher per process: drain all, keep the newest per process.
        while let Ok(Some(s)) = self.health_sub.receive() {
            let h = *s.payload();
            let newer = self
                .health
                .get(&h.process)
                .is_none_or(|old| h.stamp_ns >= old.stamp_ns || h.pid != old.pid);
            if newer {
                self.health.insert(h.process, h);
            }
        }
        let frame = ipc::take_latest(&self.frame_sub);
        let advice = ipc::take_latest(&self.advice_sub);
        let command = ipc::take_latest(&self.command_sub);
        if let Some(f) = frame {
            self.frame = Some(f);
        }
        if let Some(a) = advice {
            self.advice = Some(a);
        }
        if let Some(c) = command {
            self.command = Some(c);
        }
        Polled {
            frame,
            advice,
            command,
        }
    }

    pub fn snapshot(&self) -> Snapshot {
        let now = ipc::monotonic_ns();
        let age_ms = |stamp: u64| now.saturating_sub(stamp) as f64 * 1e-6;
        let mut processes = Vec::new();
        let mut missing = Vec::new();
        for code in EXPECTED {
            match self.health.get(&code) {
                Some(h) => processes.push(ProcessView {
                    process: process_name(code).to_string(),
                    pid: h.pid,
                    state: state_name(h.state).to_string(),
                    seq: h.seq,
                    age_ms: age_ms(h.stamp_ns),
                    stale: age_ms(h.stamp_ns) > STALE_AFTER.as_secs_f64() * 1e3,
                    uptime_s: h.uptime_ns as f64 * 1e-9,
                    detail: h.detail().to_string(),
                    metrics: h
                        .metrics()
                        .iter()
                        .map(|m| (m.name().to_string(), m.value))
                        .collect(),
                }),
                None => missing.push(process_name(code).to_string()),
            }
        }
        Snapshot {
            all_fresh: missing.is_empty() && processes.iter().all(|p| !p.stale),
            processes,
            missing,
            frame: self.frame.map(|f| StreamView {
                seq: f.seq,
                age_ms: age_ms(f.stamp_ns),
                detail: format!(
                    "{} obstacles, ego x={:.1} y={:.2} vx={:.2}",
                    f.n_obstacles, f.ego.x, f.ego.y, f.ego.vx
                ),
            }),
            advice: self.advice.map(|a| StreamView {
                seq: a.seq,
                age_ms: age_ms(a.heartbeat_ns),
                detail: format!(
                    "decision {} from {}",
                    a.decision_seq,
                    crate::report::advice_source_name(a.source)
                ),
            }),
            command: self.command.map(|c| StreamView {
                seq: c.seq,
                age_ms: age_ms(c.stamp_ns),
                detail: format!(
                    "mode {} ux={:.2} uy={:.2} solve {} us",
                    crate::report::mode_name(c.mode),
                    c.ux,
                    c.uy,
                    c.solve_ns / 1000
                ),
            }),
        }
    }
}

pub struct Polled {
    pub frame: Option<TrafficFrame>,
    pub advice: Option<LambdaAdvice>,
    pub command: Option<ControlCommand>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ProcessView {
    pub process: String,
    pub pid: u32,
    pub state: String,
    pub seq: u64,
    pub age_ms: f64,
    pub stale: bool,
    pub uptime_s: f64,
    pub detail: String,
    pub metrics: BTreeMap<String, f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct StreamView {
    pub seq: u64,
    pub age_ms: f64,
    pub detail: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Snapshot {
    /// Every expected process has a health record younger than 1 s.
    pub all_fresh: bool,
    pub processes: Vec<ProcessView>,
    /// Expected processes without any health record.
    pub missing: Vec<String>,
    pub frame: Option<StreamView>,
    pub advice: Option<StreamView>,
    pub command: Option<StreamView>,
}

/// The snapshot as a text table.
pub fn render(s: &Snapshot) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    for p in &s.processes {
        let _ = writeln!(
            out,
            "{:<17} pid {:<7} {:<9}{} up {:>7.1} s  {}",
            p.process,
            p.pid,
            p.state,
            if p.stale {
                format!(" STALE ({:.0} ms)", p.age_ms)
            } else {
                String::new()
            },
            p.uptime_s,
            p.detail
        );
        let mut line = String::from("   ");
        for (k, v) in &p.metrics {
            let item = format!(" {k}={}", crate::report::fmt_num(*v));
            if line.len() + item.len() > 100 {
                let _ = writeln!(out, "{line}");
                line = String::from("   ");
            }
            line.push_str(&item);
        }
        if line.trim().is_empty() {
            line.push_str(" (no metrics)");
        }
        let _ = writeln!(out, "{line}");
    }
    for m in &s.missing {
        let _ = writeln!(out, "{m:<17} NO HEALTH RECORD");
    }
    for (name, v) in [
        ("frame", &s.frame),
        ("advice", &s.advice),
        ("command", &s.command),
    ] {
        match v {
            Some(v) => {
                let _ = writeln!(
                    out,
                    "{name:<8} seq {:<8} age {:>7.1} ms  {}",
                    v.seq, v.age_ms, v.detail
                );
            }
            None => {
                let _ = writeln!(out, "{name:<8} none received");
            }
        }
    }
    out
}

pub fn run(args: &TopArgs) -> Result<()> {
    let cfg = Config::load(&args.config).with_context(|| {
        format!(
            "corra top reads the [ipc] section of {}",
            args.config.display()
        )
    })?;
    let mut w = Watcher::new(&cfg, &format!("corra-top-{}", std::process::id()))?;
    if args.once {
        let until = Instant::now() + Duration::from_millis(args.listen_ms.min(60_000));
        while Instant::now() < until {
            w.poll();
            if w.health.len() == EXPECTED.len() && w.command.is_some() && w.frame.is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let s = w.snapshot();
        if args.json {
            println!("{}", serde_json::to_string_pretty(&s)?);
        } else {
            print!("{}", render(&s));
        }
        if !s.all_fresh {
            let stale: Vec<&str> = s
                .processes
                .iter()
                .filter(|p| p.stale)
                .map(|p| p.process.as_str())
                .collect();
            anyhow::bail!(
                "not every process has a fresh health record (missing: {:?}, stale: {stale:?})",
                s.missing
            );
        }
        return Ok(());
    }

    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop))?;
    }
    let tty = std::io::stdout().is_terminal() && !args.json;
    let period = if tty {
        Duration::from_millis(500)
    } else {
        Duration::from_secs(1)
    };
    // The first view after the records of all processes had time to arrive (~10 Hz).
    let mut next = Instant::now() + Duration::from_millis(300);
    let mut out = std::io::stdout();
    while !stop.load(Ordering::Relaxed) {
        w.poll();
        if Instant::now() >= next {
            next += period;
            let s = w.snapshot();
            match print_view(&mut out, args, tty, &s) {
                // The reader went away (e.g. `corra top | head`): a normal end.
                Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(()),
                r => r?,
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

fn print_view(
    out: &mut std::io::Stdout,
    args: &TopArgs,
    tty: bool,
    s: &Snapshot,
) -> std::io::Result<()> {
    if args.json {
        writeln!(out, "{}", serde_json::to_string(s)?)?;
    } else if tty {
        // Clear the screen and redraw from the top.
        write!(
            out,
            "\x1b[H\x1b[2J corra top ({}), Ctrl-C to quit\n\n{}",
            args.config.display(),
            render(s)
        )?;
    } else {
        writeln!(out, "---")?;
        write!(out, "{}", render(s))?;
    }
    out.flush()?;
    Ok(())
}
