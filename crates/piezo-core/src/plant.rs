//! The simulated rig: the plant of eqs. (1)-(7) behind a first-order amplifier
//! with voltage limits and DAC quantisation, an external force (prescribed, or a
//! spring contact), and position, force and voltage sensors with seeded noise and
//! ADC quantisation.
//!
//! # Integration scheme
//!
//! The state `[x, x', v, v_h]` (position, velocity, amplifier output, hysteresis
//! voltage; the charge follows from `q = C (v - v_h) + T x`) is integrated with the
//! classical fourth-order Runge-Kutta method over `simulator.substeps` equal
//! sub-steps of each control period, the command held over the period (zero-order
//! hold). The Duhem law (7) is solved for `v_h'` as in [`crate::duhem`]. At a
//! reversal the drive `r = C v' + T x'` changes sign: `v_h'` stays continuous
//! (zero from both sides) but its slope jumps, so the sub-step that contains the
//! reversal is only second-order accurate. Reversals are few (two per cycle of
//! the input), so the global error stays dominated by the smooth parts; the test
//! `default_substeps_agree_with_16x_finer` checks the default against 16x finer
//! sub-steps on every scenario of the reference file (within 1 nm). See
//! `docs/simulator.md`.

use rand_core::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::duhem::{Duhem, DuhemError};
use crate::kernel::Measurement;
use crate::params::{ParamError, RigParams};
use crate::reference::{Reference, Signal};

#[cfg(feature = "serde")]
use serde::Deserialize;

/// The force the environment applies to the stack (compressive positive).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(Deserialize), serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields))]
pub enum ExternalForce {
    /// No contact.
    #[default]
    None,
    /// A prescribed force `F_ext(t)` in N.
    Prescribed {
        /// The force signal in N.
        force_n: Reference,
    },
    /// A spring contact: `F_ext = k_env (x - x_c)` for `x > x_c`, else 0.
    Contact {
        /// Environment stiffness in N/m.
        stiffness_n_per_m: f64,
        /// Contact position `x_c` in m.
        position_m: f64,
    },
}

impl ExternalForce {
    /// The force in N at time `t_s` and position `x_m`.
    #[inline]
    pub fn force_n(&self, t_s: f64, x_m: f64) -> f64 {
        match self {
            ExternalForce::None => 0.0,
            ExternalForce::Prescribed { force_n } => force_n.sample(t_s).value,
            ExternalForce::Contact { stiffness_n_per_m, position_m } => {
                if x_m > *position_m {
                    stiffness_n_per_m * (x_m - position_m)
                } else {
                    0.0
                }
            }
        }
    }

    /// Checks the parameters.
    pub fn validate(&self) -> Result<(), ParamError> {
        match self {
            ExternalForce::None => Ok(()),
            ExternalForce::Prescribed { force_n } => force_n.validate("scenario.external_force.force_n"),
            ExternalForce::Contact { stiffness_n_per_m, position_m } => {
                crate::params::positive("scenario.external_force.stiffness_n_per_m", *stiffness_n_per_m)?;
                crate::params::finite("scenario.external_force.position_m", *position_m)
            }
        }
    }
}

/// Why the simulator stopped.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum SimError {
    /// The hysteresis model became ill-posed (paper-notes item 6).
    #[error("plant hysteresis: {0}")]
    Model(#[from] DuhemError),
    /// The command was NaN or infinite.
    #[error("command is not finite")]
    NonFiniteCommand,
    /// The state left the finite numbers (a parameter set far outside its bounds).
    #[error("plant state is not finite at t = {time_s} s")]
    NonFiniteState {
        /// Simulation time in s.
        time_s: f64,
    },
}

/// The true state of the plant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantState {
    /// Position `x` in m.
    pub x_m: f64,
    /// Velocity `x'` in m/s.
    pub v_m_per_s: f64,
    /// Amplifier output (voltage at the stack) `v` in V.
    pub voltage_v: f64,
    /// Hysteresis voltage `v_h` in V.
    pub v_h_v: f64,
}

impl PlantState {
    fn axpy(&self, h: f64, d: &PlantState) -> PlantState {
        PlantState {
            x_m: self.x_m + h * d.x_m,
            v_m_per_s: self.v_m_per_s + h * d.v_m_per_s,
            voltage_v: self.voltage_v + h * d.voltage_v,
            v_h_v: self.v_h_v + h * d.v_h_v,
        }
    }
}

/// Quantises `value` to `bits` over `[min, max]`, saturating at the ends.
#[inline]
pub fn quantise(value: f64, min: f64, max: f64, bits: u8) -> f64 {
    let levels = libm::exp2(f64::from(bits)) - 1.0;
    let lsb = (max - min) / levels;
    let clamped = value.clamp(min, max);
    min + libm::round((clamped - min) / lsb) * lsb
}

/// The simulated rig.
#[derive(Debug, Clone)]
pub struct SimulatedRig {
    params: RigParams,
    duhem: Duhem,
    environment: ExternalForce,
    state: PlantState,
    command_v: f64,
    time_s: f64,
    sequence: u32,
    rng: Xoshiro256PlusPlus,
    force_override: Option<f64>,
    inv_tau: f64,
    inv_mass: f64,
    min_denominator_f: f64,
}

impl SimulatedRig {
    /// A rig at rest at 0 V, with sensor noise seeded by `seed`.
    ///
    /// # Errors
    /// The first invalid parameter, by name.
    pub fn new(params: RigParams, environment: ExternalForce, seed: u64) -> Result<Self, ParamError> {
        params.validate()?;
        environment.validate()?;
        let p = params.plant;
        let v0 = params.amplifier.voltage_min_v.max(0.0).min(params.amplifier.voltage_max_v);
        let mut rig = Self {
            params,
            duhem: Duhem {
                params: p.hysteresis,
                capacitance_f: p.capacitance_f,
                transformer_ratio_n_per_v: p.transformer_ratio_n_per_v,
            },
            environment,
            state: PlantState::default(),
            command_v: v0,
            time_s: 0.0,
            sequence: 0,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
            force_override: None,
            inv_tau: 1.0 / params.amplifier.time_constant_s,
            inv_mass: 1.0 / p.mass_kg,
            min_denominator_f: crate::duhem::MIN_DENOMINATOR_FRACTION * (p.hysteresis.b_f + p.capacitance_f),
        };
        rig.state.voltage_v = v0;
        rig.state.x_m = (p.transformer_ratio_n_per_v * v0 - environment.force_n(0.0, 0.0)) / p.stiffness_n_per_m;
        Ok(rig)
    }

    /// The parameters.
    pub fn params(&self) -> &RigParams {
        &self.params
    }

    /// The true state.
    pub fn state(&self) -> &PlantState {
        &self.state
    }

    /// Simulation time in s.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// The true external force now, in N.
    pub fn external_force_n(&self) -> f64 {
        self.environment.force_n(self.time_s, self.state.x_m)
    }

    /// The true charge `q` now, in C.
    pub fn charge_c(&self) -> f64 {
        self.duhem.charge_c(self.state.voltage_v, self.state.v_h_v, self.state.x_m)
    }

    /// The command after the DAC: clamped to the amplifier range and quantised.
    #[inline]
    pub fn dac(&self, command_v: f64) -> f64 {
        let a = &self.params.amplifier;
        quantise(command_v, a.voltage_min_v, a.voltage_max_v, a.dac_bits)
    }

    /// The external force at `t` when it does not depend on the state (none,
    /// prescribed, or overridden); `None` for a contact.
    #[inline]
    fn time_force(&self, t: f64) -> Option<f64> {
        match (self.force_override, &self.environment) {
            (Some(f), _) => Some(f),
            (None, ExternalForce::None) => Some(0.0),
            (None, ExternalForce::Prescribed { force_n }) => Some(force_n.sample(t).value),
            (None, ExternalForce::Contact { .. }) => None,
        }
    }

    #[inline(always)]
    fn derivative(&self, s: &PlantState, f_time: Option<f64>, command_v: f64) -> Result<PlantState, DuhemError> {
        let p = &self.params.plant;
        let dv = (command_v - s.voltage_v) * self.inv_tau;
        let q = self.duhem.charge_c(s.voltage_v, s.v_h_v, s.x_m);
        let r = p.capacitance_f * dv + p.transformer_ratio_n_per_v * s.v_m_per_s;
        // Eq. (7) solved for v_h' (see crate::duhem); the state's finiteness is
        // checked once per sub-step by the caller.
        let dvh = if r == 0.0 {
            0.0
        } else {
            let sign = if r > 0.0 { 1.0 } else { -1.0 };
            let h = &p.hysteresis;
            let den = h.b_f + p.capacitance_f + h.alpha_per_v * sign * (h.a_f * s.v_h_v - q);
            if den <= self.min_denominator_f {
                return Err(DuhemError::IllPosed {
                    denominator_f: den,
                    limit_f: self.min_denominator_f,
                    v_h_v: s.v_h_v,
                    q_c: q,
                });
            }
            r / den
        };
        let f_ext = match f_time {
            Some(f) => f,
            None => self.environment.force_n(0.0, s.x_m),
        };
        let acc = (p.transformer_ratio_n_per_v * (s.voltage_v - s.v_h_v)
            - f_ext
            - p.damping_n_s_per_m * s.v_m_per_s
            - p.stiffness_n_per_m * s.x_m)
            * self.inv_mass;
        Ok(PlantState { x_m: s.v_m_per_s, v_m_per_s: acc, voltage_v: dv, v_h_v: dvh })
    }

    /// One classical Runge-Kutta step of length `h` from `s` at time `t`.
    #[inline(always)]
    fn rk4(&self, s: &PlantState, t: f64, h: f64, u: f64) -> Result<PlantState, DuhemError> {
        let (f0, f_mid, f1) = (self.time_force(t), self.time_force(t + 0.5 * h), self.time_force(t + h));
        let k1 = self.derivative(s, f0, u)?;
        let k2 = self.derivative(&s.axpy(0.5 * h, &k1), f_mid, u)?;
        let k3 = self.derivative(&s.axpy(0.5 * h, &k2), f_mid, u)?;
        let k4 = self.derivative(&s.axpy(h, &k3), f1, u)?;
        Ok(PlantState {
            x_m: s.x_m + h / 6.0 * (k1.x_m + 2.0 * k2.x_m + 2.0 * k3.x_m + k4.x_m),
            v_m_per_s: s.v_m_per_s + h / 6.0 * (k1.v_m_per_s + 2.0 * k2.v_m_per_s + 2.0 * k3.v_m_per_s + k4.v_m_per_s),
            voltage_v: s.voltage_v + h / 6.0 * (k1.voltage_v + 2.0 * k2.voltage_v + 2.0 * k3.voltage_v + k4.voltage_v),
            v_h_v: s.v_h_v + h / 6.0 * (k1.v_h_v + 2.0 * k2.v_h_v + 2.0 * k3.v_h_v + k4.v_h_v),
        })
    }

    /// Advances one period as [`SimulatedRig::advance`], with the external force
    /// held at `force_n` instead of the environment's (for model-based estimators).
    ///
    /// # Errors
    /// As [`SimulatedRig::advance`].
    pub fn advance_with_force(&mut self, command_v: f64, force_n: f64) -> Result<(), SimError> {
        self.force_override = Some(force_n);
        let r = self.advance(command_v);
        self.force_override = None;
        r
    }

    /// Advances one control period with `command_v` (before the DAC) held.
    ///
    /// # Errors
    /// A non-finite command, an ill-posed hysteresis state, or a non-finite state;
    /// the rig's state is left as it was before the failing sub-step.
    pub fn advance(&mut self, command_v: f64) -> Result<(), SimError> {
        if !command_v.is_finite() {
            return Err(SimError::NonFiniteCommand);
        }
        let u = self.dac(command_v);
        self.command_v = u;
        let n = self.params.simulator.substeps;
        let h = self.params.sample_time_s / f64::from(n);
        let t0 = self.time_s;
        for i in 0..n {
            let t = t0 + h * f64::from(i);
            let s = self.state;
            let next = self.rk4(&s, t, h, u)?;
            if !(next.x_m.is_finite()
                && next.v_m_per_s.is_finite()
                && next.voltage_v.is_finite()
                && next.v_h_v.is_finite())
            {
                return Err(SimError::NonFiniteState { time_s: t + h });
            }
            self.state = next;
        }
        self.time_s = t0 + self.params.sample_time_s;
        self.sequence = self.sequence.wrapping_add(1);
        Ok(())
    }

    fn noise(&mut self, rms: f64) -> f64 {
        if rms > 0.0 {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            rms * z
        } else {
            0.0
        }
    }

    /// Samples the sensors now (noise, saturation, quantisation).
    pub fn measure(&mut self) -> Measurement {
        let s = self.params.sensors;
        let a = self.params.amplifier;
        let x = self.state.x_m + self.noise(s.position.noise_rms_m);
        let f = self.external_force_n() + self.noise(s.force.noise_rms_n);
        let v = self.state.voltage_v + self.noise(s.voltage.noise_rms_v);
        Measurement {
            sequence: self.sequence,
            position_m: quantise(x, s.position.range_m[0], s.position.range_m[1], s.position.adc_bits),
            force_n: quantise(f, s.force.range_n[0], s.force.range_n[1], s.force.adc_bits),
            voltage_v: quantise(v, a.voltage_min_v, a.voltage_max_v, s.voltage.adc_bits),
        }
    }
}
