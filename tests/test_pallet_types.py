"""Pallet geometry: each built-in type's dimensions (EN 13698-1 EPAL, EUR 6 / EUR 3 / EUR 2, CP1 / CP3, GMA, the
plastic block pallet) recovered from the boxes themselves, and every face's pockets as the boxes leave them."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.pallet_types import (
    BUILTIN,
    INCH_MM,
    Opening,
    builtin,
    custom,
    epal,
    epal_long,
    face_openings,
    face_problems,
)


def _solid(boxes: np.ndarray, x: float, y: float, z: float = 1.0) -> bool:
    lo, hi = boxes[:, 0], boxes[:, 1]
    p = np.array([x, y, z])
    return bool(np.any(np.all((p >= lo) & (p <= hi), axis=1)))


def _open_run(solid: list[bool], values: np.ndarray, start: float) -> tuple[float, float]:
    """Extent of the contiguous empty run of ``values`` that contains ``start``."""
    i = int(np.argmin(abs(values - start)))
    assert not solid[i]
    lo = hi = i
    while lo > 0 and not solid[lo - 1]:
        lo -= 1
    while hi < len(values) - 1 and not solid[hi + 1]:
        hi += 1
    step = float(values[1] - values[0])
    return float(values[lo]), float(values[hi] + step)


def _opening_width(boxes: np.ndarray, y: float, x_start: float) -> float:
    xs = np.arange(-700.0, 700.0, 0.25)
    lo, hi = _open_run([_solid(boxes, x, y) for x in xs], xs, x_start)
    return hi - lo


def test_epal_overall_size() -> None:
    b = epal().boxes_array()
    size = b[:, 1].max(0) - b[:, 0].min(0)
    assert size == pytest.approx([800.0, 144.0, 1200.0])


@pytest.mark.parametrize("factory, width, height, ref", [(epal, 227.5, 100.0, 50.0), (epal_long, 382.5, 100.0, 72.0)])
def test_pockets_as_the_boxes_leave_them(factory, width: float, height: float, ref: float) -> None:
    p = factory()
    b = p.boxes_array()
    for cx in p.pocket_centres_x_mm:
        assert _opening_width(b, 0.0, cx) == pytest.approx(width, abs=0.5)
        assert not _solid(b, cx, 0.0)  # the reference height is inside the pocket
    # the pocket opening is symmetric about the reference point vertically
    ys = np.arange(-120.0, 100.0, 0.25)
    top, bottom = _open_run([_solid(b, p.pocket_centres_x_mm[0], y) for y in ys], ys, 0.0)
    if p.open_bottom:  # open to the floor: the run continues below the pallet's underside (y = ref)
        bottom = min(bottom, ref)
    assert bottom - top == pytest.approx(height, abs=0.5)
    assert (top + bottom) / 2 == pytest.approx(0.0, abs=0.5)
    assert p.reference_height_mm == ref
    assert p.open_bottom == (factory is epal)


def test_custom_plastic_pallet_from_its_readme() -> None:
    p = custom("plastic", 1000, 150, 1200, [(0, 100), (440, 560), (900, 1000)], 125)
    assert p.pocket_width_mm == 340 and p.pocket_centres_x_mm == (-230.0, 230.0)
    assert p.open_bottom


def test_custom_refuses_impossible_geometry() -> None:
    with pytest.raises(ValueError, match="overlap"):
        custom("x", 1000, 150, 1200, [(0, 500), (400, 560), (900, 1000)], 125)
    with pytest.raises(ValueError, match="deck"):
        custom("x", 1000, 150, 1200, [(0, 100), (440, 560), (900, 1000)], 160)


def test_face_problems_name_the_argument_at_fault() -> None:
    blocks = [(0, 100), (440, 560), (900, 1000)]
    assert face_problems(1000, 150, 1200, blocks, 125) == []
    assert face_problems(1000, 150, 1200, [(0, 500), (400, 560), (900, 1000)], 160) == [
        ("block_x_mm", "blocks must have positive width and not overlap"),
        ("pocket_height_mm", "pocket must lie below the deck top (150 mm)")]
    assert face_problems(900, 150, 1200, blocks, 125) == [
        ("block_x_mm", "blocks must lie within the face width 900")]
    assert face_problems(1000, 150, 1200, blocks[:2], 125) == [("block_x_mm", "needs at least 3 blocks, got 2")]
    # custom() raises the first, as it always has
    with pytest.raises(ValueError, match=r"^pallet type 'x': blocks must have positive width and not overlap$"):
        custom("x", 1000, 150, 1200, [(0, 500), (400, 560), (900, 1000)], 160)


def test_builtin_names() -> None:
    assert builtin("epal-long").face_width_mm == 1200
    with pytest.raises(KeyError, match=r"built in: cp1, cp1-long, .*epal, epal-long, .*gma, gma-notched"):
        builtin("gitterbox")
    assert list(BUILTIN)[:2] == ["epal", "epal-long"]           # the PLC's pallet type indices 0 and 1 stay
    assert all(builtin(name).name == name for name in BUILTIN)


IN = INCH_MM
#: (face width, height, depth) of each built-in face, mm, as its standard gives the pallet (module docstring)
STANDARD_SIZE = {
    "epal": (800, 144, 1200), "epal-long": (1200, 144, 800),                 # EN 13698-1
    "eur6": (600, 144, 800), "eur6-long": (800, 144, 600),                   # EPAL 6 half pallet
    "eur3": (1000, 144, 1200), "eur3-long": (1200, 144, 1000),               # EN 13698-2 / EPAL 3
    "eur2": (1000, 162, 1200), "eur2-long": (1200, 162, 1000),               # EPAL 2
    "cp1": (1000, 138, 1200), "cp1-long": (1200, 138, 1000),                 # CP specification
    "cp3": (1140, 138, 1140), "cp3-side": (1140, 138, 1140),
    "gma": (40 * IN, 4.75 * IN, 48 * IN), "gma-notched": (48 * IN, 4.75 * IN, 40 * IN),
    "plastic-block": (1000, 150, 1200), "plastic-block-long": (1200, 150, 1000),   # the ToF recording's CAD
}
#: (pocket width, height, bottom) of each face: the openings its construction leaves (module docstring)
POCKETS = {
    "epal": (227.5, 100, 0), "epal-long": (382.5, 100, 22),
    "eur6": (150, 102, 0), "eur6-long": (182.5, 102, 21),
    "eur3": (350, 100, 0), "eur3-long": (382.5, 100, 22),
    "eur2": (350, 118, 0), "eur2-long": (382.5, 118, 22),
    "cp1": (350, 94, 0), "cp1-long": (382.5, 94, 22),
    "cp3": (420, 94, 0), "cp3-side": (352.5, 94, 22),
    "gma": ((40 - 3 * 1.375) / 2 * IN, 3.5 * IN, 0.625 * IN),            # between the stringers, over the board
    "gma-notched": (9 * IN, (0.625 + 1.5) * IN, 0),                      # the notch and the floor gap under it
    "plastic-block": (340, 125, 0), "plastic-block-long": (320, 90, 35),   # the folder README's openings
}


def test_the_catalogue_is_every_builtin() -> None:
    assert set(STANDARD_SIZE) == set(BUILTIN) == set(POCKETS)


@pytest.mark.parametrize("name", sorted(STANDARD_SIZE))
def test_overall_size_is_the_standards(name: str) -> None:
    p = builtin(name)
    b = p.boxes_array()
    size = b[:, 1].max(0) - b[:, 0].min(0)
    face, height, depth = STANDARD_SIZE[name]
    assert size == pytest.approx([face, height, depth], abs=1e-6)
    assert (p.face_width_mm, p.height_mm, p.length_mm) == pytest.approx((face, height, depth), abs=1e-6)
    assert b[:, 0, 0].min() == pytest.approx(-face / 2) and b[:, 0, 2].min() == 0.0    # the face is centred at z = 0


@pytest.mark.parametrize("name", sorted(POCKETS))
def test_every_face_has_the_pockets_its_boxes_leave(name: str) -> None:
    """The derived pocket numbers against the construction, and against the boxes sampled on a 0.25 mm grid."""
    p = builtin(name)
    width, height, bottom = POCKETS[name]
    assert (p.pocket_width_mm, p.pocket_height_mm, p.pocket_bottom_mm) == pytest.approx((width, height, bottom))
    assert p.reference_height_mm == pytest.approx(bottom + height / 2)
    assert p.pocket_centres_x_mm[0] == pytest.approx(-p.pocket_centres_x_mm[1])
    b = p.boxes_array()
    ys = np.arange(-p.height_mm, p.reference_height_mm + 60.0, 0.25)
    for cx in p.pocket_centres_x_mm:
        assert _opening_width(b, 0.0, cx) == pytest.approx(width, abs=0.5)
        top, low = _open_run([_solid(b, cx, y) for y in ys], ys, 0.0)
        if p.open_bottom:                      # the run goes on below the underside (y = reference height)
            low = min(low, p.reference_height_mm)
        assert low - top == pytest.approx(height, abs=0.5)
        assert _solid(b, cx, top - 1.0)        # closed above (a deck, a cross board, a stringer over a notch)


def test_epal_numbers_are_unchanged() -> None:
    """The catalogue's derivation gives the EPAL exactly the numbers it always had (goldens depend on them)."""
    a, b = epal(), epal_long()
    assert (a.pocket_width_mm, a.pocket_height_mm, a.pocket_bottom_mm, a.pocket_centres_x_mm,
            a.reference_height_mm) == (227.5, 100.0, 0.0, (-186.25, 186.25), 50.0)
    assert (b.pocket_width_mm, b.pocket_height_mm, b.pocket_bottom_mm, b.pocket_centres_x_mm,
            b.reference_height_mm) == (382.5, 100.0, 22.0, (-263.75, 263.75), 72.0)
    assert a.boxes[0].lo == (300.0, 28.0, 0.0) and a.boxes[0].hi == (400.0, 50.0, 1200.0)
    assert len(a.boxes) == len(b.boxes) == 20


def test_gma_notched_pocket_is_a_low_notch_under_the_stringer() -> None:
    """Seen from its 48 in side the pocket is a notch cut into the stringer's bottom: above it the stringer goes on
    in the face plane up to the deck, so the pocket is lower than the stringer (not a full-height opening)."""
    p = builtin("gma-notched")
    b = p.boxes_array()
    deck_underside_y = p.y_of_height((0.625 + 3.5) * IN)
    pocket_top_y = p.y_of_height(p.pocket_height_mm)
    for cx in p.pocket_centres_x_mm:
        over = [box for box in p.boxes if box.lo[2] == 0.0 and box.lo[0] <= cx <= box.hi[0]
                and box.hi[1] <= pocket_top_y + 1e-6]
        assert {box.part for box in over} >= {"stringer", "deck_board"}
        assert all(_solid(b, cx, y) for y in np.linspace(deck_underside_y + 1.0, pocket_top_y - 1.0, 20))
    assert p.pocket_height_mm < 0.6 * (0.625 + 3.5) * IN and p.open_bottom     # 54 of the 105 mm under the deck
    assert p.pocket_centre_distance_mm == pytest.approx(28 * IN)
    # the stringer-end face of the same body is the 2-way face: full-height openings between the stringers
    end = builtin("gma")
    assert end.pocket_height_mm == pytest.approx(3.5 * IN) and not end.open_bottom


def test_plastic_block_is_the_real_recordings_custom_type() -> None:
    """The built-in plastic block pallet seen from its runner ends is the custom type the ToF recording's config
    writes out by hand (tests/data/real/real-tof-plastic-pallet.toml)."""
    p, c = builtin("plastic-block"), custom("plastic", 1000, 150, 1200, [(0, 100), (440, 560), (900, 1000)], 125)
    for field in ("face_width_mm", "height_mm", "length_mm", "pocket_width_mm", "pocket_height_mm",
                  "pocket_bottom_mm", "pocket_centres_x_mm", "reference_height_mm"):
        assert getattr(p, field) == pytest.approx(getattr(c, field)), field


def test_face_openings_are_exact_and_refuse_what_is_not_a_rectangle() -> None:
    # two blocks and a deck on a 300 mm face: one opening between them, open to the floor
    rects = [(-150, -50, 0, 80), (50, 150, 0, 80), (-150, 150, 80, 100)]
    assert face_openings(rects, 300, 100) == [Opening(-50, 50, 0, 80)]
    # an L-shaped opening (a step in one block) is not one pocket rectangle
    with pytest.raises(ValueError, match="not a rectangle"):
        face_openings([*rects, (-50, -20, 40, 80)], 300, 100)
    # a gap open to the top (between deck board ends) is no pocket
    assert face_openings([(-150, -50, 0, 100), (50, 150, 0, 100)], 300, 100) == []
