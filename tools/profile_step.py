"""Per-kernel time of one step of a cubic lattice (or the paper scene), on the CPU or a GPU.

    python tools/profile_step.py --device cuda:0 --n 129 --path lattice
    python tools/profile_step.py --device cpu --paper
    python tools/profile_step.py --device cpu --paper --path fused --warm-steps 600 --parts \
        --out tools/results/profile_paper_cpu_parts.json

Two figures per launch: the time of that launch alone replayed from a graph of 200 copies (what it costs
inside the step's graph, launch gaps included), and on a GPU the kernel's own execution time from CUDA
activity timing over --steps direct steps. ``--parts`` (fused path) adds the step_forces launch cut to its edges,
its triangles, its tets, its contacts and to nothing: where a small scene's step goes.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from launch_timing import best_seconds, graph_replay  # noqa: E402 (after the path)


def graph_node_seconds(wp, ln, device, copies=200, reps=7, reset=None) -> float:
    """Seconds per launch of ``ln`` replayed from a graph holding ``copies`` of it (best of ``reps``), ``reset()``
    (untimed) before each replay."""
    return best_seconds(wp, device, graph_replay([ln], device, copies), reps, reset) / copies


def state_arrays(sim) -> dict:
    """Every array of the Simulator's State by name, copied (the points, the Voigt fractions, the watchdog, the
    contacts' per-step minima and flags ...): ``getattr(sim.state, k).assign(v)`` puts a launch's input back."""
    import warp as wp

    # a copy: on the CPU ``numpy()`` is a view of the array itself
    return {k: v.numpy().copy() for k in dir(sim.state) if not k.startswith("_")
            and isinstance(v := getattr(sim.state, k), wp.array)}


def part_launches(sim, launches) -> dict:
    """The fused path's ``step_forces`` launch cut to one part each: its edges, its triangles, its tets, its contacts,
    and none (the launch and the step snapshot alone), on the same state and arguments."""
    forces = [ln for ln in launches if ln.name.startswith("step_forces")]
    if sim.path != "fused" or len(forces) != 1:
        raise SystemExit("--parts: the fused path's one step_forces launch only (--path fused)")
    ln, path = forces[0], sim.step_path
    env = {a.label: v for a, v in zip(ln.kernel.adj.args, ln.inputs)}
    E, T, V = path.element_counts()
    out = {}
    for name, counts, contacts in (("edges", (E, 0, 0), False), ("triangles", (0, T, 0), False),
                                   ("tets", (0, 0, V), False), ("contacts", (0, 0, 0), True),
                                   ("none", (0, 0, 0), False)):
        out[name] = path.forces_launch(env, counts, not contacts, contacts)
        out[name].name = f"step_forces[{name}]"
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--n", type=int, default=129, help="points per side of the benchmark cube")
    p.add_argument("--paper", action="store_true", help="the paper scene instead of the cube")
    p.add_argument("--path", default="auto")
    p.add_argument("--segment", type=int, default=None, help="lattice path: cells a thread walks along z")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--warm-steps", type=int, default=0,
                   help="steps run before timing (the paper scene: 600 puts the sphere on the object)")
    p.add_argument("--parts", action="store_true",
                   help="fused path: also the step_forces launch cut to each element kind, the contacts alone and "
                        "an empty one (where its time goes)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import warp as wp
    from bench_lattice import lattice_scene

    from warp_rheo.sim import Simulator

    wp.config.log_level = wp.LOG_WARNING
    if args.paper:
        from warp_rheo import load_scene
        from warp_rheo.paper import PAPER_SCENE

        scene, label = load_scene(PAPER_SCENE), "paper scene"
    else:
        scene, label = lattice_scene(args.n), f"n={args.n}"
    sim = Simulator(scene, device=args.device, path=args.path, lattice_segment=args.segment)
    device = sim.device
    if args.warm_steps:
        sim.step(args.warm_steps)
    launches = sim.launches()
    for _ in range(3):
        for ln in launches:
            ln(device)
    wp.synchronize_device(device)
    kernel_ms = defaultdict(float)
    if device.is_cuda:
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        for _ in range(args.steps):
            for ln in launches:
                ln(device)
        wp.synchronize_device(device)
        # one kernel record per launch, in launch order: record i is launch i mod len(launches) (two launches
        # may run kernels of one name, e.g. the split step_forces)
        for i, r in enumerate(wp.timing_end()):
            kernel_ms[i % len(launches)] += r.elapsed / args.steps
    step = sim._step_fn(None, 50)  # the step as runs replay it: a graph of 50 steps
    step()
    wp.synchronize_device(device)
    step_ms = 1e3 * best_seconds(wp, device, step, 7) / 50
    # a launch replayed alone many times over runs its state away (Voigt fractions advanced on fixed positions,
    # points pushed by fixed forces) into a watchdog failure, after which every thread returns at once: every
    # replay starts from the same state
    saved = state_arrays(sim)

    def reset():
        for k, v in saved.items():
            getattr(sim.state, k).assign(v)

    node_ms = {ln.name: 1e3 * graph_node_seconds(wp, ln, device, reset=reset) for ln in launches}
    parts_ms = {}
    if args.parts:
        parts_ms = {name: 1e3 * graph_node_seconds(wp, ln, device, reset=reset)
                    for name, ln in part_launches(sim, launches).items()}
    print(f"{device} ({device.name}) {label} path={sim.path}: {step_ms:.4f} ms per step (50-step graph)")
    print(f"  {'graph node ms':>13} {'kernel ms':>10}  launch")
    for i, ln in enumerate(launches):
        k = kernel_ms[i] if kernel_ms else None
        ks = f"{k:10.4f}" if k is not None else f"{'-':>10}"
        print(f"  {node_ms[ln.name]:13.4f} {ks}  {ln.name}")
    if parts_ms:
        print("  step_forces cut to one part (graph node ms; 'none' is the launch alone):")
        for name, ms in parts_ms.items():
            print(f"  {ms:13.4f} {'':>10}  {name}")
    if args.out:
        doc = {"device": str(device), "device_name": device.name, "scene": label, "path": sim.path,
               "lattice_segment": sim.lattice_segment, "warm_steps": args.warm_steps, "step_ms": step_ms,
               "graph_node_ms": node_ms, "parts_graph_node_ms": parts_ms,
               "cuda_kernel_ms": {launches[i].name: v for i, v in kernel_ms.items()}}
        Path(args.out).write_text(json.dumps(doc, indent=2))

if __name__ == "__main__":
    main()
