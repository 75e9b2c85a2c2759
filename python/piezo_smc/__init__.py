"""piezo-smc: sliding-mode control of piezo stack actuators.

The kernel, the simulated rig and the configuration live in Rust
(``piezo_core``); this package re-exports the bindings from the compiled
``piezo_smc._native`` module and adds run files (``save_run``, ``load_run``,
``load_samples``: docs/run-files.md), the paper's experiments and the
``piezo`` command line.
"""

from ._native import (
    DEFAULT_CONFIG_TOML,
    RECORD_FIELDS,
    Config,
    ConfigError,
    Kernel,
    Simulation,
    SimulationError,
    __version__,
    replay,
    rig_parameters,
    simulate,
    simulate_rigs,
)
from .identification import IdentifyError, identify, load_data
from .runs import load_run, load_samples, save_run
from .tuning import Margins, TuneError, tune, tune_toml

__all__ = [
    "DEFAULT_CONFIG_TOML",
    "Config",
    "ConfigError",
    "IdentifyError",
    "Kernel",
    "Margins",
    "RECORD_FIELDS",
    "Simulation",
    "SimulationError",
    "TuneError",
    "__version__",
    "identify",
    "load_data",
    "load_run",
    "load_samples",
    "replay",
    "rig_parameters",
    "save_run",
    "simulate",
    "simulate_rigs",
    "tune",
    "tune_toml",
]
