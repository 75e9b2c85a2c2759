//! The kernel: one [`Kernel::step`] call runs a whole control period.
//!
//! ```text
//! measurement -> checks -> observer (9)-(14) -> v_h estimator (7) -> F_ext_hat (16)
//!             -> controller (open loop | position (14)/(17) | force) -> + u_c (compensation, (15))
//!             -> slew limit -> clamp -> command
//! ```
//!
//! The step allocates nothing, takes no lock, makes no system call, never
//! panics, and is deterministic: the same inputs give the same outputs. A fault
//! latches and drives the output to `limits.safe_voltage_v` in the same period.

#[cfg(feature = "serde")]
use serde::Deserialize;

use crate::controller::{ForceController, PositionController};
use crate::discrete::{dc_group_delay_s, AmplifiedMechanics, Mechanics};
use crate::duhem::{Duhem, DuhemError, HysteresisEstimator};
use crate::filter::{clamp, LowPass, VelocityEstimator};
use crate::isa::Isa;
use crate::learning::Learning;
use crate::observer::{DisturbanceObserver, ObserverOutput};
use crate::params::{KernelParams, ParamError};
use crate::pid::PidController;
use crate::reference::Setpoint;
use crate::safety::{Channel, Fault};

/// What the kernel controls.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "serde", derive(Deserialize), serde(rename_all = "snake_case"))]
pub enum Mode {
    /// The setpoint is the control voltage `v_ctr` in V.
    #[default]
    OpenLoop,
    /// The setpoint is the position `x_ref` in m; controller (14) on `sigma_x`.
    Position,
    /// The setpoint is the external force `F_ref` in N; controller on `F_ext_hat`.
    Force,
    /// The setpoint is the position `x_ref` in m; the PID-with-notches baseline
    /// ([`crate::pid`], `[pid]`), without disturbance compensation.
    PositionPid,
}

impl Mode {
    /// Lower-case name, as in configuration files and logs.
    pub const fn name(self) -> &'static str {
        match self {
            Mode::OpenLoop => "open_loop",
            Mode::Position => "position",
            Mode::Force => "force",
            Mode::PositionPid => "position_pid",
        }
    }
}

/// One sample of the rig's sensors.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Measurement {
    /// Sequence number of the sample; it must advance every period.
    pub sequence: u32,
    /// Position in m.
    pub position_m: f64,
    /// Force (load cell, compressive positive) in N.
    pub force_n: f64,
    /// Amplifier output voltage in V.
    pub voltage_v: f64,
}

/// Where the kernel is.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum State {
    /// Normal operation.
    #[default]
    Running,
    /// Ramping to the safe voltage at the slew limit after [`Kernel::request_stop`].
    Stopping,
    /// At the safe voltage after a stop.
    Stopped,
    /// A fault latched; the output is the safe voltage.
    Faulted(Fault),
}

impl State {
    /// The latched fault, if any.
    pub fn fault(&self) -> Option<Fault> {
        match self {
            State::Faulted(f) => Some(*f),
            _ => None,
        }
    }
}

/// Internal signals of one period, for logging and analysis.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Telemetry {
    /// Observer outputs (`x_hat`, `u_c`, `F_d_hat`, `sigma`).
    pub observer: ObserverOutput,
    /// Estimated hysteresis voltage `v_h_hat` in V.
    pub v_h_hat_v: f64,
    /// Estimated hysteresis force `F_hys_hat = T_N v_h_hat` in N.
    pub f_hys_hat_n: f64,
    /// Estimated external force `F_ext_hat = F_d_hat - F_hys_hat` in N (compressive positive).
    pub f_ext_hat_n: f64,
    /// Control voltage before compensation, `v_ctr`, in V.
    pub v_ctr_v: f64,
    /// The controller's sliding variable (0 in open loop).
    pub sigma_ctr: f64,
    /// The controller's tracking error (m or N; 0 in open loop).
    pub error: f64,
    /// Whether the slew-rate or range limit changed the command this period.
    pub limited: bool,
    /// Whether the `v_h` estimator met an ill-posed state and held its value
    /// this period (a fault in force mode).
    pub hysteresis_held: bool,
    /// The learned feed-forward's correction added to the position reference, in m
    /// (0 without learning).
    pub learned_m: f64,
}

/// The kernel's answer for one period.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Output {
    /// Voltage command to the amplifier in V.
    pub voltage_v: f64,
    /// State after this period.
    pub state: State,
    /// Internal signals.
    pub telemetry: Telemetry,
}

/// Whether `a`, `b` and `c` are all finite, in one comparison: `x - x` is 0
/// for a finite `x` and NaN for an infinite or NaN one, and a sum with a NaN
/// is NaN.
#[allow(clippy::eq_op)] // `x - x` is the test
#[inline(always)]
fn all_finite(a: f64, b: f64, c: f64) -> bool {
    (a - a) + (b - b) + (c - c) == 0.0
}

/// The real-time control kernel.
#[derive(Debug, Clone)]
pub struct Kernel {
    params: KernelParams,
    mode: Mode,
    compensation: bool,
    observer: DisturbanceObserver,
    /// The stiffened observer and the blend's low-pass (`[observer_model]`).
    stiffened: Option<(DisturbanceObserver, LowPass)>,
    hysteresis: HysteresisEstimator,
    hysteresis_input: LowPass,
    compensation_filter: LowPass,
    compensation_slope: VelocityEstimator,
    compensation_lead_s: f64,
    /// `1 + compensation_lead_s g / Ts` of `compensation_slope`
    /// ([`crate::filter::lowpass_with_lead_started`]).
    compensation_lead_gain: f64,
    model_matching_lag_s: f64,
    position: PositionController,
    force: ForceController,
    pid: Option<PidController>,
    learning: Option<Learning>,
    state: State,
    last_output_v: f64,
    last_sequence: Option<u32>,
    stale_periods: u32,
    started: bool,
    /// Whether every filter, estimator and law that [`Kernel::step`] updates
    /// has had its first sample (set at the end of a whole step, cleared where
    /// one of them restarts): then the step runs them without their start-up
    /// tests ([`Kernel::run`]).
    primed: bool,
    /// `mode == Position && compensation` (both fixed at construction): the
    /// primed step runs `Kernel::run::<true, true>`.
    position_compensated: bool,
    /// The measurements' accepted ranges `[position, force, voltage]` as
    /// `[min, max]` pairs ([`Kernel::check`]), each bound limited to the finite
    /// numbers, so that a reading inside them is finite and in range.
    measurement_bounds: [f64; 6],
    /// The slew limit per period, `limits.slew_rate_v_per_s * sample_time_s`.
    max_step_v: f64,
    /// The instruction set [`Kernel::step`] runs on ([`Isa::detected`] at construction).
    isa: Isa,
}

impl Kernel {
    /// A kernel for `params`, in `mode`, with (`compensation = true`) or without
    /// disturbance compensation `v = v_ctr + u_c`.
    ///
    /// # Errors
    /// The first invalid parameter, by name.
    pub fn new(params: KernelParams, mode: Mode, compensation: bool) -> Result<Self, ParamError> {
        params.validate()?;
        let ts = params.sample_time_s;
        let amp = params.amplifier;
        let span = amp.voltage_max_v - amp.voltage_min_v;
        if mode == Mode::PositionPid {
            if params.pid.is_none() {
                return Err(ParamError { field: "pid", reason: "mode position_pid needs a [pid] table", value: 0.0 });
            }
            if compensation {
                return Err(ParamError {
                    field: "compensation",
                    reason: "mode position_pid is the baseline without the observer's compensation",
                    value: 1.0,
                });
            }
        }
        let n = params.nominal;
        let filter = params.filter;
        let q_cutoff_hz =
            if mode == Mode::Position { filter.position_compensation_cutoff_hz } else { filter.compensation_cutoff_hz };
        // Model matching (15): the compensated rig should answer v_ctr as the
        // nominal model does, but its command goes through the amplifier, whose
        // smoothing of the staircase leaves less of the ~10 kHz ringing at the
        // sampling instants. Sampled, the nominal mechanics lag the amplified ones
        // by the difference of their low-frequency group delays (189 us on the
        // reference rig), which the observer (it models the amplifier) does not
        // put into u_c. See `docs/gains.md`. A loop delay (`loop.delay_s`) delays
        // both alike (e2's nominal model gets v_ctr with the rig's timing), so
        // the matching does not depend on it.
        let (gn_num, gn_den) = Mechanics::zoh(&n, ts).position_tf();
        let (p_num, p_den) = AmplifiedMechanics::zoh(&n, amp.time_constant_s, ts).position_tf();
        let lag = dc_group_delay_s(&gn_num, &gn_den, ts) - dc_group_delay_s(&p_num, &p_den, ts);
        let model_matching_lag_s = if lag.is_finite() { lag } else { 0.0 };
        let measurement_bounds = {
            let s = &params.sensors;
            let v_margin = 0.05 * (amp.voltage_max_v - amp.voltage_min_v);
            let finite = |b: f64| clamp(b, -f64::MAX, f64::MAX);
            [
                finite(s.position.range_m[0]),
                finite(s.position.range_m[1]),
                finite(s.force.range_n[0]),
                finite(s.force.range_n[1]),
                finite(amp.voltage_min_v - v_margin),
                finite(amp.voltage_max_v + v_margin),
            ]
        };
        Ok(Self {
            params,
            mode,
            compensation,
            observer: DisturbanceObserver::new(n, amp.time_constant_s, params.observer, ts, filter.velocity_cutoff_hz)
                .with_delay(params.delay_s),
            stiffened: params.observer_model.map(|m| {
                (
                    DisturbanceObserver::stiffened(
                        n,
                        &m,
                        amp.time_constant_s,
                        m.gains(),
                        ts,
                        filter.velocity_cutoff_hz,
                    )
                    .with_delay(params.delay_s),
                    LowPass::new(m.blend_cutoff_hz, ts),
                )
            }),
            hysteresis: HysteresisEstimator::new(Duhem {
                params: n.hysteresis,
                capacitance_f: n.capacitance_f,
                transformer_ratio_n_per_v: n.transformer_ratio_n_per_v,
            }),
            hysteresis_input: LowPass::new(params.filter.hysteresis_input_cutoff_hz, ts),
            compensation_filter: LowPass::new(q_cutoff_hz, ts),
            compensation_slope: VelocityEstimator::new(filter.compensation_lead_cutoff_hz, ts),
            compensation_lead_s: filter.compensation_lead_s,
            compensation_lead_gain: 1.0
                + filter.compensation_lead_s
                    * VelocityEstimator::new(filter.compensation_lead_cutoff_hz, ts).gain_per_ts(),
            model_matching_lag_s,
            position: PositionController::new(
                params.controller,
                n,
                ts,
                params.filter.velocity_cutoff_hz,
                span,
                0.5 * ts + amp.time_constant_s + params.delay_s,
            ),
            force: ForceController::new(
                params.force_controller,
                ts,
                params.filter.velocity_cutoff_hz,
                amp.voltage_min_v,
                amp.voltage_max_v,
            ),
            pid: params.pid.map(|p| PidController::new(p, ts, span)),
            learning: params.learning.map(|l| Learning::new(l, ts, params.limits.following_error_max_m)),
            state: State::Running,
            last_output_v: params.limits.safe_voltage_v,
            last_sequence: None,
            stale_periods: 0,
            started: false,
            primed: false,
            position_compensated: mode == Mode::Position && compensation,
            measurement_bounds,
            max_step_v: params.limits.slew_rate_v_per_s * ts,
            isa: Isa::detected(),
        })
    }

    /// The instruction set that [`Kernel::step`] runs on: [`Isa::detected`]
    /// unless set with [`Kernel::set_isa`].
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Runs [`Kernel::step`] on `isa` from now on ([`Isa::GENERIC`] or
    /// [`Isa::detected`]): the same outputs bit for bit, at another speed.
    pub fn set_isa(&mut self, isa: Isa) {
        self.isa = isa;
    }

    /// The parameters.
    pub fn params(&self) -> &KernelParams {
        &self.params
    }

    /// The mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Whether disturbance compensation is on.
    pub fn compensation(&self) -> bool {
        self.compensation
    }

    /// The current state.
    pub fn state(&self) -> State {
        self.state
    }

    /// The sliding-mode position law's gains in use: `[controller]`'s, or
    /// `[learning.controller]`'s while the learned feed-forward is armed.
    pub fn position_gains(&self) -> &crate::params::SmcGains {
        self.position.gains()
    }

    /// Turns the position controller's nominal feed-forward on or off.
    pub fn set_feedforward(&mut self, on: bool) {
        self.position.set_feedforward(on);
    }

    /// Keys the learned feed-forward to a periodic position reference of
    /// `period_s` whose phase 0 is the next step (see [`crate::learning`]): from
    /// then on a correction learned over each period is added to the reference.
    /// The same period again keeps the table; the kernel restarts it whenever the
    /// reference differs from the one it was learned on. With `[learning.controller]`
    /// the sliding-mode position law switches to those gains (bumplessly) until
    /// learning stops.
    ///
    /// # Errors
    /// No `[learning]` configured, a mode without a position loop, or a period the
    /// table cannot hold ([`Learning::period_for`]).
    pub fn learn_reference(&mut self, period_s: f64) -> Result<(), ParamError> {
        if !matches!(self.mode, Mode::Position | Mode::PositionPid) {
            return Err(ParamError {
                field: "learning",
                reason: "the learned feed-forward needs a position mode",
                value: period_s,
            });
        }
        match &mut self.learning {
            Some(l) => l.arm(period_s)?,
            None => return Err(ParamError { field: "learning", reason: "needs a [learning] table", value: period_s }),
        }
        self.use_learning_gains(true);
        Ok(())
    }

    /// Stops learning: the learned correction fades out and the table is forgotten.
    /// The position law returns to the `[controller]` gains.
    pub fn stop_learning(&mut self) {
        if let Some(l) = &mut self.learning {
            l.disarm();
        }
        self.use_learning_gains(false);
    }

    /// Switches the sliding-mode position law to `[learning.controller]` (armed)
    /// or back to `[controller]`, bumplessly; nothing changes without
    /// `[learning.controller]`.
    fn use_learning_gains(&mut self, armed: bool) {
        let learning = self.params.learning.and_then(|l| l.controller);
        let gains = match learning {
            Some(g) if armed => g,
            Some(_) => self.params.controller,
            None => return,
        };
        if *self.position.gains() != gains {
            self.position.set_gains(gains);
            // The law forgets sigma(k-1): the next step starts it.
            self.primed = false;
        }
    }

    /// The learned feed-forward's state (`None`: no `[learning]` configured).
    pub fn learning(&self) -> Option<&Learning> {
        self.learning.as_ref()
    }

    /// Starts a clean stop: the output ramps to the safe voltage at the slew
    /// limit, then the state becomes [`State::Stopped`]. No effect when faulted.
    /// Learning stops (its correction fades out).
    pub fn request_stop(&mut self) {
        if matches!(self.state, State::Running) {
            self.state = State::Stopping;
            self.stop_learning();
        }
    }

    /// Clears a fault or a stop and restarts all estimators from the next measurement.
    pub fn reset(&mut self) {
        self.observer.reset();
        if let Some((o, l)) = &mut self.stiffened {
            o.reset();
            l.reset();
        }
        self.hysteresis.reset();
        self.hysteresis_input.reset();
        self.compensation_filter.reset();
        self.compensation_slope.reset();
        self.position.reset();
        self.force.reset_to(self.params.limits.safe_voltage_v);
        if let Some(p) = &mut self.pid {
            p.reset();
        }
        if let Some(l) = &mut self.learning {
            l.reset();
        }
        self.use_learning_gains(false);
        self.state = State::Running;
        self.last_sequence = None;
        self.stale_periods = 0;
        self.started = false;
        self.primed = false;
    }

    /// Latches `fault` (from outside the kernel, e.g. a dead bus): the next and
    /// every later output is the safe voltage.
    pub fn inject_fault(&mut self, fault: Fault) {
        self.state = State::Faulted(fault);
        if let Some(l) = &mut self.learning {
            l.reset();
        }
        self.use_learning_gains(false);
        self.last_output_v = self.params.limits.safe_voltage_v;
    }

    /// The measurement's checks: each channel finite and in its range, then
    /// the sequence number's advance.
    #[inline(always)]
    fn check(&mut self, m: &Measurement) -> Result<(), Fault> {
        // One test for all three channels' finiteness and range (the bounds
        // are finite); the faults themselves, by channel, from `check_values`.
        let b = &self.measurement_bounds;
        let inside = (m.position_m >= b[0])
            & (m.position_m <= b[1])
            & (m.force_n >= b[2])
            & (m.force_n <= b[3])
            & (m.voltage_v >= b[4])
            & (m.voltage_v <= b[5]);
        if !inside {
            self.check_values(m)?;
        }
        if self.last_sequence == Some(m.sequence) {
            self.stale_periods = self.stale_periods.saturating_add(1);
            if self.stale_periods >= self.params.limits.stale_after_periods {
                return Err(Fault::StaleMeasurement { periods: self.stale_periods });
            }
        } else {
            self.stale_periods = 0;
        }
        self.last_sequence = Some(m.sequence);
        Ok(())
    }

    /// The first channel that is not finite or out of its range, as a fault.
    #[cold]
    #[inline(never)]
    fn check_values(&self, m: &Measurement) -> Result<(), Fault> {
        let s = &self.params.sensors;
        let a = &self.params.amplifier;
        let v_margin = 0.05 * (a.voltage_max_v - a.voltage_min_v);
        let checks = [
            (Channel::Position, m.position_m, s.position.range_m[0], s.position.range_m[1]),
            (Channel::Force, m.force_n, s.force.range_n[0], s.force.range_n[1]),
            (Channel::Voltage, m.voltage_v, a.voltage_min_v - v_margin, a.voltage_max_v + v_margin),
        ];
        for (channel, value, min, max) in checks {
            if !value.is_finite() {
                return Err(Fault::NonFiniteMeasurement { channel });
            }
            if value < min || value > max {
                return Err(Fault::OutOfRange { channel, value, min, max });
            }
        }
        Ok(())
    }

    fn safe(&mut self, fault: Fault, telemetry: Telemetry) -> Output {
        self.inject_fault(fault);
        Output { voltage_v: self.last_output_v, state: self.state, telemetry }
    }

    /// One control period without a new measurement (it was lost, or came after
    /// its deadline): the last command is held, as a rig holds it through a period
    /// without a command, and nothing is estimated or integrated on data that did
    /// not come (the observer, the hysteresis estimate and the laws keep their
    /// state: no wind-up while periods are lost). A stop keeps ramping to the
    /// safe voltage at the slew limit. The period counts toward
    /// `limits.stale_after_periods`, like a repeated measurement in
    /// [`Kernel::step`]: at the limit the kernel faults
    /// ([`Fault::StaleMeasurement`]) to the safe voltage. Allocation-free, bounded.
    pub fn hold(&mut self) -> Output {
        let limits = self.params.limits;
        let telemetry = Telemetry::default();
        if let State::Faulted(_) = self.state {
            return Output { voltage_v: limits.safe_voltage_v, state: self.state, telemetry };
        }
        self.stale_periods = self.stale_periods.saturating_add(1);
        if self.stale_periods >= limits.stale_after_periods {
            return self.safe(Fault::StaleMeasurement { periods: self.stale_periods }, telemetry);
        }
        if self.state == State::Stopping {
            let max_step = limits.slew_rate_v_per_s * self.params.sample_time_s;
            let safe = limits.safe_voltage_v;
            self.last_output_v = clamp(safe, self.last_output_v - max_step, self.last_output_v + max_step);
            if (self.last_output_v - safe).abs() <= f64::EPSILON * 1e3 {
                self.state = State::Stopped;
            }
        }
        Output { voltage_v: self.last_output_v, state: self.state, telemetry }
    }

    /// Runs one control period on `measurement` with `setpoint` (V, m or N by
    /// mode) and returns the command.
    ///
    /// Runs on [`Kernel::isa`] (the same outputs on every instruction set).
    pub fn step(&mut self, measurement: &Measurement, setpoint: &Setpoint) -> Output {
        let isa = self.isa;
        isa.run(
            #[inline(always)]
            || self.step_on_isa(measurement, setpoint),
        )
    }

    /// [`Kernel::step`], inlined into each instruction set's copy.
    #[inline(always)]
    fn step_on_isa(&mut self, measurement: &Measurement, setpoint: &Setpoint) -> Output {
        if let State::Faulted(_) = self.state {
            return Output {
                voltage_v: self.params.limits.safe_voltage_v,
                state: self.state,
                telemetry: Telemetry::default(),
            };
        }
        if let Err(f) = self.check(measurement) {
            return self.safe(f, Telemetry::default());
        }
        if !all_finite(setpoint.value, setpoint.rate, setpoint.accel) {
            return self.safe(Fault::NonFiniteSetpoint, Telemetry::default());
        }
        if !self.primed {
            self.run::<false, false>(measurement, setpoint)
        } else if self.position_compensated {
            self.run::<true, true>(measurement, setpoint)
        } else {
            self.run::<true, false>(measurement, setpoint)
        }
    }

    /// Whether every filter, estimator and law that a whole step of this mode
    /// updates has had its first sample (see `primed`).
    fn all_started(&self) -> bool {
        let position = match self.mode {
            Mode::Position => self.position.started(),
            Mode::PositionPid => self.pid.is_some() || self.position.started(),
            Mode::OpenLoop | Mode::Force => true,
        };
        self.observer.started()
            && match &self.stiffened {
                Some((o, l)) => o.started_with_prior() && l.started(),
                None => true,
            }
            && self.hysteresis.started()
            && self.hysteresis_input.started()
            && self.compensation_filter.started()
            && self.compensation_slope.started()
            && position
    }

    /// The step after the checks. `PRIMED` (the kernel is `primed`): the
    /// filters, estimators and laws run without their start-up tests, the
    /// same arithmetic as otherwise. `POSITION_COMPENSATED` (only with
    /// `PRIMED`; the kernel's mode is `Position` with compensation, both fixed
    /// at construction): the same step with the mode's and the compensation's
    /// tests resolved at compile time.
    #[inline(always)]
    fn run<const PRIMED: bool, const POSITION_COMPENSATED: bool>(
        &mut self,
        measurement: &Measurement,
        setpoint: &Setpoint,
    ) -> Output {
        let mode = if POSITION_COMPENSATED { Mode::Position } else { self.mode };
        let compensation = POSITION_COMPENSATED || self.compensation;
        let x = measurement.position_m;
        let v = measurement.voltage_v;
        if !PRIMED && !self.started {
            self.started = true;
            self.last_output_v = v;
        }
        // The telemetry is assembled once, at the end (or at a fault), from the
        // period's values: building it field by field in memory cost more
        // (stores read back at another width) than all of its arithmetic.

        // Disturbance observer and the estimates that hang on it.
        let mut obs = if PRIMED {
            self.observer.update_started(x, v, self.last_output_v)
        } else {
            self.observer.update(x, v, self.last_output_v)
        };
        if let Some((stiff, blend)) = &mut self.stiffened {
            // The stiffened observer with the nominal observer's u_c, low-passed,
            // as its prior: u_c = prior + (T'/T) u'' (see `ObserverModelParams`).
            let s = if PRIMED {
                let prior = blend.update_started(obs.u_c_v);
                stiff.update_with_prior_started(x, v, self.last_output_v, prior)
            } else {
                let prior = blend.update(obs.u_c_v);
                stiff.update_with_prior(x, v, self.last_output_v, prior)
            };
            obs.u_c_v = s.u_c_v;
            obs.f_d_hat_n = s.f_d_hat_n;
        }
        // The v_h estimate (7) feeds the force estimate, which only the force
        // law uses: in force mode it comes before that law (an ill-posed state
        // is a fault); elsewhere it feeds the telemetry alone, holds on an
        // ill-posed state (flagged), and comes after the command
        // (`hysteresis_after_command`), so that its chain (a division) does not hold
        // up the command's. The estimator depends on nothing else in the step,
        // so the order changes no bit.
        let t_n = self.params.nominal.transformer_ratio_n_per_v;
        let partial = |(v_h, hysteresis_held): (f64, bool), learned_m: f64| {
            let f_hys_hat_n = t_n * v_h;
            Telemetry {
                observer: obs,
                v_h_hat_v: v_h,
                f_hys_hat_n,
                f_ext_hat_n: obs.f_d_hat_n - f_hys_hat_n,
                hysteresis_held,
                learned_m,
                ..Telemetry::default()
            }
        };

        // Controller.
        let mut learned_m = 0.0;
        let ctr = match mode {
            Mode::OpenLoop => {
                // The amplifier lags by tau: lead the (smooth, known) setpoint by it.
                let v = setpoint.value + self.params.amplifier.time_constant_s * setpoint.rate;
                crate::controller::ControllerOutput { v_ctr_v: v, sigma: 0.0, error: 0.0 }
            }
            Mode::Position | Mode::PositionPid => {
                // The learned feed-forward corrects the reference; the following
                // error is checked against the reference itself.
                if let Some(l) = &mut self.learning {
                    learned_m = l.update(setpoint.value, x);
                }
                let corrected = Setpoint { value: setpoint.value + learned_m, ..*setpoint };
                let out = match &mut self.pid {
                    Some(pid) if mode == Mode::PositionPid => {
                        let p = pid.update(corrected.value, x);
                        let ff =
                            if self.position.feedforward() { self.position.feedforward_v(&corrected) } else { 0.0 };
                        crate::controller::ControllerOutput { v_ctr_v: ff + p.v_v, sigma: 0.0, error: p.error_m }
                    }
                    _ if PRIMED => self.position.update_started(&corrected, x),
                    _ => self.position.update(&corrected, x),
                };
                let following = (setpoint.value - x).abs();
                let limit_m = self.params.limits.following_error_max_m;
                // A commanded stop leaves the setpoint on purpose: not a fault.
                if following > limit_m && self.state == State::Running {
                    let h = self.hysteresis_after_command::<PRIMED>(mode, x, v);
                    return self.safe(Fault::FollowingError { error_m: following, limit_m }, partial(h, learned_m));
                }
                out
            }
            Mode::Force => {
                let v_h = match self.advance_hysteresis::<PRIMED>(x, v).1 {
                    Ok(v_h) => v_h,
                    Err(e) => {
                        return self.safe(Fault::Model(e), Telemetry { observer: obs, ..Telemetry::default() });
                    }
                };
                let f_ext_hat_n = obs.f_d_hat_n - t_n * v_h;
                let out = self.force.update(setpoint, f_ext_hat_n);
                let limit_n = self.params.limits.force_error_max_n;
                if out.error.abs() > limit_n && self.state == State::Running {
                    let h = (v_h, false);
                    return self.safe(Fault::ForceError { error_n: out.error.abs(), limit_n }, partial(h, learned_m));
                }
                out
            }
        };
        let telemetry = |h: (f64, bool), limited: bool| Telemetry {
            v_ctr_v: ctr.v_ctr_v,
            sigma_ctr: ctr.sigma,
            error: ctr.error,
            limited,
            ..partial(h, learned_m)
        };

        // Compensation (15): Q-filtered u_c with a lead on its slope and, in open
        // loop, the model matching of the setpoint's path (see `Kernel::new`).
        // Once both filters have started, the same arithmetic primed or not.
        let u_comp = if PRIMED || (self.compensation_filter.started() && self.compensation_slope.started()) {
            crate::filter::lowpass_with_lead_started(
                &mut self.compensation_filter,
                &mut self.compensation_slope,
                obs.u_c_v,
                self.compensation_lead_s,
                self.compensation_lead_gain,
            )
        } else {
            let q = self.compensation_filter.update(obs.u_c_v);
            q + self.compensation_lead_s * self.compensation_slope.update(q)
        };
        let matching = if mode == Mode::OpenLoop { -self.model_matching_lag_s * setpoint.rate } else { 0.0 };
        let wanted = if compensation { ctr.v_ctr_v + u_comp + matching } else { ctr.v_ctr_v };
        let safe_v = self.params.limits.safe_voltage_v;
        let lead = match self.state {
            State::Stopping | State::Stopped => safe_v,
            _ => wanted,
        };
        // `lead - lead` is 0 for a finite `lead`, NaN otherwise (`is_finite`
        // as one subtraction and one comparison, not an integer mask).
        #[allow(clippy::eq_op)]
        if lead - lead != 0.0 {
            let h = self.hysteresis_after_command::<PRIMED>(mode, x, v);
            return self.safe(Fault::NonFiniteCommand, telemetry(h, false));
        }

        // Limits: slew rate, then the amplifier range.
        let amp = &self.params.amplifier;
        let max_step = self.max_step_v;
        let slewed = clamp(lead, self.last_output_v - max_step, self.last_output_v + max_step);
        let out = clamp(slewed, amp.voltage_min_v, amp.voltage_max_v);
        let limited = out != lead;
        if limited {
            // Anti-windup: what the limits removed is removed from the law too.
            match mode {
                Mode::Position => self.position.unwind(lead - out),
                Mode::PositionPid => {
                    if let Some(p) = &mut self.pid {
                        p.unwind(lead - out);
                    }
                }
                Mode::Force => self.force.unwind(lead - out),
                Mode::OpenLoop => {}
            }
        }
        self.last_output_v = out;
        if self.state == State::Stopping && (out - safe_v).abs() <= f64::EPSILON * 1e3 {
            self.state = State::Stopped;
        }
        let h = self.hysteresis_after_command::<PRIMED>(mode, x, v);
        if !PRIMED {
            self.primed = self.all_started();
        }
        Output { voltage_v: out, state: self.state, telemetry: telemetry(h, limited) }
    }

    /// Advances the `v_h` estimator (7) on the voltage `v` and the position
    /// `x` through its input filter; returns the filtered position and the
    /// estimate or the estimator's error (its state unchanged).
    #[inline(always)]
    fn advance_hysteresis<const PRIMED: bool>(&mut self, x: f64, v: f64) -> (f64, Result<f64, DuhemError>) {
        if PRIMED {
            let x_hys = self.hysteresis_input.update_started(x);
            (x_hys, self.hysteresis.update_started(v, x_hys))
        } else {
            let x_hys = self.hysteresis_input.update(x);
            (x_hys, self.hysteresis.update(v, x_hys))
        }
    }

    /// The period's `v_h` estimate and whether it held, once the command is
    /// formed: in force mode the estimate the force law used (formed before
    /// it, where an ill-posed state is a fault, so never held); in every other
    /// mode the estimator advances now, and an ill-posed state holds the
    /// estimate.
    #[inline(always)]
    fn hysteresis_after_command<const PRIMED: bool>(&mut self, mode: Mode, x: f64, v: f64) -> (f64, bool) {
        if mode == Mode::Force {
            return (self.hysteresis.v_h(), false);
        }
        match self.advance_hysteresis::<PRIMED>(x, v) {
            (_, Ok(v_h)) => (v_h, false),
            (x_hys, Err(_)) => (self.hysteresis.hold(v, x_hys), true),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    fn kernel(mode: Mode, compensation: bool) -> Kernel {
        let cfg = Config::default_config().expect("default config");
        Kernel::new(cfg.kernel_params(), mode, compensation).expect("valid")
    }

    /// A kernel is 16-byte aligned (its observers' state, see
    /// `observer::AlignedState`) and no more: the Python bindings' objects
    /// hold one, and Python aligns its objects to 16 bytes.
    #[test]
    fn kernel_is_16_byte_aligned() {
        assert_eq!(core::mem::align_of::<Kernel>(), 16);
        let k = kernel(Mode::Position, true);
        assert_eq!(core::ptr::from_ref(&k) as usize % 16, 0);
    }

    fn m(sequence: u32, x: f64, v: f64) -> Measurement {
        Measurement { sequence, position_m: x, force_n: 0.0, voltage_v: v }
    }

    #[test]
    fn faults_latch_to_the_safe_voltage_with_their_reason() {
        let sp = Setpoint::constant(10e-6);
        let cases: [(Measurement, &str); 4] = [
            (m(1, f64::NAN, 10.0), "non_finite_measurement"),
            (m(1, 1.0, 10.0), "out_of_range"),
            (Measurement { force_n: f64::INFINITY, ..m(1, 1e-6, 10.0) }, "non_finite_measurement"),
            (m(1, 1e-6, 500.0), "out_of_range"),
        ];
        for (bad, name) in cases {
            let mut k = kernel(Mode::Position, true);
            let ok = k.step(&m(0, 5e-6, 10.0), &sp);
            assert!(ok.state.fault().is_none());
            let out = k.step(&bad, &sp);
            let fault = out.state.fault().expect("faulted");
            assert_eq!(fault.name(), name, "{fault}");
            assert_eq!(out.voltage_v, 0.0, "safe voltage in the same period");
            // Latched: good data afterwards still gives the safe voltage.
            let after = k.step(&m(2, 5e-6, 10.0), &sp);
            assert_eq!(after.voltage_v, 0.0);
            assert!(after.state.fault().is_some());
            k.reset();
            assert!(k.step(&m(3, 5e-6, 10.0), &sp).state.fault().is_none(), "reset clears");
        }
    }

    #[test]
    fn stale_measurements_fault_after_the_limit() {
        let mut k = kernel(Mode::OpenLoop, false);
        let sp = Setpoint::constant(20.0);
        assert!(k.step(&m(7, 0.0, 0.0), &sp).state.fault().is_none());
        assert!(k.step(&m(7, 0.0, 0.0), &sp).state.fault().is_none());
        assert!(k.step(&m(7, 0.0, 0.0), &sp).state.fault().is_none());
        let out = k.step(&m(7, 0.0, 0.0), &sp);
        assert!(matches!(out.state.fault(), Some(Fault::StaleMeasurement { periods: 3 })), "{:?}", out.state);
    }

    #[test]
    fn a_held_period_holds_the_command_integrates_nothing_and_goes_stale() {
        // Closed loop, 10 um off the reference: each step moves the command; a held
        // period returns the last command and leaves every state as it was.
        let mut k = kernel(Mode::Position, true);
        let sp = Setpoint::constant(20e-6);
        let mut out = k.step(&m(0, 10e-6, 10.0), &sp);
        out = k.step(&m(1, 10e-6, out.voltage_v), &sp);
        let before = k.clone();
        let limit = k.params().limits.stale_after_periods;
        for i in 1..limit {
            let held = k.hold();
            assert_eq!(held.voltage_v, out.voltage_v, "period {i}");
            assert_eq!(held.state, State::Running);
        }
        // Fresh data again: the same command as without the held periods.
        let mut twin = before;
        let a = k.step(&m(2, 11e-6, out.voltage_v), &sp);
        let b = twin.step(&m(2, 11e-6, out.voltage_v), &sp);
        assert_eq!(a.voltage_v, b.voltage_v);
        // The limit: stale_after_periods held periods in a row fault to the safe voltage.
        for _ in 1..limit {
            assert!(k.hold().state.fault().is_none());
        }
        let f = k.hold();
        assert!(matches!(f.state.fault(), Some(Fault::StaleMeasurement { periods }) if periods == limit), "{f:?}");
        assert_eq!(f.voltage_v, k.params().limits.safe_voltage_v);
        // A stop keeps ramping through held periods.
        let mut k = kernel(Mode::Position, false);
        let v = k.step(&m(0, 40e-6, 100.0), &Setpoint::constant(40e-6)).voltage_v;
        k.request_stop();
        let step = k.params().limits.slew_rate_v_per_s * k.params().sample_time_s;
        let held = k.hold();
        assert!((held.voltage_v - (v - step).max(0.0)).abs() < 1e-9, "{} from {v}", held.voltage_v);
        assert_eq!(held.state, State::Stopping);
    }

    #[test]
    fn following_error_and_bad_setpoint_fault() {
        let mut k = kernel(Mode::Position, false);
        let out = k.step(&m(0, 0.0, 0.0), &Setpoint::constant(60e-6));
        assert!(matches!(out.state.fault(), Some(Fault::FollowingError { .. })), "{:?}", out.state);
        for sp in [
            Setpoint::constant(f64::NAN),
            Setpoint { value: 1e-6, rate: f64::INFINITY, accel: 0.0 },
            Setpoint { value: 1e-6, rate: 0.0, accel: f64::NEG_INFINITY },
            Setpoint { value: 1e-6, rate: 0.0, accel: f64::NAN },
        ] {
            let mut k = kernel(Mode::Position, false);
            let out = k.step(&m(0, 0.0, 0.0), &sp);
            assert_eq!(out.state.fault(), Some(Fault::NonFiniteSetpoint), "{sp:?}");
        }
        // The largest finite values are finite.
        assert!(all_finite(f64::MAX, -f64::MAX, f64::MIN_POSITIVE));
    }

    #[test]
    fn a_stop_far_from_the_setpoint_is_not_a_following_error() {
        // Stopped at the reference's peak: the ramp to the safe voltage leaves
        // the setpoint by more than the following-error limit, on purpose.
        let mut k = kernel(Mode::Position, false);
        let limit = k.params().limits.following_error_max_m;
        let peak = 50e-6;
        let out = k.step(&m(0, peak, 100.0), &Setpoint::constant(peak));
        assert_eq!(out.state, State::Running);
        k.request_stop();
        let mut x = peak;
        let mut state = State::Running;
        for i in 1..400u32 {
            x = (x - 2e-6).max(0.0); // the stack follows the ramp down
            let out = k.step(&m(i, x, out.voltage_v), &Setpoint::constant(peak));
            state = out.state;
            if state == State::Stopped {
                break;
            }
        }
        assert!(peak - x > limit, "the test must leave the setpoint: {x:e} vs {limit:e}");
        assert_eq!(state, State::Stopped);
    }

    #[test]
    fn output_respects_slew_rate_and_range() {
        let mut k = kernel(Mode::OpenLoop, false);
        let limits = k.params().limits;
        let max_step = limits.slew_rate_v_per_s * k.params().sample_time_s;
        let mut last = 0.0;
        for i in 0..400u32 {
            let out = k.step(&m(i, 0.0, last), &Setpoint::constant(500.0));
            assert!(out.voltage_v - last <= max_step + 1e-12);
            assert!(out.voltage_v <= k.params().amplifier.voltage_max_v);
            last = out.voltage_v;
        }
        assert_eq!(last, k.params().amplifier.voltage_max_v);
    }

    #[test]
    fn stop_ramps_to_the_safe_voltage() {
        let mut k = kernel(Mode::OpenLoop, false);
        let mut v = 0.0;
        for i in 0..300u32 {
            v = k.step(&m(i, 0.0, v), &Setpoint::constant(100.0)).voltage_v;
        }
        assert!(v > 99.0);
        k.request_stop();
        let max_step = k.params().limits.slew_rate_v_per_s * k.params().sample_time_s;
        let mut state = State::Running;
        for i in 300..600u32 {
            let out = k.step(&m(i, 0.0, v), &Setpoint::constant(100.0));
            assert!(v - out.voltage_v <= max_step + 1e-9, "ramped, not dropped");
            v = out.voltage_v;
            state = out.state;
        }
        assert_eq!(v, 0.0);
        assert_eq!(state, State::Stopped);
    }

    /// The primed step (filters without their start-up tests) computes what the
    /// general step computes: a twin kept unprimed before every step gives the
    /// same outputs bit for bit, in every mode, through a learning arm and a
    /// stop (which change the position law's gains), a held period and a reset.
    #[test]
    fn the_primed_step_equals_the_general_step() {
        let cfg = Config::default_config().expect("default config");
        for (mode, compensation) in [
            (Mode::OpenLoop, false),
            (Mode::OpenLoop, true),
            (Mode::Position, true),
            (Mode::Position, false),
            (Mode::Force, false),
        ] {
            let mut k = Kernel::new(cfg.kernel_params(), mode, compensation).expect("valid");
            let mut twin = k.clone();
            let mut primed_steps = 0;
            for i in 0..3000u32 {
                let t = f64::from(i) * 1e-4;
                let x = 24e-6 + 2e-6 * libm::sin(37.0 * t) + 1e-8 * libm::sin(2100.0 * t);
                let meas = Measurement {
                    sequence: i,
                    position_m: x,
                    force_n: 5.0 * libm::sin(11.0 * t),
                    voltage_v: 50.0 + 5.0 * libm::sin(23.0 * t),
                };
                let sp = match mode {
                    Mode::OpenLoop => Setpoint {
                        value: 50.0 + 5.0 * libm::sin(23.0 * t),
                        rate: 115.0 * libm::cos(23.0 * t),
                        accel: 0.0,
                    },
                    Mode::Force => {
                        Setpoint { value: 0.5 * libm::sin(11.0 * t), rate: 5.5 * libm::cos(11.0 * t), accel: 0.0 }
                    }
                    _ => Setpoint { value: x + 1e-8, rate: 74e-6 * libm::cos(37.0 * t), accel: 0.0 },
                };
                match i {
                    500 if mode == Mode::Position => {
                        k.learn_reference(0.05).expect("arms");
                        twin.learn_reference(0.05).expect("arms");
                    }
                    1500 => {
                        k.request_stop();
                        twin.request_stop();
                    }
                    2000 => {
                        k.reset();
                        twin.reset();
                    }
                    _ => {}
                }
                if i % 97 == 5 {
                    assert_eq!(k.hold(), twin.hold(), "{mode:?} held period {i}");
                }
                primed_steps += usize::from(k.primed);
                twin.primed = false;
                let (a, b) = (k.step(&meas, &sp), twin.step(&meas, &sp));
                assert_eq!(a.voltage_v.to_bits(), b.voltage_v.to_bits(), "{mode:?} step {i}");
                assert_eq!(a, b, "{mode:?} step {i}");
            }
            assert!(primed_steps > 2500, "{mode:?}: the primed path ran {primed_steps} times");
        }
    }

    #[test]
    fn step_is_deterministic() {
        let run = || {
            let mut k = kernel(Mode::Position, true);
            let mut acc = 0.0;
            for i in 0..500u32 {
                let x = 20e-6 + 1e-9 * f64::from(i % 7);
                acc += k.step(&m(i, x, 40.0), &Setpoint::constant(20e-6)).voltage_v;
            }
            acc
        };
        assert_eq!(run().to_bits(), run().to_bits());
    }
}
