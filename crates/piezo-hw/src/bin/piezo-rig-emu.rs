//! `piezo-rig-emu`: the simulated rig on TCP or a pseudo-terminal. See
//! `piezo-rig-emu --help`, the `piezo_hw::emu` docs and [`piezo_hw::cli`].

fn main() {
    piezo_hw::cli::emu_main()
}
