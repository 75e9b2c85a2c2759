//! Parameter sets: the rig (plant, amplifier, sensors), the nominal model the
//! observer believes, gains, filters, limits. SI units throughout; the unit is in
//! the field name wherever it is not obvious.
//!
//! Every parameter set has a `validate` method that names the offending field and
//! the reason. The kernel and the simulator only accept validated parameters.

#[cfg(feature = "serde")]
use serde::Deserialize;

/// A parameter that failed validation: which field, why, and the value seen.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("invalid parameter `{field}`: {reason} (got {value})")]
pub struct ParamError {
    /// Dotted path of the field, as in the TOML configuration (`plant.mass_kg`).
    pub field: &'static str,
    /// Why the value is rejected.
    pub reason: &'static str,
    /// The rejected value.
    pub value: f64,
}

pub(crate) fn positive(field: &'static str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ParamError { field, reason: "must be finite and > 0", value })
    }
}

pub(crate) fn non_negative(field: &'static str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(ParamError { field, reason: "must be finite and >= 0", value })
    }
}

pub(crate) fn finite(field: &'static str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ParamError { field, reason: "must be finite", value })
    }
}

fn range(field: &'static str, r: [f64; 2]) -> Result<(), ParamError> {
    finite(field, r[0])?;
    finite(field, r[1])?;
    if r[1] > r[0] {
        Ok(())
    } else {
        Err(ParamError { field, reason: "upper bound must exceed lower bound", value: r[1] })
    }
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
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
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
            _ => non_negative("nominal.hysteresis.step_relaxation_per_v", self.step_relaxation_per_v)?,
        }
        positive(prefix.pick("plant.hysteresis.alpha_per_v", "nominal.hysteresis.alpha_per_v"), self.alpha_per_v)?;
        positive(prefix.pick("plant.hysteresis.a_f", "nominal.hysteresis.a_f"), self.a_f)?;
        positive(prefix.pick("plant.hysteresis.b_f", "nominal.hysteresis.b_f"), self.b_f)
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
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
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
        positive(prefix.pick("plant.mass_kg", "nominal.mass_kg"), self.mass_kg)?;
        non_negative(prefix.pick("plant.damping_n_s_per_m", "nominal.damping_n_s_per_m"), self.damping_n_s_per_m)?;
        positive(prefix.pick("plant.stiffness_n_per_m", "nominal.stiffness_n_per_m"), self.stiffness_n_per_m)?;
        positive(
            prefix.pick("plant.transformer_ratio_n_per_v", "nominal.transformer_ratio_n_per_v"),
            self.transformer_ratio_n_per_v,
        )?;
        positive(prefix.pick("plant.capacitance_f", "nominal.capacitance_f"), self.capacitance_f)?;
        self.hysteresis.validate(prefix)
    }

    /// Undamped natural frequency of the mechanical part in rad/s.
    pub fn natural_frequency_rad_s(&self) -> f64 {
        libm::sqrt(self.stiffness_n_per_m / self.mass_kg)
    }
}

/// The power amplifier: a first-order lag with output limits and a DAC in front.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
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
        positive("amplifier.time_constant_s", self.time_constant_s)?;
        range("amplifier.voltage_max_v", [self.voltage_min_v, self.voltage_max_v])?;
        bits("amplifier.dac_bits", self.dac_bits)
    }
}

/// The strain-gauge position sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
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
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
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
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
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
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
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
        non_negative("sensors.position.noise_rms_m", self.position.noise_rms_m)?;
        range("sensors.position.range_m", self.position.range_m)?;
        bits("sensors.position.adc_bits", self.position.adc_bits)?;
        non_negative("sensors.force.noise_rms_n", self.force.noise_rms_n)?;
        range("sensors.force.range_n", self.force.range_n)?;
        bits("sensors.force.adc_bits", self.force.adc_bits)?;
        non_negative("sensors.voltage.noise_rms_v", self.voltage.noise_rms_v)?;
        bits("sensors.voltage.adc_bits", self.voltage.adc_bits)
    }
}

/// Gains of one incremental sliding-mode law, eq. (14):
/// `u(k) = u(k-1) + k_u (d sigma(k) + (sigma(k) - sigma(k-1)) / Ts)` on the
/// manifold `sigma = e' + c e`.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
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
        };
        non_negative(c, self.c)?;
        non_negative(d, self.d)?;
        positive(k, self.k_u)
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
}

/// Measurement filtering: the paper's "cut-off filter" and the velocity estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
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

impl FilterParams {
    /// Checks each field against the sampling rate.
    pub fn validate(&self, sample_time_s: f64) -> Result<(), ParamError> {
        positive("filter.velocity_cutoff_hz", self.velocity_cutoff_hz)?;
        positive("filter.hysteresis_input_cutoff_hz", self.hysteresis_input_cutoff_hz)?;
        positive("filter.position_compensation_cutoff_hz", self.position_compensation_cutoff_hz)?;
        positive("filter.compensation_lead_cutoff_hz", self.compensation_lead_cutoff_hz)?;
        non_negative("filter.compensation_lead_s", self.compensation_lead_s)?;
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
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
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
        positive("limits.slew_rate_v_per_s", self.slew_rate_v_per_s)?;
        positive("limits.following_error_max_m", self.following_error_max_m)?;
        positive("limits.force_error_max_n", self.force_error_max_n)?;
        finite("limits.safe_voltage_v", self.safe_voltage_v)?;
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
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
pub struct SimulatorParams {
    /// Runge-Kutta sub-steps per control period.
    pub substeps: u32,
}

impl Default for SimulatorParams {
    fn default() -> Self {
        Self { substeps: DEFAULT_SUBSTEPS }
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
#[cfg_attr(feature = "serde", derive(Deserialize), serde(deny_unknown_fields))]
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
        positive("loop.sample_time_s", self.sample_time_s)?;
        if self.sample_time_s > 0.1 {
            return Err(ParamError {
                field: "loop.sample_time_s",
                reason: "must be at most 0.1 s",
                value: self.sample_time_s,
            });
        }
        non_negative("loop.delay_s", self.delay_s)?;
        if self.delay_s > self.sample_time_s {
            return Err(ParamError {
                field: "loop.delay_s",
                reason: "must be at most one period, loop.sample_time_s",
                value: self.delay_s,
            });
        }
        Ok(())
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
