use super::*;
use crate::datagram::{Encoder, name_str};
use corra_config::{ObstacleName, ViconConfig};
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
    feed(&mut a, &d1, 10 * MS);
    feed(&mut a, &dgram(2, &scene(2)), 20 * MS);
    // Frames 3 and 4 lost.
    let f = feed(&mut a, &dgram(5, &scene(5)), 50 * MS).remove(0);
    assert_eq!(f.seq, 3, "seq counts published frames");
    assert_eq!(f.vicon_frame, 5);
    // The velocity uses frame-number time across the gap: still 10 m/s.
    assert!((f.ego.vx - 10.0).abs() < 1e-6, "{}", f.ego.vx);
    assert_eq!(a.stats().frames_missing, 2);
    assert_eq!(a.stats().gap_events, 1);
    assert_eq!(a.stats().max_gap_frames, 2);
    // A late (reordered) datagram of frame 4 and a repeat of frame 1: dropped, counted.
    assert!(feed(&mut a, &dgram(4, &scene(4)), 55 * MS).is_empty());
    assert!(feed(&mut a, &d1, 55 * MS).is_empty());
    assert_eq!(a.stats().rejects.get(Reject::LateDatagram), 2);
    // The same datagram twice within one (partial) frame.
    let s6 = scene(6);
    let part = dgram(6, &s6[..1]);
    feed(&mut a, &part, 60 * MS);
    feed(&mut a, &part, 60 * MS);
    assert_eq!(a.stats().rejects.get(Reject::DuplicateDatagram), 1);
    assert_eq!(a.stats().rejects.get(Reject::DuplicateName), 0);
    let f = feed(&mut a, &dgram(6, &s6[1..]), 61 * MS).remove(0);
    assert!(f.ego.is_valid() && f.obstacles().iter().all(|o| o.is_valid()));
    assert_eq!(a.stats().frames, 4);
}

#[test]
fn frame_numbers_jumping_back_are_rejected_until_a_restart_is_clear() {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    for f in 1000..1010 {
        feed(&mut a, &dgram(f, &scene(f)), f as u64 * 10 * MS);
    }
    let mut published = 0;
    for k in 0..RESTART_RUN {
        published += feed(
            &mut a,
            &dgram(10 + k, &scene(10 + k)),
            (20_000 + 10 * k as u64) * MS,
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

/// Auto-id mode (no configured obstacles) with pattern `pattern` on a 3-lane road of 4 m
/// (candidates must have y in [-2, 14] m).
fn auto(pattern: &str) -> Assembler {
    let mut c = cfg(&[]);
    c.obstacle_pattern = pattern.to_string();
    Assembler::new(&c, 1).with_road(-2.0, 14.0)
}

/// Feeds frame `f` (one datagram, at f * 10 ms) and completes it by the timeout; returns
/// the published frame.
fn frame_of(a: &mut Assembler, f: u32, objs: &[RawObject]) -> TrafficFrame {
    let now = f as u64 * 10 * MS;
    let mut out = feed(a, &dgram(f, objs), now);
    a.poll(now + 6 * MS, &mut |fr| out.push(*fr));
    assert_eq!(out.len(), 1, "frame {f}");
    out.remove(0)
}

/// `name` at frame `f`: x0 + 0.1 m per frame (10 m/s), lane centre y.
fn mover(name: &str, f: u32, x0: f64, y: f64) -> RawObject {
    obj(name, x0 + 0.1 * f as f64, y)
}

fn ids(f: &TrafficFrame) -> Vec<u32> {
    f.obstacles().iter().map(|o| o.id).collect()
}

#[test]
fn without_a_configured_list_plausible_objects_get_ids_after_confirm_frames() {
    let mut a = auto("*");
    let confirm = ViconConfig::default().confirm_frames;
    assert_eq!(confirm, 3);
    let scene = |f: u32, with_beta: bool| {
        let mut v = vec![
            mover("ego", f, 0.0, 2.0),
            mover("zeta", f, 10.0, 2.0),
            mover("alpha", f, 20.0, 6.0),
            // Off the road (a wand on a table), too fast (jumps 5 m a frame), and one
            // seen only every other frame: never obstacles.
            obj("wand", 5.0, 40.0),
            obj("blur", 5.0 * f as f64, 10.0),
        ];
        if f.is_multiple_of(2) {
            v.push(mover("flicker", f, 30.0, 10.0));
        }
        if with_beta {
            v.push(mover("beta", f, 40.0, 10.0));
        }
        v
    };
    for f in 1..confirm {
        let fr = frame_of(&mut a, f, &scene(f, false));
        assert_eq!(fr.n_obstacles, 0, "frame {f}: not confirmed yet");
        assert!(fr.ego.is_valid() || f == 1);
    }
    let fr = frame_of(&mut a, confirm, &scene(confirm, false));
    assert_eq!(ids(&fr), vec![1, 2], "promoted in datagram order");
    assert!((fr.obstacles[0].x - (10.0 + 0.1 * confirm as f64)).abs() < 1e-9);
    // beta appears: the next id after its own confirm frames; the others keep theirs.
    for f in confirm + 1..confirm + 1 + confirm {
        let fr = frame_of(&mut a, f, &scene(f, true));
        let want = if f == 2 * confirm {
            vec![1, 2, 3]
        } else {
            vec![1, 2]
        };
        assert_eq!(ids(&fr), want, "frame {f}");
    }
    // Nothing else ever got an id, and the strays were counted.
    for f in 2 * confirm + 1..30 {
        assert_eq!(ids(&frame_of(&mut a, f, &scene(f, true))), vec![1, 2, 3]);
    }
    assert!(a.stats().unknown_objects >= 3 * 20);
    assert_eq!(a.stats().evictions, 0);
}

#[test]
fn fifteen_stray_objects_then_five_cars_all_five_published() {
    let cars = |f: u32| -> Vec<RawObject> {
        (0..5)
            .map(|i| {
                mover(
                    &format!("car_{i}"),
                    f,
                    20.0 + 15.0 * i as f64,
                    2.0 + 4.0 * (i % 3) as f64,
                )
            })
            .collect()
    };
    let strays = |f: u32| -> Vec<RawObject> {
        (0..15)
            .map(|i| {
                mover(
                    &format!("stray_{i}"),
                    f,
                    3.0 * i as f64,
                    2.0 + 4.0 * (i % 3) as f64,
                )
            })
            .collect()
    };
    // (a) Default pattern: 15 strays in one frame (on the road), then the 5 cars.
    let mut a = auto("*");
    let mut first = vec![mover("ego", 1, 0.0, 2.0)];
    first.extend(strays(1));
    assert_eq!(frame_of(&mut a, 1, &first).n_obstacles, 0);
    let mut last = TrafficFrame::default();
    for f in 2..10 {
        let mut v = vec![mover("ego", f, 0.0, 2.0)];
        v.extend(cars(f));
        last = frame_of(&mut a, f, &v);
    }
    assert_eq!(ids(&last), vec![1, 2, 3, 4, 5]);
    assert!(last.obstacles().iter().all(|o| o.is_valid()));
    // (b) Pattern "car_*": the strays stay in every frame, moving like cars, and never
    // take an id; all five cars do.
    let mut a = auto("car_*");
    for f in 1..10 {
        let mut v = vec![mover("ego", f, 0.0, 2.0)];
        v.extend(strays(f));
        if f >= 2 {
            v.extend(cars(f));
        }
        last = frame_of(&mut a, f, &v);
    }
    assert_eq!(ids(&last), vec![1, 2, 3, 4, 5]);
    assert!(a.stats().unknown_objects >= 15 * 9);
    // (c) Configured obstacles: strays first in the datagram never crowd out a car,
    // even beyond the per-frame capacity.
    let named: Vec<(String, u32)> = (0..5).map(|i| (format!("car_{i}"), i + 1)).collect();
    let refs: Vec<(&str, u32)> = named.iter().map(|(n, i)| (n.as_str(), *i)).collect();
    let mut a = Assembler::new(&cfg(&refs), 1);
    let many: Vec<RawObject> = (0..40)
        .map(|i| mover(&format!("prop_{i}"), 1, i as f64, 1.0))
        .collect();
    let mut v = vec![mover("ego", 1, 0.0, 2.0)];
    v.extend(many);
    v.extend(cars(1));
    let mut buf = vec![0u8; 8192];
    let mut e = Encoder::new(&mut buf, 1).unwrap();
    for o in &v {
        assert!(e.push_object(o));
    }
    let fr = feed(&mut a, e.finish(), 10 * MS).remove(0);
    assert_eq!(ids(&fr), vec![1, 2, 3, 4, 5]);
    assert_eq!(a.stats().rejects.get(Reject::TooManyObjects), 0);
    assert_eq!(a.stats().unknown_objects, 40);
}

#[test]
fn a_full_id_table_gives_up_ids_of_obstacles_unmeasured_for_evict_after() {
    let mut a = auto("*");
    let evict_frames = (ViconConfig::default().evict_after_s * 100.0) as u32;
    let squatters = |f: u32| -> Vec<RawObject> {
        (0..MAX_OBSTACLES)
            .map(|i| mover(&format!("s{i}"), f, 2.0 * i as f64, 2.0))
            .collect()
    };
    let mut f = 1;
    while f <= 5 {
        let mut v = vec![mover("ego", f, 0.0, 2.0)];
        v.extend(squatters(f));
        frame_of(&mut a, f, &v);
        f += 1;
    }
    assert_eq!(a.last_frame().n_obstacles as usize, MAX_OBSTACLES);
    // The squatters leave; a real car comes. It waits while the table is full of
    // obstacles measured recently, then takes the id of one unmeasured for evict_after_s.
    let gone_at = f;
    let mut got_id_at = None;
    while f < gone_at + evict_frames + 10 {
        let fr = frame_of(
            &mut a,
            f,
            &[mover("ego", f, 0.0, 2.0), mover("car", f, 50.0, 6.0)],
        );
        let car = fr.obstacles().iter().find(|o| o.is_valid());
        if let Some(c) = car {
            got_id_at.get_or_insert((f, c.id));
        }
        f += 1;
    }
    let (at, id) = got_id_at.expect("the car never got an id");
    assert_eq!(id, MAX_OBSTACLES as u32 + 1, "a new id, never a squatter's");
    assert!(
        at >= gone_at + evict_frames - 1 && at <= gone_at + evict_frames + 1,
        "at {at}"
    );
    assert_eq!(a.stats().evictions, 1);
    assert_eq!(a.last_frame().n_obstacles as usize, MAX_OBSTACLES);
}

#[test]
fn glob_patterns_match_the_whole_name() {
    let m = |p: &str, n: &str| glob_match(&name_from_str(p), &name_from_str(n));
    assert!(m("*", "anything") && m("*", ""));
    assert!(m("car_*", "car_1") && m("car_*", "car_") && !m("car_*", "xcar_1"));
    assert!(m("car_?", "car_1") && !m("car_?", "car_12"));
    assert!(m("*_car", "red_car") && !m("*_car", "red_cart"));
    assert!(m("a*b*c", "aXbYc") && m("a*b*c", "abc") && !m("a*b*c", "aXbY"));
    assert!(m("ego", "ego") && !m("ego", "ego2") && !m("ego2", "ego"));
    assert!(m("**x", "x") && m("?*", "a") && !m("?*", ""));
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

/// Feeds the pattern (frame offset from `base`, part) with a poll before each datagram;
/// returns every published frame and the counters. A datagram arrives at its frame's
/// Tracker time (10 ms per frame offset), or 1 ms after the one before when that is later
/// (the second part of a split frame, a repeat, a reordered datagram).
fn run(base: u64, pattern: &[(i64, Part)]) -> (Vec<TrafficFrame>, Stats) {
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    let mut out = Vec::new();
    let mut now = 0u64;
    for &(off, part) in pattern {
        let tracker_time = 10 * MS * (off.max(0) as u64 + 1);
        now = tracker_time.max(now + MS);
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
/// the frames published. Each arrives at `t0` plus its frame offset from the first number
/// (serial arithmetic) times the 10 ms period, as a Tracker's numbers follow its clock.
fn feed_numbers(a: &mut Assembler, raw: &[u32], t0: u64) -> Vec<TrafficFrame> {
    let mut out = Vec::new();
    let first = raw.first().copied().unwrap_or(0);
    for (k, &n) in raw.iter().enumerate() {
        let now = t0 + u64::from(n.wrapping_sub(first)) * 10 * MS;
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
        let after = feed_numbers(&mut a, &new, 2_000_000 * MS);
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
    let day_ns = (MAX_GAP_S * 1e9) as u64;
    let out = feed_numbers(&mut a, &nums, day_ns + 1_000 * MS);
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

/// Junk an attacker on an allowed address can send without knowing the objects' names:
/// header-only datagrams, datagrams of strays only, random bytes, and replays of genuine
/// datagrams already sent, at frame numbers anywhere (far ahead, just ahead, behind).
#[derive(Debug, Clone)]
enum Junk {
    HeaderOnly(i64),
    Strays(i64, u8),
    Bytes(Vec<u8>),
    Replay(proptest::sample::Index),
}

fn junk_strategy() -> impl Strategy<Value = Junk> {
    let offset = prop_oneof![
        1i64..60,
        -60i64..0,
        Just(50),
        Just(1000),
        Just(8_000_000),
        any::<i32>()
            .prop_filter("not the frame itself", |v| *v != 0)
            .prop_map(i64::from),
    ];
    prop_oneof![
        offset.clone().prop_map(Junk::HeaderOnly),
        (offset, 1u8..16).prop_map(|(o, n)| Junk::Strays(o, n)),
        proptest::collection::vec(any::<u8>(), 0..200).prop_map(Junk::Bytes),
        any::<proptest::sample::Index>().prop_map(Junk::Replay),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// A genuine 100 Hz stream (whole or split frames) with junk interleaved anywhere
    /// between its datagrams: every genuine frame is published, in order, with the
    /// genuine poses; nothing restarts; every junk datagram is counted as rejected.
    #[test]
    fn genuine_frames_of_an_interleaved_stream_are_all_published_in_order(
        start in any::<u32>(),
        n in 5usize..120,
        split in proptest::collection::vec(any::<bool>(), 0..120),
        junk in proptest::collection::vec((any::<proptest::sample::Index>(), junk_strategy()), 0..200),
    ) {
        let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
        // The genuine datagrams, each with its arrival time (frame k at 10 ms k, a split
        // frame's tail 1 ms after its head).
        let mut genuine: Vec<(u64, Vec<u8>, u32)> = Vec::new();
        for k in 0..n {
            let f = start.wrapping_add(k as u32);
            let t = 10 * MS * (k as u64 + 1);
            let s = scene_rel(k as i64);
            if split.get(k).copied().unwrap_or(false) {
                genuine.push((t, dgram(f, &s[..2]), f));
                genuine.push((t + MS, dgram(f, &s[2..]), f));
            } else {
                genuine.push((t, dgram(f, &s), f));
            }
        }
        // Junk goes after genuine datagram i, in the 8 ms before the next frame.
        let mut after: Vec<Vec<Junk>> = vec![Vec::new(); genuine.len()];
        for (at, j) in junk {
            after[at.index(genuine.len())].push(j);
        }
        let mut out = Vec::new();
        let mut n_junk = 0u64;
        for (i, (t, bytes, f)) in genuine.iter().enumerate() {
            a.poll(*t, &mut |fr| out.push(*fr));
            a.datagram(bytes, *t, &mut |fr| out.push(*fr));
            // Junk arrives before the next genuine datagram (within a split frame's 1 ms).
            let window = genuine.get(i + 1).map_or(8 * MS, |g| g.0 - t - 2).min(8 * MS);
            for (j, junk) in after[i].iter().enumerate() {
                let now = t + 1 + (j as u64 * window) / (after[i].len() as u64 + 1);
                let number = |off: i64| (i64::from(*f) + off) as u32;
                let d = match junk {
                    Junk::HeaderOnly(off) => dgram(number(*off), &[]),
                    Junk::Strays(off, k) => {
                        let strays: Vec<RawObject> = (0..*k)
                            .map(|s| obj(&format!("stray_{s}"), s as f64, 2.0))
                            .collect();
                        dgram(number(*off), &strays)
                    }
                    Junk::Bytes(b) => b.clone(),
                    Junk::Replay(idx) => genuine[idx.index(i + 1)].1.clone(),
                };
                n_junk += 1;
                a.poll(now, &mut |fr| out.push(*fr));
                a.datagram(&d, now, &mut |fr| out.push(*fr));
            }
        }
        a.poll(u64::MAX, &mut |fr| out.push(*fr));
        let st = a.stats();
        let got: Vec<u32> = out.iter().map(|fr| fr.vicon_frame as u32).collect();
        let want: Vec<u32> = (0..n).map(|k| start.wrapping_add(k as u32)).collect();
        prop_assert_eq!(got, want);
        for (k, fr) in out.iter().enumerate() {
            let s = scene_rel(k as i64);
            prop_assert!(fr.ego.is_valid(), "frame {} ego not valid", k);
            prop_assert!((fr.ego.x - s[0].translation_mm[0] * 1e-3).abs() < 1e-9);
            prop_assert_eq!(fr.n_obstacles, 2);
            for (o, raw) in fr.obstacles().iter().zip(&s[1..]) {
                prop_assert!(o.is_valid(), "frame {} obstacle {} not valid", k, o.id);
                prop_assert!((o.x - raw.translation_mm[0] * 1e-3).abs() < 1e-9);
            }
        }
        prop_assert_eq!(st.restarts, 0);
        prop_assert_eq!(st.frames_missing, 0);
        prop_assert_eq!(st.datagrams, genuine.len() as u64 + n_junk);
        prop_assert_eq!(st.rejects.total(), n_junk);
    }
}

#[test]
fn one_datagram_ahead_of_the_stream_cannot_take_the_frame_counter() {
    // +50 and +8 000 000 frames, header only or strays only: rejected at once; the live
    // stream goes on without losing a frame.
    for (ahead, with_strays) in [(50u32, false), (50, true), (8_000_000, false), (1, false)] {
        let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
        let mut out = Vec::new();
        for k in 0..40u32 {
            let now = u64::from(k) * 10 * MS;
            let f = 7000 + k;
            a.datagram(&dgram(f, &scene_rel(i64::from(k))), now, &mut |fr| {
                out.push(*fr)
            });
            if k == 10 {
                let objs = if with_strays {
                    vec![obj("stray", 1.0, 1.0)]
                } else {
                    vec![]
                };
                a.datagram(&dgram(f + ahead, &objs), now + MS, &mut |fr| out.push(*fr));
            }
            a.poll(now + 2 * MS, &mut |fr| out.push(*fr));
        }
        let nums: Vec<u64> = out.iter().map(|f| f.vicon_frame).collect();
        assert_eq!(nums, (7000..7040).collect::<Vec<u64>>(), "ahead {ahead}");
        assert_eq!(a.stats().rejects.get(Reject::Unanchored), 1);
        assert_eq!(a.stats().unknown_objects, u64::from(with_strays));
        assert_eq!(a.stats().restarts, 0);
    }
}

#[test]
fn a_named_datagram_far_ahead_needs_a_confirming_run_and_the_live_stream_breaks_it() {
    // A datagram with the known names 50 frames ahead (a forger, or a burst after a
    // stall): not followed while the live stream goes on; followed as a gap when a
    // stream continues from there alone for RESTART_RUN datagrams.
    let mut a = Assembler::new(&cfg(&[("car_a", 1), ("car_b", 2)]), 1);
    let mut out = Vec::new();
    let mut now = 0;
    for k in 0..20u32 {
        now = u64::from(k) * 10 * MS;
        a.datagram(&dgram(100 + k, &scene_rel(i64::from(k))), now, &mut |f| {
            out.push(*f)
        });
        // Three forged datagrams counting up from +50, between two live ones.
        for j in 0..3 {
            let forged = dgram(150 + k + j, &scene_rel(i64::from(k)));
            a.datagram(&forged, now + MS + u64::from(j) * MS, &mut |f| out.push(*f));
        }
    }
    assert_eq!(out.len(), 20);
    assert_eq!(out.last().map(|f| f.vicon_frame), Some(119));
    assert_eq!(a.stats().rejects.get(Reject::FrameJump), 60);
    // The live stream jumps by 200 frames in 10 ms (no time for them to pass): a gap,
    // confirmed by the RESTART_RUN-th datagram spanning 1.5 periods; tracks kept.
    for j in 0..5u32 {
        let t = now + u64::from(j + 1) * 10 * MS;
        a.datagram(
            &dgram(320 + j, &scene_rel(i64::from(220 + j))),
            t,
            &mut |f| out.push(*f),
        );
    }
    let nums: Vec<u64> = out.iter().skip(20).map(|f| f.vicon_frame).collect();
    assert_eq!(nums, vec![322, 323, 324]);
    assert_eq!((a.stats().restarts, a.stats().jumps_followed), (0, 1));
    let last = out.last().map(|f| f.ego.vx).unwrap_or(0.0);
    assert!((last - 10.0).abs() < 1e-6, "velocity across the gap {last}");
    // After a real silence the same jump is timely: accepted at once.
    let t = now + 5_000 * MS;
    let f = feed(&mut a, &dgram(324 + 450, &scene_rel(674)), t);
    assert_eq!(f.len(), 1);
}
