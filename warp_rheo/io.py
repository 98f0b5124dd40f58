"""Result files: the sphere trajectory CSV and the run summary JSON."""

from __future__ import annotations

import json
import platform
from pathlib import Path

import numpy as np

from .errors import OutputError
from .outputs import atomic_path, atomic_write_text, ensure_dir

__all__ = ["OutputError", "ensure_dir", "CSV_HEADER", "csv_format", "write_sphere_csv", "read_sphere_csv",
           "machine_info", "write_json"]

CSV_HEADER = "step,t,x,y,z,vx,vy,vz"


def csv_format(precision: str = "float32") -> list[str]:
    """The columns' formats of sphere.csv: every digit the run's precision has (17 significant digits for a
    float64 run, 9 for float32: both read back to the same value), the time to 12."""
    digits = 17 if precision == "float64" else 9
    return ["%d", "%.12g"] + [f"%.{digits}g"] * 6


def write_sphere_csv(path: str | Path, t: np.ndarray, q: np.ndarray, qd: np.ndarray,
                     precision: str = "float32") -> None:
    """Write ``step,t,x,y,z,vx,vy,vz``; row 0 is the initial state. q, qd: [rows, 3]. Through a temporary
    name in the same folder, renamed when complete."""
    rows = np.column_stack([np.arange(len(t)), t, q, qd])
    fmt = csv_format(precision)
    with atomic_path(path) as tmp:
        np.savetxt(tmp, rows, delimiter=",", header=CSV_HEADER, comments="", fmt=fmt)


def read_sphere_csv(path: str | Path) -> np.ndarray:
    """[rows, 8] array of a sphere CSV written by :func:`write_sphere_csv`."""
    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def machine_info(device) -> dict:
    from ._warp import wp

    d = wp.get_device(device)
    info = {"platform": platform.platform(), "python": platform.python_version(), "warp": wp.config.version,
            "device": str(d), "device_name": d.name}
    try:
        info["cpu"] = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if "model name" in line)
    except (OSError, StopIteration):
        info["cpu"] = platform.processor()
    return info


def write_json(path: str | Path, data: dict) -> None:
    """Write ``data`` as JSON through a temporary name in the same folder (never a half-written file)."""

    atomic_write_text(path, json.dumps(data, indent=2, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))
