"""Count how often each contact rule of MODEL.md section 5 loses a force or invents one (issue 16).

Runs the property checks of tests/test_contact_properties.py on the float64 reference over many random
deformed lattices (2x2x2 to 3x3x3 points; flattened, sheared, mirrored, with per-point noise), with sphere
centres sampled near faces, edges, corners and creases, judged against a winding-number inside test and
a brute-force nearest surface point:

- feature rules, untextured: ``every_face`` (the earlier rule) against ``pseudo_normal`` (MODEL.md
  2026-12-17): ``lost`` = centre outside the object, overlapping it, no force with a positive outward
  component; ``pushed_in`` = a force component into the object.
- textured rules, every face textured with a uniform height map (delta = h_max = 0.6 r): ``face_region``
  (MODEL.md default) against ``nearest`` (docs/contact.md): ``lost`` (outside, overlapping the lowered
  surface), ``pushed_in`` (outside, or inside deeper than h_max), ``no_textured`` (inside within h_max of a
  textured face, no textured contact).

    python tools/contact_rules.py                 # 5000 states, seed 2026 -> tools/results/contact_rules.json
    python tools/contact_rules.py --states 200    # quicker
    python tools/contact_rules.py --many          # also the continuity paths at 4x finer steps
    python tools/contact_rules.py --paper         # also the 1000-step paper run under every rule pair

Prints a short table; the JSON has the totals and a few failing placements per rule.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

DEFAULT_OUT = ROOT / "tools" / "results" / "contact_rules.json"


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--states", type=int, default=5000, help="random deformed states per feature rule (5000)")
    ap.add_argument("--textured-states", type=int, default=None,
                    help="random states per textured rule (default: states / 5)")
    ap.add_argument("--per-state", type=int, default=12, help="sphere placements per state (12)")
    ap.add_argument("--seed", type=int, default=2026, help="random seed (2026)")
    ap.add_argument("--many", action="store_true", help="also run the continuity paths with 4x finer steps")
    ap.add_argument("--paper", action="store_true",
                    help="also run the paper experiment (1000 steps) under every feature x textured rule")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"JSON output ({DEFAULT_OUT.relative_to(ROOT)})")
    args = ap.parse_args(argv)
    for name in ("states", "per_state"):
        if getattr(args, name) <= 0:
            flag = "--" + name.replace("_", "-")
            ap.exit(2, f"contact_rules: {flag} must be a positive integer, got {getattr(args, name)}\n")
    if args.textured_states is None:
        args.textured_states = max(1, args.states // 5)
    elif args.textured_states < 0:
        ap.exit(2, f"contact_rules: --textured-states must be >= 0, got {args.textured_states}\n")
    return args


def continuity(props, steps):
    """Run the continuity tests of the properties module with ``steps`` centres per path; returns
    {test name: "pass" | "fail: ..."} (the strict-xfail cases are expected to fail)."""
    props.PATH_STEPS = steps
    results = {}
    cases = [("acute_edge_and_corner", props.test_continuous_around_an_acute_edge_and_corner, [("pseudo_normal",)]),
             ("top_face_diagonals", props.test_continuous_across_the_top_face_diagonals_and_vertices,
              [(False,), (True,)]),
             ("ridge_in_front", props.test_continuous_over_creases_in_front, [(0.3, False), (0.3, True)]),
             ("valley_in_front (open)", props.test_continuous_over_creases_in_front, [(-0.3, False), (-0.3, True)]),
             ("wedge_behind_valley", props.test_continuous_behind_a_concave_crease_the_wedge, [()]),
             ("front_to_behind", props.test_continuous_from_in_front_to_behind_a_textured_face,
              [("face_region",), ("nearest",)]),
             ("behind_ridge (open)", props.test_continuous_behind_a_convex_crease, [()])]
    for name, fn, params in cases:
        for args in params:
            label = f"{name}{list(args) if args else ''}"
            try:
                fn(*args)
                results[label] = "pass"
            except AssertionError as exc:
                results[label] = "fail: " + str(exc).splitlines()[0][:160]
    return results


def paper_runs():
    """The paper experiment under every feature_test x textured_contact, with and without the texture:
    the contact kinds met and the largest sphere-trajectory difference from the defaults."""
    import numpy as np
    import reference as ref

    scene = ROOT / "scenes" / "paper_sphere_drop.toml"
    original = ref.sphere_contact
    out = {}
    for tex in (True, False):
        base = None
        for ft in ("pseudo_normal", "every_face"):
            for tc in ("face_region", "nearest"):
                kinds = {}

                def recording(*a, _kinds=kinds, **k):
                    res = original(*a, **k)
                    for c in res[2]:
                        _kinds[c["kind"]] = _kinds.get(c["kind"], 0) + 1
                    return res

                ref.sphere_contact = recording
                try:
                    hist = ref.simulate(scene, {"texture.enabled": tex, "contact.feature_test": ft,
                                                "contact.textured_contact": tc})["sphere"]
                finally:
                    ref.sphere_contact = original
                base = hist if base is None else base
                out[f"texture={tex} {ft} {tc}"] = {"contacts": kinds,
                                                   "max_diff_m": float(np.abs(hist - base)[:, :3].max())}
    return out


def main(argv=None):
    args = parse_args(argv)
    import test_contact_properties as props

    report = {"seed": args.seed, "states": args.states, "textured_states": args.textured_states,
              "per_state": args.per_state, "feature_rules": {}, "textured_rules": {}}
    t0 = time.perf_counter()
    for rule in ("every_face", "pseudo_normal"):
        report["feature_rules"][rule] = props.run_random(args.seed, args.states, args.per_state, feature_test=rule)
    for rule in ("face_region", "nearest"):
        if args.textured_states:
            report["textured_rules"][rule] = props.run_random_textured(args.seed, args.textured_states,
                                                                       args.per_state, textured_contact=rule)
    if args.many:
        report["continuity"] = continuity(props, 4 * props.PATH_STEPS)
    if args.paper:
        report["paper"] = paper_runs()
    report["seconds"] = round(time.perf_counter() - t0, 1)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")

    print(f"{args.states} random deformed states x {args.per_state} placements, seed {args.seed} (untextured)")
    print(f"{'feature rule':<16}{'placements':>11}{'outside+overlap':>17}{'inside':>8}{'lost':>7}"
          f"{'deepest lost':>14}{'pushed in (outside/inside)':>28}")
    for rule, t in report["feature_rules"].items():
        print(f"{rule:<16}{t['placements']:>11}{t['outside_overlapping']:>17}{t['inside']:>8}{t['lost']:>7}"
              f"{t['lost_depth_max'] * 1e3:>11.1f} mm{t['pushed_in_outside']:>22}/{t['pushed_in_inside']}")
    if report["textured_rules"]:
        print(f"\n{args.textured_states} states, every face textured, delta = h_max = 0.6 r")
        print(f"{'textured rule':<16}{'outside+overlap':>17}{'behind':>8}{'lost':>7}{'pushed in':>11}"
              f"{'no contact':>12}")
        for rule, t in report["textured_rules"].items():
            print(f"{rule:<16}{t['outside_overlapping_lowered']:>17}{t['behind']:>8}{t['lost']:>7}"
                  f"{t['pushed_in']:>11}{t['no_textured']:>12}")
    for label, res in report.get("continuity", {}).items():
        print(f"continuity {label:<40} {res}")
    for label, res in report.get("paper", {}).items():
        print(f"paper {label:<40} contacts {res['contacts']}  max |dx| {res['max_diff_m']:.3g} m")
    print(f"{report['seconds']} s -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
