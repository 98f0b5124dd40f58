"""Where the lattice path's GPU time goes: its kernels with element classes switched off, other block sizes,
and the point update split into a bare gather and a bare integration.

    python tools/lattice_diag.py --device cuda:0 --n 129 --out diag.json

Every variant runs on a copy of the same start state (the failure flags are cleared between variants), timed
with CUDA events over --reps launches. A diagnostic, not a benchmark of the step (tools/bench_lattice.py).
"""

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--n", type=int, default=129)
    p.add_argument("--segment", type=int, default=None)
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--quick", action="store_true", help="the step's own kernels and one register cap only")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import numpy as np
    import warp as wp
    from bench_lattice import lattice_scene
    from launch_timing import launch_times_ms
    from warp_rheo.kernels.common import types
    from warp_rheo.kernels.integrate import point_kernel
    from warp_rheo.kernels.lattice import lattice_forces_kernel, lattice_gather_func
    from warp_rheo.kernels.roles import roles

    from warp_rheo.launch import bind
    from warp_rheo.sim import Simulator

    wp.config.quiet = True
    sim = Simulator(lattice_scene(args.n), device=args.device, path="lattice", lattice_segment=args.segment)
    dev, m, s, f = sim.device, sim.model, sim.state, sim.model.features
    launches = sim.launches()
    sim.step(2)
    saved = {k: getattr(s, k).numpy().copy() for k in ("particle_q", "particle_qd", "edge_voigt_fraction", "fail_step")}

    def restore():
        for k, v in saved.items():
            getattr(s, k).assign(v)

    def timed(fn, reps=args.reps):
        restore()
        t = launch_times_ms(wp, dev, fn, reps)
        ok = bool((s.fail_step.numpy() == saved["fail_step"]).all())
        return {"ms_min": float(np.min(t)), "ms_median": float(np.median(t)), "state_ok": ok}

    res = {}
    lat = launches[0]
    for bd in (256,) if args.quick else (64, 128, 256):
        res[f"lattice_forces block {bd}"] = timed(
            lambda bd=bd: wp.launch(lat.kernel, dim=lat.dim, inputs=lat.inputs, device=dev, block_dim=bd))
    variants = (("edges only", (True, False)), ("tets only", (False, True)),
                ("nothing (loads and slots)", (False, False)))
    for regs in (128,) if args.quick else (64, 96, 128, 168):
        k = lattice_forces_kernel(f, watchdog=sim.watchdog, serial=sim.serial, max_registers=regs)
        for bd in (128,) if args.quick else (64, 128):
            res[f"lattice_forces at most {regs} registers, block {bd}"] = timed(
                lambda k=k, bd=bd: wp.launch(k, dim=lat.dim, inputs=lat.inputs, device=dev, block_dim=bd))
    for label, flags in () if args.quick else variants:
        edges_on, volume_on = flags
        k = lattice_forces_kernel(f.but(edges=edges_on, volume=volume_on), watchdog=sim.watchdog, serial=sim.serial)
        res[f"lattice_forces {label}"] = timed(lambda k=k: wp.launch(k, dim=lat.dim, inputs=lat.inputs, device=dev))
    for ln in launches[1:]:  # step_forces (where the scene needs it), the update (one launch or two)
        name = ln.name if ln.name.startswith("update_step") else ln.name.split("[")[0]
        res[name] = timed(lambda ln=ln: ln(dev))

    _, vec3 = types(f.scalar)
    gather = lattice_gather_func(f.scalar)
    Grid = roles(f.scalar).Grid

    @wp.kernel(enable_backward=False)
    def gather_only(grid: Grid, out: wp.array2d(dtype=vec3)):
        k = wp.tid()
        out[0, k] = out[0, k] + gather(0, k, grid)

    grid = sim.step_path.grid
    res["bare gather (4 slots + seam, into f)"] = timed(lambda: wp.launch(
        gather_only, dim=m.lattice.point_count, inputs=[grid, s.particle_f], device=dev))
    pk = point_kernel(f, watchdog=sim.watchdog)
    env = sim.environment()
    res["bare point integration"] = timed(lambda: wp.launch(
        pk, dim=(m.worlds, m.lattice.point_count), inputs=bind(pk, env), device=dev))
    a = wp.zeros(1 << 28, dtype=wp.float32, device=dev)
    b = wp.zeros_like(a)
    res["copy 1 GiB (2 GiB moved)"] = timed(lambda: wp.copy(b, a), reps=5)
    w = max(len(k) for k in res)
    print(f"{dev} ({dev.name}) n={args.n} segment={sim.lattice_segment}")
    for k, v in res.items():
        print(f"  {k:<{w}} {v['ms_min']:8.4f} ms (median {v['ms_median']:.4f}){'' if v['state_ok'] else '  FAILED'}")
    if args.out:
        Path(args.out).write_text(json.dumps({"device": str(dev), "device_name": dev.name, "n": args.n,
                                              "segment": sim.lattice_segment, "results": res}, indent=2))


if __name__ == "__main__":
    main()
