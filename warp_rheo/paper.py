"""The paper's experiment (section 5, Figure 10): the sphere dropped on the object, with and without texture."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import ensure_dir, write_json
from .runner import run_scene
from .scene import Scene, load_scene

PAPER_SCENE = Path(__file__).resolve().parent.parent / "scenes" / "paper_sphere_drop.toml"


def paper_scene_path() -> Path:
    """The paper scene of the source checkout (``scenes/paper_sphere_drop.toml``)."""
    from .scene import SceneError

    if not PAPER_SCENE.is_file():
        raise SceneError(f"paper scene not found at {PAPER_SCENE}: run from a source checkout or pass --scene")
    return PAPER_SCENE


def run_paper(out_dir: str | Path, device=None, scene: Scene | None = None, progress: bool = True,
              usd: str | None = None, usd_every: int = 10) -> dict:
    """Run the experiment twice and write sphere_texture.csv, sphere_notexture.csv and paper_xy.png.

    ``usd``: also a USD stage of each run, ``paper_texture.<usd>`` and ``paper_notexture.<usd>`` ("usda",
    "usdc" or "usd") in the output folder.
    """
    out = ensure_dir(out_dir)
    scene = scene or load_scene(paper_scene_path())
    runs = {}
    for label, textured in (("texture", True), ("notexture", False)):
        s = scene.with_overrides({"texture.enabled": textured})
        stage = out / f"paper_{label}.{usd}" if usd else None
        r = run_scene(s, out, device=device, progress=progress, csv_name=f"sphere_{label}.csv",
                      summary_name=f"summary_{label}.json", usd_path=stage, usd_every=usd_every)
        runs[label] = r
    q_tex = runs["texture"].result.sphere_q[:, 0, 0]
    q_flat = runs["notexture"].result.sphere_q[:, 0, 0]
    x0 = scene.sphere.position[0]
    report = {
        "device": runs["texture"].summary["device"],
        "sideways_texture_m": float(np.nanmax(np.abs(q_tex[:, 0] - x0))),
        "sideways_notexture_m": float(np.nanmax(np.abs(q_flat[:, 0] - x0))),
        "final_texture": q_tex[-1], "final_notexture": q_flat[-1],
        "steps_per_second": {k: v.summary["steps_per_second"] for k, v in runs.items()},
        "finite": all(v.summary["finite"] for v in runs.values()),
    }
    plot_paper_xy(out / "paper_xy.png", q_flat, q_tex, scene)
    write_json(out / "paper_summary.json", report)
    return report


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
    fig.savefig(path)
    plt.close(fig)
