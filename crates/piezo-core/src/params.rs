//! Parameter sets: the rig (plant, amplifier, sensors), the nominal model the
//! observer believes, gains, filters, limits. SI units throughout; the unit is in
//! the field name wherever it is not obvious.
//!
//! Every parameter set has a `validate` method that names the offending field and
//! the reason. The kernel and the simulator only accept validated parameters.

#[cfg(feature = "serde")]
use serde::{Deserialize, Serialize};

/// A parameter that failed validation: which field, why, and the value seen.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("invalid parameter `{field}`: {reason} (got {})", Shown(*value))]
pub struct ParamError {
    /// Dotted path of the field, as in the TOML configuration (`plant.mass_kg`).
    pub field: &'static str,
    /// Why the value is rejected.
    pub reason: &'static str,
    /// The rejected value.
    pub value: f64,
}

/// A value as a person writes it: `0.0034`, `150`, `1e300`, `1e-300`, `NaN`, `inf`
/// (`{}` of an `f64` writes every digit of 1e300).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Shown(pub(crate) f64);

impl core::fmt::Display for Shown {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let v = self.0;
        if !v.is_finite() || v == 0.0 || (1e-4..1e6).contains(&v.abs()) {
            write!(f, "{v}")
        } else {
            write!(f, "{v:e}")
        }
    }
}

pub(crate) fn non_negative(field: &'static str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(ParamError { field, reason: "must be finite and >= 0", value })
    }
}

pub(crate) fn positive(field: &'static str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ParamError { field, reason: "must be finite and > 0", value })
    }
}

/// A range `[min, max]` of two values, checked each against `limit` and in order.
fn range(fields: [&'static str; 2], r: [f64; 2], limit: Limit) -> Result<(), ParamError> {
    limit.check(fields[0], r[0])?;
    limit.check(fields[1], r[1])?;
    if r[1] > r[0] {
        Ok(())
    } else {
        Err(ParamError { field: fields[0], reason: "the lower bound must be below the upper bound", value: r[0] })
    }
}

/// The valid interval of a value: finite, `>= min` (`> min` when `min_open`) and
/// `<= max`. The bounds are physical limits wide enough for any piezo stack
/// actuator from micro-positioners to large stacks; they also keep every
/// computation finite (docs/config.md, "Valid ranges").
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Limit {
    pub(crate) min: f64,
    pub(crate) min_open: bool,
    pub(crate) max: f64,
    /// The rule in words, with the unit.
    pub(crate) reason: &'static str,
}

impl Limit {
    pub(crate) const fn closed(min: f64, max: f64, reason: &'static str) -> Self {
        Self { min, min_open: false, max, reason }
    }

    pub(crate) const fn open(min: f64, max: f64, reason: &'static str) -> Self {
        Self { min, min_open: true, max, reason }
    }

    /// `Ok` when `value` lies in the interval, else the error naming `field`.
    pub(crate) fn check(&self, field: &'static str, value: f64) -> Result<(), ParamError> {
        let low_ok = if self.min_open { value > self.min } else { value >= self.min };
        if value.is_finite() && low_ok && value <= self.max {
            Ok(())
        } else {
            Err(ParamError { field, reason: self.reason, value })
        }
    }
}

/// The documented limits of every value (docs/config.md, "Valid ranges").
pub(crate) mod limit {
    use super::Limit;

    pub(crate) const MASS_KG: Limit = Limit::closed(1e-9, 1e3, "must be finite, between 1e-9 and 1e3 kg");
    pub(crate) const DAMPING: Limit = Limit::closed(0.0, 1e9, "must be finite, between 0 and 1e9 N s/m");
    pub(crate) const STIFFNESS: Limit = Limit::closed(1.0, 1e12, "must be finite, between 1 and 1e12 N/m");
    pub(crate) const TRANSFORMER: Limit = Limit::closed(1e-6, 1e4, "must be finite, between 1e-6 and 1e4 N/V");
    pub(crate) const CAPACITANCE: Limit = Limit::closed(1e-12, 1.0, "must be finite, between 1e-12 and 1 F");
    pub(crate) const ALPHA: Limit = Limit::closed(1e-9, 1e3, "must be finite, between 1e-9 and 1e3 1/V");
    pub(crate) const HYSTERESIS_F: Limit = Limit::closed(1e-15, 1.0, "must be finite, between 1e-15 and 1 F");
    pub(crate) const STEP_RELAXATION: Limit = Limit::closed(0.0, 1e3, "must be finite, between 0 and 1e3 1/V");
    pub(crate) const TIME_CONSTANT_S: Limit = Limit::closed(1e-9, 1.0, "must be finite, between 1e-9 and 1 s");
    pub(crate) const VOLTAGE_V: Limit = Limit::closed(-1e5, 1e5, "must be finite, between -1e5 and 1e5 V");
    pub(crate) const POSITION_M: Limit = Limit::closed(-1.0, 1.0, "must be finite, between -1 and 1 m");
    pub(crate) const FORCE_N: Limit = Limit::closed(-1e7, 1e7, "must be finite, between -1e7 and 1e7 N");
    pub(crate) const NOISE_M: Limit = Limit::closed(0.0, 1.0, "must be finite, between 0 and 1 m");
    pub(crate) const NOISE_N: Limit = Limit::closed(0.0, 1e7, "must be finite, between 0 and 1e7 N");
    pub(crate) const NOISE_V: Limit = Limit::closed(0.0, 1e5, "must be finite, between 0 and 1e5 V");
    pub(crate) const SAMPLE_TIME_S: Limit = Limit::closed(1e-7, 0.1, "must be finite, between 1e-7 and 0.1 s");
    pub(crate) const RATE_PER_S: Limit = Limit::closed(0.0, 1e9, "must be finite, between 0 and 1e9 1/s");
    pub(crate) const GAIN_K_U: Limit = Limit::open(0.0, 1e9, "must be finite, > 0 and at most 1e9");
    pub(crate) const SLEW_V_PER_S: Limit = Limit::open(0.0, 1e12, "must be finite, > 0 and at most 1e12 V/s");
    pub(crate) const ERROR_MAX_M: Limit = Limit::open(0.0, 1.0, "must be finite, > 0 and at most 1 m");
    pub(crate) const ERROR_MAX_N: Limit = Limit::open(0.0, 1e8, "must be finite, > 0 and at most 1e8 N");
    pub(crate) const CUTOFF_HZ: Limit = Limit::open(0.0, f64::MAX, "must be finite and > 0");
    pub(crate) const LEAD_S: Limit = Limit::closed(0.0, f64::MAX, "must be finite and >= 0");
    pub(crate) const STIFFNESS_ENV: Limit = Limit::open(0.0, 1e12, "must be finite, > 0 and at most 1e12 N/m");
    pub(crate) const PID_KP: Limit = Limit::closed(0.0, 1e12, "must be finite, between 0 and 1e12 V/m");
    pub(crate) const PID_KI: Limit = Limit::open(0.0, 1e18, "must be finite, > 0 and at most 1e18 V/(m s)");
    pub(crate) const PID_KD: Limit = Limit::closed(0.0, 1e9, "must be finite, between 0 and 1e9 V s/m");
    pub(crate) const NOTCH_DAMPING: Limit = Limit::open(0.0, 1e3, "must be finite, > 0 and at most 1e3");
    /// Times inside a reference (delays, holds, step times, periods), in s.
    pub(crate) const TIME_S: Limit = Limit::closed(0.0, 1e9, "must be finite, between 0 and 1e9 s");
    /// Durations of a ramp or sweep, in s.
    pub(crate) const SPAN_S: Limit = Limit::open(0.0, 1e9, "must be finite, > 0 and at most 1e9 s");
    pub(crate) const FREQUENCY_HZ: Limit = Limit::closed(0.0, 1e9, "must be finite, between 0 and 1e9 Hz");
    pub(crate) const PHASE_RAD: Limit = Limit::closed(-1e6, 1e6, "must be finite, between -1e6 and 1e6 rad");
    /// A level in V (open loop), m (position) or N (force); the widest of the three.
    pub(crate) const LEVEL: Limit = Limit::closed(-1e7, 1e7, "must be finite, between -1e7 and 1e7");
}

fn bits(field: &'static str, b: u8) -> Result<(), ParamError> {
    if (1..=32).contains(&b) {
        Ok(())
    } else {
        Err(ParamError { field, reason: "must be between 1 and 32", value: f64::from(b) })
    }
}

/// Parameters of the Duhem hysteresis model, eq. (7):
/// `dq/dt = alpha |dv_h/dt| (a v_h - q) + b dv_h/dt`.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct HysteresisParams {
    /// `alpha` in 1/V: how fast the loop saturates towards `q = a v_h`.
    pub alpha_per_v: f64,
    /// `a` in F: slope of the loop's centre line, `q_c / v_h,c`.
    pub a_f: f64,
    /// `b` in F: average slope of the loop.
    pub b_f: f64,
    /// Estimator only (`[nominal.hysteresis]`; must be 0 in `[plant.hysteresis]`):
    /// relaxation of `v_h` towards the centre line `a v_h = q` per volt of voltage
    /// step, in 1/V. Each command step rings the stack's mode and the Duhem law
    /// ratchets on the charge reversals inside the period, which samples cannot
    /// see; this term stands for it (docs/simulator.md, `examples/identify.rs`).
    #[cfg_attr(feature = "serde", serde(default))]
    pub step_relaxation_per_v: f64,
}

impl HysteresisParams {
    /// Checks each field; `prefix` is the table the set was read from.
    pub fn validate(&self, prefix: Prefix) -> Result<(), ParamError> {
        match prefix {
            Prefix::Plant if self.step_relaxation_per_v != 0.0 => {
                return Err(ParamError {
                    field: "plant.hysteresis.step_relaxation_per_v",
                    reason:
                        "is an estimator parameter: set it in [nominal.hysteresis] (the plant simulates the ratchet)",
                    value: self.step_relaxation_per_v,
                });
            }
            _ => {
                limit::STEP_RELAXATION.check("nominal.hysteresis.step_relaxation_per_v", self.step_relaxation_per_v)?
            }
        }
        limit::ALPHA
            .check(prefix.pick("plant.hysteresis.alpha_per_v", "nominal.hysteresis.alpha_per_v"), self.alpha_per_v)?;
        limit::HYSTERESIS_F.check(prefix.pick("plant.hysteresis.a_f", "nominal.hysteresis.a_f"), self.a_f)?;
        limit::HYSTERESIS_F.check(prefix.pick("plant.hysteresis.b_f", "nominal.hysteresis.b_f"), self.b_f)
    }
}

/// Which table a shared parameter type was read from, for error messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prefix {
    /// `[plant]`: the simulated rig.
    Plant,
    /// `[nominal]`: the model the observer and controller believe.
    Nominal,
}

impl Prefix {
    fn pick(self, plant: &'static str, nominal: &'static str) -> &'static str {
        match self {
            Prefix::Plant => plant,
            Prefix::Nominal => nominal,
        }
    }
}

/// The electromechanical model of the stack, eqs. (1)-(7).
///
/// `m x'' + c x' + k x = T (v - v_h) - F_ext`, `q = C (v - v_h) + T x`, and the
/// Duhem law (7) between `v_h` and `q`. `F_ext` is the compressive force the
/// environment applies (positive opposes extension).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct PlantParams {
    /// Equivalent moving mass `m` in kg.
    pub mass_kg: f64,
    /// Equivalent damping `c` in N s/m.
    pub damping_n_s_per_m: f64,
    /// Equivalent stiffness `k` in N/m.
    pub stiffness_n_per_m: f64,
    /// Electromechanical transformer ratio `T` in N/V (equally C/m).
    pub transformer_ratio_n_per_v: f64,
    /// Linear capacitance `C` in F, eq. (3).
    pub capacitance_f: f64,
    /// Duhem hysteresis parameters, eq. (7).
    pub hysteresis: HysteresisParams,
}

impl PlantParams {
    /// Checks each field; `prefix` is the table the set was read from.
    pub fn validate(&self, prefix: Prefix) -> Result<(), ParamError> {
        limit::MASS_KG.check(prefix.pick("plant.mass_kg", "nominal.mass_kg"), self.mass_kg)?;
        limit::DAMPING
            .check(prefix.pick("plant.damping_n_s_per_m", "nominal.damping_n_s_per_m"), self.damping_n_s_per_m)?;
        limit::STIFFNESS
            .check(prefix.pick("plant.stiffness_n_per_m", "nominal.stiffness_n_per_m"), self.stiffness_n_per_m)?;
        limit::TRANSFORMER.check(
            prefix.pick("plant.transformer_ratio_n_per_v", "nominal.transformer_ratio_n_per_v"),
            self.transformer_ratio_n_per_v,
        )?;
        limit::CAPACITANCE.check(prefix.pick("plant.capacitance_f", "nominal.capacitance_f"), self.capacitance_f)?;
        self.hysteresis.validate(prefix)
    }

    /// Undamped natural frequency of the mechanical part in rad/s.
    pub fn natural_frequency_rad_s(&self) -> f64 {
        libm::sqrt(self.stiffness_n_per_m / self.mass_kg)
    }
}

/// The power amplifier: a first-order lag with output limits and a DAC in front.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct AmplifierParams {
    /// Small-signal time constant of the amplifier into the stack, in s.
    pub time_constant_s: f64,
    /// Lowest output voltage in V.
    pub voltage_min_v: f64,
    /// Highest output voltage in V.
    pub voltage_max_v: f64,
    /// DAC resolution of the command over `[voltage_min_v, voltage_max_v]`.
    pub dac_bits: u8,
}

impl AmplifierParams {
    /// Checks each field.
    pub fn validate(&self) -> Result<(), ParamError> {
        limit::TIME_CONSTANT_S.check("amplifier.time_constant_s", self.time_constant_s)?;
        limit::VOLTAGE_V.check("amplifier.voltage_min_v", self.voltage_min_v)?;
        limit::VOLTAGE_V.check("amplifier.voltage_max_v", self.voltage_max_v)?;
        if self.voltage_min_v >= self.voltage_max_v {
            return Err(ParamError {
                field: "amplifier.voltage_min_v",
                reason: "must be below amplifier.voltage_max_v",
                value: self.voltage_min_v,
            });
        }
        bits("amplifier.dac_bits", self.dac_bits)
    }
}

/// The strain-gauge position sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct PositionSensorParams {
    /// White noise, rms per sample, in m.
    pub noise_rms_m: f64,
    /// Measurable range `[min, max]` in m; readings saturate outside it.
    pub range_m: [f64; 2],
    /// ADC resolution over the range.
    pub adc_bits: u8,
}

/// The load cell against the actuator.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct ForceSensorParams {
    /// White noise, rms per sample, in N.
    pub noise_rms_n: f64,
    /// Measurable range `[min, max]` in N.
    pub range_n: [f64; 2],
    /// ADC resolution over the range.
    pub adc_bits: u8,
}

/// The monitor of the amplifier's output voltage.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields, default))]
pub struct VoltageSensorParams {
    /// White noise, rms per sample, in V.
    pub noise_rms_v: f64,
    /// ADC resolution over the amplifier range.
    pub adc_bits: u8,
}

impl Default for VoltageSensorParams {
    fn default() -> Self {
        Self { noise_rms_v: 0.0, adc_bits: 16 }
    }
}

/// All sensors of the rig.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct SensorParams {
    /// Position sensor.
    pub position: PositionSensorParams,
    /// Force sensor.
    pub force: ForceSensorParams,
    /// Amplifier voltage monitor (defaults: noise-free, 16 bit).
    #[cfg_attr(feature = "serde", serde(default))]
    pub voltage: VoltageSensorParams,
}

impl SensorParams {
    /// Checks each field.
    pub fn validate(&self) -> Result<(), ParamError> {
        limit::NOISE_M.check("sensors.position.noise_rms_m", self.position.noise_rms_m)?;
        range(
            ["sensors.position.range_m[0]", "sensors.position.range_m[1]"],
            self.position.range_m,
            limit::POSITION_M,
        )?;
        bits("sensors.position.adc_bits", self.position.adc_bits)?;
        limit::NOISE_N.check("sensors.force.noise_rms_n", self.force.noise_rms_n)?;
        range(["sensors.force.range_n[0]", "sensors.force.range_n[1]"], self.force.range_n, limit::FORCE_N)?;
        bits("sensors.force.adc_bits", self.force.adc_bits)?;
        limit::NOISE_V.check("sensors.voltage.noise_rms_v", self.voltage.noise_rms_v)?;
        bits("sensors.voltage.adc_bits", self.voltage.adc_bits)
    }
}

/// Gains of one incremental sliding-mode law, eq. (14):
/// `u(k) = u(k-1) + k_u (d sigma(k) + (sigma(k) - sigma(k-1)) / Ts)` on the
/// manifold `sigma = e' + c e`.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct SmcGains {
    /// `C` in 1/s: slope of the sliding manifold.
    pub c: f64,
    /// `D` in 1/s: the reaching rate, `sigma' = -D sigma`.
    pub d: f64,
    /// `K_u`: gain of the increment, in V per unit of `sigma` times s
    /// (V s^2/m for position, V s/N for force). See `docs/gains.md`.
    pub k_u: f64,
}

impl SmcGains {
    /// Checks each field; `table` names the configuration table.
    pub fn validate(&self, table: GainTable) -> Result<(), ParamError> {
        let (c, d, k) = match table {
            GainTable::Observer => ("observer.c", "observer.d", "observer.k_u"),
            GainTable::Controller => ("controller.c", "controller.d", "controller.k_u"),
            GainTable::ForceController => ("force_controller.c", "force_controller.d", "force_controller.k_u"),
            GainTable::LearningController => {
                ("learning.controller.c", "learning.controller.d", "learning.controller.k_u")
            }
            GainTable::ObserverModel => ("observer_model.c", "observer_model.d", "observer_model.k_u"),
        };
        limit::RATE_PER_S.check(c, self.c)?;
        limit::RATE_PER_S.check(d, self.d)?;
        limit::GAIN_K_U.check(k, self.k_u)
    }
}

/// Which gain table a [`SmcGains`] was read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GainTable {
    /// `[observer]`
    Observer,
    /// `[controller]`
    Controller,
    /// `[force_controller]`
    ForceController,
    /// `[learning.controller]`
    LearningController,
    /// `[observer_model]`
    ObserverModel,
}

/// Measurement filtering: the paper's "cut-off filter" and the velocity estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields, default))]
pub struct FilterParams {
    /// Cut-off of the first-order low-pass on the velocity estimate, in Hz
    /// (the velocity is the backward difference of the signal, then low-passed).
    pub velocity_cutoff_hz: f64,
    /// Cut-off of the first-order low-pass on the position that drives the
    /// hysteresis estimator, in Hz.
    pub hysteresis_input_cutoff_hz: f64,
    /// Cut-off of the first-order low-pass on `u_c` before it is added to the
    /// command (the compensation's Q-filter), in Hz. The observer itself and the
    /// estimates use the unfiltered `u_c`. In open loop and force mode.
    pub compensation_cutoff_hz: f64,
    /// Cut-off of the Q-filter in position mode, in Hz: there the compensation
    /// loop is coupled with the position loop, and a lower cut-off keeps that
    /// loop damped on the hysteretic (small-signal) plant (`docs/gains.md`).
    pub position_compensation_cutoff_hz: f64,
    /// Lead added to the Q-filtered `u_c`, in s: the compensation is
    /// `Q u_c + lead * slope(Q u_c)`, cancelling part of the Q-filter's and the
    /// observer's lag (0: no lead). Part of the loop analysis.
    pub compensation_lead_s: f64,
    /// Cut-off of the first-order low-pass on the slope in the compensation
    /// lead, in Hz (the slope is the backward difference of `Q u_c`, low-passed).
    pub compensation_lead_cutoff_hz: f64,
}

impl Default for FilterParams {
    /// The documented defaults ([`crate::defaults::FILTER`]).
    fn default() -> Self {
        crate::defaults::FILTER
    }
}

impl FilterParams {
    /// Checks each field against the sampling rate.
    pub fn validate(&self, sample_time_s: f64) -> Result<(), ParamError> {
        limit::CUTOFF_HZ.check("filter.velocity_cutoff_hz", self.velocity_cutoff_hz)?;
        limit::CUTOFF_HZ.check("filter.hysteresis_input_cutoff_hz", self.hysteresis_input_cutoff_hz)?;
        limit::CUTOFF_HZ.check("filter.compensation_cutoff_hz", self.compensation_cutoff_hz)?;
        limit::CUTOFF_HZ.check("filter.position_compensation_cutoff_hz", self.position_compensation_cutoff_hz)?;
        limit::CUTOFF_HZ.check("filter.compensation_lead_cutoff_hz", self.compensation_lead_cutoff_hz)?;
        limit::LEAD_S.check("filter.compensation_lead_s", self.compensation_lead_s)?;
        if self.compensation_lead_s > sample_time_s * 100.0 {
            return Err(ParamError {
                field: "filter.compensation_lead_s",
                reason: "must be at most 100 x loop.sample_time_s",
                value: self.compensation_lead_s,
            });
        }
        let nyquist = 0.5 / sample_time_s;
        if self.velocity_cutoff_hz >= nyquist {
            return Err(ParamError {
                field: "filter.velocity_cutoff_hz",
                reason: "must be below the Nyquist frequency 0.5 / loop.sample_time_s",
                value: self.velocity_cutoff_hz,
            });
        }
        if self.compensation_cutoff_hz >= nyquist {
            return Err(ParamError {
                field: "filter.compensation_cutoff_hz",
                reason: "must be below the Nyquist frequency 0.5 / loop.sample_time_s",
                value: self.compensation_cutoff_hz,
            });
        }
        for (field, value) in [
            ("filter.position_compensation_cutoff_hz", self.position_compensation_cutoff_hz),
            ("filter.compensation_lead_cutoff_hz", self.compensation_lead_cutoff_hz),
        ] {
            if value >= nyquist {
                return Err(ParamError {
                    field,
                    reason: "must be below the Nyquist frequency 0.5 / loop.sample_time_s",
                    value,
                });
            }
        }
        if self.hysteresis_input_cutoff_hz >= nyquist {
            return Err(ParamError {
                field: "filter.hysteresis_input_cutoff_hz",
                reason: "must be below the Nyquist frequency 0.5 / loop.sample_time_s",
                value: self.hysteresis_input_cutoff_hz,
            });
        }
        Ok(())
    }
}

/// Limits and safety checks applied inside every step.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields, default))]
pub struct LimitsParams {
    /// Largest change of the commanded voltage, in V/s.
    pub slew_rate_v_per_s: f64,
    /// Largest tolerated `|x_ref - x|` in position mode, in m.
    pub following_error_max_m: f64,
    /// Largest tolerated `|F_ref - F_ext_hat|` in force mode, in N.
    pub force_error_max_n: f64,
    /// Output driven to, and held, once a fault latches, in V.
    pub safe_voltage_v: f64,
    /// A measurement whose sequence number has not advanced for this many
    /// periods is stale.
    pub stale_after_periods: u32,
}

impl LimitsParams {
    /// Checks each field against the amplifier range.
    pub fn validate(&self, amp: &AmplifierParams) -> Result<(), ParamError> {
        limit::SLEW_V_PER_S.check("limits.slew_rate_v_per_s", self.slew_rate_v_per_s)?;
        limit::ERROR_MAX_M.check("limits.following_error_max_m", self.following_error_max_m)?;
        limit::ERROR_MAX_N.check("limits.force_error_max_n", self.force_error_max_n)?;
        limit::VOLTAGE_V.check("limits.safe_voltage_v", self.safe_voltage_v)?;
        if self.safe_voltage_v < amp.voltage_min_v || self.safe_voltage_v > amp.voltage_max_v {
            return Err(ParamError {
                field: "limits.safe_voltage_v",
                reason: "must lie inside [amplifier.voltage_min_v, amplifier.voltage_max_v]",
                value: self.safe_voltage_v,
            });
        }
        if self.stale_after_periods == 0 {
            return Err(ParamError { field: "limits.stale_after_periods", reason: "must be >= 1", value: 0.0 });
        }
        Ok(())
    }
}

impl Default for LimitsParams {
    fn default() -> Self {
        Self {
            slew_rate_v_per_s: 1.0e4,
            following_error_max_m: 5.0e-6,
            force_error_max_n: 200.0,
            safe_voltage_v: 0.0,
            stale_after_periods: 3,
        }
    }
}

/// Settings of the plant simulator.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields, default))]
pub struct SimulatorParams {
    /// The simulator's time unit `Ts / substeps`: the longest Runge-Kutta
    /// sub-step, and the spacing of a Taylor step's checks for a reversal
    /// (`docs/simulator.md`).
    pub substeps: u32,
    /// How the mechanics are integrated between reversals of the hysteresis
    /// (`simulator.scheme`, `docs/simulator.md`).
    pub scheme: Scheme,
}

impl Default for SimulatorParams {
    fn default() -> Self {
        Self { substeps: DEFAULT_SUBSTEPS, scheme: Scheme::Exponential }
    }
}

/// The simulator's integration scheme for the mechanics (`simulator.scheme`,
/// `docs/simulator.md`, "Schemes").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(rename_all = "snake_case"))]
pub enum Scheme {
    /// `"runge_kutta"`: Butcher's sixth-order Runge-Kutta sub-steps of at
    /// most `Ts / substeps` everywhere.
    RungeKutta,
    /// `"taylor"`: between reversals, without a contact or a prescribed force of
    /// the environment, Taylor steps of the position as long as their estimate
    /// allows; the Runge-Kutta sub-steps elsewhere.
    Taylor,
    /// `"exponential"` (the default): between reversals, without a contact, a prescribed
    /// force of the environment or a force ramp, one closed-form step of the
    /// mechanics on the branch to second order per segment between reversals
    /// (as long as the branch's estimate allows); the Runge-Kutta sub-steps
    /// elsewhere.
    #[default]
    Exponential,
}

impl Scheme {
    /// Lower-case name, as in configuration files.
    pub const fn name(self) -> &'static str {
        match self {
            Scheme::RungeKutta => "runge_kutta",
            Scheme::Taylor => "taylor",
            Scheme::Exponential => "exponential",
        }
    }

    /// The scheme of a lower-case name ([`Scheme::name`]), None for another.
    pub fn from_name(name: &str) -> Option<Self> {
        [Scheme::RungeKutta, Scheme::Taylor, Scheme::Exponential].into_iter().find(|s| s.name() == name)
    }
}

/// The simulator's default sub-steps per control period (see `docs/simulator.md`).
pub const DEFAULT_SUBSTEPS: u32 = 13;

impl SimulatorParams {
    /// Checks each field.
    pub fn validate(&self) -> Result<(), ParamError> {
        if (1..=10_000).contains(&self.substeps) {
            Ok(())
        } else {
            Err(ParamError {
                field: "simulator.substeps",
                reason: "must be between 1 and 10000",
                value: f64::from(self.substeps),
            })
        }
    }
}

/// The control loop's timing.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct LoopParams {
    /// The control period `Ts` in s.
    pub sample_time_s: f64,
    /// The loop delay in s, from 0 to one period: how long after the sampling
    /// instant a command takes effect. Within each period the previous command
    /// stays applied for `delay_s`, then the new one (default 0: the command
    /// acts at the sampling instant, as on the paper's dSPACE).
    #[cfg_attr(feature = "serde", serde(default))]
    pub delay_s: f64,
}

impl LoopParams {
    /// Checks each field.
    pub fn validate(&self) -> Result<(), ParamError> {
        limit::SAMPLE_TIME_S.check("loop.sample_time_s", self.sample_time_s)?;
        // Between keys: from 0 to one period (NaN and infinities fail both).
        if self.delay_s >= 0.0 && self.delay_s <= self.sample_time_s {
            Ok(())
        } else {
            Err(ParamError {
                field: "loop.delay_s",
                reason: "must be finite, between 0 and loop.sample_time_s (one period)",
                value: self.delay_s,
            })
        }
    }
}

/// Everything the kernel needs: the nominal model, gains, filters, limits and
/// the few rig facts the loop uses (timing, amplifier range and lag, sensor ranges).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KernelParams {
    /// Control period.
    pub sample_time_s: f64,
    /// Loop delay (`loop.delay_s`): the command acts this long after the sample.
    pub delay_s: f64,
    /// The nominal model of the stack (eqs. (8), (9) and the hysteresis estimator).
    pub nominal: PlantParams,
    /// Amplifier: output range and lag (the feed-forward leads by the lag).
    pub amplifier: AmplifierParams,
    /// Sensor ranges for the out-of-range checks.
    pub sensors: SensorParams,
    /// Disturbance observer gains, eqs. (9)-(14).
    pub observer: SmcGains,
    /// Position controller gains, eq. (14) on `sigma_x`.
    pub controller: SmcGains,
    /// Force controller gains, eq. (14) on the force error.
    pub force_controller: SmcGains,
    /// Filters.
    pub filter: FilterParams,
    /// Limits and the safe state.
    pub limits: LimitsParams,
    /// The PID baseline's gains (mode `position_pid`; `None`: not configured).
    pub pid: Option<crate::pid::PidParams>,
    /// The learned feed-forward (`None`: not configured).
    pub learning: Option<crate::learning::LearningParams>,
    /// The stiffened observer blended above the nominal one (`[observer_model]`;
    /// `None`: the nominal observer (9)-(14) alone).
    pub observer_model: Option<ObserverModelParams>,
}

/// A second, stiffened disturbance observer (`[observer_model]`, docs/gains.md,
/// "round 4"), blended above the nominal one.
///
/// While the Duhem state moves, an increment obeys `dv_h = (C dv + T dx) / den`
/// ((*) of [`crate::duhem`]), so the stack is the small-signal plant with
/// `k' = k + T^2/den` and `T' = T (1 - C/den)`: its mode (11-12 kHz on the
/// reference rig) aliases to 1.6-2 kHz, where the nominal model (9) has nothing,
/// and the nominal observer puts that mismatch into `u_c`. The stiffened observer
/// runs (9)-(14) on that plant at a fixed `den = small_signal_den_f`, with its own
/// law (`c`, `d`, `k_u`). Its prior is the nominal observer's `u_c` low-passed at
/// `blend_cutoff_hz`, `pi`, rewritten for the stiffened model through the measured
/// `v` and `x`: the model's input is `(pi - (C v + T x)/den) / (T'/T) + u''`, and
/// `u_c = pi + (T'/T) u''` (an exact rewrite of the force `T (v - v_h)`). So below
/// the blend's cut-off `u_c` is the nominal observer's, above it the stiffened
/// one's, whose law only tracks the prior's error. `T_N u_c` stays `F_d` of (8).
/// The loop analysis models both observers and the blend, and refuses gains that
/// make any loop unstable (the stiffened observer's own loop included).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize, Serialize), serde(deny_unknown_fields))]
pub struct ObserverModelParams {
    /// The Duhem coefficient `den` (F) at which the model is stiffened; must
    /// exceed the nominal capacitance (so that `T' > 0`).
    pub small_signal_den_f: f64,
    /// The stiffened observer's law (14): `c` (1/s), `d` (1/s), `k_u` (V s^2/m).
    pub c: f64,
    /// See `c`.
    pub d: f64,
    /// See `c`.
    pub k_u: f64,
    /// Cut-off (Hz) of the complementary blend: below it the compensation
    /// follows the nominal observer's `u_c`, above it the stiffened one's.
    pub blend_cutoff_hz: f64,
}

impl ObserverModelParams {
    /// Checks `small_signal_den_f` against the nominal capacitance.
    pub fn validate(&self, nominal: &PlantParams) -> Result<(), ParamError> {
        let den = self.small_signal_den_f;
        if !(den.is_finite() && den > nominal.capacitance_f && den < 1.0) {
            return Err(ParamError {
                field: "observer_model.small_signal_den_f",
                reason: "must be finite, above nominal.capacitance_f (T' = T (1 - C/den) > 0) and below 1 F",
                value: den,
            });
        }
        SmcGains { c: self.c, d: self.d, k_u: self.k_u }.validate(GainTable::ObserverModel)?;
        limit::CUTOFF_HZ.check("observer_model.blend_cutoff_hz", self.blend_cutoff_hz)?;
        Ok(())
    }

    /// The stiffened observer's gains.
    pub fn gains(&self) -> SmcGains {
        SmcGains { c: self.c, d: self.d, k_u: self.k_u }
    }

    /// The nominal model stiffened at `den`: `k + T^2/den`, `T (1 - C/den)`.
    pub fn stiffened(&self, nominal: &PlantParams) -> PlantParams {
        let den = self.small_signal_den_f;
        let t = nominal.transformer_ratio_n_per_v;
        PlantParams {
            transformer_ratio_n_per_v: t * (1.0 - nominal.capacitance_f / den),
            stiffness_n_per_m: nominal.stiffness_n_per_m + t * t / den,
            ..*nominal
        }
    }
}

impl KernelParams {
    /// Validates every part.
    pub fn validate(&self) -> Result<(), ParamError> {
        LoopParams { sample_time_s: self.sample_time_s, delay_s: self.delay_s }.validate()?;
        self.nominal.validate(Prefix::Nominal)?;
        self.amplifier.validate()?;
        self.sensors.validate()?;
        self.observer.validate(GainTable::Observer)?;
        self.controller.validate(GainTable::Controller)?;
        self.force_controller.validate(GainTable::ForceController)?;
        self.filter.validate(self.sample_time_s)?;
        if let Some(m) = &self.observer_model {
            m.validate(&self.nominal)?;
        }
        if let Some(pid) = &self.pid {
            pid.validate(self.sample_time_s)?;
        }
        if let Some(learning) = &self.learning {
            learning.validate(self.sample_time_s)?;
        }
        self.limits.validate(&self.amplifier)
    }
}

/// The simulated rig: the true plant, its amplifier and sensors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigParams {
    /// Control period (the rig samples once per period).
    pub sample_time_s: f64,
    /// Loop delay (`loop.delay_s`): each command takes effect this long after
    /// the sample it answers; until then the previous one stays applied.
    pub delay_s: f64,
    /// The true plant.
    pub plant: PlantParams,
    /// The amplifier.
    pub amplifier: AmplifierParams,
    /// The sensors.
    pub sensors: SensorParams,
    /// Integration settings.
    pub simulator: SimulatorParams,
}

impl RigParams {
    /// Validates every part.
    pub fn validate(&self) -> Result<(), ParamError> {
        LoopParams { sample_time_s: self.sample_time_s, delay_s: self.delay_s }.validate()?;
        self.plant.validate(Prefix::Plant)?;
        self.amplifier.validate()?;
        self.sensors.validate()?;
        self.simulator.validate()
    }
}

/// The reference rig's stack (configs/pst150.toml `[plant]`), for unit tests.
#[cfg(test)]
pub(crate) const REFERENCE_PLANT: PlantParams = PlantParams {
    mass_kg: 3.4e-3,
    damping_n_s_per_m: 21.3,
    stiffness_n_per_m: 13.3e6,
    transformer_ratio_n_per_v: 7.0,
    capacitance_f: 4.0e-6,
    hysteresis: HysteresisParams { alpha_per_v: 0.012, a_f: 5.0e-5, b_f: 6.0e-6, step_relaxation_per_v: 0.0 },
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_compensation_filter_fields_are_named() {
        let ts = 1e-4;
        let ok = crate::defaults::FILTER;
        assert!(ok.validate(ts).is_ok());
        let cases: [(FilterParams, &str); 5] = [
            (FilterParams { position_compensation_cutoff_hz: 0.0, ..ok }, "filter.position_compensation_cutoff_hz"),
            (FilterParams { position_compensation_cutoff_hz: 6000.0, ..ok }, "filter.position_compensation_cutoff_hz"),
            (FilterParams { compensation_lead_s: -1e-4, ..ok }, "filter.compensation_lead_s"),
            (FilterParams { compensation_lead_s: f64::NAN, ..ok }, "filter.compensation_lead_s"),
            (FilterParams { compensation_lead_cutoff_hz: 5000.0, ..ok }, "filter.compensation_lead_cutoff_hz"),
        ];
        for (f, field) in cases {
            let e = f.validate(ts).expect_err(field);
            assert_eq!(e.field, field);
        }
    }
}
