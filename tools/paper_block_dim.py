"""The paper scene's step on a GPU with other thread-block sizes: a 3,000-thread launch fills 12 blocks of 256
threads (12 of 132 SMs on an H100); smaller blocks spread it over more SMs.

    python tools/paper_block_dim.py --device cuda:0
"""

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from launch_timing import best_seconds, graph_replay  # noqa: E402 (after the path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--path", default="fused")
    args = p.parse_args(argv)
    import warp as wp

    from warp_rheo import load_scene
    from warp_rheo.paper import PAPER_SCENE
    from warp_rheo.sim import Simulator

    wp.config.quiet = True
    for tex in (True, False):
        sim = Simulator(load_scene(PAPER_SCENE, {"texture.enabled": tex}), device=args.device, path=args.path)
        dev = sim.device
        launches = sim.launches()
        for bd in (32, 64, 128, 256):
            for ln in launches:
                ln.block_dim = bd
            best = best_seconds(wp, dev, graph_replay(launches, dev, 200), 5) / 200
            print(f"{dev.name} texture={tex} path={sim.path} block_dim={bd}: {1e6 * best:.2f} us/step "
                  f"({1 / best:,.0f} steps/s)", flush=True)


if __name__ == "__main__":
    main()
