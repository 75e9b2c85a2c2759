//! The baseline a user would otherwise pick: a discrete PID position controller
//! with a filtered derivative, anti-windup and up to two notch filters (biquads),
//! the structure vendor piezo controllers run (mode [`crate::Mode::PositionPid`]).
//!
//! ```text
//! e = x_ref - x
//! v_pid = kp e + ki Ts sum(e) + kd V(z) e          (V: the filtered difference, as the SMC's)
//! v_ctr = v_ff(x_ref) + N2(N1(v_pid))              (N1, N2: notches; v_ff: the nominal feed-forward)
//! ```
//!
//! Its transfer function, [`PidParams`]' `C(z)`, enters the same discrete-time
//! analysis as the sliding-mode laws ([`crate::analysis`]): pole radius, modulus,
//! gain and phase margins on the rig and on its small-signal plant.

#[cfg(feature = "serde")]
use serde::{Deserialize, Serialize};

use crate::filter::VelocityEstimator;
use crate::params::{limit, non_negative, positive, ParamError};

/// One notch filter: the bilinear transform (pre-warped at `frequency_hz`) of
/// `(s^2 + 2 depth damping w s + w^2) / (s^2 + 2 damping w s + w^2)`, `w = 2 pi frequency_hz`.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct NotchParams {
    /// Centre frequency in Hz (> 0, below the Nyquist frequency).
    pub frequency_hz: f64,
    /// Damping of the notch's poles (its width; 0.5 is about one octave), > 0.
    pub damping: f64,
    /// Gain at the centre frequency, in [0, 1) (0: a full notch).
    #[cfg_attr(feature = "serde", serde(default))]
    pub depth: f64,
}

/// Gains of the PID position controller (`[pid]` in the configuration).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct PidParams {
    /// Proportional gain in V/m.
    pub kp_v_per_m: f64,
    /// Integral gain in V/(m s).
    pub ki_v_per_m_s: f64,
    /// Derivative gain in V s/m.
    pub kd_v_s_per_m: f64,
    /// Cut-off of the first-order low-pass on the differenced error, in Hz.
    pub derivative_cutoff_hz: f64,
    /// First notch (optional).
    #[cfg_attr(feature = "serde", serde(default))]
    pub notch_1: Option<NotchParams>,
    /// Second notch (optional).
    #[cfg_attr(feature = "serde", serde(default))]
    pub notch_2: Option<NotchParams>,
}

impl NotchParams {
    fn validate(&self, names: [&'static str; 3], sample_time_s: f64) -> Result<(), ParamError> {
        positive(names[0], self.frequency_hz)?;
        if self.frequency_hz >= 0.5 / sample_time_s {
            return Err(ParamError {
                field: names[0],
                reason: "must be below the Nyquist frequency 0.5 / loop.sample_time_s",
                value: self.frequency_hz,
            });
        }
        limit::NOTCH_DAMPING.check(names[1], self.damping)?;
        non_negative(names[2], self.depth)?;
        if self.depth >= 1.0 {
            return Err(ParamError { field: names[2], reason: "must be below 1", value: self.depth });
        }
        Ok(())
    }

    /// The biquad's coefficients for period `ts`: numerator `[b0, b1, b2]` and
    /// denominator `[1, a1, a2]`, in powers of `1/z`.
    pub fn coefficients(&self, ts: f64) -> ([f64; 3], [f64; 3]) {
        let w = 2.0 * core::f64::consts::PI * self.frequency_hz;
        let k = w / libm::tan(0.5 * w * ts);
        let zz = self.depth * self.damping;
        let zp = self.damping;
        let (k2, w2) = (k * k, w * w);
        let a0 = k2 + 2.0 * zp * w * k + w2;
        let b = [(k2 + 2.0 * zz * w * k + w2) / a0, (2.0 * w2 - 2.0 * k2) / a0, (k2 - 2.0 * zz * w * k + w2) / a0];
        let a = [1.0, (2.0 * w2 - 2.0 * k2) / a0, (k2 - 2.0 * zp * w * k + w2) / a0];
        (b, a)
    }
}

impl PidParams {
    /// Checks each field against the sampling rate.
    pub fn validate(&self, sample_time_s: f64) -> Result<(), ParamError> {
        limit::PID_KP.check("pid.kp_v_per_m", self.kp_v_per_m)?;
        limit::PID_KI.check("pid.ki_v_per_m_s", self.ki_v_per_m_s)?;
        limit::PID_KD.check("pid.kd_v_s_per_m", self.kd_v_s_per_m)?;
        positive("pid.derivative_cutoff_hz", self.derivative_cutoff_hz)?;
        if self.derivative_cutoff_hz >= 0.5 / sample_time_s {
            return Err(ParamError {
                field: "pid.derivative_cutoff_hz",
                reason: "must be below the Nyquist frequency 0.5 / loop.sample_time_s",
                value: self.derivative_cutoff_hz,
            });
        }
        if let Some(n) = &self.notch_1 {
            n.validate(["pid.notch_1.frequency_hz", "pid.notch_1.damping", "pid.notch_1.depth"], sample_time_s)?;
        }
        if let Some(n) = &self.notch_2 {
            n.validate(["pid.notch_2.frequency_hz", "pid.notch_2.damping", "pid.notch_2.depth"], sample_time_s)?;
        }
        Ok(())
    }

    /// The notches that are set, in order.
    pub fn notches(&self) -> impl Iterator<Item = &NotchParams> {
        self.notch_1.iter().chain(self.notch_2.iter())
    }
}

/// A biquad in transposed direct form II.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Biquad {
    b: [f64; 3],
    a: [f64; 3],
    s1: f64,
    s2: f64,
}

impl Biquad {
    /// The identity (no filter).
    pub const IDENTITY: Biquad = Biquad { b: [1.0, 0.0, 0.0], a: [1.0, 0.0, 0.0], s1: 0.0, s2: 0.0 };

    /// The notch `n` sampled every `ts`.
    pub fn notch(n: &NotchParams, ts: f64) -> Self {
        let (b, a) = n.coefficients(ts);
        Self { b, a, s1: 0.0, s2: 0.0 }
    }

    /// Filters one sample.
    #[inline]
    pub fn update(&mut self, u: f64) -> f64 {
        let y = self.b[0] * u + self.s1;
        self.s1 = self.b[1] * u - self.a[1] * y + self.s2;
        self.s2 = self.b[2] * u - self.a[2] * y;
        if self.s1.abs() < crate::filter::TINY {
            self.s1 = 0.0;
        }
        if self.s2.abs() < crate::filter::TINY {
            self.s2 = 0.0;
        }
        y
    }
}

/// What the PID yields each period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PidOutput {
    /// The PID's voltage after the notches, in V (without feed-forward).
    pub v_v: f64,
    /// The tracking error `x_ref - x` in m.
    pub error_m: f64,
}

/// The discrete PID with notches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PidController {
    params: PidParams,
    sample_time_s: f64,
    integral_v: f64,
    limit_v: f64,
    derivative: VelocityEstimator,
    notches: [Biquad; 2],
}

impl PidController {
    /// A controller with `params`, period `sample_time_s` and the bound
    /// `limit_v` on the integral's accumulated output (anti-windup).
    pub fn new(params: PidParams, sample_time_s: f64, limit_v: f64) -> Self {
        let notch = |n: &Option<NotchParams>| n.as_ref().map_or(Biquad::IDENTITY, |n| Biquad::notch(n, sample_time_s));
        Self {
            params,
            sample_time_s,
            integral_v: 0.0,
            limit_v,
            derivative: VelocityEstimator::new(params.derivative_cutoff_hz, sample_time_s),
            notches: [notch(&params.notch_1), notch(&params.notch_2)],
        }
    }

    /// The gains.
    pub fn params(&self) -> &PidParams {
        &self.params
    }

    /// Forgets the state.
    pub fn reset(&mut self) {
        *self = Self::new(self.params, self.sample_time_s, self.limit_v);
    }

    /// Back-calculation anti-windup: the limits took `excess_v` off the command,
    /// so take it off the integral too.
    pub fn unwind(&mut self, excess_v: f64) {
        self.integral_v = (self.integral_v - excess_v).clamp(-self.limit_v, self.limit_v);
    }

    /// One period: reference `x_ref_m` and measured position `x_m`.
    #[inline]
    pub fn update(&mut self, x_ref_m: f64, x_m: f64) -> PidOutput {
        let p = &self.params;
        let e = x_ref_m - x_m;
        self.integral_v =
            (self.integral_v + p.ki_v_per_m_s * self.sample_time_s * e).clamp(-self.limit_v, self.limit_v);
        let d = self.derivative.update(e);
        let mut v = p.kp_v_per_m * e + self.integral_v + p.kd_v_s_per_m * d;
        for n in &mut self.notches {
            v = n.update(v);
        }
        PidOutput { v_v: v, error_m: e }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gain_at(b: &[f64; 3], a: &[f64; 3], f_hz: f64, ts: f64) -> f64 {
        let w = 2.0 * core::f64::consts::PI * f_hz * ts;
        let z1 = (libm::cos(w), -libm::sin(w)); // 1/z
        let z2 = (libm::cos(2.0 * w), -libm::sin(2.0 * w));
        let ev = |c: &[f64; 3]| (c[0] + c[1] * z1.0 + c[2] * z2.0, c[1] * z1.1 + c[2] * z2.1);
        let (nr, ni) = ev(b);
        let (dr, di) = ev(a);
        libm::hypot(nr, ni) / libm::hypot(dr, di)
    }

    #[test]
    fn notch_has_unit_dc_gain_and_its_depth_at_the_centre() {
        let ts = 1e-4;
        for depth in [0.0, 0.1, 0.5] {
            let n = NotchParams { frequency_hz: 1300.0, damping: 0.4, depth };
            let (b, a) = n.coefficients(ts);
            assert!((gain_at(&b, &a, 0.0, ts) - 1.0).abs() < 1e-12);
            assert!((gain_at(&b, &a, 1300.0, ts) - depth).abs() < 1e-9, "depth {depth}");
            assert!(gain_at(&b, &a, 4900.0, ts) > 0.9);
            // The running filter agrees: a sine at the centre comes out at `depth`.
            let mut f = Biquad::notch(&n, ts);
            let mut peak: f64 = 0.0;
            for k in 0..20_000 {
                let y = f.update(libm::sin(2.0 * core::f64::consts::PI * 1300.0 * ts * k as f64));
                if k > 15_000 {
                    peak = peak.max(y.abs());
                }
            }
            assert!((peak - depth).abs() < 2e-3, "{peak} vs {depth}");
        }
    }

    #[test]
    fn integral_removes_a_constant_error_and_unwinds() {
        let p = PidParams {
            kp_v_per_m: 1e5,
            ki_v_per_m_s: 1e9,
            kd_v_s_per_m: 1.0,
            derivative_cutoff_hz: 2000.0,
            notch_1: Some(NotchParams { frequency_hz: 1200.0, damping: 0.5, depth: 0.0 }),
            notch_2: None,
        };
        assert!(p.validate(1e-4).is_ok());
        let mut c = PidController::new(p, 1e-4, 180.0);
        // A static plant x = g v: the integral drives the error to zero.
        let g = 5e-7;
        let mut x = 0.0;
        for _ in 0..20_000 {
            let out = c.update(10e-6, x);
            x = g * out.v_v;
        }
        assert!((x - 10e-6).abs() < 1e-12, "{x}");
        assert!((c.integral_v - 20.0).abs() < 1e-6, "{}", c.integral_v);
        c.unwind(50.0);
        assert!((c.integral_v + 30.0).abs() < 1e-6, "{}", c.integral_v);
        let bad = PidParams { derivative_cutoff_hz: 6000.0, ..p };
        assert_eq!(bad.validate(1e-4).expect_err("nyquist").field, "pid.derivative_cutoff_hz");
        let bad = PidParams { notch_2: Some(NotchParams { frequency_hz: 100.0, damping: 0.5, depth: 1.0 }), ..p };
        assert_eq!(bad.validate(1e-4).expect_err("depth").field, "pid.notch_2.depth");
    }
}
