//! The real-time contract: `Kernel::step` and the simulator's period allocate
//! nothing. A counting global allocator sees every allocation of this test binary.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator, only counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

use piezo_core::config::Config;
use piezo_core::reference::Signal;
use piezo_core::{Kernel, Measurement, Mode, Simulation};

#[test]
fn kernel_step_and_simulated_period_allocate_nothing() {
    let cfg = Config::default_config().expect("default config");
    for (name, sc) in &cfg.scenario {
        let s = sc.scenario();
        let mut sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &s).expect("valid");
        let before = ALLOCATIONS.load(Ordering::SeqCst);
        for _ in 0..2000 {
            let sp = s.reference.sample(sim.time_s());
            sim.step(&sp).expect("runs");
        }
        let after = ALLOCATIONS.load(Ordering::SeqCst);
        assert_eq!(after - before, 0, "{name}: the closed-loop period allocated");
    }
    // The kernel alone, including the fault path.
    let mut k = Kernel::new(cfg.kernel_params(), Mode::Position, true).expect("valid");
    let before = ALLOCATIONS.load(Ordering::SeqCst);
    for i in 0..1000u32 {
        let m = Measurement { sequence: i, position_m: 1e-6, force_n: 0.0, voltage_v: 10.0 };
        let _ = k.step(&m, &piezo_core::Setpoint::constant(2e-6));
    }
    let bad = Measurement { sequence: 5000, position_m: f64::NAN, force_n: 0.0, voltage_v: 10.0 };
    let out = k.step(&bad, &piezo_core::Setpoint::constant(2e-6));
    assert!(out.state.fault().is_some());
    assert_eq!(ALLOCATIONS.load(Ordering::SeqCst) - before, 0, "Kernel::step allocated");
    // The PID baseline and the learned feed-forward (arming, a reference change, a stop).
    for mode in [Mode::PositionPid, Mode::Position] {
        let mut k = Kernel::new(cfg.kernel_params(), mode, false).expect("valid");
        let before = ALLOCATIONS.load(Ordering::SeqCst);
        k.learn_reference(0.01).expect("100 periods");
        for i in 0..1000u32 {
            let x_ref = if i < 600 { 2e-6 } else { 3e-6 };
            let m = Measurement { sequence: i, position_m: 1e-6, force_n: 0.0, voltage_v: 10.0 };
            let _ = k.step(&m, &piezo_core::Setpoint::constant(x_ref));
        }
        k.request_stop();
        let m = Measurement { sequence: 2000, position_m: 1e-6, force_n: 0.0, voltage_v: 10.0 };
        let _ = k.step(&m, &piezo_core::Setpoint::constant(3e-6));
        assert_eq!(ALLOCATIONS.load(Ordering::SeqCst) - before, 0, "{mode:?}: Kernel::step allocated");
    }
}
