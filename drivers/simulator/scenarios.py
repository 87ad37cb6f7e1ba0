"""The named scenarios of ``appliance.settings.SCENARIOS``: which scene and mount each frame shows.

Single-shot scenarios (floor, loaded, rack, pair, long, empty) draw a fresh
random scene and mount per frame from (seed, frame index), so any frame can be
regenerated alone and a recording is a sample of the situations the estimator
must handle. The warehouse scenarios (damaged, dark, wrapped, beam, tilted,
stacked, close, partial and their mix, warehouse; issue 16) are single shots
too: pallets as they are in a warehouse rather than as built, 1.2–3.2 m away
and turned by up to ±15° like the others; damage is drawn from a stream of its
own (:data:`DAMAGE_STREAM`). Sequences (approach, rack-approach, still) draw one scene per seed
and move the camera through it, which is what the tracker needs: the approaches
drive 3.2 → 1.2 m towards a floor pallet or a rack bay with neighbours.
The catalogue scenarios ``type-NAME`` (issue 19) are single shots of one built-in pallet type alone on the
floor, placed as ``floor`` places an EPAL, loaded half the time; ``mixed`` shows several types at once
(:data:`MIXED_TYPES`: side by side on the floor, or one on a rack beam among neighbours of other types), and its
truth names each pallet's type, as every scenario's does.
The commissioning scenes (calibration, calibration-pallet) are still too: a
clear floor up to a hall wall, and an EPAL at a known place in the vehicle
frame, seen by one camera per seed (:func:`calibration_placement`), the ground
truth of ``palletd calibrate mount``.

Every draw keeps the target pallet's face inside the image with a margin:
the camera height range follows from the distance, the pitch and the vertical
field of view, and the lateral offset from the horizontal one.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from appliance.geometry import Intrinsics, Mount, PalletPose, project_points
from appliance.pallet_types import BUILTIN, PalletType, epal, epal_long
from appliance.settings import (
    CALIBRATION_SCENARIOS,
    MIXED_TYPES,
    PUTAWAY_SCENARIOS,
    SCENARIOS,
    TYPE_SCENARIOS,
    WAREHOUSE_SCENARIOS,
)
from appliance.vehicle import Odometry, VehicleFrame, VehiclePose
from drivers.simulator.render import ground_to_camera
from drivers.simulator.scene import (
    CORNERS,
    DAMAGE_KINDS,
    BayRack,
    BayTruth,
    Damage,
    PlacedPallet,
    RackBay,
    RackFrame,
    Scene,
    SceneBox,
    add_bay_rack,
    add_clutter,
    add_cylinder,
    add_load,
    add_rack,
    add_rack_pallet,
    add_side_wall,
    add_tilted_pallet,
    add_wall,
    add_wrapped_load,
    bay_levels,
    front_blocks,
    front_board,
)

SEQUENCES = ("approach", "rack-approach", "still", "teach", "teach-long")
#: scenarios whose camera and scene stand still over all frames (the same shot, no odometry)
STILL_CAMERA = ("still", "teach", "teach-long", *CALIBRATION_SCENARIOS)
APPROACH_START_MM, APPROACH_END_MM, APPROACH_SPEED_MM_S = 3200.0, 1200.0, 1000.0
APPROACH_HOLD_S = 1.0              # dwell at the end before the drive repeats (endless demo streams)
STILL_DISTANCE_MM = 2000.0
#: ``teach`` / ``teach-long`` (``palletd teach-pallet``'s test data): an empty pallet square to the camera this far
#: away and turned by at most TEACH_YAW_DEG, as a driver would stand a pallet to teach its type
TEACH_DISTANCE_MM = (1300.0, 1800.0)
TEACH_YAW_DEG = 0.5
DISTANCE_RANGE_MM = (1200.0, 3200.0)
HEIGHT_RANGE_MM = (300.0, 900.0)
MARGIN_DEG = 3.0                   # keep the pallet face this far inside the image border


@dataclass(frozen=True)
class View:
    """Half fields of view (rad) of an intrinsics, for placing things in the image."""

    h_half: float
    v_half: float

    @staticmethod
    def of(intr: Intrinsics) -> View:
        return View(math.atan(min(intr.cx + 0.5, intr.width - 0.5 - intr.cx) / intr.fx),
                    math.atan(min(intr.cy + 0.5, intr.height - 0.5 - intr.cy) / intr.fy))


@dataclass(frozen=True)
class Shot:
    """One frame's world: the scene, the camera mount, and a key equal for frames that look the same."""

    scene: Scene
    mount: Mount
    key: tuple[Any, ...]


def scenario_rng(scenario: str, seed: int, *stream: int) -> np.random.Generator:
    """Independent, reproducible random stream per (scenario, seed, ...) — crc32 keeps it stable across runs."""
    return np.random.default_rng([int(seed), zlib.crc32(scenario.encode()), *stream])


# --- placement --------------------------------------------------------------------------------------------------------


def _tilt(rng: np.random.Generator) -> tuple[float, float]:
    """Camera pitch 0…−6° (looking down) and roll ±1°."""
    return float(rng.uniform(-6.0, 0.0)), float(rng.uniform(-1.0, 1.0))


def _height_window(view: View, d: float, pitch_deg: float, bottom_mm: float, top_mm: float) -> tuple[float, float]:
    """Camera heights that show a face from ``bottom_mm`` to ``top_mm`` above the floor at distance d."""
    vh = view.v_half - math.radians(MARGIN_DEG)
    p = math.radians(pitch_deg)
    hi = bottom_mm + (d - 150.0) * math.tan(vh - p)      # the near corner of a yawed face sits ~150 mm closer
    lo = top_mm - d * math.tan(vh + p)
    return lo, hi


def _floor_mount(rng: np.random.Generator, view: View, d: float, top_mm: float = 144.0) -> Mount:
    """A mount that shows a face from the floor up to ``top_mm`` at distance d (an EPAL's 144 mm by default)."""
    pitch, roll = _tilt(rng)
    lo, hi = _height_window(view, d, pitch, 0.0, top_mm)
    lo, hi = max(HEIGHT_RANGE_MM[0], lo), min(HEIGHT_RANGE_MM[1], hi)
    h = float(rng.uniform(lo, hi)) if hi > lo else hi
    return Mount(round(h, 1), round(pitch, 3), round(roll, 3))


def _lateral(rng: np.random.Generator, view: View, d: float, ptype: PalletType) -> float:
    """A lateral offset that keeps the whole face (plus margin) in the image."""
    room = d * math.tan(view.h_half - math.radians(MARGIN_DEG + 1.0)) - ptype.face_width_mm / 2.0 - 100.0
    return float(rng.uniform(-room, room)) if room > 0 else 0.0


def _distance(rng: np.random.Generator) -> float:
    return float(rng.uniform(*DISTANCE_RANGE_MM))


def _yaw(rng: np.random.Generator, limit: float = 15.0) -> float:
    return float(rng.uniform(-limit, limit))


def _either_way(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    """A magnitude drawn from ``lo_hi``, its sign by a coin (the magnitude drawn first)."""
    return float(rng.uniform(*lo_hi)) * (1.0 if rng.random() < 0.5 else -1.0)


def _backdrop(scene: Scene, rng: np.random.Generator, view: View, target: PlacedPallet | None,
              far_mm: float = 0.0, near_mm: float = 800.0) -> None:
    """Hall walls and floor clutter that keep out of the line of sight to the pallets (add those first).

    The back wall stands 0.3–4 m behind the target (or ``far_mm``), turned by
    up to 10° about a point behind the target so it never cuts into it.
    """
    x0 = 0.0
    if target is not None:
        far_mm = max(far_mm, target.pose.z_mm + target.ptype.length_mm + 300.0)
        x0 = target.pose.x_mm
    if rng.random() < 0.75:
        add_wall(scene, far_mm + float(rng.uniform(300.0, 4000.0)), _yaw(rng, 10.0), x0)
    if rng.random() < 0.3:
        side = 1.0 if rng.random() < 0.5 else -1.0
        add_side_wall(scene, side * float(rng.uniform(1500.0, 3500.0)), -2000.0, 15000.0)
    x_half = (far_mm + 2000.0) * math.tan(view.h_half)
    add_clutter(scene, rng, int(rng.integers(0, 5)), (near_mm, far_mm + 3000.0), x_half)


def _neighbour(scene: Scene, of: PlacedPallet, dx: float, dz: float, dyaw: float) -> PlacedPallet:
    """A pallet beside ``of``: offset in its pallet frame, same underside height."""
    p = of.point(dx, 0.0, dz)
    return scene.add_pallet(of.ptype, float(p[0]), float(p[2]), of.pose.yaw_deg + dyaw, of.underside_mm)


# --- single-shot scenarios --------------------------------------------------------------------------------------------


def _floor_pallet(rng: np.random.Generator, view: View, ptype: PalletType, load_p: float,
                  turned_deg: tuple[float, float] | None = None) -> tuple[Scene, Mount, PlacedPallet]:
    """The target on the floor at a random distance, yaw and lateral offset, and a mount that shows it;
    ``turned_deg``: its yaw drawn from this range, either way, instead of ±15°."""
    d = _distance(rng)
    mount = _floor_mount(rng, view, d)
    scene = Scene()
    lateral = _lateral(rng, view, d, ptype)         # drawn before the yaw: every scenario's scenes stay as they were
    yaw = _yaw(rng) if turned_deg is None else _either_way(rng, turned_deg)
    pallet = scene.add_pallet(ptype, lateral, d, yaw, 0.0, target=True)
    if rng.random() < load_p:
        add_load(scene, pallet, rng)
    return scene, mount, pallet


def _floor_scene(rng: np.random.Generator, view: View, ptype: PalletType, load_p: float) -> tuple[Scene, Mount]:
    scene, mount, pallet = _floor_pallet(rng, view, ptype, load_p)
    _backdrop(scene, rng, view, pallet)
    return scene, mount


def floor(rng: np.random.Generator, view: View) -> tuple[Scene, Mount]:
    """An empty EPAL on the floor, seen from its 800 mm side."""
    return _floor_scene(rng, view, epal(), 0.0)


def loaded(rng: np.random.Generator, view: View) -> tuple[Scene, Mount]:
    """An EPAL with goods on it (overhanging the deck a little)."""
    return _floor_scene(rng, view, epal(), 1.0)


def long(rng: np.random.Generator, view: View) -> tuple[Scene, Mount]:
    """An EPAL seen from its 1200 mm side (epal-long), loaded half the time."""
    return _floor_scene(rng, view, epal_long(), 0.5)


#: how far a ``turned`` pallet stands turned (deg, either way): past the yaw the estimator's search is sized for
#: (``search_yaw_deg``, 25°) up to its gate (``max_yaw_deg``, 45°)
TURNED_YAW_DEG = (25.0, 45.0)


def turned(rng: np.random.Generator, view: View) -> tuple[Scene, Mount]:
    """An EPAL a person set down turned 25-45° (either way), loaded half the time, on the floor.

    Stresses the search beyond the yaw it is sized for: the slices hold such a face only in part, its plane is
    refined from the edge of the planes tried, and where that falls short only the front view's turned planes
    find it (the real ToF recording's pallet stands so in three of its frames)."""
    scene, mount, pallet = _floor_pallet(rng, view, epal(), 0.5, TURNED_YAW_DEG)
    _backdrop(scene, rng, view, pallet)
    return scene, mount


def pair(rng: np.random.Generator, view: View) -> tuple[Scene, Mount]:
    """Two EPALs side by side on the floor; the target is the one nearer the optical axis."""
    scene, mount, target = _floor_pallet(rng, view, epal(), 0.4)
    side = math.copysign(1.0, target.pose.x_mm) if abs(target.pose.x_mm) > 1.0 else (1.0 if rng.random() < .5 else -1.0)
    gap = float(rng.uniform(50.0, 500.0))
    other = _neighbour(scene, target, side * (target.ptype.face_width_mm + gap), float(rng.uniform(-150, 150)),
                       float(rng.uniform(-3.0, 3.0)))
    if rng.random() < 0.4:
        add_load(scene, other, rng)
    _backdrop(scene, rng, view, target)
    return scene, mount


def _rack_bay(rng: np.random.Generator) -> RackBay:
    return RackBay(overhang_mm=float(rng.uniform(20.0, 60.0)), beam_height_mm=float(rng.uniform(100.0, 160.0)),
                   gap_mm=float(rng.uniform(75.0, 150.0)), level_pitch_mm=float(rng.uniform(1200.0, 1800.0)))


def _rack_placement(rng: np.random.Generator, view: View, distance: float | None = None,
                    mount_at: float | None = None, min_underside: float = 150.0) -> tuple[float, float, float, Mount]:
    """Distance (random unless given), lateral offset, beam height (= pallet underside, at least ``min_underside``)
    and a mount that shows the pallet (at ``mount_at`` when given: the nearest point of an approach, where the view
    is narrowest)."""
    d = _distance(rng) if distance is None else distance
    at = d if mount_at is None else mount_at
    pitch, roll = _tilt(rng)
    h = float(rng.uniform(*HEIGHT_RANGE_MM))
    lo_h, hi_h = _height_window(view, at, pitch, 0.0, 144.0)      # camera-height window for underside 0
    lo, hi = max(min_underside, h - hi_h), min(1800.0, h - lo_h)    # … shifted: underside window for height h
    underside = float(rng.uniform(lo, hi)) if hi > lo else max(min_underside, hi)
    return d, _lateral(rng, view, at, epal()), underside, Mount(round(h, 1), round(pitch, 3), round(roll, 3))


def rack(rng: np.random.Generator, view: View) -> tuple[Scene, Mount]:
    """An EPAL on rack beams overhanging the front beam by 20–60 mm, neighbours left and right, target in the middle."""
    d, x, underside, mount = _rack_placement(rng, view)
    return _rack_scene(rng, d, x, underside, _yaw(rng)), mount


def _rack_scene(rng: np.random.Generator, d: float, x: float, underside: float, yaw: float) -> Scene:
    """The rack bay of :func:`rack` around a target at (x, d) on beams at ``underside``."""
    scene = Scene()
    target = scene.add_pallet(epal(), x, d, yaw, underside, target=True)
    bay = _rack_bay(rng)
    _furnish_bay(scene, rng, target, bay, d, x, neighbour_p=0.85)
    return scene


def _furnish_bay(scene: Scene, rng: np.random.Generator, target: PlacedPallet, bay: RackBay, d: float, x: float,
                 neighbour_p: float) -> None:
    """The rack around ``target`` and what a rack bay holds: neighbours in the other slots (each with
    ``neighbour_p``), loads on the pallets, often a wall behind (the draws in this order: renders depend on it)."""
    for dx in add_rack(scene, target, bay):
        if dx != 0.0 and rng.random() < neighbour_p:
            _neighbour(scene, target, dx, float(rng.uniform(-15.0, 15.0)), float(rng.uniform(-1.0, 1.0)))
    for p in list(scene.pallets):
        if rng.random() < 0.7:
            add_load(scene, p, rng)
    if rng.random() < 0.7:
        add_wall(scene, d + 1200.0 + float(rng.uniform(200.0, 3000.0)), target.pose.yaw_deg, x)


def empty(rng: np.random.Generator, view: View) -> tuple[Scene, Mount]:
    """No pallet, but what a detector could mistake for one: an empty rack bay, or a hall with clutter."""
    if rng.random() < 0.5:
        d, x, underside, mount = _rack_placement(rng, view)
        scene = Scene()
        ptype = epal()                             # the rack is sized for one, but none is placed
        phantom = PlacedPallet(ptype, PalletPose(x, -(underside + ptype.reference_height_mm), d, _yaw(rng)))
        add_rack(scene, phantom, _rack_bay(rng))
        if rng.random() < 0.7:
            add_wall(scene, d + 1200.0 + float(rng.uniform(200.0, 3000.0)), phantom.pose.yaw_deg, x)
        return scene, mount
    d = _distance(rng)
    mount = _floor_mount(rng, view, d)
    scene = Scene()
    if rng.random() < 0.5:                         # a pallet-sized solid block: no pockets, so not a pallet
        scene.add_box((-400.0, -144.0, 0.0), (400.0, 0.0, 1200.0), _yaw(rng), (float(rng.uniform(-300, 300)), 0, d),
                      "clutter:block")
    _backdrop(scene, rng, view, None, far_mm=d + 1500.0, near_mm=600.0)
    add_clutter(scene, rng, int(rng.integers(1, 4)), (d - 500.0, d + 2500.0), d * math.tan(view.h_half))
    return scene, mount


SINGLE_SHOT: dict[str, Any] = {"floor": floor, "loaded": loaded, "rack": rack, "pair": pair, "long": long,
                               "turned": turned, "empty": empty}

# --- the catalogue (issue 19): each built-in type alone ---------------------------------------------------------------

#: the type scenarios' load probability (as ``long``: half the frames show goods on the deck)
TYPE_LOAD_P = 0.5


def type_alone(rng: np.random.Generator, view: View, ptype: PalletType) -> tuple[Scene, Mount]:
    """``type-NAME``: one pallet of a built-in type on the floor, as :func:`floor` places an EPAL (1.2–3.2 m,
    ±15°, anywhere its face fits the image), loaded half the time; the mount shows the type's own height."""
    d = _distance(rng)
    mount = _floor_mount(rng, view, d, ptype.height_mm)
    scene = Scene()
    pallet = scene.add_pallet(ptype, _lateral(rng, view, d, ptype), d, _yaw(rng), 0.0, target=True)
    if rng.random() < TYPE_LOAD_P:
        add_load(scene, pallet, rng)
    _backdrop(scene, rng, view, pallet)
    return scene, mount


#: the pallet type each ``type-NAME`` scenario shows
TYPE_OF_SCENARIO = {f"type-{name}": name for name in BUILTIN}
assert tuple(TYPE_OF_SCENARIO) == TYPE_SCENARIOS

# MIXED_TYPES (appliance.settings): the types ``mixed`` shows
#: the share of ``mixed`` frames that show a rack bay instead of a row on the floor
MIXED_RACK_P = 1.0 / 3.0
#: gaps between the faces of a ``mixed`` floor row (mm): pallets put down by hand, not in a rack's slots
MIXED_GAP_MM = (150.0, 500.0)


def mixed(rng: np.random.Generator, view: View) -> tuple[Scene, Mount]:
    """Several built-in types at once (issue 19): two or three pallets of different :data:`MIXED_TYPES` side by
    side on the floor (the designated target's face wholly in view, the others beside it, loaded at times), or,
    in ``MIXED_RACK_P`` of the frames, one on a rack beam with neighbours of other types no wider than it (the
    bay's slots are sized for it). The truth (:func:`ground_truth`) names every pallet's type."""
    types = [BUILTIN[name]() for name in MIXED_TYPES]
    order = [int(k) for k in rng.permutation(len(types))]
    first = types[order[0]]
    if rng.random() < MIXED_RACK_P:
        d, _, underside, mount = _rack_placement(rng, view)
        scene = Scene()
        target = scene.add_pallet(first, _lateral(rng, view, d, first), d, _yaw(rng), underside, target=True)
        narrower = [t for t in types if t is not first and t.face_width_mm <= first.face_width_mm] or [first]
        bay = _rack_bay(rng)
        for dx in add_rack(scene, target, bay):
            if dx != 0.0 and rng.random() < 0.85:
                t = narrower[int(rng.integers(len(narrower)))]
                p = target.point(dx, 0.0, float(rng.uniform(-15.0, 15.0)))
                scene.add_pallet(t, float(p[0]), float(p[2]), target.pose.yaw_deg + float(rng.uniform(-1.0, 1.0)),
                                 target.underside_mm)
        for p in list(scene.pallets):
            if rng.random() < 0.5:
                add_load(scene, p, rng)
        if rng.random() < 0.7:
            add_wall(scene, d + 1200.0 + float(rng.uniform(200.0, 3000.0)), target.pose.yaw_deg, target.pose.x_mm)
        return scene, mount
    n = 2 + int(rng.random() < 0.5)
    row = [types[k] for k in order[:n]]
    d = _distance(rng)
    mount = _floor_mount(rng, view, d, max(t.height_mm for t in row))
    scene = Scene()
    target = scene.add_pallet(first, _lateral(rng, view, d, first), d, _yaw(rng), 0.0, target=True)
    reach = {-1.0: first.face_width_mm / 2.0, 1.0: first.face_width_mm / 2.0}   # how far the row reaches each side
    for t in row[1:]:
        side = -1.0 if rng.random() < 0.5 else 1.0
        dx = side * (reach[side] + float(rng.uniform(*MIXED_GAP_MM)) + t.face_width_mm / 2.0)
        reach[side] = abs(dx) + t.face_width_mm / 2.0
        p = target.point(dx, 0.0, float(rng.uniform(-150.0, 150.0)))
        scene.add_pallet(t, float(p[0]), float(p[2]), target.pose.yaw_deg + float(rng.uniform(-3.0, 3.0)), 0.0)
    for p in list(scene.pallets):
        if rng.random() < 0.4:
            add_load(scene, p, rng)
    _backdrop(scene, rng, view, target)
    return scene, mount



# --- warehouse scenarios (issue 16): pallets as they are, not as built ------------------------------------------------

#: scenario_rng(scenario, seed, index, DAMAGE_STREAM) draws a frame's damage (stream 1 is the sensor noise), so the
#: scene and the damage on it can change independently
DAMAGE_STREAM = 2
BEAM_DISTANCE_MM = (1200.0, 1500.0)    # where a driver lines up the forks with a rack level
BEAM_OVERHANG_MM = (0.0, 20.0)         # the beam's front face this far behind the pallet face: right under it
CLOSE_GAP_MM = (0.0, 50.0)
TILT_DEG = (1.0, 3.0)
WRAP_OVERHANG_MM = (0.0, 80.0)
DARK_MATERIALS = ("dark-wood", "black-plastic")


def random_damage(rng: np.random.Generator, ptype: PalletType) -> tuple[Damage, ...]:
    """One damage (two of different kinds in 30 % of pallets) of a kind drawn uniformly, with sizes a warehouse
    pallet shows."""
    out: list[Damage] = []
    blocks = front_blocks(ptype)
    boards = ["top"]
    try:
        front_board(ptype, "bottom")
        boards.append("bottom")
    except ValueError:
        pass
    half = ptype.face_width_mm / 2.0
    kinds = list(DAMAGE_KINDS)
    for _ in range(2 if rng.random() < 0.3 else 1):
        kind = kinds.pop(int(rng.integers(len(kinds))))
        if kind == "missing_board":
            out.append(Damage(kind, boards[int(rng.integers(len(boards)))]))
        elif kind == "broken_board":
            out.append(Damage(kind, boards[int(rng.integers(len(boards)))], float(rng.uniform(60.0, 250.0)),
                              float(rng.uniform(-half + 100.0, half - 100.0))))
        elif kind == "pushed_block":
            out.append(Damage(kind, int(rng.integers(len(blocks))), float(rng.uniform(10.0, 60.0))))
        elif kind == "split_block":
            i = int(rng.integers(len(blocks)))
            b = ptype.boxes[blocks[i]]
            out.append(Damage(kind, i, float(rng.uniform(5.0, 25.0)),
                              float(rng.uniform(-0.25, 0.25)) * (b.hi[0] - b.lo[0])))
        else:
            out.append(Damage(kind, CORNERS[int(rng.integers(len(CORNERS)))], float(rng.uniform(20.0, 60.0))))
    return tuple(out)


def _floor_or_rack(rng: np.random.Generator, view: View) -> Shot:
    """Two thirds a floor pallet (half of them loaded) with the hall behind it, one third a rack bay as :func:`rack`."""
    if rng.random() < 1.0 / 3.0:
        d, x, underside, mount = _rack_placement(rng, view)
        return Shot(_rack_scene(rng, d, x, underside, _yaw(rng)), mount, ())
    scene, mount, pallet = _floor_pallet(rng, view, epal(), 0.5)
    _backdrop(scene, rng, view, pallet)
    return Shot(scene, mount, ())


def damaged(rng: np.random.Generator, view: View, aux: np.random.Generator) -> tuple[Scene, Mount]:
    """Damaged pallets on the floor or in a rack: a missing or broken front board, a block pushed in (10–60 mm) or
    split (5–25 mm crack), a chipped corner (20–60 mm); one or two per pallet, on every pallet of the scene.

    Stresses what the estimator takes from the face: pocket edges (a missing board makes a pocket 22 mm taller, a
    split block a narrow third opening), the face plane (a pushed-in block), the outline (a chipped corner). The
    truth is the undamaged pallet's pose: the forks go where the pallet is, not where its broken board is.
    """
    shot = _floor_or_rack(rng, view)
    scene = shot.scene
    scene.pallets = [replace(p, damage=random_damage(aux, p.ptype)) for p in scene.pallets]
    return scene, shot.mount


def dark(rng: np.random.Generator, view: View, aux: np.random.Generator) -> tuple[Scene, Mount]:
    """Dirty, dark wood and black plastic pallets (the target one of the two, neighbours any of wood, dark wood and
    black plastic), on the floor or in a rack.

    Stresses the depth a stereo camera gets from them: little texture and light, so holes. The EPAL geometry stays
    (a plastic pallet the estimator is configured for); until the D4xx sensor model (drivers/simulator/d4xx.py)
    renders materials, this scenario's depth is a wooden pallet's and it measures nothing more than floor/rack.
    """
    shot = _floor_or_rack(rng, view)
    scene = shot.scene
    pallets = []
    for p in scene.pallets:
        choices = DARK_MATERIALS if p.target else ("wood", *DARK_MATERIALS)
        pallets.append(replace(p, material=choices[int(rng.integers(len(choices)))]))
    scene.pallets = pallets
    return scene, shot.mount


def wrapped(rng: np.random.Generator, view: View, aux: np.random.Generator) -> tuple[Scene, Mount]:
    """A floor pallet under a load overhanging its face by 0–80 mm (sides by up to 40 mm), stretch-wrapped in 70 %
    of frames, the film hanging 0–60 mm down over the face's top in 70 % of those.

    Stresses the face's top edge and the deck: the load's front stands proud of the face plane, and the film
    (a surface a stereo camera sees badly, drivers/simulator/d4xx.py) covers the deck boards' ends and the front
    board, down into the pockets when longer than the 44 mm above the blocks.
    """
    d = _distance(rng)
    mount = _floor_mount(rng, view, d)
    scene = Scene()
    pallet = scene.add_pallet(epal(), _lateral(rng, view, d, epal()), d, _yaw(rng), 0.0, target=True)
    front = float(rng.uniform(*WRAP_OVERHANG_MM))
    film = bool(rng.random() < 0.7)
    skirt = float(rng.uniform(0.0, 60.0)) if film and rng.random() < 0.7 else 0.0
    add_wrapped_load(scene, pallet, rng, front, film, skirt)
    _backdrop(scene, rng, view, pallet)
    return scene, mount


def beam(rng: np.random.Generator, view: View, aux: np.random.Generator) -> tuple[Scene, Mount]:
    """A pallet on rack beams right under its bottom boards (the beam's front 0–20 mm behind the face, metal), seen
    from 1.2–1.5 m, where a driver lines up with a rack level; neighbours in half the slots, loads on 70 %.

    Stresses the face's bottom edge: the beam's front continues the face downwards, so the blocks' bottom (the
    underside the pose hangs on) has no step to find. The issue measured a pallet on a beam accepted 29 mm too
    high; :func:`rack` overhangs the beam by 20–60 mm, which leaves the step visible.
    """
    d = float(rng.uniform(*BEAM_DISTANCE_MM))
    beam_h = float(rng.uniform(100.0, 160.0))
    # add_rack leaves out a beam less than 100 mm above the floor: keep the pallet high enough to have its beam
    d, x, underside, mount = _rack_placement(rng, view, distance=d, min_underside=beam_h + 110.0)
    scene = Scene()
    target = scene.add_pallet(epal(), x, d, _yaw(rng), underside, target=True)
    bay = RackBay(overhang_mm=float(rng.uniform(*BEAM_OVERHANG_MM)), beam_height_mm=beam_h,
                  gap_mm=float(rng.uniform(75.0, 150.0)), level_pitch_mm=float(rng.uniform(1200.0, 1800.0)))
    _furnish_bay(scene, rng, target, bay, d, x, neighbour_p=0.5)
    return scene, mount


def tilted(rng: np.random.Generator, view: View, aux: np.random.Generator) -> tuple[Scene, Mount]:
    """A floor pallet with one side on a stray board: rolled (left or right side up) or pitched (front or back up)
    by 1–3°, the board as thick as that takes (15–60 mm); loaded in 40 % of frames.

    Stresses the estimator's level-frame assumption (4 DoF: a face standing upright on the floor): a rolled face
    leans in its own plane, a pitched one leans back or forward, and the underside is no longer at floor height.
    The truth is the pallet's reference point where it really is (raised with the pallet) and its heading.
    """
    d = _distance(rng)
    ptype = epal()
    angle = _either_way(rng, TILT_DEG)
    pitch, roll = (angle, 0.0) if rng.random() < 0.5 else (0.0, angle)
    mount = _floor_mount(rng, view, d, top_mm=ptype.height_mm + 70.0)
    scene = Scene()
    pallet = add_tilted_pallet(scene, ptype, _lateral(rng, view, d, ptype), d, _yaw(rng), pitch, roll, target=True)
    if rng.random() < 0.4:
        add_load(scene, pallet, rng)
    _backdrop(scene, rng, view, pallet)
    return scene, mount


def stacked(rng: np.random.Generator, view: View, aux: np.random.Generator) -> tuple[Scene, Mount]:
    """Two EPALs stacked on the floor (the top one off by up to ±30 mm and ±2°, loaded half the time); the target is
    the bottom pallet.

    Why the bottom one: a forklift at a stack forks the bottom pallet (the forks at floor height, lifting the
    stack); taking the top pallet off is another task, which needs a height in the target rule. So the ground
    truth says it plainly (:func:`target_pallet`: a pallet standing on another is never the target) and an
    accepted top pallet counts as the wrong pallet. Stresses target selection: both faces are in view, one above
    the other, at the same lateral position, so the ``forward`` rule alone cannot tell them apart.
    """
    d = _distance(rng)
    ptype = epal()
    mount = _floor_mount(rng, view, d, top_mm=2.0 * ptype.height_mm)
    scene = Scene()
    bottom = scene.add_pallet(ptype, _lateral(rng, view, d, ptype), d, _yaw(rng), 0.0, target=True)
    p = bottom.point(float(rng.uniform(-30.0, 30.0)), 0.0, float(rng.uniform(-30.0, 30.0)))
    top = scene.add_pallet(ptype, float(p[0]), float(p[2]), bottom.pose.yaw_deg + float(rng.uniform(-2.0, 2.0)),
                           ptype.height_mm)
    if rng.random() < 0.5:
        add_load(scene, top, rng)
    _backdrop(scene, rng, view, bottom)
    return scene, mount


def close(rng: np.random.Generator, view: View, aux: np.random.Generator) -> tuple[Scene, Mount]:
    """A floor pallet with neighbours less than 50 mm away side by side (one side or both), nearly parallel
    (±1°, turned away where turning in would make them touch), loaded in 40 %.

    Stresses telling pallets apart: at 3 m a 20 mm gap is 4 px, so faces merge into one wide face whose blocks
    and pockets repeat. The target is as in :func:`pair`, the pallet of :func:`target_pallet` (nearest the
    forward axis among those wholly in view).
    """
    scene, mount, target = _floor_pallet(rng, view, epal(), 0.4)
    t = target.ptype
    sides = (-1.0, 1.0) if rng.random() < 0.5 else ((1.0,) if rng.random() < 0.5 else (-1.0,))
    for side in sides:
        gap = float(rng.uniform(*CLOSE_GAP_MM))
        dyaw = float(rng.uniform(-1.0, 1.0))
        if side * t.length_mm * math.sin(math.radians(dyaw)) < -gap:      # its back would cut into the target
            dyaw = -dyaw
        other = _neighbour(scene, target, side * (t.face_width_mm + gap), float(rng.uniform(-40.0, 40.0)), dyaw)
        if rng.random() < 0.4:
            add_load(scene, other, rng)
    _backdrop(scene, rng, view, target)
    return scene, mount


def _border_x(view: View, mount: Mount, ptype: PalletType, d: float, yaw: float, side: float, cut: float) -> float:
    """The pallet's lateral position that puts the image border (``side`` +1 right, −1 left) ``cut`` mm inside
    the face's outer edge at the reference height: bisection, the point's image x grows with the pallet's."""
    edge = side * (ptype.face_width_mm / 2.0 - cut)
    local = PalletPose(0.0, -ptype.reference_height_mm, d, yaw).rotation() @ np.array([edge, 0.0, 0.0])
    want = side * math.tan(view.h_half)
    lo, hi = -3.0 * d, 3.0 * d
    for _ in range(60):
        x = (lo + hi) / 2.0
        cam = ground_to_camera(local + np.array([x, -ptype.reference_height_mm, d]), mount)
        if cam[0] / cam[2] < want:
            lo = x
        else:
            hi = x
    return (lo + hi) / 2.0


def partial(rng: np.random.Generator, view: View, aux: np.random.Generator) -> tuple[Scene, Mount]:
    """A floor pallet whose outer block is cut by the left or right image border: 10–100 % of the block's width
    outside the image; loaded in 40 % of frames.

    Stresses a face that is not all in view: both pockets are, but the face's outline and its width are not, so
    a fit that assumes the whole face slides it. The truth names the pallet (the scene's only one; no pallet is
    wholly in view, so :func:`target_pallet` keeps the designated one).
    """
    d = _distance(rng)
    mount = _floor_mount(rng, view, d)
    ptype = epal()
    yaw = _yaw(rng)
    side = 1.0 if rng.random() < 0.5 else -1.0
    blocks = front_blocks(ptype)
    outer = ptype.boxes[blocks[-1] if side > 0 else blocks[0]]
    cut = float(rng.uniform(0.1, 1.0)) * (outer.hi[0] - outer.lo[0])
    scene = Scene()
    pallet = scene.add_pallet(ptype, _border_x(view, mount, ptype, d, yaw, side, cut), d, yaw, 0.0, target=True)
    if rng.random() < 0.4:
        add_load(scene, pallet, rng)
    _backdrop(scene, rng, view, pallet)
    return scene, mount


def warehouse(rng: np.random.Generator, view: View, aux: np.random.Generator) -> tuple[Scene, Mount]:
    """One of the other warehouse scenarios per frame, drawn uniformly: the mix a shift meets, in one recording."""
    kinds = [k for k in WAREHOUSE if k != "warehouse"]
    return WAREHOUSE[kinds[int(rng.integers(len(kinds)))]](rng, view, aux)


#: the warehouse scenarios by name: (scene rng, view, damage rng) → (scene, mount)
WAREHOUSE = {"damaged": damaged, "dark": dark, "wrapped": wrapped, "beam": beam, "tilted": tilted,
             "stacked": stacked, "close": close, "partial": partial, "warehouse": warehouse}
assert tuple(WAREHOUSE) == WAREHOUSE_SCENARIOS


# --- put-away (issue 20): a rack bay in front of a vehicle that carries a pallet --------------------------------------

BAY_DISTANCE_MM = (1000.0, 3000.0)       # camera to the front beam's front face, along the forward axis
BAY_BEAM_TOP_MM = (300.0, 3000.0)        # the drop level's beam top above the floor
BAY_LIFT_MM = (50.0, 150.0)              # the carried pallet's underside above the beam top (it must clear it)
BAY_CAMERA_OVER_LOAD_MM = (60.0, 400.0)  # the camera (on the carriage) above the carried pallet's deck
BAY_YAW_DEG = 8.0                        # the rack turned against the vehicle
BAY_AXIS_ERROR_MM = 30.0                 # the forward axis this far beside the drop slot's middle
BAY_WALL_P = 0.85                        # a wall (or the back-to-back rack) behind the bay
BAY_NEIGHBOUR_P, BAY_OTHER_LEVEL_P, BAY_LOAD_P = 0.8, 0.5, 0.7
BAY_DEBRIS = ("box", "board", "person")


def _bay_rack(rng: np.random.Generator) -> BayRack:
    beam_h = float(rng.uniform(100.0, 160.0))
    # room above the drop level for the default 1000 mm clearance (appliance.settings.PutawaySettings) and more
    return BayRack(slots=int(rng.integers(1, 4)), gap_mm=float(rng.uniform(110.0, 150.0)),
                   upright_width_mm=float(rng.uniform(80.0, 120.0)), beam_height_mm=beam_h,
                   beam_depth_mm=float(rng.uniform(45.0, 60.0)), rack_depth_mm=float(rng.uniform(1000.0, 1100.0)),
                   level_pitch_mm=float(rng.uniform(1300.0, 1800.0)))


def _rack_load(scene: Scene, pallet: PlacedPallet, rng: np.random.Generator, max_height_mm: float) -> None:
    """Goods on a pallet in a rack: a carton overhanging the deck by up to 40 mm a side, no taller than the level
    leaves room for (``add_load``'s up to 1.7 m would reach through the beams above)."""
    t = pallet.ptype
    half = t.face_width_mm / 2.0
    deck_y = t.reference_height_mm - t.height_mm
    o = rng.uniform(0.0, 40.0, size=4)
    height = float(rng.uniform(200.0, max(250.0, max_height_mm)))
    scene.boxes.append(pallet.in_pallet_frame((-half - o[0], deck_y - height, -o[2]),
                                              (half + o[1], deck_y, t.length_mm + o[3]), "load"))


def _bay_debris(scene: Scene, rng: np.random.Generator, frame: RackFrame, rack: BayRack, top: float,
                slot_x: float) -> str:
    """One piece of debris in the drop slot: a carton on the beams (150–500 mm a side), a fallen bottom board
    with its three blocks (1200 × 145 × 100 mm, along or across the beams), or a person-sized cylinder
    (r 200–250 mm, 1.6–1.8 m; on the floor against the rack's front when the beam is low enough for it to reach
    into the volume, else standing on the beams). Returns the kind."""
    kind = BAY_DEBRIS[int(rng.integers(len(BAY_DEBRIS)))]
    if kind == "box":
        sx, sz, h = (float(v) for v in rng.uniform(150.0, 500.0, size=3))
        x = slot_x + float(rng.uniform(-1.0, 1.0)) * (rack.slot_width_mm / 2.0 - sx / 2.0)
        z = float(rng.uniform(sz / 2.0, rack.rack_depth_mm - sz / 2.0))
        c = frame.point(x, 0.0, z)
        scene.add_box((-sx / 2, -h, -sz / 2), (sx / 2, 0.0, sz / 2), frame.yaw_deg + float(rng.uniform(-30, 30)),
                      (float(c[0]), -top, float(c[2])), "debris:box")
    elif kind == "board":
        across = rng.random() < 0.5                      # along z (across the beams) or along the beam
        x = slot_x + float(rng.uniform(-150.0, 150.0))
        z = float(rng.uniform(400.0, rack.rack_depth_mm - 400.0)) if not across else rack.rack_depth_mm / 2.0
        c = frame.point(x, 0.0, z + (float(rng.uniform(-100.0, 100.0)) if across else 0.0))
        yaw = frame.yaw_deg + (90.0 if across else 0.0) + float(rng.uniform(-10.0, 10.0))
        origin = (float(c[0]), -top, float(c[2]))
        scene.add_box((-600.0, -22.0, -72.5), (600.0, 0.0, 72.5), yaw, origin, "debris:board")
        for bx in (-600.0, -72.5, 455.0):                 # blocks 145 mm, under the board as it lies upside down
            scene.add_box((bx, -100.0, -72.5), (bx + 145.0, -22.0, 72.5), yaw, origin, "debris:board")
    else:
        r = float(rng.uniform(200.0, 250.0))
        height = float(rng.uniform(1600.0, 1800.0))
        if top + 200.0 < height:                         # on the floor, its back against the beam's front
            c = frame.point(slot_x + float(rng.uniform(-200.0, 200.0)), 0.0, -r - float(rng.uniform(5.0, 40.0)))
            add_cylinder(scene, float(c[0]), float(c[2]), r, 0.0, height, "debris:person")
        else:                                            # someone in the rack, on the beams
            c = frame.point(slot_x + float(rng.uniform(-150.0, 150.0)), 0.0, rack.rack_depth_mm / 2.0)
            room = rack.level_pitch_mm - rack.beam_height_mm - 50.0
            add_cylinder(scene, float(c[0]), float(c[2]), r, top, min(height, room), "debris:person")
    return kind


def _carried_pallet(scene: Scene, front_mm: float, underside_mm: float) -> None:
    """The EPAL on the forks (no load: the camera on the carriage looks over its deck), its face towards the rack
    ``front_mm`` ahead of the camera; free boxes (``carried:*``), not a pallet of the scene, which the pick
    estimator's truth would list."""
    t = epal()
    phantom = PlacedPallet(t, PalletPose(0.0, -(underside_mm + t.reference_height_mm), front_mm, 180.0))
    scene.boxes.extend(replace(b, label="carried:" + b.label.split(":", 1)[-1]) for b in phantom.boxes())


def bay_scene(rng: np.random.Generator, view: View, contents: str) -> tuple[Scene, Mount]:
    """A rack run of bays 1–3 slots wide (neighbouring slots and bays loaded, other levels too), its drop slot
    ``contents`` ("empty", "pallet", "debris"), seen from 1–3 m by a camera on a vehicle carrying a pallet lifted
    50–150 mm over the drop level's beam (0.3–3 m high), the camera 60–400 mm over the carried pallet's deck and
    pitched so the beam lies in the image's upper part and the carried pallet in its lower part.

    The vehicle's forward axis points at the drop slot's middle (within ±30 mm), the rack turned by up to ±8°.
    The truth (:class:`BayTruth`) is the drop bay's beam, uprights and slot; its drop volume's state is computed
    by ground_truth from the boxes, so it holds for any configured volume.
    """
    d = float(rng.uniform(*BAY_DISTANCE_MM))
    top = float(rng.uniform(*BAY_BEAM_TOP_MM))
    rack = _bay_rack(rng)
    slot = int(rng.integers(rack.slots))
    u = rack.slot_x_mm(0, slot) + float(rng.uniform(-BAY_AXIS_ERROR_MM, BAY_AXIS_ERROR_MM))
    yaw = float(rng.uniform(-BAY_YAW_DEG, BAY_YAW_DEG))
    psi = math.radians(yaw)
    frame = RackFrame((-u * math.cos(psi), -top, d + u * math.sin(psi)), yaw)
    scene = Scene()
    add_bay_rack(scene, frame, rack, top)
    room = rack.level_pitch_mm - rack.beam_height_mm - 144.0 - 80.0
    n = rack.bays_each_side
    for k in bay_levels(rack, top):
        for bay in range(-n, n + 1):
            for j in range(rack.slots):
                if (k, bay, j) == (0, 0, slot):
                    continue
                if rng.random() < (BAY_NEIGHBOUR_P if k == 0 else BAY_OTHER_LEVEL_P):
                    p = add_rack_pallet(scene, frame, rack, top, rack.slot_x_mm(bay, j), k,
                                        float(rng.uniform(20.0, 60.0)), float(rng.uniform(-0.5, 0.5)))
                    if rng.random() < BAY_LOAD_P:
                        _rack_load(scene, p, rng, room)
    slot_x = rack.slot_x_mm(0, slot)
    kind = contents
    if contents == "pallet":
        p = add_rack_pallet(scene, frame, rack, top, slot_x + float(rng.uniform(-40.0, 40.0)), 0,
                            float(rng.uniform(20.0, 60.0)), float(rng.uniform(-1.0, 1.0)))
        if rng.random() < BAY_LOAD_P:
            _rack_load(scene, p, rng, room)
    elif contents == "debris":
        kind = "debris:" + _bay_debris(scene, rng, frame, rack, top, slot_x)
    if rng.random() < BAY_WALL_P:
        w = frame.point(0.0, 0.0, rack.rack_depth_mm + float(rng.uniform(200.0, 2500.0)))
        add_wall(scene, float(w[2]), yaw, float(w[0]))
    lift = float(rng.uniform(*BAY_LIFT_MM))
    over = float(rng.uniform(*BAY_CAMERA_OVER_LOAD_MM))
    above = lift + 144.0 + over                            # camera above the beam top
    dep = math.degrees(math.atan2(above, d))               # the beam's top edge below the horizon
    vh = math.degrees(view.v_half)
    pitch = float(rng.uniform(max(0.0, dep - 0.2 * vh), dep + 0.5 * vh))
    # the carried pallet's front: inside the image's bottom, and low enough in the view not to hide the beam's
    # face down to its bottom edge
    f_lo = over / math.tan(math.radians(vh + pitch - 2.0))
    f_hi = min(0.85 * over * d / (above + rack.beam_height_mm), d - 600.0)
    front = float(rng.uniform(f_lo, f_hi)) if f_hi > f_lo else f_hi
    _carried_pallet(scene, max(150.0, front), top + lift)
    _, roll = _tilt(rng)
    scene.putaway = BayTruth(frame, rack, top, u, kind)
    return scene, Mount(round(top + above, 1), round(-pitch, 3), round(roll, 3))


def bay_empty(rng: np.random.Generator, view: View) -> tuple[Scene, Mount]:
    """The drop slot empty (:func:`bay_scene`)."""
    return bay_scene(rng, view, "empty")


def bay_occupied(rng: np.random.Generator, view: View) -> tuple[Scene, Mount]:
    """A pallet (loaded in 70 %) already in the drop slot (:func:`bay_scene`)."""
    return bay_scene(rng, view, "pallet")


def bay_debris(rng: np.random.Generator, view: View) -> tuple[Scene, Mount]:
    """Debris in the drop slot: a carton, a fallen board with its blocks, or a person-sized cylinder
    (:func:`bay_scene`)."""
    return bay_scene(rng, view, "debris")


PUTAWAY = {"bay-empty": bay_empty, "bay-occupied": bay_occupied, "bay-debris": bay_debris}
assert tuple(PUTAWAY) == PUTAWAY_SCENARIOS
SINGLE_SHOT.update(PUTAWAY)


# --- sequences --------------------------------------------------------------------------------------------------------


def _approach_phase(t_s: float) -> tuple[float, float]:
    """(time into the current drive-and-dwell cycle, the drive's duration) in seconds."""
    drive = (APPROACH_START_MM - APPROACH_END_MM) / APPROACH_SPEED_MM_S
    return t_s % (drive + APPROACH_HOLD_S), drive


def approach_distance_mm(t_s: float) -> float:
    """Target distance at time t: 3.2 m → 1.2 m at 1 m/s, a 1 s dwell, then again (so endless streams loop)."""
    tc, drive = _approach_phase(t_s)
    return APPROACH_START_MM - APPROACH_SPEED_MM_S * min(tc, drive)


def approach_speed_mm_s(t_s: float) -> float:
    """The vehicle's forward speed at time t of the approach (the odometry it would report): driving or dwelling."""
    tc, drive = _approach_phase(t_s)
    return APPROACH_SPEED_MM_S if tc < drive else 0.0


def _sequence_scene(rng: np.random.Generator, view: View, distance: float, mount_at: float) -> tuple[Scene, Mount]:
    """One floor scene with the target at ``distance`` and a mount that still shows it at ``mount_at``."""
    ptype = epal()
    mount = _floor_mount(rng, view, mount_at)
    scene = Scene()
    pallet = scene.add_pallet(ptype, float(rng.uniform(-100.0, 100.0)), distance, _yaw(rng, 8.0), 0.0, target=True)
    if rng.random() < 0.5:
        add_load(scene, pallet, rng)
    _backdrop(scene, rng, view, pallet, near_mm=distance - 400.0)
    return scene, mount


def _rack_sequence_scene(rng: np.random.Generator, view: View, distance: float,
                         mount_at: float) -> tuple[Scene, Mount]:
    """A rack bay with neighbours (as :func:`rack`), the target at ``distance``, a mount that still shows it at
    ``mount_at``."""
    d, x, underside, mount = _rack_placement(rng, view, distance, mount_at)
    return _rack_scene(rng, d, x, underside, _yaw(rng, 8.0)), mount


# --- commissioning (palletd calibrate mount) --------------------------------------------------------------------------

#: the calibration-pallet scene's pallet, in the vehicle frame: on the forks' centre line, square to them, its
#: reference point this far ahead of the fork centre (as after the forks were fully inserted and the vehicle backed
#: out by a measured distance)
CALIBRATION_PALLET_AT_MM = 2000.0
#: the camera's place on the vehicle relative to the fork centre (docs/frames.md, vehicle): x ahead, y left, yaw left
CALIBRATION_X_MM, CALIBRATION_Y_MM, CALIBRATION_YAW_DEG = (0.0, 300.0), (-150.0, 150.0), (-3.0, 3.0)
#: the hall's back wall beyond the clear floor (calibration must fit the floor, not the wall)
CALIBRATION_WALL_MM = (6000.0, 9000.0)


@dataclass(frozen=True)
class CalibrationPlacement:
    """The camera of a calibration seed: the simulator's mount (height, pitch, roll) and where it sits on the
    vehicle (x, y, yaw relative to the fork centre), the ground truth ``palletd calibrate mount`` must find."""

    mount: Mount
    x_mm: float
    y_mm: float
    yaw_deg: float

    def vehicle_frame(self) -> VehicleFrame:
        from appliance.settings import MountSettings
        m = self.mount
        return VehicleFrame(MountSettings(height_mm=m.height_mm, pitch_deg=m.pitch_deg, roll_deg=m.roll_deg,
                                          x_mm=self.x_mm, y_mm=self.y_mm, yaw_deg=self.yaw_deg))


def calibration_placement(seed: int, view: View) -> CalibrationPlacement:
    """The camera placement of calibration seed ``seed``: one camera for both calibration scenarios, so that a
    seed's ``calibration`` (the floor step) and ``calibration-pallet`` (the yaw/lateral step) commission the same
    mount. The height window keeps the pallet of the second step in view."""
    rng = scenario_rng("calibration", seed)
    mount = _floor_mount(rng, view, CALIBRATION_PALLET_AT_MM)
    x = float(rng.uniform(*CALIBRATION_X_MM))
    y = float(rng.uniform(*CALIBRATION_Y_MM))
    yaw = float(rng.uniform(*CALIBRATION_YAW_DEG))
    return CalibrationPlacement(mount, round(x, 1), round(y, 1), round(yaw, 3))


def calibration_scene(scenario: str, seed: int, view: View) -> tuple[Scene, Mount]:
    """A clear, flat floor up to a back wall 6–9 m away (``calibration``), with an EPAL at
    (CALIBRATION_PALLET_AT_MM, 0) square to the forks in the vehicle frame for ``calibration-pallet``."""
    placement = calibration_placement(seed, view)
    rng = scenario_rng("calibration", seed, 1)
    scene = Scene()
    add_wall(scene, float(rng.uniform(*CALIBRATION_WALL_MM)), _yaw(rng, 10.0))
    if scenario == "calibration-pallet":
        ptype = epal()
        level = placement.vehicle_frame().pose_to_level(
            VehiclePose(CALIBRATION_PALLET_AT_MM, 0.0, ptype.reference_height_mm, 0.0))
        scene.add_pallet(ptype, level.x_mm, level.z_mm, level.yaw_deg, 0.0, target=True)
    return scene, placement.mount


def _teach_scene(rng: np.random.Generator, view: View, ptype: PalletType) -> tuple[Scene, Mount]:
    """One empty pallet standing square to a still camera at 1.3–1.8 m, the hall behind it: what
    ``palletd teach-pallet`` measures a type from (a scenario of its own, so no other scenario's renders change)."""
    d = float(rng.uniform(*TEACH_DISTANCE_MM))
    mount = _floor_mount(rng, view, d)
    scene = Scene()
    pallet = scene.add_pallet(ptype, float(rng.uniform(-100.0, 100.0)), d, _yaw(rng, TEACH_YAW_DEG), 0.0, target=True)
    _backdrop(scene, rng, view, pallet, near_mm=d - 400.0)
    return scene, mount


class ScenarioPlayer:
    """Which scene and mount frame ``index`` of a scenario shows; sequences keep their scene."""

    def __init__(self, scenario: str, seed: int, intrinsics: Intrinsics, fps: float) -> None:
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
        self.scenario, self.seed, self.fps = scenario, int(seed), float(fps)
        self.view = View.of(intrinsics)
        self._base: tuple[Scene, Mount] | None = None
        if scenario == "approach":
            self._base = _sequence_scene(scenario_rng(scenario, seed), self.view, APPROACH_START_MM, APPROACH_END_MM)
        elif scenario == "rack-approach":
            self._base = _rack_sequence_scene(scenario_rng(scenario, seed), self.view, APPROACH_START_MM,
                                              APPROACH_END_MM)
        elif scenario == "still":
            self._base = _sequence_scene(scenario_rng(scenario, seed), self.view, STILL_DISTANCE_MM, STILL_DISTANCE_MM)
        elif scenario in CALIBRATION_SCENARIOS:
            self._base = calibration_scene(scenario, self.seed, self.view)
        elif scenario in ("teach", "teach-long"):
            self._base = _teach_scene(scenario_rng(scenario, seed), self.view,
                                      epal() if scenario == "teach" else epal_long())

    def shot(self, index: int) -> Shot:
        if self._base is None:
            rng = scenario_rng(self.scenario, self.seed, index)
            if self.scenario in WAREHOUSE:
                aux = scenario_rng(self.scenario, self.seed, index, DAMAGE_STREAM)
                scene, mount = WAREHOUSE[self.scenario](rng, self.view, aux)
            elif self.scenario == "mixed":
                scene, mount = mixed(rng, self.view)
            elif self.scenario in TYPE_OF_SCENARIO:
                scene, mount = type_alone(rng, self.view, BUILTIN[TYPE_OF_SCENARIO[self.scenario]]())
            else:
                scene, mount = SINGLE_SHOT[self.scenario](rng, self.view)
            return Shot(scene, mount, (index,))
        scene, mount = self._base
        if self.scenario in STILL_CAMERA:
            return Shot(scene, mount, ())
        travel = APPROACH_START_MM - approach_distance_mm(index / self.fps)
        return Shot(scene.shifted(0.0, -travel), mount, (round(travel, 6),))

    def odometry(self, index: int) -> Odometry | None:
        """The vehicle's motion at frame ``index`` of a sequence (None for single shots: no vehicle drives)."""
        if self._base is None:
            return None
        if self.scenario in STILL_CAMERA:
            return Odometry(0.0, 0.0)
        return Odometry(approach_speed_mm_s(index / self.fps), 0.0)

    def noise_rng(self, index: int) -> np.random.Generator:
        """The sensor noise stream of frame ``index`` (independent of the scene stream)."""
        return scenario_rng(self.scenario, self.seed, index, 1)


# --- ground truth -----------------------------------------------------------------------------------------------------


def _in_image(pose: dict[str, float], intr: Intrinsics) -> bool:
    if pose["z_mm"] <= 0:
        return False
    u, v = project_points(intr, np.array([[pose["x_mm"], pose["y_mm"], pose["z_mm"]]]))[0]
    return bool(0 <= u < intr.width and 0 <= v < intr.height)


def _face_in_image(p: PlacedPallet, mount: Mount, intr: Intrinsics) -> bool:
    """Whether the pallet's whole front face (its four corners) lies in front of the camera and in the image."""
    t = p.ptype
    half = t.face_width_mm / 2.0
    top, bottom = t.reference_height_mm - t.height_mm, t.reference_height_mm
    level_from_camera = mount.level_from_camera()
    pts = np.array([p.point(x, y, 0.0) for x in (-half, half) for y in (top, bottom)])
    pts[:, 1] += mount.height_mm                     # ground → level frame
    cam = pts @ level_from_camera                    # level → camera (row vectors)
    if np.any(cam[:, 2] <= 0):
        return False
    uv = project_points(intr, cam)
    return bool(np.all((uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)))


def _on_another(p: PlacedPallet, pallets: list[PlacedPallet]) -> bool:
    """Whether ``p`` stands on another pallet's deck (the upper pallet of a stack): its underside within 30 mm of
    that pallet's top and its reference point within half a face width of that pallet's, horizontally."""
    for q in pallets:
        if q is p:
            continue
        on_top = abs(p.underside_mm - (q.underside_mm + q.ptype.height_mm)) < 30.0
        if on_top and math.hypot(p.pose.x_mm - q.pose.x_mm, p.pose.z_mm - q.pose.z_mm) < q.ptype.face_width_mm / 2:
            return True
    return False


def target_pallet(scene: Scene, mount: Mount, intr: Intrinsics) -> PlacedPallet | None:
    """The pallet the product's default target rule (``forward``) should pick: of those whose whole face is in
    the image, the one whose reference point is nearest the camera's forward axis (smallest |x| in the level
    frame, which shares the ground frame's x). The scene's own designated pallet when none is wholly in view.

    The scenarios place a designated pallet (the rack's middle slot, the pair's inner one); when the camera's
    lateral offset puts a neighbour nearer the forward axis, the neighbour is what a forklift driving
    straight ahead would fork, and what ``forward`` picks, so ground truth marks it.

    A pallet standing on another (the top of a stack, :func:`stacked`) is never the target: a forklift forks a
    stack by its bottom pallet, so the bottom one is the target even where the top one is nearer the axis.
    """
    whole = [p for p in scene.pallets if _face_in_image(p, mount, intr) and not _on_another(p, scene.pallets)]
    if not whole:
        return next((p for p in scene.pallets if p.target), None)
    return min(whole, key=lambda p: (abs(p.pose.x_mm), not p.target))


def ground_truth(shot: Shot, intr: Intrinsics, scenario: str, timestamp_ms: float) -> dict[str, Any]:
    """The JSON-able truth of a frame: mount and each pallet whose reference point is in view (target always).

    ``target`` marks the pallet of :func:`target_pallet` (the default ``forward`` rule of the estimator).
    """
    chosen = target_pallet(shot.scene, shot.mount, intr)
    pallets = []
    for p in shot.scene.pallets:
        pose = p.camera_pose(shot.mount)
        is_target = p is chosen
        if is_target or _in_image(pose, intr):
            pallets.append({"type": p.ptype.name, **{k: round(v, 3) for k, v in pose.items()}, "target": is_target})
    pallets.sort(key=lambda g: not g["target"])
    out = {"timestamp_ms": timestamp_ms, "scenario": scenario, "mount": shot.mount.to_dict(), "pallets": pallets}
    if shot.scene.putaway is not None:
        out["putaway"] = putaway_truth(shot)
    return out


#: objects whose box comes this close to the default drop volume are listed in the truth (for other volumes)
PUTAWAY_OBJECT_REACH_MM = 600.0


def putaway_truth(shot: Shot) -> dict[str, Any]:
    """The put-away truth of a bay scene, level frame (camera at the origin, y down; docs/frames.md).

    ``beam``: the drop bay's front beam, its top front edge at the bay's middle (x, y, z) turned by ``yaw_deg``
    (PalletPose convention), its ends ``left_mm``/``right_mm`` along it (the uprights' inner faces), its profile
    height; ``axis_mm``: where the camera's forward axis crosses the edge, along it; ``clear_width_mm`` between the
    uprights; ``contents`` of the drop slot; ``vehicle``: the beam in the vehicle frame of a camera right above the
    fork centre, square to the vehicle (the default ``[mount]`` x, y, yaw), x where the forward axis meets the
    front face, z of its top edge, yaw; ``objects``: every box near the drop slot (8 level-frame corners each), so
    an evaluation can tell what any volume there holds; ``drop_volume``: the default volume's box and its state
    (:func:`appliance.putaway.boxes.volume_state`).
    """
    from appliance.putaway.boxes import drop_box, volume_state
    from appliance.settings import PutawaySettings
    truth = shot.scene.putaway
    assert truth is not None
    lift = np.array([0.0, shot.mount.height_mm, 0.0])               # ground → level frame
    centre = truth.frame.point(0.0, 0.0, 0.0) + lift
    edge = truth.frame.point(truth.axis_x_mm, 0.0, 0.0) + lift
    half = truth.rack.clear_width_mm / 2.0
    box = drop_box(edge, truth.frame.yaw_deg, PutawaySettings(), epal())
    reach = box.grown(PUTAWAY_OBJECT_REACH_MM)
    objects = []
    for b in shot.scene.all_boxes():
        corners = b.corners() + lift
        if reach.contains(corners).any() or _yaw_box_of(b, lift).contains(reach.corners()).any() or \
                _edges_cross(corners, reach):
            objects.append({"label": b.label, "corners": np.round(corners, 1).tolist()})
    state = volume_state([np.array(o["corners"]) for o in objects], box)
    return {"beam": {"x_mm": round(float(centre[0]), 2), "y_mm": round(float(centre[1]), 2),
                     "z_mm": round(float(centre[2]), 2), "yaw_deg": round(truth.frame.yaw_deg, 4),
                     "left_mm": round(-half, 2), "right_mm": round(half, 2),
                     "profile_mm": round(truth.rack.beam_height_mm, 2)},
            "axis_mm": round(truth.axis_x_mm, 2), "clear_width_mm": round(truth.rack.clear_width_mm, 2),
            "beam_top_mm": round(truth.beam_top_mm, 2), "contents": truth.contents,
            "vehicle": {"beam_x_mm": round(_axis_distance(truth), 2), "beam_z_mm": round(truth.beam_top_mm, 2),
                        "beam_yaw_deg": round(-truth.frame.yaw_deg, 4)},
            "objects": objects, "drop_volume": {"box": box.to_dict(), "state": state}}


def _axis_distance(truth: BayTruth) -> float:
    """Ground z where the camera's forward axis (ground x = 0) meets the beam's front face."""
    return float(truth.frame.point(truth.axis_x_mm, 0.0, 0.0)[2])


def _yaw_box_of(b: SceneBox, lift: np.ndarray) -> Any:
    from appliance.putaway.boxes import YawBox
    return YawBox(b.lo, b.hi, b.yaw_deg, tuple(float(v) for v in np.asarray(b.origin) + lift))


def _edges_cross(corners: np.ndarray, box: Any) -> bool:
    """Whether a box passes through ``box`` without a corner inside either (a long beam through a volume)."""
    from appliance.putaway.boxes import overlap_mm
    w, h = overlap_mm(corners, box)
    return w > 0 and h > 0
