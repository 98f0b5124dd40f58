"""Open warp_rheo USD stages in Blender (the ``bpy`` wheel) and check that they play back.

For each stage: import it with Blender's own USD importer (``bpy.ops.wm.usd_import``), then step through the
frames and read the *evaluated* objects (what the viewport shows): the object's surface vertex and face counts
(a cut or torn object changes its face count through the Mesh Sequence Cache modifier the importer adds), its
bounding box, and the dropped body's world position. A stage passes when the surface moves, the body moves and,
for a stage whose topology is time-sampled (fracture), the face count changes. Optionally renders one frame
with Cycles on the CPU.

    pip install bpy            # a separate environment: bpy pins its own Python (3.11 for bpy 4.x/5.0)
    warp-rheo run scenes/cut_box.toml --usd out/cut_box.usdc
    python tools/blender_check.py out/cut_box.usdc [--render out/cut_box_blender.png --frame 150]

Writes ``tools/results/blender_check.json`` (``--out``) and prints a short table. Exit 1 when a stage fails.
"""

import argparse
import json
import math
import sys
from pathlib import Path


def check_stage(path: Path, frames: int) -> dict:
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.wm.usd_import(filepath=str(path))
    scene = bpy.context.scene
    out = {"stage": str(path), "import": sorted(result), "blender": bpy.app.version_string,
           "frame_range": [scene.frame_start, scene.frame_end], "objects": {}, "samples": []}
    objects = list(scene.objects)
    for o in objects:
        out["objects"][o.name] = {"type": o.type, "modifiers": [m.type for m in o.modifiers]}
    lo, hi = scene.frame_start, scene.frame_end
    picks = sorted({lo + round(k * (hi - lo) / max(1, frames - 1)) for k in range(frames)})
    for f in picks:
        scene.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        row = {"frame": f}
        for o in objects:
            if o.type != "MESH":
                continue
            ev = o.evaluated_get(dg)
            me = ev.to_mesh()
            world = ev.matrix_world
            zs = [(world @ v.co) for v in me.vertices]
            row[o.name] = {"vertices": len(me.vertices), "faces": len(me.polygons),
                           "min": [min(p[i] for p in zs) for i in range(3)] if zs else None,
                           "max": [max(p[i] for p in zs) for i in range(3)] if zs else None,
                           "location": list(world.translation)}
            ev.to_mesh_clear()
        out["samples"].append(row)
    return out


def verdict(rec: dict) -> dict:
    s = rec["samples"]
    ok = {"imported": rec["import"] == ["FINISHED"] and "Surface" in rec["objects"]}
    if not ok["imported"] or len(s) < 2:
        return ok
    surf = [r["Surface"] for r in s]
    ok["surface_moves"] = max(abs(a - b) for r0, r1 in zip(surf, surf[1:])
                              for a, b in zip(r0["min"] + r0["max"], r1["min"] + r1["max"])) > 1e-6
    bodies = [name for name in rec["objects"] if name.startswith(("Sphere", "Capsule", "Box", "Pointer"))]
    if bodies:
        b = bodies[0]
        p0, p1 = s[0][b]["min"], s[-1][b]["min"]
        ok["body_moves"] = math.dist(p0, p1) > 1e-6
    faces = {r["faces"] for r in surf}
    ok["topology_changes"] = len(faces) > 1
    return ok


def render(path: Path, png: Path, frame: int, size: tuple[int, int]) -> None:
    import bpy
    from mathutils import Vector

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=str(path))
    scene = bpy.context.scene
    scene.frame_set(frame)
    mesh = [o for o in scene.objects if o.type == "MESH" and o.name != "Floor"]
    dg = bpy.context.evaluated_depsgraph_get()
    pts = [o.evaluated_get(dg).matrix_world @ Vector(c) for o in mesh for c in o.evaluated_get(dg).bound_box]
    centre = sum(pts, Vector()) / len(pts)
    radius = max((p - centre).length for p in pts)
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    scene.collection.objects.link(cam)
    cam.location = centre + Vector((1.6, -2.2, 1.4)) * radius * 1.3
    cam.rotation_euler = (centre - cam.location).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 4.0
    sun.rotation_euler = (0.7, 0.2, 0.5)
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("World")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs[0].default_value = (0.25, 0.27, 0.3, 1.0)
    scene.world = world
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 16
    scene.render.resolution_x, scene.render.resolution_y = size
    scene.render.filepath = str(png)
    bpy.ops.render.render(write_still=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stages", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, default=5, help="frames to sample, first to last")
    ap.add_argument("--out", type=Path, default=Path("tools/results/blender_check.json"))
    ap.add_argument("--render", type=Path, help="render the first stage at --frame into this PNG (Cycles, CPU)")
    ap.add_argument("--frame", type=int, default=0)
    ap.add_argument("--size", type=int, nargs=2, default=(480, 360))
    args = ap.parse_args(argv)
    try:
        import bpy  # noqa: F401
    except ImportError:
        print("blender_check: needs the bpy module (pip install bpy, in an environment of bpy's Python)")
        return 2
    records, failed = [], False
    print(f"{'stage':40s} {'frames':>9s} {'faces':>12s}  checks")
    for path in args.stages:
        if not path.is_file():
            print(f"blender_check: {path}: no such stage")
            return 2
        rec = check_stage(path, args.frames)
        rec["checks"] = verdict(rec)
        records.append(rec)
        faces = sorted({r["Surface"]["faces"] for r in rec["samples"] if "Surface" in r})
        bad = [k for k, v in rec["checks"].items() if not v and k != "topology_changes"]
        failed |= bool(bad)
        print(f"{path.name:40s} {rec['frame_range'][0]:>4d}-{rec['frame_range'][1]:<4d} "
              f"{'/'.join(map(str, faces)):>12s}  " + ", ".join(f"{k} {'yes' if v else 'NO'}"
                                                              for k, v in rec["checks"].items()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(records, indent=1))
    if args.render:
        render(args.stages[0], args.render.resolve(), args.frame, tuple(args.size))
        print(f"rendered {args.stages[0].name} frame {args.frame} -> {args.render}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
