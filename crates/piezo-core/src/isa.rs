//! The instruction set that the hot loops run on: [`Kernel::step`](crate::Kernel::step)
//! and [`SimulatedRig::advance`](crate::SimulatedRig::advance).
//!
//! The kernel is built for its target's generic instruction set (on x86-64,
//! SSE2), so that one build runs on every processor of that target. On x86-64 both loops
//! are compiled a second time with AVX enabled, and a kernel or rig runs that
//! copy where the processor (and the operating system) supports AVX, detected
//! once when it is built ([`Isa::detected`]). AVX's three-operand (VEX)
//! instructions need no register copies: the same arithmetic in about 16 %
//! fewer instructions (`docs/benchmarks.md`). The results are the same bit for
//! bit: AVX changes how the operations are encoded, not which operations run
//! or in which order (no fused multiply-add is enabled).
//!
//! This module holds the crate's only `unsafe` code: the call into the AVX
//! copy, sound because an [`Isa`] that selects AVX exists only where the
//! processor has it, and [`sqrt`] as the SSE2 intrinsic (in every x86-64
//! processor).
#![allow(unsafe_code)]

/// The instruction set of a kernel's or a simulated rig's hot loop: the
/// target's generic one, or on x86-64 AVX where detected.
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

/// The square root (IEEE, correctly rounded: the same bits as `libm::sqrt`),
/// encoded for the copy it is inlined into.
///
/// `libm::sqrt` on x86-64 is inline assembly of the legacy SSE `sqrtsd`,
/// which the compiler cannot re-encode: inside the AVX copy, where the upper
/// halves of the `ymm` registers are in use, each one then pays a transition
/// of the register state (on the machine of `docs/benchmarks.md` it made the
/// simulator's AVX copy 1.6x slower than the generic one). The SSE2
/// intrinsic is the same instruction, which the compiler encodes as
/// `vsqrtsd` under AVX.
#[inline(always)]
pub fn sqrt(x: f64) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        use core::arch::x86_64::{_mm_cvtsd_f64, _mm_set_sd, _mm_sqrt_pd};
        // SAFETY: SSE2 is part of the x86-64 baseline: every x86-64 processor
        // has it. The intrinsics take and return values (no memory access).
        unsafe { _mm_cvtsd_f64(_mm_sqrt_pd(_mm_set_sd(x))) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        libm::sqrt(x)
    }
}

/// `f()` compiled for the target's generic instruction set.
#[inline(never)]
fn with_generic<R>(f: impl FnOnce() -> R) -> R {
    f()
}

impl Default for Isa {
    /// [`Isa::detected`].
    fn default() -> Self {
        Isa::detected()
    }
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

    #[test]
    fn sqrt_is_libm_s_bit_for_bit() {
        let mut x = 1.0e-310_f64;
        while x < 1e300 {
            for v in [x, x * 1.000_000_1, x * 3.7] {
                assert_eq!(sqrt(v).to_bits(), libm::sqrt(v).to_bits(), "{v:e}");
            }
            x *= 1.37;
        }
        for v in [0.0, -0.0, -1.0, f64::INFINITY, f64::NEG_INFINITY, f64::NAN, f64::MIN_POSITIVE, f64::MAX] {
            assert_eq!(sqrt(v).to_bits(), libm::sqrt(v).to_bits(), "{v:e}");
        }
    }
}
