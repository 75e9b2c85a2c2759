"""Run files and sample files (formats: docs/run-files.md).

* ``save_run(path, run, config)`` writes one ``simulate`` result to one ``.npz``:
  one array per record field and a JSON ``metadata`` entry (format version, the
  configuration's TOML text, the sample time, the unit of every field, the run's
  settings and its first fault). ``load_run(path)`` reads it back.
* ``load_samples(path, sample_time_s)`` reads a reference (and optionally an
  external force) sampled at the control period from a ``.csv`` or ``.npz``, for
  ``simulate(cfg, reference=..., external_force=...)`` and
  ``piezo simulate CONFIG --reference FILE``.
"""

from __future__ import annotations

import csv
import json
import math
from os import PathLike
from pathlib import Path
from typing import Any, Dict, Optional, Tuple, Union

import numpy as np

from ._native import RECORD_FIELDS, Config, __version__

#: The ``format`` value of a run file's metadata.
RUN_FORMAT = "piezo-smc-run"
#: The run file format version this module writes (and the newest it reads).
RUN_FORMAT_VERSION = 1

#: The unit of the ``reference`` by mode.
REFERENCE_UNITS = {"open_loop": "V", "position": "m", "force": "N"}

#: Names of the columns ``load_samples`` reads.
SAMPLE_COLUMNS = ("time_s", "reference", "external_force_n")

_SUFFIX_UNITS = (("_s", "s"), ("_m", "m"), ("_v", "V"), ("_n", "N"))

PathArg = Union[str, "PathLike[str]"]


def field_unit(field: str, mode: str) -> str:
    """The unit of record field ``field`` in a run of ``mode`` (``""``: a code)."""
    if field == "reference":
        try:
            return REFERENCE_UNITS[mode]
        except KeyError:
            raise ValueError(f"unknown mode `{mode}` (expected one of: {', '.join(REFERENCE_UNITS)})") from None
    if field == "fault_code":
        return ""
    for suffix, unit in _SUFFIX_UNITS:
        if field.endswith(suffix):
            return unit
    raise ValueError(f"unknown record field `{field}`")


def save_run(path: PathArg, run: Dict[str, Any], config: Config) -> None:
    """Writes ``run`` (a ``simulate`` result) and ``config`` (the configuration it
    ran on) to one compressed ``.npz`` (docs/run-files.md)."""
    missing = [f for f in RECORD_FIELDS if f not in run]
    if missing:
        raise ValueError(f"not a simulate() result: missing {', '.join(missing)}")
    mode = run.get("mode", "position")
    n = len(run["time_s"])
    arrays = {}
    for f in RECORD_FIELDS:
        a = np.asarray(run[f])
        if a.shape != (n,):
            raise ValueError(f"run[{f!r}] has shape {a.shape}, expected ({n},)")
        arrays[f] = a.astype(np.uint16 if f == "fault_code" else np.float64, copy=False)
    first_fault_time = run.get("first_fault_time_s")
    meta = {
        "format": RUN_FORMAT,
        "version": RUN_FORMAT_VERSION,
        "piezo_smc_version": __version__,
        "sample_time_s": config.sample_time_s,
        "periods": n,
        "scenario": run.get("scenario"),
        "mode": mode,
        "compensation": run.get("compensation"),
        "feedforward": run.get("feedforward"),
        "seed": run.get("seed"),
        "first_fault": run.get("first_fault"),
        "first_fault_time_s": None if first_fault_time is None else float(first_fault_time),
        "fields": list(RECORD_FIELDS),
        "units": {f: field_unit(f, mode) for f in RECORD_FIELDS},
        "config_toml": config.text,
    }
    if "sample_time_s" in run and not math.isclose(run["sample_time_s"], config.sample_time_s, rel_tol=1e-12):
        raise ValueError(
            f"the run's sample time {run['sample_time_s']} s is not the configuration's {config.sample_time_s} s"
        )
    np.savez_compressed(Path(path), metadata=np.array(json.dumps(meta)), **arrays)


def load_run(path: PathArg) -> Dict[str, Any]:
    """Reads a run file: one array per record field, the metadata keys
    (``sample_time_s``, ``units``, ``first_fault``, ``scenario``, ``mode``, ...)
    and ``config`` (the ``Config`` parsed from the stored text)."""
    with np.load(Path(path), allow_pickle=False) as data:
        if "metadata" not in data.files:
            raise ValueError(f"{path}: not a piezo-smc run file (no `metadata` entry)")
        meta = json.loads(str(data["metadata"][()]))
        if meta.get("format") != RUN_FORMAT:
            raise ValueError(f"{path}: not a piezo-smc run file (format {meta.get('format')!r})")
        if int(meta.get("version", 0)) > RUN_FORMAT_VERSION:
            raise ValueError(
                f"{path}: run file version {meta['version']} is newer than this piezo-smc reads ({RUN_FORMAT_VERSION})"
            )
        missing = [f for f in meta["fields"] if f not in data.files]
        if missing:
            raise ValueError(f"{path}: missing fields {', '.join(missing)}")
        run: Dict[str, Any] = {f: data[f] for f in meta["fields"]}
    run.update({k: v for k, v in meta.items() if k not in ("format", "version", "fields")})
    run["config"] = Config.from_toml(meta["config_toml"])
    return run


def _check_time(path: PathArg, t: np.ndarray, sample_time_s: float) -> None:
    k = np.arange(len(t))
    tol = 1e-6 * sample_time_s
    bad = np.flatnonzero(np.abs(t - k * sample_time_s) > tol)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{path}: time_s[{i}] = {float(t[i])!r} s, expected {i * sample_time_s!r} s: samples must be at "
            f"t = k Ts from 0 with the configuration's Ts = {sample_time_s} s"
        )


def _read_csv(path: Path) -> Dict[str, np.ndarray]:
    with path.open(newline="") as f:
        rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"{path}: empty CSV (expected a header line naming the columns)")
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header):
        raise ValueError(f"{path}: repeated column names in the header {header}")
    cols: Dict[str, list] = {h: [] for h in header}
    for line, row in enumerate(rows[1:], 2):
        if len(row) != len(header):
            raise ValueError(f"{path}: data row {line} has {len(row)} values, the header {len(header)}")
        for h, v in zip(header, row):
            try:
                cols[h].append(float(v))
            except ValueError:
                raise ValueError(f"{path}: data row {line}, column `{h}`: {v.strip()!r} is not a number") from None
    return {h: np.asarray(v, dtype=np.float64) for h, v in cols.items()}


def load_samples(path: PathArg, sample_time_s: float) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Reads ``(reference, external_force_n or None)`` sampled every
    ``sample_time_s`` from a ``.csv`` (a header line naming the columns) or an
    ``.npz`` (one array per column), docs/run-files.md.

    Columns: ``reference`` (required; V, m or N by mode), ``external_force_n``
    (optional, N), ``time_s`` (optional; if present it must read ``k Ts``).
    Other columns are ignored, so a run file from ``piezo simulate`` works too.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".csv":
        cols = _read_csv(p)
    elif suffix == ".npz":
        with np.load(p, allow_pickle=False) as data:
            cols = {k: data[k] for k in SAMPLE_COLUMNS if k in data.files}
    else:
        raise ValueError(f"{path}: expected a .csv or .npz file")
    if "reference" not in cols:
        raise ValueError(f"{path}: no `reference` column (have: {', '.join(sorted(cols)) or 'none'})")
    out = {}
    for k in SAMPLE_COLUMNS:
        if k not in cols:
            continue
        a = np.asarray(cols[k])
        if a.ndim != 1:
            raise ValueError(f"{path}: `{k}` must be 1-D, got shape {a.shape}")
        if a.dtype.kind not in "fiu":
            raise ValueError(f"{path}: `{k}` must hold numbers, got dtype {a.dtype}")
        a = a.astype(np.float64)
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise ValueError(f"{path}: `{k}`[{int(bad[0])}] is {float(a[bad[0]])}: every sample must be finite")
        out[k] = a
    n = len(out["reference"])
    if n == 0:
        raise ValueError(f"{path}: no samples")
    for k, a in out.items():
        if len(a) != n:
            raise ValueError(f"{path}: `{k}` has {len(a)} samples, `reference` {n}")
    if "time_s" in out:
        _check_time(path, out["time_s"], sample_time_s)
    return out["reference"], out.get("external_force_n")
