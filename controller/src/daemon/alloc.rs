//! A counting global allocator: counts every allocation of the process and, separately,
//! those made on threads marked real-time ([`mark_rt_thread`]). The binary and the
//! allocation test install it with `#[global_allocator]`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

/// Allocations (incl. reallocations) of the whole process.
pub static ALLOCS_TOTAL: AtomicU64 = AtomicU64::new(0);
/// Allocations on threads marked real-time.
pub static ALLOCS_RT: AtomicU64 = AtomicU64::new(0);
/// Whether an allocator that counts is installed (set on the first counted allocation).
pub static INSTALLED: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static IS_RT: Cell<bool> = const { Cell::new(false) };
}

/// Marks the calling thread as real-time: its allocations count in [`ALLOCS_RT`].
pub fn mark_rt_thread(on: bool) {
    let _ = IS_RT.try_with(|c| c.set(on));
}

/// Allocations of real-time threads so far.
pub fn rt_allocations() -> u64 {
    ALLOCS_RT.load(Ordering::Relaxed)
}

/// Allocations of the process so far.
pub fn total_allocations() -> u64 {
    ALLOCS_TOTAL.load(Ordering::Relaxed)
}

/// Whether a [`CountingAlloc`] is the global allocator (after any allocation).
pub fn counting_installed() -> bool {
    INSTALLED.load(Ordering::Relaxed) != 0
}

/// `System` with counting.
pub struct CountingAlloc;

#[inline]
fn count() {
    ALLOCS_TOTAL.fetch_add(1, Ordering::Relaxed);
    INSTALLED.store(1, Ordering::Relaxed);
    if IS_RT.try_with(|c| c.get()).unwrap_or(false) {
        ALLOCS_RT.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: forwards to `System`, only adding atomic counters (which do not allocate).
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}
