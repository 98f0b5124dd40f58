"""How fast a GPU streams the point update, by state layout: the bandwidth behind the step's floor.

    python tools/bench_point_layout.py --device cuda:0 --points 2146689 --out layout.json

The point update reads x, v, f and 1/m and writes x, v and a cleared f: per float32 point 3 vec3 read,
3 written and one scalar read, 76 B. Variants: the project's point kernel (watchdog on and
off), a minimal kernel on vec3 arrays launched 2-D and 1-D, the same on flat float arrays (one thread per
component) and on vec4 arrays (16 B aligned), against a device copy of the same bytes.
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
    p.add_argument("--points", type=int, default=2146689)
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import numpy as np
    import warp as wp
    from launch_timing import launch_times_ms
    from warp_rheo.kernels.integrate import point_kernel

    wp.config.quiet = True
    dev = wp.get_device(args.device)
    n = args.points

    @wp.kernel(enable_backward=False)
    def vec3_2d(q: wp.array2d(dtype=wp.vec3), qd: wp.array2d(dtype=wp.vec3), f: wp.array2d(dtype=wp.vec3),
                im: wp.array2d(dtype=float), dt: float):
        w, i = wp.tid()
        v = qd[w, i] + dt * f[w, i] * im[0, i]
        qd[w, i] = v
        q[w, i] = q[w, i] + dt * v
        f[w, i] = wp.vec3(0.0)

    @wp.kernel(enable_backward=False)
    def vec3_1d(q: wp.array2d(dtype=wp.vec3), qd: wp.array2d(dtype=wp.vec3), f: wp.array2d(dtype=wp.vec3),
                im: wp.array2d(dtype=float), dt: float):
        i = wp.tid()
        v = qd[0, i] + dt * f[0, i] * im[0, i]
        qd[0, i] = v
        q[0, i] = q[0, i] + dt * v
        f[0, i] = wp.vec3(0.0)

    @wp.kernel(enable_backward=False)
    def flat(q: wp.array(dtype=float), qd: wp.array(dtype=float), f: wp.array(dtype=float),
             im: wp.array(dtype=float), dt: float):
        k = wp.tid()
        v = qd[k] + dt * f[k] * im[k / 3]
        qd[k] = v
        q[k] = q[k] + dt * v
        f[k] = 0.0

    @wp.kernel(enable_backward=False)
    def vec4_1d(q: wp.array(dtype=wp.vec4), qd: wp.array(dtype=wp.vec4), f: wp.array(dtype=wp.vec4),
                im: wp.array(dtype=float), dt: float):
        i = wp.tid()
        v = qd[i] + dt * f[i] * im[i]
        qd[i] = v
        q[i] = q[i] + dt * v
        f[i] = wp.vec4(0.0)

    def minimal_plus(params: bool, floor: bool, failcheck: bool, watch: bool):
        """The minimal vec3 update with the project kernel's extras added one at a time (a bisection)."""

        @wp.kernel(enable_backward=False, module="unique")
        def k(q: wp.array2d(dtype=wp.vec3), qd: wp.array2d(dtype=wp.vec3), f: wp.array2d(dtype=wp.vec3),
              im: wp.array2d(dtype=float), world_params: wp.array2d(dtype=float), fail_step: wp.array(dtype=wp.int32),
              dt: float, limit: float):
            w, i = wp.tid()
            if wp.static(failcheck):
                if fail_step[w] != 2147483647:
                    return
            x = q[w, i]
            v = qd[w, i]
            ff = f[w, i]
            g = wp.vec3(0.0)
            if wp.static(params):
                g = wp.vec3(world_params[0, 5], world_params[0, 6], world_params[0, 7])
            if wp.static(floor):
                depth = world_params[0, 1] - x[1]
                if depth > 0.0:
                    ff = ff + wp.vec3(0.0, wp.max(world_params[0, 2] * depth - world_params[0, 3] * v[1], 0.0), 0.0)
            v = v + dt * (ff * im[0, i] + g)
            qd[w, i] = v
            x = x + dt * v
            q[w, i] = x
            f[w, i] = wp.vec3(0.0)
            if wp.static(watch):
                if not (wp.dot(x, x) <= limit * limit) or not (wp.dot(v, v) <= limit * limit):
                    wp.atomic_min(fail_step, w, 0)

        return k

    def arr(shape, dtype):
        return wp.zeros(shape, dtype=dtype, device=dev)

    q, qd, fo = (arr((1, n), wp.vec3) for _ in range(3))
    im = wp.array(np.ones((1, n), dtype=np.float32), device=dev)
    fq, fqd, ff = (arr(3 * n, float) for _ in range(3))
    q4, qd4, f4 = (arr(n, wp.vec4) for _ in range(3))
    im1 = wp.array(np.ones(n, dtype=np.float32), device=dev)
    params = wp.zeros((1, 64), dtype=float, device=dev)
    fail = wp.full(1, 2**31 - 1, dtype=wp.int32, device=dev)
    kind = wp.zeros(1, dtype=wp.int32, device=dev)
    step = wp.zeros(1, dtype=wp.int32, device=dev)
    big = arr(3 * n * 7, float)  # the bytes of the update, for the copy
    big2 = arr(3 * n * 7, float)

    def timed(fn):
        return float(np.min(launch_times_ms(wp, dev, fn, args.reps)))

    moved = {"vec3": 6 * 12 * n + 4 * n, "vec4": 6 * 16 * n + 4 * n}
    res = {}
    from warp_rheo.kernels.features import Features
    from warp_rheo.kernels.roles import fill, roles

    R = roles(wp.float32)
    none2 = wp.zeros((1, 1), dtype=float, device=dev)
    role_args = [
        fill(R.Rest, edge_rest_voigt_length=none2, tri_rest_area=none2, tri_rest_grad=none2, tet_rest_volume=none2,
             tet_rest_grad=none2, particle_inv_mass=im),
        fill(R.Params, world=wp.zeros(1, dtype=R.WorldParams, device=dev),
             sphere=wp.zeros(1, dtype=R.SphereParams, device=dev)),
        fill(R.ObjectState, particle_q=q, particle_qd=qd, particle_f=fo, edge_voigt_fraction=none2),
        fill(R.Watchdog, world_step=step, step_now=step, fail_step=fail, fail_kind=kind, force_limit=1e12,
             position_limit=1e6, velocity_limit=1e4),
        1e-3]
    for wd in (True, False):
        k = point_kernel(Features(wp.float32), watchdog=wd)
        res[f"project point kernel, watchdog {'on' if wd else 'off'}"] = (timed(lambda k=k: wp.launch(
            k, dim=(1, n), inputs=role_args, device=dev)), moved["vec3"])
    for flags in ((True, False, False, False), (True, True, False, False), (True, True, True, False),
                  (True, True, True, True)):
        label = "+".join(name for name, on in zip(("params", "floor", "failcheck", "watch"), flags) if on)
        k = minimal_plus(*flags)
        res[f"minimal vec3 2-D +{label}"] = (timed(lambda k=k: wp.launch(
            k, dim=(1, n), inputs=[q, qd, fo, im, params, fail, 1e-3, 1e4], device=dev)), moved["vec3"])
    res["minimal vec3, 2-D launch"] = (timed(lambda: wp.launch(vec3_2d, dim=(1, n), inputs=[q, qd, fo, im, 1e-3],
                                                               device=dev)), moved["vec3"])
    res["minimal vec3, 1-D launch"] = (timed(lambda: wp.launch(vec3_1d, dim=n, inputs=[q, qd, fo, im, 1e-3],
                                                               device=dev)), moved["vec3"])
    res["flat float, a thread per component"] = (timed(lambda: wp.launch(flat, dim=3 * n,
                                                                         inputs=[fq, fqd, ff, im1, 1e-3],
                                                                         device=dev)), moved["vec3"])
    res["minimal vec4 (16 B aligned)"] = (timed(lambda: wp.launch(vec4_1d, dim=n, inputs=[q4, qd4, f4, im1, 1e-3],
                                                                  device=dev)), moved["vec4"])
    res["device copy of the vec3 bytes"] = (timed(lambda: wp.copy(big2, big)), 2 * big.capacity)
    print(f"{dev} ({dev.name}), {n} points")
    out = {}
    for k, (ms, b) in res.items():
        out[k] = {"ms": ms, "bytes": b, "GB_per_s": b / ms / 1e6}
        print(f"  {k:<40} {ms:8.4f} ms {b / ms / 1e6:8.0f} GB/s")
    if args.out:
        Path(args.out).write_text(json.dumps({"device": str(dev), "device_name": dev.name, "points": n,
                                              "results": out}, indent=2))


if __name__ == "__main__":
    main()
