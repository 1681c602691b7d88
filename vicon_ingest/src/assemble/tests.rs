#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use super::*;
use crate::datagram::{Encoder, name_str};
use controller::config::{ObstacleName, ViconConfig};
use proptest::prelude::*;
use shm_types::OBJ_OCCLUDED;

const MS: u64 = 1_000_000;

fn cfg(obstacles: &[(&str, u32)]) -> ViconConfig {
    ViconConfig {
        obstacles: obstacles
            .iter()
            .map(|(n, id)| ObstacleName {
                name: n.to_string(),
                id: *id,
            })
            .collect(),
        ..ViconConfig::default()
    }
}

/// Object at road (x, y) metres (identity transform, scale 0.001).
fn obj(name: &str, x: f64, y: f64) -> RawObject {
    RawObject {
        name: name_from_str(name),
        translation_mm: [x * 1000.0, y * 1000.0, 0.0],
        rotation_rad: [0.0, 0.0, 0.0],
    }
}

fn dgram(frame: u32, objs: &[RawObject]) -> Vec<u8> {
    let mut buf = [0u8; 4096];
    let mut e = Encoder::new(&mut buf, frame).unwrap();
    for o in objs {
        assert!(e.push_object(o));
    }
    e.finish().to_vec()
}

/// Feeds a datagram and returns the frames it completed.
fn feed(a: &mut Assembler, bytes: &[u8], now: u64) -> Vec<TrafficFrame> {
    let mut out = Vec::new();
    a.datagram(bytes, now, &mut |f| out.push(*f));
    out
}

/// Three objects moving at 10 m/s along x at frame f.
fn scene(f: u32) -> Vec<RawObject> {
    let x = f as f64 * 0.1;
    vec![
        obj("ego", x, 2.0),
        obj("car_a", 50.0 + x, 6.0),
        obj("car_b", 80.0 + x, 2.0),
    ]
}

#[test]
fn roles_and_stable_ids_from_config_and_unknown_objects() {
    let mut a = Assembler::new(&cfg(&[("car_a", 7), ("car_b", 3)]), shm_types::SOURCE_UDP);
    let mut objs = scene(1);
    objs.insert(1, obj("stranger", 1.0, 1.0));
    let frames = feed(&mut a, &dgram(1, &objs), 10 * MS);
    assert_eq!(
        frames.len(),
        1,
        "all expected objects present: complete at once"
    );
    let f = &frames[0];
    assert_eq!(
        (f.seq, f.vicon_frame, f.stamp_ns, f.source),
        (1, 1, 10 * MS, shm_types::SOURCE_UDP)
    );
    assert_eq!(f.n_obstacles, 2);
    assert_eq!(f.obstacles[0].id, 7);
    assert!((f.obstacles[0].x - 50.1).abs() < 1e-9 && (f.obstacles[0].y - 6.0).abs() < 1e-9);
    assert_eq!(f.obstacles[1].id, 3);
    assert_eq!(f.ego.id, 0);
    assert!(f.ego.is_valid() && f.ego.flags & OBJ_WARMING_UP != 0);
    assert_eq!(a.stats().unknown_objects, 1);
    // Order in the datagram does not matter: keyed by name.
    let mut objs = scene(2);
    objs.reverse();
    let f = feed(&mut a, &dgram(2, &objs), 20 * MS).remove(0);
    assert_eq!(f.seq, 2);
    assert_eq!((f.obstacles[0].id, f.obstacles[1].id), (7, 3));
    assert!((f.obstacles[1].x - 80.2).abs() < 1e-9);
    assert!((f.obstacles[1].vx - 10.0).abs() < 1e-6);
}

#[test]
fn datagrams_of_one_frame_are_merged() {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    let s = scene(5);
    assert!(feed(&mut a, &dgram(5, &s[..2]), MS).is_empty());
    let frames = feed(&mut a, &dgram(5, &s[2..]), 2 * MS);
    assert_eq!(frames.len(), 1);
    assert_eq!(frames[0].n_obstacles, 2);
    assert!(frames[0].obstacles().iter().all(|o| o.is_valid()));
    assert_eq!(a.stats().datagrams, 2);
    assert_eq!(a.stats().frames, 1);
}

#[test]
fn newer_frame_or_timeout_completes_a_partial_frame() {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    for f in 1..=5 {
        assert_eq!(
            feed(&mut a, &dgram(f, &scene(f)), f as u64 * 10 * MS).len(),
            1
        );
    }
    // Frame 6 lacks car_b: nothing until frame 7 arrives.
    let s6 = scene(6);
    assert!(feed(&mut a, &dgram(6, &s6[..2]), 60 * MS).is_empty());
    let frames = feed(&mut a, &dgram(7, &scene(7)), 70 * MS);
    assert_eq!(frames.len(), 2, "frame 6 (partial) then frame 7");
    let f6 = &frames[0];
    assert_eq!(f6.vicon_frame, 6);
    let b = f6.obstacles[1];
    assert_eq!(b.id, 2);
    assert!(!b.is_valid() && b.flags & OBJ_OCCLUDED != 0);
    // Last valid state kept, not a made-up pose; age since its last measurement.
    assert!((b.x - 80.5).abs() < 1e-9);
    assert_eq!(b.age_ns, 70 * MS - 50 * MS);
    assert!(frames[1].obstacles[1].is_valid());
    assert_eq!(frames[1].obstacles[1].age_ns, 0);
    // Timeout: frame 8 lacks car_b; poll completes it half a period (5 ms) later.
    let s8 = scene(8);
    assert!(feed(&mut a, &dgram(8, &s8[..2]), 80 * MS).is_empty());
    let mut out = Vec::new();
    a.poll(84 * MS, &mut |f| out.push(*f));
    assert!(out.is_empty());
    assert_eq!(a.poll_due_in(84 * MS), Some(MS));
    a.poll(85 * MS, &mut |f| out.push(*f));
    assert_eq!(out.len(), 1);
    assert_eq!(out[0].vicon_frame, 8);
    assert_eq!(a.stats().timeout_frames, 1);
    assert!(a.stats().occluded >= 2);
}

#[test]
fn gaps_duplicates_and_reordering_are_counted() {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    let d1 = dgram(1, &scene(1));
    feed(&mut a, &d1, MS);
    feed(&mut a, &dgram(2, &scene(2)), 2 * MS);
    // Frames 3 and 4 lost.
    let f = feed(&mut a, &dgram(5, &scene(5)), 5 * MS).remove(0);
    assert_eq!(f.seq, 3, "seq counts published frames");
    assert_eq!(f.vicon_frame, 5);
    // The velocity uses frame-number time across the gap: still 10 m/s.
    assert!((f.ego.vx - 10.0).abs() < 1e-6, "{}", f.ego.vx);
    assert_eq!(a.stats().frames_missing, 2);
    assert_eq!(a.stats().gap_events, 1);
    assert_eq!(a.stats().max_gap_frames, 2);
    // A late (reordered) datagram of frame 4 and a repeat of frame 1: dropped, counted.
    assert!(feed(&mut a, &dgram(4, &scene(4)), 6 * MS).is_empty());
    assert!(feed(&mut a, &d1, 6 * MS).is_empty());
    assert_eq!(a.stats().rejects.get(Reject::LateDatagram), 2);
    // The same datagram twice within one (partial) frame.
    let s6 = scene(6);
    let part = dgram(6, &s6[..1]);
    feed(&mut a, &part, 7 * MS);
    feed(&mut a, &part, 7 * MS);
    assert_eq!(a.stats().rejects.get(Reject::DuplicateDatagram), 1);
    assert_eq!(a.stats().rejects.get(Reject::DuplicateName), 0);
    let f = feed(&mut a, &dgram(6, &s6[1..]), 8 * MS).remove(0);
    assert!(f.ego.is_valid() && f.obstacles().iter().all(|o| o.is_valid()));
    assert_eq!(a.stats().frames, 4);
}

#[test]
fn frame_numbers_jumping_back_are_rejected_until_a_restart_is_clear() {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    for f in 1000..1010 {
        feed(&mut a, &dgram(f, &scene(f)), f as u64 * MS);
    }
    let mut published = 0;
    for k in 0..RESTART_RUN {
        published += feed(
            &mut a,
            &dgram(10 + k, &scene(10 + k)),
            (2000 + k as u64) * MS,
        )
        .len();
    }
    assert_eq!(
        a.stats().rejects.get(Reject::FrameBack),
        RESTART_RUN as u64 - 1
    );
    assert_eq!(a.stats().restarts, 1);
    assert_eq!(published, 1, "only after the restart is recognised");
    let last = a.last_frame();
    assert_eq!(last.vicon_frame, 10 + RESTART_RUN as u64 - 1);
    // Tracks restarted: warming up again, nothing from before the restart used.
    assert!(last.ego.flags & OBJ_WARMING_UP != 0);
}

#[test]
fn bad_items_never_become_valid_states() {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    for f in 1..=6 {
        feed(&mut a, &dgram(f, &scene(f)), f as u64 * 10 * MS);
    }
    // Frame 7: car_a twice (conflict), car_b with NaN, ego fine.
    let s = scene(7);
    let mut nan_b = s[2];
    nan_b.translation_mm[1] = f64::NAN;
    let mut buf = [0u8; 2048];
    let mut e = Encoder::new(&mut buf, 7).unwrap();
    e.push_object(&s[0]);
    e.push_object(&s[1]);
    let mut a2 = s[1];
    a2.translation_mm[0] += 5000.0;
    e.push_object(&a2);
    e.push_object(&nan_b);
    let bytes = e.finish().to_vec();
    feed(&mut a, &bytes, 70 * MS);
    let f = feed(&mut a, &dgram(8, &scene(8)), 80 * MS).remove(0);
    assert_eq!(f.vicon_frame, 7);
    assert!(f.ego.is_valid());
    for o in f.obstacles() {
        assert!(!o.is_valid() && o.flags & OBJ_OCCLUDED != 0, "{o:?}");
        // Last valid at frame 6 (60 ms); frame 7 completed at 80 ms.
        assert_eq!(o.age_ns, 20 * MS);
    }
    assert_eq!(a.stats().rejects.get(Reject::DuplicateName), 1);
    assert_eq!(a.stats().rejects.get(Reject::NonFinite), 1);
    // Repeated bit-for-bit pose = occluded.
    let s9 = scene(9);
    feed(&mut a, &dgram(9, &s9), 90 * MS);
    let mut s10 = scene(10);
    s10[1] = s9[1];
    let f = feed(&mut a, &dgram(10, &s10), 100 * MS).remove(0);
    assert!(!f.obstacles[0].is_valid() && f.obstacles[0].flags & OBJ_OCCLUDED != 0);
    assert!(f.obstacles[1].is_valid());
}

#[test]
fn outliers_are_flagged_not_published() {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    for f in 1..=6 {
        feed(&mut a, &dgram(f, &scene(f)), f as u64 * 10 * MS);
    }
    let mut s = scene(7);
    s[1].translation_mm[0] += 3000.0; // 3 m in 10 ms
    let f = feed(&mut a, &dgram(7, &s), 70 * MS).remove(0);
    let o = f.obstacles[0];
    assert!(!o.is_valid() && o.flags & OBJ_OUTLIER != 0);
    assert!((o.x - 50.6).abs() < 1e-9);
    assert_eq!(a.stats().outliers, 1);
}

#[test]
fn ids_by_first_appearance_without_a_configured_list() {
    let mut a = Assembler::new(&cfg(&[]), 1);
    let d = dgram(
        1,
        &[
            obj("ego", 0.0, 2.0),
            obj("zeta", 10.0, 2.0),
            obj("alpha", 20.0, 6.0),
        ],
    );
    // First frame: the expected set is unknown, so it completes by the next frame/timeout.
    assert!(feed(&mut a, &d, MS).is_empty());
    let mut out = Vec::new();
    a.poll(10 * MS, &mut |f| out.push(*f));
    let f = out.remove(0);
    assert_eq!(f.n_obstacles, 2);
    assert_eq!((f.obstacles[0].id, f.obstacles[1].id), (1, 2));
    assert!((f.obstacles[0].x - 10.0).abs() < 1e-9);
    // A new object gets the next id; the known ones keep theirs. Now the frame completes
    // once the previous frame's objects are all present.
    let d = dgram(
        2,
        &[
            obj("beta", 30.0, 2.0),
            obj("alpha", 20.1, 6.0),
            obj("ego", 0.1, 2.0),
            obj("zeta", 10.1, 2.0),
        ],
    );
    let f = feed(&mut a, &d, 11 * MS).remove(0);
    let ids: Vec<(u32, f64)> = f.obstacles().iter().map(|o| (o.id, o.x)).collect();
    assert_eq!(ids.len(), 3);
    assert_eq!(ids[0].0, 1);
    assert!((ids[0].1 - 10.1).abs() < 1e-9);
    assert_eq!(ids[2].0, 3);
    // Over capacity: counted, not published.
    let mut many = vec![obj("ego", 0.2, 2.0)];
    for i in 0..20 {
        many.push(obj(&format!("o{i}"), i as f64, 1.0));
    }
    feed(&mut a, &dgram(3, &many), 21 * MS);
    let mut out = Vec::new();
    a.poll(40 * MS, &mut |f| out.push(*f));
    assert_eq!(out[0].n_obstacles as usize, MAX_OBSTACLES);
    assert!(a.stats().unknown_objects >= 20 + 3 - MAX_OBSTACLES as u64);
    assert!(name_str(&name_from_str("o1")) == "o1");
}

#[test]
fn missing_ego_is_never_valid() {
    let mut a = Assembler::new(&cfg(&[("car_a", 1)]), 1);
    feed(&mut a, &dgram(1, &[obj("car_a", 5.0, 2.0)]), MS);
    let mut out = Vec::new();
    a.poll(10 * MS, &mut |f| out.push(*f));
    let f = out.remove(0);
    assert!(!f.ego.is_valid());
    assert_eq!(f.ego.flags, OBJ_OCCLUDED);
    assert_eq!(f.ego.age_ns, u64::MAX);
    assert_eq!(f.n_obstacles, 1);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    /// Random, truncated and corrupted datagrams mixed with good ones: no panic, every
    /// datagram counted, every valid published state finite and from a good datagram.
    #[test]
    fn random_and_truncated_datagrams_are_counted_and_never_valid(
        ops in proptest::collection::vec((0u8..4, any::<u32>(), proptest::collection::vec(any::<u8>(), 0..300), any::<proptest::sample::Index>()), 1..60)
    ) {
        let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
        let mut n = 0u64;
        let mut good_frames = 0u32;
        let mut now = 0u64;
        for (kind, frame, noise, cut) in ops {
            now += MS;
            let bytes = match kind {
                0 => noise,
                1 => {
                    let d = dgram(good_frames + 1, &scene(good_frames + 1));
                    let k = cut.index(d.len());
                    d[..k].to_vec()
                }
                2 => {
                    let mut d = dgram(frame, &scene(frame % 1000));
                    for (i, b) in noise.iter().enumerate() {
                        let at = cut.index(d.len()).wrapping_add(i * 31) % d.len();
                        d[at] ^= b;
                    }
                    d
                }
                _ => {
                    good_frames += 1;
                    dgram(good_frames, &scene(good_frames))
                }
            };
            n += 1;
            a.datagram(&bytes, now, &mut |f| {
                for o in std::iter::once(&f.ego).chain(f.obstacles().iter()) {
                    if o.is_valid() {
                        assert!(o.x.is_finite() && o.y.is_finite() && o.vx.is_finite() && o.vy.is_finite());
                    }
                }
            });
            a.poll(now, &mut |_| {});
        }
        prop_assert_eq!(a.stats().datagrams, n);
    }
}

#[test]
fn an_object_that_left_does_not_delay_later_frames() {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    feed(&mut a, &dgram(1, &scene(1)), MS);
    // car_b leaves: frame 2 waits for it (timeout) ...
    let s2 = scene(2);
    assert!(feed(&mut a, &dgram(2, &s2[..2]), 10 * MS).is_empty());
    let mut out = Vec::new();
    a.poll(16 * MS, &mut |f| out.push(*f));
    assert_eq!(out.len(), 1);
    // ... but frame 3 without it is complete at once.
    let s3 = scene(3);
    assert_eq!(feed(&mut a, &dgram(3, &s3[..2]), 20 * MS).len(), 1);
    // It comes back: published again, valid.
    let f = feed(&mut a, &dgram(4, &scene(4)), 30 * MS).remove(0);
    assert!(f.obstacles[1].is_valid());
    assert_eq!(a.stats().timeout_frames, 1);
}

// ---------------------------------------------------------------------------------------
// Frame-number wrap (u32 0xFFFF_FFFF -> 0), serial arithmetic and restarts.

const WRAP: u64 = 1 << 32;
/// A base far from the wrap: the reference behaviour the wrap must reproduce.
const FAR: u64 = 1_000_000;

#[test]
fn serial_diff_known_values_and_the_half_way_point() {
    assert_eq!(serial_diff(0, u32::MAX), 1);
    assert_eq!(serial_diff(u32::MAX, 0), -1);
    assert_eq!(serial_diff(2, u32::MAX - 1), 4);
    assert_eq!(serial_diff(5, 3), 2);
    assert_eq!(serial_diff(3, 5), -2);
    assert_eq!(serial_diff(7, 7), 0);
    assert_eq!(serial_diff(0x7FFF_FFFF, 0), i32::MAX);
    assert_eq!(
        serial_diff(0x8000_0000, 0),
        i32::MIN,
        "exactly 2^31 apart: behind"
    );
    assert_eq!(serial_diff(0, 0x8000_0001), i32::MAX);
}

/// Which objects of the frame a datagram carries (a frame may span datagrams).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Part {
    Whole,
    /// ego and car_a
    Head,
    /// car_b
    Tail,
}

/// The three objects at frame offset `off` from the start of a run (10 m/s along x).
fn scene_rel(off: i64) -> Vec<RawObject> {
    let x = 5.0 + off as f64 * 0.1;
    vec![
        obj("ego", x, 2.0),
        obj("car_a", 50.0 + x, 6.0),
        obj("car_b", 80.0 + x, 2.0),
    ]
}

/// The datagram of frame `base + off` (its number on the wire: the low 32 bits).
fn wire(base: u64, off: i64, part: Part) -> Vec<u8> {
    let ext = base.checked_add_signed(off).unwrap();
    let s = scene_rel(off);
    let objs = match part {
        Part::Whole => &s[..],
        Part::Head => &s[..2],
        Part::Tail => &s[2..],
    };
    dgram(ext as u32, objs)
}

/// Feeds the pattern (frame offset from `base`, part), one datagram every 2 ms with a poll
/// before each; returns every published frame and the counters.
fn run(base: u64, pattern: &[(i64, Part)]) -> (Vec<TrafficFrame>, Stats) {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    let mut out = Vec::new();
    let mut now = 0u64;
    for &(off, part) in pattern {
        now += 2 * MS;
        a.poll(now, &mut |f| out.push(*f));
        a.datagram(&wire(base, off, part), now, &mut |f| out.push(*f));
    }
    a.poll(now + 100 * MS, &mut |f| out.push(*f));
    (out, *a.stats())
}

/// Frame offset of a published frame from `base`, by its number on the wire (low 32 bits).
fn rel(f: &TrafficFrame, base: u64) -> u32 {
    (f.vicon_frame as u32).wrapping_sub(base as u32)
}

/// The pattern run at `base` (below 2^32) gives exactly what it gives at [`FAR`]: frames
/// equal field by field but for `vicon_frame`, whose wire numbers are shifted by the bases
/// and whose extended values step exactly alike (so they count on past 2^32 at the wrap);
/// counters equal but for `frame_wraps`, which is 1 when the published frames cross the
/// wrap. Returns the run at `base`.
fn same_as_far_from_the_wrap(base: u64, pattern: &[(i64, Part)]) -> (Vec<TrafficFrame>, Stats) {
    assert!(base < WRAP);
    let (want, want_st) = run(FAR, pattern);
    let (got, got_st) = run(base, pattern);
    assert_eq!(got.len(), want.len(), "frames published, base {base:#x}");
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(rel(g, base), rel(w, FAR), "base {base:#x}");
        if i > 0 {
            assert_eq!(
                g.vicon_frame - got[i - 1].vicon_frame,
                w.vicon_frame - want[i - 1].vicon_frame,
                "base {base:#x}: extended numbers step alike"
            );
        }
        let mut g2 = *g;
        g2.vicon_frame = w.vicon_frame;
        assert_eq!(&g2, w, "base {base:#x}");
    }
    let to_wrap = (WRAP - base) as u32;
    let crosses = match (got.first(), got.last()) {
        (Some(a), Some(b)) => rel(a, base) < to_wrap && rel(b, base) >= to_wrap,
        _ => false,
    };
    assert_eq!(
        (got_st.frame_wraps, want_st.frame_wraps),
        (u64::from(crosses), 0),
        "base {base:#x}"
    );
    if let Some(last) = got.last() {
        assert_eq!(
            last.vicon_frame >= WRAP,
            crosses,
            "base {base:#x}: past the wrap the extended number exceeds 2^32"
        );
    }
    let mut g = got_st;
    g.frame_wraps = 0;
    assert_eq!(g, want_st, "base {base:#x}");
    (got, got_st)
}

fn whole(offs: &[i64]) -> Vec<(i64, Part)> {
    offs.iter().map(|&o| (o, Part::Whole)).collect()
}

#[test]
fn an_in_order_stream_crosses_the_wrap_with_consecutive_frames_and_nothing_counted() {
    let offs: Vec<i64> = (0..12).collect();
    for start_before in [1u64, 2, 3, 6, 11] {
        let base = WRAP - start_before;
        let (frames, st) = same_as_far_from_the_wrap(base, &whole(&offs));
        assert_eq!(frames.len(), 12);
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f.vicon_frame, base + k as u64, "consecutive, on past 2^32");
            assert_eq!(f.seq, k as u64 + 1);
            assert!(f.ego.is_valid() && f.obstacles().iter().all(|o| o.is_valid()));
            if k > 0 {
                // Frame-number time across the wrap: the speed is right at every frame.
                assert!((f.ego.vx - 10.0).abs() < 1e-6, "k {k}: {}", f.ego.vx);
            }
        }
        assert_eq!((st.frames, st.frames_missing, st.gap_events), (12, 0, 0));
        assert_eq!((st.rejects.total(), st.restarts, st.frame_wraps), (0, 0, 1));
    }
}

#[test]
fn reordering_by_one_or_two_frames_at_the_wrap_counts_what_it_counts_elsewhere() {
    // base + 3 is frame 0 on the wire.
    let base = WRAP - 3;
    // 0xFFFF_FFFF arrives after 0: one frame missing (never seen in time), one late.
    let (frames, st) = same_as_far_from_the_wrap(base, &whole(&[0, 1, 3, 2, 4, 5]));
    let nums: Vec<u64> = frames.iter().map(|f| f.vicon_frame - base).collect();
    assert_eq!(nums, [0, 1, 3, 4, 5]);
    assert_eq!(
        (st.frames_missing, st.gap_events, st.max_gap_frames),
        (1, 1, 1)
    );
    assert_eq!(st.rejects.get(Reject::LateDatagram), 1);
    assert_eq!(st.rejects.total(), 1);
    assert_eq!(st.restarts, 0);
    // Two frames late across the wrap (0xFFFF_FFFE after frame 0 and 1).
    let (_, st) = same_as_far_from_the_wrap(base, &whole(&[0, 2, 3, 4, 1, 5]));
    assert_eq!((st.frames_missing, st.gap_events), (1, 1));
    assert_eq!(st.rejects.get(Reject::LateDatagram), 1);
    // Split frames whose parts interleave across the wrap: the late part is dropped, its
    // frame completed with car_b occluded (last state kept, never a made-up pose).
    let p = [
        (1, Part::Head),
        (1, Part::Tail),
        (2, Part::Head),
        (3, Part::Head),
        (2, Part::Tail),
        (3, Part::Tail),
        (4, Part::Tail),
        (4, Part::Head),
    ];
    // Frame 2 is completed by frame 3's first part, without car_b; frame 3 then completes
    // on its first part (car_b was not in frame 2, so it is not waited for); both tails
    // are late; frame 4 waits for its second part and is complete.
    let (frames, st) = same_as_far_from_the_wrap(base, &p);
    let nums: Vec<u64> = frames.iter().map(|f| f.vicon_frame - base).collect();
    assert_eq!(nums, [1, 2, 3, 4]);
    assert!(!frames[2].obstacles[1].is_valid());
    assert!(!frames[1].obstacles[1].is_valid() && frames[1].obstacles[1].flags & OBJ_OCCLUDED != 0);
    assert!(frames[3].ego.is_valid() && frames[3].obstacles().iter().all(|o| o.is_valid()));
    assert_eq!(
        (st.frames_missing, st.rejects.get(Reject::LateDatagram)),
        (0, 2)
    );
    assert_eq!(st.restarts, 0);
}

#[test]
fn a_missing_frame_at_the_wrap_is_one_gap_of_one_frame() {
    let base = WRAP - 3;
    for missing in [1i64, 2, 3, 4] {
        let offs: Vec<i64> = (0..8).filter(|&o| o != missing).collect();
        let (frames, st) = same_as_far_from_the_wrap(base, &whole(&offs));
        assert_eq!(frames.len(), 7);
        assert_eq!(
            (st.frames_missing, st.gap_events, st.max_gap_frames),
            (1, 1, 1)
        );
        assert_eq!((st.rejects.total(), st.restarts, st.frame_wraps), (0, 0, 1));
        // The frame after the gap: velocity from frame-number time, still 10 m/s.
        let after = frames
            .iter()
            .find(|f| f.vicon_frame == base + missing as u64 + 1)
            .unwrap();
        assert!((after.ego.vx - 10.0).abs() < 1e-6, "{}", after.ego.vx);
    }
    // Frames 0xFFFF_FFFF, 0 and 1 all lost: a gap of 3.
    let (_, st) = same_as_far_from_the_wrap(base, &whole(&[0, 1, 5, 6]));
    assert_eq!(
        (st.frames_missing, st.gap_events, st.max_gap_frames),
        (3, 1, 3)
    );
}

#[test]
fn duplicates_at_the_wrap_are_counted_as_duplicates_only() {
    let base = WRAP - 3;
    // A whole frame sent twice (complete at once, so the repeat is of a published frame).
    let (frames, st) = same_as_far_from_the_wrap(base, &whole(&[0, 1, 2, 2, 3, 3, 2, 4]));
    assert_eq!(frames.len(), 5);
    assert_eq!(st.rejects.get(Reject::LateDatagram), 3);
    assert_eq!(
        (st.rejects.total(), st.frames_missing, st.restarts),
        (3, 0, 0)
    );
    // The first part of a split frame sent twice within the frame.
    let p = [
        (2, Part::Head),
        (2, Part::Head),
        (2, Part::Tail),
        (3, Part::Head),
        (3, Part::Head),
        (3, Part::Tail),
        (3, Part::Tail),
        (4, Part::Whole),
    ];
    let (frames, st) = same_as_far_from_the_wrap(base, &p);
    assert_eq!(frames.len(), 3);
    assert!(
        frames
            .iter()
            .all(|f| f.obstacles().iter().all(|o| o.is_valid()))
    );
    assert_eq!(st.rejects.get(Reject::DuplicateDatagram), 2);
    assert_eq!(
        st.rejects.get(Reject::LateDatagram),
        1,
        "car_b of frame 3 after it completed"
    );
    assert_eq!((st.frames_missing, st.restarts), (0, 0));
}

/// Feeds whole frames `raw_numbers` (a scene moving with the datagram's index) and returns
/// the frames published.
fn feed_numbers(a: &mut Assembler, raw: &[u32], t0: u64) -> Vec<TrafficFrame> {
    let mut out = Vec::new();
    for (k, &n) in raw.iter().enumerate() {
        let now = t0 + k as u64 * 10 * MS;
        a.datagram(&dgram(n, &scene_rel(k as i64)), now, &mut |f| out.push(*f));
    }
    out
}

#[test]
fn a_real_restart_to_a_small_number_is_detected_before_and_after_the_wrap() {
    let lower: Vec<u32> = (1_000_000..1_000_030).collect();
    let upper: Vec<u32> = (3_000_000_000..3_000_000_030).collect();
    // Across the wrap, then a gap to 100 000 (extended 2^32 + 100 000).
    let wrapped: Vec<u32> = (u32::MAX - 9..=u32::MAX)
        .chain(0..10)
        .chain(100_000..100_010)
        .collect();
    // The restart comes from the lower half (frame back), from the upper half (a forward
    // jump in serial arithmetic, too far to be a gap), and from past the wrap, to a small
    // number and to one in the upper half.
    for (case, old, last_old, new_start) in [
        ("lower half", &lower, 1_000_029u64, 3u32),
        ("upper half", &upper, 3_000_000_029, 3),
        ("after a wrap", &wrapped, WRAP + 100_009, 3),
        (
            "after a wrap, to the upper half",
            &wrapped,
            WRAP + 100_009,
            3_000_000_000,
        ),
    ] {
        let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
        let before = feed_numbers(&mut a, old, 0);
        assert_eq!(before.len(), old.len(), "{case}");
        assert_eq!(before.last().unwrap().vicon_frame, last_old, "{case}");
        let st0 = *a.stats();
        assert_eq!(st0.restarts, 0, "{case}");
        let new: Vec<u32> = (0..RESTART_RUN + 5).map(|k| new_start + k).collect();
        let after = feed_numbers(&mut a, &new, 10_000 * MS);
        let st = *a.stats();
        assert_eq!(st.restarts, 1, "{case}");
        let out_of_range = st.rejects.get(Reject::FrameBack) + st.rejects.get(Reject::FrameJump);
        assert_eq!(out_of_range, RESTART_RUN as u64 - 1, "{case}");
        assert_eq!(st.rejects.total(), out_of_range, "{case}");
        // The new numbering is followed from the datagram that proved the restart on.
        let nums: Vec<u64> = after.iter().map(|f| f.vicon_frame).collect();
        let want: Vec<u64> = (RESTART_RUN - 1..RESTART_RUN + 5)
            .map(|k| u64::from(new_start + k))
            .collect();
        assert_eq!(nums, want, "{case}");
        // Tracks restarted; no gap (of billions of frames) reported for the restart.
        assert!(after[0].ego.flags & OBJ_WARMING_UP != 0, "{case}");
        assert_eq!(
            (st.frames_missing, st.gap_events, st.frame_wraps),
            (st0.frames_missing, st0.gap_events, st0.frame_wraps),
            "{case}"
        );
    }
}

#[test]
fn a_restart_within_a_day_of_frames_before_the_wrap_reads_as_a_wrap_with_a_gap() {
    // By the numbers alone, a restart to 0 from 256 frames before the wrap is a wrap with
    // 255 frames lost: that is what is counted (documented in docs/ingest.md).
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    let nums: Vec<u32> = (0..5).map(|k| u32::MAX - 255 - 4 + k).chain(0..5).collect();
    let out = feed_numbers(&mut a, &nums, 0);
    assert_eq!(out.len(), 10);
    assert_eq!(out[5].vicon_frame, WRAP);
    let st = a.stats();
    assert_eq!((st.restarts, st.frame_wraps), (0, 1));
    assert_eq!((st.frames_missing, st.gap_events), (255, 1));
}

#[test]
fn stray_frame_numbers_far_away_neither_restart_nor_disturb_the_stream() {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    let base = WRAP - 20;
    let mut published = Vec::new();
    let mut now = 0;
    for k in 0..40i64 {
        now += 10 * MS;
        let good = wire(base, k, Part::Whole);
        a.datagram(&good, now, &mut |f| published.push(*f));
        // Strays, alternately far ahead (beyond a day of frames) and far behind: never
        // consistent with each other, so never a restart run, even when many come without
        // a good datagram in between (after frame 20).
        let cur = (base + k as u64) as u32;
        let n_strays = if k == 20 { 3 * RESTART_RUN } else { 3 };
        for j in 0..n_strays {
            let stray = if (k + j as i64) % 2 == 0 {
                cur.wrapping_add(1 << 30)
            } else {
                cur.wrapping_sub(1_000_000)
            };
            a.datagram(&dgram(stray, &scene_rel(0)), now, &mut |f| {
                published.push(*f)
            });
        }
    }
    let st = a.stats();
    let nums: Vec<u64> = published.iter().map(|f| f.vicon_frame).collect();
    assert_eq!(nums, (0..40).map(|k| base + k).collect::<Vec<_>>());
    assert_eq!((st.restarts, st.frames_missing, st.frame_wraps), (0, 0, 1));
    assert_eq!(
        st.rejects.get(Reject::FrameJump) + st.rejects.get(Reject::FrameBack),
        39 * 3 + 3 * RESTART_RUN as u64
    );
    assert!(st.rejects.get(Reject::FrameJump) >= 50 && st.rejects.get(Reject::FrameBack) >= 50);
    assert!(
        published
            .iter()
            .skip(1)
            .all(|f| (f.ego.vx - 10.0).abs() < 1e-6)
    );
}

#[test]
fn a_long_but_plausible_gap_is_a_gap_and_one_beyond_the_limit_needs_a_run() {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    let rate = ViconConfig::default().rate_hz;
    let limit = (rate * MAX_GAP_S) as u32;
    // A step of exactly the limit (a day of frames lost), across the wrap: a gap.
    let start = u32::MAX - 5;
    let out = feed_numbers(&mut a, &[start, start.wrapping_add(limit)], 0);
    assert_eq!(out.len(), 2);
    assert_eq!(out[1].vicon_frame, u64::from(start) + u64::from(limit));
    assert_eq!(
        (a.stats().frames_missing, a.stats().frame_wraps),
        (u64::from(limit) - 1, 1)
    );
    assert_eq!(a.stats().rejects.total(), 0);
    // One frame further than the limit: out of range until RESTART_RUN of them agree.
    let cur = start.wrapping_add(limit);
    let far = cur.wrapping_add(limit + 1);
    let nums: Vec<u32> = (0..RESTART_RUN).map(|k| far.wrapping_add(k)).collect();
    let out = feed_numbers(&mut a, &nums, 1_000 * MS);
    assert_eq!(
        a.stats().rejects.get(Reject::FrameJump),
        RESTART_RUN as u64 - 1
    );
    assert_eq!((out.len(), a.stats().restarts), (1, 1));
    assert_eq!(
        out[0].vicon_frame,
        u64::from(far.wrapping_add(RESTART_RUN - 1))
    );
}

/// An in-order, possibly split, perturbation-free stream (offset, part).
fn in_order(n: usize, split: &[bool]) -> Vec<(i64, Part)> {
    let mut p = Vec::new();
    for k in 0..n {
        if split.get(k).copied().unwrap_or(false) {
            p.push((k as i64, Part::Head));
            p.push((k as i64, Part::Tail));
        } else {
            p.push((k as i64, Part::Whole));
        }
    }
    p
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// In-order streams starting at random u32 numbers near (or anywhere before) the wrap:
    /// consecutive frames, extended numbers, nothing counted but the wrap.
    #[test]
    fn in_order_streams_near_the_wrap_are_consecutive_and_clean(
        before in prop_oneof![0u32..400, any::<u32>()],
        n in 1usize..300,
        split in proptest::collection::vec(any::<bool>(), 0..300),
    ) {
        let start = u32::MAX - before;
        let base = u64::from(start);
        let (frames, st) = run(base, &in_order(n, &split));
        prop_assert_eq!(frames.len(), n);
        for (k, f) in frames.iter().enumerate() {
            prop_assert_eq!(f.vicon_frame, base + k as u64);
            prop_assert_eq!(f.seq, k as u64 + 1);
            prop_assert!(f.ego.is_valid() && f.obstacles().iter().all(|o| o.is_valid()));
            if k > 0 {
                prop_assert!((f.ego.vx - 10.0).abs() < 1e-6, "k {} vx {}", k, f.ego.vx);
            }
        }
        prop_assert_eq!((st.frames_missing, st.gap_events, st.restarts), (0, 0, 0));
        prop_assert_eq!(st.rejects.total(), 0);
        prop_assert_eq!(st.frame_wraps, u64::from(base + n as u64 > WRAP));
    }

    /// Drops, duplicates and reorderings by up to two positions, placed anywhere relative
    /// to the wrap: exactly what the same stream gives far from the wrap.
    #[test]
    fn perturbed_streams_across_the_wrap_match_the_same_streams_far_from_it(
        n in 2usize..80,
        split in proptest::collection::vec(any::<bool>(), 0..80),
        ops in proptest::collection::vec((0u8..6, any::<proptest::sample::Index>()), 0..12),
        wrap_at in any::<proptest::sample::Index>(),
    ) {
        let mut p = in_order(n, &split);
        for (op, at) in ops {
            let i = at.index(p.len());
            match op {
                0 if p.len() > 1 => { p.remove(i); }
                1 => { let d = p[i]; p.insert(i, d); }
                2 if i + 1 < p.len() => p.swap(i, i + 1),
                3 if i + 2 < p.len() => { let d = p.remove(i); p.insert(i + 2, d); }
                _ => {}
            }
        }
        // The wrap falls before any datagram of the pattern, or just before frame k.
        let k = wrap_at.index(n + 1) as u64 + 1;
        same_as_far_from_the_wrap(WRAP - k, &p);
    }
}
