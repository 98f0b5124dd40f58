"""Pictures of the two fracture scenes (issue 21, docs/cutting.md): the active surface at a few times.

    python tools/cut_pictures.py            # docs/cut_box.png, docs/column_collapse.png

Each picture is a row of frames of `scenes/cut_box.toml` (the blade's segment drawn in red while it moves) or
`scenes/column_collapse.toml`, run on the CPU; the surface drawn is ``Simulator.surface_triangles`` (the faces of
the active tets that no other active tet shares), shaded by the light on its outward normal.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def draw(ax, pts, tris, title, blade=None, floor_y=-2.0, box=((-3.0, 1.0), (-2.1, 1.9), (-2.0, 2.0))):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    # the picture's axes: x right, z depth, y up (matplotlib's z)
    p = pts[:, [0, 2, 1]]
    tri = p[tris]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    light = np.array([-0.4, -0.6, 0.7])
    shade = 0.35 + 0.65 * np.clip(n @ (light / np.linalg.norm(light)), 0.0, 1.0)
    colors = np.stack([0.95 * shade, 0.75 * shade, 0.45 * shade, np.ones_like(shade)], axis=1)
    ax.add_collection3d(Poly3DCollection(tri, facecolors=colors, edgecolors=(0.3, 0.2, 0.1, 0.25), linewidths=0.3))
    (x0, x1), (y0, y1), (z0, z1) = box
    ax.plot_surface(np.array([[x0, x1], [x0, x1]]), np.array([[z0, z0], [z1, z1]]), np.full((2, 2), floor_y),
                    color=(0.8, 0.8, 0.85), alpha=0.4)
    if blade is not None:
        a, b = blade
        ax.plot([a[0], b[0]], [a[2], b[2]], [a[1], b[1]], color="red", linewidth=2.5)
    ax.set_xlim(x0, x1)
    ax.set_ylim(z0, z1)
    ax.set_zlim(y0, y1)
    ax.set_box_aspect((x1 - x0, z1 - z0, y1 - y0))
    ax.view_init(elev=18, azim=-60)
    ax.set_axis_off()
    ax.set_title(title, fontsize=9)


def picture(name: str, times: list[float], out: Path, box) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import warp_rheo as wr
    from warp_rheo.fracture import blade_pose, components

    sc = wr.load_scene(ROOT / "scenes" / f"{name}.toml")
    sim = wr.Simulator(sc, device="cpu")
    fig = plt.figure(figsize=(3.0 * len(times), 3.4))
    for k, t in enumerate(times):
        sim.step(int(round(t / sc.dt)) - int(sim.completed_steps()[0]))
        lat = sim.model.lattice
        pieces = components(lat.tets, sim.state.tet_active.numpy()[0], lat.point_count).max() + 1
        blade = None
        if sc.blade.enabled and sc.blade.start <= sim.time <= (sc.blade.stop or np.inf):
            blade = blade_pose(sc, sim.time)
        ax = fig.add_subplot(1, len(times), k + 1, projection="3d")
        draw(ax, sim.points(), sim.surface_triangles(), f"t = {sim.time:.1f} s: {sim.edges_broken()[0]} edges "
             f"broken, {pieces} piece{'s' if pieces != 1 else ''}", blade, sc.floor.y, box)
    fig.suptitle(f"scenes/{name}.toml", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    print(f"wrote {out}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    args = ap.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    args.out.mkdir(parents=True, exist_ok=True)
    picture("cut_box", [0.2, 1.2, 2.0, 3.0], args.out / "cut_box.png", ((-3.0, 1.0), (-2.1, 2.6), (-2.0, 2.0)))
    picture("column_collapse", [0.0, 0.4, 0.8, 4.0], args.out / "column_collapse.png",
            ((-1.2, 1.2), (-2.1, 1.0), (-1.2, 1.2)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
