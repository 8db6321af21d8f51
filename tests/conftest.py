from pathlib import Path

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING
wp.init()

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
YCB_DEV = SHARED / "assets" / "ycb_dev"
REFERENCE_HAND = SHARED / "reference" / "ability_hand"

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


def require_shared(path: Path) -> Path:
    if not path.exists():
        pytest.fail(f"{path} is missing: tests read reference data from ../shared beside the checkout")
    return path
