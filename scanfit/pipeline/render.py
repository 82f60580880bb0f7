"""Headless renders of triangle meshes shaded per vertex (matplotlib's Agg backend, no display).

An orthographic painter's-algorithm renderer: faces turned away from the camera are culled,
the rest drawn back to front as a 2-D polygon collection, each coloured by the mean of its
vertices' values and shaded by a headlight (Lambert). That is enough for error heat maps and
side-by-side comparisons of a 7000-vertex body, and needs nothing but matplotlib.

Axes are MakeHuman's (y up, the dress-pose body faces +z); meshes in a scan's frame are first
brought into the template's frame by :func:`aligned`.
"""
from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")  # before pyplot: renders must work without a display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402

# Camera of each view: (screen-right axis, screen-up axis, towards-the-camera axis).
VIEWS = {
    "front": (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])),
    "side": (np.array([0, 0, -1.0]), np.array([0, 1.0, 0]), np.array([1.0, 0, 0])),
    "back": (np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, -1.0])),
}
MISSING_RGB = np.array([0.55, 0.62, 0.72])  # vertices without a value (holes): blue-grey
PLAIN_RGB = np.array([0.82, 0.82, 0.82])  # a mesh drawn without values: light grey


def aligned(vertices: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``vertices`` (V, 3) moved by the rigid motion that best fits them onto ``reference``
    (V, 3, the same vertices in the template's frame); metres."""
    matrix, _, _ = trimesh.registration.procrustes(vertices, reference, reflection=False, scale=False)
    return trimesh.transform_points(vertices, matrix)


def draw_mesh(ax, vertices: np.ndarray, faces: np.ndarray, values: np.ndarray | None = None,
              cmap: str = "YlOrRd", norm: Normalize | None = None, view: str = "front") -> None:
    """Draw a mesh into matplotlib axes ``ax``.

    vertices (V, 3) metres; faces (F, 3) int; values (V,) per-vertex scalars (NaN: no value,
    drawn blue-grey) or None for a plain light-grey mesh; ``norm`` maps values to the colour map.
    """
    right, up, toward = VIEWS[view]
    tri = vertices[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normals, axis=1)
    facing = normals @ toward
    keep = (facing > 0) & (length > 0)
    tri, shade = tri[keep], facing[keep] / length[keep]
    order = np.argsort((tri @ toward).mean(axis=1))  # far to near
    tri, shade = tri[order], shade[order]
    rgb = np.broadcast_to(PLAIN_RGB if values is None else MISSING_RGB, (len(tri), 3)).copy()
    if values is not None:
        face_values = np.asarray(values, float)[faces[keep][order]].mean(axis=1)
        known = np.isfinite(face_values)
        norm = norm or Normalize(np.nanmin(values), np.nanmax(values))
        rgb[known] = plt.get_cmap(cmap)(norm(face_values[known]))[:, :3]
    rgb *= (0.35 + 0.65 * shade)[:, None]
    polygons = np.stack([tri @ right, tri @ up], axis=-1)
    ax.add_collection(PolyCollection(polygons, facecolors=rgb, edgecolors="none", antialiaseds=False))
    flat = polygons.reshape(-1, 2)
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    pad = 0.03 * float((hi - lo).max())
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.axis("off")


def figure_png(fig) -> bytes:
    """The figure as PNG bytes (the figure is closed)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=fig.dpi, bbox_inches="tight")
    plt.close(fig)
    return buffer.getvalue()


def heat_map_row(meshes: list[np.ndarray], faces: np.ndarray, values: list[np.ndarray | None], titles: list[str],
                 vmax: float, label: str, views: tuple[str, ...] = ("front",), cmap: str = "YlOrRd",
                 panel_inches: float = 1.9) -> bytes:
    """One PNG of meshes side by side (each in every view of ``views``) with one colour bar.

    meshes: list of (V, 3) vertices sharing ``faces``; values: per mesh (V,) scalars in the
    colour bar's unit (NaN: blue-grey; None: a plain light-grey mesh); vmax: top of the colour scale (bottom 0).
    """
    n = len(meshes) * len(views)
    fig, axes = plt.subplots(1, n, figsize=(panel_inches * n + 0.8, panel_inches * 2.1), dpi=90, squeeze=False)
    norm = Normalize(0.0, vmax)
    for k, (verts, vals, title) in enumerate(zip(meshes, values, titles)):
        for j, view in enumerate(views):
            ax = axes[0, k * len(views) + j]
            draw_mesh(ax, verts, faces, vals, cmap, norm, view)
            if j == 0:
                ax.set_title(title, fontsize=7)
    if any(v is not None for v in values):
        mappable = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
        bar = fig.colorbar(mappable, ax=list(axes[0]), fraction=0.03, pad=0.01, extend="max")
        bar.set_label(label, fontsize=7)
        bar.ax.tick_params(labelsize=6)
    return figure_png(fig)
