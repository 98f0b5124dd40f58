"""Parameter sweeps: a grid of scene values run as batched worlds, one table row per world.

A sweep is the Cartesian product of ``--param`` values (the first parameter varies slowest). Every grid point
is one world: the base scene with that point's overrides. Worlds that share their structure (the keys of
``model.STRUCTURAL_KEYS``) *and* their kernel variant (``model.features_of``: textured or not, friction, ...)
form a batch, advanced by one set of kernel launches with a leading world dimension. Grouping by kernel variant
as well as by structure keeps every world on exactly the kernels it would use alone, so a world's row does not
depend on which other worlds shared its launch, on how the sweep was sharded, or on the batch size.

Outcomes are reduced on the device after every step (a few numbers per world), so a sweep never stores the
sphere history and the device never waits for the host inside a chunk of steps. Their definitions are
:data:`OUTCOME_DOCS`; the CSV and JSON repeat them.

Modules, lowest first (none imports one above it):

- :mod:`.grid`: the ``--param`` grammar, :class:`Grid`, world scenes and batch planning; :class:`SweepError`
- :mod:`.batch`: :class:`BatchRunner` (one launch set on one device) and ``run_worlds`` (a shard's worlds)
- :mod:`.table`: the table from the shards' rows; sweep.csv, sweep.png, reading and comparing tables
- :mod:`.shard`: shard jobs, shard processes (errors carried as exceptions, dying with the parent), Dask
- :mod:`.run`: :func:`run_sweep`, everything together, and sweep.json
- :mod:`.cli`: ``warp-rheo sweep``

Example::

    from warp_rheo.sweeps import sweep
    table = sweep("scenes/paper_sphere_drop.toml", ["kv=500:2000:8", "cd=1e4,1e5,1e6", "texture=on,off"])
    table["sideways_max_m"]    # one value per world, in grid order
"""

from .batch import NOTE_FAILED, OUTCOME_DOCS, OUTCOMES, BatchRunner, run_worlds
from .cli import check_device_name, cmd_sweep, register
from .grid import (
    ALIASES,
    Grid,
    SweepError,
    batch_key,
    make_grid,
    parse_param,
    plan_batches,
    resolve_key,
    world_scenes,
)
from .run import SweepResult, run_sweep, sweep
from .shard import ShardError, scene_from_payload, scene_payload, visible_gpu_count
from .table import PLOT_OUTCOMES, assemble_table, compare_tables, plot_sweep, read_sweep_csv, write_csv, write_outputs

__all__ = ["sweep", "run_sweep", "SweepResult", "SweepError", "ShardError", "Grid", "make_grid", "resolve_key",
           "parse_param", "world_scenes", "batch_key", "plan_batches", "BatchRunner", "run_worlds", "ALIASES",
           "OUTCOMES", "OUTCOME_DOCS", "NOTE_FAILED", "PLOT_OUTCOMES", "assemble_table", "write_csv",
           "read_sweep_csv", "compare_tables", "write_outputs", "plot_sweep", "scene_payload", "scene_from_payload",
           "visible_gpu_count", "register", "cmd_sweep", "check_device_name"]
