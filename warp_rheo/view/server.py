"""The page of ``warp-rheo view``: a viser server drawing frames of a live run or of a recorded stage.

What is drawn (Y up, metres): the object's surface triangles at the frame's points, coloured by residual
(plastic) deformation with the USD stages' grey-to-red ramp (full red at the largest seen, at least
``COLOR_SCALE_FLOOR`` times the spacing), or by the height map at each textured triangle's centre ("texture"), or
plain; the floor; the sphere and the pointer; the contact force on each as an arrow from its centre
(:func:`~warp_rheo.view.sampler.contact_force`: the change of momentum between frames less weight and coupling);
and, in the panel, a plot of the force's vertical component and the sphere's height against time.

viser has no per-vertex colours for a plain mesh, so the surface is drawn as ``BINS`` meshes, one per colour of the
ramp, each holding the triangles whose mean value falls in its bin (flat shaded; the vertices are re-sent each
frame, ~36 bytes a triangle: 11 kB a frame for the paper's 6 x 6 x 6 object).

In ``warp-rheo view SCENE`` and ``--view`` the page lives in the viewer's process (:mod:`.process`), which hands
it the frames it reads from shared memory (:meth:`ViewServer.on_frame`); in one process (``ViewServer(live=LiveRun)``,
the tests) the sampler's thread does. With no browser connected nothing is sampled, copied or sent.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import viser
import viser.uplot

from .sampler import TUNABLE, Frame, SurfaceInfo, heat_colors

__all__ = ["ViewServer", "BINS", "serve_forever"]

BINS = 8
PLOT_SAMPLES = 600  # points of the force / height plot
PLAIN = (90, 170, 235)
SPHERE_COLORS = {"sphere": (220, 60, 40), "pointer": (40, 160, 70)}
FORCE_COLOR = (250, 190, 0)  # the contact force
COUPLING_COLOR = (30, 200, 230)  # the virtual coupling's force on the pointer (the device feels its opposite)
TARGET_COLOR = (150, 60, 200)  # the device pose: the coupling's target


class ViewServer:
    """A viser page of a :class:`~warp_rheo.view.sampler.LiveRun` (``live``) or a
    :class:`~warp_rheo.view.replay.StageReplay` (``replay``).

    ``always``: draw even with no browser connected (the benchmark's worst case; normally False).
    """

    def __init__(self, live=None, replay=None, host: str = "127.0.0.1", port: int = 8080, always: bool = False,
                 verbose: bool = False):
        if (live is None) == (replay is None):
            raise ValueError("ViewServer needs exactly one of live= or replay=")
        self.live, self.replay = live, replay
        self.always = always
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.port = self.server.get_port()
        self.host = host
        self.frames_drawn = 0
        self._lock = threading.Lock()
        self._meshes: dict[int, object] = {}
        self._counts: dict[int, tuple] = {}
        self._shown: dict[int, bool] = {}
        self._history: list[tuple[float, float, float]] = []
        self._plot_time = 0.0
        self._status_time = 0.0
        self._generation = None
        self._info = None
        self.server.scene.set_up_direction("+y")
        self.server.gui.configure_theme(show_share_button=False)
        panel = getattr(self.server.gui, "main_panel", None)
        if panel is not None and hasattr(panel, "dock_right"):
            panel.dock_right()  # a sidebar: the 3-D view keeps the rest of the window
        self._build_gui()
        self._setup_scene(self._current_info())
        if live is not None:
            live.sampler.active = self.watching
            live.sampler.on_frame = self.on_frame
        else:
            self.show_index(0)

    # ---- who is watching -------------------------------------------------------------------------------
    def watching(self) -> bool:
        return self.always or bool(self.server.get_clients())

    def url(self) -> str:
        return f"http://{'localhost' if self.host in ('0.0.0.0', '127.0.0.1') else self.host}:{self.port}"

    def _current_info(self) -> SurfaceInfo:
        if self.live is not None:
            return self.live.surface_info()
        return self.replay.info

    # ---- the scene -------------------------------------------------------------------------------------
    def _setup_scene(self, info: SurfaceInfo) -> None:
        sc = self.server.scene
        self._info = info
        if info.floor_y is not None:
            half = max(5.0, 6.0 * info.size)
            c = np.asarray(info.center, np.float64)
            y = info.floor_y
            v = np.array([[c[0] - half, y, c[2] - half], [c[0] - half, y, c[2] + half],
                          [c[0] + half, y, c[2] + half], [c[0] + half, y, c[2] - half]], np.float32)
            sc.add_mesh_simple("/floor", v, np.array([[0, 1, 2], [0, 2, 3]]), color=(200, 200, 195),
                               side="double", receive_shadow=0.3)
        tools = getattr(info, "tools", {})

        def body(name, path, r, **kw):  # a capsule or box as its mesh, else a sphere
            mesh = tools.get(name)
            if mesh is None:
                return sc.add_icosphere(path, radius=r, subdivisions=kw.pop("subdivisions", 3), **kw)
            kw.pop("subdivisions", None)
            return sc.add_mesh_simple(path, mesh[0].astype(np.float32), mesh[1].astype(np.int32), **kw)

        self._spheres = {n: body(n, f"/{n}", r, color=SPHERE_COLORS[n]) for n, r in info.spheres.items()}
        self._arrows = {}
        self._target = self._tether = None
        if "pointer" in info.spheres:  # the haptic device's pose (the coupling's target) and the tether to it
            r = info.spheres["pointer"]
            self._target = body("pointer", "/device_target", r, color=TARGET_COLOR, subdivisions=2, opacity=0.6)
            self._tether = sc.add_line_segments("/device_tether", np.zeros((1, 2, 3), np.float32), TARGET_COLOR,
                                                thickness=0.25 * r)
        c = np.asarray(info.center, np.float64)
        size = info.size
        self._arrow_max = 2.0 * size
        # a haptic pointer: the object see-through (the pointer presses into the height-mapped surface, below the
        # drawn lattice), the camera on the pointer
        self._opacity = 0.55 if "pointer" in info.spheres else None
        if "pointer" in info.spheres:
            p = np.asarray(info.scene.pointer.position, np.float64)
            self.server.initial_camera.position = tuple(p + np.array([0.5, 0.55, 1.1]) * size * 0.9)
            self.server.initial_camera.look_at = tuple(p + np.array([0.0, -0.15, 0.0]) * size)
        else:
            self.server.initial_camera.position = tuple(c + np.array([0.6, 0.8, 1.6]) * size * 1.1)
            self.server.initial_camera.look_at = tuple(c + np.array([0.0, 0.2, 0.0]) * size)

    def _draw_surface(self, points: np.ndarray, values: np.ndarray | None, colors: np.ndarray | None,
                      mode: str) -> None:
        """The surface as BINS single-colour meshes: triangle k in bin ``values[k]`` (0..1), or one plain mesh."""
        tris = self._info.tris
        if mode == "plain" or values is None:
            bins = np.zeros(len(tris), np.int64)
            palette = [PLAIN]
        else:
            bins = np.clip((np.nan_to_num(values, nan=0.0) * BINS).astype(np.int64), 0, BINS - 1)
            palette = [tuple(int(255 * x) for x in c) for c in colors]
        sc = self.server.scene
        for b in range(BINS):
            sel = tris[bins == b] if b < len(palette) else tris[:0]
            handle = self._meshes.get(b)
            if len(sel) == 0:
                if handle is not None and self._shown.get(b):
                    handle.visible = self._shown[b] = False  # viser's property sets cost ~0.1 ms: only changes
                continue
            # a bin's mesh has room for ``cap`` triangles, the unused ones collapsed onto one point: a frame only
            # re-sends vertices; the mesh is made again (~2 ms in viser) only when its count outgrows the room, or
            # falls below an eighth of a large one
            cap, color = self._counts.get(b, (0, None))
            if handle is None or color != palette[b] or len(sel) > cap or (cap > 256 and 8 * len(sel) < cap):
                if handle is not None:
                    handle.remove()
                cap = min(len(tris), max(32, 1 << int(np.ceil(np.log2(len(sel) * 1.5)))))
                handle = self._meshes[b] = sc.add_mesh_simple(
                    f"/object/bin{b}", np.zeros((3 * cap, 3), np.float32), np.arange(3 * cap).reshape(-1, 3),
                    color=palette[b], flat_shading=True, side="double", opacity=self._opacity)
                self._counts[b] = (cap, palette[b])
                self._shown[b] = True
            verts = np.empty((3 * cap, 3), np.float32)
            verts[:3 * len(sel)] = points[sel.reshape(-1)]
            verts[3 * len(sel):] = points[sel[0, 0]]
            handle.vertices = verts
            if not self._shown.get(b):
                handle.visible = self._shown[b] = True

    def show(self, frame: Frame, scale: float) -> None:
        """Draw a frame (``scale``: the residual deformation drawn fully red [m])."""
        with self._lock:
            mode = self.color.value
            tris = self._info.tris
            if mode == "texture" and self._info.texture is not None:
                values = self._info.texture
                colors = [(g, g, g) for g in (0.15 + 0.85 * (np.arange(BINS) + 0.5) / BINS)]
                values = np.where(np.isnan(values), 1.0, values)
            elif mode == "plain":
                values, colors = None, None
            else:
                values = frame.plastic[tris].mean(axis=1) / scale
                colors = heat_colors((np.arange(BINS) + 0.5) / BINS, 1.0)
            with self.server.atomic():
                self._draw_surface(frame.points, values, colors, "plain" if values is None else mode)
                fscale = float(self.force_scale.value)
                for name, handle in self._spheres.items():
                    if name not in frame.spheres:
                        continue
                    handle.position = tuple(frame.spheres[name])
                    self._arrow(name, frame.spheres[name], frame.force.get(name), fscale, FORCE_COLOR)
                    if name == "pointer" and self._target is not None and name in frame.targets:
                        t = frame.targets[name]
                        self._target.position = tuple(t)
                        self._tether.points = np.array([[frame.spheres[name], t]], np.float32)
                        self._arrow("coupling", frame.spheres[name], frame.coupling.get(name), fscale,
                                    COUPLING_COLOR, radius=0.8 * self._arrow_radius(name))
            self.frames_drawn += 1
            self._status(frame)
            self._plot(frame)

    def _arrow(self, key: str, origin, f, fscale: float, color, radius: float | None = None) -> None:
        """The arrow ``key`` of force ``f`` [N] from ``origin``: at most twice the object's size long (an impact is
        ~40 weights); hidden where there is no force or the arrows are off."""
        arrow = self._arrows.get(key)
        if f is None or not self.show_force.value or not np.isfinite(f).all():
            if arrow is not None and arrow.visible:
                arrow.visible = False
            return
        d = f * fscale
        n = float(np.linalg.norm(d))
        if n > self._arrow_max:
            d *= self._arrow_max / n
        p = np.array([[origin, origin + d]], np.float32)
        if arrow is None:
            r = radius or self._arrow_radius(key)
            self._arrows[key] = self.server.scene.add_arrows(
                f"/force/{key}", p, color, shaft_radius=0.08 * r, head_radius=0.2 * r, head_length=0.4 * r)
        else:
            arrow.points = p
            if not arrow.visible:
                arrow.visible = True

    def _arrow_radius(self, name: str) -> float:
        """[m] the scale of an arrow's thickness: its sphere's radius, at least 1/8 of the object's size."""
        return max(self._info.spheres.get(name, 0.0), self._arrow_max / 16.0)

    def redraw(self) -> None:
        """Draw the last frame again (a colour change while paused)."""
        if self.live is not None:
            if self.live.sampler.latest is not None:
                self.show(self.live.sampler.latest, self.live.sampler.color_scale)
        elif hasattr(self, "time_slider"):
            self.show_index(int(self.time_slider.value))

    def on_frame(self, frame: Frame) -> None:
        """The live run's sampler hands a frame (in the sampler's thread)."""
        live = self.live
        if frame.generation != self._generation:
            self._generation = frame.generation
            self._info = live.surface_info()  # a rebuild: texture on/off changes the colours
        self.show(frame, live.sampler.color_scale)

    # ---- the panel -------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        self.status = gui.add_markdown("starting")
        with gui.add_folder("View"):
            self.color = gui.add_dropdown("colour", ("deformation", "texture", "plain"), initial_value="deformation",
                                          hint="residual (plastic) deformation, the height map, or none")
            self.color.on_update(lambda _: self.redraw())
            self.show_force = gui.add_checkbox("force arrow", True)
            info = self._current_info()
            body = next(iter(info.spheres), None)
            weight = (float(getattr(info.scene, body).mass) * 9.8) if body else 1.0
            r = info.spheres.get(body, info.spacing)
            scale = 2.0 * r / weight  # the sphere's weight: its diameter
            if "pointer" in info.spheres:  # ten times the device's largest force: the object's size
                size = info.size
                scale = size / (10.0 * float(info.scene.pointer.max_force))
            self.force_scale = gui.add_number("arrow m/N", float(f"{scale:.4g}"), step=1e-4,
                                              hint="arrow length per newton of contact force")
        self.plot = gui.add_uplot(
            data=(np.zeros(2), np.zeros(2), np.zeros(2)),
            series=(viser.uplot.Series(label="t [s]"),
                    viser.uplot.Series(label="force y [N]", stroke="#e0a000", scale="f"),
                    viser.uplot.Series(label="height [m]", stroke="#d03020", scale="h")),
            scales={"x": viser.uplot.Scale(time=False), "f": viser.uplot.Scale(auto=True),
                    "h": viser.uplot.Scale(auto=True)},
            axes=(viser.uplot.Axis(), viser.uplot.Axis(scale="f", label="N"),
                  viser.uplot.Axis(scale="h", side=1, label="m")),
            title=f"contact force and {body or 'sphere'} height", aspect=1.6)
        if self.live is not None:
            if getattr(self.live, "interactive", True):
                self._build_live_gui()
        else:
            self._build_replay_gui()

    def _build_live_gui(self) -> None:
        gui, live = self.server.gui, self.live
        scene = live.scene
        with gui.add_folder("Run"):
            self.play = gui.add_button("play / pause")
            self.play.on_click(lambda _: live.pause() if live.playing else live.play())
            self.step_n = gui.add_number("steps per step", 10, min=1, step=1)
            self.step_btn = gui.add_button("step")
            self.step_btn.on_click(lambda _: live.step(int(self.step_n.value)))
            self.reset_btn = gui.add_button("reset")
            self.reset_btn.on_click(lambda _: self._reset())
            self.speed = gui.add_slider("speed x real time", 0.0, 4.0, 0.05, 1.0,
                                        hint="0: as fast as it goes")
            self.speed.on_update(lambda _: live.set_speed(float(self.speed.value)))
            self.dt = gui.add_number("dt [s]", float(scene.dt), min=1e-7, step=1e-5,
                                     hint="the step; a new simulator that keeps the state")
            self.dt.on_update(lambda _: live.set_overrides({"simulation.dt": float(self.dt.value)}))
        self.sliders = {}
        with gui.add_folder("Material"):
            for key in TUNABLE:
                v0 = float(scene.get(key))
                lo, hi = v0 / 20.0, v0 * 5.0
                s = gui.add_slider(key.split(".")[1], lo, hi, (hi - lo) / 500.0, v0,
                                   hint=f"{key}: a new simulator (state kept) when the value changes")
                s.on_update(lambda _, key=key, s=s: live.set_overrides({key: float(s.value)}))
                self.sliders[key] = s
            self.texture = gui.add_checkbox("texture (physics)", bool(scene.texture.enabled),
                                            hint="texture.enabled: the pseudo-roughness the sphere feels")
            self.texture.on_update(lambda _: live.set_overrides({"texture.enabled": bool(self.texture.value)}))

    def _reset(self) -> None:
        self.live.reset()
        with self._lock:
            self._history.clear()

    def _build_replay_gui(self) -> None:
        gui, rp = self.server.gui, self.replay
        with gui.add_folder("Replay"):
            self.time_slider = gui.add_slider("sample", 0, max(rp.count - 1, 1), 1, 0,
                                              hint=f"{rp.count} samples, every {rp.every} steps")
            self.time_slider.on_update(lambda _: self.show_index(int(self.time_slider.value)))
            self.play_replay = gui.add_checkbox("play", False)
            self.speed = gui.add_slider("speed x real time", 0.05, 4.0, 0.05, 1.0)
        self._replay_thread = threading.Thread(target=self._replay_loop, name="warp-rheo-view-replay", daemon=True)
        self._stop = threading.Event()
        self._replay_thread.start()

    def _replay_loop(self) -> None:
        rp = self.replay
        t_frame = rp.times[1] - rp.times[0] if rp.count > 1 else 0.1
        while not self._stop.wait(1.0 / 30.0):
            if self.play_replay.value and rp.count > 1:
                step = max(1, int(round(self.speed.value * (1.0 / 30.0) / t_frame)))
                self.time_slider.value = (int(self.time_slider.value) + step) % rp.count

    def show_index(self, k: int) -> None:
        rp = self.replay
        k = int(np.clip(k, 0, rp.count - 1))
        self.show(rp.frame(k), rp.color_scale)

    def _status(self, frame: Frame) -> None:
        now = time.perf_counter()
        if self.live is not None and now - self._status_time < 0.1:  # at 10 Hz: a property set costs ~0.1 ms
            return
        self._status_time = now
        lines = [f"**step** {frame.step}  **t** {frame.time:.3f} s"]
        if self.live is not None and not getattr(self.live, "interactive", True):  # --view of a run: watching
            last = getattr(self, "_rate_mark", None)
            if last is not None and frame.generation == last[2] and now > last[0]:
                self._sps = (frame.step - last[1]) / (now - last[0])
            self._rate_mark = (now, frame.step, frame.generation)
            lines[0] += f"  running  {getattr(self, '_sps', 0.0):,.0f} steps/s"
            for m in self.live.messages[-3:]:
                lines.append(f"- {m}")
        elif self.live is not None:
            live = self.live
            lines[0] += f"  {'playing' if live.playing else 'paused'}  {live.steps_per_second:,.0f} steps/s"
            for m in live.messages[-3:]:
                lines.append(f"- {m}")
        if frame.failed:
            lines.append(f"- {frame.failed}")
        self.status.content = "  \n".join(lines)

    def _plot(self, frame: Frame) -> None:
        body = next(iter(frame.spheres), None)
        if body is None:
            return
        if self.replay is not None:
            data = self.replay.plot_data()
            if self._plot_time == 0.0:
                self.plot.data = data
                self._plot_time = 1.0
            return
        f = frame.force.get(body)
        h = self._history
        if h and frame.time < h[-1][0]:
            h.clear()  # a reset
        if not h or frame.time > h[-1][0]:
            h.append((frame.time, float(f[1]) if f is not None else np.nan, float(frame.spheres[body][1])))
        del h[:-PLOT_SAMPLES]
        now = time.perf_counter()
        if now - self._plot_time > 0.2 and len(h) >= 2:  # the plot at 5 Hz
            a = np.asarray(h, np.float64)
            self.plot.data = (a[:, 0], np.nan_to_num(a[:, 1]), a[:, 2])
            self._plot_time = now

    def stop(self) -> None:
        if self.replay is not None:
            self._stop.set()
        self.server.stop()


def serve_forever(view: ViewServer, out=None, stop: threading.Event | None = None) -> None:
    """Block until Ctrl-C (or ``stop`` is set); ``out``: where the URL line goes."""
    import sys

    print(f"warp-rheo view: {view.url()}  (over SSH: ssh -L {view.port}:localhost:{view.port} HOST; Ctrl-C stops)",
          file=out or sys.stdout, flush=True)
    stop = stop or threading.Event()
    try:
        while not stop.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
