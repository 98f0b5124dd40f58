"""Write the test texture `paper_slope` of MODEL.md section 8 as two PNGs.

    python textures/make_paper_slope.py [--out-dir DIR]

Writes `paper_slope_height.png` (8-bit grey) and `paper_slope_normal.png` (8-bit RGB) into DIR
(default: this folder). The output is deterministic: rerunning it reproduces the committed files.
"""

from __future__ import annotations

import argparse
import os
import sys

try:
    from warp_rheo.textures import paper_slope, save_png
except ImportError:  # a plain checkout, not installed: use the repository this script sits in
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from warp_rheo.textures import paper_slope, save_png

HEIGHT_NAME = "paper_slope_height.png"
NORMAL_NAME = "paper_slope_normal.png"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", default=os.path.dirname(os.path.abspath(__file__)), help="output folder")
    parser.add_argument("--size", type=int, default=256, help="texels per side (MODEL.md: 256)")
    parser.add_argument("--h-max", type=float, default=0.3, help="[m] height scale (MODEL.md: 0.3)")
    parser.add_argument("--face-size", type=float, default=3.0, help="[m] rest size of the face (MODEL.md: 3.0)")
    args = parser.parse_args(argv)

    height, normal = paper_slope(size=args.size, h_max=args.h_max, face_size=args.face_size)
    os.makedirs(args.out_dir, exist_ok=True)
    for name, img in ((HEIGHT_NAME, height), (NORMAL_NAME, normal)):
        path = os.path.join(args.out_dir, name)
        save_png(path, img)
        print(f"wrote {path}  shape {img.shape}  min {img.min()}  max {img.max()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
