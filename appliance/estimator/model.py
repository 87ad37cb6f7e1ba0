"""The pallet model: every structure the steps derive from a pallet type, built once per type.

The steps read the pallet type's boxes through structures derived from them: the
templates (step 8, at the quality gate's and ICP's two spacings), the face's
front rectangles and their distance grid and corners (step 9b), the face pattern
and its packed window tables (step 9c), the walls' boxes and faces and the grid
cells off the face (step 9d), the pocket check's samples (step 10b), the front
view's face template (step 4b) and the pockets' wall depth (step 4). A
:class:`PalletModel` holds them all, built eagerly by :meth:`PalletModel.build`;
each step module keeps the function that computes its structure from a
:class:`~appliance.pallet_types.PalletType`, and its step functions take the
model. Switching the pallet type is building another model: nothing derived from
the old type can outlive it.

The arrays are read-only (they are shared by every frame). The one thing a model
learns while it is used is which wall faces a camera sees from where
(:func:`~appliance.estimator.walls.turned_faces`), a bounded memo it owns.
"""

from __future__ import annotations

import types
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from appliance.estimator import face_align, face_plane, front_view, pocket_check, pockets, refine, template, walls
from appliance.estimator.face_align import FacePattern, WindowTables
from appliance.estimator.template import Template, build_template
from appliance.estimator.walls import TurnedFaces
from appliance.pallet_types import PalletType


@dataclass(frozen=True, eq=False)
class PalletModel:
    """What the estimator's steps know of one pallet type (see the module's notes)."""

    #: the pallet type itself, for its plain dimensions
    pallet: PalletType
    #: the template at ``template.SPACING_MM`` (the quality gate), ``refine.TEMPLATE_SPACING_MM`` (ICP's last
    #: iterations) and ``refine.COARSE_TEMPLATE_SPACING_MM`` (its first ones)
    template: Template
    icp_template: Template
    icp_coarse: Template
    #: the box faces in the front plane, (N, 4) x0, x1, y0, y1 (:func:`~appliance.estimator.face_plane.face_rects`)
    face_rects: np.ndarray
    #: their union's distance grid (:func:`~appliance.estimator.face_plane.face_grid`)
    face_grid: tuple[np.ndarray, float, float]
    #: the face box's corners, 20 mm out (:func:`~appliance.estimator.face_plane.face_corners`)
    face_corners: np.ndarray
    #: the face alignment's pattern and the packed window tables of its searches, by (axis, n, step)
    face_pattern: FacePattern
    face_windows: Mapping[tuple[int, int, int], WindowTables]
    #: the front view's face template at its grid (:func:`~appliance.estimator.front_view.face_template`)
    front_template: tuple[np.ndarray, float, float]
    #: the pocket check's samples (:func:`~appliance.estimator.pocket_check.samples`)
    pocket_samples: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    #: whether the front view's face template cannot tell the pallet from a wall or from itself shifted by a pocket
    #: pitch (:func:`~appliance.estimator.front_view.blind`: a GMA's notches, its sparse stringer ends): then every
    #: candidate must show its pockets
    pockets_must_show: bool
    #: how deep the pockets' side walls reach (:func:`~appliance.estimator.pockets.wall_depth_mm`)
    wall_depth_mm: float
    #: the walls' ray-cast boxes, their faces in planes x = const and the face-grid cells off the face
    wall_boxes: tuple[np.ndarray, np.ndarray]
    wall_faces: np.ndarray
    off_face_grid: np.ndarray
    #: the wall faces turned to a camera, by the bytes of their mask (filled as cameras are met; bounded by
    #: :data:`~appliance.estimator.walls.TURNED_SETS_KEPT`)
    turned_faces: dict[bytes, TurnedFaces | None]

    @classmethod
    def build(cls, pallet: PalletType) -> PalletModel:
        """Every structure of ``pallet`` (~70 ms for an EPAL, most of it the three templates)."""
        grid = face_plane.face_grid(pallet)
        pattern = face_align.face_pattern(pallet)
        model = cls(
            pallet=pallet,
            template=build_template(pallet, template.SPACING_MM),
            icp_template=build_template(pallet, refine.TEMPLATE_SPACING_MM),
            icp_coarse=build_template(pallet, refine.COARSE_TEMPLATE_SPACING_MM),
            face_rects=face_plane.face_rects(pallet),
            face_grid=grid,
            face_corners=face_plane.face_corners(pallet),
            face_pattern=pattern,
            face_windows=types.MappingProxyType(face_align.window_tables(pattern)),
            front_template=front_view.face_template(pallet),
            pocket_samples=pocket_check.samples(pallet),
            pockets_must_show=front_view.blind(pallet, front_view.face_template(pallet)[0]),
            wall_depth_mm=pockets.wall_depth_mm(pallet),
            wall_boxes=walls.wall_boxes(pallet),
            wall_faces=walls.wall_faces(pallet),
            off_face_grid=walls.off_face_grid(grid),
            turned_faces={},
        )
        for array in model.arrays():
            array.setflags(write=False)
        return model

    def template_at(self, spacing_mm: float) -> Template:
        """The model's template at one of its three spacings (KeyError for another)."""
        by_spacing = {template.SPACING_MM: self.template, refine.TEMPLATE_SPACING_MM: self.icp_template,
                      refine.COARSE_TEMPLATE_SPACING_MM: self.icp_coarse}
        return by_spacing[spacing_mm]

    def arrays(self) -> Iterator[np.ndarray]:
        """Every numpy array of the built structures (not of the turned-faces memo)."""
        for name in self.__dataclass_fields__:
            if name not in ("pallet", "turned_faces"):
                yield from _arrays_in(getattr(self, name))


def _arrays_in(value: Any) -> Iterator[np.ndarray]:
    """The numpy arrays in a structure of tuples, mappings and dataclasses (a template)."""
    if isinstance(value, np.ndarray):
        yield value
    elif isinstance(value, tuple):
        for item in value:
            yield from _arrays_in(item)
    elif isinstance(value, Mapping):
        for item in value.values():
            yield from _arrays_in(item)
    elif isinstance(value, Template):
        yield value.points
        yield value.normals
