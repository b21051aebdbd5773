"""The perception stack's fusion thresholds against ground truth: each ``--set`` (JSON of
:class:`PerceptionConfig` fields) replaces the stack's defaults, the noise report's episodes are
rolled out with the default and the noise-free lidar (privileged driver: the same poses for every
setting), and occupied IoU, precision, recall and the gap as ``read_gap`` sees it are printed, one
JSON line per setting. Local processes only: the new defaults reach the workers by fork.

    .venv/bin/python tools/sweep_stack.py --episodes 6 --set '{}' --set '{"prob_miss": 0.3}'
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace

from gapperc.evaluate import noise_report
from gapperc.parallel import Backend
from gapperc.perception import mapper
from gapperc.world import world_set

FIGURES = ("occupied_iou", "occupied_precision", "occupied_recall", "free_iou", "unknown_fraction",
           "disagreement_vs_gt")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", action="append", default=[], help="JSON of PerceptionConfig fields (repeatable)")
    ap.add_argument("--worlds", default="test")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    worlds = world_set(args.worlds)
    noise_report.LIDAR_VARIANTS = {k: noise_report.LIDAR_VARIANTS[k] for k in ("lidar", "lidar (no noise)")}
    sensor_default = mapper.PerceptionStack.__init__.__defaults__[1]
    for text in args.set or ["{}"]:
        fields = json.loads(text)
        mapper.PerceptionStack.__init__.__defaults__ = (replace(mapper.PerceptionConfig(), **fields), sensor_default)
        data = noise_report.collect(args.worlds, worlds, args.episodes, 150, 3, Backend(workers=args.workers),
                                    ablation=False)
        metas = [worlds[int(w)].meta for w in data["world"]]
        scored = noise_report.score_sources(data["sources"], data["gt"], data["pose"].astype(float), metas)
        out = {"tool": "sweep_stack", "set": fields, "episodes": args.episodes}
        for name in noise_report.LIDAR_VARIANTS:
            f = scored[name]
            out[name] = {**{k: round(f[k], 4) for k in FIGURES},
                         "gap_open_fraction": round(f["gap"]["all"]["open_fraction"], 4),
                         "gap_width_error_m": round(f["gap"]["all"]["width_error_m"], 4)}
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
