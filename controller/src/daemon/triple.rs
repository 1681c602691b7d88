#![deny(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

//! A wait-free "latest value" slot between one writer thread and one reader thread
//! (a triple buffer): the writer never waits for the reader, the reader always gets the
//! newest complete value, and neither allocates or blocks.
//!
//! Three buffers: one owned by the writer, one by the reader, one in the middle. The
//! writer fills its own buffer and swaps it with the middle one (marking it new); the
//! reader, when the middle one is new, swaps its own buffer with it. Each buffer is only
//! ever accessed by the thread that currently owns its index, so there are no data races.

use std::cell::UnsafeCell;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};

const NEW: u8 = 0b100;
const INDEX: u8 = 0b011;

struct Shared<T> {
    buffers: [UnsafeCell<T>; 3],
    middle: AtomicU8,
}

// SAFETY: every buffer is accessed only by the one thread owning its index (see module
// doc); the index hand-over through `middle` uses acquire/release ordering.
unsafe impl<T: Send> Sync for Shared<T> {}

/// The writing end.
pub struct Writer<T> {
    shared: Arc<Shared<T>>,
    own: u8,
}

/// The reading end.
pub struct Reader<T> {
    shared: Arc<Shared<T>>,
    own: u8,
}

/// A new slot holding `init` (never reported as new).
pub fn triple<T: Copy + Send>(init: T) -> (Writer<T>, Reader<T>) {
    let shared = Arc::new(Shared {
        buffers: [
            UnsafeCell::new(init),
            UnsafeCell::new(init),
            UnsafeCell::new(init),
        ],
        middle: AtomicU8::new(1),
    });
    (
        Writer {
            shared: shared.clone(),
            own: 0,
        },
        Reader { shared, own: 2 },
    )
}

fn cell<T>(s: &Shared<T>, i: u8) -> *mut T {
    // `i & INDEX` is 0, 1 or 2 (3 never occurs: indices are only ever permuted).
    let [a, b, c] = &s.buffers;
    match i & INDEX {
        0 => a.get(),
        1 => b.get(),
        _ => c.get(),
    }
}

impl<T: Copy + Send> Writer<T> {
    /// Publishes `value` as the newest.
    pub fn write(&mut self, value: &T) {
        // SAFETY: the buffer at `own` belongs to this writer until it is swapped out.
        unsafe { *cell(&self.shared, self.own) = *value };
        let prev = self.shared.middle.swap(self.own | NEW, Ordering::AcqRel);
        self.own = prev & INDEX;
    }
}

impl<T: Copy + Send> Reader<T> {
    /// The newest value, if one was written since the last `read`.
    pub fn read(&mut self) -> Option<T> {
        if self.shared.middle.load(Ordering::Acquire) & NEW == 0 {
            return None;
        }
        let prev = self.shared.middle.swap(self.own, Ordering::AcqRel);
        self.own = prev & INDEX;
        // SAFETY: the buffer at `own` now belongs to this reader.
        Some(unsafe { *cell(&self.shared, self.own) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reports_only_new_values_and_the_newest() {
        let (mut w, mut r) = triple(0u64);
        assert_eq!(r.read(), None);
        w.write(&1);
        w.write(&2);
        assert_eq!(r.read(), Some(2));
        assert_eq!(r.read(), None);
        w.write(&3);
        assert_eq!(r.read(), Some(3));
    }

    #[test]
    fn concurrent_reader_sees_monotonic_consistent_values() {
        // Each value is an array of identical numbers: a torn read would mix two.
        let (mut w, mut r) = triple([0u64; 64]);
        let writer = std::thread::spawn(move || {
            for i in 1..=200_000u64 {
                w.write(&[i; 64]);
            }
        });
        let mut last = 0;
        let mut reads = 0;
        while last < 200_000 {
            if let Some(v) = r.read() {
                assert!(v.iter().all(|&x| x == v[0]), "torn read");
                assert!(v[0] > last, "went backwards: {} after {last}", v[0]);
                last = v[0];
                reads += 1;
            }
        }
        writer.join().unwrap();
        assert!(reads > 0);
    }
}
