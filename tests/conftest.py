import os
from pathlib import Path

import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING
wp.init()

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
YCB_DEV = SHARED / "assets" / "ycb_dev"
REFERENCE_HAND = SHARED / "reference" / "ability_hand"

REQUIRE_SHARED = os.environ.get("WARP_TOUCH_REQUIRE_SHARED", "") == "1"
"""Set by CI (``.ci/run``): reference data that is missing fails the test instead of skipping it."""

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


def require_shared(path: Path) -> Path:
    """``path`` under ``../shared``; the test skips (fails when WARP_TOUCH_REQUIRE_SHARED=1) when it is absent."""
    if not path.exists():
        reason = f"reference data missing: {path} (../shared is not beside the checkout)"
        if REQUIRE_SHARED:
            pytest.fail(reason)
        pytest.skip(reason)
    return path


@pytest.fixture(scope="session")
def tool():
    """The project's generated drill-like tool (``warp_touch.shapes.tool_shape``): concave creases, a thin fin."""
    from warp_touch.shapes import tool_shape

    return tool_shape()


CONCAVE_MESHES = ["tool", "035_power_drill"]
"""The generated tool (always there) and the YCB drill (reference data in ../shared)."""


def concave_mesh(name: str):
    """An ``ObjectMesh`` with concave creases and thin parts: the generated tool, or a YCB
    development mesh read from ``../shared`` (skipped when it is absent)."""
    from warp_touch import objects
    from warp_touch.shapes import tool_shape

    if name == "tool":
        return tool_shape()
    return objects.load_mesh(require_shared(YCB_DEV / f"{name}.obj"))
