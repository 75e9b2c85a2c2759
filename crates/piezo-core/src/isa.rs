//! The instruction set that [`Kernel::step`](crate::Kernel::step) runs on.
//!
//! The crate is built for its target's generic instruction set (on x86-64,
//! SSE2), so that one build runs on every processor of that target. On x86-64
//! the kernel's step is compiled a second time with AVX enabled, and a kernel
//! runs that copy where the processor (and the operating system) supports
//! AVX, detected once when the kernel is built ([`Isa::detected`]). AVX's
//! three-operand (VEX) instructions need no register copies: the same
//! arithmetic in 12 % fewer instructions, about 6 % less time a step
//! (`docs/benchmarks.md`). The results are the same bit for bit: AVX changes
//! how the operations are encoded, not which operations run or in which order
//! (no fused multiply-add is enabled).
//!
//! The simulator stays on the generic set: its AVX copy took 13 % fewer
//! instructions but 1-4 % more time a period on the same machine.
//!
//! This module holds the crate's only `unsafe` code: the call into the AVX
//! copy, sound because an [`Isa`] that selects AVX exists only where the
//! processor has it.
#![allow(unsafe_code)]

/// The instruction set of a kernel's step: the target's generic one, or on
/// x86-64 AVX where detected.
///
/// Only [`Isa::GENERIC`] and [`Isa::detected`] make one, so a value that
/// selects AVX always comes from a processor that has it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Isa {
    avx: bool,
}

#[cfg(target_arch = "x86_64")]
cpufeatures::new!(cpuid_avx, "avx");

impl Isa {
    /// The target's generic instruction set (as `-C target-cpu=generic`; on
    /// x86-64, SSE2): runs on every processor of the target.
    pub const GENERIC: Isa = Isa { avx: false };

    /// The fastest instruction set this processor supports: AVX on an x86-64
    /// processor that has it (and an operating system that saves its
    /// registers), else [`Isa::GENERIC`]. The detection runs once per process
    /// (`cpufeatures`); later calls read its stored answer.
    pub fn detected() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            Isa { avx: cpuid_avx::get() }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Isa::GENERIC
        }
    }

    /// The name, as in logs: `"avx"` or `"generic"`.
    pub const fn name(self) -> &'static str {
        if self.avx {
            "avx"
        } else {
            "generic"
        }
    }

    /// Runs `f` on this instruction set: `f`'s body, inlined into a copy
    /// compiled for it. `f` and whatever it inlines must be
    /// `#[inline(always)]` (or inlined anyway) to be compiled into the AVX
    /// copy; a call that is not inlined runs the generic code.
    ///
    /// Each copy is a function of its own, so that the caller is a dispatch
    /// of a few instructions and neither copy pays for the other's registers.
    ///
    /// Sound for any `f`: an [`Isa`] selects AVX only where it is supported.
    #[inline(always)]
    pub fn run<R>(self, f: impl FnOnce() -> R) -> R {
        #[cfg(target_arch = "x86_64")]
        if self.avx {
            // SAFETY: `avx` is true only in a value from `Isa::detected`,
            // i.e. on a processor and an operating system with AVX.
            return unsafe { with_avx(f) };
        }
        with_generic(f)
    }
}

/// `f()` compiled for the target's generic instruction set.
#[inline(never)]
fn with_generic<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// `f()` compiled with AVX enabled.
///
/// # Safety
/// The processor must support AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline(never)]
unsafe fn with_avx<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_generic_set_runs_everywhere_and_detection_is_stable() {
        assert_eq!(Isa::GENERIC.run(|| 2 + 2), 4);
        assert_eq!(Isa::GENERIC.name(), "generic");
        let isa = Isa::detected();
        assert_eq!(isa, Isa::detected());
        assert_eq!(isa.run(|| 2 + 2), 4);
        #[cfg(all(target_arch = "x86_64", feature = "std"))]
        assert_eq!(isa.name() == "avx", std::arch::is_x86_feature_detected!("avx"));
    }
}
