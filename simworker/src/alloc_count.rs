//! Test-only heap allocation counter (the unit tests' global allocator).
//!
//! Counts allocations made on *measured* threads (those that called [`measure_this_thread`],
//! e.g. from a rayon pool's start handler), in two bins: inside rapier's physics step (wrapped by
//! [`world::World::step`](crate::world::World::step) in an [`in_rapier`] scope) and everywhere
//! else. Other tests running concurrently on unmeasured threads do not disturb the counts.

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
