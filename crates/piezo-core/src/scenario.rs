//! A scenario run on the simulated rig: the kernel in closed loop with the
//! plant, one period at a time, every signal of interest recorded.
//!
//! The runner allocates nothing: it hands each period's [`Record`] to a sink.

use crate::discrete::Mechanics;
use crate::kernel::{Kernel, Measurement, Mode, Output, State};
use crate::params::{KernelParams, ParamError, RigParams};
use crate::plant::{ExternalForce, SimError, SimulatedRig};
use crate::reference::{Reference, SampledReference, Setpoint, Signal};
use crate::safety::Fault;
use nalgebra::Vector2;

/// The longest scenario of a configuration, in control periods (1000 s at
/// 10 kHz). A whole run's records take 146 bytes per period (18 `f64` and a
/// `u16`), so 1.5 GB at this length. [`Simulation`] itself stores nothing and
/// runs any length.
pub const MAX_PERIODS: usize = 10_000_000;

/// What to run: mode, compensation, reference, environment, length, seed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scenario {
    /// Control mode.
    pub mode: Mode,
    /// Disturbance compensation `v = v_ctr + u_c` on or off.
    pub compensation: bool,
    /// Position controller's nominal feed-forward on or off.
    pub feedforward: bool,
    /// Length of the run in s.
    pub duration_s: f64,
    /// Metrics are computed on `t >= metric_from_s`.
    pub metric_from_s: f64,
    /// Noise seed.
    pub seed: u64,
    /// The reference (V, m or N by mode).
    pub reference: Reference,
    /// The environment.
    pub external_force: ExternalForce,
    /// Reference periods of learning before the last one, which the metric
    /// covers (0: no learned feed-forward). See [`crate::learning`].
    pub learning_cycles: u32,
}

impl Scenario {
    /// Checks the parameters; durations against no sample time (see
    /// [`Scenario::validate_for`]).
    pub fn validate(&self) -> Result<(), ParamError> {
        crate::params::limit::SPAN_S.check("scenario.duration_s", self.duration_s)?;
        crate::params::limit::TIME_S.check("scenario.metric_from_s", self.metric_from_s)?;
        if self.metric_from_s >= self.duration_s {
            return Err(ParamError {
                field: "scenario.metric_from_s",
                reason: "must be before duration_s",
                value: self.metric_from_s,
            });
        }
        let level = match self.mode {
            Mode::OpenLoop => crate::params::limit::VOLTAGE_V,
            Mode::Position | Mode::PositionPid => crate::params::limit::POSITION_M,
            Mode::Force => crate::params::limit::FORCE_N,
        };
        self.reference.validate_levels("scenario.reference", level)?;
        if self.learning_cycles > 0 {
            let Some(period) = self.reference.period_s() else {
                return Err(ParamError {
                    field: "scenario.learning_cycles",
                    reason: "learning needs a periodic reference (sine or trapezoid)",
                    value: f64::from(self.learning_cycles),
                });
            };
            // The metric covers the last reference period after the learning cycles.
            let cycles = f64::from(self.learning_cycles);
            if libm::fabs(self.metric_from_s - cycles * period) > 1e-9 * period * (cycles + 1.0) {
                return Err(ParamError {
                    field: "scenario.metric_from_s",
                    reason: "must be learning_cycles reference periods when learning",
                    value: self.metric_from_s,
                });
            }
            if libm::fabs(self.duration_s - (cycles + 1.0) * period) > 1e-9 * period * (cycles + 1.0) {
                return Err(ParamError {
                    field: "scenario.duration_s",
                    reason: "must be learning_cycles + 1 reference periods when learning",
                    value: self.duration_s,
                });
            }
        }
        self.external_force.validate()
    }

    /// [`Scenario::validate`], and the run length in periods of `sample_time_s`:
    /// at least one and at most [`MAX_PERIODS`].
    pub fn validate_for(&self, sample_time_s: f64) -> Result<(), ParamError> {
        self.validate()?;
        let periods = self.duration_s / sample_time_s;
        if !(periods >= 1.0 - 1e-9) {
            return Err(ParamError {
                field: "scenario.duration_s",
                reason: "must be at least one period of loop.sample_time_s",
                value: self.duration_s,
            });
        }
        if periods > MAX_PERIODS as f64 {
            return Err(ParamError {
                field: "scenario.duration_s",
                reason: "must be at most 1e7 periods of loop.sample_time_s (1000 s at 10 kHz; the records of a whole run take 146 bytes per period)",
                value: self.duration_s,
            });
        }
        Ok(())
    }

    /// Number of control periods in the run.
    pub fn periods(&self, sample_time_s: f64) -> usize {
        libm::round(self.duration_s / sample_time_s) as usize
    }
}

/// Every signal of one period. Sampled at `time_s`, before the command of the
/// period is applied.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Record {
    /// Time in s.
    pub time_s: f64,
    /// The reference value (V, m or N by mode).
    pub reference: f64,
    /// True position in m.
    pub x_m: f64,
    /// Measured position in m.
    pub x_measured_m: f64,
    /// Observer estimate `x_hat` in m.
    pub x_hat_m: f64,
    /// Nominal model (15) driven by the same `v_ctr` with the rig's timing
    /// (held over each period, delayed by `loop.delay_s`), in m.
    pub x_nominal_m: f64,
    /// Command to the amplifier in V.
    pub voltage_command_v: f64,
    /// Amplifier output (true) in V.
    pub voltage_v: f64,
    /// Measured amplifier voltage in V.
    pub voltage_measured_v: f64,
    /// Control voltage before compensation in V.
    pub v_ctr_v: f64,
    /// Observer control `u_c` in V.
    pub u_c_v: f64,
    /// True hysteresis voltage in V.
    pub v_h_v: f64,
    /// Estimated hysteresis voltage in V.
    pub v_h_hat_v: f64,
    /// True external force in N.
    pub f_ext_n: f64,
    /// Measured force (load cell) in N.
    pub f_measured_n: f64,
    /// Estimated lumped disturbance `F_d_hat` in N.
    pub f_d_hat_n: f64,
    /// Estimated external force `F_ext_hat` in N.
    pub f_ext_hat_n: f64,
    /// True disturbance `T v_h + F_ext` in N.
    pub f_d_n: f64,
    /// Fault code (0: none), see [`Fault::code`].
    pub fault_code: u16,
}

/// Why a run stopped early.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum RunError {
    /// A parameter is invalid.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// The simulator failed.
    #[error("simulation failed at t = {time_s} s: {error}")]
    Sim {
        /// Time in s.
        time_s: f64,
        /// The error.
        error: SimError,
    },
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Summary {
    /// Periods run.
    pub periods: usize,
    /// The first fault the kernel latched, and when.
    pub first_fault: Option<(f64, Fault)>,
    /// Steps the simulator took over the run (closed-form, Taylor and Runge-Kutta
    /// sub-steps), accepted and redone ([`crate::plant::StepCount`]): the run's simulated work, which
    /// depends on the stack and the gains but not on the machine (the tuner
    /// budgets its searches in it, `docs/tuning.md`).
    pub substeps: u64,
}

/// The kernel and the simulated rig in closed loop.
#[derive(Debug, Clone)]
pub struct Simulation {
    /// The simulated rig.
    pub rig: SimulatedRig,
    /// The kernel.
    pub kernel: Kernel,
    nominal: Mechanics,
    nominal_delayed: Option<(Mechanics, Mechanics)>,
    nominal_state: Vector2<f64>,
    previous_v_ctr_v: Option<f64>,
    sample_time_s: f64,
    period: u64,
}

impl Simulation {
    /// Builds rig and kernel for a scenario (reference and run length are the caller's).
    ///
    /// # Errors
    /// The first invalid parameter.
    pub fn new(rig: RigParams, kernel: KernelParams, scenario: &Scenario) -> Result<Self, ParamError> {
        scenario.validate()?;
        if (rig.sample_time_s - kernel.sample_time_s).abs() > 1e-15 {
            return Err(ParamError {
                field: "loop.sample_time_s",
                reason: "rig and kernel must share one sample time",
                value: kernel.sample_time_s,
            });
        }
        let rig_sim = SimulatedRig::new(rig, scenario.external_force, scenario.seed)?;
        let mut k = Kernel::new(kernel, scenario.mode, scenario.compensation)?;
        k.set_feedforward(scenario.feedforward);
        if scenario.learning_cycles > 0 {
            if let Some(period_s) = scenario.reference.period_s() {
                k.learn_reference(period_s)?;
            }
        }
        let x0 = rig_sim.state().x_m;
        Ok(Self {
            rig: rig_sim,
            kernel: k,
            nominal: Mechanics::zoh(&kernel.nominal, kernel.sample_time_s),
            // With the rig's loop delay, the nominal model gets v_ctr with the same
            // timing: the previous value for the first delay_s of each period.
            nominal_delayed: (rig.delay_s > 0.0).then(|| {
                let delay = rig.delay_s.min(kernel.sample_time_s);
                (Mechanics::zoh(&kernel.nominal, delay), Mechanics::zoh(&kernel.nominal, kernel.sample_time_s - delay))
            }),
            nominal_state: Vector2::new(x0, 0.0),
            previous_v_ctr_v: None,
            sample_time_s: kernel.sample_time_s,
            period: 0,
        })
    }

    /// Time of the next period in s.
    pub fn time_s(&self) -> f64 {
        self.period as f64 * self.sample_time_s
    }

    /// One control period with setpoint `sp`: measure, step the kernel, advance the plant.
    ///
    /// # Errors
    /// A simulator failure (the kernel's faults are recorded, not errors).
    pub fn step(&mut self, sp: &Setpoint) -> Result<Record, RunError> {
        self.step_in(sp, None)
    }

    /// One control period as [`Simulation::step`], with the external force
    /// given instead of the scenario's environment: linear from `start_n` at
    /// the start of the period to `end_n` at its end (equal values hold it).
    /// The load cell measures it and the record carries it as `f_ext_n`.
    ///
    /// # Errors
    /// A non-finite force or a simulator failure.
    pub fn step_with_force(&mut self, sp: &Setpoint, start_n: f64, end_n: f64) -> Result<Record, RunError> {
        self.step_in(sp, Some((start_n, end_n)))
    }

    fn step_in(&mut self, sp: &Setpoint, force: Option<(f64, f64)>) -> Result<Record, RunError> {
        let t = self.time_s();
        if let Some((a, b)) = force {
            if !(a.is_finite() && b.is_finite()) {
                return Err(RunError::Sim { time_s: t, error: SimError::NonFiniteForce });
            }
        }
        let m: Measurement = match force {
            Some((f, _)) => self.rig.measure_with_force(f),
            None => self.rig.measure(),
        };
        let out: Output = self.kernel.step(&m, sp);
        let s = *self.rig.state();
        let f_ext = match force {
            Some((f, _)) => f,
            None => self.rig.external_force_n(),
        };
        let t_ratio = self.rig.params().plant.transformer_ratio_n_per_v;
        let tel = out.telemetry;
        let rec = Record {
            time_s: t,
            reference: sp.value,
            x_m: s.x_m,
            x_measured_m: m.position_m,
            x_hat_m: tel.observer.x_hat_m,
            x_nominal_m: self.nominal_state[0],
            voltage_command_v: out.voltage_v,
            voltage_v: s.voltage_v,
            voltage_measured_v: m.voltage_v,
            v_ctr_v: tel.v_ctr_v,
            u_c_v: tel.observer.u_c_v,
            v_h_v: s.v_h_v,
            v_h_hat_v: tel.v_h_hat_v,
            f_ext_n: f_ext,
            f_measured_n: m.force_n,
            f_d_hat_n: tel.observer.f_d_hat_n,
            f_ext_hat_n: tel.f_ext_hat_n,
            f_d_n: t_ratio * s.v_h_v + f_ext,
            fault_code: out.state.fault().map_or(0, |f| f.code()),
        };
        match force {
            Some((a, b)) => self.rig.advance_with_force_ramp(out.voltage_v, a, b),
            None => self.rig.advance(out.voltage_v),
        }
        .map_err(|error| RunError::Sim { time_s: t, error })?;
        if let Some((early, late)) = &self.nominal_delayed {
            let previous = self.previous_v_ctr_v.unwrap_or(tel.v_ctr_v);
            let mid = early.phi * self.nominal_state + early.gamma * previous;
            self.nominal_state = late.phi * mid + late.gamma * tel.v_ctr_v;
        } else {
            self.nominal_state = self.nominal.phi * self.nominal_state + self.nominal.gamma * tel.v_ctr_v;
        }
        self.previous_v_ctr_v = Some(tel.v_ctr_v);
        self.period += 1;
        Ok(rec)
    }

    /// Runs `periods` periods of `reference`, handing each record to `sink`.
    ///
    /// # Errors
    /// A simulator failure.
    pub fn run<S: Signal, F: FnMut(&Record)>(
        &mut self,
        reference: &S,
        periods: usize,
        mut sink: F,
    ) -> Result<Summary, RunError> {
        let mut summary = Summary::default();
        for _ in 0..periods {
            let sp = reference.sample(self.time_s());
            let rec = self.step(&sp)?;
            summary.note(self.kernel.state(), &rec, self.rig.step_count());
            sink(&rec);
        }
        Ok(summary)
    }
}

impl Summary {
    /// Counts one period and its sub-steps and keeps the first fault.
    fn note(&mut self, state: State, rec: &Record, work: crate::plant::StepCount) {
        if self.first_fault.is_none() {
            if let State::Faulted(f) = state {
                self.first_fault = Some((rec.time_s, f));
            }
        }
        self.periods += 1;
        self.substeps += u64::from(work.accepted) + u64::from(work.rejected);
    }
}

/// Runs `scenario` (its mode, compensation, feed-forward, seed and
/// environment) on samples given by the caller, one per control period
/// (`t = k Ts`): `reference` instead of the scenario's reference and
/// `external_force_n` (N, linear between samples) instead of its environment.
/// The run has as many periods as the arrays given (which must agree), or the
/// scenario's own length when neither is given. After its last sample a
/// reference or force is held.
///
/// # Errors
/// Empty, non-finite or mismatched samples (named `reference` or
/// `external_force_n`), invalid parameters, or a simulator failure.
pub fn run_samples<F: FnMut(&Record)>(
    rig: RigParams,
    kernel: KernelParams,
    scenario: &Scenario,
    reference: Option<&[f64]>,
    external_force_n: Option<&[f64]>,
    sink: F,
) -> Result<Summary, RunError> {
    run_samples_until(rig, kernel, scenario, reference, external_force_n, sink, |_| false)
}

/// [`run_samples`], asking `stop` after every period (with the number of
/// periods run) whether to end the run there; a stopped run returns what ran
/// (`Summary::periods`). A caller polls for a cancellation this way (the
/// bindings check for Ctrl-C every 1000 periods).
///
/// # Errors
/// As [`run_samples`].
pub fn run_samples_until<F: FnMut(&Record), S: FnMut(usize) -> bool>(
    rig: RigParams,
    kernel: KernelParams,
    scenario: &Scenario,
    reference: Option<&[f64]>,
    external_force_n: Option<&[f64]>,
    mut sink: F,
    mut stop: S,
) -> Result<Summary, RunError> {
    let ts = kernel.sample_time_s;
    let reference = match reference {
        Some(r) => Some(SampledReference::new(r, ts).map_err(|e| rename(e, "reference"))?),
        None => None,
    };
    let force = match external_force_n {
        Some(f) => Some(SampledReference::new(f, ts).map_err(|e| rename(e, "external_force_n"))?),
        None => None,
    };
    let periods = match (&reference, &force) {
        (Some(r), Some(f)) if r.len() != f.len() => {
            return Err(RunError::Param(ParamError {
                field: "external_force_n",
                reason: "must have as many samples as the reference",
                value: f.len() as f64,
            }))
        }
        (Some(r), _) => r.len(),
        (None, Some(f)) => f.len(),
        (None, None) => scenario.periods(ts),
    };
    let mut sim = Simulation::new(rig, kernel, scenario)?;
    let mut summary = Summary::default();
    for k in 0..periods {
        let sp = match &reference {
            Some(r) => r.at(k),
            None => scenario.reference.sample(sim.time_s()),
        };
        let rec = match &force {
            Some(f) => sim.step_with_force(&sp, f.at(k).value, f.at(k + 1).value)?,
            None => sim.step(&sp)?,
        };
        summary.note(sim.kernel.state(), &rec, sim.rig.step_count());
        sink(&rec);
        if stop(k + 1) {
            break;
        }
    }
    Ok(summary)
}

/// A sample array's error under the caller's name for it.
fn rename(e: ParamError, field: &'static str) -> ParamError {
    ParamError { field, ..e }
}

/// Runs a whole scenario on its own reference.
///
/// # Errors
/// Invalid parameters or a simulator failure.
pub fn run<F: FnMut(&Record)>(
    rig: RigParams,
    kernel: KernelParams,
    scenario: &Scenario,
    sink: F,
) -> Result<Summary, RunError> {
    let mut sim = Simulation::new(rig, kernel, scenario)?;
    let n = scenario.periods(kernel.sample_time_s);
    sim.run(&scenario.reference, n, sink)
}

/// Drives the simulated rig open-loop with a recorded command sequence (one
/// command per period, before the DAC), handing the true state at the start of
/// each period to `sink`. With the commands of a closed-loop run this measures
/// the simulator alone: the loop is not closed again, so an ADC code that flips
/// between two runs cannot change the commands (docs/simulator.md).
///
/// # Errors
/// Invalid parameters or a simulator failure.
pub fn replay<F: FnMut(&crate::plant::PlantState)>(
    rig: RigParams,
    environment: ExternalForce,
    commands: &[f64],
    mut sink: F,
) -> Result<(), RunError> {
    let mut sim = SimulatedRig::new(rig, environment, 0)?;
    for &u in commands {
        sink(sim.state());
        let time_s = sim.time_s();
        sim.advance(u).map_err(|error| RunError::Sim { time_s, error })?;
    }
    Ok(())
}
