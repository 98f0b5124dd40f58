"""The paper scene's step on a GPU with other thread-block sizes: a 3,000-thread launch fills 12 blocks of 256
threads (12 of 132 SMs on an H100); smaller blocks spread it over more SMs.

    python tools/paper_block_dim.py --device cuda:0
"""

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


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
            for ln in launches:  # loads the block size's module variants: the capture loads no other
                wp.launch(ln.kernel, dim=ln.dim, inputs=ln.inputs, device=dev, block_dim=bd)
            with wp.ScopedCapture(device=dev, force_module_load=False) as cap:
                for _ in range(200):
                    for ln in launches:
                        wp.launch(ln.kernel, dim=ln.dim, inputs=ln.inputs, device=dev, block_dim=bd)
            wp.capture_launch(cap.graph)
            wp.synchronize_device(dev)
            best = float("inf")
            for _ in range(5):
                t0 = time.perf_counter()
                wp.capture_launch(cap.graph)
                wp.synchronize_device(dev)
                best = min(best, (time.perf_counter() - t0) / 200)
            print(f"{dev.name} texture={tex} path={sim.path} block_dim={bd}: {1e6 * best:.2f} us/step "
                  f"({1 / best:,.0f} steps/s)", flush=True)


if __name__ == "__main__":
    main()
