"""The ``warp-touch`` command line (its contract is docs/cli.md: keep it stable, extend it compatibly).

Each sub-command is defined here and implemented by a ``run(args)`` function in its module,
imported only when the command runs so that ``--help`` stays fast. Exit codes: 0 success,
2 bad input (one line on stderr), 1 internal error.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings

from warp_touch.errors import InputError


class OneLineParser(argparse.ArgumentParser):
    """argparse with its usage errors on one line (``warp-touch: error: ...``), exit code 2."""

    def error(self, message):
        self.exit(2, f"warp-touch: error: {message} (see {self.prog} --help)\n")


def int_at_least(minimum: int):
    """argparse type: an integer of at least ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{value} is less than {minimum}")
        return value

    return parse


def _add_object_args(p: argparse.ArgumentParser, multiple: bool = False) -> None:
    """One object (--object or --mesh), or with ``multiple`` any number of both, primitives first."""
    action = "append" if multiple else "store"
    g = p if multiple else p.add_mutually_exclusive_group(required=True)
    g.add_argument("--object", action=action, metavar="NAME", help="a built-in primitive (see `warp-touch objects`)")
    g.add_argument("--mesh", action=action, metavar="PATH", help="a mesh file trimesh reads (OBJ, PLY, STL, GLB), metres")
    p.add_argument("--scale", type=float, default=1.0, help="multiply mesh coordinates by S (0.001 for millimetres)")


HOLDER_DEFAULT = "policy"
"""The set-up of ``explore``, ``evaluate`` and ``demo``: the paper's bimanual one, the shipped holder policy holding."""


def add_holder_args(p: argparse.ArgumentParser, default: str = HOLDER_DEFAULT) -> None:
    """``--holder MODE`` (default ``default``) and ``--holder-policy CKPT``
    (``warp_touch.explore.holder_config`` turns them into a ``HolderConfig``)."""
    p.add_argument("--holder", choices=["none", "scripted", "naive", "policy"], default=default,
                   help="the holding (left) hand: policy (the imitation-trained policy shipped with the package), scripted "
                        "(the scripted grasp expert), naive (close along the palm normal, no adjustment) or none (no "
                        "holder: the holder's side is a plane); default: %(default)s (docs/holder.md)")
    p.add_argument("--holder-policy", metavar="CKPT", default=None,
                   help="holder policy file for --holder policy (default: the one shipped with the package)")


def _add_device_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default=None, help='Warp device, e.g. "cpu" or "cuda:0" (default: Warp\'s default)')


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="warp-touch", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("demo", help="explore a built-in object, estimate its pose, print metrics, write a picture")
    p.add_argument("--out", default="warp_touch_demo.png", help="picture to write (default: %(default)s)")
    p.add_argument("--seed", type=int_at_least(0), default=0)
    add_holder_args(p)
    _add_device_arg(p)
    p.set_defaults(target="warp_touch.demo:run")

    p = sub.add_parser("objects", help="list the built-in primitive objects")
    p.set_defaults(target="warp_touch.objects:run_list")

    p = sub.add_parser("explore", help="explore one object and write the contact run file")
    _add_object_args(p)
    p.add_argument("--object-pose", default="random", help='"random" or "x y z qx qy qz qw" (object-to-world)')
    p.add_argument("--explorer", choices=["grid", "random", "nbt", "policy"], default="grid")
    p.add_argument("--policy", metavar="CKPT",
                   help="checkpoint of train/train_explorer.py for --explorer policy (default: the one shipped with the package)")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--hand-urdf", metavar="PATH", help="load an Ability Hand URDF instead of the built-in description")
    add_holder_args(p)
    p.add_argument("--out", required=True, metavar="RUN.npz")
    p.add_argument("--plot", metavar="RUN.png")
    p.add_argument("--rrd", metavar="RUN.rrd", help="also write a Rerun recording of the run (needs the viewer extra)")
    _add_device_arg(p)
    p.set_defaults(target="warp_touch.explore:run")

    p = sub.add_parser("view", help="write a Rerun recording of a run file (hand, contacts, poses over steps)")
    p.add_argument("run", metavar="RUN", help="run file (.npz) written by `warp-touch explore`")
    p.add_argument("--mesh", metavar="PATH", help="the object's model mesh (default: the run file's mesh)")
    p.add_argument("--scale", type=float, default=1.0, help="multiply mesh coordinates by S")
    p.add_argument("--estimate", metavar="POSE.json", help="draw the model at this pose (from `estimate-pose --out`)")
    p.add_argument("--estimate-every", type=int_at_least(0), default=0, metavar="K",
                   help="re-estimate the pose every K steps and record pose, score and ADD-S (0: one estimate of the whole run)")
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--out", metavar="RUN.rrd", help="recording to write (default: RUN with the suffix .rrd)")
    p.add_argument("--spawn", action="store_true", help="open the recording in the Rerun viewer")
    _add_device_arg(p)
    p.set_defaults(target="warp_touch.viewer:run")

    p = sub.add_parser("estimate-pose", help="estimate an object's pose from a saved contact cloud")
    p.add_argument("run", metavar="RUN", help="run file (.npz) or point cloud with normals (.ply)")
    p.add_argument("--mesh", required=True, metavar="PATH", help="the object's model mesh, metres")
    p.add_argument("--scale", type=float, default=1.0, help="multiply mesh coordinates by S")
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--contact-offset", type=float, default=None, metavar="M",
                   help="metres from each contact, along its normal, to the surface it sensed (default: the file's, else 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--accept-poor-fit", action="store_true",
                   help="report the pose even when too few contacts lie on the posed model (docs/pose.md)")
    p.add_argument("--out", metavar="POSE.json")
    p.add_argument("--plot", metavar="PNG")
    p.add_argument("--no-holder-contacts", action="store_true",
                   help="leave the holding hand's own recorded contacts out of the estimate (docs/holder.md)")
    _add_device_arg(p)
    p.set_defaults(target="warp_touch.pose.command:run_estimate_pose")

    p = sub.add_parser("evaluate", help="explore + estimate per trial; IoU, ADD-S, AUC per trial and mean")
    _add_object_args(p, multiple=True)
    p.add_argument("--explorer", default="grid", metavar="NAMES",
                   help="comma-separated explorers from grid, random, nbt, policy (default: %(default)s)")
    p.add_argument("--policy", metavar="CKPT",
                   help="checkpoint of train/train_explorer.py for the policy explorer (default: the one shipped with the package)")
    p.add_argument("--trials", type=int_at_least(1), default=4)
    p.add_argument("--steps", default="100", metavar="BUDGETS",
                   help="comma-separated, increasing touch budgets: one run to the largest, scored at each (default: %(default)s)")
    p.add_argument("--plot", metavar="PNG", help="picture of success and AUC of ADD-S against steps, one curve per explorer")
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--rrd", metavar="RUNS.rrd", help="also write a Rerun recording of every trial (needs the viewer extra)")
    add_holder_args(p)
    p.add_argument("--no-holder-contacts", action="store_true",
                   help="estimate from the explorer's contacts alone, not the holder's own (docs/holder.md)")
    _add_device_arg(p)
    p.set_defaults(target="warp_touch.evaluate:run")

    p = sub.add_parser("bench", help="benchmarks")
    bsub = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    b = bsub.add_parser("sim", help="env-steps per second and peak memory over world counts")
    b.add_argument("--worlds", default="1,16,64,256,1024", help="comma-separated world counts")
    b.add_argument("--steps", type=int, default=20, help="timed steps per configuration")
    b.add_argument("--ycb-dir", metavar="DIR", help="folder holding 003_cracker_box.obj (default: ../shared/assets/ycb_dev)")
    b.add_argument("--json", action="store_true")
    _add_device_arg(b)
    b.set_defaults(target="warp_touch.bench_sim:run")
    b = bsub.add_parser("pose", help="pose accuracy and time against Open3D registration baselines")
    b.add_argument("--trials", type=int_at_least(1), default=3)
    b.add_argument("--objects", default=None, help="comma-separated subset of objects")
    b.add_argument("--ycb-dir", metavar="DIR", help="YCB folder of the development meshes (default: $WARP_TOUCH_YCB, "
                                                    "else ../shared/assets/ycb_dev)")
    b.add_argument("--json", action="store_true")
    b.add_argument("--plot", metavar="PNG")
    b.add_argument("--seed", type=int_at_least(0), default=0)
    _add_device_arg(b)
    b.set_defaults(target="warp_touch.pose.bench:run")
    b = bsub.add_parser("holder", help="the holding hand: stable grasps, covered surface, explorer speed and AUC with and without it")
    b.add_argument("--poses", type=int_at_least(1), default=20, help="random object poses (one grasp attempt each) per object")
    b.add_argument("--objects", default=None, help="comma-separated subset of the development objects")
    b.add_argument("--ycb-dir", metavar="DIR", help="YCB folder of the development meshes (default: $WARP_TOUCH_YCB, "
                                                    "else ../shared/assets/ycb_dev)")
    b.add_argument("--holders", default=None, metavar="NAMES",
                   help="comma-separated holder set-ups from expert, naive, random, bc, dagger (default: expert,naive,random,dagger, "
                        "and bc with --bc); the first is the one the speed and exploration parts use")
    b.add_argument("--bc", metavar="CKPT", help="the behaviour-cloning holder policy checkpoint (train/train_holder.py)")
    b.add_argument("--dagger", metavar="CKPT", help="the DAgger holder policy checkpoint (default: the shipped policy)")
    b.add_argument("--skip-explore", action="store_true", help="skip the grid explorer's AUC of ADD-S part (the slow one)")
    b.add_argument("--seed", type=int_at_least(0), default=0)
    b.add_argument("--json", action="store_true")
    _add_device_arg(b)
    b.set_defaults(target="warp_touch.bench_holder:run")
    return parser


def _muted_stderr(fn):
    """``fn()`` with the process's stderr muted (Warp's native library writes warnings there,
    which would make a one-line error several lines); exceptions pass through."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            return fn()
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _init_warp_quietly(wp) -> None:
    """Initialise Warp with the process's stderr muted: on a machine without a CUDA driver its
    native library writes a warning there. A failing initialisation still raises (with Warp's
    message)."""
    _muted_stderr(wp.init)


def check_device(wp, device) -> None:
    """InputError unless Warp can use ``device`` (None: Warp's default), before any work."""
    if device is None:
        return
    try:
        _muted_stderr(lambda: wp.get_device(device))
    except (ValueError, RuntimeError) as e:
        available = ", ".join(str(d) for d in wp.get_devices())
        raise InputError(f"--device {device}: {str(e).strip()}; pass one of the available devices ({available})") from None


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """Warnings as ``warp-touch: warning: ...`` on one line, without the source line."""
    return f"warp-touch: warning: {message}\n"


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2, its one line already printed)
        return int(e.code or 0)
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # stdout carries only results
    _init_warp_quietly(wp)
    module_name, func_name = args.target.split(":")
    # warnings are held until the command ends: a bad input is then one line (the error), and
    # a command that succeeds prints each warning after its work
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        try:
            check_device(wp, getattr(args, "device", None))
            func = getattr(importlib.import_module(module_name), func_name)
            code = int(func(args) or 0)
        except InputError as e:
            print(f"warp-touch: error: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("warp-touch: interrupted", file=sys.stderr)
            return 130
        except Exception as e:  # an internal error: one line, the traceback on request
            if os.environ.get("WARP_TOUCH_DEBUG"):
                raise
            print(f"warp-touch: internal error: {type(e).__name__}: {e} (set WARP_TOUCH_DEBUG=1 for the traceback)", file=sys.stderr)
            return 1
    for w in caught:
        print(_one_line_warning(w.message, w.category, w.filename, w.lineno), end="", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
