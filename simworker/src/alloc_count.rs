//! Test-only heap allocation counter (the unit tests' global allocator).
//!
//! Counts allocations made on *measured* threads (those that called [`measure_this_thread`],
//! e.g. the threads of a [`measured_pool`]), in two bins: inside rapier's physics step (wrapped by
//! [`world::World::step`](crate::world::World::step) in an [`in_rapier`] scope) and everywhere
//! else. Other tests running concurrently on unmeasured threads do not disturb the counts, and
//! one test measures at a time (the guard [`measured_pool`] returns).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

struct Counting;

static OURS: AtomicU64 = AtomicU64::new(0);
static RAPIER: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static MEASURED: Cell<bool> = const { Cell::new(false) };
    static IN_RAPIER: Cell<bool> = const { Cell::new(false) };
}

fn count() {
    // `try_with`: thread locals may already be gone while a thread shuts down.
    if MEASURED.try_with(Cell::get).unwrap_or(false) {
        if IN_RAPIER.try_with(Cell::get).unwrap_or(false) {
            RAPIER.fetch_add(1, Ordering::Relaxed);
        } else {
            OURS.fetch_add(1, Ordering::Relaxed);
        }
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// A pool of `threads` measured threads, and a guard to hold while measuring with it: the
/// counts are global, so two tests measuring at once would count each other's allocations.
pub fn measured_pool(threads: usize) -> (std::sync::MutexGuard<'static, ()>, rayon::ThreadPool) {
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let guard = ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).start_handler(|_| measure_this_thread()).build();
    (guard, pool.expect("a rayon pool for the allocation tests"))
}

/// Counts this thread's allocations from now on.
pub fn measure_this_thread() {
    MEASURED.with(|m| m.set(true));
}

/// `(ours, rapier's)` allocations counted so far.
pub fn counts() -> (u64, u64) {
    (OURS.load(Ordering::Relaxed), RAPIER.load(Ordering::Relaxed))
}

/// Marks the current thread as inside rapier until the guard drops.
pub fn in_rapier() -> RapierScope {
    IN_RAPIER.with(|r| r.set(true));
    RapierScope
}

/// See [`in_rapier`].
pub struct RapierScope;

impl Drop for RapierScope {
    fn drop(&mut self) {
        IN_RAPIER.with(|r| r.set(false));
    }
}
