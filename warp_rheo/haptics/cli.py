"""``warp-rheo haptic SCENE``: touch a rheological object through a haptic device.

Writes ``DIR/haptic_trace.csv`` (one row per device tick: time, device pose, proxy position, force
sent, force age, ...; columns in :data:`warp_rheo.haptics.bridge.TRACE_COLUMNS`), for scripted
devices also ``DIR/haptic_trace_untextured.csv`` (the same motion on the same object without its
texture), ``DIR/haptic_force.png`` and ``DIR/haptic_summary.json`` (loop rate, jitter, force age,
safety activity, solver rate).

Before anything starts, the scene's time step is checked against the stable estimate like ``warp-rheo
run`` does (:func:`warp_rheo.stability.check_dt`; ``--force`` runs anyway) and the Warp ``--device`` is
looked up.

Exit codes: 0 done; 2 bad input (one line on stderr: a bad scene or option, a time step above the stable
estimate, a missing Warp device); 3 a **safety stop** ended the session (a failed or frozen solver world,
a non-finite or out-of-workspace proxy, an absurd or jumping device pose, a dead bridge: the device force
was ramped to zero and held there; one line on stderr, ``safety_stop`` in ``haptic_summary.json``, the
untextured twin is not run), or the run finished but a force older than the watchdog allows reached the
device.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["register", "main"]

from ..cli_common import EXIT_BAD_INPUT, CliError, get_device, parse_overrides
from ..cli_common import EXIT_FAILED_RUN as EXIT_FAILED
from ..view.cli import add_view_arguments, attached_view


class _Bad(Exception):
    pass


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``haptic`` subcommand to an argparse subparsers object."""
    h = subparsers.add_parser(
        "haptic", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="serve a haptic device at 1 kHz on a scene's pointer (sim, replay, udp, falcon)",
        description="Run the solver and the 1 kHz device-loop process together; write the device trace and "
                    "a force plot (textured against untextured for scripted devices).")
    h.add_argument("scene", help="scene TOML with [pointer] enabled = true (e.g. scenes/haptic_poke.toml)")
    h.add_argument("--device-backend", default="sim", choices=("sim", "replay", "udp", "falcon"),
                   help="sim: scripted virtual hand; replay: poses from a CSV; udp: external driver on "
                        "127.0.0.1; falcon: Novint Falcon (Force Dimension SDK or libnifalcon)")
    h.add_argument("--script", default="press_slide",
                   help="sim: a built-in script (press_slide, press_slide_z, press_slide_6dof, press_hold, idle) "
                        "or a script .toml file")
    h.add_argument("--replay", metavar="CSV", help="replay: pose file (t,x,y,z[,qw,qx,qy,qz] or a haptic_trace.csv)")
    h.add_argument("--udp-port", type=int, default=None, help="udp: port on 127.0.0.1 (default 47011; 0: any)")
    h.add_argument("--falcon-sdk", default="auto", choices=("auto", "dhd", "nifalcon"), help="falcon: which SDK")
    h.add_argument("--duration", type=float, help="[s] session length; a sim script is stretched to it "
                                                   "(default: the script's or replay's length; 10 s otherwise)")
    h.add_argument("--out", default="out/haptic", help="output folder")
    h.add_argument("--scale", type=float, help="device-to-world workspace scale, world m per device m "
                                               "(default: the script's, 2 for press_slide; else 2)")
    h.add_argument("--clock", default="realtime", choices=("realtime", "lockstep"),
                   help="realtime: bridge process at 1 kHz beside the solver; lockstep: deterministic, one process")
    h.add_argument("--pacing", default="realtime", choices=("realtime", "free"),
                   help="solver pacing in realtime: follow the wall clock, or step as fast as possible")
    h.add_argument("--timeout-ms", type=float, default=20.0, help="watchdog: a force older than this is zero")
    h.add_argument("--max-force", type=float, help="[N] force clamp (default: the scene's pointer.max_force)")
    h.add_argument("--max-force-rate", type=float, default=2000.0, help="[N/s] slew-rate limit of the force")
    h.add_argument("--workspace", type=float, metavar="M",
                   help="[m] half-extent of the device's workspace box (device frame); a pose outside it, or a proxy "
                        "outside twice it, is a safety stop (default: the device's: Falcon and udp 0.06, sim and "
                        "replay 0.15)")
    h.add_argument("--max-speed", type=float, metavar="M/S",
                   help="[m/s] fastest the device can move; a pose jump faster than this is a safety stop "
                        "(default: the device's, 5)")
    h.add_argument("--force", action="store_true", help="run even if the time step exceeds the stable estimate")
    h.add_argument("--no-rt", action="store_true", help="do not ask for SCHED_FIFO or CPU pinning")
    h.add_argument("--compare", dest="compare", action="store_true", default=None,
                   help="also run the untextured twin (default for sim and replay)")
    h.add_argument("--no-compare", dest="compare", action="store_false")
    h.add_argument("--solver", default="warp", choices=("warp", "mock"),
                   help="warp: the simulator; mock: a rigid textured face (a test double, no Warp)")
    h.add_argument("--device", default="cpu", help="Warp device of the solver (default cpu)")
    h.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene key")
    h.add_argument("--quiet", action="store_true")
    add_view_arguments(h)
    h.set_defaults(func=main)
    return h


def _prepare(args):
    """Validate everything before any process starts; returns what the runs need."""
    import math

    from warp_rheo.errors import UserError
    from warp_rheo.scene import SceneError, load_scene

    from .devices import DeviceError, falcon_available, load_replay_csv
    from .safety import SafetyConfig
    from .scripts import BUILTIN_SCRIPTS, PRESS_SLIDE_SCALE, ScriptError, builtin_script, load_script
    from .session import surface_gap

    try:
        scene = load_scene(args.scene, parse_overrides(args.set))
    except (CliError, SceneError) as e:
        raise _Bad(str(e)) from None
    from .cutting import is_blade_scene

    blade = is_blade_scene(scene)
    if not scene.pointer.enabled and not blade:
        raise _Bad(f"{args.scene}: the scene has no haptic pointer (set [pointer] enabled = true, or [haptic] "
                   "tool = \"blade\" to cut with the device)")
    if blade and args.solver == "mock":
        raise _Bad("--solver mock has no blade: haptic cutting ([haptic] tool = \"blade\") needs --solver warp")
    for name in ("duration", "scale", "timeout_ms", "max_force", "max_force_rate", "workspace", "max_speed"):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise _Bad(f"--{name.replace('_', '-')} must be a positive number, got {v!r}")
    if args.udp_port is not None and not 0 <= args.udp_port <= 65535:
        raise _Bad(f"--udp-port must be in 0..65535, got {args.udp_port}")
    try:
        safety = SafetyConfig(max_force=args.max_force or scene.pointer.max_force, max_force_rate=args.max_force_rate,
                              timeout=args.timeout_ms * 1e-3, workspace=args.workspace, max_speed=args.max_speed)
    except ValueError as e:
        raise _Bad(str(e)) from None
    if not args.force:  # the same refusal as `warp-rheo run` (a world that fails pushes the device for nothing)
        from warp_rheo.stability import check_dt

        try:
            check_dt(scene)
        except UserError as e:
            raise _Bad(str(e)) from None
    script = None
    scale = args.scale
    duration = args.duration
    backend = args.device_backend
    if backend == "sim":
        try:
            if args.script in BUILTIN_SCRIPTS or Path(args.script).suffix.lower() != ".toml":
                scale = scale or builtin_script(args.script).workspace_scale or PRESS_SLIDE_SCALE
                script = builtin_script(args.script, approach=max(surface_gap(scene), 0.0) / scale)
            else:
                script = load_script(args.script)
                scale = scale or script.workspace_scale or PRESS_SLIDE_SCALE
        except ScriptError as e:
            raise _Bad(str(e)) from None
        if duration:
            script = script.stretched(duration)
        duration = duration or script.duration
    elif backend == "replay":
        if not args.replay:
            raise _Bad("--device-backend replay needs --replay CSV")
        try:
            times, _, _ = load_replay_csv(args.replay)
        except DeviceError as e:
            raise _Bad(str(e)) from None
        duration = duration or max(times[-1] - times[0], 1e-3)
    elif backend == "falcon":
        ok, msg = falcon_available()
        if not ok:
            raise _Bad(msg)
    duration = duration or 10.0
    scale = scale or PRESS_SLIDE_SCALE
    compare = args.compare if args.compare is not None else backend in ("sim", "replay")
    compare = compare and scene.texture.enabled
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".haptic_write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise _Bad(f"--out: cannot write to {out}: {e.strerror or e}") from None
    if args.solver == "warp":
        try:
            import warp_rheo.sim  # noqa: F401
        except ImportError as e:
            raise _Bad(f"the Warp solver is not available ({e}); try --solver mock") from None
        try:
            get_device(args.device)
        except CliError as e:
            raise _Bad(str(e)) from None
    return scene, script, scale, duration, safety, compare, out


def _spec(args, scene, script, scale):
    from .scripts import BUILTIN_SCRIPTS, builtin_script
    from .session import device_spec, surface_gap

    backend = args.device_backend
    if backend == "sim":
        if args.script in BUILTIN_SCRIPTS:  # the approach depends on the scene (textured or not)
            s = builtin_script(args.script, approach=max(surface_gap(scene), 0.0) / scale)
            script = s.stretched(script.duration) if abs(s.duration - script.duration) > 1e-12 else s
        return device_spec("sim", script=script), script
    if backend == "replay":
        return device_spec("replay", replay=args.replay), None
    if backend == "udp":
        return device_spec("udp", port=47011 if args.udp_port is None else args.udp_port), None
    return device_spec("falcon", sdk=args.falcon_sdk), None


def main(args) -> int:
    """Run ``warp-rheo haptic``; returns the exit code."""
    try:
        prepared = _prepare(args)
        if args.view and args.solver == "mock":
            raise _Bad("--view shows the Warp solver's state: use it with --solver warp")
        view_block = attached_view(args, prepared[0])
        view = view_block.__enter__()
    except (_Bad, CliError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        return _main(args, *prepared, view=view)
    finally:
        view_block.__exit__(None, None, None)


def _main(args, scene, script, scale, duration, safety, compare, out, view=None) -> int:
    import json

    from .bridge import TRACE_COLUMNS, BridgeError
    from .devices import DeviceError
    from .session import make_workspace, run_session, solver_factory, untextured_twin, write_trace_csv

    if args.solver == "mock":
        from .mock import MockSolver

        make_solver = MockSolver
    else:
        make_solver = solver_factory(args.device)
        if view is not None:  # the page sees each solver's state between its steps
            make_solver = (lambda make: lambda sc: view.watch(make(sc)))(make_solver)
    say = (lambda m: None) if args.quiet else (lambda m: print(m, flush=True))

    def on_ready(report):
        dev = report.get("device", {})
        rt = report.get("realtime", {})
        if dev.get("backend") == "udp":
            say(f"udp device listening on 127.0.0.1:{dev.get('port')} (packet format: warp_rheo/haptics/udp.py)")
        say(f"bridge pid {rt.get('pid')}: {rt.get('policy', '?')}, cpu {rt.get('cpu', 'any')}")

    runs = [("textured" if scene.texture.enabled else "run", scene)]
    if compare:
        runs.append(("untextured", untextured_twin(scene)))
    results = {}
    stop = None
    for label, sc in runs:
        spec, used_script = _spec(args, sc, script, scale)
        say(f"{label}: {args.device_backend} device, {duration:g} s, {args.clock} clock, scale {scale:g} ...")
        try:
            res = run_session(sc, spec, duration, clock=args.clock, make_solver=make_solver,
                              workspace=make_workspace(sc, scale), safety=safety, pacing=args.pacing,
                              rt=not args.no_rt, on_event=lambda m: print(f"warning: {m}", file=sys.stderr),
                              on_ready=on_ready)
        except (BridgeError, DeviceError) as e:
            print(f"error: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
        results[label] = (res, used_script)
        if res.summary.get("safety_stop"):  # the session is over: no twin after a safety stop
            stop = {"run": label, **res.summary["safety_stop"]}
            break
    names = {"textured": "haptic_trace.csv", "run": "haptic_trace.csv", "untextured": "haptic_trace_untextured.csv"}
    summary = {"scene": str(args.scene), "device_backend": args.device_backend, "script": args.script
               if args.device_backend == "sim" else None, "workspace_scale": scale, "duration_s": duration,
               "clock": args.clock, "safety_stop": stop, "runs": {}}
    for label, (res, _) in results.items():
        write_trace_csv(out / names[label], res.trace)
        summary["runs"][label] = res.summary
    phases = next((s.phases for _, s in results.values() if s is not None), ())
    from .cutting import is_blade_scene
    from .plot import plot_cut, plot_force

    named = f" '{args.script}'" if args.device_backend == "sim" else ""
    title = f"{scene.name}: {args.device_backend} device{named}, workspace scale {scale:g}, {args.clock} clock"
    if is_blade_scene(scene):
        from .session import SOLVER_COLUMNS

        res = next(iter(results.values()))[0]
        plot_cut(out / "haptic_force.png", res.trace, TRACE_COLUMNS, res.solver, SOLVER_COLUMNS, phases,
                 title=title + ", haptic cutting", max_force=safety.max_force)
    else:
        plot_force(out / "haptic_force.png", {k: (r.trace, TRACE_COLUMNS) for k, (r, _) in results.items()}, phases,
                   title=title, max_force=safety.max_force)
    (out / "haptic_summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    failed = False
    for label, (res, _) in results.items():
        s = res.summary
        p, a = s.get("period_ms", {}), s.get("force_age_ms", {})
        say(f"{label}: {s['ticks']} ticks, {s.get('rate_hz') or 0:.1f} Hz, period p50 {p.get('p50', 0):.3f} "
            f"p99 {p.get('p99', 0):.3f} max {p.get('max', 0):.3f} ms, force age p50 {a.get('p50') or 0:.3f} "
            f"p99 {a.get('p99') or 0:.3f} ms, |F| max {s.get('force_max_n', 0):.2f} N")
        if s.get("stale_force_violations"):
            print(f"error: {label}: {s['stale_force_violations']} ticks sent a force older than the watchdog allows",
                  file=sys.stderr)
            failed = True
    say(f"-> {out / 'haptic_trace.csv'}, {out / 'haptic_force.png'}")
    if stop is not None:
        tick = f", tick {stop['tick']}" if stop.get("tick") is not None else ""
        zero = (f"; the device force was ramped to zero in {stop['force_zero_after_ms']:g} ms and held there"
                if stop.get("force_zero_after_ms") is not None else "; the device force was zeroed")
        print(f"error: safety stop ({stop['reason']}) in the {stop['run']} run at t = {stop['t_s']:.3f} s{tick}: "
              f"{stop['message']}{zero}; the session ended", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_FAILED if failed else 0


def _standalone(argv=None) -> int:
    p = argparse.ArgumentParser(prog="warp-rheo")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(_standalone())
