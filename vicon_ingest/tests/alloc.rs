//! The simulator and the assembly path allocate nothing per frame after construction
//! (counted per thread by the counting global allocator).

use shm_types::alloc_count::{CountingAlloc, thread_allocations};
use vicon_ingest::assemble::Assembler;
use vicon_ingest::scenario::Scenario;
use vicon_ingest::sim::Simulator;

#[global_allocator]
static A: CountingAlloc = CountingAlloc;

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
        let cfg = corra_config::Config::load(&root.join(config)).unwrap();
        let s = Scenario::load(&root.join(scenario)).unwrap();
        let mut cfg = cfg;
        if cfg.vicon.obstacles.is_empty() {
            cfg.vicon.obstacles = s
                .obstacles
                .iter()
                .map(|o| corra_config::ObstacleName {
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
        let before = thread_allocations();
        run(2000, &mut sim, &mut asm, &mut frames);
        let allocs = thread_allocations() - before;
        assert_eq!(allocs, 0, "{scenario}: {allocs} allocations in 2000 frames");
        assert!(frames > 1900, "{frames}");
    }
    // The counter does count.
    let before = thread_allocations();
    let v = std::hint::black_box(vec![1u8; 8]);
    assert!(thread_allocations() > before && v.len() == 8);
}
