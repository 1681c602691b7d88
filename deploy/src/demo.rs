//! `corra demo`: the whole system on a workstation. Starts `vicon-ingest` (built-in traffic
//! simulator), `corra-controller` and `llm-bridge` from the directory of the `corra`
//! executable with a private iceoryx2 prefix and root path, records frames, advice,
//! commands and health from shared memory, restarts the bridge if it dies, stops on
//! Ctrl-C or after `--seconds`, then prints a summary and writes a report folder.

use crate::report::{self, Geometry, Recording};
use crate::top::{Polled, Watcher, process_name, state_name};
use anyhow::{Context, Result, anyhow, bail};
use controller::Params;
use controller::config::Config;
use std::fs::File;
use std::io::IsTerminal;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// A corra config (default: the built-in full-scale defaults). Its [ipc] and
    /// [vicon] source/bind are replaced by private demo values.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// A simulator scenario file (default: the simulator's built-in scenario).
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Most scenario seconds to run (from the first traffic frame). The demo ends earlier
    /// once every obstacle has been behind the ego for `--after-pass` seconds.
    #[arg(long, default_value_t = 40.0, value_name = "S")]
    pub seconds: f64,
    /// Seconds to keep running after the ego has passed every obstacle (negative: never
    /// stop early; the demo then ends at `--seconds` or when the scenario ends).
    #[arg(
        long,
        default_value_t = 2.0,
        value_name = "S",
        allow_negative_numbers = true
    )]
    pub after_pass: f64,
    /// Times of the trajectory snapshots (Fig. 3), s, comma-separated (the paper's by default).
    #[arg(long, default_value = "1,5,7,10", value_name = "T,..")]
    pub snapshots: String,
    /// Report folder (default: ./corra-demo-<unix time>).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Where the three binaries are (default: the directory of this executable).
    #[arg(long, value_name = "DIR")]
    pub bin_dir: Option<PathBuf>,
    /// Also make the controller write a flight recording, DIR/flight.rec (for `corra plot`
    /// and `corra-controller replay`).
    #[arg(long)]
    pub record: bool,
    /// Times the demo restarts llm-bridge when it exits (300 ms after each exit); after
    /// that it leaves the bridge down and the controller uses its rule-based lambda. A
    /// bridge that cannot start would otherwise be restarted three times a second for the
    /// whole run.
    #[arg(long, default_value_t = 20, value_name = "N")]
    pub max_bridge_restarts: u32,
}

/// How long the processes get to deliver the first frame.
const STARTUP_TIMEOUT: Duration = Duration::from_secs(20);
/// How long a process gets to exit after SIGTERM before SIGKILL.
const STOP_TIMEOUT: Duration = Duration::from_secs(3);

/// One supervised child process.
struct Proc {
    name: &'static str,
    path: PathBuf,
    config: PathBuf,
    log: PathBuf,
    child: Option<Child>,
    /// Started before (the log is then appended to, not truncated).
    started: bool,
}

impl Proc {
    fn spawn(&mut self) -> Result<()> {
        let log = File::options()
            .create(true)
            .write(true)
            .append(self.started)
            .truncate(!self.started)
            .open(&self.log)
            .with_context(|| format!("opening log {}", self.log.display()))?;
        let err = log.try_clone()?;
        // Own process group: a terminal's Ctrl-C reaches only the demo, which then stops
        // the processes itself (and does not mistake their exit for a crash).
        use std::os::unix::process::CommandExt;
        let child = Command::new(&self.path)
            .process_group(0)
            .arg("--config")
            .arg(&self.config)
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(err)
            .spawn()
            .with_context(|| format!("starting {}", self.path.display()))?;
        self.child = Some(child);
        self.started = true;
        Ok(())
    }

    /// Some((exit description, exited with status 0)) when the process has exited.
    fn exited(&mut self) -> Option<(String, bool)> {
        let c = self.child.as_mut()?;
        match c.try_wait() {
            Ok(Some(status)) => {
                self.child = None;
                Some((status.to_string(), status.success()))
            }
            Ok(None) => None,
            Err(e) => Some((format!("cannot be waited for: {e}"), false)),
        }
    }

    fn stop(&mut self) {
        let Some(mut c) = self.child.take() else {
            return;
        };
        if let Ok(pid) = i32::try_from(c.id()) {
            // SAFETY: kill(2) on our own child's pid with a valid signal number.
            unsafe { libc::kill(pid, libc::SIGTERM) };
        }
        let until = Instant::now() + STOP_TIMEOUT;
        while Instant::now() < until {
            if let Ok(Some(_)) = c.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        eprintln!(
            "corra demo: {} did not stop within {STOP_TIMEOUT:?} of SIGTERM, killing it",
            self.name
        );
        let _ = c.kill();
        let _ = c.wait();
    }

    fn log_tail(&self, lines: usize) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let v: Vec<&str> = text.lines().collect();
        v[v.len().saturating_sub(lines)..].join("\n")
    }
}

/// A free UDP port on loopback for the simulator's datagrams (two demos never share one).
fn free_udp_port() -> Result<u16> {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").context("binding a loopback UDP socket")?;
    Ok(s.local_addr()?.port())
}

/// The demo's config text: the user's config (or the defaults) with private IPC names, the
/// simulator as source on a free loopback port, the scenario (path and text; its `[road]`
/// `n_lanes` and `lane_width` fill in what the config leaves unset), no hard real-time
/// requirement (a workstation may lack the privileges), and the car: a bicycle ego unless
/// the config sets `vehicle.model`, whose commands go to `output.udp` (loopback
/// `car_port` unless set) where the simulator receives them as a car would. Validated
/// like any config.
pub fn demo_config_text(
    base: &str,
    origin: &str,
    prefix: &str,
    root_path: &str,
    port: u16,
    car_port: u16,
    scenario: Option<(&Path, &str)>,
) -> Result<(String, Config)> {
    let mut table: toml::Table = base.parse().map_err(|e| anyhow!("config {origin}: {e}"))?;
    fn section<'a>(t: &'a mut toml::Table, name: &str) -> Result<&'a mut toml::Table> {
        t.entry(name.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| anyhow!("config: [{name}] must be a table"))
    }
    let ipc = section(&mut table, "ipc")?;
    ipc.insert("prefix".into(), prefix.into());
    ipc.insert("root_path".into(), root_path.into());
    let vicon = section(&mut table, "vicon")?;
    vicon.insert("source".into(), "sim".into());
    vicon.insert("bind".into(), format!("127.0.0.1:{port}").into());
    vicon.insert(
        "allowed_senders".into(),
        toml::Value::Array(vec!["127.0.0.1".into()]),
    );
    if let Some((path, text)) = scenario {
        vicon.insert("scenario".into(), path.display().to_string().into());
        let scn: toml::Table = text
            .parse()
            .map_err(|e| anyhow!("scenario {}: {e}", path.display()))?;
        if let Some(road) = scn.get("road").and_then(toml::Value::as_table) {
            let cfg_road = section(&mut table, "road")?;
            for key in ["n_lanes", "lane_width"] {
                if let Some(v) = road.get(key)
                    && !cfg_road.contains_key(key)
                {
                    cfg_road.insert(key.into(), v.clone());
                }
            }
        }
    }
    let ctl = section(&mut table, "controller")?;
    ctl.insert("require_realtime".into(), false.into());
    let vehicle = section(&mut table, "vehicle")?;
    let bicycle = match vehicle.get("model") {
        None => {
            vehicle.insert("model".into(), "bicycle".into());
            true
        }
        Some(m) => m.as_str() == Some("bicycle"),
    };
    let output = section(&mut table, "output")?;
    if bicycle && !output.contains_key("udp") {
        output.insert("udp".into(), format!("127.0.0.1:{car_port}").into());
    }
    let text = toml::to_string(&table).context("writing the demo config")?;
    let cfg = Config::from_toml_str(&text, origin)?;
    Ok((text, cfg))
}

/// Removes the private iceoryx2 files of a run: the root path and /dev/shm/<prefix>*.
fn cleanup_ipc(root: &Path, prefix: &str) {
    let _ = std::fs::remove_dir_all(root);
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with(prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

fn default_out() -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    PathBuf::from(format!("corra-demo-{secs}"))
}

fn status_line(w: &Watcher, rec: &Recording, restarts: u32) -> String {
    let t = rec.frames.last().map_or(0.0, |f| f.t);
    let mut s = format!("t={t:5.1} s");
    if let Some(f) = &w.frame {
        s += &format!(
            "  ego x={:6.1} y={:5.2} vx={:5.2}",
            f.ego.x, f.ego.y, f.ego.vx
        );
    } else {
        s += "  waiting for frames";
    }
    if let Some(c) = &w.command {
        let lam: Vec<String> = c
            .lambda
            .iter()
            .take((c.n_obstacles as usize).min(c.lambda.len()))
            .map(|l| format!("{}:{:+}", l.obstacle_id, l.lambda))
            .collect();
        s += &format!(
            "  {} solve={}us lambda=[{}]",
            report::mode_name(c.mode),
            c.solve_ns / 1000,
            lam.join(" ")
        );
    }
    match &w.advice {
        Some(a) => {
            s += &format!("  advice={}", report::advice_source_name(a.source));
        }
        None => s += "  advice=none",
    }
    if restarts > 0 {
        s += &format!(" (bridge restarts {restarts})");
    }
    s
}

/// `corra demo`: checks the options, writes the demo config into the report folder, runs
/// the demo and removes its iceoryx2 files.
pub fn run(args: &DemoArgs) -> Result<()> {
    let snapshots = check_args(args)?;
    let bin_dir = find_binaries(args)?;
    let (scenario, base, origin) = read_inputs(args)?;

    let out = args.out.clone().unwrap_or_else(default_out);
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let out = std::fs::canonicalize(&out)?;

    let tag = format!("{}_{}", std::process::id(), ipc_nanos() % 1_000_000_000);
    let prefix = format!("corra_demo_{tag}_");
    let root = std::env::temp_dir().join(format!("corra-demo-{tag}"));
    let root_path = format!("{}/", root.join("iceoryx2").display());
    let (mut text, mut cfg) = demo_config_text(
        &base,
        &origin,
        &prefix,
        &root_path,
        free_udp_port()?,
        free_udp_port()?,
        scenario.as_ref().map(|(p, t)| (p.as_path(), t.as_str())),
    )?;
    if args.record {
        (text, cfg) = with_recorder(&text, &origin, &out.join("flight.rec"))?;
    }
    let cfg_path = out.join("config.toml");
    std::fs::write(
        &cfg_path,
        format!("# written by corra demo from {origin}\n{text}"),
    )?;
    let params = Params::from_config(&cfg);
    let geometry = Geometry::from_params(&params);

    let result = run_inner(
        args, &bin_dir, &out, &cfg_path, &cfg, &params, geometry, &snapshots,
    );
    cleanup_ipc(&root, &prefix);
    result
}

/// Checks `--seconds` and `--after-pass`; returns the `--snapshots` times.
fn check_args(args: &DemoArgs) -> Result<Vec<f64>> {
    if !(args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 3600.0) {
        bail!(
            "--seconds {}: expected a number of seconds in (0, 3600]",
            args.seconds
        );
    }
    if !args.after_pass.is_finite() {
        bail!(
            "--after-pass {}: expected a number of seconds (negative: never stop early)",
            args.after_pass
        );
    }
    report::plots::parse_snapshots(&args.snapshots)
        .map_err(|e| anyhow!("--snapshots {:?}: {e}", args.snapshots))
}

/// The directory of the three binaries (`--bin-dir`, else the corra executable's), once
/// each is found there.
fn find_binaries(args: &DemoArgs) -> Result<PathBuf> {
    let bin_dir = match &args.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()
            .context("locating the corra executable")?
            .parent()
            .map(Path::to_path_buf)
            .ok_or_else(|| anyhow!("the corra executable has no parent directory"))?,
    };
    let names = ["vicon-ingest", "corra-controller", "llm-bridge"];
    for n in names {
        let p = bin_dir.join(n);
        if !p.is_file() {
            bail!(
                "{} not found: corra demo starts the three binaries next to corra; build them with `cargo build --release --workspace --bins` (or pass --bin-dir)",
                p.display()
            );
        }
    }
    Ok(bin_dir)
}

/// A scenario of the demo: its canonical path and text.
type ScenarioFile = (PathBuf, String);

/// Reads the `--scenario` file (if any) and the `--config` text with a name for its
/// origin (without `--config`: no text, from "the built-in defaults").
fn read_inputs(args: &DemoArgs) -> Result<(Option<ScenarioFile>, String, String)> {
    let scenario = match &args.scenario {
        Some(s) => {
            let path =
                std::fs::canonicalize(s).with_context(|| format!("--scenario {}", s.display()))?;
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("--scenario {}: reading it", path.display()))?;
            Some((path, text))
        }
        None => None,
    };
    let (base, origin) = match &args.config {
        Some(p) => (
            std::fs::read_to_string(p)
                .with_context(|| format!("--config {}: reading it", p.display()))?,
            p.display().to_string(),
        ),
        None => (String::new(), "the built-in defaults".to_string()),
    };
    Ok((scenario, base, origin))
}

/// The config text with `controller.recorder_path = rec` (an old `rec` is removed), and
/// its config.
fn with_recorder(text: &str, origin: &str, rec: &Path) -> Result<(String, Config)> {
    let _ = std::fs::remove_file(rec);
    let mut table: toml::Table = text.parse()?;
    if let Some(c) = table
        .get_mut("controller")
        .and_then(toml::Value::as_table_mut)
    {
        c.insert("recorder_path".into(), rec.display().to_string().into());
    }
    let text = toml::to_string(&table)?;
    let cfg = Config::from_toml_str(&text, origin)?;
    Ok((text, cfg))
}

fn ipc_nanos() -> u64 {
    shm_types::ipc::monotonic_ns()
}

/// Starts the three processes, records and supervises them until the run ends, stops
/// them and writes the report.
#[allow(clippy::too_many_arguments)]
fn run_inner(
    args: &DemoArgs,
    bin_dir: &Path,
    out: &Path,
    cfg_path: &Path,
    cfg: &Config,
    params: &Params,
    geometry: Geometry,
    snapshots: &[f64],
) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop))?;
    }
    // Subscribe before the publishers start, so nothing is missed.
    let mut w = Watcher::new(cfg, &format!("corra-demo-{}", std::process::id()))?;
    let mut procs = start_processes(bin_dir, out, cfg_path)?;
    let tty = std::io::stderr().is_terminal();
    let mut run = DemoLoop::new(tty);
    let failure = run.watch(args, out, &geometry, &stop, &mut w, &mut procs)?;
    if tty {
        eprintln!();
    }
    let mut rec = run.rec;
    // Final health records, then stop in reverse order of importance.
    collect_health(&mut w, &mut rec);
    rec.bridge_restarts = run.restarts;
    for p in procs.iter_mut().rev() {
        p.stop();
    }
    if let Some(f) = failure {
        bail!("corra demo failed: {f}");
    }
    if rec.frames.is_empty() {
        bail!("corra demo: no traffic frame was recorded");
    }
    write_report(&rec, out, params, geometry, snapshots)
}

/// Starts vicon-ingest, corra-controller and llm-bridge from `bin_dir`, each logging to
/// `out/<name>.log`.
fn start_processes(bin_dir: &Path, out: &Path, cfg_path: &Path) -> Result<[Proc; 3]> {
    let mk = |name: &'static str| Proc {
        name,
        path: bin_dir.join(name),
        config: cfg_path.to_path_buf(),
        log: out.join(format!("{name}.log")),
        child: None,
        started: false,
    };
    let mut procs = [mk("vicon-ingest"), mk("corra-controller"), mk("llm-bridge")];
    for p in procs.iter_mut() {
        p.spawn()?;
    }
    eprintln!(
        "corra demo: started {} (logs and report in {})",
        procs.iter().map(|p| p.name).collect::<Vec<_>>().join(", "),
        out.display()
    );
    Ok(procs)
}

/// The demo loop's state: the recording so far and the supervision's bookkeeping.
struct DemoLoop {
    rec: Recording,
    started: Instant,
    restarts: u32,
    bridge_down_since: Option<Instant>,
    next_status: Instant,
    last_frame_seq: u64,
    last_cmd_seq: Option<u64>,
    last_adv_seq: Option<u64>,
    passed_since: Option<f64>,
    /// Stderr is a terminal: the status line is redrawn in place.
    tty: bool,
}

impl DemoLoop {
    /// The state at the start of the run (`tty`: stderr is a terminal).
    fn new(tty: bool) -> Self {
        Self {
            rec: Recording::default(),
            started: Instant::now(),
            restarts: 0,
            bridge_down_since: None,
            next_status: Instant::now(),
            last_frame_seq: 0,
            last_cmd_seq: None,
            last_adv_seq: None,
            passed_since: None,
            tty,
        }
    }

    /// Records and supervises until the run ends (interrupt, `--seconds`, every obstacle
    /// passed, the scenario's end, or a failure); returns the failure, if any.
    fn watch(
        &mut self,
        args: &DemoArgs,
        out: &Path,
        geometry: &Geometry,
        stop: &AtomicBool,
        w: &mut Watcher,
        procs: &mut [Proc],
    ) -> Result<Option<String>> {
        loop {
            if stop.load(Ordering::Relaxed) {
                eprintln!("\ncorra demo: interrupted, stopping");
                return Ok(None);
            }
            self.record(w.poll());
            if let ControlFlow::Break(failure) = self.check_end(args, geometry) {
                return Ok(failure);
            }
            // Supervision: the bridge is restarted, the others must not die.
            if stop.load(Ordering::Relaxed) {
                continue;
            }
            if let ControlFlow::Break(failure) = self.supervise(args, out, procs)? {
                return Ok(failure);
            }
            self.print_status(w);
            std::thread::sleep(Duration::from_millis(3));
        }
    }

    /// Adds the polled frame, command and advice to the recording when they are new.
    fn record(&mut self, polled: Polled) {
        if let Some(f) = polled.frame
            && f.seq != self.last_frame_seq
        {
            self.last_frame_seq = f.seq;
            self.rec.push_frame(&f);
        }
        if let Some(c) = polled.command
            && self.last_cmd_seq != Some(c.seq)
        {
            self.last_cmd_seq = Some(c.seq);
            self.rec.push_command(&c);
        }
        if let Some(a) = polled.advice
            && self.last_adv_seq != Some(a.seq)
        {
            self.last_adv_seq = Some(a.seq);
            self.rec.push_advice(&a);
        }
    }

    /// Breaks at `--seconds` of scenario time, `--after-pass` seconds after every
    /// obstacle was passed, or (with a failure) when no frame came within the startup time.
    fn check_end(&mut self, args: &DemoArgs, geometry: &Geometry) -> ControlFlow<Option<String>> {
        let t = self.rec.frames.last().map_or(0.0, |f| f.t);
        if t >= args.seconds {
            return ControlFlow::Break(None);
        }
        if let Some(f) = self.rec.frames.last() {
            if report::all_passed(f, geometry) {
                let since = *self.passed_since.get_or_insert(f.t);
                if args.after_pass >= 0.0 && f.t - since >= args.after_pass {
                    eprintln!("\ncorra demo: every obstacle passed, stopping");
                    return ControlFlow::Break(None);
                }
            } else {
                self.passed_since = None;
            }
        }
        if self.rec.frames.is_empty() && self.started.elapsed() > STARTUP_TIMEOUT {
            return ControlFlow::Break(Some(format!(
                "no traffic frame within {STARTUP_TIMEOUT:?} of starting the processes"
            )));
        }
        ControlFlow::Continue(())
    }

    /// Looks at the processes' exits: breaks at the scenario's end (vicon-ingest exits
    /// with success) or, with a failure, when ingest or controller died; restarts the
    /// bridge 300 ms after it exited, at most `--max-bridge-restarts` times.
    fn supervise(
        &mut self,
        args: &DemoArgs,
        out: &Path,
        procs: &mut [Proc],
    ) -> Result<ControlFlow<Option<String>>> {
        let mut scenario_over = false;
        let mut failure = None;
        for p in procs.iter_mut() {
            if let Some((status, success)) = p.exited() {
                if p.name == "vicon-ingest" && success {
                    // The simulator's scenario is over: vicon-ingest ends with status 0.
                    // The run is complete (e.g. `--after-pass -1` or `--seconds` beyond the
                    // scenario's duration), not a failure.
                    eprintln!("\ncorra demo: the scenario ended (vicon-ingest {status}), stopping");
                    scenario_over = true;
                } else if p.name == "llm-bridge" {
                    eprintln!("\ncorra demo: llm-bridge exited ({status}), restarting it");
                    self.bridge_down_since = Some(Instant::now());
                } else {
                    failure = Some(format!(
                        "{} exited ({status}); last lines of {}:\n{}",
                        p.name,
                        p.log.display(),
                        p.log_tail(15)
                    ));
                }
            }
        }
        if failure.is_some() || scenario_over {
            return Ok(ControlFlow::Break(failure));
        }
        if let Some(since) = self.bridge_down_since
            && since.elapsed() > Duration::from_millis(300)
        {
            self.bridge_down_since = None;
            if self.restarts >= args.max_bridge_restarts {
                eprintln!(
                    "\ncorra demo: llm-bridge exited after {} restarts (--max-bridge-restarts {}), no more restarts (see {}); the controller uses its rule-based lambda",
                    self.restarts,
                    args.max_bridge_restarts,
                    out.join("llm-bridge.log").display()
                );
            } else {
                self.restarts += 1;
                if let Some(b) = procs.iter_mut().find(|p| p.name == "llm-bridge") {
                    b.spawn()?;
                }
            }
        }
        Ok(ControlFlow::Continue(()))
    }

    /// The status line when it is due: redrawn every 200 ms on a terminal, a new line
    /// every second otherwise.
    fn print_status(&mut self, w: &Watcher) {
        if Instant::now() >= self.next_status {
            let line = status_line(w, &self.rec, self.restarts);
            if self.tty {
                eprint!("\r\x1b[2K{line}");
            } else {
                eprintln!("{line}");
            }
            self.next_status += if self.tty {
                Duration::from_millis(200)
            } else {
                Duration::from_secs(1)
            };
        }
    }
}

/// Polls once more and keeps every process's last health record in the recording,
/// printing the detail of those that have one.
fn collect_health(w: &mut Watcher, rec: &mut Recording) {
    w.poll();
    for (code, h) in &w.health {
        let mut m: std::collections::BTreeMap<String, f64> = h
            .metrics()
            .iter()
            .map(|m| (m.name().to_string(), m.value))
            .collect();
        m.insert("pid".into(), h.pid as f64);
        m.insert("state".into(), h.state as f64);
        rec.health.insert(process_name(*code).to_string(), m);
        if !h.detail().is_empty() {
            eprintln!(
                "corra demo: {} {}: {}",
                process_name(*code),
                state_name(h.state),
                h.detail()
            );
        }
    }
}

/// Writes metrics.json, the CSVs, summary.txt and the plots into `out`, and prints the
/// summary and the report's files.
fn write_report(
    rec: &Recording,
    out: &Path,
    params: &Params,
    geometry: Geometry,
    snapshots: &[f64],
) -> Result<()> {
    let metrics = report::compute(rec, &geometry);
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&metrics)?,
    )?;
    report::write_csv(rec, out)?;
    let summary = report::summary_text(&metrics);
    std::fs::write(out.join("summary.txt"), &summary)?;
    if report::plots::font().is_none() {
        eprintln!(
            "corra demo: no TrueType font found (install fonts-dejavu-core): plots are drawn without text"
        );
    }
    let files = report::plots::write_all(
        &report::plots::PlotInput {
            rec,
            params,
            geometry,
            title: "corra demo",
            snapshots,
        },
        out,
    )?;
    print!("{summary}");
    println!("report: {}", out.display());
    for f in files {
        println!("  {}", f.display());
    }
    println!("  {}", out.join("metrics.json").display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_config_overrides_ipc_and_source_and_keeps_the_rest() {
        let base = "[road]\nn_lanes = 2\n[vicon]\nsource = \"udp\"\nbind = \"0.0.0.0:51001\"\n[controller]\nrequire_realtime = true\n";
        let (text, cfg) = demo_config_text(
            base,
            "test",
            "corra_demo_x_",
            "/tmp/corra-demo-x/iceoryx2/",
            40001,
            40002,
            Some((
                Path::new("/abs/scn.toml"),
                "[road]\nn_lanes = 3\nlane_width = 3.5\n",
            )),
        )
        .expect("valid");
        // The config's n_lanes wins; the scenario fills in the unset lane width.
        assert_eq!(cfg.road.n_lanes, 2);
        assert_eq!(cfg.road.lane_width, 3.5);
        assert_eq!(cfg.ipc.prefix, "corra_demo_x_");
        assert_eq!(cfg.ipc.root_path, "/tmp/corra-demo-x/iceoryx2/");
        assert_eq!(cfg.vicon.bind, "127.0.0.1:40001");
        assert_eq!(cfg.vicon.scenario, "/abs/scn.toml");
        assert!(!cfg.controller.require_realtime);
        assert_eq!(cfg.vicon.source, controller::config::SourceKind::Sim);
        // The car by default, its commands over loopback UDP.
        assert_eq!(cfg.vehicle.model, controller::config::VehicleModel::Bicycle);
        assert_eq!(cfg.output.udp, "127.0.0.1:40002");
        // The written text is itself a valid config.
        assert_eq!(Config::from_toml_str(&text, "again").expect("valid"), cfg);
        // A config that names the point mass keeps it, and no car output is added.
        let (_, pm) = demo_config_text(
            "[vehicle]\nmodel = \"point_mass\"\n",
            "test",
            "corra_demo_x_",
            "/tmp/corra-demo-x/iceoryx2/",
            40001,
            40002,
            None,
        )
        .expect("valid");
        assert_eq!(
            pm.vehicle.model,
            controller::config::VehicleModel::PointMass
        );
        assert!(!pm.output.udp_enabled());
    }

    #[test]
    fn demo_config_errors_name_the_problem() {
        let e = demo_config_text("[road\n", "bad.toml", "p_", "/tmp/x/", 1, 2, None)
            .expect_err("refused");
        assert!(e.to_string().contains("bad.toml"), "{e}");
        let e = demo_config_text("road = 3\n", "bad.toml", "p_", "/tmp/x/", 1, 2, None)
            .expect_err("refused");
        assert!(e.to_string().contains("road"), "{e}");
        let e = demo_config_text("ipc = 1\n", "bad.toml", "p_", "/tmp/x/", 1, 2, None)
            .expect_err("refused");
        assert!(e.to_string().contains("[ipc] must be a table"), "{e}");
        let e = demo_config_text(
            "",
            "ok.toml",
            "p_",
            "/tmp/x/",
            1,
            2,
            Some((Path::new("/s.toml"), "[road")),
        )
        .expect_err("refused");
        assert!(e.to_string().contains("scenario /s.toml"), "{e}");
    }
}
