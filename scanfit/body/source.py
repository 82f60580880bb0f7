"""What the body layer reads from a MakeHuman HM08 body: the :class:`BodySource` protocol.

The template, its landmarks, the skeleton and the regions are all derived from the HM08 base
mesh. They need only the attributes below, so the body layer names them here instead of
importing the asset reader (:class:`scanfit.io.assets.MakeHumanAssets` satisfies the protocol
structurally). Units and axes are MakeHuman's: metres, y up, the body faces +z, its left is +x.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np


class BodySource(Protocol):
    """The HM08 base mesh and its rig data (N = 19158 HM08 vertices)."""

    @property
    def vertices(self) -> np.ndarray:
        """(N, 3) float64 rest-pose vertices, metres."""

    @property
    def body_faces(self) -> np.ndarray:
        """(Fq, 4) int64 quads of the ``body`` group."""

    @property
    def body_vertices(self) -> np.ndarray:
        """(Nb,) int64 vertices of the ``body`` group."""

    @property
    def vertex_groups(self) -> dict[str, np.ndarray]:
        """Group name -> (K,) int64 vertex indices (helper geometry included)."""

    @property
    def mirror(self) -> np.ndarray:
        """(N,) int64 vertex mirrored across x = 0; an involution."""

    def joint_cube_centres(self, vertices: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Joint cube name -> (3,) float64 centre, metres (of ``vertices``, default the rest)."""

    def rig(self, name: str = "game_engine") -> dict:
        """Bone name -> bone record of the named rig (``parent`` among its keys)."""

    def skinning_weights(self, name: str = "game_engine") -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Bone name -> ((K,) int64 vertex indices, (K,) float64 weights) of the named rig."""
