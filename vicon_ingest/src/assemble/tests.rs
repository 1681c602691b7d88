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
