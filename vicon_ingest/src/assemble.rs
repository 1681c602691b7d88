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

#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use crate::datagram::{Datagram, Item, Name, RawObject, Reject, RejectCounts, name_from_str};
use crate::estimate::{Limits, Track, Transform, Update};
use controller::config::ViconConfig;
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
/// This many consecutive out-of-range datagrams (frame back or frame jump), consistent with
/// each other, mean the Tracker restarted its numbering.
pub const RESTART_RUN: u32 = 20;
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
    /// Objects currently occluded or not valid in the last frame.
    pub last_not_valid: u32,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    raw: RawObject,
    conflict: bool,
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
            tf: Transform::new(&cfg.transform),
            lim: Limits {
                rate_hz: rate,
                fit_window: cfg.fit_window as usize,
                max_speed: cfg.max_speed,
                max_accel: cfg.max_accel,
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
            out: TrafficFrame {
                source,
                ..TrafficFrame::default()
            },
            stats: Stats::default(),
        }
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
        self.stats.datagrams += 1;
        let dg = match Datagram::parse(bytes) {
            Ok(d) => d,
            Err(r) => {
                self.stats.rejects.add(r);
                return;
            }
        };
        // Where does this frame number stand? (Serial arithmetic: wrap-safe.)
        let reference = self.pending_frame.or(self.last_done);
        let f = match self.place(dg.frame) {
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
            out @ (Place::Back | Place::Jump) => {
                if !self.out_of_range_run(dg.frame) {
                    self.stats.rejects.add(if out == Place::Back {
                        Reject::FrameBack
                    } else {
                        Reject::FrameJump
                    });
                    return;
                }
                // The numbering restarted: publish nothing old, start over, and follow
                // the new numbering from this datagram's number.
                self.restart();
                dg.frame as u64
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
    fn place(&self, raw: u32) -> Place {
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
    /// consistent with the run (within [`REORDER_WINDOW`] behind to the forward-jump limit
    /// ahead of the run's newest number), else starts a new run with it. True when the run
    /// is long enough to be a new numbering.
    fn out_of_range_run(&mut self, raw: u32) -> bool {
        let d = serial_diff(raw, self.jump_newest) as i64;
        if self.jump_run > 0 && d >= -(REORDER_WINDOW as i64) && d <= self.max_jump as i64 {
            self.jump_run += 1;
            if d > 0 {
                self.jump_newest = raw;
            }
        } else {
            self.jump_run = 1;
            self.jump_newest = raw;
        }
        self.jump_run >= RESTART_RUN
    }

    fn restart(&mut self) {
        self.stats.restarts += 1;
        self.pending_frame = None;
        self.n_pending = 0;
        self.n_hashes = 0;
        self.last_done = None;
        self.n_last_names = 0;
        self.jump_run = 0;
        self.ego = Track::default();
        for s in self.slots.iter_mut().flatten() {
            s.track = Track::default();
        }
    }

    fn add_pending(&mut self, o: RawObject) {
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
        match self.pending.get_mut(n) {
            Some(slot) => {
                *slot = Some(Pending {
                    raw: o,
                    conflict: false,
                });
                self.n_pending += 1;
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

        // Obstacles without a slot get one (ids by first appearance) when auto ids are on.
        if self.auto_ids {
            for i in 0..self.n_pending {
                let Some(Some(p)) = self.pending.get(i) else {
                    continue;
                };
                let name = p.raw.name;
                if self.slots.iter().flatten().any(|s| s.name == name) {
                    continue;
                }
                if let Some(free) = self.slots.iter_mut().find(|s| s.is_none()) {
                    *free = Some(Slot {
                        name,
                        id: self.next_auto_id,
                        track: Track::default(),
                        last_valid_ns: 0,
                    });
                    self.next_auto_id += 1;
                }
            }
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
