"""The front view's work shared by several pallet types (:class:`~appliance.estimator.front_view.FaceViews`):
one rectified class image a plane, each type's region a window of it, the slice's solids followed once, and the
coarse screen of a type's match where several are searched."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from appliance.estimator import front_view, rectangles, slicing
from appliance.estimator.model import PalletModel
from appliance.geometry import PalletPose
from appliance.pallet_types import builtin
from appliance.settings import EstimatorSettings
from tests.test_estimator_steps import view_of, yawed_face


@pytest.fixture(scope="module")
def models() -> tuple[PalletModel, ...]:
    return tuple(PalletModel.build(builtin(n)) for n in ("epal", "epal-long", "cp1"))


def _slices():
    s = EstimatorSettings()
    view = view_of(yawed_face(PalletPose(120.0, 250.0, 2300.0, 14.0)))
    for z0 in (2000.0, 2100.0, 2200.0):
        mask = slicing.slice_mask(view.z, z0, s.slice_depth_mm)
        yield view, mask, z0, s, rectangles.contours(mask)


def _planes(views, view, mask, z0, s, borders, model):
    for box in views.face_boxes(borders, view, z0, model, s):
        for index, plane in enumerate(views.face_planes(view, mask, (z0, box), s)):
            yield (z0, box), index, plane


def test_one_type_window_is_its_own_rectification(models) -> None:
    model = models[0]
    n = 0
    for view, mask, z0, s, borders in _slices():
        views = front_view.FaceViews((model,))
        for key, index, plane in _planes(views, view, mask, z0, s, borders, model):
            a0, b0, nx, ny = front_view.region(plane, model.pallet)
            img, wa0, wb0 = views.window(view, key, index, plane, model)
            own = front_view.rectified(view, math.radians(plane[0]), plane[1], a0, b0, nx, ny)
            assert (wa0, wb0) == (a0, b0) and np.array_equal(img, own)
            n += 1
    assert n > 0


def test_several_types_each_window_is_its_region_of_one_image(models) -> None:
    n = 0
    for view, mask, z0, s, borders in _slices():
        views = front_view.FaceViews(models)
        for key, index, plane in _planes(views, view, mask, z0, s, borders, models[0]):
            for m in models:
                a0, b0, nx, ny = front_view.region(plane, m.pallet)
                img, wa0, wb0 = views.window(view, key, index, plane, m)
                # on the first type's lattice: its own origin for the first type, within half a cell for another
                assert img.shape == (ny, nx)
                assert abs(wa0 - a0) <= front_view.GRID_MM / 2 + 1e-9
                assert abs(wb0 - b0) <= front_view.GRID_MM / 2 + 1e-9
                own = front_view.rectified(view, math.radians(plane[0]), plane[1], wa0, wb0, nx, ny)
                # the same cells rectified alone (float rounding may move a cell on a band's edge)
                assert np.mean(img == own) > 0.995
                n += 1
            assert views._images[(*key, index)][0].base is None     # one image a plane, the windows views of it
    assert n >= 3


def test_shared_search_finds_the_faces_a_search_per_type_finds(models) -> None:
    found = 0
    for view, mask, z0, s, borders in _slices():
        views = front_view.FaceViews(models)
        for m in models:
            boxes = front_view.face_boxes(borders, view, z0, m, s)
            assert views.face_boxes(borders, view, z0, m, s) == boxes
            shared = front_view.find_pallets(view, mask, z0, m, s, boxes, [], views=views)
            alone = front_view.find_pallets(view, mask, z0, m, s, boxes, [])
            assert len(shared) == len(alone)
            found += len(shared)
            for p, q in zip(shared, alone, strict=True):
                for a, b in ((p.left, q.left), (p.right, q.right)):
                    assert np.linalg.norm(a.centre - b.centre) < 10.0
    assert found > 0            # the EPAL face, in each slice


def test_a_window_for_a_type_the_views_were_not_made_for_is_an_error(models) -> None:
    view, mask, z0, s, borders = next(_slices())
    views = front_view.FaceViews(models[:1])
    key, index, plane = next(_planes(views, view, mask, z0, s, borders, models[0]))
    with pytest.raises(ValueError, match="no window of 'cp1'"):
        views.window(view, key, index, plane, models[2])


def test_the_coarse_screen_keeps_the_face_and_one_type_is_never_screened(models) -> None:
    assert not front_view.FaceViews(models[:1]).screens and front_view.FaceViews(models).screens
    best = []
    for view, mask, z0, s, borders in _slices():
        views = front_view.FaceViews(models)
        for key, index, plane in _planes(views, view, mask, z0, s, borders, models[0]):
            img, _, _ = views.window(view, key, index, plane, models[0])
            fine = float(cv2.matchTemplate(img, models[0].front_template[0], cv2.TM_CCORR).max())
            coarse = views.coarse_score(key, index, models[0])
            if fine >= front_view.MIN_MATCH:
                best.append((fine, coarse))
                assert views.promising(key, index, models[0])
    # the EPAL face in each slice: coarsened it scores within 0.1 of its full-resolution score
    assert len(best) >= 3 and all(c is not None and abs(f - c) < 0.1 for f, c in best)
