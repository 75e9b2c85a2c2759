//! The sliding-mode position controller, eq. (14) on `sigma_x` with closed loop
//! (17), and the sliding-mode force controller on the external-force estimate.
//!
//! Both add the increment of (14) (their input raises their output). The
//! position controller adds the nominal equivalent control of the reference,
//! `v_ff = (m_N x_ref'' + c_N x_ref' + k_N x_ref) / T_N`, evaluated half a period
//! plus the amplifier's lag and the loop delay ahead (the command is held over the period): on the compensated plant (15)
//! that is the control that keeps `sigma_x = 0`, and (14) only has to correct
//! what the nominal model misses. See `docs/gains.md`.

use crate::filter::VelocityEstimator;
use crate::params::{PlantParams, SmcGains};
use crate::reference::Setpoint;
use crate::smc::IncrementalSmc;

/// Sliding-mode position controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionController {
    law: IncrementalSmc,
    velocity: VelocityEstimator,
    c: f64,
    /// `C + g / Ts` of the velocity estimator ([`VelocityEstimator::sigma_started`]).
    c_plus: f64,
    nominal: PlantParams,
    /// `1 / T` of the nominal model, precomputed.
    inv_t_v_per_n: f64,
    lead_s: f64,
    /// `0.5 * lead_s * lead_s`, precomputed (the same products, so the same value).
    half_lead_sq_s2: f64,
    feedforward: bool,
}

/// What a controller yields each period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControllerOutput {
    /// Control voltage `v_ctr` in V (feed-forward plus the law's output).
    pub v_ctr_v: f64,
    /// The sliding variable (m/s for position, N/s for force).
    pub sigma: f64,
    /// The tracking error (m or N).
    pub error: f64,
}

impl PositionController {
    /// A controller with `gains`, the nominal model for the feed-forward, period
    /// `sample_time_s`, velocity filter `velocity_cutoff_hz`, output bound
    /// `u_limit_v` on the law's accumulated output, and the feed-forward's lead
    /// `lead_s` (half a period for the hold, the amplifier's lag and the loop delay).
    pub fn new(
        gains: SmcGains,
        nominal: PlantParams,
        sample_time_s: f64,
        velocity_cutoff_hz: f64,
        u_limit_v: f64,
        lead_s: f64,
    ) -> Self {
        let velocity = VelocityEstimator::new(velocity_cutoff_hz, sample_time_s);
        Self {
            law: IncrementalSmc::new(gains, sample_time_s, -u_limit_v, u_limit_v),
            velocity,
            c: gains.c,
            c_plus: gains.c + velocity.gain_per_ts(),
            nominal,
            inv_t_v_per_n: 1.0 / nominal.transformer_ratio_n_per_v,
            lead_s,
            half_lead_sq_s2: 0.5 * lead_s * lead_s,
            feedforward: true,
        }
    }

    /// Changes the law's gains bumplessly (the accumulated output stays; the
    /// sliding variable's slope `C` changes with them).
    pub fn set_gains(&mut self, gains: SmcGains) {
        self.law.set_gains(gains);
        self.c = gains.c;
        self.c_plus = gains.c + self.velocity.gain_per_ts();
    }

    /// The law's gains.
    pub fn gains(&self) -> &SmcGains {
        self.law.gains()
    }

    /// Turns the nominal feed-forward on or off (off: the law (14) alone).
    pub fn set_feedforward(&mut self, on: bool) {
        self.feedforward = on;
    }

    /// Whether the nominal feed-forward is on.
    pub fn feedforward(&self) -> bool {
        self.feedforward
    }

    /// Forgets the state.
    pub fn reset(&mut self) {
        self.law.reset_to(0.0);
        self.velocity.reset();
    }

    /// Back-calculation anti-windup: the limits took `excess_v` off the command,
    /// so take it off the law's accumulated output too.
    pub fn unwind(&mut self, excess_v: f64) {
        let u = self.law.output();
        self.law.set_output(u - excess_v);
    }

    /// The nominal equivalent control of a reference, evaluated `lead_s` ahead.
    #[inline]
    pub fn feedforward_v(&self, r: &Setpoint) -> f64 {
        let l = self.lead_s;
        // `0.5 * l * l * r.accel` is `((0.5 * l) * l) * r.accel`: the first two
        // products are formed once, at construction. (Regrouping the whole sum by
        // the reference's terms would change its rounding, and the compensated
        // loops' metrics are sensitive to the last bit: see docs/benchmarks.md.)
        let x = r.value + l * r.rate + self.half_lead_sq_s2 * r.accel;
        let v = r.rate + l * r.accel;
        let n = &self.nominal;
        (n.mass_kg * r.accel + n.damping_n_s_per_m * v + n.stiffness_n_per_m * x) * self.inv_t_v_per_n
    }

    /// One period: reference `r` (m) and measured position `x_m`.
    #[inline(always)]
    pub fn update(&mut self, r: &Setpoint, x_m: f64) -> ControllerOutput {
        self.period::<false>(r, x_m)
    }

    /// [`PositionController::update`] once its estimator and law have started
    /// ([`PositionController::started`]): the same arithmetic without the tests.
    #[inline(always)]
    pub(crate) fn update_started(&mut self, r: &Setpoint, x_m: f64) -> ControllerOutput {
        self.period::<true>(r, x_m)
    }

    /// The period of [`PositionController::update`]; `STARTED`: the estimator
    /// and the law run without their start-up tests.
    #[inline(always)]
    fn period<const STARTED: bool>(&mut self, r: &Setpoint, x_m: f64) -> ControllerOutput {
        let e = r.value - x_m;
        // Once the estimator has started, sigma in one product and one sum from
        // `e` (`VelocityEstimator::sigma_started`), primed or not.
        let sigma = if STARTED || self.velocity.started() {
            self.velocity.sigma_started(e, self.c_plus)
        } else {
            self.velocity.update(e) + self.c * e
        };
        let u = if STARTED { self.law.update_started(sigma, 1.0) } else { self.law.update(sigma, 1.0) };
        let ff = if self.feedforward { self.feedforward_v(r) } else { 0.0 };
        ControllerOutput { v_ctr_v: ff + u, sigma, error: e }
    }

    /// Whether the velocity estimator and the law have started (had a sample).
    pub(crate) fn started(&self) -> bool {
        self.velocity.started() && self.law.started()
    }
}

/// Sliding-mode force controller on the external-force estimate:
/// `sigma_F = (F_ref - F_ext_hat)' + C (F_ref - F_ext_hat)` and (14).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForceController {
    law: IncrementalSmc,
    velocity: VelocityEstimator,
    c: f64,
}

impl ForceController {
    /// A controller with `gains`, period `sample_time_s`, velocity filter
    /// `velocity_cutoff_hz` and output bounds `[u_min_v, u_max_v]`.
    pub fn new(gains: SmcGains, sample_time_s: f64, velocity_cutoff_hz: f64, u_min_v: f64, u_max_v: f64) -> Self {
        Self {
            law: IncrementalSmc::new(gains, sample_time_s, u_min_v, u_max_v),
            velocity: VelocityEstimator::new(velocity_cutoff_hz, sample_time_s),
            c: gains.c,
        }
    }

    /// Forgets the state and starts from `v0_v`.
    pub fn reset_to(&mut self, v0_v: f64) {
        self.law.reset_to(v0_v);
        self.velocity.reset();
    }

    /// Back-calculation anti-windup, as [`PositionController::unwind`].
    pub fn unwind(&mut self, excess_v: f64) {
        let u = self.law.output();
        self.law.set_output(u - excess_v);
    }

    /// One period: force reference `r` (N) and force estimate `f_n`.
    #[inline(always)]
    pub fn update(&mut self, r: &Setpoint, f_n: f64) -> ControllerOutput {
        let e = r.value - f_n;
        let sigma = self.velocity.update(e) + self.c * e;
        let u = self.law.update(sigma, 1.0);
        ControllerOutput { v_ctr_v: u, sigma, error: e }
    }
}
