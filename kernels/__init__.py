"""Warp kernels and functions of warp-touch, installed as ``warp_touch.kernels``.

Import them with ``from warp_touch.kernels import <module>`` and launch with ``wp.launch``;
each kernel's docstring gives the shapes, dtypes and layout of its arrays. The modules hold
no orchestration state.

Every module compiles its kernels forward only (``enable_backward: False``): the pose loss
differentiates itself analytically and nothing in warp-touch is taped, so the adjoints would
only double the compile time. To tape a kernel, turn them back on before its first launch,
e.g. ``wp.set_module_options({"enable_backward": True}, module=warp_touch.kernels.render)``.
The touch module also caps loop unrolling at 4 iterations (``max_unroll``): the bend search's
bracketing loop unrolled 12 times made a 170 kB function.
"""
