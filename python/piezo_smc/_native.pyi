"""Type stubs of the compiled module ``piezo_smc._native`` (crates/piezo-py)."""

from os import PathLike
from typing import Any, Iterator, Literal, Optional, TypedDict, Union

import numpy as np
import numpy.typing as npt

__version__: str
DEFAULT_CONFIG_TOML: str

_Mode = Literal["open_loop", "position", "force", "position_pid"]
_StateName = Literal["running", "stopping", "stopped", "faulted"]

class ConfigError(ValueError):
    """A configuration that cannot be used (the message names the key and the reason)."""

class SimulationError(RuntimeError):
    """The simulated rig failed during a run."""

class _LoopInfo(TypedDict):
    spectral_radius: float
    modulus_margin: float
    gain_margin: float
    phase_margin_deg: float
    crossover_hz: float
    bandwidth_hz: float
    sensitivity_peak: float
    sensitivity_peak_hz: float
    poles: list[complex]
    stable: bool

class _ScenarioInfo(TypedDict):
    name: str
    description: Optional[str]
    mode: _Mode
    compensation: bool
    feedforward: bool
    duration_s: float
    metric_from_s: float
    seed: int
    learning_cycles: int
    periods: int
    paper_value: Optional[float]
    paper_claim: Optional[str]

class _HysteresisDomain(TypedDict):
    a_f: float
    limit_f: float
    globally_well_posed: bool
    quasi_static_sweep_v: Optional[float]
    step_from_rest_v: Optional[float]

_Samples = Union[npt.ArrayLike, np.ndarray]

class Config:
    """A parsed and validated configuration (immutable; equality compares the
    parsed values; pickles as its text)."""

    @staticmethod
    def from_toml(text: str) -> Config: ...
    @staticmethod
    def load(path: Union[str, PathLike[str]]) -> Config: ...
    @staticmethod
    def default() -> Config: ...
    @property
    def text(self) -> str: ...
    @property
    def sample_time_s(self) -> float: ...
    def scenario_names(self) -> list[str]: ...
    def scenario_info(self, name: str) -> _ScenarioInfo: ...
    def analysis(self) -> dict[str, _LoopInfo]: ...
    def hysteresis_domain(self) -> _HysteresisDomain:
        """Where the simulated rig's Duhem law (7) is well-posed (paper-notes note 10)."""
    def learning_convergence(
        self,
        gain: float,
        lead_periods: int,
        q_cutoff_hz: float,
        mode: _Mode = "position",
        compensation: bool = False,
        feedforward: bool = True,
    ) -> dict[str, dict[str, float]]:
        """The learned feed-forward's convergence with these settings on the ``rig`` and the
        ``small_signal`` plant: ``convergence_factor`` sup |Q (1 - L e^(jw lead) G)| (< 1:
        converges) and ``worst_frequency_hz``."""
    def reference_to_position_response(
        self,
        frequencies_hz: _Samples,
        mode: _Mode = "position",
        compensation: bool = False,
        feedforward: bool = True,
    ) -> dict[str, np.ndarray]:
        """The closed loop from a correction of the position reference to the position
        (``frequency_hz``, ``rig``, ``small_signal``; complex arrays but the first)."""
    def frequency_response(self, frequencies_hz: Optional[_Samples] = None) -> dict[str, dict[str, np.ndarray]]:
        """Per loop: ``frequency_hz``, ``open_loop`` L, ``sensitivity`` 1/(1+L),
        ``complementary_sensitivity`` L/(1+L) (complex arrays)."""
    def loop_transfer_functions(self) -> dict[str, dict[str, Any]]:
        """Per loop: ``num``, ``den`` (descending powers of z) and ``dt`` of its return ratio."""
    def replace(self, changes: dict[str, Any]) -> Config:
        """A new, validated Config: ``{"plant.mass_kg": 3.0e-3, ...}``; ``None`` removes a key."""
    def to_dict(self, defaults: bool = False) -> dict[str, Any]:
        """The TOML tables as nested dicts: as the text writes them (a key it leaves out is
        absent), or with ``defaults=True`` the settings in effect, each key the text leaves out at
        its default (docs/config.md; the scenario tables as written)."""
    @staticmethod
    def from_dict(tables: dict[str, Any]) -> Config: ...
    def __eq__(self, other: object) -> bool: ...
    def __ne__(self, other: object) -> bool: ...
    def __reduce__(self) -> tuple[Any, tuple[str]]: ...

def simulate(
    config: Config,
    scenario: Optional[str] = None,
    *,
    reference: Optional[_Samples] = None,
    external_force: Optional[_Samples] = None,
    mode: Optional[_Mode] = None,
    compensation: Optional[bool] = None,
    feedforward: Optional[bool] = None,
    seed: Optional[int] = None,
) -> dict[str, Any]:
    """Runs a scenario in Rust with the GIL released.

    ``reference`` and ``external_force`` (N) are 1-D real arrays, one sample per
    control period (``t = k Ts``), replacing the scenario's reference and
    environment; the run has as many periods as they have samples. Without a
    scenario a reference is required and the run is in position mode with
    compensation and feed-forward on, seed 1 (unless the keywords say otherwise).

    Returns one numpy array per record field (float64; ``fault_code`` uint16)
    plus ``first_fault`` (str or None), ``first_fault_time_s`` (float or None),
    ``substeps`` (int: the simulator's steps over the run, closed-form, Taylor and
    Runge-Kutta steps, accepted and redone; its deterministic work), ``scenario``, ``mode``, ``compensation``,
    ``feedforward``, ``seed`` and ``sample_time_s``.
    """

def replay(
    config: Config,
    command_v: Any,
    force_n: Any = None,
    plant: Optional[dict[str, float]] = None,
    sample_time_s: Optional[float] = None,
) -> dict[str, Any]:
    """Drives the simulated rig open-loop, one command per period (before the DAC),
    the external force linear from ``force_n[k]`` to ``force_n[k + 1]`` over period k
    (else none), from rest.

    Returns the true state at the start of each period: ``time_s``, ``x_m``,
    ``v_m_per_s``, ``voltage_v``, ``v_h_v`` (no sensor noise). ``plant`` replaces
    plant values (keys of ``[plant]``, ``[plant.hysteresis]`` and the amplifier's
    ``time_constant_s``); ``sample_time_s`` the sample time (sub-steps scaled).
    """

class _RigRun(TypedDict, total=False):
    error: Optional[str]
    error_time_s: Optional[float]
    ill_posed: bool
    first_fault: Optional[str]
    first_fault_time_s: Optional[float]

def simulate_rigs(
    config: Config, scenario: str, rigs: list[dict[str, float]], *, threads: Optional[int] = None
) -> list[_RigRun]:
    """Runs ``scenario`` once per rig variant ({rig key: value} over the configured rig;
    the kernel keeps its nominal model), in parallel Rust threads with the GIL released.

    Each result is as ``simulate`` (every record field as an array) with ``error`` None,
    or ``error`` (the reason), ``error_time_s`` and ``ill_posed`` for a run that could
    not be simulated. A failing run never stops the others.
    """

def rig_parameters(config: Config) -> dict[str, float]:
    """The configured rig's value of every key ``simulate_rigs`` can set."""

class Kernel:
    """The real-time kernel, one ``step`` per control period."""

    def __init__(self, config: Config, mode: _Mode = "position", compensation: bool = False) -> None: ...
    def step(
        self,
        sequence: int,
        position_m: float,
        force_n: float,
        voltage_v: float,
        value: float,
        rate: float = 0.0,
        accel: float = 0.0,
    ) -> dict[str, Any]: ...
    @property
    def state(self) -> _StateName: ...
    @property
    def fault(self) -> Optional[str]: ...
    @property
    def mode(self) -> _Mode: ...
    @property
    def compensation(self) -> bool: ...
    def learn_reference(self, period_s: float) -> None: ...
    def stop_learning(self) -> None: ...
    def request_stop(self) -> None: ...
    def reset(self) -> None: ...

class Simulation:
    """Kernel and simulated rig in closed loop, one period per ``step()``: on a
    scenario's reference (iterate it to its end), or on your own setpoints."""

    def __init__(
        self,
        config: Config,
        scenario: Optional[str] = None,
        *,
        mode: Optional[_Mode] = None,
        compensation: Optional[bool] = None,
        feedforward: Optional[bool] = None,
        seed: Optional[int] = None,
    ) -> None: ...
    def step(
        self,
        setpoint: Optional[float] = None,
        *,
        rate: Optional[float] = None,
        accel: Optional[float] = None,
        external_force_n: Optional[float] = None,
    ) -> dict[str, float]:
        """One period. Without ``setpoint`` the scenario's reference (RuntimeError
        once it has ended); ``external_force_n`` is held over the period."""
    def __iter__(self) -> Iterator[dict[str, float]]: ...
    def __next__(self) -> dict[str, float]: ...
    @property
    def time_s(self) -> float: ...
    @property
    def period(self) -> int: ...
    @property
    def periods(self) -> Optional[int]: ...
    @property
    def ended(self) -> bool: ...
    @property
    def scenario(self) -> Optional[str]: ...
    @property
    def mode(self) -> _Mode: ...
    @property
    def compensation(self) -> bool: ...
    @property
    def state(self) -> _StateName: ...
    @property
    def fault(self) -> Optional[str]: ...

RECORD_FIELDS: tuple[str, ...]
