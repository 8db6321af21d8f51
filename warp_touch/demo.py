"""``warp-touch demo``: the main job on embedded defaults (no downloads, nothing from ../shared).

Explores the built-in demo primitive with the grid-search explorer, held by the holding hand
(``--holder``, the shipped holder policy by default: the paper's bimanual set-up), estimates its
pose from the contact cloud, prints IoU, ADD-S, AUC of ADD-S and ADD, and writes a picture of the run.
"""

from __future__ import annotations

import json

from warp_touch.evaluate import evaluate_run
from warp_touch.explore import explore, holder_config, plot_run
from warp_touch.io import check_outputs
from warp_touch.objects import DEMO_OBJECT, load_object

DEMO_STEPS = 100


def run(args) -> int:
    check_outputs({"--out": args.out}, pictures=["--out"])
    obj = load_object(DEMO_OBJECT)
    run_data = explore(obj, "grid", DEMO_STEPS, args.seed, device=args.device,
                       holder=holder_config(args.holder, args.holder_policy))
    row = evaluate_run(run_data, obj, seed=args.seed, device=args.device)
    plot_run(run_data, obj, args.out)
    shown = {k: row[k] for k in ("object", "steps", "contacts", "holder_contacts", "holder_dropped", "iou", "voxel_iou", "add_s_m",
                                 "auc_add_s", "add_m", "pose_s", "error")}
    print(json.dumps(shown, indent=1))
    print(f"picture -> {args.out}")
    return 0
