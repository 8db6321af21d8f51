"""Warp kernels and functions of warp-touch, installed as ``warp_touch.kernels``.

Import them with ``from warp_touch.kernels import <module>`` and launch with ``wp.launch``;
each kernel's docstring gives the shapes, dtypes and layout of its arrays. The modules hold
no orchestration state.
"""
