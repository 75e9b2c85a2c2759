//! Python bindings of piezo-smc: the `piezo_smc._native` extension module.
//!
//! Thin wrappers over `piezo_core`: the configuration (parse, validate, loop
//! analysis), whole-scenario runs returning NumPy arrays (run with the GIL
//! released), the kernel step by step, and the closed-loop simulation step by
//! step. Every error is a Python exception; nothing here panics on bad input.

use numpy::{IntoPyArray, PyReadonlyArray1};
use pyo3::basic::CompareOp;
use pyo3::create_exception;
use pyo3::exceptions::{
    PyFileNotFoundError, PyMemoryError, PyOSError, PyPermissionError, PyRuntimeError, PyTypeError, PyValueError,
};
use pyo3::prelude::*;
use pyo3::types::{PyComplex, PyDict, PyList, PyTuple};

mod rigs;
mod toml_py;

use piezo_core::analysis::LoopReport;
use piezo_core::config::{Config, DEFAULT_CONFIG_TOML};
use piezo_core::plant::ExternalForce;
use piezo_core::reference::{Reference, Setpoint, Signal};
use piezo_core::scenario::{Record, RunError, Simulation, Summary};
use piezo_core::{Kernel, Measurement, Mode, Output, Scenario, SimulatedRig, State};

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
        "position_pid" => Ok(Mode::PositionPid),
        other => Err(PyValueError::new_err(format!(
            "unknown mode `{other}` (expected one of: open_loop, position, force, position_pid)"
        ))),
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
    /// The loop analysis the validation computed (`analysis()` returns it).
    analysed: piezo_core::analysis::Analysis,
}

impl PyConfig {
    fn scenario_of(&self, name: &str) -> PyResult<Scenario> {
        self.inner.scenario(name).map(|s| s.scenario()).map_err(|e| PyValueError::new_err(e.to_string()))
    }
}

/// Every loop of an analysis with its Python name (the PID baseline's loops
/// only with `[pid]`, the learning gains' loops only with `[learning.controller]`,
/// the stiffened observer's only with `[observer_model]`).
fn analysis_loops(a: &piezo_core::analysis::Analysis) -> Vec<(&'static str, LoopReport)> {
    let mut loops = vec![
        ("observer", a.observer),
        ("position", a.position),
        ("compensated_open_loop", a.compensated_open_loop),
        ("compensated_position", a.compensated_position),
        ("small_signal_position", a.small_signal_position),
        ("small_signal_compensated_open_loop", a.small_signal_compensated_open_loop),
        ("small_signal_compensated_position", a.small_signal_compensated_position),
    ];
    if let (Some(r), Some(s)) = (a.pid_position, a.small_signal_pid_position) {
        loops.push(("pid_position", r));
        loops.push(("small_signal_pid_position", s));
    }
    if let (Some(a1), Some(a2), Some(a3), Some(a4)) = (
        a.learning_position,
        a.small_signal_learning_position,
        a.learning_compensated_position,
        a.small_signal_learning_compensated_position,
    ) {
        loops.push(("learning_position", a1));
        loops.push(("small_signal_learning_position", a2));
        loops.push(("learning_compensated_position", a3));
        loops.push(("small_signal_learning_compensated_position", a4));
    }
    if let Some(r) = a.stiffened_observer {
        loops.push(("stiffened_observer", r));
    }
    loops
}

fn loop_dict<'py>(py: Python<'py>, r: &LoopReport) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("spectral_radius", r.spectral_radius)?;
    d.set_item("modulus_margin", r.modulus_margin)?;
    d.set_item("gain_margin", r.gain_margin)?;
    d.set_item("phase_margin_deg", r.phase_margin_deg)?;
    d.set_item("crossover_hz", r.crossover_hz)?;
    d.set_item("bandwidth_hz", r.bandwidth_hz)?;
    d.set_item("sensitivity_peak", r.sensitivity_peak)?;
    d.set_item("sensitivity_peak_hz", r.sensitivity_peak_hz)?;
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
    ///
    /// The parsing, the validation and the loop analysis run without the GIL, so that
    /// other Python threads (e.g. `tune`'s simulation threads) go on meanwhile.
    fn from_toml(py: Python<'_>, text: &str) -> PyResult<Self> {
        let (inner, analysed) = py.detach(|| Config::from_toml_str_analysed(text)).map_err(config_err)?;
        Ok(Self { inner, text: text.to_owned(), analysed })
    }

    /// Reads, parses and validates a TOML file. Raises OSError or ConfigError.
    #[staticmethod]
    fn load(py: Python<'_>, path: std::path::PathBuf) -> PyResult<Self> {
        let text = std::fs::read_to_string(&path).map_err(|e| os_err(&e, &path))?;
        let (inner, analysed) = py
            .detach(|| Config::from_toml_str_analysed(&text))
            .map_err(|e| ConfigError::new_err(format!("{}: {e}", path.display())))?;
        Ok(Self { inner, text, analysed })
    }

    /// The default configuration (configs/pst150.toml, built in).
    #[staticmethod]
    fn default(py: Python<'_>) -> PyResult<Self> {
        Self::from_toml(py, DEFAULT_CONFIG_TOML)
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
        d.set_item("learning_cycles", s.learning_cycles)?;
        d.set_item("periods", s.periods(self.inner.loop_.sample_time_s))?;
        d.set_item("paper_value", sc.paper_value)?;
        d.set_item("paper_claim", sc.paper_claim.clone())?;
        Ok(d)
    }

    /// Where the simulated rig's Duhem law (7) is well-posed (paper-notes note 10):
    /// {a_f, limit_f (2 b + C), globally_well_posed, quasi_static_sweep_v,
    /// step_from_rest_v} (the two bounds None where the amplifier's range stays inside).
    /// Runs about 30 short open-loop simulations when `a >= 2 b + C` (milliseconds).
    fn hysteresis_domain<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let rig = self.inner.rig_params();
        let h = py.detach(|| piezo_core::plant::hysteresis_domain(&rig)).map_err(config_err)?;
        let d = PyDict::new(py);
        d.set_item("a_f", h.a_f)?;
        d.set_item("limit_f", h.limit_f)?;
        d.set_item("globally_well_posed", h.globally_well_posed)?;
        d.set_item("quasi_static_sweep_v", h.quasi_static_sweep_v)?;
        d.set_item("step_from_rest_v", h.step_from_rest_v)?;
        Ok(d)
    }

    /// The discrete-time loop analysis: {loop: {spectral_radius, modulus_margin, gain_margin,
    /// phase_margin_deg, crossover_hz, bandwidth_hz, sensitivity_peak, sensitivity_peak_hz, poles, stable}}.
    fn analysis<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (name, r) in analysis_loops(&self.analysed) {
            d.set_item(name, loop_dict(py, &r)?)?;
        }
        Ok(d)
    }

    /// The convergence of the learned feed-forward with these settings (checked
    /// as `[learning]` is: `ValueError` naming the field) on the position loop of
    /// `mode` (`position` or `position_pid`, with or without `compensation` and
    /// the nominal `feedforward`), with this configuration's other gains:
    /// {"rig": {"convergence_factor", "worst_frequency_hz"}, "small_signal": {...}},
    /// the factor `sup_w |Q (1 - L e^(jw lead) G)|` (below 1: converges; what
    /// `Config.from_toml` requires of every scenario that learns), with the
    /// configuration's `[learning.controller]` when it has one.
    #[pyo3(signature = (gain, lead_periods, q_cutoff_hz, mode = "position", compensation = false, feedforward = true))]
    #[allow(clippy::too_many_arguments)]
    fn learning_convergence<'py>(
        &self,
        py: Python<'py>,
        gain: f64,
        lead_periods: u32,
        q_cutoff_hz: f64,
        mode: &str,
        compensation: bool,
        feedforward: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mode = parse_mode(mode)?;
        let mut kernel = self.inner.kernel_params();
        let params = piezo_core::learning::LearningParams {
            gain,
            lead_periods,
            q_cutoff_hz,
            reference_tolerance_m: 1.0e-9,
            error_window_m: 1.0e-6,
            // The position law while learning stays the configuration's.
            controller: kernel.learning.and_then(|l| l.controller),
        };
        params.validate(kernel.sample_time_s).map_err(|e| PyValueError::new_err(e.to_string()))?;
        kernel.learning = Some(params);
        let Some(reports) =
            piezo_core::analysis::learning_convergence(&kernel, &self.inner.plant, mode, compensation, feedforward)
        else {
            return Err(PyValueError::new_err(format!(
                "mode `{}` has no position loop to learn on (expected position or position_pid)",
                mode.name()
            )));
        };
        let d = PyDict::new(py);
        for (plant, r) in ["rig", "small_signal"].into_iter().zip(reports.iter()) {
            let f = PyDict::new(py);
            f.set_item("convergence_factor", r.convergence_factor)?;
            f.set_item("worst_frequency_hz", r.worst_frequency_hz)?;
            d.set_item(plant, f)?;
        }
        Ok(d)
    }

    /// The closed loop `G` from a correction of the position reference to the
    /// position in `mode` (what the learned feed-forward learns through), on the
    /// rig and on its small-signal plant, at `frequencies_hz` (in (0, Nyquist]):
    /// {"frequency_hz", "rig", "small_signal"} as numpy arrays (complex128 but the first).
    #[pyo3(signature = (frequencies_hz, mode = "position", compensation = false, feedforward = true))]
    fn reference_to_position_response<'py>(
        &self,
        py: Python<'py>,
        frequencies_hz: &Bound<'py, PyAny>,
        mode: &str,
        compensation: bool,
        feedforward: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mode = parse_mode(mode)?;
        let ts = self.inner.loop_.sample_time_s;
        let freqs: Vec<f64> = samples(py, "frequencies_hz", frequencies_hz, ts)?;
        if let Some(bad) = freqs.iter().find(|f| !(**f > 0.0 && **f <= 0.5 / ts * (1.0 + 1e-12))) {
            return Err(PyValueError::new_err(format!(
                "frequencies_hz must lie in (0, Nyquist = {} Hz]; got {bad}",
                0.5 / ts
            )));
        }
        let kernel = self.inner.kernel_params();
        let d = PyDict::new(py);
        d.set_item("frequency_hz", freqs.clone().into_pyarray(py))?;
        for (name, plant) in
            [("rig", self.inner.plant), ("small_signal", piezo_core::analysis::small_signal_plant(&self.inner.plant))]
        {
            let mut out = vec![Default::default(); freqs.len()];
            piezo_core::analysis::reference_to_position_response(
                &kernel,
                &plant,
                mode,
                compensation,
                feedforward,
                &freqs,
                &mut out,
            )
            .ok_or_else(|| {
                PyValueError::new_err(format!(
                    "mode `{}` has no position loop here (expected position, or position_pid with [pid])",
                    mode.name()
                ))
            })?;
            let z: Vec<numpy::Complex64> = out.iter().map(|c| numpy::Complex64::new(c.re, c.im)).collect();
            d.set_item(name, z.into_pyarray(py))?;
        }
        Ok(d)
    }

    /// Each loop's return ratio `L` at `frequencies_hz` (default: 400 log-spaced
    /// from 1 Hz to Nyquist): {loop: {"frequency_hz", "open_loop", "sensitivity",
    /// "complementary_sensitivity"}} as numpy arrays (complex128 but the first).
    #[pyo3(signature = (frequencies_hz = None))]
    fn frequency_response<'py>(
        &self,
        py: Python<'py>,
        frequencies_hz: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let ts = self.inner.loop_.sample_time_s;
        let freqs: Vec<f64> = match frequencies_hz {
            Some(f) => samples(py, "frequencies_hz", f, ts)?,
            None => {
                let (lo, hi) = (1.0f64, 0.5 / ts);
                (0..400).map(|i| lo * (hi / lo).powf(f64::from(i) / 399.0)).collect()
            }
        };
        if let Some(bad) = freqs.iter().find(|f| !(**f > 0.0 && **f <= 0.5 / ts * (1.0 + 1e-12))) {
            return Err(PyValueError::new_err(format!(
                "frequencies_hz must lie in (0, Nyquist = {} Hz]; got {bad}",
                0.5 / ts
            )));
        }
        let d = PyDict::new(py);
        for (name, r) in analysis_loops(&self.analysed) {
            let Some(_) = r.open_loop_response(1.0) else { continue };
            let l: Vec<numpy::Complex64> = freqs
                .iter()
                .map(|f| {
                    r.open_loop_response(*f)
                        .map_or(numpy::Complex64::new(f64::NAN, 0.0), |z| numpy::Complex64::new(z.re, z.im))
                })
                .collect();
            let one = numpy::Complex64::new(1.0, 0.0);
            let s: Vec<_> = l.iter().map(|x| one / (one + x)).collect();
            let t: Vec<_> = l.iter().map(|x| x / (one + x)).collect();
            let e = PyDict::new(py);
            e.set_item("frequency_hz", freqs.clone().into_pyarray(py))?;
            e.set_item("open_loop", l.into_pyarray(py))?;
            e.set_item("sensitivity", s.into_pyarray(py))?;
            e.set_item("complementary_sensitivity", t.into_pyarray(py))?;
            d.set_item(name, e)?;
        }
        Ok(d)
    }

    /// Each loop's return ratio as a discrete transfer function:
    /// {loop: {"num", "den" (lists, descending powers of z), "dt" (s)}}, for
    /// python-control's `TransferFunction(num, den, dt)` or SciPy's `dlti`.
    fn loop_transfer_functions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        for (name, r) in analysis_loops(&self.analysed) {
            let Some((num, den)) = r.open_loop_coefficients() else { continue };
            // Drop the leading zeros (keep at least one coefficient).
            let trim = |c: &[f64]| -> Vec<f64> {
                let first = c.iter().position(|v| *v != 0.0).unwrap_or(c.len().saturating_sub(1));
                c[first..].to_vec()
            };
            let e = PyDict::new(py);
            e.set_item("num", trim(&num))?;
            e.set_item("den", trim(&den))?;
            e.set_item("dt", self.inner.loop_.sample_time_s)?;
            d.set_item(name, e)?;
        }
        Ok(d)
    }

    /// A new, validated Config with `changes` applied: {"plant.mass_kg": 3.0e-3, ...}.
    /// Keys are dotted paths of the TOML file (docs/config.md); `None` removes a
    /// key (it takes its default). The text keeps its comments. Raises ConfigError
    /// (naming the key) if the result is not a valid configuration.
    fn replace(&self, changes: &Bound<'_, PyDict>) -> PyResult<Self> {
        let text = toml_py::replace(&self.text, changes)?;
        let (inner, analysed) = changes.py().detach(|| Config::from_toml_str_analysed(&text)).map_err(config_err)?;
        Ok(Self { inner, text, analysed })
    }

    /// The configuration's TOML tables as nested dicts: as the text writes them
    /// (a key it leaves out is absent), or with `defaults=True` the settings in
    /// effect, each key the text leaves out at the default it took (docs/config.md;
    /// the scenario tables as written).
    #[pyo3(signature = (defaults = false))]
    fn to_dict<'py>(&self, py: Python<'py>, defaults: bool) -> PyResult<Bound<'py, PyDict>> {
        if defaults {
            let effective = self.inner.effective_toml().map_err(|e| ConfigError::new_err(e.to_string()))?;
            toml_py::document_with_defaults_to_py(py, &self.text, &effective)
        } else {
            toml_py::document_to_py(py, &self.text)
        }
    }

    /// Parses and validates nested dicts of the TOML layout (as `to_dict` returns). Raises ConfigError.
    #[staticmethod]
    fn from_dict(tables: &Bound<'_, PyDict>) -> PyResult<Self> {
        Self::from_toml(tables.py(), &toml_py::document_from_py(tables)?)
    }

    fn __richcmp__(&self, other: &Bound<'_, PyAny>, op: CompareOp) -> PyResult<Py<PyAny>> {
        let py = other.py();
        let Ok(other) = other.cast::<PyConfig>() else {
            return Ok(py.NotImplemented());
        };
        let equal = self.inner == other.get().inner;
        Ok(match op {
            CompareOp::Eq => equal.into_pyobject(py)?.to_owned().into_any().unbind(),
            CompareOp::Ne => (!equal).into_pyobject(py)?.to_owned().into_any().unbind(),
            _ => py.NotImplemented(),
        })
    }

    /// Pickles as its text (for multiprocessing).
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyTuple>> {
        let from_toml = slf.get_type().getattr("from_toml")?;
        PyTuple::new(slf.py(), [from_toml, PyTuple::new(slf.py(), [slf.get().text.as_str()])?.into_any()])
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
            fn with_capacity(n: usize) -> Self {
                Self { $($f: Vec::with_capacity(n),)* fault_code: Vec::with_capacity(n) }
            }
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

/// Periods between two checks for signals in [`simulate`] (about 2 ms of
/// simulation at 1-2 us per period), so Ctrl-C stops a run at once.
pub(crate) const CHECK_SIGNALS_PERIODS: usize = 1000;

/// One sample array from Python: 1-D, real (float or integer dtype), not
/// empty, every sample finite; `name` names it in errors.
fn samples(py: Python<'_>, name: &str, obj: &Bound<'_, PyAny>, sample_time_s: f64) -> PyResult<Vec<f64>> {
    let np = py.import("numpy")?;
    let arr = np
        .call_method1("asarray", (obj,))
        .map_err(|e| PyTypeError::new_err(format!("{name}: not convertible to an array ({})", e.value(py))))?;
    let shape: Vec<usize> = arr.getattr("shape")?.extract()?;
    let dtype = arr.getattr("dtype")?;
    let kind: String = dtype.getattr("kind")?.extract()?;
    if shape.len() != 1 {
        return Err(PyValueError::new_err(format!(
            "{name} must be a 1-D array, one sample per control period (every {sample_time_s} s); got shape {shape:?}"
        )));
    }
    if !matches!(kind.as_str(), "f" | "i" | "u") {
        return Err(PyTypeError::new_err(format!(
            "{name} must hold real numbers (a float or integer dtype); got dtype {}",
            dtype.str()?
        )));
    }
    if shape[0] == 0 {
        return Err(PyValueError::new_err(format!("{name} must not be empty")));
    }
    let arr = arr.call_method1("astype", ("float64",))?;
    let ro: PyReadonlyArray1<'_, f64> = arr.extract()?;
    let v = ro.as_array().to_vec();
    if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(PyValueError::new_err(format!("{name}[{i}] is {x}: every sample must be finite")));
    }
    Ok(v)
}

/// `first_fault` ("name: reason" or None) and `first_fault_time_s` (float or None) of a run.
fn set_first_fault<'py>(py: Python<'py>, d: &Bound<'py, PyDict>, summary: &Summary) -> PyResult<()> {
    match summary.first_fault {
        Some((t, f)) => {
            d.set_item("first_fault", format!("{}: {f}", f.name()))?;
            d.set_item("first_fault_time_s", t)?;
        }
        None => {
            d.set_item("first_fault", py.None())?;
            d.set_item("first_fault_time_s", py.None())?;
        }
    }
    Ok(())
}

/// The configured rig's value of every parameter `simulate_rigs` can vary: {key: value}.
#[pyfunction]
fn rig_parameters<'py>(py: Python<'py>, config: PyRef<'py, PyConfig>) -> PyResult<Bound<'py, PyDict>> {
    rigs::rig_values(py, &config)
}

/// Run settings given from Python; `None` takes the scenario's value, or the
/// ad-hoc default without a scenario.
struct RunOptions {
    mode: Option<Mode>,
    compensation: Option<bool>,
    feedforward: Option<bool>,
    seed: Option<u64>,
}

impl PyConfig {
    /// The named scenario with `opts` applied, or (no name) an ad-hoc one of
    /// `periods` periods: position mode, compensation and feed-forward on,
    /// seed 1, no external force.
    fn run_scenario(&self, name: Option<&str>, opts: &RunOptions, periods: usize) -> PyResult<Scenario> {
        let mut sc = match name {
            Some(n) => self.scenario_of(n)?,
            None => Scenario {
                mode: Mode::Position,
                compensation: true,
                feedforward: true,
                duration_s: periods.max(1) as f64 * self.inner.loop_.sample_time_s,
                metric_from_s: 0.0,
                seed: 1,
                reference: Reference::Constant { value: 0.0 },
                external_force: ExternalForce::None,
                learning_cycles: 0,
            },
        };
        if let Some(m) = opts.mode {
            sc.mode = m;
        }
        if let Some(c) = opts.compensation {
            sc.compensation = c;
        }
        if let Some(f) = opts.feedforward {
            sc.feedforward = f;
        }
        if let Some(s) = opts.seed {
            sc.seed = s;
        }
        Ok(sc)
    }
}

/// Runs a scenario of `config` in Rust, with the GIL released, and returns
/// {field: numpy array} for every record field plus `first_fault` (str or
/// None), `first_fault_time_s` (float or None), `substeps` (int: the simulator's
/// steps over the run, closed-form, Taylor and Runge-Kutta steps, accepted and
/// redone, its deterministic work) and the
/// run's settings (`scenario`, `mode`, `compensation`, `feedforward`, `seed`,
/// `sample_time_s`).
///
/// `reference` and `external_force` (N) are sample arrays, one per control
/// period (`t = k Ts`), replacing the scenario's; the run has as many periods
/// as they have samples. Without a scenario a reference is required, and the
/// run is in position mode with compensation and feed-forward on, seed 1,
/// unless `mode`, `compensation`, `feedforward` or `seed` say otherwise.
///
/// Every [`CHECK_SIGNALS_PERIODS`] periods the run takes the GIL back for a
/// moment to check for signals: Ctrl-C raises KeyboardInterrupt at once. The
/// records are allocated up front (MemoryError, with the size, if they do not fit).
#[pyfunction]
#[pyo3(signature = (config, scenario = None, *, reference = None, external_force = None, mode = None,
    compensation = None, feedforward = None, seed = None))]
#[allow(clippy::too_many_arguments)]
fn simulate<'py>(
    py: Python<'py>,
    config: PyRef<'py, PyConfig>,
    scenario: Option<&str>,
    reference: Option<&Bound<'py, PyAny>>,
    external_force: Option<&Bound<'py, PyAny>>,
    mode: Option<&str>,
    compensation: Option<bool>,
    feedforward: Option<bool>,
    seed: Option<u64>,
) -> PyResult<Bound<'py, PyDict>> {
    let ts = config.inner.loop_.sample_time_s;
    let opts = RunOptions { mode: mode.map(parse_mode).transpose()?, compensation, feedforward, seed };
    if scenario.is_none() && reference.is_none() {
        return Err(PyValueError::new_err(
            "simulate needs a scenario name or a reference array (one sample per control period)",
        ));
    }
    let reference = reference.map(|r| samples(py, "reference", r, ts)).transpose()?;
    let force = external_force.map(|f| samples(py, "external_force", f, ts)).transpose()?;
    if let (Some(r), Some(f)) = (&reference, &force) {
        if r.len() != f.len() {
            return Err(PyValueError::new_err(format!(
                "reference and external_force must have one sample per period each; got {} and {}",
                r.len(),
                f.len()
            )));
        }
    }
    let periods = reference.as_ref().or(force.as_ref()).map(Vec::len);
    let sc = config.run_scenario(scenario, &opts, periods.unwrap_or(0))?;
    let periods = periods.unwrap_or_else(|| sc.periods(ts));
    let rig = config.inner.rig_params();
    let kp = config.inner.kernel_params();
    drop(config);
    let mut cols = Columns::try_with_capacity(periods).map_err(|()| {
        PyMemoryError::new_err(format!(
            "simulate: {periods} periods need {:.1} MB for the records, which cannot be allocated",
            (periods as f64) * RECORD_BYTES as f64 / 1e6
        ))
    })?;
    let mut interrupt: Option<PyErr> = None;
    let result = py.detach(|| {
        let stop = |k: usize| {
            k % CHECK_SIGNALS_PERIODS == 0
                && Python::attach(|py| py.check_signals()).map_err(|e| interrupt = Some(e)).is_err()
        };
        piezo_core::scenario::run_samples_until(
            rig,
            kp,
            &sc,
            reference.as_deref(),
            force.as_deref(),
            |r| cols.push(r),
            stop,
        )
    });
    if let Some(e) = interrupt {
        return Err(e);
    }
    let summary = result.map_err(|e| run_err(&e))?;
    let d = PyDict::new(py);
    cols.into_dict(py, &d)?;
    set_first_fault(py, &d, &summary)?;
    d.set_item("substeps", summary.substeps)?;
    d.set_item("scenario", scenario)?;
    d.set_item("mode", sc.mode.name())?;
    d.set_item("compensation", sc.compensation)?;
    d.set_item("feedforward", sc.feedforward)?;
    d.set_item("seed", sc.seed)?;
    d.set_item("sample_time_s", ts)?;
    Ok(d)
}

/// The rig's parameters of `config` with the plant values in `plant` replaced
/// (keys of `[plant]`, of `[plant.hysteresis]`, and the amplifier's
/// `time_constant_s`) and, with `sample_time_s`, another sample time (the
/// sub-steps scaled to keep the configured sub-step length, as `piezo-rig-emu`).
fn rig_with(
    config: &Config,
    plant: Option<std::collections::HashMap<String, f64>>,
    sample_time_s: Option<f64>,
) -> PyResult<piezo_core::RigParams> {
    let mut rp = config.rig_params();
    for (key, v) in plant.unwrap_or_default() {
        let p = &mut rp.plant;
        let slot = match key.as_str() {
            "mass_kg" => &mut p.mass_kg,
            "damping_n_s_per_m" => &mut p.damping_n_s_per_m,
            "stiffness_n_per_m" => &mut p.stiffness_n_per_m,
            "transformer_ratio_n_per_v" => &mut p.transformer_ratio_n_per_v,
            "capacitance_f" => &mut p.capacitance_f,
            "alpha_per_v" => &mut p.hysteresis.alpha_per_v,
            "a_f" => &mut p.hysteresis.a_f,
            "b_f" => &mut p.hysteresis.b_f,
            "time_constant_s" => &mut rp.amplifier.time_constant_s,
            other => {
                return Err(PyValueError::new_err(format!(
                    "unknown plant value `{other}` (mass_kg, damping_n_s_per_m, stiffness_n_per_m, \
                     transformer_ratio_n_per_v, capacitance_f, alpha_per_v, a_f, b_f, time_constant_s)"
                )))
            }
        };
        *slot = v;
    }
    if let Some(ts) = sample_time_s {
        if !(ts.is_finite() && ts > 0.0) {
            return Err(PyValueError::new_err(format!("sample_time_s must be finite and > 0 (got {ts})")));
        }
        let h0 = rp.sample_time_s / f64::from(rp.simulator.substeps.max(1));
        rp.sample_time_s = ts;
        rp.simulator.substeps = ((ts / h0).ceil() as u32).clamp(1, 10_000);
    }
    rp.validate().map_err(config_err)?;
    Ok(rp)
}

/// Drives the simulated rig of `config` open-loop with one command per period
/// (`command_v`, before the DAC) and, with `force_n`, the external force going
/// linearly from `force_n[k]` to `force_n[k + 1]` over period k (held after the
/// last sample; else none), from rest at 0 V. Returns the true
/// state at the start of each period, before its command: {`time_s`, `x_m`,
/// `v_m_per_s`, `voltage_v`, `v_h_v`} as float64 arrays (no sensor noise). `plant`
/// replaces plant values (keys of `[plant]`, `[plant.hysteresis]` and the
/// amplifier's `time_constant_s`); `sample_time_s` replaces the sample time. Runs
/// with the GIL released. For model fits (`piezo_smc.identification`).
#[pyfunction]
#[pyo3(signature = (config, command_v, force_n=None, plant=None, sample_time_s=None))]
fn replay<'py>(
    py: Python<'py>,
    config: PyRef<'py, PyConfig>,
    command_v: numpy::PyReadonlyArray1<'py, f64>,
    force_n: Option<numpy::PyReadonlyArray1<'py, f64>>,
    plant: Option<std::collections::HashMap<String, f64>>,
    sample_time_s: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let rp = rig_with(&config.inner, plant, sample_time_s)?;
    drop(config);
    let u: Vec<f64> = command_v.as_array().iter().copied().collect();
    let f = match &force_n {
        Some(f) => {
            let f: Vec<f64> = f.as_array().iter().copied().collect();
            if f.len() != u.len() {
                return Err(PyValueError::new_err(format!(
                    "force_n has {} samples, command_v {}: they must match",
                    f.len(),
                    u.len()
                )));
            }
            Some(f)
        }
        None => None,
    };
    if let Some(i) = u.iter().position(|v| !v.is_finite()) {
        return Err(PyValueError::new_err(format!("command_v[{i}] is not finite")));
    }
    if let Some(i) = f.as_ref().and_then(|f| f.iter().position(|v| !v.is_finite())) {
        return Err(PyValueError::new_err(format!("force_n[{i}] is not finite")));
    }
    let result = py.detach(move || {
        let n = u.len();
        let (mut t, mut x, mut xd, mut v, mut vh) = (
            Vec::with_capacity(n),
            Vec::with_capacity(n),
            Vec::with_capacity(n),
            Vec::with_capacity(n),
            Vec::with_capacity(n),
        );
        let mut rig = SimulatedRig::new(rp, piezo_core::ExternalForce::None, 0).map_err(config_err_msg)?;
        for (k, &cmd) in u.iter().enumerate() {
            let s = *rig.state();
            t.push(rig.time_s());
            x.push(s.x_m);
            xd.push(s.v_m_per_s);
            v.push(s.voltage_v);
            vh.push(s.v_h_v);
            let time_s = rig.time_s();
            let r = match &f {
                Some(f) => rig.advance_with_force_ramp(cmd, f[k], f.get(k + 1).copied().unwrap_or(f[k])),
                None => rig.advance(cmd),
            };
            r.map_err(|e| format!("simulation failed at t = {time_s} s: {e}"))?;
        }
        Ok::<_, String>((t, x, xd, v, vh))
    });
    let (t, x, xd, v, vh) = result.map_err(SimulationError::new_err)?;
    let d = PyDict::new(py);
    d.set_item("time_s", t.into_pyarray(py))?;
    d.set_item("x_m", x.into_pyarray(py))?;
    d.set_item("v_m_per_s", xd.into_pyarray(py))?;
    d.set_item("voltage_v", v.into_pyarray(py))?;
    d.set_item("v_h_v", vh.into_pyarray(py))?;
    Ok(d)
}

fn config_err_msg(e: impl std::fmt::Display) -> String {
    e.to_string()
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
    d.set_item("learned_m", t.learned_m)?;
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
    /// "open_loop", "position", "force" or "position_pid" (needs `[pid]`).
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

    /// Keys the learned feed-forward (`[learning]`) to a periodic position
    /// reference of `period_s` whose phase 0 is the next step. Raises ConfigError.
    fn learn_reference(&mut self, period_s: f64) -> PyResult<()> {
        self.inner.learn_reference(period_s).map_err(config_err)
    }

    /// Stops learning (the correction fades out, the table is forgotten).
    fn stop_learning(&mut self) {
        self.inner.stop_learning();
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

/// The kernel and the simulated rig in closed loop, one period per `step()`:
/// on a scenario's reference, or on setpoints given one at a time.
#[pyclass(name = "Simulation", module = "piezo_smc._native")]
struct PySimulation {
    inner: Simulation,
    scenario: Scenario,
    name: Option<String>,
    periods: Option<usize>,
    period: usize,
}

#[pymethods]
impl PySimulation {
    /// `Simulation(config, scenario=None, *, mode=None, compensation=None,
    /// feedforward=None, seed=None)`: a scenario's settings (overridden by the
    /// keywords), or without one position mode, compensation and feed-forward
    /// on, seed 1, no external force.
    #[new]
    #[pyo3(signature = (config, scenario = None, *, mode = None, compensation = None, feedforward = None, seed = None))]
    fn new(
        config: PyRef<'_, PyConfig>,
        scenario: Option<&str>,
        mode: Option<&str>,
        compensation: Option<bool>,
        feedforward: Option<bool>,
        seed: Option<u64>,
    ) -> PyResult<Self> {
        let opts = RunOptions { mode: mode.map(parse_mode).transpose()?, compensation, feedforward, seed };
        let sc = config.run_scenario(scenario, &opts, 1)?;
        let inner =
            Simulation::new(config.inner.rig_params(), config.inner.kernel_params(), &sc).map_err(config_err)?;
        let periods = scenario.map(|_| sc.periods(config.inner.loop_.sample_time_s));
        Ok(Self { inner, scenario: sc, name: scenario.map(str::to_owned), periods, period: 0 })
    }

    /// One period; returns the record (dict of floats, fault_code int).
    ///
    /// Without `setpoint`, the scenario's reference (an error without a
    /// scenario, or once it has ended: see `ended`). With one (V, m or N by
    /// mode), `rate` and `accel` are its derivatives (default 0; the
    /// feed-forward uses them). `external_force_n` replaces the scenario's
    /// environment for this period (held over it; the load cell reads it).
    #[pyo3(signature = (setpoint = None, *, rate = None, accel = None, external_force_n = None))]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        setpoint: Option<f64>,
        rate: Option<f64>,
        accel: Option<f64>,
        external_force_n: Option<f64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let sp = match setpoint {
            Some(value) => Setpoint { value, rate: rate.unwrap_or(0.0), accel: accel.unwrap_or(0.0) },
            None => {
                if rate.is_some() || accel.is_some() {
                    return Err(PyValueError::new_err("rate and accel need a setpoint"));
                }
                match (&self.name, self.periods) {
                    (None, _) => {
                        return Err(PyValueError::new_err("no scenario: pass a setpoint, e.g. step(1e-6)"));
                    }
                    (Some(name), Some(n)) if self.period >= n => {
                        return Err(PyRuntimeError::new_err(format!(
                            "scenario `{name}` ended after {n} periods; step(setpoint) goes on with your own setpoints"
                        )));
                    }
                    _ => self.scenario.reference.sample(self.inner.time_s()),
                }
            }
        };
        let rec = match external_force_n {
            Some(f) => self.inner.step_with_force(&sp, f, f),
            None => self.inner.step(&sp),
        }
        .map_err(|e| run_err(&e))?;
        self.period += 1;
        record_dict(py, &rec)
    }

    fn __iter__(slf: PyRef<'_, Self>) -> PyResult<PyRef<'_, Self>> {
        if slf.name.is_none() {
            return Err(PyTypeError::new_err("a Simulation without a scenario is not iterable: call step(setpoint)"));
        }
        Ok(slf)
    }

    /// The next record of the scenario; stops when it has ended.
    fn __next__<'py>(&mut self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        if self.ended() {
            return Ok(None);
        }
        self.step(py, None, None, None, None).map(Some)
    }

    /// Time of the next period in s.
    #[getter]
    fn time_s(&self) -> f64 {
        self.inner.time_s()
    }

    /// Periods run so far (the index of the next one).
    #[getter]
    fn period(&self) -> usize {
        self.period
    }

    /// Periods in the whole scenario (None without a scenario).
    #[getter]
    fn periods(&self) -> Option<usize> {
        self.periods
    }

    /// Whether the scenario has ended (all its periods run); always False without a scenario.
    #[getter]
    fn ended(&self) -> bool {
        self.periods.is_some_and(|n| self.period >= n)
    }

    /// The scenario's name (None without a scenario).
    #[getter]
    fn scenario(&self) -> Option<&str> {
        self.name.as_deref()
    }

    /// The mode name.
    #[getter]
    fn mode(&self) -> &'static str {
        self.scenario.mode.name()
    }

    /// Whether disturbance compensation is on.
    #[getter]
    fn compensation(&self) -> bool {
        self.scenario.compensation
    }

    /// The kernel's state name.
    #[getter]
    fn state(&self) -> &'static str {
        state_name(self.inner.kernel.state())
    }

    /// The kernel's latched fault ("name: message") or None.
    #[getter]
    fn fault(&self) -> Option<String> {
        self.inner.kernel.state().fault().map(|f| format!("{}: {f}", f.name()))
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
    m.add_function(wrap_pyfunction!(replay, m)?)?;
    m.add_function(wrap_pyfunction!(rigs::simulate_rigs, m)?)?;
    m.add_function(wrap_pyfunction!(rig_parameters, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("RECORD_FIELDS", pyo3::types::PyTuple::new(py, RECORD_FIELDS)?)?;
    Ok(())
}
