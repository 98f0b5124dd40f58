"""The haptic press_slide over the dimple (scenes/haptic_poke.toml) under both textured-contact rules.

    python tools/haptic_crease.py [--out tools/results/haptic_crease.json] [--plot docs/haptic_crease.png]

The 0.1 m proxy pressed 0.1 m into the dimple of the paper_slope texture and slid 0.2 m across it (lockstep, the
Warp solver on the CPU). Under MODEL.md's face-region rule the proxy meets a crease of the height-mapped surface
where no textured face contact holds it (docs/contact.md): the raw coupling force drops and spikes. The "nearest"
rule (docs/model.md §5.7) keeps exactly one textured contact there. Prints the largest change of the raw coupling
force per 1 ms tick while pressed, and writes the traces' summary as JSON and the raw force over time as a plot.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def press_slide_trace(rule: str, damping: str = "hunt_crossley", device: str = "cpu"):
    """(t [s], raw coupling force magnitude [N], phases) of the press_slide session under ``rule``."""
    from warp_rheo.haptics.bridge import TRACE_COLUMNS
    from warp_rheo.haptics.scripts import builtin_script
    from warp_rheo.haptics.session import device_spec, make_workspace, run_session, solver_factory, surface_gap
    from warp_rheo.scene import load_scene

    c = TRACE_COLUMNS.index
    scene = load_scene(ROOT / "scenes" / "haptic_poke.toml",
                       {"contact.textured_contact": rule, "contact.damping_model": damping})
    script = builtin_script("press_slide", approach=surface_gap(scene) / 2.0)
    res = run_session(scene, device_spec("sim", script=script), script.duration, clock="lockstep",
                      make_solver=solver_factory(device), warmup=False, workspace=make_workspace(scene, 2.0))
    tr = res.trace
    raw = np.linalg.norm(tr[:, [c("raw_fx"), c("raw_fy"), c("raw_fz")]], axis=1)
    return tr[:, c("t")], raw, {p[0]: p[1] for p in reversed(script.phases)}  # the first of a repeated name


def pressed(t, phases):
    """The ticks while the proxy is pressed in: holding and sliding."""
    return (t > phases["hold"]) & (t < phases["release"] - 0.2)


def pressed_jump(t, raw, phases) -> float:
    """Largest change of the raw force from one tick to the next while pressed."""
    m = pressed(t, phases)
    return float(np.abs(np.diff(raw))[m[1:]].max())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="tools/results/haptic_crease.json")
    p.add_argument("--plot", default="docs/haptic_crease.png")
    args = p.parse_args(argv)
    runs = {rule: press_slide_trace(rule) for rule in ("face_region", "nearest")}
    rows = {rule: {"max_force_jump_per_tick_N": pressed_jump(*r),
                   "min_force_pressed_N": float(r[1][pressed(r[0], r[2])].min()), "raw_force_max_N": float(r[1].max())}
            for rule, r in runs.items()}
    print(f"{'textured_contact':>16} {'max |dF| per 1 ms tick [N]':>28} {'min force pressed [N]':>22}")
    for rule, row in rows.items():
        print(f"{rule:>16} {row['max_force_jump_per_tick_N']:28.2f} {row['min_force_pressed_N']:22.2f}")
    Path(args.out).write_text(json.dumps({"scene": "scenes/haptic_poke.toml", "script": "press_slide",
                                          "damping_model": "hunt_crossley", "results": rows}, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=100)
    for rule, (t, raw, _) in runs.items():
        ax.plot(t, raw, lw=0.9, label=f'textured_contact = "{rule}"')
    phases = runs["nearest"][2]
    for name in ("press", "slide", "release"):
        ax.axvline(phases[name], color="grey", lw=0.6, ls=":")
        ax.text(phases[name], ax.get_ylim()[1] * 0.95, name, fontsize=7, color="grey")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("raw coupling force [N]")
    ax.set_title("press_slide over the dimple, 0.1 m proxy (before the device's 9 N clamp)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.plot)
    print(f"wrote {args.out} and {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
