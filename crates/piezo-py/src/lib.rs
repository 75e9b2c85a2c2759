//! Python bindings of piezo-smc: the `piezo_smc._native` extension module.
//!
//! Thin wrappers over `piezo_core`: the configuration (parse, validate, loop
//! analysis), whole-scenario runs returning NumPy arrays (run with the GIL
//! released), the kernel step by step, and the closed-loop simulation step by
//! step. Every error is a Python exception; nothing here panics on bad input.

use numpy::IntoPyArray;
use pyo3::create_exception;
use pyo3::exceptions::{
    PyFileNotFoundError, PyMemoryError, PyOSError, PyPermissionError, PyRuntimeError, PyValueError,
};
use pyo3::prelude::*;
use pyo3::types::{PyComplex, PyDict, PyList};

use piezo_core::analysis::LoopReport;
use piezo_core::config::{Config, DEFAULT_CONFIG_TOML};
use piezo_core::reference::{Setpoint, Signal};
use piezo_core::scenario::{Record, RunError, Simulation};
use piezo_core::{Kernel, Measurement, Mode, Output, Scenario, State};

create_exception!(
    _native,
    ConfigError,
    PyValueError,
    "A configuration that cannot be used (the message names the key and the reason)."
);
create_exception!(_native, SimulationError, PyRuntimeError, "The simulated rig failed during a run.");

fn config_err(e: impl std::fmt::Display) -> PyErr {
    ConfigError::new_err(e.to_string())
}

/// An OSError of the errno's subclass (FileNotFoundError, ...) that names the path.
fn os_err(e: &std::io::Error, path: &std::path::Path) -> PyErr {
    let reason = match e.kind() {
        std::io::ErrorKind::NotFound => "no such file".to_string(),
        std::io::ErrorKind::PermissionDenied => "permission denied".to_string(),
        std::io::ErrorKind::InvalidData => "not UTF-8 text".to_string(),
        _ => e.to_string(),
    };
    let args = (e.raw_os_error().unwrap_or(0), reason, path.display().to_string());
    match e.kind() {
        std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(args),
        std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(args),
        std::io::ErrorKind::InvalidData => {
            ConfigError::new_err(format!("{}: not a text file (not UTF-8)", path.display()))
        }
        _ => PyOSError::new_err(args),
    }
}

fn run_err(e: &RunError) -> PyErr {
    match e {
        RunError::Param(p) => ConfigError::new_err(p.to_string()),
        RunError::Sim { .. } => SimulationError::new_err(e.to_string()),
    }
}

fn parse_mode(mode: &str) -> PyResult<Mode> {
    match mode {
        "open_loop" => Ok(Mode::OpenLoop),
        "position" => Ok(Mode::Position),
        "force" => Ok(Mode::Force),
        other => {
            Err(PyValueError::new_err(format!("unknown mode `{other}` (expected one of: open_loop, position, force)")))
        }
    }
}

fn state_name(s: State) -> &'static str {
    match s {
        State::Running => "running",
        State::Stopping => "stopping",
        State::Stopped => "stopped",
        State::Faulted(_) => "faulted",
    }
}

/// A parsed and validated configuration (immutable).
#[pyclass(name = "Config", module = "piezo_smc._native", frozen)]
struct PyConfig {
    inner: Config,
    text: String,
}

impl PyConfig {
    fn scenario_of(&self, name: &str) -> PyResult<Scenario> {
        self.inner.scenario(name).map(|s| s.scenario()).map_err(|e| PyValueError::new_err(e.to_string()))
    }
}

fn loop_dict<'py>(py: Python<'py>, r: &LoopReport) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("spectral_radius", r.spectral_radius)?;
    d.set_item("modulus_margin", r.modulus_margin)?;
    d.set_item("gain_margin", r.gain_margin)?;
    let poles = PyList::empty(py);
    for p in r.poles() {
        poles.append(PyComplex::from_doubles(py, p.re, p.im))?;
    }
    d.set_item("poles", poles)?;
    d.set_item("stable", r.is_stable())?;
    Ok(d)
}

#[pymethods]
impl PyConfig {
    /// Parses and validates a TOML document. Raises ConfigError.
    #[staticmethod]
    fn from_toml(text: &str) -> PyResult<Self> {
        let inner = Config::from_toml_str(text).map_err(config_err)?;
        Ok(Self { inner, text: text.to_owned() })
    }

    /// Reads, parses and validates a TOML file. Raises OSError or ConfigError.
    #[staticmethod]
    fn load(path: std::path::PathBuf) -> PyResult<Self> {
        let text = std::fs::read_to_string(&path).map_err(|e| os_err(&e, &path))?;
        let inner =
            Config::from_toml_str(&text).map_err(|e| ConfigError::new_err(format!("{}: {e}", path.display())))?;
        Ok(Self { inner, text })
    }

    /// The default configuration (configs/pst150.toml, built in).
    #[staticmethod]
    fn default() -> PyResult<Self> {
        Self::from_toml(DEFAULT_CONFIG_TOML)
    }

    /// The TOML text this configuration was parsed from.
    #[getter]
    fn text(&self) -> &str {
        &self.text
    }

    /// The control period in s.
    #[getter]
    fn sample_time_s(&self) -> f64 {
        self.inner.loop_.sample_time_s
    }

    /// Scenario names, sorted.
    fn scenario_names(&self) -> Vec<String> {
        self.inner.scenario.keys().cloned().collect()
    }

    /// A scenario's settings and the paper's value, as a dict.
    fn scenario_info<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyDict>> {
        let sc = self.inner.scenario(name).map_err(|e| PyValueError::new_err(e.to_string()))?;
        let s = sc.scenario();
        let d = PyDict::new(py);
        d.set_item("name", name)?;
        d.set_item("description", sc.description.clone())?;
        d.set_item("mode", s.mode.name())?;
        d.set_item("compensation", s.compensation)?;
        d.set_item("feedforward", s.feedforward)?;
        d.set_item("duration_s", s.duration_s)?;
        d.set_item("metric_from_s", s.metric_from_s)?;
        d.set_item("seed", s.seed)?;
        d.set_item("periods", s.periods(self.inner.loop_.sample_time_s))?;
        d.set_item("paper_value", sc.paper_value)?;
        d.set_item("paper_claim", sc.paper_claim.clone())?;
        Ok(d)
    }

    /// The discrete-time loop analysis: {loop: {spectral_radius, modulus_margin, gain_margin, poles, stable}}.
    fn analysis<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let a = self.inner.analysis();
        let d = PyDict::new(py);
        d.set_item("observer", loop_dict(py, &a.observer)?)?;
        d.set_item("position", loop_dict(py, &a.position)?)?;
        d.set_item("compensated_open_loop", loop_dict(py, &a.compensated_open_loop)?)?;
        d.set_item("compensated_position", loop_dict(py, &a.compensated_position)?)?;
        d.set_item("small_signal_position", loop_dict(py, &a.small_signal_position)?)?;
        d.set_item("small_signal_compensated_open_loop", loop_dict(py, &a.small_signal_compensated_open_loop)?)?;
        d.set_item("small_signal_compensated_position", loop_dict(py, &a.small_signal_compensated_position)?)?;
        Ok(d)
    }

    fn __repr__(&self) -> String {
        format!("Config(scenarios={:?}, sample_time_s={})", self.scenario_names(), self.inner.loop_.sample_time_s)
    }
}

/// Every Record field, one column each.
macro_rules! record_columns {
    ($mac:ident) => {
        $mac!(
            time_s,
            reference,
            x_m,
            x_measured_m,
            x_hat_m,
            x_nominal_m,
            voltage_command_v,
            voltage_v,
            voltage_measured_v,
            v_ctr_v,
            u_c_v,
            v_h_v,
            v_h_hat_v,
            f_ext_n,
            f_measured_n,
            f_d_hat_n,
            f_ext_hat_n,
            f_d_n
        );
    };
}

macro_rules! columns_struct {
    ($($f:ident),*) => {
        #[derive(Default)]
        struct Columns {
            $($f: Vec<f64>,)*
            fault_code: Vec<u16>,
        }
        impl Columns {
            /// Room for `n` records, or `Err` if the memory cannot be had.
            fn try_with_capacity(n: usize) -> Result<Self, ()> {
                let mut c = Self::default();
                $(c.$f.try_reserve_exact(n).map_err(|_| ())?;)*
                c.fault_code.try_reserve_exact(n).map_err(|_| ())?;
                Ok(c)
            }
            fn push(&mut self, r: &Record) {
                $(self.$f.push(r.$f);)*
                self.fault_code.push(r.fault_code);
            }
            fn into_dict<'py>(self, py: Python<'py>, d: &Bound<'py, PyDict>) -> PyResult<()> {
                $(d.set_item(stringify!($f), self.$f.into_pyarray(py))?;)*
                d.set_item("fault_code", self.fault_code.into_pyarray(py))?;
                Ok(())
            }
        }
        /// The record field names, in order.
        const RECORD_FIELDS: &[&str] = &[$(stringify!($f),)* "fault_code"];
        /// Bytes of one record in [`Columns`].
        const RECORD_BYTES: usize = [$(stringify!($f),)*].len() * 8 + 2;
        fn record_dict<'py>(py: Python<'py>, r: &Record) -> PyResult<Bound<'py, PyDict>> {
            let d = PyDict::new(py);
            $(d.set_item(stringify!($f), r.$f)?;)*
            d.set_item("fault_code", r.fault_code)?;
            Ok(d)
        }
    };
}
record_columns!(columns_struct);

/// Periods simulated per release of the GIL in [`simulate`]: between two
/// chunks the run checks for signals, so Ctrl-C stops it within one chunk
/// (about 2 ms of simulation at 1-2 us per period).
const CHUNK_PERIODS: usize = 1000;

/// Runs scenario `scenario_name` of `config` to its end in Rust, with the GIL
/// released, and returns {field: numpy array} for every record field plus
/// `first_fault` (str or None) and `first_fault_time_s` (float or None).
/// The run goes in chunks of [`CHUNK_PERIODS`] and checks for signals between
/// them: Ctrl-C raises KeyboardInterrupt at once. The records are allocated up
/// front (MemoryError, with the size, if they do not fit).
#[pyfunction]
fn simulate<'py>(py: Python<'py>, config: PyRef<'py, PyConfig>, scenario_name: &str) -> PyResult<Bound<'py, PyDict>> {
    let scenario = config.scenario_of(scenario_name)?;
    let rig = config.inner.rig_params();
    let kp = config.inner.kernel_params();
    drop(config);
    let periods = scenario.periods(kp.sample_time_s);
    let mut cols = Columns::try_with_capacity(periods).map_err(|()| {
        PyMemoryError::new_err(format!(
            "simulate `{scenario_name}`: {periods} periods need {:.1} MB for the records, which cannot be allocated",
            (periods as f64) * RECORD_BYTES as f64 / 1e6
        ))
    })?;
    let mut sim = Simulation::new(rig, kp, &scenario).map_err(config_err)?;
    let mut first_fault = None;
    let mut done = 0;
    while done < periods {
        let n = CHUNK_PERIODS.min(periods - done);
        let summary = py.detach(|| sim.run(&scenario.reference, n, |r| cols.push(r))).map_err(|e| run_err(&e))?;
        if first_fault.is_none() {
            first_fault = summary.first_fault;
        }
        done += n;
        py.check_signals()?;
    }
    let d = PyDict::new(py);
    cols.into_dict(py, &d)?;
    match first_fault {
        Some((t, f)) => {
            d.set_item("first_fault", format!("{}: {f}", f.name()))?;
            d.set_item("first_fault_time_s", t)?;
        }
        None => {
            d.set_item("first_fault", py.None())?;
            d.set_item("first_fault_time_s", py.None())?;
        }
    }
    Ok(d)
}

fn output_dict<'py>(py: Python<'py>, out: &Output) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let t = &out.telemetry;
    d.set_item("voltage_v", out.voltage_v)?;
    d.set_item("state", state_name(out.state))?;
    match out.state.fault() {
        Some(f) => {
            d.set_item("fault", format!("{}: {f}", f.name()))?;
            d.set_item("fault_code", f.code())?;
        }
        None => {
            d.set_item("fault", py.None())?;
            d.set_item("fault_code", 0u16)?;
        }
    }
    d.set_item("x_hat_m", t.observer.x_hat_m)?;
    d.set_item("u_c_v", t.observer.u_c_v)?;
    d.set_item("f_d_hat_n", t.observer.f_d_hat_n)?;
    d.set_item("sigma_obs_m_per_s", t.observer.sigma_m_per_s)?;
    d.set_item("v_h_hat_v", t.v_h_hat_v)?;
    d.set_item("f_hys_hat_n", t.f_hys_hat_n)?;
    d.set_item("f_ext_hat_n", t.f_ext_hat_n)?;
    d.set_item("v_ctr_v", t.v_ctr_v)?;
    d.set_item("sigma_ctr", t.sigma_ctr)?;
    d.set_item("error", t.error)?;
    d.set_item("limited", t.limited)?;
    d.set_item("hysteresis_held", t.hysteresis_held)?;
    Ok(d)
}

/// The real-time kernel, one `step` per control period.
#[pyclass(name = "Kernel", module = "piezo_smc._native")]
struct PyKernel {
    inner: Kernel,
}

#[pymethods]
impl PyKernel {
    /// `Kernel(config, mode="position", compensation=False)`; mode is
    /// "open_loop", "position" or "force".
    #[new]
    #[pyo3(signature = (config, mode = "position", compensation = false))]
    fn new(config: PyRef<'_, PyConfig>, mode: &str, compensation: bool) -> PyResult<Self> {
        let mode = parse_mode(mode)?;
        let inner = Kernel::new(config.inner.kernel_params(), mode, compensation).map_err(config_err)?;
        Ok(Self { inner })
    }

    /// One control period. NaN or out-of-range measurements latch a fault
    /// (state "faulted", safe voltage); they are not exceptions.
    #[pyo3(signature = (sequence, position_m, force_n, voltage_v, value, rate = 0.0, accel = 0.0))]
    #[allow(clippy::too_many_arguments)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        sequence: i64,
        position_m: f64,
        force_n: f64,
        voltage_v: f64,
        value: f64,
        rate: f64,
        accel: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let sequence = u32::try_from(sequence)
            .map_err(|_| PyValueError::new_err(format!("sequence must be in [0, 2**32), got {sequence}")))?;
        let m = Measurement { sequence, position_m, force_n, voltage_v };
        let sp = Setpoint { value, rate, accel };
        let out = self.inner.step(&m, &sp);
        output_dict(py, &out)
    }

    /// "running", "stopping", "stopped" or "faulted".
    #[getter]
    fn state(&self) -> &'static str {
        state_name(self.inner.state())
    }

    /// The latched fault ("name: message") or None.
    #[getter]
    fn fault(&self) -> Option<String> {
        self.inner.state().fault().map(|f| format!("{}: {f}", f.name()))
    }

    /// The mode name.
    #[getter]
    fn mode(&self) -> &'static str {
        self.inner.mode().name()
    }

    /// Whether disturbance compensation is on.
    #[getter]
    fn compensation(&self) -> bool {
        self.inner.compensation()
    }

    /// Ramp to the safe voltage at the slew limit.
    fn request_stop(&mut self) {
        self.inner.request_stop();
    }

    /// Back to the initial state (clears a latched fault).
    fn reset(&mut self) {
        self.inner.reset();
    }
}

/// The kernel and the simulated rig in closed loop, one period per `step()`,
/// on the scenario's own reference.
#[pyclass(name = "Simulation", module = "piezo_smc._native")]
struct PySimulation {
    inner: Simulation,
    scenario: Scenario,
    periods: usize,
}

#[pymethods]
impl PySimulation {
    #[new]
    fn new(config: PyRef<'_, PyConfig>, scenario_name: &str) -> PyResult<Self> {
        let scenario = config.scenario_of(scenario_name)?;
        let inner =
            Simulation::new(config.inner.rig_params(), config.inner.kernel_params(), &scenario).map_err(config_err)?;
        let periods = scenario.periods(config.inner.loop_.sample_time_s);
        Ok(Self { inner, scenario, periods })
    }

    /// One period: returns the record (dict of floats, fault_code int).
    fn step<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let sp = self.scenario.reference.sample(self.inner.time_s());
        let rec = self.inner.step(&sp).map_err(|e| run_err(&e))?;
        record_dict(py, &rec)
    }

    /// Time of the next period in s.
    #[getter]
    fn time_s(&self) -> f64 {
        self.inner.time_s()
    }

    /// Periods in the whole scenario.
    #[getter]
    fn periods(&self) -> usize {
        self.periods
    }

    /// The kernel's state name.
    #[getter]
    fn state(&self) -> &'static str {
        state_name(self.inner.kernel.state())
    }
}

/// The piezo_smc native module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("DEFAULT_CONFIG_TOML", DEFAULT_CONFIG_TOML)?;
    m.add("ConfigError", py.get_type::<ConfigError>())?;
    m.add("SimulationError", py.get_type::<SimulationError>())?;
    m.add_class::<PyConfig>()?;
    m.add_class::<PyKernel>()?;
    m.add_class::<PySimulation>()?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("RECORD_FIELDS", pyo3::types::PyTuple::new(py, RECORD_FIELDS)?)?;
    Ok(())
}
