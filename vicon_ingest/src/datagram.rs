//! The Vicon Tracker "UDP Object Stream" datagram: parser and encoder.
//!
//! Layout (little-endian, see `docs/ingest.md`):
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 4 | u32 frame number |
//! | 4 | 1 | u8 item count |
//! | 5.. | | items: u8 id, u16 data size, then `size` bytes of data |
//!
//! An object item (id 0) has 72 data bytes: a 24-byte NUL-padded name, translation x, y, z
//! (f64, mm) and rotation x, y, z (f64, rad, Euler XYZ with R = Rx Ry Rz). Items are walked
//! by their declared size, so unknown item ids are stepped over. Nothing here allocates or
//! panics, whatever the bytes.

/// Bytes of an object name.
pub const NAME_LEN: usize = 24;
/// Bytes of the datagram header (frame number + item count).
pub const HEADER_LEN: usize = 5;
/// Bytes of an item header (id + data size).
pub const ITEM_HEADER_LEN: usize = 3;
/// Data bytes of an object item.
pub const OBJECT_DATA_LEN: usize = 72;
/// Bytes of a whole object item.
pub const OBJECT_ITEM_LEN: usize = ITEM_HEADER_LEN + OBJECT_DATA_LEN;
/// Item id of an object.
pub const ITEM_OBJECT: u8 = 0;

/// An object name as it travels: NUL padded, bytes after the first NUL zeroed.
pub type Name = [u8; NAME_LEN];

/// A name from text (cut to 24 bytes), for configuration and the simulator.
pub fn name_from_str(s: &str) -> Name {
    let mut n = [0u8; NAME_LEN];
    for (o, b) in n.iter_mut().zip(s.bytes()) {
        *o = b;
    }
    n
}

/// The text of a validated name ("" if not UTF-8).
pub fn name_str(n: &Name) -> &str {
    shm_types::ascii_str(n)
}

/// Why a datagram or one of its items was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Reject {
    /// Shorter than the 5-byte header, or than an item header it announces.
    Truncated = 0,
    /// An item's declared data size runs past the end of the datagram.
    ItemOverrun = 1,
    /// An object item whose data size is below 72 bytes.
    ObjectTooShort = 2,
    /// A NaN or infinite translation or rotation.
    NonFinite = 3,
    /// An empty name (first byte NUL).
    EmptyName = 4,
    /// A name that is not valid UTF-8.
    NonUtf8Name = 5,
    /// A UTF-8 name with a control or non-ASCII character.
    NonPrintableName = 6,
    /// The same object name twice in one frame.
    DuplicateName = 7,
    /// A frame number far behind the current one (not a reordering), in serial-number
    /// arithmetic on the u32 (so a number just past the wrap is ahead, not behind).
    FrameBack = 8,
    /// A datagram from a sender not on `vicon.allowed_senders`.
    SenderNotAllowed = 9,
    /// More distinct objects in a frame than the fixed capacity.
    TooManyObjects = 10,
    /// A datagram of a frame that was already published (arrived late or reordered).
    LateDatagram = 11,
    /// The same datagram twice (bytes identical) in one frame.
    DuplicateDatagram = 12,
    /// A frame number implausibly far ahead of the current one (more than the assembler's
    /// forward-jump limit): a stray number, or the first datagrams of a new numbering.
    FrameJump = 13,
    /// A datagram with no valid object of a known role (the ego or an obstacle with an
    /// id) that is not part of the frame being assembled: it may not open or advance a
    /// frame (header-only datagrams, strays, junk).
    Unanchored = 14,
}

impl Reject {
    pub const COUNT: usize = 15;
    pub const ALL: [Reject; Self::COUNT] = [
        Reject::Truncated,
        Reject::ItemOverrun,
        Reject::ObjectTooShort,
        Reject::NonFinite,
        Reject::EmptyName,
        Reject::NonUtf8Name,
        Reject::NonPrintableName,
        Reject::DuplicateName,
        Reject::FrameBack,
        Reject::SenderNotAllowed,
        Reject::TooManyObjects,
        Reject::LateDatagram,
        Reject::DuplicateDatagram,
        Reject::FrameJump,
        Reject::Unanchored,
    ];

    /// The health metric name of this reason's counter.
    pub fn metric(self) -> &'static str {
        match self {
            Reject::Truncated => "rej_truncated",
            Reject::ItemOverrun => "rej_item_overrun",
            Reject::ObjectTooShort => "rej_object_short",
            Reject::NonFinite => "rej_non_finite",
            Reject::EmptyName => "rej_empty_name",
            Reject::NonUtf8Name => "rej_non_utf8_name",
            Reject::NonPrintableName => "rej_nonprint_name",
            Reject::DuplicateName => "rej_duplicate_name",
            Reject::FrameBack => "rej_frame_back",
            Reject::SenderNotAllowed => "rej_sender",
            Reject::TooManyObjects => "rej_too_many_objects",
            Reject::LateDatagram => "rej_late_datagram",
            Reject::DuplicateDatagram => "rej_dup_datagram",
            Reject::FrameJump => "rej_frame_jump",
            Reject::Unanchored => "rej_unanchored",
        }
    }

    pub fn index(self) -> usize {
        self as usize
    }
}

/// Counters per rejection reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RejectCounts(pub [u64; Reject::COUNT]);

impl RejectCounts {
    pub fn add(&mut self, r: Reject) {
        if let Some(c) = self.0.get_mut(r.index()) {
            *c += 1;
        }
    }
    pub fn get(&self, r: Reject) -> u64 {
        self.0.get(r.index()).copied().unwrap_or(0)
    }
    pub fn total(&self) -> u64 {
        self.0.iter().sum()
    }
}

/// One object as measured, in Vicon units (mm, rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawObject {
    pub name: Name,
    pub translation_mm: [f64; 3],
    pub rotation_rad: [f64; 3],
}

impl RawObject {
    /// True when both poses are identical bit for bit.
    pub fn same_pose_bits(&self, other: &RawObject) -> bool {
        self.translation_mm
            .iter()
            .chain(self.rotation_rad.iter())
            .zip(other.translation_mm.iter().chain(other.rotation_rad.iter()))
            .all(|(a, b)| a.to_bits() == b.to_bits())
    }
}

/// One item of a structurally valid datagram.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Item {
    Object(RawObject),
    /// An item with another id, stepped over by its size.
    Unknown {
        id: u8,
        size: u16,
    },
    /// An object item that failed a check; the rest of the datagram is still usable.
    Rejected(Reject),
}

/// A datagram whose framing (header and every item's size) has been checked.
#[derive(Debug, Clone, Copy)]
pub struct Datagram<'a> {
    pub frame: u32,
    pub n_items: u8,
    /// The bytes of the items (after the header), at least as long as the items announce.
    items: &'a [u8],
}

fn le_u16(b: &[u8], at: usize) -> Option<u16> {
    let s = b.get(at..at + 2)?;
    Some(u16::from_le_bytes([*s.first()?, *s.get(1)?]))
}

fn le_u32(b: &[u8], at: usize) -> Option<u32> {
    let s: [u8; 4] = b.get(at..at + 4)?.try_into().ok()?;
    Some(u32::from_le_bytes(s))
}

fn le_f64(b: &[u8], at: usize) -> Option<f64> {
    let s: [u8; 8] = b.get(at..at + 8)?.try_into().ok()?;
    Some(f64::from_le_bytes(s))
}

impl<'a> Datagram<'a> {
    /// Checks the header and walks every item's size. Bytes after the last announced item
    /// are ignored (padding).
    pub fn parse(buf: &'a [u8]) -> Result<Self, Reject> {
        let frame = le_u32(buf, 0).ok_or(Reject::Truncated)?;
        let n_items = *buf.get(4).ok_or(Reject::Truncated)?;
        let items = buf.get(HEADER_LEN..).ok_or(Reject::Truncated)?;
        let mut at = 0usize;
        for _ in 0..n_items {
            if items.len() < at + ITEM_HEADER_LEN {
                return Err(Reject::Truncated);
            }
            let size = le_u16(items, at + 1).ok_or(Reject::Truncated)? as usize;
            at += ITEM_HEADER_LEN;
            if items.len() < at + size {
                return Err(Reject::ItemOverrun);
            }
            at += size;
        }
        Ok(Self {
            frame,
            n_items,
            items,
        })
    }

    /// The items in datagram order.
    pub fn items(&self) -> Items<'a> {
        Items {
            items: self.items,
            at: 0,
            left: self.n_items,
        }
    }
}

/// Iterator over the items of a [`Datagram`].
pub struct Items<'a> {
    items: &'a [u8],
    at: usize,
    left: u8,
}

impl Iterator for Items<'_> {
    type Item = Item;

    fn next(&mut self) -> Option<Item> {
        if self.left == 0 {
            return None;
        }
        self.left -= 1;
        let id = *self.items.get(self.at)?;
        let size = le_u16(self.items, self.at + 1)?;
        let data_at = self.at + ITEM_HEADER_LEN;
        let data = self.items.get(data_at..data_at + size as usize)?;
        self.at = data_at + size as usize;
        if id != ITEM_OBJECT {
            return Some(Item::Unknown { id, size });
        }
        Some(parse_object(data))
    }
}

fn parse_object(data: &[u8]) -> Item {
    if data.len() < OBJECT_DATA_LEN {
        return Item::Rejected(Reject::ObjectTooShort);
    }
    let raw_name = match data.get(..NAME_LEN) {
        Some(n) => n,
        None => return Item::Rejected(Reject::ObjectTooShort),
    };
    let name = match check_name(raw_name) {
        Ok(n) => n,
        Err(r) => return Item::Rejected(r),
    };
    let mut v = [0.0f64; 6];
    for (i, o) in v.iter_mut().enumerate() {
        match le_f64(data, NAME_LEN + 8 * i) {
            Some(x) if x.is_finite() => *o = x,
            Some(_) => return Item::Rejected(Reject::NonFinite),
            None => return Item::Rejected(Reject::ObjectTooShort),
        }
    }
    Item::Object(RawObject {
        name,
        translation_mm: [v[0], v[1], v[2]],
        rotation_rad: [v[3], v[4], v[5]],
    })
}

/// Validates a name field: text up to the first NUL, non-empty, UTF-8, printable ASCII
/// (space allowed). Returns it normalised (zeroed after the first NUL).
pub fn check_name(raw: &[u8]) -> Result<Name, Reject> {
    let end = raw.iter().position(|&b| b == 0).unwrap_or(raw.len());
    let text = raw.get(..end).ok_or(Reject::EmptyName)?;
    if text.is_empty() {
        return Err(Reject::EmptyName);
    }
    let s = std::str::from_utf8(text).map_err(|_| Reject::NonUtf8Name)?;
    if !s.bytes().all(|b| (0x20..0x7f).contains(&b)) {
        return Err(Reject::NonPrintableName);
    }
    let mut n = [0u8; NAME_LEN];
    for (o, b) in n.iter_mut().zip(text.iter()) {
        *o = *b;
    }
    Ok(n)
}

/// Writes datagrams into a caller's fixed buffer (the simulator's emitter, tests).
pub struct Encoder<'a> {
    buf: &'a mut [u8],
    len: usize,
    n_items: u8,
}

impl<'a> Encoder<'a> {
    /// Starts a datagram for `frame`; `None` if the buffer cannot hold the header.
    pub fn new(buf: &'a mut [u8], frame: u32) -> Option<Self> {
        let head = buf.get_mut(..HEADER_LEN)?;
        head.get_mut(..4)?.copy_from_slice(&frame.to_le_bytes());
        *head.get_mut(4)? = 0;
        Some(Self {
            buf,
            len: HEADER_LEN,
            n_items: 0,
        })
    }

    /// Bytes left for items.
    pub fn remaining(&self) -> usize {
        self.buf.len().saturating_sub(self.len)
    }

    /// Appends an item with raw data; false (and nothing written) if it does not fit.
    pub fn push_item(&mut self, id: u8, data: &[u8]) -> bool {
        let Ok(size) = u16::try_from(data.len()) else {
            return false;
        };
        if self.n_items == u8::MAX || self.remaining() < ITEM_HEADER_LEN + data.len() {
            return false;
        }
        let at = self.len;
        let Some(dst) = self.buf.get_mut(at..at + ITEM_HEADER_LEN + data.len()) else {
            return false;
        };
        let (head, body) = dst.split_at_mut(ITEM_HEADER_LEN);
        head.copy_from_slice(&[id, size.to_le_bytes()[0], size.to_le_bytes()[1]]);
        body.copy_from_slice(data);
        self.len += ITEM_HEADER_LEN + data.len();
        self.n_items += 1;
        if let Some(c) = self.buf.get_mut(4) {
            *c = self.n_items;
        }
        true
    }

    /// Appends an object item; false if it does not fit.
    pub fn push_object(&mut self, o: &RawObject) -> bool {
        let mut data = [0u8; OBJECT_DATA_LEN];
        let (name, rest) = data.split_at_mut(NAME_LEN);
        name.copy_from_slice(&o.name);
        for (chunk, v) in rest
            .chunks_exact_mut(8)
            .zip(o.translation_mm.iter().chain(o.rotation_rad.iter()))
        {
            chunk.copy_from_slice(&v.to_le_bytes());
        }
        self.push_item(ITEM_OBJECT, &data)
    }

    pub fn n_items(&self) -> u8 {
        self.n_items
    }

    /// Length of the datagram so far.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.n_items == 0
    }

    /// The finished datagram.
    pub fn finish(self) -> &'a [u8] {
        let len = self.len;
        let buf: &'a [u8] = self.buf;
        buf.get(..len).unwrap_or(&[])
    }
}

#[cfg(test)]
mod tests;
