//! Learned feed-forward for periodic references (iterative learning control;
//! what vendors sell as an add-on, e.g. PI's Dynamic Digital Linearization).
//!
//! The kernel adds a learned correction `r_l` to the position reference of its
//! closed loop. Over each period `P` (in samples) of the reference the correction
//! is updated from the measured error `e = x_ref - x` by the classic filtered law
//!
//! ```text
//! r_l,k+1(t) = Q(q) [ r_l,k(t) + L e_k(t + lead) ]
//! ```
//!
//! with `L` = `learning.gain`, `lead` = `learning.lead_periods` and `Q` a
//! zero-phase Gaussian FIR low-pass (`-3 dB` at `learning.q_cutoff_hz`, taps to
//! 4 standard deviations, sum 1, so `|Q| <= 1`). It runs as a stream, one sample
//! per period and allocation-free: the table entry for time `t` is rewritten
//! `lead + M` periods after `t` (`M` the FIR's half-width), so that the law is
//! the time-invariant recursion `r_l(t + P) = Q [r_l + L z^lead e](t)`. With
//! `G` the closed loop from `r_l` to `x`, it converges if
//! `sup_w |Q(e^jw) (1 - L e^{jw lead} G(e^jw))| < 1`, which the loop analysis
//! checks ([`crate::analysis::learning_convergence`]).
//!
//! # Safety
//!
//! * The table is keyed to the reference: during its first period it records the
//!   reference at each phase, afterwards every sample is compared with the record.
//!   A reference that differs by more than `learning.reference_tolerance_m`
//!   restarts the table (zeros) at that sample: a learned correction is never
//!   replayed against a different reference. The correction in use at that moment
//!   fades out with the Q-filter's time constant (no step in the command).
//! * Stopping the kernel, a fault, or [`Learning::disarm`] fade the correction out
//!   the same way and forget the table.
//! * The correction is bounded by the kernel's following-error limit.

#[cfg(feature = "serde")]
use serde::{Deserialize, Serialize};

use crate::params::{limit, positive, GainTable, ParamError, SmcGains};

/// Largest reference period the table holds, in samples (0.41 s at 10 kHz).
pub const LEARNING_CAPACITY: usize = 4096;

/// Largest half-width of the Q-filter in samples.
pub const MAX_Q_HALF_WIDTH: usize = 64;

const RING: usize = 2 * MAX_Q_HALF_WIDTH + 1;

/// Settings of the learned feed-forward (`[learning]` in the configuration).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct LearningParams {
    /// The learning gain `L` (dimensionless: metres of correction per metre of error), in (0, 2).
    pub gain: f64,
    /// The lead of the error in the update, in loop periods (compensates the closed loop's lag).
    pub lead_periods: u32,
    /// The Q-filter's `-3 dB` frequency in Hz.
    pub q_cutoff_hz: f64,
    /// Largest difference between the reference and the one the table was learned
    /// on before the table restarts, in m (default 1 nm).
    #[cfg_attr(feature = "serde", serde(default = "default_tolerance"))]
    pub reference_tolerance_m: f64,
    /// Errors larger than this are not learned, in m (default 1 um): a start-up
    /// transient or a disturbance is not a periodic error, and learning it would
    /// only have to be unlearned.
    #[cfg_attr(feature = "serde", serde(default = "default_window"))]
    pub error_window_m: f64,
    /// The sliding-mode position law's gains while the learned feed-forward is
    /// armed (`[learning.controller]`; default: `[controller]`'s). With the
    /// repeating error learned, the feedback only has to hold what does not
    /// repeat: a slower law passes less sensor noise to the stack. The loop
    /// analysis checks the position loop with these gains on the rig and on its
    /// small-signal plant, and the learning's convergence with them.
    #[cfg_attr(feature = "serde", serde(default))]
    pub controller: Option<SmcGains>,
}

#[cfg(feature = "serde")]
fn default_tolerance() -> f64 {
    1.0e-9
}

#[cfg(feature = "serde")]
fn default_window() -> f64 {
    1.0e-6
}

/// The Q-filter's half-width in samples for a cut-off (`ceil(4 sigma)`, at least 1).
pub fn q_half_width(q_cutoff_hz: f64, sample_time_s: f64) -> usize {
    let sigma = q_sigma_samples(q_cutoff_hz, sample_time_s);
    let m = libm::ceil(4.0 * sigma);
    if m.is_finite() && m >= 1.0 {
        if m > (MAX_Q_HALF_WIDTH + 1) as f64 {
            MAX_Q_HALF_WIDTH + 1
        } else {
            m as usize
        }
    } else {
        1
    }
}

/// The standard deviation of the Gaussian, in samples: `Q(f) = exp(-(2 pi f sigma)^2 / 2)`
/// is `1/sqrt(2)` at the cut-off.
fn q_sigma_samples(q_cutoff_hz: f64, sample_time_s: f64) -> f64 {
    libm::sqrt(core::f64::consts::LN_2) / (2.0 * core::f64::consts::PI * q_cutoff_hz * sample_time_s)
}

/// The Q-filter's one-sided taps `q_0, q_1, ..., q_M` (the filter is
/// `sum_{m=-M}^{M} q_|m| z^m`, sum 1), and `M`.
pub fn q_taps(q_cutoff_hz: f64, sample_time_s: f64) -> ([f64; MAX_Q_HALF_WIDTH + 1], usize) {
    let mut taps = [0.0; MAX_Q_HALF_WIDTH + 1];
    let m = q_half_width(q_cutoff_hz, sample_time_s).min(MAX_Q_HALF_WIDTH);
    let sigma = q_sigma_samples(q_cutoff_hz, sample_time_s);
    let mut sum = 0.0;
    for (i, t) in taps.iter_mut().enumerate().take(m + 1) {
        let x = i as f64 / sigma;
        *t = libm::exp(-0.5 * x * x);
        sum += if i == 0 { *t } else { 2.0 * *t };
    }
    for t in taps.iter_mut() {
        *t /= sum;
    }
    (taps, m)
}

impl LearningParams {
    /// Checks each field against the sampling rate.
    pub fn validate(&self, sample_time_s: f64) -> Result<(), ParamError> {
        positive("learning.gain", self.gain)?;
        if self.gain >= 2.0 {
            return Err(ParamError { field: "learning.gain", reason: "must be below 2", value: self.gain });
        }
        positive("learning.q_cutoff_hz", self.q_cutoff_hz)?;
        if self.q_cutoff_hz >= 0.5 / sample_time_s {
            return Err(ParamError {
                field: "learning.q_cutoff_hz",
                reason: "must be below the Nyquist frequency 0.5 / loop.sample_time_s",
                value: self.q_cutoff_hz,
            });
        }
        if q_half_width(self.q_cutoff_hz, sample_time_s) > MAX_Q_HALF_WIDTH {
            return Err(ParamError {
                field: "learning.q_cutoff_hz",
                reason: "too low for the Q-filter's 64 taps a side: must be at least 0.0083 / loop.sample_time_s",
                value: self.q_cutoff_hz,
            });
        }
        if self.lead_periods as usize > LEARNING_CAPACITY / 2 {
            return Err(ParamError {
                field: "learning.lead_periods",
                reason: "must be at most 2048",
                value: f64::from(self.lead_periods),
            });
        }
        limit::ERROR_MAX_M.check("learning.reference_tolerance_m", self.reference_tolerance_m)?;
        limit::ERROR_MAX_M.check("learning.error_window_m", self.error_window_m)?;
        if let Some(c) = &self.controller {
            c.validate(GainTable::LearningController)?;
        }
        Ok(())
    }
}

/// The learned feed-forward's state: the table over one reference period.
#[derive(Debug, Clone, PartialEq)]
pub struct Learning {
    params: LearningParams,
    sample_time_s: f64,
    taps: [f64; MAX_Q_HALF_WIDTH + 1],
    half_width: usize,
    max_correction_m: f64,
    /// Reference period in samples; 0 when not armed.
    period: usize,
    phase: usize,
    samples: u64,
    cycles: u32,
    restarts: u32,
    table: [f32; LEARNING_CAPACITY],
    reference: [f32; LEARNING_CAPACITY],
    ring: [f64; RING],
    fade_m: f64,
    fade_factor: f64,
    last_m: f64,
}

impl Learning {
    /// Unarmed learning with `params` (validated by the caller) for period
    /// `sample_time_s`; corrections bounded by `max_correction_m`.
    pub fn new(params: LearningParams, sample_time_s: f64, max_correction_m: f64) -> Self {
        let (taps, half_width) = q_taps(params.q_cutoff_hz, sample_time_s);
        Self {
            params,
            sample_time_s,
            taps,
            half_width,
            max_correction_m,
            period: 0,
            phase: 0,
            samples: 0,
            cycles: 0,
            restarts: 0,
            table: [0.0; LEARNING_CAPACITY],
            reference: [0.0; LEARNING_CAPACITY],
            ring: [0.0; RING],
            fade_m: 0.0,
            fade_factor: libm::exp(-2.0 * core::f64::consts::PI * params.q_cutoff_hz * sample_time_s),
            last_m: 0.0,
        }
    }

    /// The settings.
    pub fn params(&self) -> &LearningParams {
        &self.params
    }

    /// The reference period in samples the table is keyed to (`None`: not armed).
    pub fn period_samples(&self) -> Option<usize> {
        (self.period > 0).then_some(self.period)
    }

    /// Whole reference periods learned since the table last (re)started.
    pub fn cycles(&self) -> u32 {
        self.cycles
    }

    /// How often the table restarted because the reference changed.
    pub fn restarts(&self) -> u32 {
        self.restarts
    }

    /// The reference period in samples for `period_s`.
    ///
    /// # Errors
    /// A period that is not a whole number of loop periods, does not fit the
    /// table, or is too short for the lead and the Q-filter.
    pub fn period_for(&self, period_s: f64) -> Result<usize, ParamError> {
        let field = "scenario.reference";
        positive(field, period_s)?;
        let p = libm::round(period_s / self.sample_time_s);
        if libm::fabs(p * self.sample_time_s - period_s) > 1e-6 * period_s {
            return Err(ParamError {
                field,
                reason: "learning needs a reference period that is a whole number of loop periods",
                value: period_s,
            });
        }
        if p > LEARNING_CAPACITY as f64 {
            return Err(ParamError {
                field,
                reason: "the reference period exceeds the learning table (4096 loop periods)",
                value: period_s,
            });
        }
        let p = p as usize;
        if p <= 2 * self.half_width + self.params.lead_periods as usize + 1 {
            return Err(ParamError {
                field,
                reason: "the reference period must exceed 2 x the Q-filter's half-width + learning.lead_periods + 1",
                value: period_s,
            });
        }
        Ok(p)
    }

    /// Keys the table to a periodic reference of `period_s` whose phase 0 is the
    /// next [`Learning::update`]. The same period again keeps the table (the
    /// reference check still guards it); another period restarts it.
    ///
    /// # Errors
    /// As [`Learning::period_for`]; the state is unchanged then.
    pub fn arm(&mut self, period_s: f64) -> Result<(), ParamError> {
        let p = self.period_for(period_s)?;
        if p != self.period {
            self.restart();
            self.period = p;
        }
        Ok(())
    }

    /// Stops learning: the correction fades out and the table is forgotten.
    pub fn disarm(&mut self) {
        self.restart();
        self.period = 0;
    }

    /// Forgets everything at once (no fade): back to the state of [`Learning::new`].
    pub fn reset(&mut self) {
        self.restart();
        self.period = 0;
        self.fade_m = 0.0;
        self.last_m = 0.0;
        self.restarts = 0;
    }

    fn restart(&mut self) {
        self.fade_m = self.last_m;
        self.table = [0.0; LEARNING_CAPACITY];
        self.reference = [0.0; LEARNING_CAPACITY];
        self.ring = [0.0; RING];
        self.phase = 0;
        self.samples = 0;
        self.cycles = 0;
    }

    /// One period: the reference value `reference_m` and the measured position
    /// `x_m` (both finite). Learns from `reference_m - x_m` and returns the
    /// correction to add to the reference in this period, in m.
    #[inline(always)]
    pub fn update(&mut self, reference_m: f64, x_m: f64) -> f64 {
        let out = self.fade_m;
        self.fade_m *= self.fade_factor;
        if libm::fabs(self.fade_m) < crate::filter::TINY {
            self.fade_m = 0.0;
        }
        if self.period == 0 {
            self.last_m = out;
            return out;
        }
        self.update_armed(reference_m, x_m, out)
    }

    /// [`Learning::update`] while a period is armed (kept out of line: the
    /// kernel's step inlines the unarmed path).
    #[inline(never)]
    fn update_armed(&mut self, reference_m: f64, x_m: f64, mut out: f64) -> f64 {
        let p = self.period;
        let recorded = self.samples >= p as u64;
        let tol = self.params.reference_tolerance_m;
        let stored = self.reference.get(self.phase).map_or(0.0, |r| f64::from(*r));
        if recorded && !(libm::fabs(reference_m - stored) <= tol) {
            // Another reference: restart the table at this sample (its phase 0).
            self.restarts = self.restarts.saturating_add(1);
            self.restart();
            out = self.fade_m;
            self.fade_m *= self.fade_factor;
        }
        if self.samples < p as u64 {
            if let Some(r) = self.reference.get_mut(self.phase) {
                *r = reference_m as f32;
            }
        }
        let phase = self.phase;
        let correction = self.table.get(phase).map_or(0.0, |v| f64::from(*v));
        // w(t - lead) = r_l(t - lead) + L e(t), into the ring.
        let lead = self.params.lead_periods as usize % p;
        let j = (phase + p - lead) % p;
        let e = reference_m - x_m;
        let learned = if libm::fabs(e) <= self.params.error_window_m { self.params.gain * e } else { 0.0 };
        let w = self.table.get(j).map_or(0.0, |v| f64::from(*v)) + learned;
        let t = self.samples as usize;
        if let Some(slot) = self.ring.get_mut(t % RING) {
            *slot = w;
        }
        // r_l(t - lead - M + P) = sum_m q_|m| w(t - lead - M + m).
        let m = self.half_width;
        let mut acc = 0.0;
        for (k, q) in self.taps.iter().enumerate().take(m + 1) {
            let newer = self.ring.get((t + RING - m + k) % RING).copied().unwrap_or(0.0);
            let older = self.ring.get((t + RING - m - k) % RING).copied().unwrap_or(0.0);
            acc += if k == 0 { q * newer } else { q * (newer + older) };
        }
        let limit = self.max_correction_m;
        let target = (phase + 2 * p - lead - m) % p;
        if let Some(slot) = self.table.get_mut(target) {
            *slot = acc.clamp(-limit, limit) as f32;
        }
        self.samples += 1;
        self.phase = (phase + 1) % p;
        if self.phase == 0 {
            self.cycles = self.cycles.saturating_add(1);
        }
        out += correction;
        self.last_m = out;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> LearningParams {
        LearningParams {
            gain: 0.5,
            lead_periods: 2,
            q_cutoff_hz: 500.0,
            reference_tolerance_m: 1e-9,
            error_window_m: 1e-6,
            controller: None,
        }
    }

    #[test]
    fn q_filter_is_a_unit_gain_gaussian() {
        let (taps, m) = q_taps(500.0, 1e-4);
        let sum: f64 = taps[0] + 2.0 * taps[1..=m].iter().sum::<f64>();
        assert!((sum - 1.0).abs() < 1e-12);
        assert!(taps.iter().all(|t| *t >= 0.0));
        let q = |f: f64| {
            let w = 2.0 * core::f64::consts::PI * f * 1e-4;
            taps[0] + 2.0 * (1..=m).map(|k| taps[k] * libm::cos(k as f64 * w)).sum::<f64>()
        };
        assert!((q(500.0) - core::f64::consts::FRAC_1_SQRT_2).abs() < 0.01, "{}", q(500.0));
        assert!(q(2000.0) < 0.01);
    }

    /// A loop that is a pure delay of `d` samples: the learned correction must
    /// remove a periodic error completely.
    #[test]
    fn learns_a_periodic_disturbance_on_a_delay() {
        let ts = 1e-4;
        let mut l = Learning::new(LearningParams { lead_periods: 3, q_cutoff_hz: 1000.0, ..params() }, ts, 1e-5);
        l.arm(0.02).expect("200 samples");
        let d = 3;
        let mut applied = [0.0f64; 8];
        let mut last_cycle_err: f64 = 0.0;
        for n in 0..200 * 60 {
            let t = n as f64 * ts;
            // x = r_l delayed plus a periodic disturbance (the reference is 0).
            let dist = 2e-8 * libm::sin(2.0 * core::f64::consts::PI * 100.0 * t);
            let x = applied[(n + 8 - d) % 8] + dist;
            let c = l.update(0.0, x);
            applied[n % 8] = c;
            if n >= 200 * 59 {
                last_cycle_err = last_cycle_err.max((0.0 - x).abs());
            }
        }
        assert!(last_cycle_err < 3e-10, "{last_cycle_err}");
        assert_eq!(l.restarts(), 0);
    }

    #[test]
    fn a_changed_reference_restarts_the_table_and_never_replays_it() {
        let ts = 1e-4;
        let mut l = Learning::new(params(), ts, 1e-5);
        l.arm(0.02).expect("200 samples");
        for _ in 0..200 * 5 {
            let _ = l.update(1e-6, 1e-6 - 1e-8); // a constant error of 10 nm: learns +10 nm
        }
        let learned = l.update(1e-6, 1e-6);
        assert!(learned > 5e-9, "{learned}");
        // Another reference: the table restarts, the correction only fades.
        let first = l.update(2e-6, 2e-6);
        assert_eq!(l.restarts(), 1);
        assert!(first.abs() <= learned.abs() + 1e-15);
        let mut last = first;
        for _ in 0..150 {
            last = l.update(2e-6, 2e-6);
        }
        assert!(last.abs() < 1e-12, "faded: {last}");
        // Same period again keeps, another period restarts.
        l.arm(0.02).expect("same");
        assert_eq!(l.period_samples(), Some(200));
        assert!(l.arm(0.02005).is_err(), "not a whole number of periods");
        assert!(l.arm(1.0).is_err(), "too long for the table");
        l.disarm();
        assert_eq!(l.period_samples(), None);
    }
}
