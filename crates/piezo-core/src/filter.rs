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
    /// `1 - g`, precomputed.
    keep: f64,
    y: f64,
    started: bool,
}

impl LowPass {
    /// A low-pass with cut-off `cutoff_hz` sampled every `sample_time_s`.
    pub fn new(cutoff_hz: f64, sample_time_s: f64) -> Self {
        let gain = Self::gain_for(cutoff_hz, sample_time_s);
        Self { gain, keep: 1.0 - gain, y: 0.0, started: false }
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
        // `(1 - g) y + g u`: from the input, one product and one sum (the
        // form `y + g (u - y)` is three operations deep).
        self.settle(self.keep * self.y + self.gain * u)
    }

    /// Keeps `y` as the state, flushed to zero below [`TINY`], and returns it
    /// unflushed: the flush is off the path from the input to the output. A
    /// state decaying to zero (the velocity of a still stage) would reach
    /// subnormal numbers, on which arithmetic is many times slower; the value
    /// returned is at least `(1 - g) TINY` or zero, far from them.
    #[inline(always)]
    fn settle(&mut self, y: f64) -> f64 {
        self.y = if y.abs() < TINY { 0.0 } else { y };
        y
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

/// `q + lead v`, with `q` the low-pass `filter` of `u` and `v` the velocity
/// estimate `slope` of `q`, both started, given `lead_gain = 1 + lead g / Ts`
/// of `slope` (the kernel's compensation (15) with its lead): from `u`, four
/// operations deep (the filter, then the estimate, then the lead: six). Both
/// move as their `update_started`.
#[inline(always)]
pub(crate) fn lowpass_with_lead_started(
    filter: &mut LowPass,
    slope: &mut VelocityEstimator,
    u: f64,
    lead: f64,
    lead_gain: f64,
) -> f64 {
    let q = filter.update_started(u);
    let rest = slope.rest();
    slope.update_started(q);
    lead_gain * q + lead * rest
}

/// Velocity from a sampled signal: the backward difference `(u(k) - u(k-1)) / Ts`
/// smoothed by a first-order low-pass at `cutoff_hz`. Its transfer function is
/// `V(z) = g (z - 1) / (Ts (z - (1 - g)))`, which the loop analysis uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocityEstimator {
    /// `1 / Ts`, so the step multiplies instead of dividing.
    inv_sample_time_s: f64,
    /// `g / Ts`, precomputed: the estimate is `(1 - g) y - (g / Ts) u(k-1) + (g / Ts) u(k)`.
    gain_per_ts: f64,
    lowpass: LowPass,
    last: f64,
    started: bool,
}

impl VelocityEstimator {
    /// An estimator with the given cut-off and period.
    pub fn new(cutoff_hz: f64, sample_time_s: f64) -> Self {
        let lowpass = LowPass::new(cutoff_hz, sample_time_s);
        Self {
            inv_sample_time_s: 1.0 / sample_time_s,
            gain_per_ts: lowpass.gain / sample_time_s,
            lowpass,
            last: 0.0,
            started: false,
        }
    }

    /// Takes one sample, returns the velocity estimate (unit of the signal per s).
    #[inline]
    pub fn update(&mut self, u: f64) -> f64 {
        if self.started() {
            return self.update_started(u);
        }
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
        // `(1 - g) y + (g / Ts) (u - u(k-1))`: a still signal adds exactly
        // nothing, so the state decays to the flush (grouped as `rest() + (g /
        // Ts) u` it would keep a rounding error of the size of an ulp of
        // `(g / Ts) u` for ever).
        let y = self.lowpass.keep * self.lowpass.y + self.gain_per_ts * (u - self.last);
        self.last = u;
        self.lowpass.settle(y)
    }

    /// The sliding variable `v + c u` with this sample's velocity estimate `v`
    /// of an estimator that has had its first sample, given
    /// `c_plus = c + g / Ts` ([`VelocityEstimator::gain_per_ts`]): one product
    /// and one sum from `u` (the estimate and then `+ c u` are two sums deep).
    /// The estimator moves as [`VelocityEstimator::update_started`].
    #[inline(always)]
    pub(crate) fn sigma_started(&mut self, u: f64, c_plus: f64) -> f64 {
        let sigma = self.rest() + c_plus * u;
        self.update_started(u);
        sigma
    }

    /// The part of the estimate that the new sample does not enter,
    /// `(1 - g) y - (g / Ts) u(k-1)`.
    #[inline(always)]
    fn rest(&self) -> f64 {
        self.lowpass.keep * self.lowpass.y - self.gain_per_ts * self.last
    }

    /// `g / Ts`, the weight of the new sample in the estimate.
    pub(crate) fn gain_per_ts(&self) -> f64 {
        self.gain_per_ts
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
