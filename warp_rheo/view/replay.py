"""Frames of a finished run from its USD stage (``warp-rheo view stage.usdc``), for the page's time slider.

Read with ``pxr.Usd`` / ``UsdGeom`` (the stage format of :mod:`warp_rheo.usd_io`): the surface's points and its
``plasticDeformation`` primvar at every time sample, the spheres' ``xformOp:translate``, the scene from the
default prim's ``warp_rheo:scene:*`` attributes. Time code ``n / K`` is step ``n``; the stage's
``timeCodesPerSecond`` is ``1 / (K dt)``. The contact force is the recorded sphere's acceleration by central
differences of its sampled positions, less its weight (noisier than the live view's, which reads velocities).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..usd_io import COLOR_SCALE_FLOOR, UsdError, scene_from_stage
from .sampler import Frame, SurfaceInfo

__all__ = ["StageReplay"]

WORLD = "/World"


class StageReplay:
    """Every sample of a recorded stage in memory: ``count`` frames at ``times`` [s]."""

    def __init__(self, path: str | Path):
        from pxr import Tf, Usd, UsdGeom

        from ..model import object_lattice

        path = Path(path)
        self.path = path
        self.scene = scene = scene_from_stage(path)  # UsdError / SceneError: one line
        try:
            stage = Usd.Stage.Open(str(path))
        except Tf.ErrorException as e:
            raise UsdError(f"{path}: not a readable USD stage ({str(e).strip().splitlines()[-1]})") from None
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"{WORLD}/Object/Surface"))
        if not mesh:
            raise UsdError(f"{path}: no {WORLD}/Object/Surface mesh (not a stage of `warp-rheo run --usd`)")
        points = mesh.GetPointsAttr()
        codes = np.array(points.GetTimeSamples(), np.float64)
        if codes.size == 0:
            raise UsdError(f"{path}: the surface has no time samples (its samples layer may be missing)")
        tcps = stage.GetTimeCodesPerSecond()
        self.times = codes / tcps
        self.every = max(1, int(round(1.0 / (tcps * scene.dt))))
        self.steps = np.rint(codes * self.every).astype(np.int64)
        self.count = len(codes)
        self.points = np.stack([np.asarray(points.Get(float(t)), np.float32) for t in codes])
        plastic = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("plasticDeformation")
        self.plastic = (np.stack([np.asarray(plastic.Get(float(t)), np.float32) for t in codes]) if plastic
                        else np.zeros(self.points.shape[:2], np.float32))
        tris = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), np.int64).reshape(-1, 3)
        lat = object_lattice(scene)
        same = lat.tris.shape == tris.shape and np.array_equal(lat.tris, tris)
        self.info = SurfaceInfo(scene, tris, lat.tri_uv if same else None, lat.tri_face if same else None,
                                self.points[0])
        self.spheres: dict[str, np.ndarray] = {}
        for name in ("sphere", "pointer"):
            prim = stage.GetPrimAtPath(f"{WORLD}/{name.capitalize()}")
            if not prim:
                continue
            attr = prim.GetAttribute("xformOp:translate")
            self.spheres[name] = np.stack([np.asarray(attr.Get(float(t)), np.float64) for t in codes])
        self.force = {n: self._force(n, q) for n, q in self.spheres.items()}
        largest = float(self.plastic.max()) if self.plastic.size else 0.0
        self.color_scale = max(largest, COLOR_SCALE_FLOOR * float(lat.spacing))

    def _force(self, name: str, q: np.ndarray) -> np.ndarray:
        """m a - m g by central differences of the sampled centres (the pointer: also its coupling, not removed)."""
        m = float(getattr(self.scene, name).mass)
        g = np.asarray(self.scene.simulation.gravity, np.float64)
        f = np.full_like(q, np.nan)
        t = self.times
        if len(t) >= 3:
            h0, h1 = t[1:-1] - t[:-2], t[2:] - t[1:-1]
            a = 2.0 * ((q[2:] - q[1:-1]) / h1[:, None] - (q[1:-1] - q[:-2]) / h0[:, None]) / (h0 + h1)[:, None]
            f[1:-1] = m * a - m * g
        return f

    def frame(self, k: int) -> Frame:
        fr = Frame(step=int(self.steps[k]), time=float(self.times[k]), points=self.points[k],
                   plastic=self.plastic[k].astype(np.float64))
        for name, q in self.spheres.items():
            fr.spheres[name] = q[k]
            f = self.force[name][k]
            if np.isfinite(f).all():
                fr.force[name] = f
        return fr

    def plot_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, force y, height) of the first sphere over the whole run, for the page's plot."""
        name = next(iter(self.spheres), None)
        if name is None:
            z = np.zeros(self.count)
            return self.times, z, z
        return self.times, np.nan_to_num(self.force[name][:, 1]), self.spheres[name][:, 1]
