//! Measurement filtering: a first-order low-pass (the paper's "cut-off filter")
//! and the velocity estimator that the sliding manifolds need, since velocity is
//! not measured (paper-notes item 5).

use core::f64::consts::PI;

/// Magnitudes below this are flushed to zero in filter states (far below any
/// physical signal, far above the subnormal range, where arithmetic is slow).
pub const TINY: f64 = 1.0e-200;

/// `x` clamped to `[lo, hi]` (for `lo <= hi`), NaN kept NaN, as `f64::clamp`
/// but without its assertion on the bounds (a panic path, and a call the
/// compiler did not inline into the kernel's step); for `lo > hi` it gives
/// `hi`, never a panic.
///
/// Written as two selects, each of which is one `maxsd` / `minsd` on x86-64
/// (the nested `if x < lo .. else if x > hi` compiled to five instructions
/// with masks); for `lo <= hi` the same value, NaN and signed zeros included.
#[inline(always)]
pub fn clamp(x: f64, lo: f64, hi: f64) -> f64 {
    let above = if x < lo { lo } else { x };
    if above > hi {
        hi
    } else {
        above
    }
}

/// A first-order low-pass, discretised exactly for a held input:
/// `y(k) = y(k-1) + g (u(k) - y(k-1))` with `g = 1 - exp(-2 pi f_c Ts)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LowPass {
    gain: f64,
    y: f64,
    started: bool,
}

impl LowPass {
    /// A low-pass with cut-off `cutoff_hz` sampled every `sample_time_s`.
    pub fn new(cutoff_hz: f64, sample_time_s: f64) -> Self {
        Self { gain: Self::gain_for(cutoff_hz, sample_time_s), y: 0.0, started: false }
    }

    /// The smoothing gain `g` for a cut-off and period.
    pub fn gain_for(cutoff_hz: f64, sample_time_s: f64) -> f64 {
        1.0 - libm::exp(-2.0 * PI * cutoff_hz * sample_time_s)
    }

    /// The smoothing gain `g`.
    pub fn gain(&self) -> f64 {
        self.gain
    }

    /// Filters one sample. The first sample initialises the state (no start-up transient).
    #[inline]
    pub fn update(&mut self, u: f64) -> f64 {
        if self.started {
            self.update_started(u)
        } else {
            self.y = u;
            self.started = true;
            self.y
        }
    }

    /// [`LowPass::update`] of a filter that has had its first sample (the
    /// kernel's step once every filter has started; see `Kernel::step`): the
    /// same arithmetic without the test.
    #[inline(always)]
    pub(crate) fn update_started(&mut self, u: f64) -> f64 {
        self.y += self.gain * (u - self.y);
        // A state decaying to zero (the velocity of a still stage) would reach
        // subnormal numbers, on which arithmetic is many times slower: flush.
        if self.y.abs() < TINY {
            self.y = 0.0;
        }
        self.y
    }

    /// Whether the filter has had its first sample.
    pub(crate) fn started(&self) -> bool {
        self.started
    }

    /// The last output.
    pub fn value(&self) -> f64 {
        self.y
    }

    /// Forgets the state; the next sample initialises it.
    pub fn reset(&mut self) {
        self.started = false;
        self.y = 0.0;
    }
}

/// Velocity from a sampled signal: the backward difference `(u(k) - u(k-1)) / Ts`
/// smoothed by a first-order low-pass at `cutoff_hz`. Its transfer function is
/// `V(z) = g (z - 1) / (Ts (z - (1 - g)))`, which the loop analysis uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocityEstimator {
    /// `1 / Ts`, so the step multiplies instead of dividing.
    inv_sample_time_s: f64,
    lowpass: LowPass,
    last: f64,
    started: bool,
}

impl VelocityEstimator {
    /// An estimator with the given cut-off and period.
    pub fn new(cutoff_hz: f64, sample_time_s: f64) -> Self {
        Self {
            inv_sample_time_s: 1.0 / sample_time_s,
            lowpass: LowPass::new(cutoff_hz, sample_time_s),
            last: 0.0,
            started: false,
        }
    }

    /// Takes one sample, returns the velocity estimate (unit of the signal per s).
    #[inline]
    pub fn update(&mut self, u: f64) -> f64 {
        let raw = if self.started { (u - self.last) * self.inv_sample_time_s } else { 0.0 };
        self.started = true;
        self.last = u;
        if self.lowpass.started {
            self.lowpass.update(raw)
        } else {
            // Start from rest rather than from the first raw difference.
            self.lowpass.started = true;
            self.lowpass.y = 0.0;
            self.lowpass.update(raw)
        }
    }

    /// [`VelocityEstimator::update`] of an estimator that has had its first
    /// sample (as [`LowPass::update_started`]): the same arithmetic without the
    /// tests.
    #[inline(always)]
    pub(crate) fn update_started(&mut self, u: f64) -> f64 {
        let raw = (u - self.last) * self.inv_sample_time_s;
        self.last = u;
        self.lowpass.update_started(raw)
    }

    /// Whether the estimator has had its first sample.
    pub(crate) fn started(&self) -> bool {
        self.started && self.lowpass.started
    }

    /// The last estimate.
    pub fn value(&self) -> f64 {
        self.lowpass.value()
    }

    /// The low-pass gain `g`.
    pub fn gain(&self) -> f64 {
        self.lowpass.gain()
    }

    /// Forgets the state.
    pub fn reset(&mut self) {
        self.lowpass.reset();
        self.started = false;
        self.last = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lowpass_settles_to_a_constant_and_has_the_right_gain() {
        let mut f = LowPass::new(100.0, 1e-4);
        f.update(0.0);
        for _ in 0..2000 {
            f.update(1.0);
        }
        assert!((f.value() - 1.0).abs() < 1e-9);
        // One time constant (1 / (2 pi 100) s = 15.9 samples) reaches 1 - 1/e.
        let mut f = LowPass::new(100.0, 1e-4);
        f.update(0.0);
        let n = libm::round(1.0 / (2.0 * PI * 100.0) / 1e-4) as usize;
        let mut y = 0.0;
        for _ in 0..n {
            y = f.update(1.0);
        }
        assert!((y - (1.0 - libm::exp(-1.0))).abs() < 0.03, "{y}");
    }

    #[test]
    fn velocity_of_a_ramp_is_its_slope() {
        let mut v = VelocityEstimator::new(500.0, 1e-4);
        let mut est = 0.0;
        for k in 0..1000 {
            est = v.update(3.0e-3 * k as f64 * 1e-4);
        }
        assert!((est - 3.0e-3).abs() < 1e-9, "{est}");
    }

    #[test]
    fn a_decaying_state_is_flushed_to_zero_not_subnormal() {
        // Subnormal numbers make arithmetic many times slower (a still stage's
        // velocity estimate decays towards zero): the state must skip them.
        let mut v = VelocityEstimator::new(1000.0, 1e-4);
        v.update(0.0);
        v.update(1e-6);
        let mut reached_zero = false;
        for _ in 0..100_000 {
            let y = v.update(1e-6);
            assert!(y == 0.0 || y.is_normal(), "subnormal state {y:e}");
            reached_zero |= y == 0.0;
        }
        assert!(reached_zero);
    }
}
