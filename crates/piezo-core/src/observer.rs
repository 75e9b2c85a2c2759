//! The sliding-mode disturbance observer, eqs. (9)-(14), in discrete time.
//!
//! The observer runs the nominal model (9),
//! `m_N x_hat'' + c_N x_hat' + k_N x_hat = T_N (v - u_c)`,
//! and moves `u_c` with the incremental law (14) until `x_hat` tracks the measured
//! `x`. Then `T_N u_c` is the lumped disturbance `F_d = T v_h + F_ext + ...` of (8).
//!
//! # Signs (paper-notes item 2)
//!
//! With `e = x - x_hat` and `sigma = e' + C e`, subtracting (9) from (8) gives
//! `m_N e'' = T_N u_c - F_d - c_N e' - k_N e`: a larger `u_c` pulls `x_hat`
//! *down* and so *raises* `e` and `sigma`. To get `sigma' = -D sigma` the
//! increment of (14) must therefore be **subtracted**:
//! `u_c(k) = u_c(k-1) - K_u (D sigma(k) + (sigma(k) - sigma(k-1)) / Ts)`.
//! (Eq. (13) as printed, `u_c = u_ceq + D sigma`, has the sign of a controller,
//! whose input raises the output.) The test `observer_converges_from_mismatch`
//! shows an initial mismatch decaying with this sign and growing with the other.
//!
//! # Discretisation (paper-notes item 4)
//!
//! The nominal model is discretised exactly for a held input (zero-order hold),
//! not by Euler, which is unstable for a 10 kHz mode sampled at 10 kHz. The
//! sampled mode aliases to near DC: the model's own velocity one period after a
//! voltage step has the opposite sign of the step. So `x_hat'` in `sigma` is not
//! the model's state velocity but the same velocity estimator as the measurement
//! applied to `x_hat`, i.e. `sigma = V(z) e + C e` with `V` the filtered
//! difference of [`crate::filter::VelocityEstimator`]; both sides see the same
//! filter and the loop keeps its sign.
//!
//! # Timing and the amplifier
//!
//! The voltage at the stack is not held over a period: after each command the
//! amplifier approaches it with its lag `tau`. The model advances over the period
//! that just ended with the voltage as it really moved there: from the measured
//! `v(k-1)` towards the command `v_cmd(k-1)` that the kernel issued, through the
//! amplifier's first-order lag (exact, as part of the zero-order-hold
//! discretisation), and with `u_c(k-1)` held. Then `e(k) = x(k) - x_hat(k)`
//! updates `u_c(k)`. Feeding the model with the held end-of-period voltage
//! instead leaves a mismatch of the order of `tau / Ts` of every voltage step,
//! which the loop analysis shows destabilises the compensated loop.
//!
//! # Loop delay
//!
//! With a loop delay `delay` (`loop.delay_s`, set by
//! [`DisturbanceObserver::with_delay`]) a command acts `delay` after the sample
//! it answers, so over the period that just ended the rig had the command before
//! last, `v_cmd(k-2)`, for the first `delay` and `v_cmd(k-1)` for the rest. The
//! prediction uses both, through the zero-order hold with a fractional input
//! delay of [`AmplifiedMechanics::zoh_delayed`] (the previous command is the
//! augmented state). The loop analysis models the same delay.

use nalgebra::Vector2;

use crate::discrete::{AmplifiedMechanics, Mechanics};
use crate::filter::VelocityEstimator;
use crate::params::{ObserverModelParams, PlantParams, SmcGains};
use crate::smc::IncrementalSmc;

/// What the observer yields each period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ObserverOutput {
    /// Estimated position `x_hat` in m.
    pub x_hat_m: f64,
    /// Observer control `u_c` in V: the disturbance in volts, `F_d / T_N`.
    pub u_c_v: f64,
    /// Estimated lumped disturbance `F_d_hat = T_N u_c` in N.
    pub f_d_hat_n: f64,
    /// Sliding variable `sigma = (x - x_hat)' + C (x - x_hat)` in m/s.
    pub sigma_m_per_s: f64,
}

/// The discrete sliding-mode disturbance observer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DisturbanceObserver {
    mech: Mechanics,
    voltage_gain: Vector2<f64>,
    command_gain: Vector2<f64>,
    delayed_command_gain: Vector2<f64>,
    last_v: f64,
    previous_command_v: f64,
    nominal_amplifier_tau_s: f64,
    sample_time_s: f64,
    nominal: PlantParams,
    transformer_ratio_n_per_v: f64,
    c: f64,
    /// `C + g / Ts` of the velocity estimator ([`VelocityEstimator::sigma_started`]).
    c_plus: f64,
    law: IncrementalSmc,
    velocity: VelocityEstimator,
    state: AlignedState,
    started: bool,
    rebuild: Option<Rebuild>,
    /// The model's input over the period that just ended besides `v`: the
    /// law's output plus the prior (a stiffened observer's).
    model_u: f64,
    /// Whether the observer runs with a prior (`update_with_prior`).
    with_prior: bool,
}

/// The model's state `[x_hat, v_hat]`, on a 16-byte boundary. The step
/// stores it as one 16-byte vector and reads it back the next period; at an
/// address 8 past a 16-byte boundary that store can straddle two cache lines,
/// which the next period's loads of it then wait out (about 10 % of the step
/// where the kernel lands so: `examples/align_time.rs`, docs/benchmarks.md,
/// "eighth pass"). Aligned, it makes the observer and the kernel 16-byte
/// aligned, so that no placement of a kernel splits it.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(16))]
struct AlignedState(Vector2<f64>);

/// How a stiffened observer rebuilds `u_c` from its law's output `u'` and the
/// measurements: `u_c = voltage v + position x + ratio u'`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Rebuild {
    voltage: f64,
    position: f64,
    ratio: f64,
    /// `1 / ratio`, so that the prior's rewriting multiplies instead of dividing.
    inv_ratio: f64,
}

/// Largest `|u_c|` the observer accumulates, in V (anti-windup bound).
pub const U_C_LIMIT_V: f64 = 1.0e4;

impl DisturbanceObserver {
    /// An observer of the nominal model `nominal` behind an amplifier of lag
    /// `amplifier_tau_s`, with gains `gains`, sampled every `sample_time_s`, with
    /// the velocity filter at `velocity_cutoff_hz`.
    pub fn new(
        nominal: PlantParams,
        amplifier_tau_s: f64,
        gains: SmcGains,
        sample_time_s: f64,
        velocity_cutoff_hz: f64,
    ) -> Self {
        let amp = AmplifiedMechanics::zoh(&nominal, amplifier_tau_s, sample_time_s);
        let velocity = VelocityEstimator::new(velocity_cutoff_hz, sample_time_s);
        Self {
            mech: Mechanics::zoh(&nominal, sample_time_s),
            voltage_gain: Vector2::new(amp.phi[(0, 2)], amp.phi[(1, 2)]),
            command_gain: Vector2::new(amp.gamma[0], amp.gamma[1]),
            delayed_command_gain: Vector2::zeros(),
            last_v: 0.0,
            previous_command_v: 0.0,
            nominal_amplifier_tau_s: amplifier_tau_s,
            sample_time_s,
            nominal,
            transformer_ratio_n_per_v: nominal.transformer_ratio_n_per_v,
            c: gains.c,
            c_plus: gains.c + velocity.gain_per_ts(),
            law: IncrementalSmc::new(gains, sample_time_s, -U_C_LIMIT_V, U_C_LIMIT_V),
            velocity,
            state: AlignedState(Vector2::zeros()),
            started: false,
            rebuild: None,
            model_u: 0.0,
            with_prior: false,
        }
    }

    /// An observer whose model is the nominal model stiffened by the hysteresis
    /// at `model` (see [`ObserverModelParams`]): it runs (9) with
    /// `k' = k + T^2/den`, `T' = T (1 - C/den)`, its law drives `x_hat` to `x`
    /// with `u'`, and it yields `u_c = (C v + T x)/den + (T'/T) u'`, so that
    /// `T_N u_c` is the lumped disturbance `F_d` of (8) as with the nominal model.
    pub fn stiffened(
        nominal: PlantParams,
        model: &ObserverModelParams,
        amplifier_tau_s: f64,
        gains: SmcGains,
        sample_time_s: f64,
        velocity_cutoff_hz: f64,
    ) -> Self {
        let stiff = model.stiffened(&nominal);
        let den = model.small_signal_den_f;
        let mut obs = Self::new(stiff, amplifier_tau_s, gains, sample_time_s, velocity_cutoff_hz);
        let t = nominal.transformer_ratio_n_per_v;
        let ratio = stiff.transformer_ratio_n_per_v / t;
        obs.rebuild =
            Some(Rebuild { voltage: nominal.capacitance_f / den, position: t / den, ratio, inv_ratio: 1.0 / ratio });
        obs.transformer_ratio_n_per_v = t;
        obs
    }

    /// The same observer for a rig whose commands take effect `delay_s` after
    /// the sample (`0 <= delay_s <= sample_time_s`, clamped): the prediction
    /// holds the previous command for the first `delay_s` of each period.
    pub fn with_delay(mut self, delay_s: f64) -> Self {
        let amp =
            AmplifiedMechanics::zoh_delayed(&self.nominal, self.nominal_amplifier_tau_s, self.sample_time_s, delay_s);
        self.command_gain = Vector2::new(amp.gamma[0], amp.gamma[1]);
        self.delayed_command_gain = Vector2::new(amp.gamma_delayed[0], amp.gamma_delayed[1]);
        self
    }

    /// Forgets the state; the next update starts at the measurement.
    pub fn reset(&mut self) {
        self.started = false;
        self.law.reset_to(0.0);
        self.model_u = 0.0;
        self.velocity.reset();
        self.state = AlignedState(Vector2::zeros());
    }

    /// Starts from a given estimate instead of the first measurement (used to
    /// test convergence from a mismatch).
    pub fn start_at(&mut self, x_hat_m: f64, u_c_v: f64, v_v: f64) {
        self.state = AlignedState(Vector2::new(x_hat_m, 0.0));
        self.last_v = v_v;
        self.previous_command_v = v_v;
        self.law.reset_to(u_c_v);
        self.model_u = u_c_v;
        self.velocity.reset();
        self.started = true;
    }

    /// One period: measured position `x_m` and amplifier voltage `v_v`, and the
    /// command `last_command_v` the kernel issued one period ago (the one before
    /// it, for the delay, is remembered from the previous call).
    #[inline]
    pub fn update(&mut self, x_m: f64, v_v: f64, last_command_v: f64) -> ObserverOutput {
        if self.started {
            self.predict(v_v, last_command_v);
        } else {
            self.previous_command_v = last_command_v;
            self.last_v = v_v;
            // Bumpless start: the model at the measurement, at rest, and u_c at
            // the static disturbance v - k x / T.
            self.started = true;
            self.state = AlignedState(Vector2::new(x_m, 0.0));
            // With a prior (`update_with_prior`) the prior carries that value.
            let u0 = if self.with_prior {
                0.0
            } else {
                v_v - self.nominal.stiffness_n_per_m / self.nominal.transformer_ratio_n_per_v * x_m
            };
            self.law.reset_to(u0);
        }
        let e = x_m - self.state.0[0];
        if self.velocity.started() && self.law.started() {
            // The arithmetic of `update_started`.
            let sigma = self.velocity.sigma_started(e, self.c_plus);
            let u = self.law.update_started(sigma, -1.0);
            return self.output(x_m, v_v, sigma, u);
        }
        let sigma = self.velocity.update(e) + self.c * e;
        let u = self.law.update(sigma, -1.0);
        self.output(x_m, v_v, sigma, u)
    }

    /// [`DisturbanceObserver::update`] of an observer that has started
    /// ([`DisturbanceObserver::started`]; the kernel's step once every filter
    /// has started): the same arithmetic without the tests.
    #[inline(always)]
    pub(crate) fn update_started(&mut self, x_m: f64, v_v: f64, last_command_v: f64) -> ObserverOutput {
        self.predict(v_v, last_command_v);
        let e = x_m - self.state.0[0];
        let sigma = self.velocity.sigma_started(e, self.c_plus);
        let u = self.law.update_started(sigma, -1.0);
        self.output(x_m, v_v, sigma, u)
    }

    /// Whether the observer, its velocity estimator and its law have started.
    pub(crate) fn started(&self) -> bool {
        self.started && self.velocity.started() && self.law.started()
    }

    /// The model over the period that just ended (see the module's "Timing").
    #[inline(always)]
    fn predict(&mut self, v_v: f64, last_command_v: f64) {
        // Summed as a tree (two sums deep after the products, not four).
        let inputs = (self.voltage_gain * self.last_v + self.command_gain * last_command_v)
            + (self.delayed_command_gain * self.previous_command_v - self.mech.gamma * self.model_u);
        self.state = AlignedState(self.mech.phi * self.state.0 + inputs);
        self.last_v = v_v;
        self.previous_command_v = last_command_v;
    }

    /// Remembers the law's output `u` as the model's input and forms the outputs.
    #[inline(always)]
    fn output(&mut self, x_m: f64, v_v: f64, sigma: f64, u: f64) -> ObserverOutput {
        self.model_u = u;
        let u_c = match self.rebuild {
            Some(r) => r.voltage * v_v + r.position * x_m + r.ratio * u,
            None => u,
        };
        ObserverOutput {
            x_hat_m: self.state.0[0],
            u_c_v: u_c,
            f_d_hat_n: self.transformer_ratio_n_per_v * u_c,
            sigma_m_per_s: sigma,
        }
    }
}

impl DisturbanceObserver {
    /// One period of a stiffened observer with a prior estimate `prior_u_c_v`
    /// of `u_c` (in V, e.g. the nominal observer's, low-passed): the model's
    /// input is the prior rewritten for the stiffened model,
    /// `(prior - (C v + T x)/den) / (T'/T)`, plus the law's output `u''`, so the
    /// law only tracks the prior's error and `u_c = prior + (T'/T) u''`. On an
    /// observer of the nominal model the prior is added as it is.
    #[inline]
    pub fn update_with_prior(&mut self, x_m: f64, v_v: f64, last_command_v: f64, prior_u_c_v: f64) -> ObserverOutput {
        self.with_prior = true;
        let out = self.update(x_m, v_v, last_command_v);
        self.apply_prior(out, x_m, v_v, prior_u_c_v)
    }

    /// [`DisturbanceObserver::update_with_prior`] of an observer that has
    /// started with a prior (as [`DisturbanceObserver::update_started`]).
    #[inline(always)]
    pub(crate) fn update_with_prior_started(
        &mut self,
        x_m: f64,
        v_v: f64,
        last_command_v: f64,
        prior_u_c_v: f64,
    ) -> ObserverOutput {
        let out = self.update_started(x_m, v_v, last_command_v);
        self.apply_prior(out, x_m, v_v, prior_u_c_v)
    }

    /// Whether the observer has started ([`DisturbanceObserver::started`]) with a prior.
    pub(crate) fn started_with_prior(&self) -> bool {
        self.with_prior && self.started()
    }

    #[inline(always)]
    fn apply_prior(&mut self, mut out: ObserverOutput, x_m: f64, v_v: f64, prior_u_c_v: f64) -> ObserverOutput {
        let (prior, ratio) = match self.rebuild {
            // `/ ratio` as `* (1 / ratio)`: a division less on the chain from
            // one period's u_c to the next period's model (within an ulp or so).
            Some(r) => ((prior_u_c_v - r.voltage * v_v - r.position * x_m) * r.inv_ratio, r.ratio),
            None => (prior_u_c_v, 1.0),
        };
        // update() set model_u to the law's output and u_c to its rebuild.
        self.model_u += prior;
        out.u_c_v = prior_u_c_v + ratio * self.law.output();
        out.f_d_hat_n = self.transformer_ratio_n_per_v * out.u_c_v;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nominal() -> PlantParams {
        crate::params::REFERENCE_PLANT
    }

    fn gains() -> SmcGains {
        crate::defaults::OBSERVER
    }

    /// The state that the step stores as one 16-byte vector sits on a 16-byte
    /// boundary of every observer, and an observer on one of its container's:
    /// no placement splits it across two cache lines (`AlignedState`).
    #[test]
    fn state_is_on_a_16_byte_boundary() {
        assert_eq!(core::mem::align_of::<AlignedState>(), 16);
        assert!(core::mem::align_of::<DisturbanceObserver>() >= 16);
        assert_eq!(core::mem::offset_of!(DisturbanceObserver, state) % 16, 0);
        let obs = DisturbanceObserver::new(nominal(), 1e-4, gains(), 1e-4, 2_000.0);
        assert_eq!(core::ptr::from_ref(&obs.state) as usize % 16, 0);
    }

    /// Run the observer on a plant that equals the nominal model plus a constant
    /// disturbance, starting 1 um off; return the error history.
    fn run(sign_ok: bool) -> (f64, f64, f64) {
        let ts = 1e-4;
        let p = nominal();
        let mech = Mechanics::zoh(&p, ts);
        let mut obs = DisturbanceObserver::new(p, 20e-6, gains(), ts, 1000.0);
        let disturbance_v = 12.0; // F_d = T * 12 V
        let v = 60.0;
        // Plant at its equilibrium for v and the disturbance.
        let x_eq = p.transformer_ratio_n_per_v * (v - disturbance_v) / p.stiffness_n_per_m;
        let mut s = Vector2::new(x_eq, 0.0);
        obs.start_at(x_eq + 1.0e-6, 0.0, v);
        if !sign_ok {
            // The sign of eq. (13) as printed: flip the law.
            let mut g = gains();
            g.k_u = -g.k_u;
            obs.law = IncrementalSmc::new(g, ts, -U_C_LIMIT_V, U_C_LIMIT_V);
        }
        let mut first = 0.0;
        let mut last = 0.0;
        let mut u_c = 0.0;
        for k in 0..2000 {
            s = mech.phi * s + mech.gamma * (v - disturbance_v);
            let out = obs.update(s[0], v, v);
            if k == 0 {
                first = (s[0] - out.x_hat_m).abs();
            }
            last = (s[0] - out.x_hat_m).abs();
            u_c = out.u_c_v;
        }
        (first, last, u_c)
    }

    #[test]
    fn observer_converges_from_mismatch() {
        let (first, last, u_c) = run(true);
        assert!(first > 0.5e-6, "starts off: {first}");
        assert!(last < 1e-12, "error decays: {last}");
        assert!((u_c - 12.0).abs() < 1e-6, "u_c recovers the disturbance: {u_c}");
        let (_, last_bad, _) = run(false);
        assert!(last_bad.is_nan() || last_bad >= 1e-6, "the opposite sign diverges: {last_bad}");
    }

    /// A stiffened observer on a rig that is its stiffened model plus a constant
    /// disturbance, started 1 um off and with a wrong prior: `x_hat` converges to
    /// `x` and `u_c = prior + (T'/T) u''` to the disturbance in the nominal model's
    /// volts, `(C v + T x)/den + (T'/T) delta`.
    #[test]
    fn stiffened_observer_with_a_prior_converges_to_the_disturbance() {
        let ts = 1e-4;
        let p = nominal();
        let model = ObserverModelParams {
            small_signal_den_f: 7.5e-6,
            c: 11060.0,
            d: 21550.0,
            k_u: 0.0045,
            blend_cutoff_hz: 600.0,
        };
        let stiff = model.stiffened(&p);
        let mech = Mechanics::zoh(&stiff, ts);
        let mut obs = DisturbanceObserver::stiffened(p, &model, 20e-6, model.gains(), ts, 2318.0);
        let (v, delta) = (60.0, 5.0);
        let x_eq = stiff.transformer_ratio_n_per_v * (v - delta) / stiff.stiffness_n_per_m;
        let den = model.small_signal_den_f;
        let ratio = stiff.transformer_ratio_n_per_v / p.transformer_ratio_n_per_v;
        let expected = (p.capacitance_f * v + p.transformer_ratio_n_per_v * x_eq) / den + ratio * delta;
        let mut s = Vector2::new(x_eq, 0.0);
        obs.start_at(x_eq + 1.0e-6, 0.0, v);
        let mut out = ObserverOutput::default();
        for _ in 0..4000 {
            s = mech.phi * s + mech.gamma * (v - delta);
            out = obs.update_with_prior(s[0], v, v, 0.0);
        }
        assert!((s[0] - out.x_hat_m).abs() < 1e-12, "x_hat converges: {}", s[0] - out.x_hat_m);
        assert!((out.u_c_v - expected).abs() < 1e-6, "u_c {} against {expected}", out.u_c_v);
        assert!((out.f_d_hat_n - p.transformer_ratio_n_per_v * expected).abs() < 1e-5);
    }
}
