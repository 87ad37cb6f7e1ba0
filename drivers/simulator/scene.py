"""Scenes for the simulated D415: yaw-oriented boxes standing in a ground frame, plus a floor.

The *ground frame* is the level frame of docs/frames.md moved down onto the
floor: origin on the floor directly below the camera's optical centre, x right,
y down (gravity), z forward and horizontal. The floor is the plane y = 0 and
everything above it has negative y. Keeping the scene in this frame means the
camera mount (height, pitch, roll) is all the renderer needs to see it, and a
camera driving forward is the scene shifted backwards (:meth:`Scene.shifted`).

Boxes only rotate about gravity: pallets, loads, racks, walls and clutter all
stand on the floor, so yaw is the one orientation a warehouse scene needs. The
one exception is a pallet tilted by something under one side (a stray board):
its boxes are :class:`TiltedBox` es, turned by the pallet's pitch and roll too.
A pallet can also be damaged (:class:`Damage`, applied to its type's boxes) and
be of another material than wood (``SceneBox.material``, which only the D4xx
sensor model reads: depth from :func:`~drivers.simulator.render.render_depth_mm`
does not depend on it).
Pallet geometry comes from :mod:`appliance.pallet_types` and is never re-typed
here; loads and rack parts are placed relative to the pallet frame so that
overhangs are exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from appliance.geometry import Mount, PalletPose, level_to_camera_pose, rot_x, rot_y, rot_z
from appliance.pallet_types import Box, PalletType, epal

Vec3 = tuple[float, float, float]
#: What a box is made of (``SceneBox.material``); ``render.MATERIALS`` numbers them (its id 0 is "no surface").
#: The D4xx sensor model (d4xx.py) uses it for what a stereo camera does on each surface: dark wood and black
#: plastic return little texture and light (holes), stretch film is shiny and partly transparent, metal reflects.
BOX_MATERIALS = ("wood", "dark-wood", "black-plastic", "film", "metal", "floor", "wall")


@dataclass(frozen=True)
class SceneBox:
    """A box ``lo``..``hi`` in a local frame turned by ``yaw_deg`` about gravity and moved to ``origin``.

    ``yaw_deg`` follows :class:`appliance.geometry.PalletPose`: local x maps to
    (cos, 0, -sin) in the ground frame, so a box defined in a pallet frame with
    that pallet's yaw and reference point as origin lands exactly on the pallet.
    """

    lo: Vec3
    hi: Vec3
    yaw_deg: float = 0.0
    origin: Vec3 = (0.0, 0.0, 0.0)
    label: str = ""
    #: what the surface is made of, one of ``render.MATERIALS`` (the D4xx model's fill rate and noise depend on it)
    material: str = "wood"

    def __post_init__(self) -> None:
        if any(h <= lo for lo, h in zip(self.lo, self.hi, strict=True)):
            raise ValueError(f"scene box {self.label!r}: hi {self.hi} must exceed lo {self.lo} on every axis")
        if self.material not in BOX_MATERIALS:
            raise ValueError(f"scene box {self.label!r}: unknown material {self.material!r} "
                             f"(choose from {', '.join(BOX_MATERIALS)})")

    def corners(self) -> np.ndarray:
        """The 8 corners in the ground frame, index = bx + 2·by + 4·bz (b = 0 lo, 1 hi)."""
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        bits = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], dtype=float)
        local = lo + bits * (hi - lo)
        return local @ rot_y(math.radians(self.yaw_deg)).T + np.asarray(self.origin, float)


@dataclass(frozen=True)
class TiltedBox(SceneBox):
    """A :class:`SceneBox` also pitched and rolled in its local frame: the boxes of a tilted pallet and its load.

    The local rotation is R = Ry(yaw) · Rx(−pitch) · Rz(−roll) (the signs make a positive ``pitch_deg`` lift the
    local −z end, a pallet's front face, and a positive ``roll_deg`` lift the local +x side, a pallet's right as
    the camera sees it; y points down). Yaw stays the heading of local +z, so a tilted pallet's ground truth is
    still its reference point and yaw. A subclass rather than fields on SceneBox: every other box stays as it is.
    """

    pitch_deg: float = 0.0
    roll_deg: float = 0.0

    def rotation(self) -> np.ndarray:
        return tilt_rotation(self.yaw_deg, self.pitch_deg, self.roll_deg)

    def corners(self) -> np.ndarray:
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        bits = np.array([[(i >> k) & 1 for k in range(3)] for i in range(8)], dtype=float)
        local = lo + bits * (hi - lo)
        return local @ self.rotation().T + np.asarray(self.origin, float)


def tilt_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Ground-from-local rotation of :class:`TiltedBox` (yaw about gravity, then pitch about x, roll about z)."""
    r = rot_y(math.radians(yaw_deg))
    if pitch_deg or roll_deg:
        r = r @ rot_x(-math.radians(pitch_deg)) @ rot_z(-math.radians(roll_deg))
    return r


# --- damage: a description applied to a pallet type's boxes -----------------------------------------------------------

DAMAGE_KINDS = ("missing_board", "broken_board", "pushed_block", "split_block", "chipped_corner")
CORNERS = ("top-left", "top-right", "bottom-left", "bottom-right")


@dataclass(frozen=True)
class Damage:
    """One damage to a pallet's front, as warehouse pallets have it; applied by :func:`damaged_boxes`.

    - ``missing_board``: the front board ``which`` = "top" (the board under the deck that closes the face: the
      EPAL's front cross board seen from the 800 mm side, the lead deck board seen from the 1200 mm side) or
      "bottom" (a bottom board spanning the face, only the 1200 mm side has one) is gone; ``amount_mm`` unused.
    - ``broken_board``: that board has a gap ``amount_mm`` wide centred at pallet-frame x = ``at_mm``.
    - ``pushed_block``: front block ``which`` (0 = leftmost as the camera sees it) pushed in by ``amount_mm``:
      its front face lies that far behind the face plane.
    - ``split_block``: front block ``which`` split by a crack ``amount_mm`` wide through its whole depth, at
      ``at_mm`` from the block's centre.
    - ``chipped_corner``: a cube of ``amount_mm`` cut from the face corner ``which`` (one of :data:`CORNERS`)
      out of every box there (deck, board, block).

    Only the boxes named change; the pallet's pose (and so its ground truth) is the undamaged pallet's, which is
    what a forklift needs: the forks go where the pockets of the real pallet are.
    """

    kind: str
    which: int | str = 0
    amount_mm: float = 0.0
    at_mm: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in DAMAGE_KINDS:
            raise ValueError(f"damage kind {self.kind!r}: choose from {', '.join(DAMAGE_KINDS)}")
        if self.kind == "chipped_corner" and self.which not in CORNERS:
            raise ValueError(f"chipped_corner: which must be one of {', '.join(CORNERS)}, got {self.which!r}")
        if self.kind.endswith("_board") and self.which not in ("top", "bottom"):
            raise ValueError(f"{self.kind}: which must be 'top' or 'bottom', got {self.which!r}")
        if self.kind.endswith("_block") and not isinstance(self.which, int):
            raise ValueError(f"{self.kind}: which must be a front block's index, got {self.which!r}")
        if self.kind != "missing_board" and not self.amount_mm > 0:
            raise ValueError(f"{self.kind}: amount_mm must be > 0, got {self.amount_mm}")


def front_blocks(ptype: PalletType) -> list[int]:
    """Indices into ``ptype.boxes`` of the blocks on the face (nearest z), left to right."""
    blocks = [i for i, b in enumerate(ptype.boxes) if b.part == "block"]
    z0 = min(ptype.boxes[i].lo[2] for i in blocks)
    return sorted((i for i in blocks if ptype.boxes[i].lo[2] <= z0 + 1e-6), key=lambda i: ptype.boxes[i].lo[0])


def front_board(ptype: PalletType, which: str) -> int:
    """Index into ``ptype.boxes`` of the board spanning the face at its top ("top") or bottom ("bottom").

    A board spans the face when it starts at the face plane and covers at least 80 % of the face width; of those
    above the blocks' middle the lowest is the top board (the one under the deck planks, not the planks' ends),
    of those below it the bottom board. ValueError when the type has none (the EPAL seen from its 800 mm side has
    three separate bottom boards, no bottom board across the face).
    """
    mid = ptype.reference_height_mm - (ptype.pocket_bottom_mm + ptype.pocket_height_mm / 2.0)
    spans = [i for i, b in enumerate(ptype.boxes) if b.part != "block" and b.lo[2] <= 1e-6
             and b.hi[0] - b.lo[0] >= 0.8 * ptype.face_width_mm]
    if which == "top":
        above = [i for i in spans if ptype.boxes[i].hi[1] <= mid]
        if above:
            return max(above, key=lambda i: ptype.boxes[i].hi[1])
    else:
        below = [i for i in spans if ptype.boxes[i].lo[1] >= mid]
        if below:
            return min(below, key=lambda i: ptype.boxes[i].lo[1])
    raise ValueError(f"pallet type {ptype.name!r} has no {which} board across its face")


def subtract(box: Box, lo: Vec3, hi: Vec3, part: str) -> list[Box]:
    """``box`` minus the cuboid ``lo``..``hi`` as up to six boxes (named ``part``); ``[box]`` when they miss."""
    if any(c1 <= b0 or c0 >= b1 for c0, c1, b0, b1 in zip(lo, hi, box.lo, box.hi, strict=True)):
        return [box]
    out = []
    cur_lo, cur_hi = list(box.lo), list(box.hi)
    for k in range(3):                                  # peel the slabs outside the cuboid, one axis at a time
        if cur_lo[k] < lo[k]:
            h = list(cur_hi)
            h[k] = lo[k]
            out.append(Box(tuple(cur_lo), tuple(h), part))
            cur_lo[k] = lo[k]
        if cur_hi[k] > hi[k]:
            low = list(cur_lo)
            low[k] = hi[k]
            out.append(Box(tuple(low), tuple(cur_hi), part))
            cur_hi[k] = hi[k]
    return out


def _cut(ptype: PalletType, b: Box, d: Damage) -> tuple[Vec3, Vec3]:
    """The cuboid (pallet frame) that damage ``d`` removes from the type's box ``b``."""
    if d.kind == "missing_board":
        return b.lo, b.hi
    if d.kind == "broken_board":
        return (d.at_mm - d.amount_mm / 2, b.lo[1], b.lo[2]), (d.at_mm + d.amount_mm / 2, b.hi[1], b.hi[2])
    if d.kind == "pushed_block":
        return b.lo, (b.hi[0], b.hi[1], b.lo[2] + d.amount_mm)
    if d.kind == "split_block":
        c = (b.lo[0] + b.hi[0]) / 2 + d.at_mm
        return (c - d.amount_mm / 2, b.lo[1], b.lo[2]), (c + d.amount_mm / 2, b.hi[1], b.hi[2])
    vert, side = str(d.which).split("-")
    half = ptype.face_width_mm / 2
    x0 = -half if side == "left" else half - d.amount_mm
    y0 = ptype.reference_height_mm - ptype.height_mm if vert == "top" else ptype.reference_height_mm - d.amount_mm
    return (x0, y0, 0.0), (x0 + d.amount_mm, y0 + d.amount_mm, d.amount_mm)


def damaged_boxes(ptype: PalletType, damage: tuple[Damage, ...]) -> list[Box]:
    """The type's boxes with ``damage`` applied in order (pallet frame), each box replaced by what is left of it.

    Boxes no damage names come back unchanged and in place; a box that lost a part comes back as the pieces
    around the cut, named ``"<part>:<kind>"`` so a box list shows what was damaged.
    """
    pieces = [[b] for b in ptype.boxes]
    for d in damage:
        if d.kind.endswith("_board"):
            targets = [front_board(ptype, str(d.which))]
        elif d.kind.endswith("_block"):
            fb = front_blocks(ptype)
            if not 0 <= int(d.which) < len(fb):
                raise ValueError(f"{d.kind}: no front block {d.which} (the type has {len(fb)})")
            targets = [fb[int(d.which)]]
        else:
            targets = list(range(len(ptype.boxes)))
        for i in targets:
            lo, hi = _cut(ptype, ptype.boxes[i], d)
            pieces[i] = [q for p in pieces[i] for q in subtract(p, lo, hi, f"{ptype.boxes[i].part}:{d.kind}")]
    return [b for group in pieces for b in group]


@dataclass(frozen=True)
class PlacedPallet:
    """A pallet in the scene: its type, its reference-point pose in the ground frame, and whether to pick it.

    Optionally tilted (``pitch_deg``/``roll_deg``, see :class:`TiltedBox`: about the reference point, which stays
    the pose's translation), damaged (``damage``, applied to the type's boxes) and of another ``material``. The
    pose, and so the ground truth, is always the real pallet's: its reference point and heading.
    """

    ptype: PalletType
    pose: PalletPose
    target: bool = False
    material: str = "wood"
    damage: tuple[Damage, ...] = ()
    pitch_deg: float = 0.0
    roll_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.material not in BOX_MATERIALS:
            raise ValueError(f"pallet material {self.material!r}: choose from {', '.join(BOX_MATERIALS)}")

    @property
    def tilted(self) -> bool:
        return bool(self.pitch_deg or self.roll_deg)

    @property
    def underside_mm(self) -> float:
        """Height of the pallet's underside above the floor (of the untilted pallet at this reference point)."""
        return -self.pose.y_mm - self.ptype.reference_height_mm

    def in_pallet_frame(self, lo: Vec3, hi: Vec3, label: str, material: str = "wood") -> SceneBox:
        """A box given in this pallet's frame (x right, y down, z into the pallet, origin at the reference point)."""
        origin = (self.pose.x_mm, self.pose.y_mm, self.pose.z_mm)
        if self.tilted:
            return TiltedBox(lo, hi, self.pose.yaw_deg, origin, label, material, self.pitch_deg, self.roll_deg)
        return SceneBox(lo, hi, self.pose.yaw_deg, origin, label, material)

    def boxes(self) -> list[SceneBox]:
        parts = damaged_boxes(self.ptype, self.damage) if self.damage else self.ptype.boxes
        return [self.in_pallet_frame(b.lo, b.hi, f"pallet:{b.part}", self.material) for b in parts]

    def rotation(self) -> np.ndarray:
        """Ground-from-pallet rotation (yaw, and the tilt when there is one)."""
        return tilt_rotation(self.pose.yaw_deg, self.pitch_deg, self.roll_deg)

    def point(self, x: float, y: float, z: float) -> np.ndarray:
        """A pallet-frame point in the ground frame."""
        return self.rotation() @ np.array([x, y, z]) + self.pose.translation()

    def camera_pose(self, mount: Mount) -> dict[str, float]:
        """Reference point and yaw in the camera optical frame (the ground-truth convention)."""
        level = PalletPose(self.pose.x_mm, self.pose.y_mm + mount.height_mm, self.pose.z_mm, self.pose.yaw_deg)
        return level_to_camera_pose(level, mount).to_dict()


@dataclass
class Scene:
    """What the renderer sees: free boxes, pallets (rendered from their type's boxes) and optionally the floor."""

    boxes: list[SceneBox] = field(default_factory=list)
    pallets: list[PlacedPallet] = field(default_factory=list)
    floor: bool = True
    #: the put-away scenes' truth (:class:`BayTruth`): the drop bay's beam, uprights and drop slot; None elsewhere
    putaway: BayTruth | None = None

    def add_box(self, lo: Vec3, hi: Vec3, yaw_deg: float = 0.0, origin: Vec3 = (0.0, 0.0, 0.0),
                label: str = "", material: str = "wood") -> SceneBox:
        box = SceneBox(lo, hi, yaw_deg, origin, label, material)
        self.boxes.append(box)
        return box

    def add_pallet(self, ptype: PalletType, x_mm: float, z_mm: float, yaw_deg: float = 0.0,
                   underside_mm: float = 0.0, target: bool = False, material: str = "wood") -> PlacedPallet:
        """Place a pallet by its reference point's x/z and the height of its underside above the floor."""
        y = -(underside_mm + ptype.reference_height_mm)
        pallet = PlacedPallet(ptype, PalletPose(x_mm, y, z_mm, yaw_deg), target, material)
        self.pallets.append(pallet)
        return pallet

    def all_boxes(self) -> list[SceneBox]:
        """Free boxes and every pallet's boxes, the list the renderer rasterises."""
        out = list(self.boxes)
        for p in self.pallets:
            out.extend(p.boxes())
        return out

    def corner_array(self) -> np.ndarray:
        """(N, 8, 3) ground-frame corners of :meth:`all_boxes`."""
        boxes = self.all_boxes()
        if not boxes:
            return np.zeros((0, 8, 3))
        return np.stack([b.corners() for b in boxes])

    def shifted(self, dx_mm: float, dz_mm: float) -> Scene:
        """The scene moved by (dx, 0, dz): how a camera moving by (−dx, −dz) sees it."""
        def move(o: Vec3) -> Vec3:
            return (o[0] + dx_mm, o[1], o[2] + dz_mm)
        boxes = [replace(b, origin=move(b.origin)) for b in self.boxes]
        pallets = [replace(p, pose=replace(p.pose, x_mm=p.pose.x_mm + dx_mm, z_mm=p.pose.z_mm + dz_mm))
                   for p in self.pallets]
        putaway = None if self.putaway is None else replace(self.putaway, frame=replace(
            self.putaway.frame, origin=move(self.putaway.frame.origin)))
        return Scene(boxes, pallets, self.floor, putaway)

    def target(self) -> PlacedPallet | None:
        return next((p for p in self.pallets if p.target), None)


# --- builders: the parts of a warehouse, placed relative to a pallet where overhangs matter ---------------------------


def add_load(scene: Scene, pallet: PlacedPallet, rng: np.random.Generator) -> None:
    """Goods on the deck: one or two stacked cartons overhanging the deck by up to ~40 mm per side."""
    t = pallet.ptype
    half = t.face_width_mm / 2.0
    deck_y = t.reference_height_mm - t.height_mm           # pallet-frame y of the deck's top
    o = rng.uniform(0.0, 40.0, size=4)                      # overhang left, right, front, back
    height = float(rng.uniform(300.0, 1200.0))
    lo = (-half - o[0], deck_y - height, -o[2])
    hi = (half + o[1], deck_y, t.length_mm + o[3])
    scene.boxes.append(pallet.in_pallet_frame(lo, hi, "load"))
    if rng.random() < 0.4:                                  # a smaller carton on top, set back a little
        inset = rng.uniform(50.0, 200.0, size=2)
        h2 = float(rng.uniform(150.0, 500.0))
        scene.boxes.append(pallet.in_pallet_frame(
            (lo[0] + inset[0], lo[1] - h2, lo[2] + inset[1]), (hi[0] - inset[1], lo[1], hi[2] - inset[0]),
            "load:top"))


def add_wrapped_load(scene: Scene, pallet: PlacedPallet, rng: np.random.Generator, front_mm: float,
                     film: bool, skirt_mm: float) -> None:
    """Goods overhanging the face by ``front_mm`` (the sides and back by up to 40 mm), stretch-wrapped when ``film``.

    Stretch film is wound round the load and, on most pallets, down over the deck: ``skirt_mm`` of it hangs
    over the top of the face as a 2 mm sheet lying on it (over the deck boards' ends and the front board, into
    the pockets' top when the skirt is longer than the 44 mm above the blocks). With the load overhanging, the
    film runs down its front and then back to the face; the sloped part is left out (it is seen edge-on).
    """
    t = pallet.ptype
    half = t.face_width_mm / 2.0
    deck_y = t.reference_height_mm - t.height_mm
    o = rng.uniform(0.0, 40.0, size=3)                      # left, right, back
    height = float(rng.uniform(300.0, 1400.0))
    material = "film" if film else "wood"
    scene.boxes.append(pallet.in_pallet_frame((-half - o[0], deck_y - height, -front_mm),
                                              (half + o[1], deck_y, t.length_mm + o[2]), "load", material))
    if film and skirt_mm > 0:
        scene.boxes.append(pallet.in_pallet_frame((-half - 2.0, deck_y, -2.0), (half + 2.0, deck_y + skirt_mm, 0.0),
                                                  "load:film", "film"))


def add_tilted_pallet(scene: Scene, ptype: PalletType, x_mm: float, z_mm: float, yaw_deg: float, pitch_deg: float,
                      roll_deg: float, target: bool = False, board_width_mm: float = 100.0) -> PlacedPallet:
    """A pallet with one side on a stray board: tilted by ``pitch_deg``/``roll_deg`` (:class:`TiltedBox` signs),
    its low edge on the floor and the raised edge on a board laid along it, as thick as the tilt takes.

    The pallet is placed so its lowest corner touches the floor; the board (``board_width_mm`` wide, sticking out
    20–30 mm past the pallet) reaches up to the underside at its inner edge, where a tilted underside rests on a
    flat board. Exactly one of pitch and roll may be non-zero (a board under one side).
    """
    if bool(pitch_deg) == bool(roll_deg):
        raise ValueError("a tilted pallet needs exactly one of pitch_deg and roll_deg")
    probe = PlacedPallet(ptype, PalletPose(x_mm, 0.0, z_mm, yaw_deg), target, pitch_deg=pitch_deg, roll_deg=roll_deg)
    lowest = max(float(b.corners()[:, 1].max()) for b in probe.boxes())
    pallet = replace(probe, pose=replace(probe.pose, y_mm=-lowest))
    scene.pallets.append(pallet)
    half, length, under = ptype.face_width_mm / 2.0, ptype.length_mm, ptype.reference_height_mm
    w = board_width_mm
    if roll_deg:
        s = 1.0 if roll_deg > 0 else -1.0                       # the raised side
        inner = (s * (half - w), under, length / 2.0)
        xs = sorted((s * (half - w), s * (half + 20.0)))
        lo, hi = (xs[0], 0.0, -30.0), (xs[1], 0.0, length + 30.0)
    else:
        front = pitch_deg > 0                                   # the raised end: the face or the back
        inner = (0.0, under, w if front else length - w)
        zs = (-20.0, w) if front else (length - w, length + 20.0)
        lo, hi = (-half - 30.0, 0.0, zs[0]), (half + 30.0, 0.0, zs[1])
    height = -float(pallet.point(*inner)[1])
    scene.add_box((lo[0], -height, lo[2]), (hi[0], 0.0, hi[2]), yaw_deg, (x_mm, 0.0, z_mm), "board:stray")
    return pallet


@dataclass(frozen=True)
class RackBay:
    """Pallet-rack geometry around a target pallet, in the target's pallet frame (numbers a warehouse would use)."""

    overhang_mm: float = 40.0          # pallet front face ahead of the front beam's front face
    beam_height_mm: float = 120.0      # step-beam profile, vertical
    beam_depth_mm: float = 50.0
    gap_mm: float = 100.0              # between pallets in a bay and to the uprights
    level_pitch_mm: float = 1500.0     # beam top to the next beam top
    upright_width_mm: float = 100.0
    upright_depth_mm: float = 80.0
    upright_height_mm: float = 3500.0
    slots: int = 3                     # pallets per bay; the target takes the middle one


def add_rack(scene: Scene, target: PlacedPallet, bay: RackBay) -> list[float]:
    """Beams (front and rear, this level, the one above and the one below when there is room) and uprights.

    The beams' top is the target's underside and the front beam sits
    ``overhang_mm`` behind the pallet face, so the pallet overhangs it like a
    real rack. Returns the pallet-frame x of the bay's slots (target at 0).
    """
    t = target.ptype
    pitch = t.face_width_mm + bay.gap_mm
    slots = [(i - (bay.slots - 1) / 2.0) * pitch for i in range(bay.slots)]
    half_bay = (bay.slots * t.face_width_mm + (bay.slots + 1) * bay.gap_mm) / 2.0
    floor_y = t.reference_height_mm + target.underside_mm    # pallet-frame y of the floor
    front = (bay.overhang_mm, bay.overhang_mm + bay.beam_depth_mm)
    rear = (t.length_mm - bay.overhang_mm - bay.beam_depth_mm, t.length_mm - bay.overhang_mm)
    beam_tops = [t.reference_height_mm - k * bay.level_pitch_mm for k in (-1, 0, 1)]
    for k, top in zip((-1, 0, 1), beam_tops, strict=True):
        if top + bay.beam_height_mm > floor_y - 100.0:   # no beam sunk into the floor
            continue
        for z0, z1 in (front, rear):
            scene.boxes.append(target.in_pallet_frame((-half_bay - 600.0, top, z0),
                                                      (half_bay + 600.0, top + bay.beam_height_mm, z1),
                                                      f"rack:beam{k:+d}", "metal"))
    y_top = floor_y - bay.upright_height_mm
    for side in (-1.0, 1.0):
        x0 = side * half_bay if side > 0 else -half_bay - bay.upright_width_mm
        for z0 in (front[0], rear[1] - bay.upright_depth_mm):
            scene.boxes.append(target.in_pallet_frame((x0, y_top, z0),
                                                      (x0 + bay.upright_width_mm, floor_y, z0 + bay.upright_depth_mm),
                                                      "rack:upright", "metal"))
    return slots


def add_wall(scene: Scene, z_mm: float, yaw_deg: float = 0.0, x_mm: float = 0.0, width_mm: float = 20000.0,
             height_mm: float = 6000.0) -> None:
    """A wall whose camera-side face passes through (x, z) on the floor, turned by ``yaw_deg``."""
    scene.add_box((-width_mm / 2, -height_mm, 0.0), (width_mm / 2, 0.0, 200.0), yaw_deg, (x_mm, 0.0, z_mm), "wall",
                  "wall")


def add_side_wall(scene: Scene, x_mm: float, z0_mm: float, z1_mm: float, height_mm: float = 6000.0) -> None:
    """A wall running forward at lateral position x (its face towards the camera's side)."""
    x0, x1 = (x_mm, x_mm + 200.0) if x_mm > 0 else (x_mm - 200.0, x_mm)
    scene.add_box((x0, -height_mm, z0_mm), (x1, 0.0, z1_mm), label="wall:side", material="wall")


def _footprint(box: SceneBox) -> np.ndarray:
    return box.corners()[[0, 1, 5, 4]][:, [0, 2]]


def _azimuth_range(points_xz: np.ndarray) -> tuple[float, float]:
    az = np.arctan2(points_xz[:, 0], points_xz[:, 1])
    return float(az.min()), float(az.max())


def pallet_keep_out(pallet: PlacedPallet, margin_mm: float = 150.0) -> tuple[tuple[float, float], float]:
    """Azimuth range (rad, from the camera at the origin) and far distance that clutter must not block."""
    t = pallet.ptype
    half = t.face_width_mm / 2 + margin_mm
    pts = np.array([pallet.point(x, 0.0, z)[[0, 2]] for x in (-half, half) for z in (0.0, t.length_mm)])
    return _azimuth_range(pts), float(np.hypot(pts[:, 0], pts[:, 1]).max()) + margin_mm


def add_clutter(scene: Scene, rng: np.random.Generator, count: int, z_range: tuple[float, float],
                x_half_mm: float) -> None:
    """Cartons and crates on the floor that neither block the line of sight to a pallet nor stand in one."""
    keep = [pallet_keep_out(p) for p in scene.pallets]
    placed = 0
    for _ in range(count * 10):
        if placed >= count:
            break
        sx, sz = rng.uniform(200.0, 900.0, size=2)
        h = float(rng.uniform(150.0, 1400.0))
        box = SceneBox((-sx / 2, -h, -sz / 2), (sx / 2, 0.0, sz / 2), float(rng.uniform(-40, 40)),
                       (float(rng.uniform(-x_half_mm, x_half_mm)), 0.0, float(rng.uniform(*z_range))), "clutter")
        fp = _footprint(box)
        lo, hi = _azimuth_range(fp)
        near = float(np.hypot(fp[:, 0], fp[:, 1]).min())
        if any(lo < a1 and hi > a0 and near < far for (a0, a1), far in keep):
            continue
        scene.boxes.append(box)
        placed += 1


# --- put-away (issue 20): a run of rack bays in front of a vehicle that carries a pallet ------------------------------


@dataclass(frozen=True)
class BayRack:
    """A run of pallet-rack bays along one beam line (numbers a warehouse would use), in its *rack frame*: x along
    the beams (right as the vehicle faces the rack), y down, z into the rack, origin on the front beam's front face
    at the top edge, in the middle of the drop bay (bay 0).

    Each bay holds ``slots`` pallets side by side with ``gap_mm`` between them and to the uprights; the uprights'
    front faces are flush with the beams' front faces (the beams hook onto them); every level has a front and a
    rear beam, the rear one's back ``rack_depth_mm`` behind the front face (an EPAL overhangs both).
    """

    slots: int = 1
    gap_mm: float = 100.0
    slot_width_mm: float = 800.0
    upright_width_mm: float = 100.0
    upright_depth_mm: float = 80.0
    beam_height_mm: float = 120.0
    beam_depth_mm: float = 50.0
    rack_depth_mm: float = 1100.0
    level_pitch_mm: float = 1500.0
    upright_height_mm: float = 6000.0
    bays_each_side: int = 2

    @property
    def clear_width_mm(self) -> float:
        """Between the inner faces of a bay's two uprights."""
        return self.slots * self.slot_width_mm + (self.slots + 1) * self.gap_mm

    @property
    def bay_pitch_mm(self) -> float:
        return self.clear_width_mm + self.upright_width_mm

    def slot_x_mm(self, bay: int, slot: int) -> float:
        """Rack-frame x of the middle of ``slot`` (0 = leftmost) of ``bay`` (0 = the drop bay, −1 left of it)."""
        return bay * self.bay_pitch_mm + (slot - (self.slots - 1) / 2.0) * (self.slot_width_mm + self.gap_mm)


@dataclass(frozen=True)
class RackFrame:
    """Where a :class:`BayRack`'s frame lies in the ground frame: its origin and its yaw (``SceneBox`` convention,
    so a box given in the rack frame is a SceneBox with this yaw and origin)."""

    origin: Vec3
    yaw_deg: float

    def point(self, x: float, y: float, z: float) -> np.ndarray:
        return rot_y(math.radians(self.yaw_deg)) @ np.array([x, y, z]) + np.asarray(self.origin, float)

    def box(self, lo: Vec3, hi: Vec3, label: str, material: str = "wood") -> SceneBox:
        return SceneBox(lo, hi, self.yaw_deg, self.origin, label, material)


def bay_levels(rack: BayRack, beam_top_mm: float) -> list[int]:
    """The levels (0 = the drop level, +1 the one above) whose beams stand clear of the floor and the uprights' top."""
    out = []
    for k in range(-3, 4):
        top = beam_top_mm + k * rack.level_pitch_mm
        if top - rack.beam_height_mm >= 100.0 and top <= rack.upright_height_mm - 100.0:
            out.append(k)
    return out


def add_bay_rack(scene: Scene, frame: RackFrame, rack: BayRack, beam_top_mm: float) -> None:
    """Beams (front and rear, every level of :func:`bay_levels`, each bay its own between its uprights) and the
    uprights at both ends of the drop bay and of ``bays_each_side`` bays either side of it, all metal."""
    n = rack.bays_each_side
    floor_y = beam_top_mm                                     # rack-frame y of the floor
    front = (0.0, rack.beam_depth_mm)
    rear = (rack.rack_depth_mm - rack.beam_depth_mm, rack.rack_depth_mm)
    half = rack.clear_width_mm / 2.0
    for k in bay_levels(rack, beam_top_mm):
        top = -k * rack.level_pitch_mm
        for bay in range(-n, n + 1):
            c = bay * rack.bay_pitch_mm
            for z0, z1 in (front, rear):
                scene.boxes.append(frame.box((c - half, top, z0), (c + half, top + rack.beam_height_mm, z1),
                                             f"rack:beam{k:+d}", "metal"))
    y_top = floor_y - rack.upright_height_mm
    for b in range(-n, n + 2):                                # the upright left of bay b
        x1 = b * rack.bay_pitch_mm - half
        x0 = x1 - rack.upright_width_mm
        for z0 in (0.0, rack.rack_depth_mm - rack.upright_depth_mm):
            scene.boxes.append(frame.box((x0, y_top, z0), (x1, floor_y, z0 + rack.upright_depth_mm),
                                         "rack:upright", "metal"))


def add_rack_pallet(scene: Scene, frame: RackFrame, rack: BayRack, beam_top_mm: float, x_mm: float, level: int,
                    overhang_mm: float, dyaw_deg: float = 0.0, ptype: PalletType | None = None) -> PlacedPallet:
    """A pallet on the beams of ``level`` at rack-frame x, its face ``overhang_mm`` ahead of the front beam."""
    t = ptype or epal()
    p = frame.point(x_mm, 0.0, -overhang_mm)
    return scene.add_pallet(t, float(p[0]), float(p[2]), frame.yaw_deg + dyaw_deg,
                            beam_top_mm + level * rack.level_pitch_mm)


def add_cylinder(scene: Scene, x_mm: float, z_mm: float, radius_mm: float, bottom_mm: float, height_mm: float,
                 label: str, steps: int = 8, material: str = "wood") -> None:
    """A standing cylinder (a person, a drum) as the scene's boxes can draw one (they only turn about gravity): a
    stepped circle of ``steps`` axis-aligned boxes sharing its axis, box k spanning ±r·cos φ by ±r·sin φ
    (φ = (k + ½)·90°/steps): the steps' outer corners lie on the circle, their inner corners at least 0.90 r from
    the axis with 8 steps (0.84 r with 5)."""
    for k in range(steps):
        phi = math.radians((k + 0.5) * 90.0 / steps)
        a, b = radius_mm * math.cos(phi), radius_mm * math.sin(phi)
        scene.add_box((-a, -bottom_mm - height_mm, -b), (a, -bottom_mm, b), 0.0, (x_mm, 0.0, z_mm), label, material)


@dataclass(frozen=True)
class BayTruth:
    """What a put-away scene's ground truth says (rack frame, :class:`BayRack`): the drop bay's front beam (its
    top edge at the rack frame's origin, ``beam_top_mm`` above the floor, running between the bay's uprights), the
    bay's clear width, the rack-frame x where the vehicle's forward axis crosses the beam, and what the drop slot
    holds (``contents``: "empty", "pallet", or "debris:KIND")."""

    frame: RackFrame
    rack: BayRack
    beam_top_mm: float
    axis_x_mm: float
    contents: str
