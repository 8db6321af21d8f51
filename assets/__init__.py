"""The project's own asset files (hand descriptions), installed as ``warp_touch.assets``."""

from pathlib import Path

ASSET_DIR = Path(__file__).resolve().parent
