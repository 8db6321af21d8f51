"""Write the actor of a ``train/train_explorer.py`` checkpoint as the package's shipped explorer
policy (``assets/explorer_policy.pt``, what ``--explorer policy`` runs without ``--policy``).

Usage: python scripts/ship_explorer_policy.py CKPT [--out PATH] [--note TEXT]

Only what ``rl.load_policy`` reads is kept: the actor's weights (and its observation
normaliser) and the checkpoint's ``warp_touch`` settings (state terms, actor layout, training
settings); the critic, the optimiser and the training's env state (``resume``) are left out, so
the file cannot be resumed from. ``--note`` is stored with the settings (``"shipped"``), e.g. the
evaluation it was chosen by. Written atomically.
"""

import argparse
import sys

import torch

from warp_touch.errors import InputError
from warp_touch.explorers import SHIPPED_POLICY
from warp_touch.io import atomic_write
from warp_touch.rl import load_policy, read_checkpoint


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="explorer.pt (or model_N.pt) of train/train_explorer.py")
    ap.add_argument("--out", default=str(SHIPPED_POLICY), help="file to write (default: %(default)s)")
    ap.add_argument("--note", default="", help="stored with the settings under 'shipped'")
    args = ap.parse_args(argv)
    try:
        saved = read_checkpoint(args.checkpoint)
        load_policy(args.checkpoint)  # refuses a checkpoint whose actor does not load
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    info = {key: value for key, value in saved["infos"]["warp_touch"].items() if key != "resume"}  # the env's state
    info["shipped"] = {"from": str(args.checkpoint), "note": args.note}
    slim = {"actor_state_dict": saved["actor_state_dict"], "infos": {"warp_touch": info}}
    path = atomic_write(args.out, lambda tmp: torch.save(slim, tmp))
    print(f"explorer policy -> {path} ({path.stat().st_size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
