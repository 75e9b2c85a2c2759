//! `piezo-rt`: the kernel in closed loop with a rig over a link. See
//! `piezo-rt --help`, `docs/piezo-rt.md` and [`piezo_hw::cli`].

fn main() {
    piezo_hw::cli::rt_main()
}
