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

/// One branch of the Duhem law (7): the motion from `(w0, v_h0)` in one
/// direction, in the charge-drive variable `w = C v + T x` (so `q = w - C v_h`).
///
/// The law is rate-independent, so along a motion of one sign `s` the
/// hysteresis voltage is a function of `w` alone:
///
/// ```text
/// dw/dv_h = D(v_h, w) = b + C + alpha s ((a + C) v_h - w)        (the coefficient of (*))
/// ```
///
/// which is linear in `w(v_h)`: with `z = v_h - v_h0`, `beta = a + C`, `mu = alpha s`,
/// `w - w0 = beta z + (beta - D0) / mu (exp(-mu z) - 1)`, `D0 = D(v_h0, w0)`.
/// [`Branch::v_h`] inverts that relation to rounding (Newton's method from the
/// series of the inverse). The simulator uses this to
/// evaluate `v_h` from `w` inside a sub-step, so no time-integration error enters
/// the hysteresis memory between reversals.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Branch {
    w0: f64,
    v_h0: f64,
    d0: f64,
    inv_d0: f64,
    mu: f64,
    beta: f64,
    // Series of the inverse, z = u + c2 u^2 + ... + c5 u^5 with u = (w - w0) / D0.
    c2: f64,
    c3: f64,
    c4: f64,
    c5: f64,
}

impl Branch {
    /// The coefficient `D0` of (*) at the start of the branch, in F. Along the
    /// branch the coefficient moves from `D0` towards `a + C` (it is
    /// `a + C - (a + C - D0) exp(-alpha s z)` with `alpha s z >= 0`), so a branch
    /// that starts well-posed stays well-posed.
    pub fn denominator_f(&self) -> f64 {
        self.d0
    }

    /// The branch to second order, `v_h = v_h0 + u + c2 u^2` with
    /// `u = (w - w0) / D0`, as `(w0, v_h0, 1 / D0, c2)`: for callers that fold
    /// the linear part into their own arithmetic (the simulator's stages).
    /// Relative error about `2 (c2 u)^2` of the increment.
    #[inline]
    pub fn quadratic(&self) -> (f64, f64, f64, f64) {
        (self.w0, self.v_h0, self.inv_d0, self.c2)
    }

    /// The direction of the branch, +1 (drive rising) or -1.
    pub fn sign(&self) -> f64 {
        if self.mu < 0.0 {
            -1.0
        } else {
            1.0
        }
    }

    /// Whether `w` is close enough to the start of the branch for the series
    /// of [`Branch::v_h`] (`|c2 u| < 2e-3`): a sub-step that starts there keeps
    /// its stages inside the range of [`Branch::quadratic`].
    #[inline]
    pub fn near(&self, w: f64) -> bool {
        (self.c2 * (w - self.w0) * self.inv_d0).abs() < 2.0e-3
    }

    /// `v_h` in V where the drive has reached `w` (in C) along this branch,
    /// to about 1e-10 of the increment: the series of the inverse to fifth
    /// order while `|c2 u| < 5e-3` (`u = (w - w0) / D0`), else Newton's method
    /// on the exact relation.
    #[inline(always)]
    pub fn v_h(&self, w: f64) -> f64 {
        let y = w - self.w0;
        let u = y * self.inv_d0;
        if (self.c2 * u).abs() < 5.0e-3 {
            // Next term about 42 (c2 u)^5 u.
            return self.v_h0 + u * (1.0 + u * (self.c2 + u * (self.c3 + u * (self.c4 + u * self.c5))));
        }
        self.v_h0 + self.solve(y, u * (1.0 + u * (self.c2 + u * self.c3)))
    }

    /// Newton's method on the exact relation for the increment `y`, from `z`.
    #[cold]
    #[inline(never)]
    fn solve(&self, y: f64, mut z: f64) -> f64 {
        for _ in 0..32 {
            let (f, df) = self.residual_c(z, y);
            if df.is_nan() || df <= 0.0 {
                break;
            }
            let step = f / df;
            z -= step;
            if step.abs() <= 1e-15 * (1.0 + z.abs()) {
                break;
            }
        }
        z
    }

    /// The residual of `w - w0 = beta z + (beta - D0)/mu (exp(-mu z) - 1)` at
    /// `z` for `y = w - w0`, in C, and its slope `dw/dv_h` in F.
    #[inline(always)]
    fn residual_c(&self, z: f64, y: f64) -> (f64, f64) {
        let p = self.mu * z;
        // (exp(-p) - 1) / p without cancellation, finite as p -> 0.
        let em1_over_p = if p.abs() < 0.05 {
            const C3: f64 = 1.0 / 3.0;
            const C5: f64 = 1.0 / 5.0;
            const C6: f64 = 1.0 / 6.0;
            -(1.0 - 0.5 * p * (1.0 - C3 * p * (1.0 - 0.25 * p * (1.0 - C5 * p * (1.0 - C6 * p)))))
        } else {
            libm::expm1(-p) / p
        };
        let spread = self.beta - self.d0;
        // (beta - D0) / mu (exp(-p) - 1) = (beta - D0) z (exp(-p) - 1) / p.
        (self.beta * z + spread * z * em1_over_p - y, self.beta - spread * (1.0 + p * em1_over_p))
    }
}

impl Duhem {
    /// The branch from `v_h` at drive `w = C v + T x` (in C) in direction `sign`
    /// (+1: `w` rising, -1: falling).
    ///
    /// # Errors
    /// [`DuhemError::IllPosed`] where the coefficient of (*) in that direction is
    /// below [`MIN_DENOMINATOR_FRACTION`] of `b + C`.
    #[inline]
    pub fn branch(&self, v_h: f64, w: f64, sign: f64) -> Result<Branch, DuhemError> {
        self.branch_by::<false>(v_h, w, sign)
    }

    /// [`Duhem::branch`] with the series' coefficients formed from their
    /// closed forms in `g = (a + C - D0) / D0` and `mu = alpha s`
    /// (`c_n = mu^(n-1) P_n(g)`, 20 products and sums, no division by the
    /// factorials): the same coefficients to rounding, not to the bit. For the
    /// exponential scheme alone (the others keep [`Duhem::branch`]'s bits).
    ///
    /// # Errors
    /// As [`Duhem::branch`].
    #[inline]
    pub fn branch_by_closed_series(&self, v_h: f64, w: f64, sign: f64) -> Result<Branch, DuhemError> {
        self.branch_by::<true>(v_h, w, sign)
    }

    /// [`Duhem::branch`] (`CLOSED = false`) or
    /// [`Duhem::branch_by_closed_series`] (`CLOSED = true`).
    #[inline(always)]
    fn branch_by<const CLOSED: bool>(&self, v_h: f64, w: f64, sign: f64) -> Result<Branch, DuhemError> {
        let p = &self.params;
        let beta = p.a_f + self.capacitance_f;
        let mu = p.alpha_per_v * sign;
        let q = w - self.capacitance_f * v_h;
        let d0 = p.b_f + self.capacitance_f + mu * (p.a_f * v_h - q);
        let limit = MIN_DENOMINATOR_FRACTION * (p.b_f + self.capacitance_f);
        if d0.is_nan() || d0 <= limit {
            return Err(DuhemError::IllPosed { denominator_f: d0, limit_f: limit, v_h_v: v_h, q_c: q });
        }
        let inv_d0 = 1.0 / d0;
        let g = (beta - d0) * inv_d0;
        let (c2, c3, c4, c5) = if CLOSED {
            // The reversion below with r_n substituted: c2 = -mu g / 2,
            // c3 = mu^2 g (1/6 + g/2), c4 = -mu^3 g (1/24 + 5 g / 12 + 5 g^2 / 8),
            // c5 = mu^4 g (1/120 + 5 g / 24 + 7 g^2 / 8 + 7 g^3 / 8).
            let gm = g * mu;
            let gm2 = gm * mu;
            let gm3 = gm2 * mu;
            let gm4 = gm3 * mu;
            (
                -0.5 * gm,
                gm2 * (1.0 / 6.0 + 0.5 * g),
                gm3 * (-1.0 / 24.0 + g * (-5.0 / 12.0 + g * (-5.0 / 8.0))),
                gm4 * (1.0 / 120.0 + g * (5.0 / 24.0 + g * (7.0 / 8.0 + g * (7.0 / 8.0)))),
            )
        } else {
            // w - w0 = D0 z (1 + r2 z + r3 z^2 + ...), r_n = (beta - D0)/D0 (-mu)^(n-1) / n!,
            // inverted by the series reversion (Abramowitz & Stegun 3.6.25).
            let r2 = g * mu * 0.5;
            let r3 = -g * mu * mu / 6.0;
            let r4 = g * mu * mu * mu / 24.0;
            let r5 = -g * mu * mu * mu * mu / 120.0;
            (
                -r2,
                2.0 * r2 * r2 - r3,
                5.0 * r2 * r3 - r4 - 5.0 * r2 * r2 * r2,
                6.0 * r2 * r4 + 3.0 * r3 * r3 + 14.0 * r2 * r2 * r2 * r2 - r5 - 21.0 * r2 * r2 * r3,
            )
        };
        Ok(Branch { w0: w, v_h0: v_h, d0, inv_d0, mu, beta, c2, c3, c4, c5 })
    }
}

/// The largest charge drive step `|C dv + T dx|` (in C) that the estimator's
/// one-division increment takes: far beyond any physical one (a stack's charge
/// is of the order of 1e-4 C), small enough that the half step stays finite for
/// any coefficient above the limit.
pub const FAST_DRIVE_MAX_C: f64 = 1.0e100;

/// The estimator of `v_h` driven by measured voltage and position, for
/// `F_hys = T_N v_h` in the external-force estimate (16).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HysteresisEstimator {
    model: Duhem,
    /// `a + C`, precomputed for the one-division increment.
    beta: f64,
    /// `1 / (a + C)`, precomputed for the step relaxation's centre line.
    inv_beta: f64,
    /// `b + C`, precomputed (the same sum [`Duhem::denominator_f`] forms).
    bc: f64,
    /// The smallest accepted coefficient, as [`Duhem::rate`] forms it.
    limit_f: f64,
    /// `[-alpha, alpha]`: alpha times the sign of a falling (index 0) and a
    /// rising (index 1) drive, exactly (a negation, not a product).
    alpha_by_direction: [f64; 2],
    /// `0.5 alpha`, precomputed (the same product the increment formed first).
    half_alpha: f64,
    v_h: f64,
    last_v: f64,
    last_x: f64,
    started: bool,
}

impl HysteresisEstimator {
    /// A new estimator with `v_h = 0`, started at the first update.
    pub fn new(model: Duhem) -> Self {
        let inv_beta = 1.0 / (model.params.a_f + model.capacitance_f);
        let bc = model.params.b_f + model.capacitance_f;
        let limit_f = MIN_DENOMINATOR_FRACTION * (model.params.b_f + model.capacitance_f);
        let alpha = model.params.alpha_per_v;
        Self {
            model,
            beta: model.params.a_f + model.capacitance_f,
            inv_beta,
            bc,
            limit_f,
            alpha_by_direction: [-alpha, alpha],
            half_alpha: 0.5 * alpha,
            v_h: 0.0,
            last_v: 0.0,
            last_x: 0.0,
            started: false,
        }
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

    /// [`Duhem::increment`] from the estimate's `v_h` and its charge `q` (at
    /// the finite operating point `(last_v, last_x)`, so `q` is finite only
    /// where `v_h` is), with one division in place of two (the kernel's step).
    ///
    /// The midpoint's coefficient is `den2 = den1 + alpha_s ((a + C) h - dr/2)`
    /// with the half step `h = dr / (2 den1)`, so
    /// `den2 = (den1^2 + (alpha_s dr / 2) (a + C - den1)) / den1` and the
    /// increment `dr / den2 = dr den1 / (den1^2 + (alpha_s dr / 2) (a + C - den1))`.
    /// It differs from [`Duhem::increment`] only by rounding (test
    /// `estimator_increment_is_the_models`). Where that path would not
    /// give a plain result (a non-finite input, a drive beyond
    /// [`FAST_DRIVE_MAX_C`], a coefficient at or below the limit) the model's
    /// own two-stage arithmetic ([`HysteresisEstimator::increment_exact`])
    /// decides, so the errors are the model's, with their values.
    #[inline(always)]
    fn increment(&self, dr_c: f64, q: f64) -> Result<f64, DuhemError> {
        // `v_h` is finite where `q = C (v - v_h) + T x` is (the operating
        // point `(v, x)` is finite: only finite ones are kept), so testing `q`
        // tests both. With `|dr| < FAST_DRIVE_MAX_C` (NaN fails it) and `q`
        // finite, the half step and the midpoint are finite: the model's test
        // of them cannot fail.
        // No drive (a still stack: voltage and position repeat) takes this
        // path too: `dr = +0` gives the increment `+0` (`den`, `num` > 0), as
        // the model's arithmetic does, without its call (`dr = -0`, only from
        // `-0` readings after `+0` ones, gives `-0`: the same sum with any
        // `v_h` but `-0`).
        if !(dr_c.abs() < FAST_DRIVE_MAX_C && q.abs() <= f64::MAX) {
            return self.increment_exact(dr_c, q);
        }
        // The coefficient for either direction, from the state alone, and the
        // drive's sign picks one: `bc + (-alpha) t` is `bc - alpha t` exactly.
        // `alpha_s dr` is `alpha |dr|` exactly (the signs agree).
        let alpha = self.alpha_by_direction[1];
        let t = self.model.params.a_f * self.v_h - q;
        let den = if dr_c > 0.0 { self.bc + alpha * t } else { self.bc - alpha * t };
        let num = den * den + (self.half_alpha * dr_c.abs()) * (self.beta - den);
        // den > limit and den2 = num / den > limit (den > 0).
        if !(den > self.limit_f && num > self.limit_f * den) {
            return self.increment_exact(dr_c, q);
        }
        Ok(dr_c * den / num)
    }

    /// The model's two-stage increment ([`Duhem::increment`]) with the
    /// estimator's constant sums: the same operations in the same order, so
    /// the same value and errors bit for bit.
    #[cold]
    #[inline(never)]
    fn increment_exact(&self, dr_c: f64, q: f64) -> Result<f64, DuhemError> {
        let m = &self.model;
        let p = &m.params;
        let v_h = self.v_h;
        if !(dr_c.is_finite() && q.is_finite()) {
            return Err(DuhemError::NonFinite);
        }
        if dr_c == 0.0 {
            return Ok(0.0);
        }
        let alpha_s = self.alpha_by_direction[usize::from(dr_c > 0.0)];
        let den = self.bc + alpha_s * (p.a_f * v_h - q);
        if den <= self.limit_f {
            return Err(DuhemError::IllPosed { denominator_f: den, limit_f: self.limit_f, v_h_v: v_h, q_c: q });
        }
        let half = 0.5 * (dr_c / den);
        let v_mid = v_h + half;
        let q_mid = q + 0.5 * dr_c - m.capacitance_f * half;
        if !(v_mid.is_finite() && q_mid.is_finite()) {
            return Err(DuhemError::NonFinite);
        }
        let den = self.bc + alpha_s * (p.a_f * v_mid - q_mid);
        if den <= self.limit_f {
            return Err(DuhemError::IllPosed { denominator_f: den, limit_f: self.limit_f, v_h_v: v_mid, q_c: q_mid });
        }
        Ok(dr_c / den)
    }

    /// Advances with a new voltage `v` (V) and position `x` (m); returns `v_h`.
    ///
    /// # Errors
    /// As [`Duhem::rate`]; the state is left unchanged on error.
    #[inline(always)]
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
        self.advance(v, x)
    }

    /// [`HysteresisEstimator::update`] of an estimator that has started
    /// ([`HysteresisEstimator::started`]; the kernel's step once every filter
    /// has started): the same errors and arithmetic without the start.
    ///
    /// # Errors
    /// As [`HysteresisEstimator::update`].
    #[inline(always)]
    pub(crate) fn update_started(&mut self, v: f64, x: f64) -> Result<f64, DuhemError> {
        // No test of `v` and `x` here: the charge drive `C dv + T dx` is not
        // finite where either is not, and `increment` tests it (the same
        // error, and the state is left unchanged as well).
        self.advance(v, x)
    }

    /// Whether the estimator has had its first sample.
    pub(crate) fn started(&self) -> bool {
        self.started
    }

    #[inline(always)]
    fn advance(&mut self, v: f64, x: f64) -> Result<f64, DuhemError> {
        let m = &self.model;
        let q = m.charge_c(self.last_v, self.v_h, self.last_x);
        let dr = m.capacitance_f * (v - self.last_v) + m.transformer_ratio_n_per_v * (x - self.last_x);
        let dv_h = self.increment(dr, q)?;
        let kappa = m.params.step_relaxation_per_v;
        if kappa > 0.0 {
            // Towards the centre line a v_h = q = C (v - v_h) + T x, by a fraction
            // `w` of the voltage step (at most all the way):
            // `(1 - w) (v_h + dv_h) + w centre`, with the part without the
            // increment formed first (the increment ends a division's chain).
            let centre = (m.capacitance_f * v + m.transformer_ratio_n_per_v * x) * self.inv_beta;
            let w = (kappa * (v - self.last_v).abs()).min(1.0);
            let keep = 1.0 - w;
            self.v_h = (keep * self.v_h + w * centre) + keep * dv_h;
        } else {
            self.v_h += dv_h;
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
    fn branch_matches_the_law_by_fine_integration() {
        // Along one direction, v_h(w) from the branch equals (*) integrated in w
        // with many small steps, for small and large increments, both ways.
        let m = rig();
        for &(v_h0, q0, sign, dw) in &[
            (2.0, 1.2e-4, 1.0, 2.0e-6),
            (10.0, 4.0e-4, 1.0, 3.0e-4),
            (20.0, 9.0e-4, -1.0, -1.5e-4),
            (5.0, 2.0e-4, -1.0, -4.0e-6),
        ] {
            let w0 = q0 + m.capacitance_f * v_h0;
            let b = m.branch(v_h0, w0, sign).expect("well-posed");
            let n = 200_000;
            let (mut v_h, mut w) = (v_h0, w0);
            let step = dw / f64::from(n);
            for _ in 0..n {
                // midpoint in w
                let d = m.denominator_f(v_h, w - m.capacitance_f * v_h, sign);
                let mid = v_h + 0.5 * step / d;
                let wm = w + 0.5 * step;
                v_h += step / m.denominator_f(mid, wm - m.capacitance_f * mid, sign);
                w += step;
            }
            let got = b.v_h(w0 + dw);
            assert!((got - v_h).abs() < 1e-9 * (v_h - v_h0).abs(), "{got} vs {v_h} (from {v_h0}, dw {dw})");
            // The quadratic the simulator's stages use is close for a sub-step's
            // increment (well under a volt).
            if dw.abs() < 1e-5 {
                let (bw0, bv0, inv_d0, c2) = b.quadratic();
                let u = (w0 + dw - bw0) * inv_d0;
                let quadratic = bv0 + u + c2 * u * u;
                let rel = ((quadratic - v_h) / (v_h - v_h0)).abs();
                // As documented on `quadratic`: about 2 (c2 u)^2.
                assert!(rel < 3.0 * (c2 * u).powi(2), "quadratic {quadratic} vs {v_h}: {rel:e}");
            }
        }
    }

    #[test]
    fn estimator_increment_is_the_models() {
        // The estimator's own increment (the kernel's one-division path) gives
        // the model's to rounding, and the same errors; its two-stage fallback
        // gives the model's bit for bit. Over states far and near the
        // ill-posed region, both directions, and zero, huge and non-finite drives.
        let m = rig();
        let mut est = HysteresisEstimator::new(m);
        let mut s = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let mut cases: Vec<(f64, f64, f64)> = (0..20_000)
            .map(|i| {
                let scale = [1e-9, 1e-7, 1e-5, 1e-3][i % 4];
                (scale * next(), 80.0 * next(), 2e-3 * next())
            })
            .collect();
        cases.extend([
            (0.0, 3.0, 1e-4),
            (f64::NAN, 0.0, 0.0),
            (1e-6, 0.0, 1.0),
            (-1e-6, 0.0, -1.0),
            (f64::INFINITY, 0.0, 0.0),
        ]);
        cases.extend([(2e100, 0.0, 0.0), (-1e300, 1.0, 0.0), (1e-6, f64::INFINITY, 0.0), (1e-6, 0.0, f64::NAN)]);
        let mut errors = 0;
        let mut worst: f64 = 0.0;
        for (dr, v_h, q) in cases {
            est.v_h = v_h;
            let (a, exact, b) = (est.increment(dr, q), est.increment_exact(dr, q), m.increment(dr, v_h, q));
            match (exact, b) {
                (Ok(e), Ok(b)) => assert_eq!(e.to_bits(), b.to_bits(), "{dr:e} {v_h} {q:e}"),
                (e, b) => assert_eq!(e, b, "{dr:e} {v_h} {q:e}"),
            }
            match (a, b) {
                (Ok(a), Ok(b)) => {
                    let rel = if b == 0.0 { (a - b).abs() } else { ((a - b) / b).abs() };
                    worst = worst.max(rel);
                    assert!(rel <= 1e-12, "{dr:e} {v_h} {q:e}: {a:e} vs {b:e}");
                }
                (a, b) => {
                    assert_eq!(a, b, "{dr:e} {v_h} {q:e}");
                    errors += 1;
                }
            }
        }
        assert!(errors > 3, "the cases include ill-posed states: {errors}");
        println!("worst relative difference of the one-division increment: {worst:e}");
    }

    #[test]
    fn a_non_finite_input_or_estimate_is_refused_and_changes_nothing() {
        // The started update tests `v` and `x` through the charge drive and
        // `v_h` through the charge: the same error as testing each.
        let mut est = HysteresisEstimator::new(rig());
        est.update(10.0, 1e-6).expect("starts");
        est.update_started(12.0, 2e-6).expect("moves");
        let before = est;
        for (v, x) in [(f64::NAN, 2e-6), (f64::INFINITY, 2e-6), (12.0, f64::NEG_INFINITY), (12.0, f64::NAN)] {
            assert_eq!(est.update_started(v, x), Err(DuhemError::NonFinite), "{v} {x}");
            assert_eq!(est, before, "{v} {x}");
        }
        for v_h in [f64::INFINITY, f64::NEG_INFINITY, f64::NAN] {
            est.v_h = v_h;
            assert_eq!(est.update_started(13.0, 2e-6), Err(DuhemError::NonFinite), "{v_h}");
        }
    }

    #[test]
    fn branch_refuses_an_ill_posed_start() {
        let m = rig();
        assert!(matches!(m.branch(0.0, 1.0, 1.0), Err(DuhemError::IllPosed { .. })));
        assert!(m.branch(0.0, 0.0, -1.0).is_ok());
    }

    #[test]
    fn the_closed_series_is_the_reversion_to_rounding() {
        let m = rig();
        let mut worst = 0.0f64;
        for &(v_h, w, sign) in
            &[(0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (3.0, 2.0e-5, 1.0), (-5.0, -4.0e-5, -1.0), (12.0, 1.5e-4, -1.0)]
        {
            let (a, b) = (
                m.branch(v_h, w, sign).expect("well-posed"),
                m.branch_by_closed_series(v_h, w, sign).expect("well-posed"),
            );
            assert_eq!((a.w0, a.v_h0, a.d0, a.inv_d0, a.mu, a.beta), (b.w0, b.v_h0, b.d0, b.inv_d0, b.mu, b.beta));
            for (x, y) in [(a.c2, b.c2), (a.c3, b.c3), (a.c4, b.c4), (a.c5, b.c5)] {
                worst = worst.max((x - y).abs() / x.abs().max(f64::MIN_POSITIVE));
            }
            let u = 4.0e-3 / a.c2.abs().max(f64::MIN_POSITIVE) * a.inv_d0.signum();
            for t in [0.1, 0.5, 1.0] {
                let wt = w + t * u / a.inv_d0;
                assert!((a.v_h(wt) - b.v_h(wt)).abs() <= 1e-14 * (a.v_h(wt) - v_h).abs(), "{v_h} {w} {sign} {t}");
            }
        }
        assert!(worst <= 1e-14, "{worst}");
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
