"""Certify a world set: the privileged manoeuvre (``gapperc.sim.passability.certify``) tries every
world once in the physics, those marked impassable too. Prints one JSON line: how many passed,
which failed (to mark in ``world.sets.UNCERTIFIED``), how many are marked passable, how long it took.

    python tools/certify_worlds.py corridor [--physics nominal] [--out results/x/cert_corridor.json]
"""
from __future__ import annotations

import argparse
import json
import time

from gapperc.files import write_text
from gapperc.sim.passability import attempt_gap, certify_start
from gapperc.sim.physics import PHYSICS_PRESETS
from gapperc.world import world_set


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("worlds", help="a world set's name or folder")
    ap.add_argument("--physics", default="nominal", choices=sorted(PHYSICS_PRESETS))
    ap.add_argument("--out", help="also write the JSON line here")
    args = ap.parse_args()
    t0 = time.perf_counter()
    worlds = world_set(args.worlds)
    physics = PHYSICS_PRESETS[args.physics]
    failed = [w.name for w in worlds if not attempt_gap(w, start=certify_start(w), physics=physics).success]
    passable = sum(w.meta.passable for w in worlds)
    line = json.dumps({"set": args.worlds, "physics": args.physics, "passed": len(worlds) - len(failed),
                       "passable": passable, "worlds": len(worlds), "s": round(time.perf_counter() - t0),
                       "failed": failed})
    print(line)
    if args.out:
        write_text(args.out, line + "\n")


if __name__ == "__main__":
    main()
