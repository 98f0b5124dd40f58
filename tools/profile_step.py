"""Per-kernel GPU time of one step of a cubic lattice (CUDA activity timing).

    python tools/profile_step.py --device cuda:0 --n 129 --path lattice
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


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--n", type=int, default=129)
    p.add_argument("--path", default="auto")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import warp as wp
    from bench_lattice import lattice_scene

    from warp_rheo.sim import Simulator

    wp.config.log_level = wp.LOG_WARNING
    sim = Simulator(lattice_scene(args.n), device=args.device, path=args.path)
    launches = sim.launches()
    for _ in range(3):
        for ln in launches:
            ln(sim.device)
    wp.synchronize_device(sim.device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    for _ in range(args.steps):
        for ln in launches:
            ln(sim.device)
    wp.synchronize_device(sim.device)
    results = wp.timing_end()
    per = defaultdict(float)
    for r in results:
        per[r.name] += r.elapsed / args.steps
    total = sum(per.values())
    print(f"{sim.device} n={args.n} path={sim.path}: {total:.3f} ms per step in kernels")
    for name, ms in sorted(per.items(), key=lambda kv: -kv[1]):
        print(f"  {ms:8.3f} ms  {name}")
    if args.out:
        Path(args.out).write_text(json.dumps({"n": args.n, "path": sim.path, "ms": per}, indent=2))


if __name__ == "__main__":
    main()
