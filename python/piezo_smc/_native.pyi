"""Type stubs of the compiled module ``piezo_smc._native`` (crates/piezo-py)."""

from os import PathLike
from typing import Any, Literal, Optional, TypedDict, Union

__version__: str
DEFAULT_CONFIG_TOML: str

_Mode = Literal["open_loop", "position", "force"]
_StateName = Literal["running", "stopping", "stopped", "faulted"]

class ConfigError(ValueError):
    """A configuration that cannot be used (the message names the key and the reason)."""

class SimulationError(RuntimeError):
    """The simulated rig failed during a run."""

class _LoopInfo(TypedDict):
    spectral_radius: float
    modulus_margin: float
    gain_margin: float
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
    periods: int
    paper_value: Optional[float]
    paper_claim: Optional[str]

class Config:
    """A parsed and validated configuration (immutable)."""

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

def simulate(config: Config, scenario_name: str) -> dict[str, Any]:
    """Runs a whole scenario in Rust with the GIL released.

    Returns one numpy array per record field (float64; ``fault_code`` uint16)
    plus ``first_fault`` (str or None) and ``first_fault_time_s`` (float or None).
    """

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
    def request_stop(self) -> None: ...
    def reset(self) -> None: ...

class Simulation:
    """Kernel and simulated rig in closed loop, one period per ``step()``."""

    def __init__(self, config: Config, scenario_name: str) -> None: ...
    def step(self) -> dict[str, float]: ...
    @property
    def time_s(self) -> float: ...
    @property
    def periods(self) -> int: ...
    @property
    def state(self) -> _StateName: ...

RECORD_FIELDS: tuple[str, ...]
