"""Registers per thread of the step's CUDA kernels, compiled ahead of time for an architecture (no GPU needed).

    python tools/kernel_registers.py --n 33 --arch 90 [--path lattice] [--max-registers 128]
    python tools/kernel_registers.py --scene paper --path persistent [--lanes 256 --worlds-per-block 1]
    python tools/kernel_registers.py --n 129 --arch 90 --path tile [--tile 16,8,16]

Builds the lattice scene of tools/bench_lattice.py on the CPU, compiles each of its step's kernels for the CUDA
architecture with Warp's NVRTC (``wp.compile_aot_module``) and reads every kernel's register count out of the
cubin's ``.nv.info`` section (attribute EIATTR_REGCOUNT). Occupancy on an SM of 64 K registers is
``65536 // (regs * 32)`` warps at most; the frame bytes are the thread's local memory (spills, once capped).
A compile-time check of a kernel change, before any GPU time is spent.

``--scene paper``: the paper scene (textured; ``--untextured``) instead of the lattice scene. ``--path persistent``:
the persistent kernel (warp_rheo/persistent.py) with the GPU layout (``--lanes``, default the path's
``GPU_LANES``, and ``--worlds-per-block``), built with that block's launch bounds (``--max-registers``: a cap
instead); its row gives the blocks an SM keeps resident by registers, ``65536 // (regs * block_dim)``.
``--path tile``: the tile path (warp_rheo/tile_path.py) with its GPU layout (``--tile``, default the path's
``GPU_TILE``); its rows give the static shared memory a block takes (the ``.nv.shared.*`` section of the kernel:
the kernel's own buffer and 1 KiB of Warp's tile runtime) and the blocks an SM keeps resident by
registers and by shared memory (228 KiB an SM on sm_90, 1 KiB of it reserved per block).
"""

import argparse
import json
import struct
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

EIATTR_FRAME_SIZE = 0x11  # bytes of local memory per thread: the spills (and any local arrays)
EIATTR_REGCOUNT = 0x2F


def cubin_registers(path: Path) -> list[tuple[int, int]]:
    """(registers, frame bytes) of the kernels of a cubin (ELF64), in section order."""
    b = path.read_bytes()
    (shoff,) = struct.unpack_from("<Q", b, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", b, 0x3A)
    secs = [struct.unpack_from("<IIQQQQIIQQ", b, shoff + i * shentsize) for i in range(shnum)]
    stroff = secs[shstrndx][4]
    regs, frames = {}, {}  # by the kernel's symbol index
    for name_off, _, _, _, off, size, *_ in secs:
        name = b[stroff + name_off:b.index(b"\0", stroff + name_off)]
        if name != b".nv.info":
            continue
        p = off
        while p < off + size:
            fmt, attr = b[p], b[p + 1]
            if fmt == 0x04:  # EIFMT_SVAL: u16 size, payload
                (sz,) = struct.unpack_from("<H", b, p + 2)
                payload, p = b[p + 4:p + 4 + sz], p + 4 + sz
            elif fmt == 0x03:  # EIFMT_HVAL
                payload, p = b[p + 2:p + 4], p + 4
            else:
                payload, p = b"", p + 2
            if attr in (EIATTR_REGCOUNT, EIATTR_FRAME_SIZE):
                sym, value = struct.unpack_from("<II", payload)
                (regs if attr == EIATTR_REGCOUNT else frames)[sym] = value
    return [(r, frames.get(sym, 0)) for sym, r in regs.items()]


def cubin_shared_bytes(path: Path) -> int:
    """The largest static shared memory of a kernel of a cubin: the size of its ``.nv.shared.<kernel>`` section."""
    b = path.read_bytes()
    (shoff,) = struct.unpack_from("<Q", b, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", b, 0x3A)
    secs = [struct.unpack_from("<IIQQQQIIQQ", b, shoff + i * shentsize) for i in range(shnum)]
    stroff = secs[shstrndx][4]
    out = 0
    for name_off, _, _, _, _, size, *_ in secs:
        if b[stroff + name_off:b.index(b"\0", stroff + name_off)].startswith(b".nv.shared."):
            out = max(out, size)
    return out


SM90_SHARED = 228 * 1024  # shared memory of an sm_90 SM, bytes (1 KiB of it reserved per resident block)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=33, help="points per side of the lattice scene")
    p.add_argument("--path", default="lattice", choices=("lattice", "fused", "scatter", "persistent", "tile"))
    p.add_argument("--scene", default="lattice", choices=("lattice", "paper"))
    p.add_argument("--untextured", action="store_true", help="the paper scene without its texture")
    p.add_argument("--lanes", type=int, default=None, help="persistent path: threads a world")
    p.add_argument("--worlds-per-block", type=int, default=1, help="persistent path: worlds a block")
    p.add_argument("--shared-forces", action="store_true", help="persistent path: accumulators in shared memory")
    p.add_argument("--tile", default=None, help="tile path: tile_x,tile_y,segment (default the path's GPU_TILE)")
    p.add_argument("--arch", type=int, default=90)
    p.add_argument("--max-registers", type=int, default=None, help="cap the cell kernel (Simulator attribute)")
    p.add_argument("--fast-math", action="store_true", help="the cell kernel with CUDA's fast math")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import warp as wp
    from bench_lattice import lattice_scene

    from warp_rheo.sim import Simulator

    wp.config.quiet = True
    Simulator.LATTICE_MAX_REGISTERS = args.max_registers
    Simulator.LATTICE_FAST_MATH = args.fast_math
    # a CUDA-sized launch list from a CPU simulator: the CUDA variant (serial=False) of each kernel
    if args.scene == "paper":
        from warp_rheo import load_scene
        from warp_rheo.paper import PAPER_SCENE

        scene = load_scene(PAPER_SCENE, {"texture.enabled": not args.untextured})
        where = "paper scene" + (" (untextured)" if args.untextured else " (textured)")
    else:
        scene, where = lattice_scene(args.n), f"{args.n}^3 lattice scene"
    sim = Simulator(scene, device="cpu", path=args.path)
    sim.serial = False  # the step path's parallel (GPU) variants
    block_dim = None
    if args.path == "persistent":  # the GPU layout, not the CPU's one lane a world
        sp = sim.step_path
        sp.lanes, sp.worlds_per_block = args.lanes or sp.GPU_LANES, args.worlds_per_block
        sp.max_registers = args.max_registers
        sp.shared_forces = args.shared_forces
        block_dim = sp.lanes * sp.worlds_per_block
    if args.path == "tile":  # the GPU layout, not the CPU's
        sp = sim.step_path
        sp.tile = tuple(int(v) for v in args.tile.split(",")) if args.tile else sp.GPU_TILE
        sp.MAX_REGISTERS = args.max_registers
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, ln in enumerate(sim.launches()):
            d = Path(tmp) / str(i)
            opts = ln.kernel.module.options
            before = opts.get("block_dim")
            if getattr(ln, "fixed_block", False):  # built for its block (Warp's WP_TILE_BLOCK_DIM, as it launches)
                opts["block_dim"] = ln.block_dim
            try:
                wp.compile_aot_module(ln.kernel.module, arch=args.arch, module_dir=str(d))
            finally:
                opts["block_dim"] = before
            regs = [r for c in sorted(d.glob("*.cubin")) for r in cubin_registers(c)]
            r, frame = max(regs) if regs else (None, None)
            rows.append({"kernel": ln.name, "registers": r, "frame_bytes": frame,
                         "warps_per_sm": 65536 // (r * 32) if r else None})
            shared = max((cubin_shared_bytes(c) for c in sorted(d.glob("*.cubin"))), default=0)
            rows[-1]["shared_bytes"] = shared
            bd = block_dim or (ln.block_dim if getattr(ln, "fixed_block", False) else None)
            if bd and r:
                rows[-1].update(block_dim=bd, blocks_per_sm=65536 // (r * bd))
                if shared:
                    rows[-1]["blocks_per_sm_by_shared"] = SM90_SHARED // (shared + 1024)
    print(f"sm_{args.arch}, {args.path} path, {where}")
    print(f"{'registers':>9} {'spill B':>8} {'warps/SM':>9} {'shared B':>8}  kernel")
    for r in rows:
        blocks = f"  ({r['blocks_per_sm']} blocks of {r['block_dim']} a SM)" if "block_dim" in r else ""
        if "blocks_per_sm_by_shared" in r:
            blocks = blocks[:-1] + f"; {r['blocks_per_sm_by_shared']} by shared memory)"
        print(f"{r['registers']!s:>9} {r['frame_bytes']!s:>8} {r['warps_per_sm']!s:>9} {r['shared_bytes']!s:>8}  "
              f"{r['kernel']}{blocks}")
    if args.out:
        Path(args.out).write_text(json.dumps({"arch": args.arch, "path": args.path, "scene": where, "n": args.n,
                                              "kernels": rows}, indent=1))


if __name__ == "__main__":
    main()
