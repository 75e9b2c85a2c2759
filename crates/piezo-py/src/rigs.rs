//! One scenario on many variants of the simulated rig (the kernel unchanged),
//! run in parallel Rust threads with the GIL released: the engine of
//! `piezo robustness` (`piezo_smc.robustness`).

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use piezo_core::duhem::DuhemError;
use piezo_core::plant::SimError;
use piezo_core::scenario::{RunError, Summary};
use piezo_core::RigParams;

use crate::{Columns, PyConfig};

/// The rig parameters a variant may set, by their configuration keys.
pub const RIG_KEYS: &[&str] = &[
    "plant.mass_kg",
    "plant.damping_n_s_per_m",
    "plant.stiffness_n_per_m",
    "plant.transformer_ratio_n_per_v",
    "plant.capacitance_f",
    "plant.hysteresis.alpha_per_v",
    "plant.hysteresis.a_f",
    "plant.hysteresis.b_f",
    "amplifier.time_constant_s",
    "simulator.substeps",
];

/// The value of rig parameter `key`, or None for a key not in [`RIG_KEYS`].
fn get(rig: &RigParams, key: &str) -> Option<f64> {
    let p = &rig.plant;
    Some(match key {
        "plant.mass_kg" => p.mass_kg,
        "plant.damping_n_s_per_m" => p.damping_n_s_per_m,
        "plant.stiffness_n_per_m" => p.stiffness_n_per_m,
        "plant.transformer_ratio_n_per_v" => p.transformer_ratio_n_per_v,
        "plant.capacitance_f" => p.capacitance_f,
        "plant.hysteresis.alpha_per_v" => p.hysteresis.alpha_per_v,
        "plant.hysteresis.a_f" => p.hysteresis.a_f,
        "plant.hysteresis.b_f" => p.hysteresis.b_f,
        "amplifier.time_constant_s" => rig.amplifier.time_constant_s,
        "simulator.substeps" => f64::from(rig.simulator.substeps),
        _ => return None,
    })
}

/// Sets rig parameter `key` (one of [`RIG_KEYS`]); the rig is validated when it is built.
fn set(rig: &mut RigParams, key: &str, value: f64) -> PyResult<()> {
    let p = &mut rig.plant;
    match key {
        "plant.mass_kg" => p.mass_kg = value,
        "plant.damping_n_s_per_m" => p.damping_n_s_per_m = value,
        "plant.stiffness_n_per_m" => p.stiffness_n_per_m = value,
        "plant.transformer_ratio_n_per_v" => p.transformer_ratio_n_per_v = value,
        "plant.capacitance_f" => p.capacitance_f = value,
        "plant.hysteresis.alpha_per_v" => p.hysteresis.alpha_per_v = value,
        "plant.hysteresis.a_f" => p.hysteresis.a_f = value,
        "plant.hysteresis.b_f" => p.hysteresis.b_f = value,
        "amplifier.time_constant_s" => rig.amplifier.time_constant_s = value,
        "simulator.substeps" => {
            if !(value.fract() == 0.0 && (1.0..=f64::from(u32::MAX)).contains(&value)) {
                return Err(PyValueError::new_err(format!(
                    "`simulator.substeps` must be a whole number >= 1, got {value}"
                )));
            }
            rig.simulator.substeps = value as u32;
        }
        other => {
            return Err(PyValueError::new_err(format!(
                "`{other}` is not a rig parameter a variant can set (have: {})",
                RIG_KEYS.join(", ")
            )))
        }
    }
    Ok(())
}

/// The configured rig's value of each of [`RIG_KEYS`].
pub fn rig_values<'py>(py: Python<'py>, config: &PyConfig) -> PyResult<Bound<'py, PyDict>> {
    let rig = config.inner.rig_params();
    let d = PyDict::new(py);
    for k in RIG_KEYS {
        d.set_item(*k, get(&rig, k))?;
    }
    Ok(d)
}

/// How often the calling thread of [`simulate_rigs`] checks for signals.
const SIGNAL_POLL: Duration = Duration::from_millis(20);

/// Counts a worker of [`simulate_rigs`] out when it ends, and wakes the caller.
struct Finished<'a>(&'a AtomicUsize, &'a std::thread::Thread);

impl Drop for Finished<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Release);
        self.1.unpark();
    }
}

enum Outcome {
    Done(Box<Columns>, Summary),
    Failed(RunError),
}

/// Runs scenario `scenario` of `config` once per entry of `rigs`, each a dict
/// {rig key: value} applied to the configured rig (the true plant, amplifier
/// lag and simulator sub-steps; keys in `RIG_KEYS`), while the kernel keeps
/// the configuration's nominal model and gains. The runs share `threads`
/// Rust threads (default: the available cores) with the GIL released.
///
/// Returns one dict per rig, in order: as `simulate` (every record field,
/// `first_fault`, `first_fault_time_s`) with `error` None; or, for a run that
/// could not be simulated, `error` (the reason), `error_time_s` (float or
/// None) and `ill_posed` (whether the drawn rig's Duhem model had no solution).
/// A failing run never stops the others.
///
/// While the threads run, the calling thread checks for signals every
/// [`SIGNAL_POLL`]: Ctrl-C stops every run within [`crate::CHECK_SIGNALS_PERIODS`]
/// periods and raises KeyboardInterrupt (no results).
#[pyfunction]
#[pyo3(signature = (config, scenario, rigs, *, threads = None))]
pub fn simulate_rigs<'py>(
    py: Python<'py>,
    config: PyRef<'py, PyConfig>,
    scenario: &str,
    rigs: &Bound<'py, PyList>,
    threads: Option<usize>,
) -> PyResult<Bound<'py, PyList>> {
    let sc = config.scenario_of(scenario)?;
    let base = config.inner.rig_params();
    let kp = config.inner.kernel_params();
    let mut variants = Vec::with_capacity(rigs.len());
    for (i, item) in rigs.iter().enumerate() {
        let d = item.cast::<PyDict>().map_err(|_| PyTypeError::new_err(format!("rigs[{i}] must be a dict")))?;
        let mut rig = base;
        for (k, v) in d.iter() {
            let key: String = k.extract().map_err(|_| PyTypeError::new_err(format!("rigs[{i}]: keys must be str")))?;
            let value: f64 =
                v.extract().map_err(|_| PyTypeError::new_err(format!("rigs[{i}][{key:?}] must be a number")))?;
            set(&mut rig, &key, value)?;
        }
        variants.push(rig);
    }
    let threads = match threads {
        Some(0) => return Err(PyValueError::new_err("threads must be >= 1")),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    }
    .min(variants.len())
    .max(1);
    let periods = sc.periods(kp.sample_time_s);
    drop(config);
    let mut interrupt: Option<PyErr> = None;
    let outcomes: Vec<Outcome> = py.detach(|| {
        let next = AtomicUsize::new(0);
        let running = AtomicUsize::new(threads);
        let cancel = AtomicBool::new(false);
        let caller = std::thread::current();
        let mut done: Vec<(usize, Outcome)> = std::thread::scope(|s| {
            let workers: Vec<_> = (0..threads)
                .map(|_| {
                    s.spawn(|| {
                        // Counts this worker out even if it panics.
                        let _done = Finished(&running, &caller);
                        let mut mine = Vec::new();
                        while !cancel.load(Ordering::Relaxed) {
                            let i = next.fetch_add(1, Ordering::Relaxed);
                            let Some(rig) = variants.get(i) else { break };
                            let mut cols = Columns::with_capacity(periods);
                            let stop =
                                |k: usize| k % crate::CHECK_SIGNALS_PERIODS == 0 && cancel.load(Ordering::Relaxed);
                            let run = piezo_core::scenario::run_samples_until(
                                *rig,
                                kp,
                                &sc,
                                None,
                                None,
                                |r| cols.push(r),
                                stop,
                            );
                            let out = match run {
                                Ok(summary) => Outcome::Done(Box::new(cols), summary),
                                Err(e) => Outcome::Failed(e),
                            };
                            mine.push((i, out));
                        }
                        mine
                    })
                })
                .collect();
            // The signals are Python's main thread's: this thread polls them
            // while the workers run, and cancels them on Ctrl-C.
            while running.load(Ordering::Acquire) > 0 {
                std::thread::park_timeout(SIGNAL_POLL);
                if interrupt.is_none() {
                    if let Err(e) = Python::attach(|py| py.check_signals()) {
                        interrupt = Some(e);
                        cancel.store(true, Ordering::Relaxed);
                    }
                }
            }
            workers.into_iter().flat_map(|w| w.join().unwrap_or_default()).collect()
        });
        done.sort_by_key(|(i, _)| *i);
        done.into_iter().map(|(_, o)| o).collect()
    });
    if let Some(e) = interrupt {
        return Err(e);
    }
    if outcomes.len() != variants.len() {
        return Err(pyo3::exceptions::PyRuntimeError::new_err("a simulation thread panicked"));
    }
    let out = PyList::empty(py);
    for o in outcomes {
        let d = PyDict::new(py);
        match o {
            Outcome::Done(cols, summary) => {
                cols.into_dict(py, &d)?;
                crate::set_first_fault(py, &d, &summary)?;
                d.set_item("error", py.None())?;
                d.set_item("error_time_s", py.None())?;
                d.set_item("ill_posed", false)?;
            }
            Outcome::Failed(e) => {
                d.set_item("error", e.to_string())?;
                let (t, ill) = match e {
                    RunError::Sim { time_s, error } => (
                        Some(time_s),
                        matches!(error, SimError::Model(DuhemError::IllPosed { .. }) | SimError::OutsideDomain { .. }),
                    ),
                    RunError::Param(_) => (None, false),
                };
                d.set_item("error_time_s", t)?;
                d.set_item("ill_posed", ill)?;
            }
        }
        out.append(d)?;
    }
    Ok(out)
}
