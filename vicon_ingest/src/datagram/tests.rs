use super::*;
use proptest::prelude::*;

/// f64 1000.5, -2000.25, 30.0, 0.0, 1.5 as little-endian bytes, written out by hand from
/// their IEEE 754 encodings (0x408F44.., 0xC09F41.., 0x403E.., 0, 0x3FF8..).
const F_1000_5: [u8; 8] = [0, 0, 0, 0, 0, 0x44, 0x8f, 0x40];
const F_M2000_25: [u8; 8] = [0, 0, 0, 0, 0, 0x41, 0x9f, 0xc0];
const F_30: [u8; 8] = [0, 0, 0, 0, 0, 0, 0x3e, 0x40];
const F_0: [u8; 8] = [0; 8];
const F_1_5: [u8; 8] = [0, 0, 0, 0, 0, 0, 0xf8, 0x3f];

fn name_bytes(s: &[u8]) -> [u8; 24] {
    let mut n = [0u8; 24];
    n[..s.len()].copy_from_slice(s);
    n
}

/// An object item built byte by byte from the documented layout.
fn object_item(name: &[u8], vals: [[u8; 8]; 6]) -> Vec<u8> {
    let mut v = vec![0x00, 0x48, 0x00]; // id 0, size 72 LE
    v.extend_from_slice(&name_bytes(name));
    for f in vals {
        v.extend_from_slice(&f);
    }
    v
}

fn golden() -> Vec<u8> {
    // frame 0x01020304 (LE), 3 items: object "ego", unknown id 7 of 5 bytes, object "car 1".
    let mut d = vec![0x04, 0x03, 0x02, 0x01, 0x03];
    d.extend(object_item(
        b"ego",
        [F_1000_5, F_M2000_25, F_30, F_0, F_0, F_1_5],
    ));
    d.extend_from_slice(&[0x07, 0x05, 0x00, 0xde, 0xad, 0xbe, 0xef, 0x00]);
    d.extend(object_item(
        b"car 1",
        [F_M2000_25, F_1000_5, F_0, F_1_5, F_0, F_30],
    ));
    d
}

fn objects(buf: &[u8]) -> Vec<Item> {
    Datagram::parse(buf).unwrap().items().collect()
}

#[test]
fn hand_written_float_bytes_are_the_ieee_encodings() {
    // Independent check of the constants the golden datagram is built from.
    assert_eq!(F_1000_5, 1000.5f64.to_le_bytes());
    assert_eq!(F_M2000_25, (-2000.25f64).to_le_bytes());
    assert_eq!(F_30, 30.0f64.to_le_bytes());
    assert_eq!(F_1_5, 1.5f64.to_le_bytes());
}

#[test]
fn golden_datagram_parses_by_layout() {
    let d = golden();
    assert_eq!(d.len(), 5 + 75 + 8 + 75);
    let dg = Datagram::parse(&d).unwrap();
    assert_eq!(dg.frame, 0x0102_0304);
    assert_eq!(dg.n_items, 3);
    let items: Vec<Item> = dg.items().collect();
    assert_eq!(
        items,
        vec![
            Item::Object(RawObject {
                name: name_bytes(b"ego"),
                translation_mm: [1000.5, -2000.25, 30.0],
                rotation_rad: [0.0, 0.0, 1.5],
            }),
            Item::Unknown { id: 7, size: 5 },
            // The name is read from this item, not from a fixed offset.
            Item::Object(RawObject {
                name: name_bytes(b"car 1"),
                translation_mm: [-2000.25, 1000.5, 0.0],
                rotation_rad: [1.5, 0.0, 30.0],
            }),
        ]
    );
}

#[test]
fn object_with_larger_size_is_read_and_stepped_over_by_its_size() {
    let mut d = vec![9, 0, 0, 0, 2];
    let mut item = object_item(b"a", [F_1_5; 6]);
    item[1] = 80; // 72 + 8 extra bytes
    item.extend_from_slice(&[0xff; 8]);
    d.extend(item);
    d.extend(object_item(b"b", [F_30; 6]));
    let items = objects(&d);
    assert_eq!(items.len(), 2);
    match (&items[0], &items[1]) {
        (Item::Object(a), Item::Object(b)) => {
            assert_eq!(name_str(&a.name), "a");
            assert_eq!(a.translation_mm, [1.5; 3]);
            assert_eq!(name_str(&b.name), "b");
            assert_eq!(b.rotation_rad, [30.0; 3]);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn trailing_padding_is_ignored_and_zero_items_is_valid() {
    let mut d = golden();
    d.extend_from_slice(&[0; 40]);
    assert_eq!(objects(&d).len(), 3);
    let empty = [1, 0, 0, 0, 0];
    let dg = Datagram::parse(&empty).unwrap();
    assert_eq!((dg.frame, dg.items().count()), (1, 0));
}

#[test]
fn truncation_and_overrun_are_told_apart() {
    assert_eq!(Datagram::parse(&[]).err(), Some(Reject::Truncated));
    assert_eq!(
        Datagram::parse(&[1, 2, 3, 4]).err(),
        Some(Reject::Truncated)
    );
    // Announces one item but has no item header.
    assert_eq!(
        Datagram::parse(&[1, 0, 0, 0, 1, 0]).err(),
        Some(Reject::Truncated)
    );
    // Item header says 72 bytes, 10 present.
    let mut d = vec![1, 0, 0, 0, 1, 0, 72, 0];
    d.extend_from_slice(&[b'x'; 10]);
    assert_eq!(Datagram::parse(&d).err(), Some(Reject::ItemOverrun));
    // A size that would overflow a naive offset computation.
    let d = [1, 0, 0, 0, 1, 0, 0xff, 0xff, 1, 2];
    assert_eq!(Datagram::parse(&d).err(), Some(Reject::ItemOverrun));
    // Every strict prefix of a valid datagram is refused.
    let g = golden();
    for cut in 0..g.len() {
        let e = Datagram::parse(&g[..cut]).err();
        assert!(
            matches!(e, Some(Reject::Truncated | Reject::ItemOverrun)),
            "cut {cut}: {e:?}"
        );
    }
}

#[test]
fn bad_values_and_names_reject_only_their_item() {
    let nan = f64::NAN.to_le_bytes();
    let inf = f64::INFINITY.to_le_bytes();
    let ninf = f64::NEG_INFINITY.to_le_bytes();
    let mut d = vec![5, 0, 0, 0, 8];
    d.extend(object_item(b"n", [F_0, nan, F_0, F_0, F_0, F_0]));
    d.extend(object_item(b"i", [F_0, F_0, F_0, F_0, F_0, inf]));
    d.extend(object_item(b"m", [ninf, F_0, F_0, F_0, F_0, F_0]));
    d.extend(object_item(b"", [F_0; 6]));
    d.extend(object_item(&[0xff, 0xfe, b'a'], [F_0; 6]));
    d.extend(object_item(b"tab\there", [F_0; 6]));
    d.extend(object_item("caf\u{e9}".as_bytes(), [F_0; 6]));
    d.extend(object_item(b"good", [F_1_5; 6]));
    let items = objects(&d);
    assert_eq!(
        items[..7],
        [
            Item::Rejected(Reject::NonFinite),
            Item::Rejected(Reject::NonFinite),
            Item::Rejected(Reject::NonFinite),
            Item::Rejected(Reject::EmptyName),
            Item::Rejected(Reject::NonUtf8Name),
            Item::Rejected(Reject::NonPrintableName),
            Item::Rejected(Reject::NonPrintableName),
        ]
    );
    assert!(matches!(items[7], Item::Object(o) if name_str(&o.name) == "good"));
}

#[test]
fn short_object_items_are_rejected_and_stepped_over() {
    let mut d = vec![5, 0, 0, 0, 2, 0, 10, 0];
    d.extend_from_slice(&[b'q'; 10]);
    d.extend(object_item(b"after", [F_1_5; 6]));
    let items = objects(&d);
    assert_eq!(items[0], Item::Rejected(Reject::ObjectTooShort));
    assert!(matches!(items[1], Item::Object(o) if name_str(&o.name) == "after"));
}

#[test]
fn garbage_after_the_name_nul_is_normalised() {
    let mut raw = [0u8; 24];
    raw[..3].copy_from_slice(b"abc");
    raw[10] = 0xff;
    assert_eq!(check_name(&raw), Ok(name_from_str("abc")));
    // A full 24-byte name without NUL is valid.
    assert_eq!(check_name(&[b'z'; 24]), Ok([b'z'; 24]));
}

#[test]
fn encoder_round_trips_and_respects_the_size_limit() {
    let mut buf = [0u8; 1024];
    let mut enc = Encoder::new(&mut buf, 77).unwrap();
    let mut sent = Vec::new();
    for i in 0..20 {
        let o = RawObject {
            name: name_from_str(&format!("obj_{i}")),
            translation_mm: [i as f64 * 1000.25, -(i as f64), 0.5],
            rotation_rad: [0.0, 0.1, -3.0 + i as f64 * 0.3],
        };
        if !enc.push_object(&o) {
            break;
        }
        sent.push(o);
    }
    // (1024 - 5) / 75 = 13 objects fit in a 1024-byte datagram.
    assert_eq!(sent.len(), 13);
    assert_eq!(enc.len(), 5 + 13 * 75);
    let bytes = enc.finish().to_vec();
    let dg = Datagram::parse(&bytes).unwrap();
    assert_eq!(dg.frame, 77);
    let got: Vec<Item> = dg.items().collect();
    let want: Vec<Item> = sent.into_iter().map(Item::Object).collect();
    assert_eq!(got, want);
    // Byte-level: the encoder writes the documented layout.
    assert_eq!(&bytes[..5], &[77, 0, 0, 0, 13]);
    assert_eq!(&bytes[5..8], &[0, 72, 0]);
    assert_eq!(&bytes[8..13], b"obj_0");
    assert_eq!(
        &bytes[5 + 75 + 3 + 27 - 3..5 + 75 + 3 + 27 + 8 - 3],
        &1000.25f64.to_le_bytes()
    );
    // The encoder writes unknown items too, and the parser steps over them.
    let mut buf2 = [0u8; 64];
    let mut enc = Encoder::new(&mut buf2, 1).unwrap();
    assert!(enc.push_item(3, &[1, 2, 3]));
    assert!(!enc.push_item(3, &[0; 100]));
    let b = enc.finish();
    assert_eq!(b, &[1, 0, 0, 0, 1, 3, 3, 0, 1, 2, 3]);
    assert!(Encoder::new(&mut [0u8; 4], 1).is_none());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..1200)) {
        if let Ok(dg) = Datagram::parse(&bytes) {
            let n = dg.items().count();
            prop_assert_eq!(n, dg.n_items as usize);
            for item in dg.items() {
                if let Item::Object(o) = item {
                    prop_assert!(o.translation_mm.iter().chain(o.rotation_rad.iter()).all(|v| v.is_finite()));
                    prop_assert!(!name_str(&o.name).is_empty());
                }
            }
        }
    }

    #[test]
    fn plausible_headers_with_random_items_never_panic(
        frame in any::<u32>(),
        items in proptest::collection::vec((any::<u8>(), 0u16..200, proptest::collection::vec(any::<u8>(), 0..200)), 0..12),
        declared_extra in 0u8..3,
        cut in any::<proptest::sample::Index>(),
    ) {
        let mut d = frame.to_le_bytes().to_vec();
        d.push(items.len() as u8 + declared_extra);
        for (id, size, body) in &items {
            d.push(*id);
            d.extend_from_slice(&size.to_le_bytes());
            d.extend_from_slice(body);
        }
        let n = cut.index(d.len() + 1);
        let _ = Datagram::parse(&d[..n]).map(|dg| dg.items().count());
        let _ = Datagram::parse(&d).map(|dg| dg.items().count());
    }
}
