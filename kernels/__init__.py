"""Warp kernels and functions of warp-touch, installed as ``warp_touch.kernels``.

Import them with ``from warp_touch.kernels import <module>`` and launch with ``wp.launch``;
each kernel's docstring gives the shapes, dtypes and layout of its arrays. The modules hold
no orchestration state.

Every module compiles its kernels forward only (``enable_backward: False``): the pose loss
differentiates itself analytically and neither the estimator nor the simulator is taped, so the adjoints would
only double the compile time. ``enable_gradients()`` turns them on for the modules whose
kernels are meant to be taped (``GRADIENT_MODULES``: the pose loss and its twist update, the
depth render and the signed-distance queries); call it before their first launch (a module launched before is
compiled again, with its adjoints, on its next launch). See ``docs/pose.md``, "Gradients".
The touch module also caps loop unrolling at 4 iterations (``max_unroll``): the bend search's
bracketing loop unrolled 12 times made a 170 kB function.
"""

import importlib

import warp as wp

GRADIENT_MODULES = ("pose_loss", "pose_tape", "render", "sdf")
"""The modules ``enable_gradients`` compiles with adjoints."""


def enable_gradients(enable: bool = True) -> None:
    """Compile the kernels of ``GRADIENT_MODULES`` with their adjoints (``enable_backward``), so
    that ``wp.Tape`` can differentiate them; ``enable=False`` goes back to forward only. Other
    modules (touch, hand, memory, observe) stay as they are."""
    for name in GRADIENT_MODULES:
        module = importlib.import_module(f"{__name__}.{name}")
        if wp.get_module_options(module).get("enable_backward") != bool(enable):  # a change marks the module for rebuilding
            wp.set_module_options({"enable_backward": bool(enable)}, module=module)
