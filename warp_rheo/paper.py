"""The paper's experiment (section 5, Figure 10): the sphere dropped on the object, with and without texture."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import write_json
from .runner import run_scene
from .scene import Scene, load_scene


def paper_scene_path() -> Path:
    """The built-in paper scene (``scenes/paper_sphere_drop.toml``, shipped in the package)."""
    from .scene import builtin_scene_path

    return builtin_scene_path("paper_sphere_drop")


PAPER_SCENE = paper_scene_path()


def run_paper(out_dir: str | Path, device=None, scene: Scene | None = None, progress: bool = True,
              usd: str | None = None, usd_every: int = 10, force: bool = False, notify=None, callback=None) -> dict:
    """Run the experiment twice and write sphere_texture.csv, sphere_notexture.csv and paper_xy.png.

    ``usd``: also a USD stage of each run, ``paper_texture.<usd>`` and ``paper_notexture.<usd>`` ("usda",
    "usdc" or "usd") in the output folder.

    Validated like ``warp-rheo run`` before anything runs: the sphere must be enabled, the lattice must fit in
    memory, and ``dt / substeps`` must be within the stable estimate unless ``force`` (recorded in each
    summary). The output folder is locked for both runs and cleaned of an earlier run's results first. A run
    that fails (the watchdog, the energy check) ends the experiment: its rows up to the failure are written,
    ``paper_summary.json`` names it, and no figure is drawn (:func:`failure_line` gives the one line). An
    interrupt writes what was computed and ``paper_summary.json`` with ``"interrupted": true``, then raises
    :class:`~warp_rheo.interrupts.RunInterrupted`. ``callback(sim, done)``: after every chunk of both runs
    (``--view``).
    """
    from .interrupts import RunInterrupted
    from .outputs import OutputFolder
    from .runner import _stderr, validate_scene
    from .scene import SceneError

    notify = _stderr if notify is None else notify
    scene = scene or load_scene(paper_scene_path())
    if not scene.sphere.enabled:
        raise SceneError("sphere.enabled = false: the paper experiment drops the sphere on the object; enable it "
                         "(or use `warp-rheo run` for a scene without one)")
    variants = [("texture", scene.with_overrides({"texture.enabled": True})),
                ("notexture", scene.with_overrides({"texture.enabled": False}))]
    for _, s in variants:
        validate_scene(s, device, 1, force)  # both refused before either runs
    from .interrupts import Interrupts

    folder = OutputFolder(out_dir)
    with Interrupts(), folder:
        out = folder.path
        keep = [scene.path] if scene.path else []
        removed = folder.clean(keep=keep)
        if removed:
            names = ", ".join(p.name for p in removed[:6]) + (", ..." if len(removed) > 6 else "")
            notify(f"note: removed {len(removed)} file(s) of an earlier run from {out} ({names})")
        runs: dict = {}
        report = {"device": None, "complete": False, "interrupted": False, "failure": None, "figure": None,
                  "forced": False, "runs": {}, "outputs": []}
        try:
            for label, s in variants:
                stage = out / f"paper_{label}.{usd}" if usd else None
                try:
                    r = run_scene(s, out, device=device, progress=progress, csv_name=f"sphere_{label}.csv",
                                  summary_name=f"summary_{label}.json", usd_path=stage, usd_every=usd_every,
                                  force=force, clean=False, notify=notify, callback=callback)
                except RunInterrupted as e:
                    report["interrupted"] = True
                    report["interrupt_signal"] = e.signal_name
                    report["runs"][label] = _run_brief(e.summary)
                    report["outputs"] += e.summary["outputs"] if e.summary else []
                    raise
                runs[label] = r
                report["device"] = r.summary["device"]
                report["forced"] = bool(report["forced"] or r.summary["forced"])
                report["runs"][label] = _run_brief(r.summary)
                report["outputs"] += r.summary["outputs"]
                if r.summary["failure"] or not r.summary["finite"]:
                    f = r.summary["failure"] or {"step": r.summary["steps"], "kind": "non-finite result"}
                    report["failure"] = {"run": label, **f}
                    break
            if report["failure"] is None:
                q_tex = runs["texture"].result.sphere_q[:, 0, 0]
                q_flat = runs["notexture"].result.sphere_q[:, 0, 0]
                x0 = scene.sphere.position[0]
                report.update({
                    "complete": True,
                    "sideways_texture_m": float(np.nanmax(np.abs(q_tex[:, 0] - x0))),
                    "sideways_notexture_m": float(np.nanmax(np.abs(q_flat[:, 0] - x0))),
                    "final_texture": q_tex[-1], "final_notexture": q_flat[-1],
                    "steps_per_second": {k: v.summary["steps_per_second"] for k, v in runs.items()},
                })
                plot_paper_xy(out / "paper_xy.png", q_flat, q_tex, scene)
                report["figure"] = "paper_xy.png"
                report["outputs"].append("paper_xy.png")
        finally:
            report["finite"] = all(v.summary["finite"] for v in runs.values()) and report["failure"] is None
            report["outputs"].append("paper_summary.json")
            write_json(out / "paper_summary.json", report)
    return report


def _run_brief(summary: dict | None) -> dict | None:
    if summary is None:
        return None
    return {k: summary.get(k) for k in ("steps", "steps_requested", "complete", "interrupted", "failure", "finite",
                                        "forced")}


def failure_line(report: dict, out_dir=None) -> str | None:
    """The one line (without "error: ") naming why the paper experiment failed, or None."""
    f = report.get("failure")
    if not f:
        return None
    where = f" (rows up to that step in {Path(out_dir) / ('sphere_' + f['run'] + '.csv')})" if out_dir else ""
    why = f.get("message") or f"{f['kind']} produced a non-finite or runaway value at step {f['step']}"
    return f"the paper run with{'out' if f['run'] == 'notexture' else ''} texture failed: {why}{where}; no figure " \
           f"was drawn"


def plot_paper_xy(path: Path, q_flat: np.ndarray, q_tex: np.ndarray, scene: Scene) -> None:
    """Figure 10 of the paper: X-Y trajectory of the sphere, red without texture, green with."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 5.2), dpi=120)
    ax.plot(q_flat[:, 0], q_flat[:, 1], color="red", lw=1.8, label="without texture")
    ax.plot(q_tex[:, 0], q_tex[:, 1], color="green", lw=1.8, label="with texture (paper_slope)")
    ax.plot(q_flat[0, 0], q_flat[0, 1], "ko", ms=4, label="start")
    for q, c in ((q_flat, "red"), (q_tex, "green")):
        ax.plot(q[-1, 0], q[-1, 1], "s", color=c, ms=5)
    # the object's initial top face and the floor, for orientation
    n = scene.object.points_per_side
    half = 0.5 * (np.asarray(n) - 1) * scene.object.spacing
    cx, cy, _ = scene.object.center
    ax.add_patch(matplotlib.patches.Rectangle((cx - half[0], cy - half[1]), 2 * half[0], 2 * half[1], fill=False,
                                              ls=":", color="grey", label="object at t = 0"))
    if scene.floor.enabled:
        ax.axhline(scene.floor.y, color="saddlebrown", lw=1, ls="--", label="floor")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    steps = len(q_flat) - 1
    ax.set_title(f"Sphere trajectory, {steps} steps of {scene.dt:g} s (paper Fig. 10)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    from .outputs import atomic_path

    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)
