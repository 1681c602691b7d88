//! Frame assembly: datagrams merged by frame number into one [`TrafficFrame`] per Vicon
//! frame, with roles (ego, obstacles with stable ids), estimation, occlusion and counters.
//!
//! A frame is complete when every expected object has arrived (every object of the
//! previous frame; before the first frame the ego and the configured obstacles), when a
//! datagram of a newer frame arrives, or half a frame period after its first datagram
//! ([`Assembler::poll`]). Fixed capacity, no allocation after construction, no panics.
//!
//! Frame numbers are the Tracker's u32 counter, which wraps from 0xFFFF_FFFF to 0 (after
//! 497 days at 100 Hz, 24.8 days at 2000 Hz). They are only ever compared in serial-number
//! arithmetic ([`serial_diff`], RFC 1982: the difference modulo 2^32 read as a signed
//! 32-bit number), and the assembler keeps an extended (unwrapped) u64 frame count that
//! goes on past 2^32 at a wrap: that count is what the tracks, the gap counters and the
//! published `vicon_frame` use, so a wrap is invisible to everything downstream (its low 32
//! bits are the datagram's number). A Tracker restart (a new numbering) is recognised by
//! [`RESTART_RUN`] consecutive datagrams that are all out of range of the current number
//! (more than [`REORDER_WINDOW`] behind or more than the forward-jump limit ahead) and
//! consistent with each other; a wrap never produces such a run.
//!
//! Admission: a datagram may open or advance a frame only when it carries a valid object
//! of a known role (the ego or an obstacle with an id) and its number is within what the
//! stream's own timing allows ([`STEP_SLACK`] frames beyond the frames elapsed since the
//! newest frame opened). A jump further ahead, or back beyond [`REORDER_WINDOW`], is
//! followed only once [`RESTART_RUN`] coherent datagrams spanning at least
//! [`CONFIRM_SPAN_PERIODS`] frame periods confirm it, with no datagram of the current
//! numbering in between: the live stream itself breaks any such run, so no datagram an
//! attacker sends can take the frame counter away from it (docs/ingest.md).
//!
//! Obstacle identity without a configured list: only names matching
//! `vicon.obstacle_pattern` are candidates, and a candidate gets an id once it has been
//! valid, inside the road and within `vicon.max_speed` in `vicon.confirm_frames`
//! consecutive frames; a full id table gives up the id of an obstacle unmeasured for
//! `vicon.evict_after_s`.

use crate::datagram::{Datagram, Item, Name, RawObject, Reject, RejectCounts, name_from_str};
use crate::estimate::{KalmanParams, Limits, Track, Transform, Update};
use corra_config::{Estimator, ViconConfig};
use shm_types::{
    MAX_OBSTACLES, OBJ_OCCLUDED, OBJ_OUTLIER, OBJ_VALID, OBJ_WARMING_UP, ObjectState,
    SCHEMA_VERSION, TrafficFrame,
};

/// Most distinct objects one frame may carry (ego, obstacles and objects of no role).
pub const MAX_FRAME_OBJECTS: usize = 32;
/// Most distinct datagrams of one frame remembered for duplicate detection.
const MAX_FRAME_DATAGRAMS: usize = 16;
/// A datagram at most this many frames behind is "late" (reordered); further is "frame back".
pub const REORDER_WINDOW: u64 = 50;
/// This many consecutive out-of-range datagrams (frame back, frame jump, or ahead of the
/// stream's timing), consistent with each other and spanning [`CONFIRM_SPAN_PERIODS`],
/// confirm a new numbering (a Tracker restart) or a jump ahead.
pub const RESTART_RUN: u32 = 3;
/// The confirming run of out-of-range datagrams spans at least this many frame periods of
/// arrival time: longer than one period, so a live stream in range always breaks the run
/// first.
pub const CONFIRM_SPAN_PERIODS: f64 = 1.5;
/// A datagram may advance the frame number by at most `1 + STEP_SLACK` frames beyond the
/// frame periods elapsed since the newest frame's first datagram (plus 5 % for a Tracker
/// rate off its nominal value): one lost frame, or two datagrams read back to back, pass
/// at once; a larger step needs a confirming run.
pub const STEP_SLACK: u64 = 1;
/// Most name-pattern candidates (objects not yet promoted to obstacles) remembered.
const MAX_CANDIDATES: usize = 32;
/// A forward jump of more than this many seconds' worth of frames (at `vicon.rate_hz`,
/// capped at 2^31 - 1 frames) is not taken as a gap but as out of range ("frame jump"): a
/// stray number, or the start of a new numbering (a restart from a number in the upper
/// half of the u32 range looks like a forward jump in serial arithmetic).
pub const MAX_GAP_S: f64 = 86_400.0;

/// Serial-number difference `a - b` of two u32 frame numbers (RFC 1982 style): the
/// difference modulo 2^32 read as an i32. Positive: `a` is newer than `b`, so 0 is one
/// frame after 0xFFFF_FFFF. Exact for numbers less than 2^31 apart; the one undefined case
/// of RFC 1982 (exactly 2^31 apart) reads as behind.
pub fn serial_diff(a: u32, b: u32) -> i32 {
    a.wrapping_sub(b) as i32
}

/// Where a datagram's frame number stands relative to the current frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Place {
    /// The pending frame, a newer one, or the very first: its extended number.
    Accept(u64),
    /// Behind by at most [`REORDER_WINDOW`] (or the last published frame again).
    Late,
    /// Behind by more than [`REORDER_WINDOW`].
    Back,
    /// Ahead by more than the stream's timing allows but within the forward-jump limit:
    /// its extended number, followed as a gap once confirmed.
    Ahead(u64),
    /// Ahead by more than the forward-jump limit.
    Jump,
}

/// Counters of the assembly, all cumulative since start.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Stats {
    pub datagrams: u64,
    pub frames: u64,
    pub rejects: RejectCounts,
    /// Frame numbers never seen between published frames.
    pub frames_missing: u64,
    /// Number of gaps (runs of missing frame numbers).
    pub gap_events: u64,
    /// Longest gap, frames.
    pub max_gap_frames: u64,
    /// Items with an unknown id, stepped over.
    pub unknown_items: u64,
    /// Objects with no role (not the ego, not a configured obstacle, or over capacity).
    pub unknown_objects: u64,
    /// Object-frames marked occluded (missing, repeated pose or duplicate name).
    pub occluded: u64,
    /// Object-frames whose measurement was rejected as an outlier.
    pub outliers: u64,
    /// Frames completed by the timeout rather than by all objects arriving.
    pub timeout_frames: u64,
    /// Frame-number restarts detected (tracks reset).
    pub restarts: u64,
    /// Wraps of the u32 frame number (0xFFFF_FFFF to 0) followed without a break.
    pub frame_wraps: u64,
    /// Jumps ahead followed as gaps after a confirming run.
    pub jumps_followed: u64,
    /// Obstacle ids given up by a full id table (no configured obstacle list).
    pub evictions: u64,
    /// Objects currently occluded or not valid in the last frame.
    pub last_not_valid: u32,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    raw: RawObject,
    conflict: bool,
    /// The ego or an obstacle with an id when it arrived (never displaced by a candidate).
    role: bool,
}

/// An object whose name matches the obstacle pattern, not (yet) an obstacle.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    name: Name,
    /// Consecutive frames (ending with `last_frame`) seen valid and plausible.
    seen: u32,
    last_frame: u64,
    /// Road position at `last_frame`, m.
    last: (f64, f64),
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    name: Name,
    id: u32,
    track: Track,
    last_valid_ns: u64,
}

/// Turns datagrams into traffic frames.
pub struct Assembler {
    ego_name: Name,
    ego: Track,
    ego_last_valid_ns: u64,
    slots: [Option<Slot>; MAX_OBSTACLES],
    auto_ids: bool,
    next_auto_id: u32,
    pattern: Name,
    confirm_frames: u32,
    evict_after_ns: u64,
    candidates: [Option<Candidate>; MAX_CANDIDATES],
    /// Road-frame y range an obstacle candidate must be in, m (None: not checked).
    road_y: Option<(f64, f64)>,
    /// Arrival time of the newest frame's first datagram, ns (the admission clock).
    ref_arrival_ns: u64,
    tf: Transform,
    lim: Limits,
    timeout_ns: u64,
    source: u32,
    /// Extended (unwrapped) frame number of the frame being assembled.
    pending_frame: Option<u64>,
    pending_first_ns: u64,
    pending: [Option<Pending>; MAX_FRAME_OBJECTS],
    n_pending: usize,
    hashes: [u64; MAX_FRAME_DATAGRAMS],
    n_hashes: usize,
    /// Extended frame number of the last published frame.
    last_done: Option<u64>,
    /// Largest forward step taken as a gap, frames.
    max_jump: u64,
    /// Names present in the last completed frame (expected set without configured list).
    last_names: [Name; MAX_FRAME_OBJECTS],
    n_last_names: usize,
    /// Consecutive out-of-range datagrams consistent with each other, and the newest
    /// frame number among them.
    jump_run: u32,
    jump_newest: u32,
    /// Arrival times of the run's first and newest datagrams, ns.
    jump_first_ns: u64,
    jump_last_ns: u64,
    out: TrafficFrame,
    stats: Stats,
}

fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

impl Assembler {
    /// An assembler for the `[vicon]` section (already validated); `source` is a
    /// `shm_types::SOURCE_*` code written into every frame.
    pub fn new(cfg: &ViconConfig, source: u32) -> Self {
        let mut slots = [None; MAX_OBSTACLES];
        for (slot, o) in slots.iter_mut().zip(cfg.obstacles.iter()) {
            *slot = Some(Slot {
                name: name_from_str(&o.name),
                id: o.id,
                track: Track::default(),
                last_valid_ns: 0,
            });
        }
        let rate = if cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0 {
            cfg.rate_hz
        } else {
            100.0
        };
        Self {
            ego_name: name_from_str(&cfg.ego),
            ego: Track::default(),
            ego_last_valid_ns: 0,
            slots,
            auto_ids: cfg.obstacles.is_empty(),
            next_auto_id: 1,
            pattern: name_from_str(&cfg.obstacle_pattern),
            confirm_frames: cfg.confirm_frames.max(1),
            evict_after_ns: if cfg.evict_after_s.is_finite() && cfg.evict_after_s > 0.0 {
                (cfg.evict_after_s * 1e9) as u64
            } else {
                1_000_000_000
            },
            candidates: [None; MAX_CANDIDATES],
            road_y: None,
            ref_arrival_ns: 0,
            tf: Transform::new(&cfg.transform),
            lim: Limits {
                rate_hz: rate,
                fit_window: cfg.fit_window as usize,
                max_speed: cfg.max_speed,
                max_accel: cfg.max_accel,
                kalman: (cfg.estimator == Estimator::Kalman).then_some(KalmanParams {
                    jerk_psd: cfg.kalman_jerk_psd,
                    position_sigma: cfg.kalman_position_sigma_m,
                }),
            },
            timeout_ns: (0.5e9 / rate) as u64,
            source,
            pending_frame: None,
            pending_first_ns: 0,
            pending: [None; MAX_FRAME_OBJECTS],
            n_pending: 0,
            hashes: [0; MAX_FRAME_DATAGRAMS],
            n_hashes: 0,
            last_done: None,
            max_jump: ((rate * MAX_GAP_S) as u64).clamp(REORDER_WINDOW + 1, i32::MAX as u64),
            last_names: [[0; 24]; MAX_FRAME_OBJECTS],
            n_last_names: 0,
            jump_run: 0,
            jump_newest: 0,
            jump_first_ns: 0,
            jump_last_ns: 0,
            out: TrafficFrame {
                source,
                ..TrafficFrame::default()
            },
            stats: Stats::default(),
        }
    }

    /// Obstacle candidates (no configured obstacle list) must have a road-frame `y` in
    /// `[y_min, y_max]` metres: the road with a margin, so objects off the road (a wand,
    /// markers on the wall) never become obstacles.
    pub fn with_road(mut self, y_min: f64, y_max: f64) -> Self {
        self.road_y = Some((y_min, y_max));
        self
    }

    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// Counts a datagram refused before parsing (e.g. sender not allowed).
    pub fn count_reject(&mut self, r: Reject) {
        self.stats.datagrams += 1;
        self.stats.rejects.add(r);
    }

    /// The last frame produced.
    pub fn last_frame(&self) -> &TrafficFrame {
        &self.out
    }

    /// Offers one datagram received at `now_ns`; every frame it completes is passed to
    /// `emit` (zero, one or two: the previous frame and this one).
    pub fn datagram(&mut self, bytes: &[u8], now_ns: u64, emit: &mut impl FnMut(&TrafficFrame)) {
        self.datagram_at(bytes, now_ns, now_ns, emit);
    }

    /// [`Assembler::datagram`] with the admission rule's timing judged on `arrival_ns`
    /// (any clock in ns, e.g. a replay's recorded arrival times) rather than on `now_ns`,
    /// which still stamps the frames and drives the timeout.
    pub fn datagram_at(
        &mut self,
        bytes: &[u8],
        now_ns: u64,
        arrival_ns: u64,
        emit: &mut impl FnMut(&TrafficFrame),
    ) {
        self.stats.datagrams += 1;
        let dg = match Datagram::parse(bytes) {
            Ok(d) => d,
            Err(r) => {
                self.stats.rejects.add(r);
                return;
            }
        };
        // Where does this frame number stand? (Serial arithmetic: wrap-safe.)
        let place = self.place(dg.frame, arrival_ns);
        let joins_pending = matches!(place, Place::Accept(f) if self.pending_frame == Some(f));
        if !joins_pending && !self.anchored(&dg) {
            self.count_unanchored(&dg);
            return;
        }
        let reference = self.pending_frame.or(self.last_done);
        let f = match place {
            Place::Accept(f) => {
                if reference.is_some_and(|r| f >> 32 != r >> 32) {
                    self.stats.frame_wraps += 1;
                }
                f
            }
            Place::Late => {
                self.jump_run = 0;
                self.stats.rejects.add(Reject::LateDatagram);
                return;
            }
            Place::Ahead(_) | Place::Back | Place::Jump => {
                if !self.out_of_range_run(dg.frame, arrival_ns) {
                    self.stats.rejects.add(if place == Place::Back {
                        Reject::FrameBack
                    } else {
                        Reject::FrameJump
                    });
                    return;
                }
                match place {
                    // Confirmed jump ahead within the gap limit: followed as a gap.
                    Place::Ahead(f) => {
                        self.stats.jumps_followed += 1;
                        if reference.is_some_and(|r| f >> 32 != r >> 32) {
                            self.stats.frame_wraps += 1;
                        }
                        f
                    }
                    // The numbering restarted: publish nothing old, start over, and
                    // follow the new numbering from this datagram's number.
                    _ => {
                        self.restart();
                        dg.frame as u64
                    }
                }
            }
        };
        self.jump_run = 0;
        if let Some(p) = self.pending_frame
            && f > p
        {
            self.complete(now_ns, emit);
        }
        if self.pending_frame.is_none() {
            if let Some(d) = self.last_done
                && f > d + 1
            {
                let gap = f - d - 1;
                self.stats.frames_missing += gap;
                self.stats.gap_events += 1;
                self.stats.max_gap_frames = self.stats.max_gap_frames.max(gap);
            }
            self.pending_frame = Some(f);
            self.pending_first_ns = now_ns;
            self.ref_arrival_ns = arrival_ns;
        }
        let h = fnv1a(bytes);
        if self
            .hashes
            .get(..self.n_hashes)
            .is_some_and(|hs| hs.contains(&h))
        {
            self.stats.rejects.add(Reject::DuplicateDatagram);
            return;
        }
        if let Some(slot) = self.hashes.get_mut(self.n_hashes) {
            *slot = h;
            self.n_hashes += 1;
        }
        for item in dg.items() {
            match item {
                Item::Unknown { .. } => self.stats.unknown_items += 1,
                Item::Rejected(r) => self.stats.rejects.add(r),
                Item::Object(o) => self.add_pending(o),
            }
        }
        if self.all_expected_present() {
            self.complete(now_ns, emit);
        }
    }

    /// The name of the ego or of an obstacle with an id (configured or promoted).
    fn has_role(&self, name: &Name) -> bool {
        *name == self.ego_name || self.slots.iter().flatten().any(|s| s.name == *name)
    }

    /// True when the datagram carries a valid object of a known role: only such datagrams
    /// may open or advance a frame.
    fn anchored(&self, dg: &Datagram) -> bool {
        dg.items()
            .any(|item| matches!(item, Item::Object(o) if self.has_role(&o.name)))
    }

    /// Counts what an unanchored datagram held: its rejected items by their reasons,
    /// unknown items and objects; a datagram with no rejected item counts as
    /// [`Reject::Unanchored`].
    fn count_unanchored(&mut self, dg: &Datagram) {
        let mut rejected = false;
        for item in dg.items() {
            match item {
                Item::Unknown { .. } => self.stats.unknown_items += 1,
                Item::Rejected(r) => {
                    self.stats.rejects.add(r);
                    rejected = true;
                }
                Item::Object(_) => self.stats.unknown_objects += 1,
            }
        }
        if !rejected {
            self.stats.rejects.add(Reject::Unanchored);
        }
    }

    /// Completes the pending frame if its timeout has passed.
    pub fn poll(&mut self, now_ns: u64, emit: &mut impl FnMut(&TrafficFrame)) {
        if self.pending_frame.is_some()
            && now_ns.saturating_sub(self.pending_first_ns) >= self.timeout_ns
        {
            self.stats.timeout_frames += 1;
            self.complete(now_ns, emit);
        }
    }

    /// Nanoseconds until [`Assembler::poll`] would complete the pending frame (None: nothing
    /// pending).
    pub fn poll_due_in(&self, now_ns: u64) -> Option<u64> {
        self.pending_frame
            .map(|_| (self.pending_first_ns + self.timeout_ns).saturating_sub(now_ns))
    }

    /// Classifies frame number `raw` against the pending frame (or, with none pending, the
    /// last published one) in serial arithmetic; accepted numbers get their extended value.
    fn place(&self, raw: u32, arrival_ns: u64) -> Place {
        let (reference, pending) = match (self.pending_frame, self.last_done) {
            (Some(p), _) => (p, true),
            (None, Some(d)) => (d, false),
            (None, None) => return Place::Accept(raw as u64),
        };
        // Truncation intended: the low 32 bits are the Tracker's number.
        let d = serial_diff(raw, reference as u32);
        let dist = d.unsigned_abs() as u64;
        if d > 0 {
            if dist > self.max_jump {
                Place::Jump
            } else if dist
                > step_limit(
                    self.lim.rate_hz,
                    arrival_ns.saturating_sub(self.ref_arrival_ns),
                )
            {
                Place::Ahead(reference.saturating_add(dist))
            } else {
                Place::Accept(reference.saturating_add(dist))
            }
        } else if d == 0 && pending {
            Place::Accept(reference)
        } else if dist <= REORDER_WINDOW {
            Place::Late
        } else {
            Place::Back
        }
    }

    /// Counts an out-of-range datagram of frame `raw` into the current run when it is
    /// consistent with the run (newer than the run's newest number by at most what the
    /// time since allows: the run counts up like a live stream; a number at most
    /// [`REORDER_WINDOW`] behind the newest neither counts nor breaks it), else starts a
    /// new run with it. True when the run is long enough, and spans enough arrival time,
    /// to be a new numbering or a real jump ahead.
    fn out_of_range_run(&mut self, raw: u32, arrival_ns: u64) -> bool {
        let d = serial_diff(raw, self.jump_newest) as i64;
        if self.jump_run > 0
            && d > 0
            && d as u64
                <= step_limit(
                    self.lim.rate_hz,
                    arrival_ns.saturating_sub(self.jump_last_ns),
                )
        {
            self.jump_run += 1;
            self.jump_newest = raw;
            self.jump_last_ns = arrival_ns;
        } else if self.jump_run > 0 && d <= 0 && d >= -(REORDER_WINDOW as i64) {
            // A reordered or repeated datagram of the run's numbering.
        } else {
            self.jump_run = 1;
            self.jump_newest = raw;
            self.jump_first_ns = arrival_ns;
            self.jump_last_ns = arrival_ns;
        }
        let span = arrival_ns.saturating_sub(self.jump_first_ns) as f64 * 1e-9 * self.lim.rate_hz;
        self.jump_run >= RESTART_RUN && span >= CONFIRM_SPAN_PERIODS
    }

    fn restart(&mut self) {
        self.stats.restarts += 1;
        self.pending_frame = None;
        self.n_pending = 0;
        self.n_hashes = 0;
        self.last_done = None;
        self.n_last_names = 0;
        self.jump_run = 0;
        self.candidates = [None; MAX_CANDIDATES];
        self.ego = Track::default();
        for s in self.slots.iter_mut().flatten() {
            s.track = Track::default();
        }
    }

    /// Updates the candidates with this frame's objects that have no role, and promotes
    /// those seen valid, inside the road and within `max_speed` in `confirm_frames`
    /// consecutive frames to obstacles (a free id slot, or the slot of the obstacle
    /// unmeasured longest once that is at least `evict_after_s` old).
    fn promote_candidates(&mut self, frame: u64, now_ns: u64) {
        let prev = self.last_done;
        for i in 0..self.n_pending {
            let Some(Some(p)) = self.pending.get(i).copied() else {
                continue;
            };
            if self.has_role(&p.raw.name) {
                continue;
            }
            let [x_mm, y_mm, _] = p.raw.translation_mm;
            let (x, y) = self.tf.to_road(x_mm, y_mm);
            let in_road = x.is_finite()
                && y.is_finite()
                && self.road_y.is_none_or(|(lo, hi)| y >= lo && y <= hi);
            let idx = self
                .candidates
                .iter()
                .position(|c| c.is_some_and(|c| c.name == p.raw.name));
            let plausible = !p.conflict && in_road;
            let seen = match idx.and_then(|k| self.candidates.get(k).copied().flatten()) {
                Some(c) if plausible && Some(c.last_frame) == prev => {
                    let dt = (frame - c.last_frame) as f64 / self.lim.rate_hz;
                    let speed = (x - c.last.0).hypot(y - c.last.1) / dt;
                    if speed <= self.lim.max_speed {
                        c.seen + 1
                    } else {
                        1
                    }
                }
                _ if plausible => 1,
                _ => 0,
            };
            let cand = Candidate {
                name: p.raw.name,
                seen,
                last_frame: frame,
                last: (x, y),
            };
            if seen >= self.confirm_frames && self.give_slot(p.raw.name, now_ns) {
                if let Some(k) = idx
                    && let Some(c) = self.candidates.get_mut(k)
                {
                    *c = None;
                }
                continue;
            }
            let target = match idx {
                Some(k) => self.candidates.get_mut(k),
                None => {
                    // A free entry, else the one seen longest ago.
                    let k = self
                        .candidates
                        .iter()
                        .enumerate()
                        .min_by_key(|(_, c)| c.map_or(0, |c| c.last_frame + 1))
                        .map(|(k, _)| k);
                    k.and_then(|k| self.candidates.get_mut(k))
                }
            };
            if let Some(t) = target {
                *t = Some(cand);
            }
        }
    }

    /// Gives `name` an obstacle id: a free slot, else the slot of the auto-id obstacle
    /// unmeasured longest, if that is at least `evict_after_s` old. False: the table is
    /// full of obstacles measured recently.
    fn give_slot(&mut self, name: Name, now_ns: u64) -> bool {
        let free = self.slots.iter().position(|s| s.is_none());
        let k = match free {
            Some(k) => k,
            None => {
                let stale = self
                    .slots
                    .iter()
                    .enumerate()
                    .filter_map(|(k, s)| s.map(|s| (k, s.last_valid_ns)))
                    .min_by_key(|&(_, t)| t)
                    .filter(|&(_, t)| now_ns.saturating_sub(t) >= self.evict_after_ns);
                let Some((k, _)) = stale else {
                    return false;
                };
                self.stats.evictions += 1;
                k
            }
        };
        let id = self.next_auto_id;
        self.next_auto_id = self.next_auto_id.checked_add(1).unwrap_or(1);
        match self.slots.get_mut(k) {
            Some(slot) => {
                *slot = Some(Slot {
                    name,
                    id,
                    track: Track::default(),
                    last_valid_ns: now_ns,
                });
                true
            }
            None => false,
        }
    }

    /// Adds an object to the frame being assembled. Objects of no role that cannot become
    /// obstacles are only counted; a candidate never takes the place of an object with a
    /// role: when the table is full, a role object displaces a candidate.
    fn add_pending(&mut self, o: RawObject) {
        let role = self.has_role(&o.name);
        let candidate = self.auto_ids && glob_match(&self.pattern, &o.name);
        if !(role || candidate) {
            self.stats.unknown_objects += 1;
            return;
        }
        let n = self.n_pending;
        if let Some(p) = self
            .pending
            .get_mut(..n)
            .and_then(|ps| ps.iter_mut().flatten().find(|p| p.raw.name == o.name))
        {
            p.conflict = true;
            self.stats.rejects.add(Reject::DuplicateName);
            return;
        }
        let entry = Some(Pending {
            raw: o,
            conflict: false,
            role,
        });
        if let Some(slot) = self.pending.get_mut(n) {
            *slot = entry;
            self.n_pending += 1;
            return;
        }
        let displaced = if role {
            self.pending
                .iter_mut()
                .find(|p| p.is_none() || p.is_some_and(|p| !p.role))
        } else {
            self.pending.iter_mut().find(|p| p.is_none())
        };
        match displaced {
            Some(slot) => {
                if slot.is_some() {
                    self.stats.rejects.add(Reject::TooManyObjects);
                }
                *slot = entry;
            }
            None => self.stats.rejects.add(Reject::TooManyObjects),
        }
    }

    fn pending_has(&self, name: &Name) -> bool {
        self.pending
            .get(..self.n_pending)
            .is_some_and(|ps| ps.iter().flatten().any(|p| p.raw.name == *name))
    }

    /// The expected set: the objects of the previous frame (so an object that is gone, or
    /// a configured one that is not on the floor, does not delay every frame); before any
    /// frame, or after a frame with no objects: the ego and the configured obstacles.
    fn all_expected_present(&self) -> bool {
        if self.n_last_names > 0 {
            return self
                .last_names
                .get(..self.n_last_names)
                .is_some_and(|ns| ns.iter().all(|n| self.pending_has(n)));
        }
        if self.auto_ids || !self.pending_has(&self.ego_name) {
            return false;
        }
        self.slots
            .iter()
            .flatten()
            .all(|s| self.pending_has(&s.name))
    }

    fn remember(&mut self, name: Name) {
        if let Some(slot) = self.last_names.get_mut(self.n_last_names) {
            *slot = name;
            self.n_last_names += 1;
        }
    }

    fn take_pending(&mut self, name: &Name) -> Option<Pending> {
        let p = self
            .pending
            .get_mut(..self.n_pending)?
            .iter_mut()
            .find(|p| p.is_some_and(|p| p.raw.name == *name))?;
        p.take()
    }

    fn complete(&mut self, now_ns: u64, emit: &mut impl FnMut(&TrafficFrame)) {
        let Some(frame) = self.pending_frame.take() else {
            return;
        };
        // Names of this frame's objects with a role: the next frame's expected set.
        self.n_last_names = 0;
        let tf = self.tf;
        let lim = self.lim;
        let mut not_valid = 0u32;

        // Ego.
        let ego_name = self.ego_name;
        let m = self.take_pending(&ego_name);
        if m.is_some() {
            self.remember(ego_name);
        }
        let (state, ok) = measure(
            &mut self.ego,
            m,
            frame,
            now_ns,
            &mut self.ego_last_valid_ns,
            &tf,
            &lim,
            &mut self.stats,
        );
        self.out.ego = match state {
            Some(mut s) => {
                s.id = 0;
                s
            }
            None => ObjectState {
                flags: OBJ_OCCLUDED,
                age_ns: u64::MAX,
                ..ObjectState::default()
            },
        };
        if !ok {
            not_valid += 1;
        }

        // Without a configured list, candidates that have been plausible for long enough
        // become obstacles with the next id.
        if self.auto_ids {
            self.promote_candidates(frame, now_ns);
        }

        let mut n_out = 0usize;
        for i in 0..MAX_OBSTACLES {
            let Some(Some(slot_name)) = self.slots.get(i).map(|s| s.map(|s| s.name)) else {
                continue;
            };
            let m = self.take_pending(&slot_name);
            if m.is_some() {
                self.remember(slot_name);
            }
            let Some(Some(slot)) = self.slots.get_mut(i) else {
                continue;
            };
            let (state, ok) = measure(
                &mut slot.track,
                m,
                frame,
                now_ns,
                &mut slot.last_valid_ns,
                &tf,
                &lim,
                &mut self.stats,
            );
            if !ok {
                not_valid += 1;
            }
            if let Some(mut s) = state {
                s.id = slot.id;
                if let Some(o) = self.out.obstacles.get_mut(n_out) {
                    *o = s;
                    n_out += 1;
                }
            }
        }
        // What is left has no role.
        for p in self.pending.iter_mut().take(self.n_pending) {
            if p.take().is_some() {
                self.stats.unknown_objects += 1;
            }
        }
        for o in self.out.obstacles.iter_mut().skip(n_out) {
            *o = ObjectState::default();
        }
        self.n_pending = 0;
        self.n_hashes = 0;
        self.last_done = Some(frame);
        self.stats.frames += 1;
        self.stats.last_not_valid = not_valid;
        self.out.schema = SCHEMA_VERSION;
        self.out.n_obstacles = n_out as u32;
        self.out.seq += 1;
        self.out.stamp_ns = now_ns;
        self.out.vicon_frame = frame;
        self.out.source = self.source;
        emit(&self.out);
    }
}

/// Largest forward step of the frame number that `elapsed_ns` of arrival time allows at
/// `rate_hz`: `1 + STEP_SLACK` plus the frame periods elapsed, with 5 % tolerance on the
/// rate.
fn step_limit(rate_hz: f64, elapsed_ns: u64) -> u64 {
    let periods = elapsed_ns as f64 * 1e-9 * rate_hz * 1.05;
    1 + STEP_SLACK + periods.min(u32::MAX as f64) as u64
}

/// Glob match of a NUL-padded name against a NUL-padded pattern over the whole name: `*`
/// matches any run of characters (also none), `?` exactly one.
pub fn glob_match(pattern: &Name, name: &Name) -> bool {
    let len = |n: &Name| n.iter().position(|&b| b == 0).unwrap_or(n.len());
    let (p, t) = (
        pattern.get(..len(pattern)).unwrap_or(&[]),
        name.get(..len(name)).unwrap_or(&[]),
    );
    // Greedy with one backtrack point: the last `*` and where its match ended.
    let (mut i, mut j) = (0usize, 0usize);
    let mut star: Option<(usize, usize)> = None;
    while j < t.len() {
        match p.get(i) {
            Some(b'*') => {
                star = Some((i, j));
                i += 1;
            }
            Some(&c) if c == b'?' || Some(&c) == t.get(j) => {
                i += 1;
                j += 1;
            }
            _ => match star {
                Some((si, sj)) => {
                    i = si + 1;
                    j = sj + 1;
                    star = Some((si, sj + 1));
                }
                None => return false,
            },
        }
    }
    p.get(i..)
        .is_some_and(|rest| rest.iter().all(|&b| b == b'*'))
}

/// Feeds one object's measurement (or its absence) to its track; returns the state to
/// publish (None: never measured) and whether it is valid.
#[allow(clippy::too_many_arguments)]
fn measure(
    track: &mut Track,
    m: Option<Pending>,
    frame: u64,
    now_ns: u64,
    last_valid_ns: &mut u64,
    tf: &Transform,
    lim: &Limits,
    stats: &mut Stats,
) -> (Option<ObjectState>, bool) {
    let mut flags = match m {
        Some(p) if !p.conflict => match track.update(&p.raw, frame, tf, lim) {
            Update::Accepted => {
                *last_valid_ns = now_ns;
                OBJ_VALID
            }
            Update::Outlier => {
                stats.outliers += 1;
                OBJ_OUTLIER
            }
            Update::Repeated | Update::Stale => {
                stats.occluded += 1;
                OBJ_OCCLUDED
            }
        },
        _ => {
            stats.occluded += 1;
            OBJ_OCCLUDED
        }
    };
    let Some(e) = track.estimate() else {
        return (None, false);
    };
    if track.warming_up(lim) {
        flags |= OBJ_WARMING_UP;
    }
    let valid = flags & OBJ_VALID != 0;
    (
        Some(ObjectState {
            x: e.x,
            y: e.y,
            vx: e.vx,
            vy: e.vy,
            ax: e.ax,
            ay: e.ay,
            yaw: e.yaw,
            age_ns: if valid {
                0
            } else {
                now_ns.saturating_sub(*last_valid_ns)
            },
            id: 0,
            flags,
        }),
        valid,
    )
}

#[cfg(test)]
mod tests;
