"""Pallet face geometry: the one source for detector, template and simulator.

A pallet type is a set of axis-aligned boxes in the *pallet frame* of
docs/frames.md (origin at the reference point on the front face, x right,
y down, z into the pallet, mm) plus the pocket geometry the detector scores
against (thesis eq. 3.1/3.2).

The built-in catalogue (:data:`BUILTIN`) describes each pallet once, as boxes in
*body* coordinates (X along the body's first side, W along the second, H up,
all from one corner of the underside); a face is the body seen from its X = 0
side (the face is the W side) or its W = 0 side (the face is the X side), and
its pocket geometry is read off the boxes that lie in the face plane
(:func:`face_pockets`), so template, pockets and simulator render can never
disagree. What each number comes from:

- EPAL / EUR 1 (``epal``, ``epal-long``): EN 13698-1 (1200 × 800 × 144, blocks
  145 × 100 / 145 × 145 × 78, boards 22 mm), as before.
- EUR 6 half pallet (``eur6``: the 600 mm face, ``eur6-long``: the 800 mm
  face): 800 × 600 × 144 (EPAL technical regulations for the EPAL 6; EN 13698-2
  is, to our knowledge, the 1000 × 1200 standard, not the half pallet's). EPAL's own release names
  seven deck boards and six cross / bottom boards, all 21 mm, three bottom
  skids; so blocks are 144 − 3·21 = 81 mm high. *Assumed*: the block
  footprint (145 × 100, the EPAL's) and positions.
- EUR 3 (``eur3``: 1000 mm face, ``eur3-long``: 1200 mm face), the EPAL-built
  1000 × 1200 × 144 block pallet of EN 13698-2 (also the industrial 1200 × 1000
  block pallet of ISO 6780's size list): built like EN 13698-1 (three bottom
  boards along the 1200 mm side, nine blocks 78 mm high, three cross boards,
  boards 22 mm). *Assumed*: block rows at 0-100 / 450-550 / 900-1000 mm.
- EUR 2 (``eur2``: 1000 mm face, ``eur2-long``: 1200 mm face): 1200 × 1000 ×
  162 (EPAL 2). *Assumed*: EN 13698-1 style, 22 mm boards, 96 mm blocks
  (162 − 3·22); the real EPAL 2 has a heavier bottom deck (five boards) that
  could not be sourced.
- CP1 (``cp1``: 1000 mm face, ``cp1-long``: 1200 mm face): 1000 × 1200 × 138;
  CP3 (``cp3``: across its skids, ``cp3-side``: along a skid): 1140 × 1140 ×
  138 (CP "Chemical industry Pallets" specification, PlasticsEurope / VCI,
  edition 6/7: skid pallets, three bottom boards, nine blocks, seven top
  boards, 22 mm boards). Three cross (stringer) boards carry the deck, so blocks
  are 138 − 3·22 = 72 mm high. *Assumed*: block footprint 145 × 100 and the
  board positions.
- GMA 48 × 40 in stringer pallet (``gma``: the 40 in stringer-end face, 2-way;
  ``gma-notched``: the 48 in notched side, 4-way): three 1 3/8 × 3 1/2 × 48 in
  stringers, 5/8 in deck boards; top: two 5 1/2 in end boards and five 3 1/2 in
  boards, bottom: two 5 1/2 in end boards and three 3 1/2 in boards between
  the notches (GMA specification as published by US pallet makers). *Assumed*:
  notches 9 × 1 1/2 in (the usual size), starting at the end boards' inner edge
  (5 1/2 in from each end). Seen from the notched side the pocket is the notch
  plus the floor gap under it: 228.6 wide and 54.0 mm high, with the stringer
  (boxes of part ``"stringer"``) and the deck above it. The face model needs
  nothing more for a notch: its pocket fields are the notch's, and the boxes
  say what closes it above; the height of the deck's underside (104.8 mm)
  enters nothing the estimator computes.
- Plastic four-way block pallet with open bottom (``plastic-block``: the
  1000 mm runner-end face, open to the floor; ``plastic-block-long``: the
  1200 mm runner side, over a 35 mm skid): 1200 × 1000 × 150, the CAD model of
  the real pallet in ``../shared/data/real-tof-plastic-pallet`` (runners 100 /
  120 / 100 wide, blocks 180 / 200 / 180 long, deck 25 mm).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    """Axis-aligned box, min and max corners in the pallet frame (mm)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    part: str = ""


@dataclass(frozen=True)
class PalletType:
    """What the estimator needs to know of a pallet seen from one side."""

    name: str
    face_width_mm: float
    height_mm: float
    length_mm: float
    pocket_width_mm: float
    pocket_height_mm: float
    pocket_bottom_mm: float
    pocket_centres_x_mm: tuple[float, float]
    reference_height_mm: float
    boxes: tuple[Box, ...]

    @property
    def open_bottom(self) -> bool:
        """Pockets open to the floor (U shapes on a rack or on the floor)."""
        return self.pocket_bottom_mm <= 0.0

    @property
    def pocket_centre_distance_mm(self) -> float:
        return abs(self.pocket_centres_x_mm[1] - self.pocket_centres_x_mm[0])

    def y_of_height(self, height_above_underside_mm: float) -> float:
        """Pallet-frame y (down) of a height above the pallet's underside."""
        return self.reference_height_mm - height_above_underside_mm

    def boxes_array(self) -> np.ndarray:
        """Boxes as an (N, 2, 3) array [lo, hi] for vectorised ray casting."""
        return np.array([[b.lo, b.hi] for b in self.boxes], dtype=np.float64)


#: a body box: (part, lo, hi), lo / hi as (X, W, H) in mm from the body's corner (module docstring)
BodyBox = tuple[str, tuple[float, float, float], tuple[float, float, float]]
INCH_MM = 25.4


def _epal_body_boxes() -> list[BodyBox]:
    """EPAL 1200 × 800 × 144 in body coordinates (X along 1200, W along 800, H up)."""
    out = []
    rows_w = [(0.0, 100.0), (327.5, 472.5), (700.0, 800.0)]          # block / bottom board rows
    cols_x = [(0.0, 145.0), (527.5, 672.5), (1055.0, 1200.0)]        # block / cross board columns
    for w0, w1 in rows_w:
        out.append(("bottom_board", (0.0, w0, 0.0), (1200.0, w1, 22.0)))
        for x0, x1 in cols_x:
            out.append(("block", (x0, w0, 22.0), (x1, w1, 100.0)))
    for x0, x1 in cols_x:
        out.append(("cross_board", (x0, 0.0, 100.0), (x1, 800.0, 122.0)))
    for w0, w1 in [(0.0, 145.0), (186.25, 286.25), (327.5, 472.5), (513.75, 613.75), (655.0, 800.0)]:
        out.append(("deck_board", (0.0, w0, 122.0), (1200.0, w1, 144.0)))
    return out


def _spread(span_mm: float, outer_mm: float, inner_mm: float, n_inner: int) -> list[tuple[float, float]]:
    """Boards (or blocks) across ``span_mm``: one ``outer_mm`` wide at each end, ``n_inner`` of ``inner_mm``
    evenly between them (equal gaps)."""
    gap = (span_mm - 2.0 * outer_mm - n_inner * inner_mm) / (n_inner + 1)
    out = [(0.0, outer_mm)]
    for k in range(n_inner):
        a = outer_mm + gap * (k + 1) + inner_mm * k
        out.append((a, a + inner_mm))
    out.append((span_mm - outer_mm, span_mm))
    return out


def _block_body(length_mm: float, width_mm: float, board_mm: float, block_mm: float,
                cols_x: Sequence[tuple[float, float]], rows_w: Sequence[tuple[float, float]],
                deck_w: Sequence[tuple[float, float]]) -> list[BodyBox]:
    """A block pallet built as EN 13698-1 builds the EPAL: bottom boards along X under the block rows, blocks,
    cross boards along W over the block columns, deck boards along X."""
    out: list[BodyBox] = []
    h1, h2, h3 = board_mm, board_mm + block_mm, 2.0 * board_mm + block_mm
    for w0, w1 in rows_w:
        out.append(("bottom_board", (0.0, w0, 0.0), (length_mm, w1, h1)))
        for x0, x1 in cols_x:
            out.append(("block", (x0, w0, h1), (x1, w1, h2)))
    for x0, x1 in cols_x:
        out.append(("cross_board", (x0, 0.0, h2), (x1, width_mm, h3)))
    for w0, w1 in deck_w:
        out.append(("deck_board", (0.0, w0, h3), (length_mm, w1, h3 + board_mm)))
    return out


def _thirds(span_mm: float, outer_mm: float, middle_mm: float) -> list[tuple[float, float]]:
    """Three blocks across ``span_mm``: at both ends and centred."""
    c = span_mm / 2.0
    return [(0.0, outer_mm), (c - middle_mm / 2.0, c + middle_mm / 2.0), (span_mm - outer_mm, span_mm)]


def _eur6_body() -> list[BodyBox]:
    """EUR 6 800 × 600 × 144 (X along 800, W along 600): 21 mm boards, 81 mm blocks (module docstring)."""
    return _block_body(800.0, 600.0, 21.0, 81.0, _thirds(800.0, 145.0, 145.0), _thirds(600.0, 100.0, 100.0),
                       _spread(600.0, 100.0, 60.0, 5))


def _eur3_body() -> list[BodyBox]:
    """EUR 3 1000 × 1200 × 144 (X along 1200, W along 1000): EN 13698-1 construction on the 1000 × 1200 base."""
    return _block_body(1200.0, 1000.0, 22.0, 78.0, _thirds(1200.0, 145.0, 145.0), _thirds(1000.0, 100.0, 100.0),
                       _spread(1000.0, 145.0, 100.0, 5))


def _eur2_body() -> list[BodyBox]:
    """EUR 2 1200 × 1000 × 162 (X along 1200, W along 1000): 22 mm boards, 96 mm blocks (assumed)."""
    return _block_body(1200.0, 1000.0, 22.0, 96.0, _thirds(1200.0, 145.0, 145.0), _thirds(1000.0, 100.0, 100.0),
                       _spread(1000.0, 145.0, 100.0, 5))


def _cp_body(length_mm: float, width_mm: float) -> list[BodyBox]:
    """A CP skid pallet, 138 mm (X along the skids): 22 mm boards, 72 mm blocks, seven top boards."""
    return _block_body(length_mm, width_mm, 22.0, 72.0, _thirds(length_mm, 145.0, 145.0),
                       _thirds(width_mm, 100.0, 100.0), _spread(width_mm, 145.0, 100.0, 5))


def _cp1_body() -> list[BodyBox]:
    """CP1 1000 × 1200 × 138 (X along the 1200 mm skids, W along 1000)."""
    return _cp_body(1200.0, 1000.0)


def _cp3_body() -> list[BodyBox]:
    """CP3 1140 × 1140 × 138 (X along the skids)."""
    return _cp_body(1140.0, 1140.0)


def _gma_body() -> list[BodyBox]:
    """GMA 48 × 40 in stringer pallet (X along the 48 in stringers, W along 40 in), in mm (module docstring)."""
    i = INCH_MM
    length, width, board, s_w, s_h = 48.0 * i, 40.0 * i, 0.625 * i, 1.375 * i, 3.5 * i
    notch_h = 1.5 * i
    notches = [(5.5 * i, 14.5 * i), (33.5 * i, 42.5 * i)]
    top = board + s_h
    out: list[BodyBox] = []
    for x0, x1 in [(0.0, 5.5 * i), (14.5 * i, 18.0 * i), (22.25 * i, 25.75 * i), (30.0 * i, 33.5 * i),
                   (42.5 * i, length)]:
        out.append(("bottom_board", (x0, 0.0, 0.0), (x1, width, board)))
    for w0 in (0.0, (width - s_w) / 2.0, width - s_w):
        # the stringer between and beside its notches (the walls of the notch pockets), and over each notch
        edges = [0.0] + [e for n in notches for e in n] + [length]
        for k in range(0, len(edges), 2):
            out.append(("block", (edges[k], w0, board), (edges[k + 1], w0 + s_w, top)))
        for x0, x1 in notches:
            out.append(("stringer", (x0, w0, board + notch_h), (x1, w0 + s_w, top)))
    for x0, x1 in _spread(length, 5.5 * i, 3.5 * i, 5):
        out.append(("deck_board", (x0, 0.0, top), (x1, width, top + board)))
    return out


def _plastic_block_body() -> list[BodyBox]:
    """The plastic four-way pallet of the real ToF recording, 1200 × 1000 × 150 (X along 1200, W along 1000):
    three runners (a 35 mm skid and three blocks up to 125 mm), a 25 mm deck (its folder README's CAD)."""
    out: list[BodyBox] = []
    for w0, w1 in [(0.0, 100.0), (440.0, 560.0), (900.0, 1000.0)]:
        out.append(("bottom_board", (0.0, w0, 0.0), (1200.0, w1, 35.0)))
        for x0, x1 in [(0.0, 180.0), (500.0, 700.0), (1020.0, 1200.0)]:
            out.append(("block", (x0, w0, 35.0), (x1, w1, 125.0)))
    out.append(("deck", (0.0, 0.0, 125.0), (1200.0, 1000.0, 150.0)))
    return out


def _body_size(body: Sequence[BodyBox]) -> tuple[float, float, float]:
    """(X, W, H) extent of a body."""
    return (max(hi[0] for _, _, hi in body), max(hi[1] for _, _, hi in body), max(hi[2] for _, _, hi in body))


def _view_boxes(body: list, view: str, ref_height: float, length_mm: float = 1200.0,
                width_mm: float = 800.0) -> tuple[Box, ...]:
    """Map body boxes to the pallet frame for a camera facing the given side (``length_mm`` / ``width_mm``:
    the body's X / W extent)."""
    boxes = []
    half_w, half_x = width_mm / 2.0, length_mm / 2.0
    for part, lo, hi in body:
        (X0, W0, H0), (X1, W1, H1) = lo, hi
        if view == "short":          # face at X = 0, camera looks along +X
            x0, x1 = half_w - W1, half_w - W0
            z0, z1 = X0, X1
        else:                        # face at W = 0, camera looks along +W
            x0, x1 = X0 - half_x, X1 - half_x
            z0, z1 = W0, W1
        boxes.append(Box((x0, ref_height - H1, z0), (x1, ref_height - H0, z1), part))
    return tuple(boxes)


@dataclass(frozen=True)
class Opening:
    """A pocket opening in a face: x from the face's centre (camera's x, mm), heights above the underside."""

    x0_mm: float
    x1_mm: float
    bottom_mm: float
    top_mm: float

    @property
    def width_mm(self) -> float:
        return self.x1_mm - self.x0_mm

    @property
    def height_mm(self) -> float:
        return self.top_mm - self.bottom_mm


def face_openings(rects: Sequence[tuple[float, float, float, float]], face_width_mm: float,
                  height_mm: float) -> list[Opening]:
    """The openings of a face: the empty regions of the face plane closed left, right and above by its
    rectangles (x0, x1, h0, h1: x from the face's centre, heights above the underside) and below by a
    rectangle or the floor, largest first. Exact: the plane is cut at every rectangle edge, so each cell
    is wholly solid or wholly empty. ValueError for an opening that is not a rectangle (the pocket model is
    one rectangle per pocket)."""
    half = face_width_mm / 2.0
    xs = sorted({-half, half, *(min(max(v, -half), half) for r in rects for v in r[:2])})
    hs = sorted({0.0, height_mm, *(min(max(v, 0.0), height_mm) for r in rects for v in r[2:])})
    nx, nh = len(xs) - 1, len(hs) - 1
    solid = np.zeros((nx, nh), dtype=bool)
    for i in range(nx):
        xc = (xs[i] + xs[i + 1]) / 2.0
        for j in range(nh):
            hc = (hs[j] + hs[j + 1]) / 2.0
            solid[i, j] = any(r[0] < xc < r[1] and r[2] < hc < r[3] for r in rects)
    seen = np.zeros_like(solid)
    out: list[Opening] = []
    for i0 in range(nx):
        for j0 in range(nh):
            if solid[i0, j0] or seen[i0, j0]:
                continue
            stack, cells = [(i0, j0)], []
            seen[i0, j0] = True
            while stack:
                i, j = stack.pop()
                cells.append((i, j))
                for a, b in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
                    if 0 <= a < nx and 0 <= b < nh and not solid[a, b] and not seen[a, b]:
                        seen[a, b] = True
                        stack.append((a, b))
            ii, jj = [c[0] for c in cells], [c[1] for c in cells]
            if min(ii) == 0 or max(ii) == nx - 1 or max(jj) == nh - 1:
                continue                                    # open to the side or the top: not a pocket
            if len(cells) != (max(ii) - min(ii) + 1) * (max(jj) - min(jj) + 1):
                raise ValueError(f"an opening at x {xs[min(ii)]:.1f}..{xs[max(ii) + 1]:.1f} mm is not a rectangle")
            out.append(Opening(xs[min(ii)], xs[max(ii) + 1], hs[min(jj)], hs[max(jj) + 1]))
    return sorted(out, key=lambda o: (-o.width_mm * o.height_mm, o.x0_mm))


def face_pockets(name: str, body: Sequence[BodyBox], view: str) -> PalletType:
    """The pallet type of ``body`` seen from ``view`` ("short": its X = 0 face, "long": its W = 0 face), its
    pocket geometry read off the face plane: the two largest openings (:func:`face_openings`), which must be
    alike (one pocket width and height per type). The reference height is their middle."""
    length, width, height = _body_size(body)
    face_width, depth = (width, length) if view == "short" else (length, width)
    frame = _view_boxes(list(body), view, 0.0, length, width)
    rects = [(b.lo[0], b.hi[0], -b.hi[1], -b.lo[1]) for b in frame if abs(b.lo[2]) < 1e-6]
    openings = face_openings(rects, face_width, height)
    if len(openings) < 2:
        raise ValueError(f"pallet type {name!r}: {len(openings)} pocket opening(s) in its face, need 2")
    left, right = sorted(openings[:2], key=lambda o: o.x0_mm)
    if (abs(left.width_mm - right.width_mm) > 1e-6 or left.bottom_mm != right.bottom_mm
            or left.top_mm != right.top_mm):
        raise ValueError(f"pallet type {name!r}: its two pockets differ ({left} vs {right})")
    ref = left.bottom_mm + left.height_mm / 2.0
    return PalletType(
        name=name, face_width_mm=face_width, height_mm=height, length_mm=depth,
        pocket_width_mm=left.width_mm, pocket_height_mm=left.height_mm, pocket_bottom_mm=left.bottom_mm,
        pocket_centres_x_mm=((left.x0_mm + left.x1_mm) / 2.0, (right.x0_mm + right.x1_mm) / 2.0),
        reference_height_mm=ref, boxes=_view_boxes(list(body), view, ref, length, width),
    )


def epal() -> PalletType:
    """EPAL/EUR seen from its 800 mm side: pockets 227.5 × 100, open to the floor."""
    return face_pockets("epal", _epal_body_boxes(), "short")


def epal_long() -> PalletType:
    """EPAL/EUR seen from its 1200 mm side: pockets 382.5 × 100 above the bottom board.

    Between the blocks nothing closes the opening at 100–122 mm (the cross
    boards run across the 800 mm width and show only above the blocks), so the
    opening is the 22 mm bottom board's top to the deck's underside: 100 mm,
    the EPAL entry height on all four sides, and its middle is 72 mm above
    the underside. (An earlier spec said 78 mm / 61 mm, counting the block
    height only; the boxes below are the geometry, see docs/frames.md.)
    """
    return face_pockets("epal-long", _epal_body_boxes(), "long")


def face_problems(face_width_mm: float, height_mm: float, length_mm: float, block_x_mm: Sequence[Sequence[float]],
                  pocket_height_mm: float, pocket_bottom_mm: float = 0.0) -> list[tuple[str, str]]:
    """Why a pallet given by :func:`custom`'s arguments (but its name) cannot be one: (the argument at fault,
    the reason) for each problem, empty when it can be. :func:`custom` raises the first as its ValueError; the
    config check reports each against its ``[pallet.custom.NAME]`` key. (``length_mm`` constrains nothing
    else; the config checks it, like every length, to be > 0.)"""
    problems = []
    blocks = sorted((float(a), float(b)) for a, b in block_x_mm)
    if len(blocks) < 3:
        problems.append(("block_x_mm", f"needs at least 3 blocks, got {len(blocks)}"))
    elif any(b <= a for a, b in blocks) or any(blocks[i][1] > blocks[i + 1][0] for i in range(len(blocks) - 1)):
        problems.append(("block_x_mm", "blocks must have positive width and not overlap"))
    elif blocks[0][0] < 0 or blocks[-1][1] > face_width_mm:
        problems.append(("block_x_mm", f"blocks must lie within the face width {face_width_mm}"))
    top = pocket_bottom_mm + pocket_height_mm
    if not 0 <= pocket_bottom_mm < top < height_mm:
        problems.append(("pocket_height_mm", f"pocket must lie below the deck top ({height_mm} mm)"))
    return problems


def custom(name: str, face_width_mm: float, height_mm: float, length_mm: float,
           block_x_mm: Sequence[Sequence[float]], pocket_height_mm: float,
           pocket_bottom_mm: float = 0.0) -> PalletType:
    """A pallet described by its face: blocks (left, right edges from the face's
    left end), a pocket opening from ``pocket_bottom_mm`` to
    ``pocket_bottom_mm + pocket_height_mm`` above the underside, a deck above
    and, when ``pocket_bottom_mm`` > 0, a bottom board below. The two pockets
    are the openings between the first and second and the second and last
    blocks. Raises ValueError for geometry that cannot be a pallet (the first
    of :func:`face_problems`).
    """
    problems = face_problems(face_width_mm, height_mm, length_mm, block_x_mm, pocket_height_mm, pocket_bottom_mm)
    if problems:
        raise ValueError(f"pallet type {name!r}: {problems[0][1]}")
    blocks = sorted((float(a), float(b)) for a, b in block_x_mm)
    top = pocket_bottom_mm + pocket_height_mm
    ref = pocket_bottom_mm + pocket_height_mm / 2.0
    half = face_width_mm / 2.0
    boxes = [Box((a - half, ref - top, 0.0), (b - half, ref - pocket_bottom_mm, length_mm), "block")
             for a, b in blocks]
    boxes.append(Box((-half, ref - height_mm, 0.0), (half, ref - top, length_mm), "deck"))
    if pocket_bottom_mm > 0:
        boxes.append(Box((-half, ref - pocket_bottom_mm, 0.0), (half, ref, length_mm), "bottom_board"))
    # The two fork pockets are the openings either side of the middle block.
    mid = len(blocks) // 2
    left = (blocks[mid - 1][1], blocks[mid][0])
    right = (blocks[mid][1], blocks[mid + 1][0])
    widths = (left[1] - left[0], right[1] - right[0])
    return PalletType(
        name=name, face_width_mm=face_width_mm, height_mm=height_mm, length_mm=length_mm,
        pocket_width_mm=sum(widths) / 2.0, pocket_height_mm=pocket_height_mm,
        pocket_bottom_mm=pocket_bottom_mm,
        pocket_centres_x_mm=((left[0] + left[1]) / 2 - half, (right[0] + right[1]) / 2 - half),
        reference_height_mm=ref, boxes=tuple(boxes),
    )


def _catalogue_face(name: str, body: Callable[[], list[BodyBox]], view: str) -> Callable[[], PalletType]:
    """A built-in type's factory: ``body`` seen from ``view`` (:func:`face_pockets`), named ``name``."""
    def make() -> PalletType:
        return face_pockets(name, body(), view)
    make.__name__ = name.replace("-", "_")
    make.__doc__ = f"{name}, seen from its {view} side (face_pockets): {body.__doc__}"
    return make


#: the built-in types by name, each a factory (``[pallet] type`` and the PLC's pallet type index, in this order)
BUILTIN: dict[str, Callable[[], PalletType]] = {
    "epal": epal, "epal-long": epal_long,
    "eur6": _catalogue_face("eur6", _eur6_body, "short"),
    "eur6-long": _catalogue_face("eur6-long", _eur6_body, "long"),
    "eur3": _catalogue_face("eur3", _eur3_body, "short"),
    "eur3-long": _catalogue_face("eur3-long", _eur3_body, "long"),
    "eur2": _catalogue_face("eur2", _eur2_body, "short"),
    "eur2-long": _catalogue_face("eur2-long", _eur2_body, "long"),
    "cp1": _catalogue_face("cp1", _cp1_body, "short"),
    "cp1-long": _catalogue_face("cp1-long", _cp1_body, "long"),
    "cp3": _catalogue_face("cp3", _cp3_body, "short"),
    "cp3-side": _catalogue_face("cp3-side", _cp3_body, "long"),
    "gma": _catalogue_face("gma", _gma_body, "short"),
    "gma-notched": _catalogue_face("gma-notched", _gma_body, "long"),
    "plastic-block": _catalogue_face("plastic-block", _plastic_block_body, "short"),
    "plastic-block-long": _catalogue_face("plastic-block-long", _plastic_block_body, "long"),
}


def builtin(name: str) -> PalletType:
    """A built-in pallet type by name; KeyError lists the known names."""
    try:
        return BUILTIN[name]()
    except KeyError:
        raise KeyError(f"unknown pallet type {name!r}; built in: {', '.join(sorted(BUILTIN))}") from None
