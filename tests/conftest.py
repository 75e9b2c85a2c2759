import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def default_config():
    import piezo_smc

    return piezo_smc.Config.default()


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """`python -m piezo_smc.cli ARGS` in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "piezo_smc.cli", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )
