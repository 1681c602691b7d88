//! A counting global allocator: [`System`] plus counters of allocation calls (allocations,
//! zeroed allocations and reallocations; frees are not counted). Three counts are kept:
//!
//! - the whole process's ([`total_allocations`]),
//! - those made on threads marked real-time with [`mark_rt_thread`] ([`rt_allocations`]),
//! - the calling thread's own ([`thread_allocations`]), which parallel test threads and
//!   other threads of a process cannot disturb.
//!
//! A binary or test binary installs it with
//! `#[global_allocator] static GLOBAL: CountingAlloc = CountingAlloc;` and reads the
//! counters before and after the code it measures. Counting costs two relaxed atomic adds
//! and one thread-local access per allocation, and never allocates.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Allocations (incl. reallocations) of the whole process.
static ALLOCS_TOTAL: AtomicU64 = AtomicU64::new(0);
/// Allocations on threads marked real-time.
static ALLOCS_RT: AtomicU64 = AtomicU64::new(0);
/// Set by the first counted allocation: a [`CountingAlloc`] is the global allocator.
static INSTALLED: AtomicBool = AtomicBool::new(false);

/// Per-thread state: whether the thread is marked real-time, and its allocation count.
struct ThreadCount {
    rt: Cell<bool>,
    allocs: Cell<u64>,
}

thread_local! {
    static THREAD: ThreadCount = const {
        ThreadCount {
            rt: Cell::new(false),
            allocs: Cell::new(0),
        }
    };
}

/// Marks (or unmarks) the calling thread as real-time: while marked, its allocations also
/// count in [`rt_allocations`].
pub fn mark_rt_thread(on: bool) {
    let _ = THREAD.try_with(|t| t.rt.set(on));
}

/// Allocations made so far on threads while they were marked real-time.
pub fn rt_allocations() -> u64 {
    ALLOCS_RT.load(Ordering::Relaxed)
}

/// Allocations made so far by the whole process.
pub fn total_allocations() -> u64 {
    ALLOCS_TOTAL.load(Ordering::Relaxed)
}

/// Allocations made so far by the calling thread (0 while its thread-local storage is
/// being torn down).
pub fn thread_allocations() -> u64 {
    THREAD.try_with(|t| t.allocs.get()).unwrap_or(0)
}

/// Whether a [`CountingAlloc`] is the global allocator (known after any allocation).
pub fn counting_installed() -> bool {
    INSTALLED.load(Ordering::Relaxed)
}

/// Runs `f` on the calling thread and returns its result with the number of allocations
/// the calling thread made during it.
pub fn count_thread<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let before = thread_allocations();
    let r = f();
    (r, thread_allocations().wrapping_sub(before))
}

/// [`System`] with the counters of this module.
pub struct CountingAlloc;

#[inline]
fn count() {
    ALLOCS_TOTAL.fetch_add(1, Ordering::Relaxed);
    INSTALLED.store(true, Ordering::Relaxed);
    // During thread-local teardown the thread's own count and mark are gone: only the
    // process total counts then.
    let rt = THREAD
        .try_with(|t| {
            t.allocs.set(t.allocs.get().wrapping_add(1));
            t.rt.get()
        })
        .unwrap_or(false);
    if rt {
        ALLOCS_RT.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: forwards every call to `System` unchanged, only adding counters (atomics and a
// const-initialised thread-local, none of which allocates).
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
