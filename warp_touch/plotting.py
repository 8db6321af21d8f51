"""Shared matplotlib helpers: the Agg backend (no display needed), 3-D point views and atomic saves."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402
from matplotlib.backend_bases import FigureCanvasBase  # noqa: E402

from warp_touch.errors import InputError  # noqa: E402
from warp_touch.io import atomic_write  # noqa: E402

VIEWS = ((20.0, -60.0), (20.0, 30.0), (80.0, -90.0))
"""Default (elevation, azimuth) pairs of the 3-D views, degrees."""


def figure_3d(n_views: int = len(VIEWS), size: float = 4.0, title: str | None = None):
    """A figure with ``n_views`` 3-D axes in one row; returns (fig, list of axes)."""
    fig = plt.figure(figsize=(size * n_views, size))
    axes = [fig.add_subplot(1, n_views, i + 1, projection="3d") for i in range(n_views)]
    if title:
        fig.suptitle(title)
    return fig, axes


def scatter_3d(ax, points, size: float = 2.0, **kwargs) -> None:
    """Scatter (N, 3) points (metres) on a 3-D axis; kwargs go to ``Axes3D.scatter``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=size, depthshade=False, **kwargs)


def mesh_3d(ax, vertices, faces, **kwargs) -> None:
    """Draw a triangle mesh, vertices (V, 3) [m] and faces (F, 3), on a 3-D axis; kwargs go to
    ``Poly3DCollection`` (facecolor, edgecolor, alpha, ...)."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    ax.add_collection3d(Poly3DCollection(np.asarray(vertices, dtype=np.float64)[np.asarray(faces)], **kwargs))


def set_equal_3d(ax, points, view: tuple[float, float] | None = None) -> None:
    """Equal axis scales around (N, 3) points, metre labels, optional (elevation, azimuth) view."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    centre = 0.5 * (p.min(axis=0) + p.max(axis=0))
    half = 0.5 * max(float(np.max(p.max(axis=0) - p.min(axis=0))), 1e-3)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))
    ax.locator_params(nbins=4)
    ax.tick_params(labelsize=7)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    if view is not None:
        ax.view_init(elev=view[0], azim=view[1])


def picture_format(path, option: str = "the picture") -> str:
    """The image format that ``path``'s suffix names (PNG without a suffix); InputError, naming
    ``option``, for a format matplotlib cannot write. Call it before the work a picture shows."""
    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    supported = FigureCanvasBase.get_supported_filetypes()
    if fmt not in supported:
        raise InputError(f"{option} {path}: '.{fmt}' is not a picture format; use one of {', '.join(sorted(supported))}")
    return fmt


def save_figure(fig, path, dpi: int = 110) -> Path:
    """Save ``fig`` to ``path`` atomically (format from the suffix, see ``picture_format``) and close it."""
    path = Path(path)
    try:
        fmt = picture_format(path)
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt))
    finally:
        plt.close(fig)
