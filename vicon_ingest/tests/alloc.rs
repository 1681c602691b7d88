//! The simulator and the assembly path allocate nothing per frame after construction
//! (counted with a per-thread counting global allocator).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use vicon_ingest::assemble::Assembler;
use vicon_ingest::scenario::Scenario;
use vicon_ingest::sim::Simulator;

struct Counting;

thread_local! {
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
        // SAFETY: caller's contract.
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
        // SAFETY: caller's contract.
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
        // SAFETY: caller's contract.
        unsafe { System.realloc(p, l, n) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: caller's contract.
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn count() -> u64 {
    COUNT.with(|c| c.get())
}

#[test]
fn simulator_and_assembly_do_not_allocate_per_frame() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for (config, scenario) in [
        (
            "configs/full_scale.toml",
            "scenarios/sim/paper_3lane_9.toml",
        ),
        ("configs/scaled_city.toml", "scenarios/sim/scaled_city.toml"),
    ] {
        let cfg = controller::config::Config::load(&root.join(config)).unwrap();
        let s = Scenario::load(&root.join(scenario)).unwrap();
        let mut cfg = cfg;
        if cfg.vicon.obstacles.is_empty() {
            cfg.vicon.obstacles = s
                .obstacles
                .iter()
                .map(|o| controller::config::ObstacleName {
                    name: o.name.clone(),
                    id: o.id,
                })
                .collect();
        }
        let mut sim = Simulator::new(&s, &cfg).unwrap();
        let mut asm = Assembler::new(&cfg.vicon, shm_types::SOURCE_SIM);
        let cmd = shm_types::ControlCommand {
            seq: 1,
            ux: 0.5,
            uy: 0.1,
            ..Default::default()
        };
        let mut frames = 0u64;
        let mut now = 0u64;
        let mut run = |n: usize, sim: &mut Simulator, asm: &mut Assembler, frames: &mut u64| {
            for _ in 0..n {
                now += 10_000_000;
                sim.emit(&mut |d| asm.datagram(d, now, &mut |_| *frames += 1));
                asm.poll(now + 6_000_000, &mut |_| *frames += 1);
                sim.step(Some(&cmd));
            }
        };
        run(50, &mut sim, &mut asm, &mut frames);
        let before = count();
        run(2000, &mut sim, &mut asm, &mut frames);
        let allocs = count() - before;
        assert_eq!(allocs, 0, "{scenario}: {allocs} allocations in 2000 frames");
        assert!(frames > 1900, "{frames}");
    }
    // The counter does count.
    let before = count();
    let v = std::hint::black_box(vec![1u8; 8]);
    assert!(count() > before && v.len() == 8);
}
