"""warp-rheo view (issue 20): the state sampler, the live run's rebuilds, the page, the stage replay, the CLI.

The page tests start a viser server on a free port; the screenshot test drives a headless chromium over the
DevTools protocol (WebGL on SwiftShader). Each skips with its reason where viser or chromium is missing.
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import pytest

import warp_rheo as wr
from warp_rheo.view.sampler import Frame, LiveRun, StateSampler, contact_force

G = 9.8


def _scene(**overrides):
    return wr.load_scene("paper_sphere_drop", overrides or None)


def _viser():
    return pytest.importorskip("viser", reason="viser is not installed (pip install 'warp-rheo[view]')")


# ---- the sampler ----------------------------------------------------------------------------------------

def test_sampler_copies_only_when_asked_and_frames_are_the_states():
    """No request, no copy; a frame asked from another thread is the state at a chunk boundary, bit for bit."""
    sim = wr.Simulator(_scene(), device="cpu")
    sampler = StateSampler(sim)
    sim.run(40, chunk=10, callback=sampler.on_chunk)
    assert sampler.copies == 0 and sampler.latest is None

    states = {}

    def record(s, done):
        states[int(s.completed_steps()[0])] = s.points().astype(np.float32)
        sampler.on_chunk(s, done)

    frames = []
    stop = threading.Event()

    def view():
        while not stop.is_set():
            fr = sampler.sample(timeout=0.5)
            if fr is not None:
                frames.append(fr)

    t = threading.Thread(target=view)
    t.start()
    try:
        sim.run(600, chunk=10, callback=record)
    finally:
        stop.set()
        t.join()
    assert frames, "no frame was sampled during the run"
    assert sampler.copies >= len(frames)
    steps = [f.step for f in frames]
    assert steps == sorted(steps)
    for fr in frames:
        assert fr.step % 10 == 0 and fr.step in states
        np.testing.assert_array_equal(fr.points, states[fr.step])
        assert fr.plastic.shape == (sim.model.lattice.point_count,) and np.isfinite(fr.plastic).all()


def test_sampler_thread_rate_and_activity():
    """start(): frames at about ``rate`` while active, none while not; stop() ends the thread."""
    sim = wr.Simulator(_scene(), device="cpu")
    watching = threading.Event()
    got = []
    sampler = StateSampler(sim, rate=50.0, on_frame=got.append, active=watching.is_set).start()
    stop = threading.Event()

    def solver():
        while not stop.is_set():
            sim.step(5)
            sampler.on_chunk(sim)

    t = threading.Thread(target=solver)
    t.start()
    try:
        time.sleep(0.3)
        assert got == [] and sampler.copies == 0  # nobody watching: nothing copied
        watching.set()
        time.sleep(0.6)
    finally:
        sampler.stop()
        stop.set()
        t.join()
    assert 3 <= len(got) <= 0.6 * 50 + 5
    assert sampler._thread is None
    with pytest.raises(ValueError, match="rate"):
        StateSampler(sim, rate=0.0)
    with pytest.raises(ValueError, match="cpu_budget"):
        StateSampler(sim, cpu_budget=1.5)


def test_sampler_cpu_budget_lowers_the_rate():
    sim = wr.Simulator(_scene(), device="cpu")
    free = StateSampler(sim, rate=60.0)
    assert free.period(0.010) == pytest.approx(1 / 60)
    capped = StateSampler(sim, rate=60.0, cpu_budget=0.05)
    assert capped.period(0.0) == pytest.approx(1 / 60)  # nothing measured yet
    assert capped.period(0.0005) == pytest.approx(1 / 60)  # 0.5 ms a frame: 3 % of a core at 60 Hz, within
    assert capped.period(0.002) == pytest.approx(0.04)  # 2 ms a frame: 25 Hz keeps it at 5 %


def test_contact_force_closed_forms():
    """m dv/dt - m g: zero in free fall (the first 0.3 s of the drop), m g at rest; the pointer's coupling off."""
    scene = _scene()
    sim = wr.Simulator(scene, device="cpu")
    sampler = StateSampler(sim)
    a = sampler.take(sim)
    sim.step(100)
    b = sampler.take(sim)
    f = contact_force(a, b, "sphere", scene)
    np.testing.assert_allclose(f, 0.0, atol=2e-3)  # float32 velocities: 1e-3 m/s over 0.1 s for 1 kg
    assert contact_force(b, b, "sphere", scene) is None  # no step between them
    from warp_rheo.analysis import plastic_deformation

    np.testing.assert_allclose(b.plastic, plastic_deformation(sim)["point"], rtol=1e-12, atol=1e-15)

    def frame(step, v, q=(0, 0, 0), target=(0, 0, 0), target_v=(0, 0, 0), gen=1):
        return Frame(step=step, time=step * 1e-3, points=np.zeros((1, 3), np.float32), plastic=np.zeros(1),
                     spheres={"pointer": np.array(q, float)}, velocities={"pointer": np.array(v, float)},
                     targets={"pointer": np.array(target, float)},
                     target_velocities={"pointer": np.array(target_v, float)},
                     generation=gen)

    poke = wr.load_scene("haptic_poke")
    p = poke.pointer
    at_rest = [frame(0, (0, 0, 0)), frame(10, (0, 0, 0))]
    np.testing.assert_allclose(contact_force(*at_rest, "pointer", poke), [0.0, p.mass * G, 0.0], rtol=1e-12)
    # held 1 cm below its target by the object: coupling k * 0.01 up, contact balances weight and coupling
    held = [frame(0, (0, 0, 0), target=(0, 0.01, 0)), frame(10, (0, 0, 0), target=(0, 0.01, 0))]
    expected = p.mass * G - p.coupling_stiffness * 0.01
    np.testing.assert_allclose(contact_force(*held, "pointer", poke), [0.0, expected, 0.0], rtol=1e-12)
    assert contact_force(frame(0, (0, 0, 0), gen=1), frame(10, (0, 0, 0), gen=2), "pointer", poke) is None


# ---- the live run -----------------------------------------------------------------------------------------

def test_live_rebuild_keeps_the_state_and_only_when_needed():
    live = LiveRun(_scene(), device="cpu", chunk=10)
    live.step(200)
    live.advance()
    before = live.sim.save_state()
    old = live.sim
    live.set_overrides({"material.kv": 1000.0})  # the scene's own value: nothing to rebuild
    assert live.advance() == 0 and live.sim is old and live.rebuilds == 0
    live.set_overrides({"material.kv": 500.0, "material.k_area": 50.0})
    live.advance()
    assert live.sim is not old and live.rebuilds == 1
    assert live.sim.model.scene.material.kv == 500.0 and live.sim.model.scene.material.k_area == 50.0
    assert float(live.sim.model.world_params_np["kv"][0]) == 500.0
    after = live.sim.save_state()
    for k in ("particle_q", "particle_qd", "edge_voigt_fraction", "sphere_q", "world_step"):
        np.testing.assert_array_equal(after[k], before[k])
    assert "state kept" in live.messages[-1]
    live.set_overrides({"material.kv": -1.0})  # refused: one message, the simulator stays
    sim = live.sim
    live.advance()
    assert live.sim is sim and live.messages[-1].startswith("not applied") and "kv" in live.messages[-1]
    live.reset()
    live.advance()
    assert int(live.sim.completed_steps()[0]) == 0
    assert live.sim.model.scene.material.kv == 500.0  # reset: this simulator's initial state, its values


def test_live_thread_plays_paces_and_pauses():
    live = LiveRun(_scene(), device="cpu", chunk=10, rate=30.0)
    live.set_speed(1.0)
    live.start()
    try:
        live.play()
        time.sleep(0.6)
        live.pause()
        time.sleep(0.1)
        t = live.sim.time
        assert 0.1 < t < 1.2  # about real time (0.6 s), not the ~2000 steps/s it could run
        time.sleep(0.2)
        assert live.sim.time == t  # paused
    finally:
        live.stop()


# ---- the page ----------------------------------------------------------------------------------------------

def test_sliders_reach_the_simulator():
    _viser()
    from warp_rheo.view.server import ViewServer

    live = LiveRun(_scene(), device="cpu")
    view = ViewServer(live=live, port=0)
    try:
        view.sliders["material.kv"].value = 500.0  # as a browser's slider does: the GUI callback runs
        view.sliders["material.cd"].value = 2.0e5
        view.dt.value = 5e-4
        view.texture.value = False
        live.advance()
        s = live.sim.model.scene
        assert (s.material.kv, s.material.cd, s.dt, s.texture.enabled) == (500.0, 2.0e5, 5e-4, False)
        assert live.rebuilds == 1  # four changes, one rebuild
        assert float(live.sim.model.world_params_np["cd"][0]) == 2.0e5
        view.play.value = True  # a button press
        assert live.playing
        fr = live.sampler.take(live.sim)
        view.show(fr, live.sampler.color_scale)
        assert view.frames_drawn == 1 and view._meshes
    finally:
        view.stop()


def _png(data: bytes) -> np.ndarray:
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return img[..., ::-1].astype(np.int32)  # RGB


def _red(img):  # the sphere (220, 60, 40) under the lights
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (r > 120) & (r > g + 70) & (r > b + 70)


def _blue(img):  # the object in "plain" colour (90, 170, 235)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (b > 110) & (b > r + 50) & (g > r + 20)


def test_page_draws_the_object_and_it_moves(tmp_path):
    """Headless chromium on the page: the object and the sphere are drawn, and the sphere falls between frames."""
    _viser()
    from warp_rheo.view.browser import HeadlessChromium, find_chromium
    from warp_rheo.view.server import ViewServer

    if find_chromium() is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    live = LiveRun(_scene(), device="cpu", rate=15.0)
    view = ViewServer(live=live, port=0)
    view.color.value = "plain"
    live.start()
    try:
        with HeadlessChromium(view.url(), size=(640, 480)) as browser:
            end = time.monotonic() + 30
            while not (view.server.get_clients() and view.frames_drawn) and time.monotonic() < end:
                time.sleep(0.1)
            assert view.server.get_clients() and view.frames_drawn, "no browser connected to the page"
            time.sleep(3.0)
            a = _png(browser.screenshot(tmp_path / "a.png"))
            live.step(450)  # the sphere falls 0.99 m (free fall until about step 450)
            while (live.sampler.latest is None or live.sampler.latest.step < 450) and time.monotonic() < end + 30:
                time.sleep(0.1)
            time.sleep(1.5)
            b = _png(browser.screenshot(tmp_path / "b.png"))
    finally:
        live.stop()
        view.stop()
    assert _blue(a).sum() > 2000, "the object is not drawn"
    assert _red(a).sum() > 200 and _red(b).sum() > 200, "the sphere is not drawn"
    ya, yb = (np.nonzero(_red(x))[0].mean() for x in (a, b))
    assert yb > ya + 10, f"the sphere did not move down the picture ({ya:.1f} -> {yb:.1f} px)"
    assert np.abs(a - b).sum(axis=2).astype(bool).sum() > 1000


# ---- the replay --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def stage(tmp_path_factory):
    from warp_rheo.runner import run_scene

    out = tmp_path_factory.mktemp("view_run")
    run_scene(_scene(**{"simulation.steps": 600}), out, device="cpu", progress=False, usd_path=out / "drop.usdc",
              usd_every=10)
    return out / "drop.usdc"


def test_replay_reads_the_stage(stage):
    from pxr import Usd, UsdGeom

    from warp_rheo.view.replay import StageReplay

    rp = StageReplay(stage)
    assert rp.count == 61 and rp.every == 10 and rp.steps[-1] == 600
    np.testing.assert_allclose(rp.times, rp.steps * 1e-3, rtol=1e-12)
    st = Usd.Stage.Open(str(stage))
    pts = UsdGeom.Mesh(st.GetPrimAtPath("/World/Object/Surface")).GetPointsAttr()
    np.testing.assert_array_equal(rp.frame(30).points, np.asarray(pts.Get(30.0), np.float32))  # time code = step / K
    # free fall for the first 0.4 s: the recorded centres' second difference is g, the contact force ~0
    f = rp.force["sphere"][1:40]
    np.testing.assert_allclose(f, 0.0, atol=0.05)
    assert rp.frame(0).spheres["sphere"][1] == pytest.approx(2.5)


def test_replay_page_time_slider(stage):
    _viser()
    from warp_rheo.view.replay import StageReplay
    from warp_rheo.view.server import ViewServer

    view = ViewServer(replay=StageReplay(stage), port=0)
    try:
        n = view.frames_drawn
        view.time_slider.value = 40
        assert view.frames_drawn == n + 1
        assert "**step** 400" in view.status.content
    finally:
        view.stop()


# ---- the command line --------------------------------------------------------------------------------------

def _parser():
    import argparse

    from warp_rheo.view import cli

    p = argparse.ArgumentParser()
    cli.register(p.add_subparsers(dest="command"))
    return p


def test_cli_without_viser_says_what_to_install(monkeypatch):
    from warp_rheo.cli_common import USER_ERRORS

    monkeypatch.setitem(sys.modules, "viser", None)  # import viser fails as if not installed
    args = _parser().parse_args(["view", "paper_sphere_drop"])
    with pytest.raises(USER_ERRORS) as e:
        args.func(args)
    assert "pip install 'warp-rheo[view]'" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("argv, message", [
    (["view", "paper_sphere_drop", "--rate", "0"], "--rate"),
    (["view", "paper_sphere_drop", "--port", "70000"], "--port"),
    (["view", "nosuch.toml"], "nosuch.toml"),
    (["view", "nosuch.usdc"], "nosuch.usdc"),
    (["view", "paper_sphere_drop", "--set", "material.kv"], "key=value"),
])
def test_cli_bad_input_is_one_line(argv, message):
    _viser()
    from warp_rheo.cli_common import USER_ERRORS

    args = _parser().parse_args(argv)
    with pytest.raises(USER_ERRORS) as e:
        args.func(args)
    assert message in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("kind", ["scene", "stage"])
def test_cli_serves_the_page(kind, stage, capsys):
    """`warp-rheo view SCENE|STAGE --port 0`: prints the URL, serves the page, stops cleanly."""
    _viser()
    import re
    import urllib.request

    argv = ["view", "paper_sphere_drop", "--play", "--device", "cpu"] if kind == "scene" else ["view", str(stage)]
    args = _parser().parse_args([*argv, "--port", "0"])
    args.stop_event = threading.Event()
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("code", args.func(args)))
    t.start()
    try:
        url = None
        end = time.monotonic() + 30
        while url is None and time.monotonic() < end and t.is_alive():
            m = re.search(r"warp-rheo view: (http://\S+)", capsys.readouterr().out)
            url = m.group(1) if m else None
            time.sleep(0.1)
        assert url, "no URL printed"
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
    finally:
        args.stop_event.set()
        t.join(timeout=30)
    assert result.get("code") == 0


def test_cli_main_has_view_when_registered(capsys):
    """Once warp_rheo.cli registers the module: without viser, exit 2 and the install line."""
    from warp_rheo import cli

    if "view" not in dict(getattr(cli, "SUBCOMMANDS", ())):
        pytest.skip("warp_rheo.cli does not register 'view' yet (the lead adds it)")
    saved = sys.modules.get("viser")
    sys.modules["viser"] = None
    try:
        code = cli.main(["view", "paper_sphere_drop"])
    finally:
        if saved is None:
            sys.modules.pop("viser", None)
        else:
            sys.modules["viser"] = saved
    assert code == 2 and "warp-rheo[view]" in capsys.readouterr().err


# ---- the viewer's process (docs/view.md: the solver never waits for the view) ----------------------------------

def test_frame_block_round_trip_is_exact():
    """A frame written by the solver's side is read back bit for bit (float64 points), once; a torn one never."""
    from warp_rheo.view.shm import SEQ, FrameBlock

    rng = np.random.default_rng(7)
    fields = {"particle_q": ((1, 216, 3), np.float64), "world_step": ((1,), np.int32),
              "sphere_q": ((1, 2, 3), np.float32)}
    block = FrameBlock(fields)
    reader = FrameBlock(**block.spec())  # as the viewer's process attaches to it
    try:
        assert reader.read() is None  # nothing written yet
        q = rng.standard_normal((1, 216, 3)) * 1e3  # full float64 mantissas
        q[0, 0] = [np.pi, -1e-300, 1e300]
        s = rng.standard_normal((1, 2, 3)).astype(np.float32)
        seq = block.write({"particle_q": q, "world_step": np.array([123], np.int32), "sphere_q": s}, generation=4)
        got = reader.read()
        assert got is not None and got[0] == seq and got[1] == 4
        raw = got[2]
        assert raw["particle_q"].dtype == np.float64 and raw["sphere_q"].dtype == np.float32
        np.testing.assert_array_equal(raw["particle_q"], q)
        assert raw["particle_q"].tobytes() == q.tobytes()
        np.testing.assert_array_equal(raw["sphere_q"], s)
        assert int(raw["world_step"][0]) == 123
        assert reader.read() is None  # the same frame is not handed twice
        assert reader.read(only_new=False)[0] == seq
        block.ints[SEQ] += 1  # a write under way (odd): never read as a frame
        assert reader.read(only_new=False, tries=3) is None
        block.ints[SEQ] += 1
        raw["particle_q"][:] = 0.0  # the reader's copy is its own
        np.testing.assert_array_equal(reader.read()[2]["particle_q"], q)
    finally:
        reader.close()
        block.close()


def _view_process(scene, **kw):
    _viser()
    from warp_rheo.view.process import ViewProcess

    return ViewProcess(scene, port=0, **kw)


def _wait(cond, timeout=60.0):
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        time.sleep(0.05)
    return cond()


def test_view_process_slider_reaches_the_simulator_and_frames_cross():
    """The page's slider in the viewer's process rebuilds the solver's simulator; the frames the solver writes are
    the page's; with no browser nothing is copied; stop() ends the process and removes its shared memory."""
    from multiprocessing import shared_memory

    live = LiveRun(_scene(), device="cpu", chunk=10)
    view = _view_process(live.scene, interactive=True)
    try:
        live.attach(view)
        live.start()
        live.play()
        time.sleep(0.5)
        assert view.copies == 0  # no browser: nothing copied
        view.set_control("sliders", 500.0, key="material.kv")  # as a browser's slider does, in the viewer's process
        assert _wait(lambda: live.sim.model.scene.material.kv == 500.0), "the slider did not reach the simulator"
        assert float(live.sim.model.world_params_np["kv"][0]) == 500.0 and live.rebuilds == 1
        view.set_control("play", True)  # the play / pause button: pauses the playing run
        assert _wait(lambda: not live.playing)
        view.always = True  # draw as if a browser were connected
        live.play()
        assert _wait(lambda: view.copies >= 3 and int(view.block.ints[6]) >= 3), "no frames written"
        names = [view.block.name, view.control.name]
    finally:
        live.stop()
        view.stop()
    assert not view.proc.is_alive() and view.proc.exitcode == 0
    for name in names:
        with pytest.raises(FileNotFoundError):
            shared_memory.SharedMemory(name=name)


def test_view_process_page_draws_the_object_and_it_moves(tmp_path):
    """The same screenshot check as above, with the page in the viewer's process and the frames through shared
    memory: `warp-rheo view SCENE`'s path."""
    _viser()
    from warp_rheo.view import shm as S
    from warp_rheo.view.browser import HeadlessChromium, find_chromium

    if find_chromium() is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    live = LiveRun(_scene(), device="cpu")
    view = _view_process(live.scene, interactive=True, rate=15.0)
    try:
        live.attach(view)
        view.set_control("color", "plain")
        live.start()
        with HeadlessChromium(view.url, size=(640, 480)) as browser:
            assert _wait(lambda: view.control.ints[S.CLIENTS] and view.copies), "no browser connected to the page"
            time.sleep(3.0)
            a = _png(browser.screenshot(tmp_path / "a.png"))
            live.step(450)  # the sphere falls 0.99 m
            assert _wait(lambda: int(live.sim.completed_steps()[0]) >= 450)
            copies = view.copies
            assert _wait(lambda: view.copies > copies + 3)
            time.sleep(1.5)
            b = _png(browser.screenshot(tmp_path / "b.png"))
    finally:
        live.stop()
        view.stop()
    assert _blue(a).sum() > 2000, "the object is not drawn"
    assert _red(a).sum() > 200 and _red(b).sum() > 200, "the sphere is not drawn"
    ya, yb = (np.nonzero(_red(x))[0].mean() for x in (a, b))
    assert yb > ya + 10, f"the sphere did not move down the picture ({ya:.1f} -> {yb:.1f} px)"


def test_viewer_process_dies_with_its_parent(tmp_path):
    """SIGKILL the solver's process: its viewer's process notices (parent pid) and exits."""
    _viser()
    import os
    import signal
    import subprocess

    code = ("import sys, time\n"
            "import warp_rheo as wr\n"
            "from warp_rheo.view.process import ViewProcess\n"
            "if __name__ == '__main__':\n"
            "    v = ViewProcess(wr.load_scene('paper_sphere_drop'), port=0)\n"
            "    print(v.proc.pid, flush=True)\n"
            "    time.sleep(120)\n")
    script = tmp_path / "parent.py"
    script.write_text(code)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        os.kill(child, 0)  # alive
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)

        def gone():
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                return True
            try:  # a zombie of init's counts as gone
                return open(f"/proc/{child}/stat").read().split()[2] == "Z"
            except OSError:
                return True

        assert _wait(gone, 20), "the viewer's process outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()


def test_view_flags_parse_on_run_paper_haptic():
    from warp_rheo import cli

    p = cli.build_parser()
    a = p.parse_args(["run", "paper_sphere_drop", "--view", "--port", "0", "--host", "0.0.0.0"])
    assert (a.view, a.port, a.host) == (True, 0, "0.0.0.0")
    a = p.parse_args(["paper", "--view"])
    assert (a.view, a.port, a.host) == (True, 8080, "127.0.0.1")
    a = p.parse_args(["haptic", "scenes/haptic_poke.toml", "--view", "--port", "9001"])
    assert (a.view, a.port) == (True, 9001)
    a = p.parse_args(["run", "paper_sphere_drop"])
    assert a.view is False


@pytest.mark.parametrize("argv", [["run", "paper_sphere_drop", "--steps", "10"], ["paper"],
                                  ["haptic", "haptic_poke", "--duration", "0.1"]])
def test_view_flag_without_viser_is_one_line(argv, capsys, tmp_path, monkeypatch):
    from warp_rheo import cli

    monkeypatch.setitem(sys.modules, "viser", None)  # as if not installed
    code = cli.main([*argv, "--out", str(tmp_path / "out"), "--view"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.count("\n") == 0 and "--view" in err and "pip install 'warp-rheo[view]'" in err
    assert not (tmp_path / "out" / "summary.json").exists()


def test_run_with_view_writes_the_same_outputs(tmp_path, capsys):
    """`warp-rheo run --view`: the URL on stderr, the same sphere.csv as without, exit 0."""
    _viser()
    from warp_rheo import cli

    base = ["run", "paper_sphere_drop", "--steps", "300", "--device", "cpu", "--quiet"]
    assert cli.main([*base, "--out", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    assert cli.main([*base, "--out", str(tmp_path / "b"), "--view", "--port", "0"]) == 0
    io = capsys.readouterr()
    assert "warp-rheo view: http://" in io.err and "warp-rheo view" not in io.out
    assert (tmp_path / "a" / "sphere.csv").read_bytes() == (tmp_path / "b" / "sphere.csv").read_bytes()


def test_tools_are_drawn_as_simulated():
    """A capsule or box body is drawn as its own mesh: its axis and length, its rotation and outer size."""
    from warp_rheo.model import box_rotation
    from warp_rheo.view.sampler import tool_mesh

    cap = wr.load_scene("paper_sphere_drop", {"sphere.shape": "capsule", "sphere.half_length": 0.4,
                                              "sphere.axis": [1.0, 1.0, 0.0], "sphere.radius": 0.1}).sphere
    v, f = tool_mesh(cap)
    axis = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    along = v @ axis
    np.testing.assert_allclose([along.min(), along.max()], [-0.5, 0.5], atol=1e-9)
    assert np.abs(v - np.outer(along, axis)).max() <= 0.1 + 1e-9 and len(f)
    box = wr.load_scene("paper_sphere_drop", {"sphere.shape": "box", "sphere.half_extents": [0.3, 0.2, 0.1],
                                              "sphere.rotate": [10.0, 20.0, 30.0], "sphere.radius": 0.05}).sphere
    v, f = tool_mesh(box)
    local = v @ box_rotation(box)  # back into the box's frame
    np.testing.assert_allclose(np.abs(local).max(axis=0), [0.35, 0.25, 0.15], atol=1e-9)
    assert tool_mesh(wr.load_scene("paper_sphere_drop").sphere) is None


def test_page_builds_with_a_box_and_a_capsule():
    _viser()
    from warp_rheo.view.server import ViewServer

    for over in ({"sphere.shape": "box", "sphere.half_extents": [0.3, 0.2, 0.25]},
                 {"sphere.shape": "capsule", "sphere.half_length": 0.3}):
        live = LiveRun(_scene(**over), device="cpu", rate=15.0)
        view = ViewServer(live=live, port=0)
        try:
            live.sim.run(5)
            frame = live.sampler.take(live.sim)
            view.show(frame, 1.0)
            assert view.frames_drawn == 1
            np.testing.assert_allclose(view._spheres["sphere"].position, frame.spheres["sphere"], rtol=1e-6)
        finally:
            live.stop()
            view.stop()
