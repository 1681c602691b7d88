//! `vicon-ingest`: Vicon datagrams (live UDP, a replay log, or the built-in simulator over
//! loopback UDP) to road-frame traffic frames on iceoryx2 at the Vicon rate, plus the
//! process's health record. See `docs/ingest.md`.

use anyhow::{Context, Result, anyhow};
use clap::{Parser, ValueEnum};
use corra_config::{Config, ConfigError, ObstacleName, SourceKind};
use shm_types::alloc_count::{CountingAlloc, thread_allocations};
use shm_types::ipc::{self, Pub, monotonic_ns};
use shm_types::{
    ControlCommand, Health, SOURCE_REPLAY, SOURCE_SIM, SOURCE_UDP, STATE_DEGRADED, STATE_RUNNING,
    STATE_STOPPING, TrafficFrame, service,
};
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;
use vicon_ingest::assemble::{Assembler, Stats};
use vicon_ingest::car_link::CarLink;
use vicon_ingest::datagram::Reject;
use vicon_ingest::health::{HealthReporter, Latency};
use vicon_ingest::replay::Recorder;
use vicon_ingest::scenario::{Scenario, ScenarioEgo, ScenarioObstacle, ScenarioRoad};
use vicon_ingest::sim::Simulator;
use vicon_ingest::source::{Allowlist, Received, ReplaySource, Source, UdpSource};

/// Counts heap allocations per thread (for `--bench` and the `allocs_per_datagram`
/// health metric).
#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum SourceArg {
    Sim,
    Udp,
    Replay,
}

/// Vicon ingest for corra: publishes road-frame traffic frames on iceoryx2.
#[derive(Debug, Parser)]
#[command(name = "vicon-ingest", version)]
struct Args {
    /// The corra TOML config (e.g. configs/full_scale.toml).
    #[arg(long)]
    config: PathBuf,
    /// Source, overriding `vicon.source`.
    #[arg(long, value_enum)]
    source: Option<SourceArg>,
    /// Simulator scenario, overriding `vicon.scenario`.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Write every received datagram to this replay log (udp and sim sources).
    #[arg(long)]
    record: Option<PathBuf>,
    /// Replay log to read, overriding `vicon.replay_file` (implies --source replay).
    #[arg(long)]
    replay: Option<PathBuf>,
    /// Replay speed factor (1 = recorded timing, 0 = as fast as possible).
    #[arg(long, default_value_t = 1.0)]
    replay_speed: f64,
    /// Stop after this many seconds (default: run until SIGTERM/SIGINT, the end of a
    /// replay log, or the end of the simulated scenario).
    #[arg(long)]
    duration: Option<f64>,
    /// Print the per-frame benchmark (parse + estimate + publish, 13 objects) and exit.
    #[arg(long)]
    bench: bool,
    /// Frames of the benchmark.
    #[arg(long, default_value_t = 20_000)]
    bench_frames: usize,
}

fn main() {
    let args = Args::parse();
    let result = if args.bench {
        bench(&args)
    } else {
        run(&args).map(|()| release_ipc(&args))
    };
    // A configuration it cannot use: 78 (EX_CONFIG); any other failure: 1.
    if let Err(e) = result {
        corra_config::exit_on_error("vicon-ingest", &e, 1);
    }
}

/// After a clean exit: the last process of the domain removes iceoryx2's global
/// management segment (best effort, reported on stderr).
fn release_ipc(args: &Args) {
    if let Ok(cfg) = load_config(args)
        && let Err(e) = ipc::release_on_clean_exit(&cfg.ipc.prefix, &cfg.ipc.root_path)
    {
        eprintln!(
            "vicon-ingest: iceoryx2 global management segment: {:#}",
            anyhow::Error::from(e)
        );
    }
}

fn load_config(args: &Args) -> Result<Config> {
    let mut cfg = Config::load(&args.config)?;
    if let Some(s) = args.source {
        cfg.vicon.source = match s {
            SourceArg::Sim => SourceKind::Sim,
            SourceArg::Udp => SourceKind::Udp,
            SourceArg::Replay => SourceKind::Replay,
        };
    }
    if let Some(p) = &args.replay {
        cfg.vicon.source = SourceKind::Replay;
        cfg.vicon.replay_file = p.display().to_string();
    }
    if let Some(p) = &args.scenario {
        cfg.vicon.scenario = p.display().to_string();
    }
    cfg.validate()?;
    cfg.ipc.check_root_path()?;
    if let Some(d) = args.duration
        && !(d.is_finite() && d > 0.0)
    {
        return Err(anyhow!(
            "--duration {d}: expected a positive number of seconds"
        ));
    }
    if !(args.replay_speed.is_finite() && args.replay_speed >= 0.0) {
        return Err(anyhow!(
            "--replay-speed {}: expected a non-negative factor",
            args.replay_speed
        ));
    }
    Ok(cfg)
}

/// Publishes one frame: loan, write, send. Errors are counted, never fatal.
fn publish<T: Copy + core::fmt::Debug + iceoryx2::prelude::ZeroCopySend>(
    p: &Pub<T>,
    value: &T,
) -> bool {
    match p.loan_uninit() {
        Ok(s) => s.write_payload(*value).send().is_ok(),
        Err(_) => false,
    }
}

/// The traffic-frame publisher with its latency figures and error count.
struct FramePublisher {
    port: Pub<TrafficFrame>,
    latency: Latency,
    errors: u64,
}

impl FramePublisher {
    /// Publishes one completed frame, timing the publish; a failure is counted.
    fn publish_frame(&mut self, f: &TrafficFrame) {
        let t = monotonic_ns();
        if !publish(&self.port, f) {
            self.errors += 1;
        }
        self.latency.record(monotonic_ns().saturating_sub(t));
    }
}

struct SimThread {
    handle: std::thread::JoinHandle<Result<()>>,
    done: Arc<AtomicBool>,
    commands: Arc<AtomicU64>,
    /// Ground-truth collision steps and the smallest ego-obstacle gap (f64 bits).
    collisions: Arc<AtomicU64>,
    min_gap_bits: Arc<AtomicU64>,
}

/// Runs the simulator at the Vicon rate, sending its datagrams to `target` and publishing
/// ground truth on `corra/sim_truth`. The ego follows the newest `ControlCommand`; a
/// bicycle ego with `[output] udp` set takes the car command datagrams sent there instead,
/// as a car would ([`CarLink`]).
fn spawn_sim(
    mut sim: Simulator,
    cfg: &Config,
    target: SocketAddr,
    stop: Arc<AtomicBool>,
) -> Result<SimThread> {
    let done = Arc::new(AtomicBool::new(false));
    let commands = Arc::new(AtomicU64::new(0));
    let collisions = Arc::new(AtomicU64::new(0));
    let min_gap_bits = Arc::new(AtomicU64::new(f64::INFINITY.to_bits()));
    let (col2, gap2) = (collisions.clone(), min_gap_bits.clone());
    let ipc_cfg = ipc::config(&cfg.ipc.prefix, &cfg.ipc.root_path)?;
    let period_ns = (1e9 / cfg.vicon.rate_hz) as u64;
    let (d2, c2) = (done.clone(), commands.clone());
    let mut link = match (sim.car_params(), cfg.output.udp_enabled()) {
        (Some(_), true) => Some(CarLink::bind(&cfg.output.udp).with_context(|| {
            format!(
                "simulator: binding output.udp = {} to receive the car's commands",
                cfg.output.udp
            )
        })?),
        _ => None,
    };
    let handle = std::thread::Builder::new()
        .name("sim".into())
        .spawn(move || -> Result<()> {
            let result = (|| -> Result<()> {
                let node = ipc::node("vicon_ingest_sim", &ipc_cfg)?;
                let cmd_sub = ipc::subscriber::<ControlCommand>(&node, service::CONTROL_COMMAND)?;
                let truth_pub =
                    ipc::publisher::<TrafficFrame>(&node, vicon_ingest::SIM_TRUTH_SERVICE)?;
                let socket = UdpSocket::bind("127.0.0.1:0").context("simulator socket")?;
                let mut last_cmd: Option<ControlCommand> = None;
                let mut last_seq = None;
                let mut next = monotonic_ns();
                while !stop.load(Ordering::Relaxed) && !sim.done() {
                    if let Some(c) = ipc::take_latest(&cmd_sub) {
                        if last_seq != Some(c.seq) && link.is_none() {
                            c2.fetch_add(1, Ordering::Relaxed);
                            last_seq = Some(c.seq);
                        }
                        last_cmd = Some(c);
                    }
                    let mut truth = *sim.truth();
                    truth.stamp_ns = monotonic_ns();
                    publish(&truth_pub, &truth);
                    sim.emit(&mut |d| {
                        let _ = socket.send_to(d, target);
                    });
                    if let Some(l) = link.as_mut() {
                        let before = l.counts().accepted;
                        let car = l.poll(monotonic_ns());
                        c2.fetch_add(l.counts().accepted - before, Ordering::Relaxed);
                        sim.step_car(Some(&car));
                    } else {
                        sim.step(last_cmd.as_ref());
                    }
                    col2.store(sim.collision_steps(), Ordering::Relaxed);
                    gap2.store(sim.min_gap().to_bits(), Ordering::Relaxed);
                    next += period_ns;
                    let now = monotonic_ns();
                    if next > now {
                        std::thread::sleep(Duration::from_nanos(next - now));
                    } else if now - next > 10 * period_ns {
                        next = now; // fell far behind (suspended): do not race to catch up
                    }
                }
                Ok(())
            })();
            d2.store(true, Ordering::Relaxed);
            result
        })
        .context("starting the simulator thread")?;
    Ok(SimThread {
        handle,
        done,
        commands,
        collisions,
        min_gap_bits,
    })
}

/// In sim mode without a configured obstacle list, the scenario's names and ids are used
/// (so the published ids are the scenario's).
fn sim_roles(cfg: &mut Config, scenario: &Scenario) {
    if cfg.vicon.obstacles.is_empty() {
        cfg.vicon.obstacles = scenario
            .obstacles
            .iter()
            .map(|o| ObstacleName {
                name: o.name.clone(),
                id: o.id,
            })
            .collect();
    }
}

/// The ingest process: opens the source and the publishers, runs the datagram path until
/// it ends, then publishes the stopping health record and prints the summary.
fn run(args: &Args) -> Result<()> {
    let mut cfg = load_config(args)?;
    let stop = stop_flag()?;
    let scenario = sim_scenario(&mut cfg)?;

    let ipc_cfg = ipc::config(&cfg.ipc.prefix, &cfg.ipc.root_path)?;
    let node = ipc::node("vicon_ingest", &ipc_cfg)?;
    let frames_out = FramePublisher {
        port: ipc::publisher::<TrafficFrame>(&node, service::TRAFFIC_FRAME)?,
        latency: Latency::new(),
        errors: 0,
    };
    let health_pub = ipc::publisher::<Health>(&node, service::HEALTH)?;

    let (mut source, code, sim) = open_source(args, &cfg, scenario.as_ref(), &stop)?;
    let recorder = open_recorder(args, &cfg)?;
    let mut ingest = Ingest::new(args, &cfg, code, frames_out, health_pub, recorder);
    ingest.receive(&mut *source, sim.as_ref(), &stop)?;
    stop.store(true, Ordering::Relaxed);
    ingest.finish()?;
    finish_sim(sim)
}

/// A flag set by SIGTERM and SIGINT.
fn stop_flag() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, stop.clone())
        .context("installing the SIGTERM handler")?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, stop.clone())
        .context("installing the SIGINT handler")?;
    Ok(stop)
}

/// The sim source's scenario (its names and ids become the obstacle list when none is
/// configured); None for the other sources.
fn sim_scenario(cfg: &mut Config) -> Result<Option<Scenario>> {
    match cfg.vicon.source {
        SourceKind::Sim => {
            let s = Scenario::for_config(cfg).map_err(|e| {
                ConfigError::file("vicon.scenario", "--scenario", &cfg.vicon.scenario, e)
            })?;
            sim_roles(cfg, &s);
            Ok(Some(s))
        }
        _ => Ok(None),
    }
}

/// Opens the configured datagram source with its source code; for the sim source also
/// starts the simulator thread, sending over loopback.
fn open_source(
    args: &Args,
    cfg: &Config,
    scenario: Option<&Scenario>,
    stop: &Arc<AtomicBool>,
) -> Result<(Box<dyn Source>, u32, Option<SimThread>)> {
    Ok(match cfg.vicon.source {
        SourceKind::Udp => {
            let addr: SocketAddr = cfg
                .vicon
                .bind
                .parse()
                .map_err(|e| anyhow!("vicon.bind {:?}: {e}", cfg.vicon.bind))?;
            let s = UdpSource::bind(addr).with_context(|| {
                format!("vicon.bind = \"{addr}\": cannot bind (is it this computer's address on the Vicon network?)")
            })?;
            eprintln!(
                "vicon-ingest: receiving on UDP {addr}, kernel receive buffer {} bytes",
                s.recv_buffer_bytes()
            );
            (Box::new(s), SOURCE_UDP, None)
        }
        SourceKind::Replay => {
            let s = ReplaySource::open(Path::new(&cfg.vicon.replay_file), args.replay_speed)
                .map_err(|e| {
                    ConfigError::file("vicon.replay_file", "--replay", &cfg.vicon.replay_file, e)
                })?;
            eprintln!(
                "vicon-ingest: replaying {} datagrams from {}",
                s.len(),
                cfg.vicon.replay_file
            );
            (Box::new(s), SOURCE_REPLAY, None)
        }
        SourceKind::Sim => {
            let s =
                UdpSource::bind("127.0.0.1:0".parse()?).context("binding the loopback socket")?;
            let target = s.local_addr()?;
            let scenario = scenario.ok_or_else(|| anyhow!("no scenario"))?;
            let simulator = Simulator::new(scenario, cfg)?;
            eprintln!(
                "vicon-ingest: simulating scenario {:?} ({} obstacles, {} s) over loopback {target}",
                scenario.name,
                scenario.obstacles.len(),
                scenario.duration_s
            );
            let t = spawn_sim(simulator, cfg, target, stop.clone())?;
            (Box::new(s), SOURCE_SIM, Some(t))
        }
    })
}

/// A replay log written to a file.
type FileRecorder = Recorder<std::io::BufWriter<std::fs::File>>;

/// The replay log of `--record` (refused with the replay source).
fn open_recorder(args: &Args, cfg: &Config) -> Result<Option<FileRecorder>> {
    match &args.record {
        Some(p) if cfg.vicon.source != SourceKind::Replay => {
            Ok(Some(Recorder::create(p).with_context(|| {
                format!("creating the replay log {}", p.display())
            })?))
        }
        Some(_) => Err(anyhow!(
            "--record is for the udp and sim sources, not replay"
        )),
        None => Ok(None),
    }
}

/// The datagram path from the source to the published frames, with the health record's
/// figures.
struct Ingest {
    allow: Allowlist,
    asm: Assembler,
    recorder: Option<FileRecorder>,
    frames_out: FramePublisher,
    health_pub: Pub<Health>,
    reporter: HealthReporter,
    parse_lat: Latency,
    health_period_ns: u64,
    next_health: u64,
    deadline: Option<u64>,
    buf: Vec<u8>,
    record_errors: u64,
    /// Allocations on the datagram path (recv to publish), for the health record.
    path_allocs: u64,
    path_datagrams: u64,
    /// Vicon frame numbers per second of wall time (to compare with vicon.rate_hz).
    prev_rate_frame: u64,
    prev_rate_ns: u64,
}

impl Ingest {
    /// The path for source `code`, with the allowlist and the assembler of `cfg`.
    fn new(
        args: &Args,
        cfg: &Config,
        code: u32,
        frames_out: FramePublisher,
        health_pub: Pub<Health>,
        recorder: Option<FileRecorder>,
    ) -> Self {
        // The simulator sends from loopback to an ephemeral loopback port: only it is
        // allowed there, whatever `vicon.allowed_senders` names for the live stream.
        let allow = if cfg.vicon.source == SourceKind::Sim {
            Allowlist::new(&["127.0.0.1".to_string()])
        } else {
            Allowlist::new(&cfg.vicon.allowed_senders)
        };
        // Obstacle candidates must be on the road, with half a lane of margin.
        let lane_w = cfg.road.lane_width;
        let road_w = f64::from(cfg.road.n_lanes) * lane_w;
        let asm = Assembler::new(&cfg.vicon, code).with_road(-0.5 * lane_w, road_w + 0.5 * lane_w);
        let start = monotonic_ns();
        Self {
            allow,
            asm,
            recorder,
            frames_out,
            health_pub,
            reporter: HealthReporter::new(start),
            parse_lat: Latency::new(),
            health_period_ns: (1e9 / cfg.controller.health_rate_hz) as u64,
            next_health: start,
            deadline: args.duration.map(|d| start + (d * 1e9) as u64),
            buf: vec![0u8; 65_536],
            record_errors: 0,
            path_allocs: 0,
            path_datagrams: 0,
            prev_rate_frame: 0,
            prev_rate_ns: start,
        }
    }

    /// Receives, assembles and publishes until `stop`, `--duration`, the simulator's end
    /// or the replay's end; the health record goes out every health period.
    fn receive(
        &mut self,
        source: &mut dyn Source,
        sim: Option<&SimThread>,
        stop: &AtomicBool,
    ) -> Result<()> {
        loop {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            let now = monotonic_ns();
            if self.deadline.is_some_and(|d| now >= d) {
                break;
            }
            if sim.is_some_and(|s| s.done.load(Ordering::Relaxed)) {
                // Publish what is pending, then stop.
                self.publish_pending(u64::MAX);
                break;
            }
            if now >= self.next_health {
                self.report_health(now, sim);
                self.next_health = now + self.health_period_ns;
            }
            let mut wait = self.next_health.saturating_sub(now).min(20_000_000);
            if let Some(due) = self.asm.poll_due_in(now) {
                wait = wait.min(due);
            }
            match source.recv(&mut self.buf, Duration::from_nanos(wait.max(50_000)))? {
                Received::Datagram {
                    len,
                    from,
                    recorded_ns,
                } => {
                    if !self.datagram(len, from, recorded_ns) {
                        continue;
                    }
                }
                Received::Timeout => {}
                Received::End => {
                    self.publish_pending(u64::MAX);
                    break;
                }
            }
            self.publish_pending(monotonic_ns());
        }
        Ok(())
    }

    /// Publishes the frames the assembler completes by `until` (u64::MAX: all pending).
    fn publish_pending(&mut self, until: u64) {
        self.asm
            .poll(until, &mut |f| self.frames_out.publish_frame(f));
    }

    /// Records, admits and assembles the datagram of `len` bytes in the buffer, publishing
    /// the frames it completes; false when its sender is not allowed.
    fn datagram(&mut self, len: usize, from: SocketAddr, recorded_ns: Option<u64>) -> bool {
        let t0 = monotonic_ns();
        let a0 = thread_allocations();
        let bytes = self.buf.get(..len).unwrap_or(&[]);
        if let Some(r) = self.recorder.as_mut()
            && r.write(t0, from, bytes).is_err()
        {
            self.record_errors += 1;
        }
        if !self.allow.allows(&from) {
            self.asm.count_reject(Reject::SenderNotAllowed);
            return false;
        }
        // The admission rule judges timing by arrival times: a replay's own, whatever its
        // speed, so that it decides as the live run did.
        let (parse_lat, frames_out) = (&mut self.parse_lat, &mut self.frames_out);
        self.asm
            .datagram_at(bytes, t0, recorded_ns.unwrap_or(t0), &mut |f| {
                parse_lat.record(monotonic_ns().saturating_sub(t0));
                frames_out.publish_frame(f);
            });
        self.path_allocs += thread_allocations() - a0;
        self.path_datagrams += 1;
        true
    }

    /// Publishes the running health record (degraded before the first frame or after a
    /// replay-log write error) with the frame rate, frame age, allocations and the
    /// simulator's figures.
    fn report_health(&mut self, now: u64, sim: Option<&SimThread>) {
        let last = self.asm.last_frame();
        let (vicon_rate, frame_age_ms) = if self.asm.stats().frames == 0 {
            (0.0, -1.0)
        } else {
            let dt = now.saturating_sub(self.prev_rate_ns) as f64 * 1e-9;
            let rate = if self.prev_rate_frame > 0 && dt > 0.0 {
                last.vicon_frame.saturating_sub(self.prev_rate_frame) as f64 / dt
            } else {
                0.0
            };
            (rate, now.saturating_sub(last.stamp_ns) as f64 * 1e-6)
        };
        self.prev_rate_frame = last.vicon_frame;
        self.prev_rate_ns = now;
        let sim_count = |a: fn(&SimThread) -> &AtomicU64| {
            sim.map_or(0.0, |s| a(s).load(Ordering::Relaxed) as f64)
        };
        let extra = [
            ("vicon_frame_rate_hz", vicon_rate),
            ("last_frame_age_ms", frame_age_ms),
            (
                "allocs_per_datagram",
                self.path_allocs as f64 / self.path_datagrams.max(1) as f64,
            ),
            ("sim_commands", sim_count(|s| &s.commands)),
            ("record_errors", self.record_errors as f64),
            ("sim_collision_steps", sim_count(|s| &s.collisions)),
            (
                "sim_min_gap_m",
                sim.map_or(0.0, |s| {
                    let g = f64::from_bits(s.min_gap_bits.load(Ordering::Relaxed));
                    if g.is_finite() { g } else { 1e9 }
                }),
            ),
        ];
        let state = if self.asm.stats().frames == 0 || self.record_errors > 0 {
            STATE_DEGRADED
        } else {
            STATE_RUNNING
        };
        self.send_health(now, state, &extra);
    }

    /// Fills the health record with the assembler's and the publisher's figures and
    /// `extra`, and publishes it.
    fn send_health(&mut self, now: u64, state: u32, extra: &[(&str, f64)]) {
        let h = self.reporter.fill(
            now,
            state,
            self.asm.stats(),
            &self.parse_lat,
            &self.frames_out.latency,
            self.frames_out.errors,
            extra,
        );
        publish(&self.health_pub, h);
    }

    /// Flushes the replay log, publishes the stopping health record and prints the
    /// summary.
    fn finish(mut self) -> Result<()> {
        if let Some(r) = self.recorder.as_mut() {
            r.flush().context("flushing the replay log")?;
        }
        let now = monotonic_ns();
        self.send_health(now, STATE_STOPPING, &[]);
        print_summary(self.asm.stats(), &self.parse_lat, &self.frames_out.latency);
        Ok(())
    }
}

/// Prints the simulator's ground-truth figures and waits for its thread.
fn finish_sim(sim: Option<SimThread>) -> Result<()> {
    if let Some(s) = &sim {
        eprintln!(
            "vicon-ingest: simulator: {} new commands, {} collision steps (ground truth), min ego-obstacle gap {:.3} m",
            s.commands.load(Ordering::Relaxed),
            s.collisions.load(Ordering::Relaxed),
            f64::from_bits(s.min_gap_bits.load(Ordering::Relaxed))
        );
    }
    if let Some(s) = sim {
        s.handle
            .join()
            .map_err(|_| anyhow!("the simulator thread panicked"))??;
    }
    Ok(())
}

fn print_summary(st: &Stats, parse: &Latency, publish: &Latency) {
    let rejects: Vec<String> = Reject::ALL
        .iter()
        .filter(|r| st.rejects.get(**r) > 0)
        .map(|r| format!("{}={}", r.metric(), st.rejects.get(*r)))
        .collect();
    eprintln!(
        "vicon-ingest: {} frames from {} datagrams; missing frames {} in {} gaps (max {}); restarts {}; jumps followed {}; frame wraps {}; obstacle evictions {}; occluded {}; outliers {}; rejected {} [{}]; parse p50/p99 {:.1}/{:.1} us; publish p50/p99 {:.1}/{:.1} us",
        st.frames,
        st.datagrams,
        st.frames_missing,
        st.gap_events,
        st.max_gap_frames,
        st.restarts,
        st.jumps_followed,
        st.frame_wraps,
        st.evictions,
        st.occluded,
        st.outliers,
        st.rejects.total(),
        rejects.join(" "),
        parse.quantile_us(0.5),
        parse.quantile_us(0.99),
        publish.quantile_us(0.5),
        publish.quantile_us(0.99),
    );
}

/// The benchmark: 13 objects (ego + 12 obstacles) per 100 Hz frame in one 1024-byte
/// datagram, pre-generated by the simulator with noise; then per frame parse + assemble +
/// estimate, and publish on a private iceoryx2 prefix. Prints p50/p99/max and allocations
/// per frame.
fn bench(args: &Args) -> Result<()> {
    let mut cfg = Config::load(&args.config)?;
    let pid = std::process::id();
    let root = format!("/tmp/corra_ingest_bench_{pid}/");
    cfg.ipc.prefix = format!("corra_bench_{pid}_");
    cfg.ipc.root_path = root.clone();
    cfg.vicon.obstacles.clear();
    let lanes = cfg.road.n_lanes;
    let lw = cfg.road.lane_width;
    let scale = lw / 4.0;
    let scenario = Scenario {
        name: "bench_13_objects".into(),
        seed: 13,
        duration_s: 1e6,
        datagram_bytes: 1024,
        first_frame: 1,
        road: ScenarioRoad {
            n_lanes: lanes,
            lane_width: lw,
        },
        ego: ScenarioEgo {
            x: 0.0,
            lane: 0,
            speed: 20.0 * scale,
        },
        obstacles: (0..12)
            .map(|i| ScenarioObstacle {
                name: format!("car_{}", i + 1),
                id: i + 1,
                x: (30.0 + 25.0 * i as f64) * scale,
                lane: i % lanes,
                speed: (8.0 + (i % 7) as f64) * scale,
                behaviour: vicon_ingest::scenario::Behaviour::Constant,
            })
            .collect(),
        noise: vicon_ingest::scenario::ScenarioNoise {
            position_m: 0.002 * scale,
            ..Default::default()
        },
        command: Default::default(),
    };
    sim_roles(&mut cfg, &scenario);
    let mut sim = Simulator::new(&scenario, &cfg)?;
    let n = args.bench_frames.max(100);
    let mut datagrams: Vec<Vec<u8>> = Vec::with_capacity(n);
    for _ in 0..n {
        let mut one = Vec::new();
        sim.emit(&mut |d| one.push(d.to_vec()));
        if one.len() != 1 {
            return Err(anyhow!(
                "expected one datagram per frame, got {}",
                one.len()
            ));
        }
        datagrams.extend(one);
        sim.step(None);
    }
    let result = (|| -> Result<()> {
        let ipc_cfg = ipc::config(&cfg.ipc.prefix, &cfg.ipc.root_path)?;
        let node = ipc::node("vicon_ingest_bench", &ipc_cfg)?;
        let frame_pub = ipc::publisher::<TrafficFrame>(&node, service::TRAFFIC_FRAME)?;
        let sub = ipc::subscriber::<TrafficFrame>(&node, service::TRAFFIC_FRAME)?;
        for with_publish in [false, true] {
            let mut asm = Assembler::new(&cfg.vicon, SOURCE_SIM);
            let mut lat = Latency::new();
            let mut allocs_steady = 0u64;
            let mut frames = 0u64;
            let warm = 50;
            for (k, d) in datagrams.iter().enumerate() {
                let a0 = thread_allocations();
                let t0 = monotonic_ns();
                asm.datagram(d, t0, &mut |f| {
                    frames += 1;
                    if with_publish {
                        publish(&frame_pub, f);
                    } else {
                        std::hint::black_box(f);
                    }
                });
                let t1 = monotonic_ns();
                let a1 = thread_allocations();
                if k >= warm {
                    lat.record(t1 - t0);
                    allocs_steady += a1 - a0;
                }
                if with_publish && k % 64 == 0 {
                    let _ = ipc::take_latest(&sub);
                }
            }
            let measured = (datagrams.len() - warm) as f64;
            println!(
                "vicon-ingest bench: {} per 100 Hz frame, 13 objects, {} frames: p50 {:.2} us, p99 {:.2} us, max {:.2} us, allocations per frame {:.3}",
                if with_publish {
                    "parse + estimate + publish"
                } else {
                    "parse + estimate (no publish)"
                },
                frames,
                lat.quantile_us(0.5),
                lat.quantile_us(0.99),
                lat.max_us(),
                allocs_steady as f64 / measured
            );
            if asm.stats().frames as usize != datagrams.len() || asm.stats().rejects.total() != 0 {
                return Err(anyhow!(
                    "bench frames were not all accepted: {:?}",
                    asm.stats()
                ));
            }
        }
        Ok(())
    })();
    cleanup_ipc(&cfg.ipc.prefix, &root);
    result
}

/// Removes a private iceoryx2 root path and the prefix's shared-memory files.
fn cleanup_ipc(prefix: &str, root: &str) {
    let _ = std::fs::remove_dir_all(root);
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}
