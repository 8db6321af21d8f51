"""``warp-touch bench holder``: the holding hand's grasps, what it hides, what it costs the
explorer and what its contacts add, on the development objects (``docs/holder.md``, "bench holder").

Objects: the YCB development meshes (``warp_touch.pose.bench``'s folder: ``--ycb-dir``, else
``$WARP_TOUCH_YCB``, else ``../shared/assets/ycb_dev``; skipped with a note when absent) and the
built-in primitives (``warp_touch.objects.PRIMITIVES``), ``--poses`` random object poses each.
One attempt is one object pose (``HolderConfig.max_poses = 1``); the attempts of all objects are
the worlds of one batched ``TouchEnv`` per holder set-up (world ``i * poses + p`` holds object i
at pose p), and every set-up's env has the same seed and layout, so the same object poses and
explorer first touches (the holder leaves the explorer's reset unchanged).

Parts (1, 2 and 4 per object and over "ALL", "YCB" and "PRIMITIVES"):

1. Per holder set-up (``--holders``: expert, naive, random, bc, dagger): stable-grasp rate, mean
   Ferrari-Canny epsilon of the stable attempts, mean holder steps to the stable grasp
   (``holder_report["steps"]``, holder actions) and that mean's ratio to the expert's; the
   holding adjustment's wall time (``adjust_s``, apart from everything else).
2. The share of the object's surface the holder covers at its stable grasp: ``SURFACE_SAMPLES``
   area-uniform samples of the posed object mesh (``metrics.sample_surface``) whose distance to
   the holder's link collision shapes (``holder.hand_distance``: the description and its joint
   angles alone) is at most each of ``cover_distances``.
3. Touch steps per second of the grid explorer with the first set-up's holder against without
   it: the same objects, worlds and seed, alternated ``SPEED_REPEATS`` times in one run, the
   median of each and their ratio; only the worlds whose holder holds act and count.
4. Unless ``--skip-explore``: the grid explorer at the budgets ``EXPLORE_BUDGETS`` (one run of
   100 steps per pose, scored at each budget) from the same object poses, without a holder,
   with the first set-up's holder (the explorer's contacts only, after the on-holder drop), and
   with its contacts as evidence (``holder.estimation_cloud``), scored by ``evaluate``'s
   ``evaluate_runs`` and ``summarise``. A pose at which the holder finds no stable grasp in the
   one-world run is left out of all three (counted in ``no_grasp``).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from warp_touch.env import TouchConfig, TouchEnv
from warp_touch.errors import InputError
from warp_touch.metrics import sample_surface, summary_table, transform_points

HOLDERS = ("expert", "naive", "random", "bc", "dagger")
"""The known holder set-ups (``--holders`` picks and orders them): the scripted expert, the naive baseline (close along
the palm normal, no adjustment), the random baseline (uniformly random actions: what a chooser that knows nothing
gets), the behaviour-cloned policy (``--bc``) and the DAgger policy (``--dagger``, else the shipped one)."""
SURFACE_SAMPLES = 2000
"""Object surface samples per attempt for the covered share."""
COVER_FAR = 0.005
"""The second covered-share distance [m]: half the width of an explorer finger link (9 to 11 mm),
so a fingertip centred on the surface there would overlap the holder."""
SPEED_STEPS = 50
"""Timed explorer steps per repeat of the steps-per-second part."""
SPEED_REPEATS = 5
"""Alternated repeats (without, with, without, with, ...) of the steps-per-second part."""
EXPLORE_BUDGETS = (10, 25, 100)
"""Touch budgets of the exploration part (one 100-step run per pose, scored at each)."""
GRASP_COLUMNS = ["setup", "object", "attempts", "stable_rate", "mean_epsilon", "mean_steps", "steps_ratio",
                 "cover_contact", "cover_5mm"]
EXPLORE_COLUMNS = ["setup", "budget", "object", "trials", "failures", "contacts", "add_s_m", "auc_add_s", "success_5mm"]


def cover_distances(config: TouchConfig) -> dict[str, float]:
    """The covered-share distances [m] by row key: "cover_contact", the explorer's contact band
    (``contact_tol + converge_tol``: the surface the holder's links touch), and "cover_5mm",
    ``COVER_FAR``."""
    return {"cover_contact": config.contact_tol + config.converge_tol, "cover_5mm": COVER_FAR}


def holder_setups(names: list[str], bc=None, dagger=None) -> list[tuple[str, object]]:
    """(label, ``HolderConfig``) of each named set-up, one attempt per object pose (``max_poses=1``):
    "expert" the scripted expert (``HolderConfig``'s default mode), "naive", "random", "bc" (the policy of
    checkpoint ``bc``), "dagger" (the policy of checkpoint ``dagger``, None: the shipped one)."""
    from warp_touch.holder import HolderConfig

    make = {
        "expert": lambda: HolderConfig(max_poses=1),
        "naive": lambda: HolderConfig(mode="naive", max_poses=1),
        "random": lambda: HolderConfig(mode="random", max_poses=1),
        "bc": lambda: HolderConfig(mode="policy", policy=str(bc), max_poses=1),
        "dagger": lambda: HolderConfig(mode="policy", policy=None if dagger is None else str(dagger), max_poses=1),
    }
    return [(name, make[name]()) for name in names]


def check_setups(obj, setups, device=None) -> None:
    """Build a one-world env of ``obj`` with each set-up's holder (no reset, so no grasp), so that a
    holder that cannot be built (a policy file that does not load, no shipped policy) is refused
    (its ``InputError``) before any work."""
    for _label, holder in setups:
        TouchEnv([obj], 1, device=device, holder=holder).close()


def parse_holders(text: str | None, bc=None, dagger=None) -> list[str]:
    """The set-ups of ``--holders`` ("expert,naive"; None: expert, naive, random, dagger, and bc when a
    ``bc`` checkpoint is given); InputError for an unknown or repeated name, "bc" without a
    checkpoint, a ``bc`` or ``dagger`` checkpoint whose set-up is left out, or a checkpoint that is
    no file."""
    if text is None:
        names = [n for n in HOLDERS if n != "bc" or bc is not None]
    else:
        from warp_touch.evaluate import parse_names

        names = parse_names(text, "--holders", HOLDERS, "holder set-up", "a set-up")
    for option, path, name in (("--bc", bc, "bc"), ("--dagger", dagger, "dagger")):
        if path is not None and name not in names:
            raise InputError(f"{option} {path} is given but --holders leaves out {name}; add {name} to --holders")
        if path is not None and not Path(path).is_file():
            raise InputError(f"{option} {path} is not a file; pass a holder policy checkpoint of train/train_holder.py")
    if "bc" in names and bc is None:
        raise InputError("--holders bc needs --bc CKPT (the behaviour-cloning checkpoint of train/train_holder.py)")
    return names


def holder_cover(hand, obj, object_pose: np.ndarray, wrist: np.ndarray, bends: np.ndarray, distances,
                 samples: int = SURFACE_SAMPLES, seed: int = 0) -> np.ndarray:
    """(len(distances),) share of the surface of ``obj`` at ``object_pose`` (4, 4) within each of
    ``distances`` [m] of the links of the holding ``hand`` with its wrist at ``wrist`` (7,) x y z
    qx qy qz qw and finger bends ``bends`` (5,) [rad]: ``samples`` area-uniform surface samples
    (``metrics.sample_surface`` with ``seed``) and ``holder.hand_distance``."""
    from warp_touch.holder import hand_distance

    points = transform_points(object_pose, sample_surface(obj.vertices, obj.faces, samples, seed)[0])
    d = hand_distance(hand, wrist, bends, points)
    return np.array([(d <= r).mean() for r in distances])


def _groups(objects) -> list[tuple[str, np.ndarray]]:
    """(name, (O,) bool over the objects) of each object, "ALL", "YCB" and "PRIMITIVES" (the
    last two only when both kinds are there)."""
    primitive = np.array([o.source.startswith("primitive:") for o in objects])
    out = [(o.name, np.arange(len(objects)) == i) for i, o in enumerate(objects)]
    out.append(("ALL", np.ones(len(objects), bool)))
    if primitive.any() and not primitive.all():
        out += [("YCB", ~primitive), ("PRIMITIVES", primitive)]
    return out


def _mean(values) -> float | None:
    return float(np.mean(values)) if len(values) else None


def grasp_attempts(objects, setup: str, holder, poses: int, seed: int, device=None, cover_seed: int = 0) -> tuple[dict, TouchEnv]:
    """One batched env of ``poses`` attempts per object with the set-up's ``holder``, reset (the
    explorers' first touches and the holding adjustments). Returns the per-attempt outcome,
    world-major (W = objects x poses): "stable" (W,) bool, "epsilon" (W,), "steps" (W,) (holder
    actions of the adjustment), the covered shares by ``cover_distances`` key (W,) (NaN where the
    grasp is not stable), "adjust_s" (seconds of the reset), and the env (the caller closes it)."""
    W = len(objects) * poses
    print(f"bench holder: {setup}: {W} grasp attempts ({len(objects)} objects x {poses} poses) ...", file=sys.stderr, flush=True)
    env = TouchEnv(objects, W, seed=seed, device=device, object_index=np.repeat(np.arange(len(objects)), poses),
                   holder=holder)
    start = time.perf_counter()
    env.reset()
    adjust = time.perf_counter() - start
    report = env.holder_report
    out = {"stable": report["stable"].copy(), "epsilon": report["epsilon"].copy(), "steps": report["steps"].copy(),
           "adjust_s": adjust}
    distances = cover_distances(env.config)
    cover = np.full((W, len(distances)), np.nan)
    s = env.state
    wrist, bend = s.holder_wrist.numpy().astype(np.float64), s.holder_bend.numpy().astype(np.float64)
    for w in np.flatnonzero(out["stable"]):
        cover[w] = holder_cover(env.holder.hand, objects[w // poses], env.object_pose_matrix(int(w)), wrist[w], bend[w],
                                list(distances.values()), seed=cover_seed)
    for k, key in enumerate(distances):
        out[key] = cover[:, k]
    print(f"bench holder: {setup}: {int(out['stable'].sum())} of {W} attempts stable, holding adjustment "
          f"{adjust:.1f} s", file=sys.stderr, flush=True)
    return out, env


def grasp_rows(setup: str, attempts: dict, objects, poses: int) -> list[dict]:
    """Rows of one set-up's ``grasp_attempts`` per ``_groups`` group: attempts, stable_rate, and
    over its stable attempts mean_epsilon, mean_steps and the covered shares (None without one)."""
    obj_of = np.repeat(np.arange(len(objects)), poses)
    rows = []
    for name, chosen in _groups(objects):
        sel = chosen[obj_of]
        ok = sel & attempts["stable"]
        row = {"setup": setup, "object": name, "attempts": int(sel.sum()), "stable": int(ok.sum()),
               "stable_rate": float(attempts["stable"][sel].mean()), "mean_epsilon": _mean(attempts["epsilon"][ok]),
               "mean_steps": _mean(attempts["steps"][ok]), "steps_ratio": None}
        for key in ("cover_contact", "cover_5mm"):
            row[key] = _mean(attempts[key][ok])
        rows.append(row)
    return rows


def steps_ratio(rows: list[dict], reference: str = "expert") -> None:
    """Set each row's ``steps_ratio``: its mean_steps over the ``reference`` set-up's for the same
    object group (None where either is missing or the reference's is 0)."""
    ref = {r["object"]: r["mean_steps"] for r in rows if r["setup"] == reference}
    for r in rows:
        base = ref.get(r["object"])
        r["steps_ratio"] = None if base in (None, 0) or r["mean_steps"] is None else r["mean_steps"] / base


def _timed_steps(env: TouchEnv, explorer, steps: int, acting: int) -> float:
    """Steps per second of ``acting`` worlds over ``steps`` steps of ``explorer``'s actions."""
    start = time.perf_counter()
    for _ in range(steps):
        env.step(explorer.act(), auto_reset=False)
    return steps * acting / (time.perf_counter() - start)


def touch_speed(plain: TouchEnv, held: TouchEnv, steps: int = SPEED_STEPS, repeats: int = SPEED_REPEATS,
                seed: int = 0, explorer: str = "grid") -> dict:
    """Touch steps per second without (``plain``) and with (``held``) the holder, both reset, the
    same worlds and seed, each driven by its own ``explorer`` ("grid": the grid explorer, which
    stays on the object, so its actions differ where the holder blocks a move; "random": a
    seeded ``RandomExplorer`` each, the same actions), alternated ``repeats`` times: "without" and
    "with" (repeats,) steps/s (with the holder only its holding worlds act and count), their
    medians, "ratio" (of the medians), "pair_ratios" (with over without of each repeat, which
    cancels load that drifts between repeats) and "median_pair_ratio", "worlds", "worlds_held"."""
    from warp_touch.explorers import make_explorer

    acting = int(held.model.holder_geometry.active.numpy().sum())
    out = {"explorer": explorer, "steps": steps, "repeats": repeats, "worlds": plain.num_worlds, "worlds_held": acting,
           "without": [], "with": []}
    if acting == 0:
        return {**out, "median_without": None, "median_with": None, "ratio": None, "pair_ratios": [], "median_pair_ratio": None}
    a, b = make_explorer(explorer, plain, seed), make_explorer(explorer, held, seed)
    for _ in range(repeats):
        out["without"].append(_timed_steps(plain, a, steps, plain.num_worlds))
        out["with"].append(_timed_steps(held, b, steps, acting))
    out["median_without"], out["median_with"] = float(np.median(out["without"])), float(np.median(out["with"]))
    out["ratio"] = out["median_with"] / out["median_without"]
    out["pair_ratios"] = [w / o for w, o in zip(out["with"], out["without"])]
    out["median_pair_ratio"] = float(np.median(out["pair_ratios"]))
    return out


EXPLORE_SETUPS = ("none", "holder", "holder+contacts")
"""The exploration part's three set-ups: no holder; the holder with the explorer's contacts only
(after the on-holder drop); the holder with its own contacts as evidence."""


def explore_auc(objects, object_poses: np.ndarray, holder, seed: int = 0, device=None, budgets=EXPLORE_BUDGETS) -> dict:
    """The grid explorer from each object's poses ``object_poses`` (O, P, 4, 4), with and without
    ``holder``, scored at each of ``budgets`` by ``evaluate.evaluate_runs`` three ways
    (``EXPLORE_SETUPS``; trial p of an object has seed ``seed + p``): "trials" (one row per object,
    pose, set-up and budget; "setup" names the set-up), "summary" (``evaluate.summarise`` per
    set-up, with the "YCB" and "PRIMITIVES" groups' rows added), "no_grasp" (poses left out: no
    stable grasp) and "budgets"."""
    from warp_touch.evaluate import evaluate_runs, summarise
    from warp_touch.explore import explore_budgets

    budgets = list(budgets)
    rows, no_grasp = [], 0
    with tqdm(total=object_poses.shape[0] * object_poses.shape[1], desc="bench holder explore", unit="pose",
              file=sys.stderr) as bar:
        for obj, poses in zip(objects, object_poses):
            for p, pose in enumerate(poses):
                trial_seed = seed + p
                try:
                    held = explore_budgets(obj, "grid", budgets, trial_seed, pose, device, progress=False, holder=holder)
                except InputError:  # the holder found no stable grasp at this pose: left out of all three
                    no_grasp += 1
                    bar.update(1)
                    continue
                free = explore_budgets(obj, "grid", budgets, trial_seed, pose, device, progress=False)
                scored = [evaluate_runs(runs, obj, seed=trial_seed, device=device, holder_contacts=contacts)
                          for runs, contacts in zip((free, held, held), (True, False, True))]
                for k, budget in enumerate(budgets):
                    for setup, setup_rows in zip(EXPLORE_SETUPS, scored):
                        rows.append({**setup_rows[k], "setup": setup, "explorer": "grid", "trial": p, "budget": budget})
                bar.update(1)
    primitive = {o.name: o.source.startswith("primitive:") for o in objects}
    summary = []
    for setup in EXPLORE_SETUPS:
        mine = [r for r in rows if r["setup"] == setup]
        if not mine:
            continue
        summary += [{"setup": setup, **r} for r in summarise(mine)]
        for group, want in (("YCB", False), ("PRIMITIVES", True)):
            part = [r for r in mine if primitive[r["object"]] == want]
            if part and len(part) < len(mine):
                summary += [{"setup": setup, **r, "object": group} for r in summarise(part) if r["object"] == "ALL"]
    return {"budgets": budgets, "no_grasp": no_grasp, "trials": rows, "summary": summary}


def run(args) -> int:
    from warp_touch.pose.bench import _objects, _ycb_root

    names = parse_holders(args.holders, args.bc, args.dagger)
    root = _ycb_root(args.ycb_dir)
    objects = _objects(args.objects, root)
    setups = holder_setups(names, args.bc, args.dagger)
    check_setups(objects[0], setups, args.device)
    W = len(objects) * args.poses
    plain = TouchEnv(objects, W, seed=args.seed, device=args.device, object_index=np.repeat(np.arange(len(objects)), args.poses))
    try:
        plain.reset()
        object_poses = np.stack([plain.object_pose_matrix(w) for w in range(W)]).reshape(len(objects), args.poses, 4, 4)
        grasp, adjust_s, speed = [], {}, None
        for k, (label, holder) in enumerate(setups):
            attempts, env = grasp_attempts(objects, label, holder, args.poses, args.seed, args.device, cover_seed=args.seed)
            try:
                grasp += grasp_rows(label, attempts, objects, args.poses)
                adjust_s[label] = attempts["adjust_s"]
                if k == 0:  # the first set-up's holder is the one the explorer works around
                    speed = {"setup": label, **touch_speed(plain, env, seed=args.seed)}
            finally:
                env.close()
    finally:
        plain.close()
    steps_ratio(grasp)
    explore = None if args.skip_explore else {"setup": setups[0][0], **explore_auc(objects, object_poses, setups[0][1],
                                                                                    args.seed, args.device)}
    ycb = any(not o.source.startswith("primitive:") for o in objects)
    result = {"objects": [o.name for o in objects], "ycb_dir": str(root) if ycb else None, "poses": args.poses,
              "seed": args.seed, "holders": names, "cover_distances_m": cover_distances(TouchConfig()),
              "surface_samples": SURFACE_SAMPLES, "grasp": grasp, "adjust_s": adjust_s, "speed": speed, "explore": explore}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"holder grasps ({args.poses} object poses per object, one attempt each; mean_steps in holder actions; "
          "cover_* over the stable attempts):")
    print(summary_table(grasp, GRASP_COLUMNS))
    print("holding adjustment: " + ", ".join(f"{k} {v:.1f} s" for k, v in adjust_s.items()))
    if speed["ratio"] is not None:
        print(f"touch steps/s around the {speed['setup']} holder ({speed['worlds_held']} of {speed['worlds']} worlds hold; "
              f"median of {speed['repeats']} alternated repeats of {speed['steps']} {speed['explorer']} explorer steps): "
              f"without {speed['median_without']:.0f}, with {speed['median_with']:.0f}, ratio {speed['ratio']:.2f} "
              f"(median of the repeats' ratios {speed['median_pair_ratio']:.2f})")
    else:
        print(f"touch steps/s: no world holds around the {speed['setup']} holder; nothing measured")
    if explore is not None:
        print(f"grid explorer around the {explore['setup']} holder ({explore['no_grasp']} poses left out: no stable grasp):")
        print(summary_table([r for r in explore["summary"] if r["object"] in ("ALL", "YCB", "PRIMITIVES")], EXPLORE_COLUMNS))
    print(f"measured: {', '.join(result['objects'])}" + (f" (YCB meshes from {root})" if ycb else ""))
    return 0
