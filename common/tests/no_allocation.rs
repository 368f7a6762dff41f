//! The tick loop allocates nothing: a counting global allocator around one whole session.

mod support;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use rehab_common::config::ControllerKind;
use rehab_common::sim::Simulation;

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: the caller's contract for `alloc`, passed on unchanged to the system's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from this allocator, i.e. from the system's, with `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: as for `dealloc`; `new_size` is the caller's, under `realloc`'s contract.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_whole_session_allocates_nothing_inside_the_tick_loop() {
    let cfg = support::load("case1");
    for kind in ControllerKind::all() {
        let mut sim = Simulation::new(&cfg, kind).unwrap();
        let mut ticks = 0u64;
        let before = ALLOCATIONS.load(Ordering::SeqCst);
        let m = sim.run(|_| ticks += 1);
        let after = ALLOCATIONS.load(Ordering::SeqCst);
        assert_eq!(ticks, 30_000);
        assert_eq!(
            after - before,
            0,
            "{kind:?}: {} allocations in the tick loop",
            after - before
        );
        assert!(m.control_torque.sae > 0.0);
        // The counter works: an allocation is seen.
        let v: Vec<u64> = Vec::with_capacity(4);
        assert!(ALLOCATIONS.load(Ordering::SeqCst) > after);
        drop(v);
    }
}
