"""piezo-smc: sliding-mode control of piezo stack actuators.

The kernel, the simulated rig and the configuration live in Rust
(``piezo_core``); this package re-exports the bindings from the compiled
``piezo_smc._native`` module and adds the paper's experiments and the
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
    simulate,
)
from .tuning import Margins, TuneError, tune, tune_toml

__all__ = [
    "DEFAULT_CONFIG_TOML",
    "Config",
    "ConfigError",
    "Kernel",
    "Margins",
    "RECORD_FIELDS",
    "Simulation",
    "SimulationError",
    "TuneError",
    "__version__",
    "simulate",
    "tune",
    "tune_toml",
]
