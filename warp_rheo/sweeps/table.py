"""The sweep table: assembled from the shards' rows in grid order, written as sweep.csv, read back, plotted.
"""

from pathlib import Path
from typing import Any

import numpy as np

from ..scene import SCHEMA, Scene
from .batch import NOTE_FAILED, OUTCOME_DOCS, OUTCOMES
from .grid import Grid, SweepError

__all__ = ["assemble_table", "write_csv", "read_sweep_csv", "compare_tables", "write_outputs", "plot_sweep",
           "PLOT_OUTCOMES", "label"]


def _param_columns(grid: Grid, scenes: list[Scene]) -> list[tuple[str, str, Any]]:
    """(column name, dtype, values) of the swept keys; vectors become .x/.y/.z columns."""
    cols = []
    for key in grid.keys:
        section, k = key.split(".")
        kind = SCHEMA[section][k].kind
        vals = [s.get(key) for s in scenes]
        if kind in ("vec3", "int3", "scale"):
            arr = np.array(vals, dtype=np.float64 if kind == "vec3" else np.int64).reshape(len(vals), 3)
            for i, axis in enumerate("xyz"):
                cols.append((f"{key}.{axis}", "f8" if kind == "vec3" else "i8", arr[:, i]))
        elif kind == "float":
            cols.append((key, "f8", np.array(vals, dtype=np.float64)))
        elif kind == "int":
            cols.append((key, "i8", np.array(vals, dtype=np.int64)))
        elif kind == "bool":
            cols.append((key, "?", np.array(vals, dtype=bool)))
        else:
            text = [",".join(v) if isinstance(v, tuple) else str(v) for v in vals]
            cols.append((key, f"U{max(1, max(len(t) for t in text))}", np.array(text)))
    return cols


def assemble_table(grid: Grid, scenes: list[Scene], batches: list[int], parts: list[dict]) -> np.ndarray:
    W = grid.worlds
    pcols = _param_columns(grid, scenes)
    world = np.concatenate([p["world"] for p in parts]) if parts else np.zeros(0, np.int64)
    if sorted(world.tolist()) != list(range(W)):
        raise RuntimeError(f"sweep shards returned {len(world)} rows for {W} worlds")
    order = np.argsort(world, kind="stable")
    dtype = [("world", "i8"), ("batch", "i8")] + [(n, d) for n, d, _ in pcols]
    kind_len = max([1] + [len(str(k)) for p in parts for k in p["fail_kind"]])
    dtype += [(n, d if n != "fail_kind" else f"U{kind_len}") for n, d in OUTCOMES]
    table = np.zeros(W, dtype=dtype)
    table["world"] = np.arange(W)
    table["batch"] = batches
    for n, _, v in pcols:
        table[n] = v
    for n, _ in OUTCOMES:
        table[n] = np.concatenate([np.asarray(p[n]) for p in parts])[order]
    return table



def _fmt(v) -> str:
    if isinstance(v, np.bool_ | bool):
        return "true" if v else "false"
    if isinstance(v, np.floating | float):
        text = repr(float(v))  # the shortest text that reads back to the same double
        return text if any(c in text for c in ".eEn") else text + ".0"  # a float column stays float when read
    return str(v)


def column_docs(table: np.ndarray) -> dict:
    """What each column of sweep.csv means (written into sweep.json, next to the plain CSV)."""
    docs = {name: OUTCOME_DOCS[name] for name in table.dtype.names if name in OUTCOME_DOCS}
    return {"columns": docs, "failed_worlds": NOTE_FAILED}


def write_csv(path: str | Path, table: np.ndarray, info: dict | None = None) -> None:
    """sweep.csv: a plain CSV (a header row, one row per world), readable by ``pandas.read_csv`` and
    ``np.genfromtxt(names=True)``; the columns' definitions are in sweep.json (:func:`column_docs`)."""
    import csv

    from ..outputs import atomic_path

    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(table.dtype.names)
        for row in table:
            w.writerow([_fmt(v) for v in row])


def read_sweep_csv(path: str | Path) -> np.ndarray:
    """Read a sweep.csv back into a structured array (numbers as float, true/false as bool)."""
    import csv

    with open(path, encoding="utf-8") as fh:
        lines = [ln for ln in fh if not ln.startswith("#")]
    rows = list(csv.reader(lines))
    names, body = rows[0], rows[1:]
    cols = []
    for j, name in enumerate(names):
        raw = [r[j] for r in body]
        if all(x in ("true", "false") for x in raw):
            cols.append((name, np.array([x == "true" for x in raw])))
            continue
        try:
            arr = np.array([float(x) for x in raw])
            if np.isfinite(arr).all() and all("." not in x and "e" not in x.lower() for x in raw):
                arr = arr.astype(np.int64)
            cols.append((name, arr))
        except ValueError:
            cols.append((name, np.array(raw)))
    table = np.zeros(len(body), dtype=[(n, a.dtype) for n, a in cols])
    for n, a in cols:
        table[n] = a
    return table


def compare_tables(a: np.ndarray, b: np.ndarray) -> dict[str, float | int]:
    """Largest |a - b| of every numeric column, and the count of differing rows of the others (nan == nan)."""
    if a.dtype.names != b.dtype.names or len(a) != len(b):
        raise SweepError("the tables have different columns or row counts")
    out: dict[str, float | int] = {}
    for name in a.dtype.names:
        x, y = a[name], b[name]
        if x.dtype.kind == "f":
            both_nan = np.isnan(x) & np.isnan(y)
            d = np.where(both_nan, 0.0, np.abs(x - y))
            out[name] = float(np.nan_to_num(d, nan=np.inf).max()) if len(d) else 0.0
        else:
            out[name] = int((x != y).sum())
    return out


def write_outputs(res, out: str | Path, plot: bool = True) -> Path:
    from ..io import ensure_dir, write_json

    out = ensure_dir(out)
    write_csv(out / "sweep.csv", res.table, res.info)
    png = None
    if plot:
        png = plot_sweep(out / "sweep.png", res.table, res.info)
    res.info["table"] = "sweep.csv"
    res.info["table_columns"] = column_docs(res.table)
    res.info["plot"] = png.name if png else None
    write_json(out / "sweep.json", res.info)
    return out


PLOT_OUTCOMES = (("sideways_max_m", "largest sideways displacement [m]"),
                 ("rebound_apex_y_m", "rebound apex y [m]"),
                 ("penetration_max_m", "deepest penetration [m]"),
                 ("residual_deformation_m", "residual deformation [m]"))


def plot_sweep(path: Path, table: np.ndarray, info: dict) -> Path | None:
    """A curve (one swept key) or heat maps (two keys) of the four outcomes; None for 3+ keys."""
    grid = info["grid"]
    if len(grid) not in (1, 2):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shape = [len(g["values"]) for g in grid]
    labels = [[label(v) for v in g["values"]] for g in grid]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5), dpi=110)
    finite = table["finite"]
    for ax, (name, title) in zip(axes.flat, PLOT_OUTCOMES):
        vals = table[name].astype(np.float64)
        top = None  # the residual deformation's scale has a floor: float noise of an untouched object is not red
        if name == "residual_deformation_m":
            from ..usd_io import COLOR_SCALE_FLOOR

            spacing = float(info["scene"]["values"]["object"]["spacing"])
            finite_vals = vals[np.isfinite(vals)]
            top = max(float(finite_vals.max()) if finite_vals.size else 0.0, COLOR_SCALE_FLOOR * spacing)
        if len(grid) == 1:
            g = grid[0]
            numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in g["values"])
            x = np.asarray(g["values"], dtype=np.float64) if numeric else np.arange(shape[0])
            ax.plot(x, vals, "o-", ms=3, lw=1.2)
            if (~finite).any():
                ax.plot(x[~finite], np.zeros((~finite).sum()) + np.nanmin(np.append(vals, 0.0)), "rx",
                        label="not finite")
                ax.legend(fontsize=7)
            if numeric and min(x) > 0 and max(x) / min(x) >= 100:
                ax.set_xscale("log")
            if not numeric:
                ax.set_xticks(x, labels[0])
            if top is not None:
                ax.set_ylim(0.0, 1.05 * top)
            ax.set_xlabel(g["key"])
        else:
            img = vals.reshape(shape).T  # first key along x, second along y
            m = np.ma.masked_invalid(img)
            cmap = plt.get_cmap("viridis").copy()
            cmap.set_bad("lightgrey")
            im = ax.imshow(m, origin="lower", aspect="auto", cmap=cmap, interpolation="nearest",
                           **({"vmin": 0.0, "vmax": top} if top is not None else {}))
            fig.colorbar(im, ax=ax, shrink=0.85)
            bad = ~finite.reshape(shape).T
            ys, xs = np.nonzero(bad)
            if len(xs):
                ax.plot(xs, ys, "rx", ms=4)
            for axis, k in ((0, 0), (1, 1)):
                ticks = np.arange(shape[k])
                step = max(1, len(ticks) // 8)
                setter = ax.set_xticks if axis == 0 else ax.set_yticks
                setter(ticks[::step], [labels[k][i] for i in ticks[::step]], fontsize=7)
            ax.set_xlabel(grid[0]["key"])
            ax.set_ylabel(grid[1]["key"])
        ax.set_title(title, fontsize=9)
        if len(grid) == 1:
            ax.grid(alpha=0.3)
    name = info["scene"]["path"] and Path(info["scene"]["path"]).stem
    fig.suptitle(f"sweep of {name or 'scene'}: {info['worlds']} worlds, {info['finite_worlds']} finite", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def label(v) -> str:
    """A grid value as an axis or --dry-run label: on/off, 4 significant digits."""
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
