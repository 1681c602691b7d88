#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

//! The daemon's threads and its fixed-period real-time loop.
//!
//! Threads (all spawned before the loop thread switches to SCHED_FIFO, so none inherits it):
//! - **rt** (the loop): absolute-time wake-ups, takes the newest frame and advice from
//!   wait-free triple buffers, runs [`Controller::step`], pushes the command (and every
//!   10th-of-a-second a health record, and the flight record) into preallocated
//!   `heapless::spsc` queues. No locks, no syscalls but the clock, no heap allocation
//!   after warm-up: iceoryx2 never runs on this thread.
//! - **input**: the iceoryx2 subscribers (`take_latest` every 0.5 ms) or the built-in
//!   traffic generator; writes the triple buffers. New-publisher connection allocations
//!   happen here.
//! - **output**: pops the queues and publishes with `send_copy` (which allocates 48 bytes
//!   per sample in iceoryx2 0.10: off the real-time thread).
//! - **recorder**: writes flight records to the file.
//! - **udp** (only with `[output] udp`): takes the newest car-command datagram fields
//!   from a triple buffer the loop writes, encodes the datagram (`shm_types::car_wire`)
//!   and sends it with a non-blocking `UdpSocket`; failures are counted, each kind of
//!   error logged once (`docs/output.md`).
//! - **watchdog**: `WATCHDOG=1` only while the loop's heartbeat counter advances.

use super::notify::{Notifier, watchdog_interval};
use super::recorder::{
    Header, REC_HAS_ADVICE, REC_HAS_FRAME, Record, RecordWriter, RecordingClock, config_fingerprint,
};
use super::rt::{self, RtError};
use super::traffic::TrafficGen;
use super::triple::{Reader, Writer, triple};
use crate::Params;
use crate::config::Config;
use crate::supervisor::{Controller, StepCounters};
use hdrhistogram::Histogram;
use heapless::spsc::{Consumer, Producer, Queue};
use shm_types::alloc_count as alloc;
use shm_types::car_wire::{self, Wire};
use shm_types::ipc::IpcError;
use shm_types::{
    ControlCommand, Health, LambdaAdvice, PROC_CONTROLLER, STATE_DEGRADED, STATE_RUNNING,
    STATE_STOPPING, TrafficFrame,
};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, Sender};
use std::thread::{Scope, ScopedJoinHandle};
use std::time::Duration;

/// Where the loop's inputs come from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InputKind {
    /// iceoryx2 services `TRAFFIC_FRAME` and `LAMBDA_ADVICE`.
    Ipc,
    /// The built-in traffic generator (closed loop on the commands), frames at
    /// `frame_period_us`, LLM-sourced advice every `advice_period_ms`.
    Generated {
        n_obstacles: usize,
        seed: u64,
        frame_period_us: u64,
        advice_period_ms: u64,
    },
}

/// How to run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Flight recording file (None: `controller.recorder_path` if set, else off).
    pub record: Option<PathBuf>,
    pub input: InputKind,
    /// Publish commands and health on iceoryx2 (else they are dropped after counting).
    pub publish: bool,
    pub max_cycles: Option<u64>,
    pub duration: Option<Duration>,
    /// Cycles before allocation and page-fault counting starts.
    pub warmup_cycles: u64,
    /// Set by the signal handlers (or a test) to stop the loop.
    pub stop: Arc<AtomicBool>,
    pub notifier: Notifier,
}

impl RunOptions {
    pub fn new(input: InputKind) -> Self {
        Self {
            record: None,
            input,
            publish: true,
            max_cycles: None,
            duration: None,
            warmup_cycles: 100,
            stop: Arc::new(AtomicBool::new(false)),
            notifier: Notifier::new(None),
        }
    }
}

/// Latency figures of one histogram, ns.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct HistSummary {
    pub count: u64,
    pub min: u64,
    pub p50: u64,
    pub p99: u64,
    pub p999: u64,
    pub max: u64,
}

impl HistSummary {
    pub fn of(h: &Histogram<u64>) -> Self {
        Self {
            count: h.len(),
            min: h.min(),
            p50: h.value_at_quantile(0.50),
            p99: h.value_at_quantile(0.99),
            p999: h.value_at_quantile(0.999),
            max: h.max(),
        }
    }
}

/// Why the daemon could not start or run.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("controller.require_realtime = true and real-time set-up failed")]
    RealtimeRequired(#[source] RtError),
    /// The loop thread's set-up failures (one or more, each with its cause, joined by
    /// "; "): several errors, so they are kept as the text of [`RtSetup::failures`].
    #[error("controller.require_realtime = true and real-time set-up failed: {failures}")]
    RealtimeSetup { failures: String },
    #[error(
        "controller.recorder_path (or --record) = {path:?}: cannot create the flight recording"
    )]
    CreateRecording {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("writing recording header {path}")]
    WriteRecordingHeader {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("spawning the {thread} thread")]
    Spawn {
        thread: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("opening the iceoryx2 {side} ports")]
    Ports {
        side: &'static str,
        #[source]
        source: IpcError,
    },
    #[error(
        "config key `output.udp` = {target:?} (from `output.bind` = {bind:?}): cannot open the UDP output"
    )]
    UdpOutput {
        target: String,
        bind: String,
        #[source]
        source: std::io::Error,
    },
    #[error("a port thread did not start")]
    PortThread(#[source] std::sync::mpsc::RecvTimeoutError),
    #[error("the loop thread ended during set-up")]
    LoopEndedDuringSetup,
    #[error("the loop thread panicked")]
    LoopPanicked,
}

/// A [`RunError::Spawn`] for `thread`.
fn spawn_err(thread: &'static str) -> impl FnOnce(std::io::Error) -> RunError {
    move |source| RunError::Spawn { thread, source }
}

/// Outcome of each real-time set-up step: None = not requested.
#[derive(Debug, Clone, Default)]
pub struct RtSetup {
    pub mlock: Option<Result<(), RtError>>,
    pub fifo: Option<Result<(), RtError>>,
    pub affinity: Option<Result<(), RtError>>,
}

impl RtSetup {
    /// The failures, each with its cause, joined by "; " (None: everything requested
    /// worked).
    pub fn failures(&self) -> Option<String> {
        let f: Vec<String> = [&self.mlock, &self.fifo, &self.affinity]
            .into_iter()
            .filter_map(|r| match r {
                Some(Err(e)) => Some(rt::error_chain(e)),
                _ => None,
            })
            .collect();
        (!f.is_empty()).then(|| f.join("; "))
    }

    fn flag(r: &Option<Result<(), RtError>>) -> f64 {
        match r {
            None => -1.0,
            Some(Ok(())) => 1.0,
            Some(Err(_)) => 0.0,
        }
    }
}

/// What a run measured.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    pub cycles: u64,
    pub warmup_cycles: u64,
    pub period_ns: u64,
    pub wake: HistSummary,
    pub compute: HistSummary,
    pub deadline_misses: u64,
    pub skipped_periods: u64,
    /// Heap allocations on the loop thread after warm-up.
    pub rt_allocs_after_warmup: u64,
    /// Whether the counting allocator is installed (else allocation figures are 0/unknown).
    pub alloc_counting: bool,
    /// Page faults of the loop thread after warm-up (minor, major).
    pub rt_minflt: u64,
    pub rt_majflt: u64,
    pub frames_received: u64,
    pub advices_received: u64,
    pub commands_dropped: u64,
    pub commands_published: u64,
    pub health_published: u64,
    pub records_written: u64,
    pub records_dropped: u64,
    /// Car-command datagrams sent, failed to send, and commands the UDP thread skipped
    /// because it lagged (0 without `[output] udp`).
    pub udp_sent: u64,
    pub udp_failed: u64,
    pub udp_skipped: u64,
    pub setup: RtSetup,
    pub counters: StepCounters,
    pub last_command: Option<ControlCommand>,
}

/// Loop-thread figures shared with the other threads.
#[derive(Default)]
struct Shared {
    heartbeat: AtomicU64,
    done: AtomicBool,
    commands_published: AtomicU64,
    health_published: AtomicU64,
    records_written: AtomicU64,
    records_dropped: AtomicU64,
    udp_sent: AtomicU64,
    udp_failed: AtomicU64,
    udp_skipped: AtomicU64,
}

const CMD_Q: usize = 16;
const HEALTH_Q: usize = 4;
const REC_Q: usize = 512;

struct Queues {
    cmd: Queue<ControlCommand, CMD_Q>,
    health: Queue<Health, HEALTH_Q>,
    rec: Queue<Record, REC_Q>,
}

/// The queues, built directly on the heap (a `Box::new(Queue::new())` would first build
/// the ~3 MB value on the caller's stack in debug builds).
fn new_queues() -> Box<Queues> {
    // SAFETY: an all-zero `heapless::spsc::Queue` is exactly `Queue::new()`: head and tail
    // are `AtomicUsize(0)` and the buffer is `MaybeUninit` (heapless 0.9; the test
    // `zeroed_queues_behave_like_new` checks it).
    let layout = std::alloc::Layout::new::<Queues>();
    // SAFETY: layout is non-zero-sized; a null result is handled; the zeroed memory is a
    // valid Queues (see above) and is owned by the Box from here on.
    unsafe {
        let p = std::alloc::alloc_zeroed(layout).cast::<Queues>();
        if p.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        Box::from_raw(p)
    }
}

/// Runs the daemon until `opts.stop`, `max_cycles` or `duration`.
pub fn run(cfg: &Config, opts: &RunOptions) -> Result<RunSummary, RunError> {
    let period_ns = cfg.controller.period_us.saturating_mul(1000);
    let setup = lock_memory(cfg)?;
    let udp = open_udp(cfg)?;
    let mut ctl = Controller::from_config(cfg);
    let recorder = open_recording(cfg, opts, &ctl, period_ns)?;

    let mut queues = new_queues();
    let Queues { cmd, health, rec } = &mut *queues;
    let (cmd_tx, cmd_rx) = cmd.split();
    let (health_tx, health_rx) = health.split();
    let (rec_tx, rec_rx) = rec.split();
    let (frame_w, frame_r) = triple(TrafficFrame::default());
    let (advice_w, advice_r) = triple(LambdaAdvice::default());
    let (fb_w, fb_r) = triple(ControlCommand::default());
    let (car_w, car_r) = triple(Wire::default());
    let shared = Shared::default();
    let shared = &shared;

    std::thread::scope(|s| -> Result<RunSummary, RunError> {
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), RunError>>();
        let gen_params = *ctl.params();
        let input = spawn_input(
            s,
            cfg,
            opts,
            gen_params,
            (frame_w, advice_w, fb_r),
            shared,
            ready_tx.clone(),
        )?;
        let output = spawn_output(
            s,
            cfg,
            opts,
            (cmd_rx, health_rx, fb_w),
            shared,
            ready_tx.clone(),
        )?;
        let recording = recorder.is_some();
        let recorder = match recorder {
            Some(w) => Some(spawn_recorder(s, w, rec_rx, shared)?),
            None => None,
        };
        let udp_sender = match udp {
            Some(u) => Some(spawn_udp(s, u, car_r, shared)?),
            None => None,
        };
        let car_w = udp_sender.is_some().then_some(car_w);
        let notifier = opts.notifier.clone();
        let watchdog = spawn_watchdog(s, &notifier, shared)?;
        drop(ready_tx);
        let workers = Workers {
            input,
            output,
            recorder,
            udp: udp_sender,
            watchdog,
        };
        wait_for_ports(&ready_rx, shared)?;

        let (rt_thread, setup_rx) = spawn_loop(
            s,
            cfg,
            opts,
            &mut ctl,
            &setup,
            (frame_r, advice_r),
            (cmd_tx, health_tx, recording.then_some(rec_tx)),
            car_w,
            shared,
        )?;
        let result = await_loop_setup(&setup_rx, cfg, &notifier);
        if result.is_err() {
            opts.stop.store(true, Ordering::Release);
        }
        let summary = rt_thread.join().map_err(|_| RunError::LoopPanicked)?;
        shut_down(workers, &notifier, opts, shared);
        result?;
        Ok(complete_summary(summary, shared))
    })
}

/// Locks the process's memory when `controller.lock_memory` asks for it; an error only
/// when that fails and `controller.require_realtime` is set.
fn lock_memory(cfg: &Config) -> Result<RtSetup, RunError> {
    let cc = &cfg.controller;
    let mut setup = RtSetup::default();
    if cc.lock_memory {
        let r = rt::lock_memory();
        if let Err(e) = &r {
            tracing::error!("real-time set-up: {}", rt::error_chain(e));
        }
        setup.mlock = Some(r);
    }
    if cc.require_realtime
        && let Some(Err(e)) = &setup.mlock
    {
        return Err(RunError::RealtimeRequired(e.clone()));
    }
    Ok(setup)
}

/// Creates the flight recording (`opts.record`, else `controller.recorder_path` if set)
/// and writes its header; None when there is none.
fn open_recording(
    cfg: &Config,
    opts: &RunOptions,
    ctl: &Controller,
    period_ns: u64,
) -> Result<Option<RecordWriter<std::io::BufWriter<std::fs::File>>>, RunError> {
    let cc = &cfg.controller;
    let record_path = opts
        .record
        .clone()
        .or_else(|| (!cc.recorder_path.is_empty()).then(|| PathBuf::from(&cc.recorder_path)));
    let fingerprint = config_fingerprint(ctl.params(), ctl.limits());
    let Some(p) = &record_path else {
        return Ok(None);
    };
    let f = std::fs::File::create(p).map_err(|source| RunError::CreateRecording {
        path: p.display().to_string(),
        source,
    })?;
    let w = std::io::BufWriter::with_capacity(1 << 20, f);
    RecordWriter::new(w, &Header::new(fingerprint, period_ns, rt::now_ns()))
        .map(Some)
        .map_err(|source| RunError::WriteRecordingHeader {
            path: p.display().to_string(),
            source,
        })
}

/// The threads other than the loop, joined by [`shut_down`].
struct Workers<'scope> {
    input: ScopedJoinHandle<'scope, ()>,
    output: ScopedJoinHandle<'scope, ()>,
    recorder: Option<ScopedJoinHandle<'scope, ()>>,
    udp: Option<ScopedJoinHandle<'scope, ()>>,
    watchdog: Option<ScopedJoinHandle<'scope, ()>>,
}

/// The UDP output's socket and target (`[output]`).
struct UdpOut {
    socket: std::net::UdpSocket,
    target: std::net::SocketAddr,
    /// `output.udp` as configured, for the log.
    name: String,
}

/// Resolves `output.udp` and binds `output.bind` when the UDP output is on (None: off).
/// At start-up, off the loop: name resolution may block.
fn open_udp(cfg: &Config) -> Result<Option<UdpOut>, RunError> {
    use std::net::ToSocketAddrs;
    let o = &cfg.output;
    if !o.udp_enabled() {
        return Ok(None);
    }
    let err = |source| RunError::UdpOutput {
        target: o.udp.clone(),
        bind: o.bind.clone(),
        source,
    };
    let bind: std::net::SocketAddr = o.bind.parse().map_err(|e| {
        err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("output.bind: {e}"),
        ))
    })?;
    // The target's first address in the bind address's family.
    let target = o
        .udp
        .to_socket_addrs()
        .map_err(err)?
        .find(|a| a.is_ipv4() == bind.is_ipv4())
        .ok_or_else(|| {
            err(std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!(
                    "no {} address for it",
                    if bind.is_ipv4() { "IPv4" } else { "IPv6" }
                ),
            ))
        })?;
    let socket = std::net::UdpSocket::bind(bind).map_err(err)?;
    socket.set_nonblocking(true).map_err(err)?;
    tracing::info!(
        "output: car command datagrams to {} ({target}) from {}",
        o.udp,
        socket.local_addr().map_err(err)?
    );
    Ok(Some(UdpOut {
        socket,
        target,
        name: o.udp.clone(),
    }))
}

/// Starts the UDP thread, which sends each new car command to `[output] udp`.
fn spawn_udp<'scope>(
    s: &'scope Scope<'scope, '_>,
    out: UdpOut,
    car_r: Reader<Wire>,
    shared: &'scope Shared,
) -> Result<ScopedJoinHandle<'scope, ()>, RunError> {
    std::thread::Builder::new()
        .name("ctl-udp".into())
        .spawn_scoped(s, move || udp_loop(&out, car_r, shared))
        .map_err(spawn_err("udp"))
}

/// Polls the loop's newest car command every 250 us, encodes and sends it; ends after the
/// last command once the loop is done.
fn udp_loop(out: &UdpOut, mut car_r: Reader<Wire>, shared: &Shared) {
    let mut buf = [0u8; car_wire::WIRE_LEN];
    let mut last_seq: Option<u64> = None;
    let mut logged: Vec<std::io::ErrorKind> = Vec::new();
    loop {
        let done = shared.done.load(Ordering::Acquire);
        if let Some(w) = car_r.read() {
            if let Some(prev) = last_seq {
                let skipped = w.seq.saturating_sub(prev).saturating_sub(1);
                shared.udp_skipped.fetch_add(skipped, Ordering::Relaxed);
            }
            last_seq = Some(w.seq);
            car_wire::encode(&w, &mut buf);
            match out.socket.send_to(&buf, out.target) {
                Ok(n) if n == buf.len() => {
                    shared.udp_sent.fetch_add(1, Ordering::Relaxed);
                }
                Ok(n) => {
                    shared.udp_failed.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("output.udp {}: sent {n} of {} bytes", out.name, buf.len());
                }
                Err(e) => {
                    let n = shared.udp_failed.fetch_add(1, Ordering::Relaxed) + 1;
                    // Each kind of error once: a car that is off would flood the log.
                    if !logged.contains(&e.kind()) {
                        logged.push(e.kind());
                        tracing::warn!(
                            "output.udp {} ({}): sending failed ({n} failures so far; this kind of error is not logged again): {e}",
                            out.name,
                            out.target
                        );
                    }
                }
            }
        } else if done {
            break;
        } else {
            std::thread::sleep(Duration::from_micros(250));
        }
    }
}

/// Starts the input thread (the iceoryx2 subscribers or the traffic generator); it
/// reports on `ready` once its ports are open.
fn spawn_input<'scope>(
    s: &'scope Scope<'scope, '_>,
    cfg: &Config,
    opts: &RunOptions,
    gen_params: Params,
    (frame_w, advice_w, fb_r): (
        Writer<TrafficFrame>,
        Writer<LambdaAdvice>,
        Reader<ControlCommand>,
    ),
    shared: &'scope Shared,
    ready: Sender<Result<(), RunError>>,
) -> Result<ScopedJoinHandle<'scope, ()>, RunError> {
    let input = opts.input;
    let ipc_prefix = cfg.ipc.prefix.clone();
    let ipc_root = cfg.ipc.root_path.clone();
    std::thread::Builder::new()
        .name("ctl-input".into())
        .spawn_scoped(s, move || match input {
            InputKind::Ipc => input_ipc(&ipc_prefix, &ipc_root, frame_w, advice_w, shared, ready),
            InputKind::Generated {
                n_obstacles,
                seed,
                frame_period_us,
                advice_period_ms,
            } => {
                let _ = ready.send(Ok(()));
                let gen_ = TrafficGen::new(&gen_params, n_obstacles, seed);
                input_generated(
                    gen_,
                    frame_period_us,
                    advice_period_ms,
                    frame_w,
                    advice_w,
                    fb_r,
                    shared,
                )
            }
        })
        .map_err(spawn_err("input"))
}

/// Starts the output thread (publishes the commands and health records); it reports on
/// `ready` once its ports are open.
fn spawn_output<'scope>(
    s: &'scope Scope<'scope, '_>,
    cfg: &Config,
    opts: &RunOptions,
    (cmd_rx, health_rx, fb_w): (
        Consumer<'scope, ControlCommand>,
        Consumer<'scope, Health>,
        Writer<ControlCommand>,
    ),
    shared: &'scope Shared,
    ready: Sender<Result<(), RunError>>,
) -> Result<ScopedJoinHandle<'scope, ()>, RunError> {
    let publish = opts.publish;
    let (p2, r2) = (cfg.ipc.prefix.clone(), cfg.ipc.root_path.clone());
    std::thread::Builder::new()
        .name("ctl-output".into())
        .spawn_scoped(s, move || {
            output(publish, &p2, &r2, cmd_rx, health_rx, fb_w, shared, ready)
        })
        .map_err(spawn_err("output"))
}

/// Starts the recorder thread, which writes the flight records to `w`.
fn spawn_recorder<'scope>(
    s: &'scope Scope<'scope, '_>,
    w: RecordWriter<std::io::BufWriter<std::fs::File>>,
    rec_rx: Consumer<'scope, Record>,
    shared: &'scope Shared,
) -> Result<ScopedJoinHandle<'scope, ()>, RunError> {
    std::thread::Builder::new()
        .name("ctl-recorder".into())
        .spawn_scoped(s, move || recorder_loop(w, rec_rx, shared))
        .map_err(spawn_err("recorder"))
}

/// Starts the watchdog thread when the service manager asks for one (None: it does not).
fn spawn_watchdog<'scope>(
    s: &'scope Scope<'scope, '_>,
    notifier: &Notifier,
    shared: &'scope Shared,
) -> Result<Option<ScopedJoinHandle<'scope, ()>>, RunError> {
    let wd = if notifier.enabled() {
        watchdog_interval()
    } else {
        None
    };
    match wd {
        Some(interval) => {
            let n = notifier.clone();
            std::thread::Builder::new()
                .name("ctl-watchdog".into())
                .spawn_scoped(s, move || watchdog(n, interval, shared))
                .map(Some)
                .map_err(spawn_err("watchdog"))
        }
        None => Ok(None),
    }
}

/// Waits for the input and output threads' ports before the loop starts; on a failure
/// tells the other threads to end and returns it (the last one when both fail).
fn wait_for_ports(
    ready_rx: &Receiver<Result<(), RunError>>,
    shared: &Shared,
) -> Result<(), RunError> {
    let mut port_err = None;
    for _ in 0..2 {
        match ready_rx.recv_timeout(Duration::from_secs(10)) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => port_err = Some(e),
            Err(e) => port_err = Some(RunError::PortThread(e)),
        }
    }
    if let Some(e) = port_err {
        shared.done.store(true, Ordering::Release);
        return Err(e);
    }
    Ok(())
}

/// Starts the loop thread; it sends the outcome of its real-time set-up on the returned
/// receiver before its first cycle.
#[allow(clippy::too_many_arguments)]
fn spawn_loop<'scope>(
    s: &'scope Scope<'scope, '_>,
    cfg: &Config,
    opts: &RunOptions,
    ctl: &'scope mut Controller,
    setup: &RtSetup,
    (frame_r, advice_r): (Reader<TrafficFrame>, Reader<LambdaAdvice>),
    (cmd_tx, health_tx, rec_tx): (
        Producer<'scope, ControlCommand>,
        Producer<'scope, Health>,
        Option<Producer<'scope, Record>>,
    ),
    car_w: Option<Writer<Wire>>,
    shared: &'scope Shared,
) -> Result<(ScopedJoinHandle<'scope, RunSummary>, Receiver<RtSetup>), RunError> {
    let (setup_tx, setup_rx) = std::sync::mpsc::channel::<RtSetup>();
    let cfg2 = cfg.clone();
    let opts2 = opts.clone();
    let setup_in = setup.clone();
    let rt_thread = std::thread::Builder::new()
        .name("ctl-rt".into())
        .stack_size(8 << 20)
        .spawn_scoped(s, move || {
            rt_thread(
                &cfg2, &opts2, ctl, setup_in, setup_tx, frame_r, advice_r, cmd_tx, health_tx,
                rec_tx, car_w, shared,
            )
        })
        .map_err(spawn_err("loop"))?;
    Ok((rt_thread, setup_rx))
}

/// Waits for the loop thread's real-time set-up: an error when it failed and
/// `controller.require_realtime` is set, or when the loop ended first; else tells the
/// service manager READY=1.
fn await_loop_setup(
    setup_rx: &Receiver<RtSetup>,
    cfg: &Config,
    notifier: &Notifier,
) -> Result<(), RunError> {
    match setup_rx.recv() {
        Ok(st) => match st.failures() {
            Some(failures) if cfg.controller.require_realtime => {
                Err(RunError::RealtimeSetup { failures })
            }
            _ => {
                if let Err(e) = notifier.notify("READY=1") {
                    tracing::warn!("sd_notify READY=1: {e}");
                }
                Ok(())
            }
        },
        Err(_) => Err(RunError::LoopEndedDuringSetup),
    }
}

/// After the loop has ended: tells the service manager STOPPING=1 on a requested stop,
/// tells the other threads to end and joins them.
fn shut_down(workers: Workers<'_>, notifier: &Notifier, opts: &RunOptions, shared: &Shared) {
    if opts.stop.load(Ordering::Acquire) {
        let _ = notifier.notify("STOPPING=1");
    }
    shared.done.store(true, Ordering::Release);
    let _ = workers.input.join();
    let _ = workers.output.join();
    if let Some(t) = workers.recorder {
        let _ = t.join();
    }
    if let Some(t) = workers.udp {
        let _ = t.join();
    }
    if let Some(t) = workers.watchdog {
        let _ = t.join();
    }
}

/// The loop's summary with the other threads' figures.
fn complete_summary(mut summary: RunSummary, shared: &Shared) -> RunSummary {
    summary.commands_published = shared.commands_published.load(Ordering::Acquire);
    summary.health_published = shared.health_published.load(Ordering::Acquire);
    summary.records_written = shared.records_written.load(Ordering::Acquire);
    summary.records_dropped = shared.records_dropped.load(Ordering::Acquire);
    summary.udp_sent = shared.udp_sent.load(Ordering::Acquire);
    summary.udp_failed = shared.udp_failed.load(Ordering::Acquire);
    summary.udp_skipped = shared.udp_skipped.load(Ordering::Acquire);
    summary
}

fn new_hist() -> Histogram<u64> {
    // 1 ns .. 10 s, 3 significant digits; values beyond saturate (no allocation).
    match Histogram::new_with_bounds(1, 10_000_000_000, 3) {
        Ok(h) => h,
        Err(_) => Histogram::new(3).unwrap_or_else(|_| unreachable_hist()),
    }
}

#[allow(clippy::panic)]
fn unreachable_hist() -> Histogram<u64> {
    panic!("hdrhistogram refused constant bounds")
}

#[allow(clippy::too_many_arguments)]
fn rt_thread(
    cfg: &Config,
    opts: &RunOptions,
    ctl: &mut Controller,
    mut setup: RtSetup,
    setup_tx: std::sync::mpsc::Sender<RtSetup>,
    mut frame_r: Reader<TrafficFrame>,
    mut advice_r: Reader<LambdaAdvice>,
    mut cmd_tx: Producer<'_, ControlCommand>,
    mut health_tx: Producer<'_, Health>,
    mut rec_tx: Option<Producer<'_, Record>>,
    mut car_w: Option<Writer<Wire>>,
    shared: &Shared,
) -> RunSummary {
    let cc = &cfg.controller;
    if !cc.cpu_affinity.is_empty() {
        let r = rt::set_affinity(&cc.cpu_affinity);
        if let Err(e) = &r {
            tracing::error!("real-time set-up: {}", rt::error_chain(e));
        }
        setup.affinity = Some(r);
    }
    if cc.realtime_priority > 0 {
        let r = rt::set_fifo(cc.realtime_priority);
        if let Err(e) = &r {
            tracing::error!("real-time set-up: {}", rt::error_chain(e));
        }
        setup.fifo = Some(r);
    }
    let period_ns = cc.period_us.saturating_mul(1000).max(1);
    let health_every_ns = (1e9 / cc.health_rate_hz.max(1e-3)) as u64;
    let mut wake_h = new_hist();
    let mut comp_h = new_hist();
    let mut health = Box::new(Health::default());
    let degraded = setup.failures();
    // The health detail, built before the loop (formatting allocates).
    let degraded_detail: [u8; shm_types::DETAIL_LEN] = match &degraded {
        Some(f) => shm_types::fixed_ascii(&format!("rt set-up failed: {f}")),
        None => [0; shm_types::DETAIL_LEN],
    };
    let mut rec = Box::new(Record::default());
    let mut cmd = Box::new(ControlCommand::default());
    let clock = RecordingClock::default();
    let pid = std::process::id();
    rt::prefault_stack(512 * 1024);
    let _ = setup_tx.send(setup.clone());
    if cc.require_realtime && degraded.is_some() {
        return RunSummary {
            setup,
            ..RunSummary::default()
        };
    }

    // --- From here on: no allocation, no locks, no logging. ---
    alloc::mark_rt_thread(true);
    let mut s = RunSummary {
        period_ns,
        warmup_cycles: opts.warmup_cycles,
        alloc_counting: alloc::counting_installed(),
        ..RunSummary::default()
    };
    let start = rt::now_ns();
    let end_at = opts
        .duration
        .map(|d| start.saturating_add(d.as_nanos().min(u64::MAX as u128) as u64));
    let mut frame: Option<TrafficFrame> = None;
    let mut advice: Option<LambdaAdvice> = None;
    let mut next = start.saturating_add(period_ns);
    let mut next_health = start;
    let mut allocs_at_warmup = alloc::rt_allocations();
    let mut faults_at_warmup = rt::thread_faults();
    let mut health_seq = 0u64;
    let mut cycle = 0u64;
    loop {
        rt::sleep_until(next);
        let wake = rt::now_ns();
        wake_h.saturating_record(wake.saturating_sub(next).max(1));
        if let Some(f) = frame_r.read() {
            frame = Some(f);
            s.frames_received += 1;
        }
        if let Some(a) = advice_r.read() {
            advice = Some(a);
            s.advices_received += 1;
        }
        clock.reset();
        ctl.step(frame.as_ref(), advice.as_ref(), wake, &clock, &mut cmd);
        if cmd_tx.enqueue(*cmd).is_err() {
            s.commands_dropped += 1;
        }
        if let Some(w) = car_w.as_mut() {
            w.write(&Wire::from_command(&cmd));
        }
        if let Some(tx) = rec_tx.as_mut() {
            rec.cycle = cycle;
            rec.now_ns = wake;
            rec.flags = 0;
            if let Some(f) = &frame {
                rec.flags |= REC_HAS_FRAME;
                rec.frame = *f;
            }
            if let Some(a) = &advice {
                rec.flags |= REC_HAS_ADVICE;
                rec.advice = *a;
            }
            clock.store(&mut rec);
            rec.command = *cmd;
            if tx.enqueue(*rec).is_err() {
                shared.records_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
        let end = rt::now_ns();
        comp_h.saturating_record(end.saturating_sub(wake).max(1));
        if end > next.saturating_add(period_ns) {
            s.deadline_misses += 1;
        }
        cycle += 1;
        s.cycles = cycle;
        shared.heartbeat.store(cycle, Ordering::Release);
        if cycle == opts.warmup_cycles {
            allocs_at_warmup = alloc::rt_allocations();
            faults_at_warmup = rt::thread_faults();
        }
        let stopping = opts.stop.load(Ordering::Acquire)
            || opts.max_cycles.is_some_and(|m| cycle >= m)
            || end_at.is_some_and(|t| end >= t);
        if wake >= next_health || stopping {
            next_health = wake.saturating_add(health_every_ns);
            health_seq += 1;
            if cycle >= opts.warmup_cycles {
                s.rt_allocs_after_warmup = alloc::rt_allocations().saturating_sub(allocs_at_warmup);
                let (mi, ma) = rt::thread_faults();
                s.rt_minflt = mi.saturating_sub(faults_at_warmup.0);
                s.rt_majflt = ma.saturating_sub(faults_at_warmup.1);
            }
            s.wake = HistSummary::of(&wake_h);
            s.compute = HistSummary::of(&comp_h);
            s.counters = *ctl.counters();
            s.udp_sent = shared.udp_sent.load(Ordering::Relaxed);
            s.udp_failed = shared.udp_failed.load(Ordering::Relaxed);
            s.udp_skipped = shared.udp_skipped.load(Ordering::Relaxed);
            let state = if stopping {
                STATE_STOPPING
            } else if degraded.is_some() {
                STATE_DEGRADED
            } else {
                STATE_RUNNING
            };
            fill_health(
                &mut health,
                &s,
                &setup,
                &cmd,
                state,
                pid,
                health_seq,
                wake,
                start,
            );
            if degraded.is_some() {
                health.detail = degraded_detail;
            } else if stopping {
                health.set_detail("stopping");
            }
            let _ = health_tx.enqueue(*health);
        }
        if stopping {
            break;
        }
        let (n, skipped) = rt::next_deadline(next, period_ns, rt::now_ns());
        next = n;
        s.skipped_periods += skipped;
    }
    alloc::mark_rt_thread(false);
    // --- Real-time part over. ---
    s.setup = setup;
    s.last_command = Some(*cmd);
    s
}

#[allow(clippy::too_many_arguments)]
fn fill_health(
    h: &mut Health,
    s: &RunSummary,
    setup: &RtSetup,
    cmd: &ControlCommand,
    state: u32,
    pid: u32,
    seq: u64,
    now: u64,
    start: u64,
) {
    h.process = PROC_CONTROLLER;
    h.pid = pid;
    h.state = state;
    h.seq = seq;
    h.stamp_ns = now;
    h.uptime_ns = now.saturating_sub(start);
    let us = |ns: u64| ns as f64 / 1000.0;
    let c = &s.counters;
    let figures: [(&str, f64); 40] = [
        ("cycles", s.cycles as f64),
        ("period_us", us(s.period_ns)),
        ("wake_p50_us", us(s.wake.p50)),
        ("wake_p99_us", us(s.wake.p99)),
        ("wake_p999_us", us(s.wake.p999)),
        ("wake_max_us", us(s.wake.max)),
        ("compute_p50_us", us(s.compute.p50)),
        ("compute_p99_us", us(s.compute.p99)),
        ("compute_p999_us", us(s.compute.p999)),
        ("compute_max_us", us(s.compute.max)),
        ("deadline_misses", s.deadline_misses as f64),
        ("skipped_periods", s.skipped_periods as f64),
        ("rt_allocs", s.rt_allocs_after_warmup as f64),
        ("allocs_total", alloc::total_allocations() as f64),
        ("rt_minflt", s.rt_minflt as f64),
        ("rt_majflt", s.rt_majflt as f64),
        ("rt_mlock", RtSetup::flag(&setup.mlock)),
        ("rt_fifo", RtSetup::flag(&setup.fifo)),
        ("rt_affinity", RtSetup::flag(&setup.affinity)),
        ("frames_received", s.frames_received as f64),
        ("advices_received", s.advices_received as f64),
        ("frame_age_ms", cmd.frame_age_ns as f64 / 1e6),
        (
            "advice_age_ms",
            if cmd.advice_age_ns == u64::MAX {
                -1.0
            } else {
                cmd.advice_age_ns as f64 / 1e6
            },
        ),
        ("mode", cmd.mode as f64),
        ("cyc_normal", c.normal as f64),
        ("cyc_waiting", c.waiting as f64),
        ("cyc_min_risk", c.minimum_risk as f64),
        ("cyc_stale_frame", c.stale_frame as f64),
        ("cyc_invalid_ego", c.invalid_ego as f64),
        ("cyc_infeasible", c.infeasible as f64),
        ("cyc_lambda_llm", c.lambda_llm as f64),
        ("cyc_lambda_fallback", c.lambda_fallback as f64),
        ("cyc_no_advice", c.no_advice as f64),
        ("llm_resolved_by_rules", c.llm_resolved_by_rules as f64),
        ("obstacles_dropped", c.obstacles_dropped as f64),
        ("cyc_lambda_held", c.lambda_held as f64),
        ("cmd_queue_drops", s.commands_dropped as f64),
        ("udp_sent", s.udp_sent as f64),
        ("udp_failed", s.udp_failed as f64),
        ("udp_skipped", s.udp_skipped as f64),
    ];
    for (name, v) in figures {
        h.set(name, v);
    }
}

fn input_ipc(
    prefix: &str,
    root: &str,
    mut frame_w: Writer<TrafficFrame>,
    mut advice_w: Writer<LambdaAdvice>,
    shared: &Shared,
    ready: std::sync::mpsc::Sender<Result<(), RunError>>,
) {
    use shm_types::{ipc, service};
    let ports = (|| -> Result<_, IpcError> {
        let icfg = ipc::config(prefix, root)?;
        let node = ipc::node("corra-controller-input", &icfg)?;
        let f = ipc::subscriber::<TrafficFrame>(&node, service::TRAFFIC_FRAME)?;
        let a = ipc::subscriber::<LambdaAdvice>(&node, service::LAMBDA_ADVICE)?;
        Ok((node, f, a))
    })();
    let (_node, fsub, asub) = match ports {
        Ok(p) => {
            let _ = ready.send(Ok(()));
            p
        }
        Err(source) => {
            let _ = ready.send(Err(RunError::Ports {
                side: "input",
                source,
            }));
            return;
        }
    };
    while !shared.done.load(Ordering::Acquire) {
        if let Some(f) = ipc::take_latest(&fsub) {
            frame_w.write(&f);
        }
        if let Some(a) = ipc::take_latest(&asub) {
            advice_w.write(&a);
        }
        std::thread::sleep(Duration::from_micros(500));
    }
}

fn input_generated(
    mut g: TrafficGen,
    frame_period_us: u64,
    advice_period_ms: u64,
    mut frame_w: Writer<TrafficFrame>,
    mut advice_w: Writer<LambdaAdvice>,
    mut fb: Reader<ControlCommand>,
    shared: &Shared,
) {
    let period = frame_period_us.max(100) * 1000;
    let advice_every = advice_period_ms.max(1) * 1_000_000;
    let mut next = rt::now_ns();
    let mut next_advice = next;
    let mut u = [0.0, 0.0];
    while !shared.done.load(Ordering::Acquire) {
        rt::sleep_until(next);
        let now = rt::now_ns();
        if let Some(c) = fb.read() {
            u = [c.ux, c.uy];
        }
        g.advance(period as f64 * 1e-9, u);
        let f = g.frame(now);
        frame_w.write(&f);
        if now >= next_advice {
            let a = g.advice(&f, now);
            advice_w.write(&a);
            next_advice = now + advice_every;
        }
        next = rt::next_deadline(next, period, rt::now_ns()).0;
    }
}

#[allow(clippy::too_many_arguments)]
fn output(
    publish: bool,
    prefix: &str,
    root: &str,
    mut cmd_rx: Consumer<'_, ControlCommand>,
    mut health_rx: Consumer<'_, Health>,
    mut fb: Writer<ControlCommand>,
    shared: &Shared,
    ready: std::sync::mpsc::Sender<Result<(), RunError>>,
) {
    use shm_types::{ipc, service};
    let ports = if publish {
        let p = (|| -> Result<_, IpcError> {
            let icfg = ipc::config(prefix, root)?;
            let node = ipc::node("corra-controller-output", &icfg)?;
            let c = ipc::publisher::<ControlCommand>(&node, service::CONTROL_COMMAND)?;
            let h = ipc::publisher::<Health>(&node, service::HEALTH)?;
            Ok((node, c, h))
        })();
        match p {
            Ok(p) => Some(p),
            Err(source) => {
                let _ = ready.send(Err(RunError::Ports {
                    side: "output",
                    source,
                }));
                return;
            }
        }
    } else {
        None
    };
    let _ = ready.send(Ok(()));
    let mut send_errors = 0u64;
    loop {
        let done = shared.done.load(Ordering::Acquire);
        let mut idle = true;
        while let Some(c) = cmd_rx.dequeue() {
            idle = false;
            fb.write(&c);
            if let Some((_, p, _)) = &ports {
                match p.send_copy(c) {
                    Ok(_) => {
                        shared.commands_published.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(e) => {
                        send_errors += 1;
                        if send_errors.is_power_of_two() {
                            tracing::warn!(
                                "publishing a command failed ({send_errors} so far): {e:?}"
                            );
                        }
                    }
                }
            } else {
                shared.commands_published.fetch_add(1, Ordering::Relaxed);
            }
        }
        while let Some(h) = health_rx.dequeue() {
            idle = false;
            if let Some((_, _, p)) = &ports {
                if p.send_copy(h).is_ok() {
                    shared.health_published.fetch_add(1, Ordering::Relaxed);
                }
            } else {
                shared.health_published.fetch_add(1, Ordering::Relaxed);
            }
        }
        if done && idle {
            break;
        }
        if idle {
            std::thread::sleep(Duration::from_micros(500));
        }
    }
}

fn recorder_loop<W: std::io::Write>(
    mut w: RecordWriter<W>,
    mut rx: Consumer<'_, Record>,
    shared: &Shared,
) {
    let mut failed = false;
    loop {
        let done = shared.done.load(Ordering::Acquire);
        let mut idle = true;
        while let Some(r) = rx.dequeue() {
            idle = false;
            if failed {
                continue;
            }
            if let Err(e) = w.write(&r) {
                tracing::error!("flight recorder: writing failed, recording stops: {e}");
                failed = true;
            } else {
                shared.records_written.fetch_add(1, Ordering::Relaxed);
            }
        }
        if done && idle {
            break;
        }
        if idle {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    if let Err(e) = w.flush() {
        tracing::error!("flight recorder: flush failed: {e}");
    }
}

fn watchdog(n: Notifier, interval: Duration, shared: &Shared) {
    let ping_every = interval / 2;
    let mut last = shared.heartbeat.load(Ordering::Acquire);
    let mut since = std::time::Instant::now();
    while !shared.done.load(Ordering::Acquire) {
        std::thread::sleep(Duration::from_millis(20).min(ping_every));
        if since.elapsed() < ping_every {
            continue;
        }
        since = std::time::Instant::now();
        let hb = shared.heartbeat.load(Ordering::Acquire);
        if hb != last {
            last = hb;
            if let Err(e) = n.notify("WATCHDOG=1") {
                tracing::warn!("sd_notify WATCHDOG=1: {e}");
            }
        } else {
            tracing::warn!("loop heartbeat stalled at cycle {hb}: watchdog not pinged");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zeroed_queues_behave_like_new() {
        let mut q = new_queues();
        let (mut tx, mut rx) = q.cmd.split();
        assert_eq!(rx.dequeue().map(|c| c.seq), None);
        assert_eq!(tx.capacity(), CMD_Q - 1);
        for i in 0..(CMD_Q as u64 - 1) {
            let c = ControlCommand {
                seq: i,
                ..ControlCommand::default()
            };
            assert!(tx.enqueue(c).is_ok());
        }
        assert!(
            tx.enqueue(ControlCommand::default()).is_err(),
            "full at capacity"
        );
        for i in 0..(CMD_Q as u64 - 1) {
            assert_eq!(rx.dequeue().map(|c| c.seq), Some(i));
        }
        assert!(rx.dequeue().is_none());
        let (mut rtx, mut rrx) = q.rec.split();
        assert!(rrx.dequeue().is_none());
        assert!(rtx.enqueue(Record::default()).is_ok());
        assert_eq!(rrx.dequeue().map(|r| r.cycle), Some(0));
    }

    #[test]
    fn watchdog_pings_only_while_the_heartbeat_advances() {
        use std::os::unix::net::UnixDatagram;
        let path = std::env::temp_dir().join(format!("corra-wd-{}", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let rx = UnixDatagram::bind(&path).unwrap();
        rx.set_read_timeout(Some(Duration::from_millis(400)))
            .unwrap();
        let shared = Shared::default();
        let n = Notifier::new(Some(path.display().to_string()));
        std::thread::scope(|s| {
            s.spawn(|| watchdog(n, Duration::from_millis(100), &shared));
            let mut buf = [0u8; 32];
            // Heartbeat frozen: no ping.
            assert!(
                rx.recv(&mut buf).is_err(),
                "pinged without heartbeat progress"
            );
            // Heartbeat advancing: pings.
            let mut got = 0;
            for i in 1..=30u64 {
                shared.heartbeat.store(i, Ordering::Release);
                std::thread::sleep(Duration::from_millis(20));
                rx.set_nonblocking(true).unwrap();
                while let Ok(k) = rx.recv(&mut buf) {
                    assert_eq!(&buf[..k], b"WATCHDOG=1");
                    got += 1;
                }
            }
            assert!(
                got >= 3,
                "only {got} pings in 600 ms at a 50 ms ping period"
            );
            shared.done.store(true, Ordering::Release);
        });
        let _ = std::fs::remove_file(&path);
    }
}
