//! The Duhem hysteresis between voltage and charge, eq. (7), as a component of
//! its own. It is used twice: inside the simulated plant, and as the estimator of
//! `v_h` that the external-force estimate (16) needs.
//!
//! # Solving the implicit law
//!
//! With `q = C (v - v_h) + T x` (eqs. (1), (3), (4)), differentiating and
//! inserting (7) gives
//!
//! ```text
//! C v' + T x' = v_h' [ b + C + alpha sgn(v_h') (a v_h - q) ]      (*)
//! ```
//!
//! `v_h'` appears with a coefficient that depends on the state and on the sign of
//! `v_h'` itself (paper-notes item 6). While both coefficients
//! `b + C +- alpha (a v_h - q)` are positive, `sgn(v_h') = sgn(C v' + T x')`, so
//! `v_h' = r / (b + C + alpha sgn(r) (a v_h - q))` with `r = C v' + T x'`. When the
//! coefficient in the direction of motion is not positive, (*) has no solution of
//! that sign: the model is ill-posed there, and this module returns
//! [`DuhemError::IllPosed`] instead of integrating into NaN.
//!
//! At a reversal `r` crosses zero: `v_h'` is continuous (it is zero from both
//! sides) but its slope jumps, which is what limits a fixed-step integrator.

use crate::params::HysteresisParams;

/// Smallest accepted coefficient of `v_h'` in (*), as a fraction of `b + C`.
pub const MIN_DENOMINATOR_FRACTION: f64 = 1.0e-3;

/// Why the hysteresis model cannot be evaluated.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum DuhemError {
    /// The coefficient of `v_h'` in the direction of motion fell below
    /// [`MIN_DENOMINATOR_FRACTION`] of `b + C`: the model (7) has no solution there.
    #[error("Duhem model ill-posed: coefficient of dv_h/dt is {denominator_f:.3e} F (must stay > {limit_f:.3e} F) at v_h = {v_h_v:.4} V, q = {q_c:.4e} C")]
    IllPosed {
        /// The coefficient `b + C + alpha sgn (a v_h - q)` in F.
        denominator_f: f64,
        /// The smallest accepted value in F.
        limit_f: f64,
        /// Hysteresis voltage at that point in V.
        v_h_v: f64,
        /// Charge at that point in C.
        q_c: f64,
    },
    /// An input or the state was NaN or infinite.
    #[error("Duhem model received a non-finite value")]
    NonFinite,
}

/// The Duhem law (7) together with the linear capacitance and transformer ratio
/// that couple it to voltage and motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Duhem {
    /// Parameters of (7).
    pub params: HysteresisParams,
    /// `C` in F.
    pub capacitance_f: f64,
    /// `T` in N/V.
    pub transformer_ratio_n_per_v: f64,
}

impl Duhem {
    /// The charge `q = C (v - v_h) + T x`, eqs. (1), (3), (4).
    #[inline]
    pub fn charge_c(&self, v: f64, v_h: f64, x: f64) -> f64 {
        self.capacitance_f * (v - v_h) + self.transformer_ratio_n_per_v * x
    }

    /// The coefficient of `v_h'` in (*) for a motion of sign `sign` (+1 or -1).
    #[inline]
    pub fn denominator_f(&self, v_h: f64, q: f64, sign: f64) -> f64 {
        let p = &self.params;
        p.b_f + self.capacitance_f + p.alpha_per_v * sign * (p.a_f * v_h - q)
    }

    /// `dv_h/dt` for the charge drive `r = C v' + T x'` (in A) at state `(v_h, q)`.
    ///
    /// # Errors
    /// [`DuhemError::IllPosed`] where (*) has no solution, [`DuhemError::NonFinite`]
    /// for NaN or infinite input.
    #[inline]
    pub fn rate(&self, r: f64, v_h: f64, q: f64) -> Result<f64, DuhemError> {
        if !(r.is_finite() && v_h.is_finite() && q.is_finite()) {
            return Err(DuhemError::NonFinite);
        }
        if r == 0.0 {
            return Ok(0.0);
        }
        let sign = if r > 0.0 { 1.0 } else { -1.0 };
        let den = self.denominator_f(v_h, q, sign);
        let limit = MIN_DENOMINATOR_FRACTION * (self.params.b_f + self.capacitance_f);
        if den <= limit {
            return Err(DuhemError::IllPosed { denominator_f: den, limit_f: limit, v_h_v: v_h, q_c: q });
        }
        Ok(r / den)
    }

    /// The increment of `v_h` when the charge drive `C dv + T dx` changes by
    /// `dr_c` (in C) from state `(v_h, q)`, by the midpoint rule on (*).
    ///
    /// # Errors
    /// As [`Duhem::rate`].
    #[inline]
    pub fn increment(&self, dr_c: f64, v_h: f64, q: f64) -> Result<f64, DuhemError> {
        // First half step, then the full step with the coefficient at the midpoint.
        // q moves by dr - C dv_h along the way (q = C (v - v_h) + T x).
        let half = 0.5 * self.rate(dr_c, v_h, q)?;
        let v_mid = v_h + half;
        let q_mid = q + 0.5 * dr_c - self.capacitance_f * half;
        self.rate(dr_c, v_mid, q_mid)
    }
}

/// The estimator of `v_h` driven by measured voltage and position, for
/// `F_hys = T_N v_h` in the external-force estimate (16).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HysteresisEstimator {
    model: Duhem,
    v_h: f64,
    last_v: f64,
    last_x: f64,
    started: bool,
}

impl HysteresisEstimator {
    /// A new estimator with `v_h = 0`, started at the first update.
    pub fn new(model: Duhem) -> Self {
        Self { model, v_h: 0.0, last_v: 0.0, last_x: 0.0, started: false }
    }

    /// Restarts from `v_h = 0`.
    pub fn reset(&mut self) {
        self.v_h = 0.0;
        self.started = false;
    }

    /// The current estimate of `v_h` in V.
    pub fn v_h(&self) -> f64 {
        self.v_h
    }

    /// Takes `v` and `x` as the new operating point without moving `v_h` (after
    /// an ill-posed increment); returns `v_h`.
    pub fn hold(&mut self, v: f64, x: f64) -> f64 {
        if v.is_finite() && x.is_finite() {
            self.last_v = v;
            self.last_x = x;
            self.started = true;
        }
        self.v_h
    }

    /// Advances with a new voltage `v` (V) and position `x` (m); returns `v_h`.
    ///
    /// # Errors
    /// As [`Duhem::rate`]; the state is left unchanged on error.
    pub fn update(&mut self, v: f64, x: f64) -> Result<f64, DuhemError> {
        if !(v.is_finite() && x.is_finite()) {
            return Err(DuhemError::NonFinite);
        }
        if !self.started {
            self.started = true;
            self.last_v = v;
            self.last_x = x;
            return Ok(self.v_h);
        }
        let m = &self.model;
        let q = m.charge_c(self.last_v, self.v_h, self.last_x);
        let dr = m.capacitance_f * (v - self.last_v) + m.transformer_ratio_n_per_v * (x - self.last_x);
        let dv_h = m.increment(dr, self.v_h, q)?;
        self.v_h += dv_h;
        let kappa = m.params.step_relaxation_per_v;
        if kappa > 0.0 {
            // Towards the centre line a v_h = q = C (v - v_h) + T x, by a fraction
            // of the voltage step (at most all the way).
            let centre = (m.capacitance_f * v + m.transformer_ratio_n_per_v * x) / (m.params.a_f + m.capacitance_f);
            let w = (kappa * (v - self.last_v).abs()).min(1.0);
            self.v_h += w * (centre - self.v_h);
        }
        self.last_v = v;
        self.last_x = x;
        Ok(self.v_h)
    }
}

#[cfg(test)]
#[allow(clippy::panic)]
mod tests {
    use super::*;

    fn rig() -> Duhem {
        let p = crate::params::REFERENCE_PLANT;
        Duhem {
            params: p.hysteresis,
            capacitance_f: p.capacitance_f,
            transformer_ratio_n_per_v: p.transformer_ratio_n_per_v,
        }
    }

    #[test]
    fn rate_sign_follows_drive_and_vanishes_at_reversal() {
        let m = rig();
        assert!(m.rate(1e-3, 0.0, 0.0).expect("ok") > 0.0);
        assert!(m.rate(-1e-3, 0.0, 0.0).expect("ok") < 0.0);
        assert_eq!(m.rate(0.0, 3.0, 1e-4).expect("ok"), 0.0);
        // At the initial state both coefficients equal b + C.
        let r = m.rate(1e-3, 0.0, 0.0).expect("ok");
        assert!((r - 1e-3 / 1.0e-5).abs() < 1e-9);
    }

    #[test]
    fn ill_posed_state_is_an_error_not_nan() {
        let m = rig();
        // a v_h - q very negative: b + C + alpha (a v_h - q) < 0 for a rising drive.
        let q = 1.0; // absurd charge
        match m.rate(1e-3, 0.0, q) {
            Err(DuhemError::IllPosed { denominator_f, .. }) => assert!(denominator_f < 0.0),
            other => panic!("expected IllPosed, got {other:?}"),
        }
        assert_eq!(m.rate(f64::NAN, 0.0, 0.0), Err(DuhemError::NonFinite));
    }

    #[test]
    fn estimator_traces_a_loop_with_memory() {
        // Drive with a voltage sweep 0 -> 30 -> 0 at x = T/k (v - v_h) quasi-statically:
        // on the way down v_h must differ from the way up (hysteresis). (With the
        // reference parameters a virgin sweep to 100 V ends where the coefficient
        // for the way down is negative: see `virgin_sweep_to_100_v_is_ill_posed`.)
        let mut est = HysteresisEstimator::new(rig());
        let n = 2000;
        let mut up_mid = 0.0;
        let mut down_mid = 0.0;
        for i in 0..=2 * n {
            let v = if i <= n { 30.0 * i as f64 / n as f64 } else { 30.0 * (2 * n - i) as f64 / n as f64 };
            let x = 7.0 / 13.3e6 * (v - est.v_h());
            let vh = est.update(v, x).expect("well-posed on the reference sweep");
            assert!(vh.is_finite());
            if i == n / 2 {
                up_mid = vh;
            }
            if i == 3 * n / 2 {
                down_mid = vh;
            }
        }
        assert!(up_mid > 0.5, "v_h grows on the way up: {up_mid}");
        // v_h falls faster than it rose, so x = T (v - v_h) / k on the way down lies
        // above the way up: the familiar loop of a piezo stack.
        assert!(up_mid > down_mid + 0.5, "v_h lower on the way down: {up_mid} vs {down_mid}");
    }

    #[test]
    fn virgin_sweep_to_100_v_is_ill_posed() {
        // A finding about the reference parameters, kept visible: quasi-statically
        // from rest to 100 V, the first reversal meets a negative coefficient.
        let mut est = HysteresisEstimator::new(rig());
        let n = 4000;
        let mut result = Ok(0.0);
        for i in 0..=n + 10 {
            let v = if i <= n { 100.0 * i as f64 / n as f64 } else { 100.0 - 0.01 * (i - n) as f64 };
            let x = 7.0 / 13.3e6 * (v - est.v_h());
            result = est.update(v, x);
            if result.is_err() {
                break;
            }
        }
        assert!(matches!(result, Err(DuhemError::IllPosed { .. })), "{result:?}");
    }
}
