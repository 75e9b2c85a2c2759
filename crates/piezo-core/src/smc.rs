//! The incremental sliding-mode law, eq. (14), shared by the disturbance observer
//! and the position and force controllers:
//!
//! ```text
//! u(k) = u(k-1) + K_u ( D sigma(k) + (sigma(k) - sigma(k-1)) / Ts )
//! ```
//!
//! It drives `sigma' + D sigma` to zero (the reaching law (10)). `K_u` is not
//! multiplied by `Ts` (paper-notes item 3): it carries the units (V s^2/m when
//! `sigma` is in m/s). The sign of the increment is the caller's business: the
//! controllers add it, the observer subtracts it (see [`crate::observer`]).

use crate::params::SmcGains;

/// State of one incremental sliding-mode law.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IncrementalSmc {
    gains: SmcGains,
    /// `K_u D`, precomputed.
    k_d: f64,
    /// `K_u / Ts`, precomputed (the step multiplies instead of dividing).
    k_per_ts: f64,
    /// `K_u D + K_u / Ts`, precomputed: the increment is
    /// `(K_u D + K_u / Ts) sigma(k) - (K_u / Ts) sigma(k-1)`.
    k_sum: f64,
    u: f64,
    sigma_prev: f64,
    started: bool,
    u_min: f64,
    u_max: f64,
}

impl IncrementalSmc {
    /// A law with output bounds `[u_min, u_max]` (anti-windup: the accumulated
    /// output never leaves them).
    pub fn new(gains: SmcGains, sample_time_s: f64, u_min: f64, u_max: f64) -> Self {
        Self {
            gains,
            k_d: gains.k_u * gains.d,
            k_per_ts: gains.k_u / sample_time_s,
            k_sum: gains.k_u * gains.d + gains.k_u / sample_time_s,
            u: 0.0,
            sigma_prev: 0.0,
            started: false,
            u_min,
            u_max,
        }
    }

    /// The gains.
    pub fn gains(&self) -> &SmcGains {
        &self.gains
    }

    /// The increment `K_u (D sigma + (sigma - sigma_prev) / Ts)` for a new `sigma`,
    /// and remembers `sigma`. The first call has no previous `sigma`: its
    /// difference term is zero.
    #[inline]
    pub fn increment(&mut self, sigma: f64) -> f64 {
        let prev = if self.started { self.sigma_prev } else { sigma };
        self.started = true;
        self.sigma_prev = sigma;
        // K_u (D sigma + (sigma - prev) / Ts), with the products precomputed.
        self.k_d * sigma + self.k_per_ts * (sigma - prev)
    }

    /// Applies `sign * increment(sigma)` to the output and returns it, clamped
    /// to the bounds.
    #[inline]
    pub fn update(&mut self, sigma: f64, sign: f64) -> f64 {
        if self.started {
            return self.update_started(sigma, sign);
        }
        let du = self.increment(sigma);
        self.apply(sign * du)
    }

    /// [`IncrementalSmc::update`] of a law that has a previous `sigma` (the
    /// kernel's step once every law has started): the same arithmetic without
    /// the test.
    #[inline(always)]
    pub(crate) fn update_started(&mut self, sigma: f64, sign: f64) -> f64 {
        // u + sign (k_sum sigma - (K_u / Ts) sigma_prev), with the part that
        // does not hang on sigma formed first: one product and one sum from sigma.
        let base = self.u - sign * (self.k_per_ts * self.sigma_prev);
        self.sigma_prev = sigma;
        self.u = crate::filter::clamp(base + sign * (self.k_sum * sigma), self.u_min, self.u_max);
        self.u
    }

    /// Adds `du` to the output, clamped to the bounds, and returns it.
    #[inline(always)]
    fn apply(&mut self, du: f64) -> f64 {
        self.u = crate::filter::clamp(self.u + du, self.u_min, self.u_max);
        self.u
    }

    /// Whether the law has a previous `sigma`.
    pub(crate) fn started(&self) -> bool {
        self.started
    }

    /// The current output.
    pub fn output(&self) -> f64 {
        self.u
    }

    /// Changes the gains, keeping the accumulated output (bumpless) and
    /// forgetting `sigma(k-1)`: the next increment has no difference term.
    pub fn set_gains(&mut self, gains: SmcGains) {
        // Ts = K_u / (K_u / Ts) of the old gains (K_u > 0, validated).
        let ts = self.gains.k_u / self.k_per_ts;
        self.k_d = gains.k_u * gains.d;
        self.k_per_ts = gains.k_u / ts;
        self.k_sum = self.k_d + self.k_per_ts;
        self.gains = gains;
        self.started = false;
    }

    /// Sets the accumulated output (anti-windup), keeping `sigma(k-1)`.
    pub fn set_output(&mut self, u: f64) {
        self.u = crate::filter::clamp(u, self.u_min, self.u_max);
    }

    /// Sets the output (for bumpless start) and forgets `sigma(k-1)`.
    pub fn reset_to(&mut self, u: f64) {
        self.u = crate::filter::clamp(u, self.u_min, self.u_max);
        self.started = false;
        self.sigma_prev = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn increment_follows_eq_14() {
        let g = SmcGains { c: 100.0, d: 800.0, k_u: 2.0 };
        let mut law = IncrementalSmc::new(g, 1e-4, -1e9, 1e9);
        assert_eq!(law.update(1.0, 1.0), 2.0 * 800.0); // first call: no difference term
        let expected = 1600.0 + 2.0 * (800.0 * 3.0 + (3.0 - 1.0) / 1e-4);
        assert!((law.update(3.0, 1.0) - expected).abs() < 1e-6);
        law.reset_to(5.0);
        assert_eq!(law.output(), 5.0);
    }

    #[test]
    fn set_gains_keeps_the_output_and_uses_the_new_gains() {
        let g = SmcGains { c: 100.0, d: 800.0, k_u: 2.0 };
        let mut law = IncrementalSmc::new(g, 1e-4, -1e9, 1e9);
        law.update(1.0, 1.0);
        let u = law.output();
        let h = SmcGains { c: 10.0, d: 50.0, k_u: 3.0 };
        law.set_gains(h);
        assert_eq!(law.output(), u, "bumpless");
        assert_eq!(*law.gains(), h);
        // First increment after the change: no difference term, the new K_u D.
        assert!((law.update(2.0, 1.0) - (u + 3.0 * 50.0 * 2.0)).abs() < 1e-9);
        // Then the difference term with the new K_u and the same Ts.
        let expected = law.output() + 3.0 * (50.0 * 4.0 + (4.0 - 2.0) / 1e-4);
        assert!((law.update(4.0, 1.0) - expected).abs() < 1e-6);
    }

    #[test]
    fn output_is_clamped() {
        let g = SmcGains { c: 1.0, d: 1.0, k_u: 10.0 };
        let mut law = IncrementalSmc::new(g, 1e-4, -1.0, 1.0);
        for _ in 0..10 {
            law.update(100.0, 1.0);
        }
        assert_eq!(law.output(), 1.0);
        for _ in 0..10 {
            law.update(100.0, -1.0);
        }
        assert_eq!(law.output(), -1.0);
    }
}
