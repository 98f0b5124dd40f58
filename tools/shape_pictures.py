"""The README's picture of objects of any shape (issue 18): each example scene run on the CPU, its surface drawn at
one step after the impact with matplotlib (no display needed).

    python tools/shape_pictures.py --out docs/shapes.png

Panels: the organ lobe under the sphere (scenes/organ_drop.toml), the torus under a capsule (torus_drop), a pudding
resting on a box under the sphere (stack_drop: two objects with object-object contact). Faces are shaded by their
normal; textured faces darker, as the height map's grey at their centre.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PANELS = (("organ_drop", 450, "organ lobe, sphere"), ("torus_drop", 700, "torus, capsule"),
          ("stack_drop", 420, "pudding on a box, sphere"))


def _sphere(ax, c, r, color):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
    ax.plot_surface(c[0] + r * np.cos(u) * np.sin(v), c[2] + r * np.sin(u) * np.sin(v), c[1] + r * np.cos(v),
                    color=color, linewidth=0, shade=True)


def draw(ax, sim, title):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    x = sim.points()
    tris = sim.model.lattice.tris
    p = x[tris][:, :, [0, 2, 1]]  # matplotlib's z up: the scene's y
    n = -np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])  # (swapping y and z mirrors: the winding turns)
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
    light = np.clip(0.35 + 0.65 * n @ np.array([0.3, -0.4, 0.87]), 0.15, 1.0)
    base = np.where(sim.model.tri_textured.numpy()[:, None] > 0, [0.80, 0.55, 0.45], [0.55, 0.70, 0.85])
    ax.add_collection3d(Poly3DCollection(p, facecolors=base * light[:, None], edgecolors=(0, 0, 0, 0.15),
                                         linewidths=0.2))
    sc = sim.model.scene
    q = sim.state.sphere_q.numpy()[0, 0].astype(np.float64)
    r = float(sc.sphere.radius)
    if sc.sphere.shape == "capsule":
        from warp_rheo.model import half_axis

        h = half_axis(sc.sphere)
        for s in np.linspace(-1.0, 1.0, 15):
            _sphere(ax, q + s * h, r, (0.2, 0.4, 0.85))
    else:
        _sphere(ax, q, r, (0.2, 0.4, 0.85))
    lo, hi = np.minimum(x.min(0), q - r - 0.1), np.maximum(x.max(0), q + r + 0.1)
    c, half = 0.5 * (lo + hi), 0.5 * float((hi - lo).max())
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[2] - half, c[2] + half)
    ax.set_zlim(c[1] - half, c[1] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=22, azim=-60)
    ax.set_axis_off()
    ax.set_title(title, fontsize=10)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="docs/shapes.png")
    a = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import warp as wp

    import warp_rheo as wr

    wp.config.quiet = True
    fig = plt.figure(figsize=(12, 4.2), dpi=110)
    for i, (name, steps, title) in enumerate(PANELS):
        sim = wr.Simulator(wr.load_scene(ROOT / "scenes" / f"{name}.toml"), device="cpu")
        sim.run(steps)
        draw(fig.add_subplot(1, 3, i + 1, projection="3d"), sim, f"{title} (step {steps})")
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out)
    print(f"-> {a.out}")


if __name__ == "__main__":
    main()
