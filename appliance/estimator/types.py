"""Several pallet types at once (issue 19, item 2): the types a frame is searched for, and which one a pallet is.

``[pallet] types = ["epal", "epal-long", "cp1"]`` makes one :class:`~appliance.estimator.model.PalletModel` per
type; the first is the default type (what the rules that need one pallet's size use: stacks, the face probe
beside a pallet). What a frame costs is kept near one type's by sharing everything that does not depend on the
type and filtering before the costly steps:

- the slices (their depth sized for the widest face: :func:`~appliance.estimator.slicing.fitted_depth_mm`) and
  each slice's hole rectangles are found once, within the union of the types' pocket size limits
  (:func:`union_limits`) and for the smallest face's pixel count;
- each type pairs those holes by its own pocket geometry (width, height, centre distance; cheap, no
  registration), so a hypothesis is registered only against the types whose pockets its pair passes;
- the front-view search (whole faces) runs for every type where no type's whole pockets were found; where some
  were, for the types that paired none only if the frame's answer is no target (``Estimator._with_skipped``),
  and then on the face-sized solids no pair found explains (:func:`explained`); a slice's face-sized solids, the
  solids' face planes and each plane's rectified class image are found once for every type
  (:class:`~appliance.estimator.front_view.FaceViews`), each type's template matched on its window of that image
  where the window coarsened to 2 × 2 cells shows it may hold the face (``front_view.PRESCREEN_MATCH``);
- hypotheses of several types at one place are all registered; the merge of duplicates keeps the accepted one
  with the best Q, which is the type reported (:func:`type_fits` ranks them, :func:`close_fit` says when the two
  best fit within ``TYPE_MARGIN``: an EPAL's 800 mm side and an EUR 6's 800 mm side are nearly one face; where
  their lengths differ, the length the camera sees decides, :mod:`~appliance.estimator.pallet_shape`), and so
  does the merge of candidates whose faces overlap (:func:`faces_overlap`: two types' faces of different widths
  are one pallet even where their reference points lie further apart than ``select.MERGE_MM``: an EPAL
  registered across an EUR 6 and the gap beside it).

With one type configured every step runs exactly as before: the union of one type's limits is its limits, and no
two hypotheses of one type stand at one place (the rough poses are merged per type).

The PLC's ``pallet_type`` command restricts the search to one configured type (:meth:`TypeSet.restricted`):
"this type only".
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

from appliance.estimator.model import PalletModel
from appliance.estimator.pockets import PocketPair
from appliance.estimator.select import MERGE_HEIGHT_MM, MERGE_MM
from appliance.geometry import PalletPose
from appliance.pallet_types import PalletType

#: pocket size limits of a slice (working px): min width, min height, max width, max height
Limits = tuple[float, float, float, float]

#: two types whose Q at one place differ by less than this fraction of the better one fit alike: the type is
#: reported, and flagged unclear (the tracker keeps a track's type through such frames) ...
TYPE_MARGIN = 0.05
#: ... and by less than TYPE_NOISE·√((1 − r) / r) where the better fit matched a share r of its template's points
#: (its fitness): Q is a count of matched points, and where half the template is matched (r ≈ 0.5, a D415 beyond
#: ~2 m) two alike faces' Q differed by up to 13 % with the wrong type ahead. Of the catalogue frames two types
#: fit (767), the confidently wrong went 5 → 1 (seeds 4242 / 777, where it was chosen) and 6 → 0 (500 / 501, to
#: check it), the right ones flagged 14 → 34 and 11 → 38 (docs/tuning.md, "Twin types at range: unclear, not
#: wrong")
TYPE_NOISE = 0.10
#: two faces are one pallet where they overlap along the face by more than this share of the narrower one
#: (within ``select.MERGE_MM`` of each other's plane and ``select.MERGE_HEIGHT_MM`` in height)
FACE_OVERLAP = 0.5

T = TypeVar("T")


@dataclass(frozen=True)
class TypeSet:
    """The configured types' models (the first the default type) and the one type a PLC restricted the search
    to, if any."""

    models: tuple[PalletModel, ...]
    #: the name of the only type searched for (the PLC's ``pallet_type`` command), None: every configured type
    only: str | None = None

    def __post_init__(self) -> None:
        if not self.models:
            raise ValueError("no pallet type configured")
        names = [m.pallet.name for m in self.models]
        if len(set(names)) != len(names):
            raise ValueError(f"pallet types listed twice: {names}")
        if self.only is not None and self.only not in names:
            raise ValueError(f"pallet type {self.only!r} is not configured ({', '.join(names)})")

    @classmethod
    def build(cls, pallets: Sequence[PalletType]) -> TypeSet:
        """One model per type, in the order given (each ~70 ms to build)."""
        return cls(tuple(PalletModel.build(p) for p in pallets))

    @property
    def default(self) -> PalletModel:
        """The default type's model: the first configured, or the one type the search is restricted to."""
        return self.active[0]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(m.pallet.name for m in self.models)

    @property
    def active(self) -> tuple[PalletModel, ...]:
        """The models a frame is searched with (every configured one, or the one the PLC asked for)."""
        if self.only is None:
            return self.models
        return tuple(m for m in self.models if m.pallet.name == self.only)

    def named(self, name: str | None) -> PalletModel:
        """The model of a type searched for, by name; the default's for None or another (a track started before
        the search was restricted to one type)."""
        return next((m for m in self.active if m.pallet.name == name), self.default)

    def restricted(self, name: str | None) -> TypeSet:
        """The same models, searched for ``name`` only (None: every one); ValueError for a type not configured."""
        return TypeSet(self.models, name)


def explained(box: tuple[int, int, int, int], pairs: Sequence[PocketPair]) -> bool:
    """Whether a face-sized solid (x, y, w, h, working px) holds both pockets of one of ``pairs`` (their centres):
    a pallet already found there, by another type's pockets."""
    x, y, w, h = box
    for pair in pairs:
        if all(x <= c[0] < x + w and y <= c[1] < y + h for c in (pair.left.rect.centre, pair.right.rect.centre)):
            return True
    return False


def faces_overlap(a: PalletPose, a_width_mm: float, b: PalletPose, b_width_mm: float) -> bool:
    """Whether two level-frame faces of these widths are one pallet's: at one height, in one plane (``b``'s
    reference point within ``MERGE_MM`` of ``a``'s face plane) and overlapping along ``a``'s face by more than
    ``FACE_OVERLAP`` of the narrower face."""
    along = _along_in_plane(a, b)
    narrower = min(a_width_mm, b_width_mm)
    return along is not None and _overlap_mm(along, a_width_mm, b_width_mm) > FACE_OVERLAP * narrower


def _along_in_plane(a: PalletPose, b: PalletPose) -> float | None:
    """How far ``b``'s reference point lies from ``a``'s along ``a``'s face (mm), where the two are at one height
    (``MERGE_HEIGHT_MM``) and in one plane (``b`` within ``MERGE_MM`` of ``a``'s face plane); None elsewhere."""
    if abs(a.y_mm - b.y_mm) >= MERGE_HEIGHT_MM:
        return None
    yaw = math.radians(a.yaw_deg)
    dx, dz = b.x_mm - a.x_mm, b.z_mm - a.z_mm
    depth = dx * math.sin(yaw) + dz * math.cos(yaw)          # a's normal (PalletPose.rotation()[:, 2])
    if abs(depth) >= MERGE_MM:
        return None
    return dx * math.cos(yaw) - dz * math.sin(yaw)           # its face direction (rotation()[:, 0])


def _overlap_mm(along: float, a_width_mm: float, b_width_mm: float) -> float:
    """How far two faces centred ``along`` apart on one line overlap (mm; negative: the gap between them)."""
    return min(a_width_mm / 2.0, along + b_width_mm / 2.0) - max(-a_width_mm / 2.0, along - b_width_mm / 2.0)


#: two faces in one plane at one height that overlap along it by more than this (mm), and are not one pallet
#: (:func:`faces_overlap`), cannot both stand where they were found: the pose errors of two right neighbours 0 mm
#: apart are ~10 mm (p95) each
COLLIDE_MM = 60.0
#: of two colliding faces (:func:`faces_collide`) the better one stands where it was found when its sensor Q is more
#: than this many times the other's: the ghosts of a neighbour (a type's face fitted 300-500 mm along it) that
#: collided with a right target had 0.43-0.47 of its Q on mixed 4242 (0.68 and 0.91 on the held-out 31337 / 777:
#: those stay unclear), the right neighbours a wrong target ran into 1.54-2.87 times the target's (docs/tuning.md)
COLLIDE_Q_RATIO = 1.5


def faces_collide(a: PalletPose, a_width_mm: float, b: PalletPose, b_width_mm: float) -> bool:
    """Whether two level-frame faces of these widths stand in one another: at one height, in one plane (as
    :func:`faces_overlap` says) and overlapping along ``a``'s face by more than ``COLLIDE_MM``."""
    along = _along_in_plane(a, b)
    return along is not None and _overlap_mm(along, a_width_mm, b_width_mm) > COLLIDE_MM


def merge_faces(items: Sequence[T], pose_of: Callable[[T], PalletPose], width_of: Callable[[T], float],
                better: Callable[[T], tuple]) -> list[T]:
    """One item per pallet where several types' faces overlap (:func:`faces_overlap`): the best (lowest
    ``better``) kept, in that order (as ``select.merge``, with the faces' widths)."""
    out: list[T] = []
    for item in sorted(items, key=better):
        p, w = pose_of(item), width_of(item)
        if not any(faces_overlap(pose_of(o), width_of(o), p, w) for o in out):
            out.append(item)
    return out


def union_limits(limits: Sequence[Limits]) -> Limits:
    """The pocket size limits that admit every type's pockets: the smallest minima and the largest maxima."""
    return (min(lim[0] for lim in limits), min(lim[1] for lim in limits),
            max(lim[2] for lim in limits), max(lim[3] for lim in limits))


@dataclass(frozen=True)
class TypeFit:
    """How well one type fits a pallet: its name and the Q of that type's accepted candidate there, and that
    candidate's fitness r (the share of its template's visible points matched: how noisy the Q is)."""

    name: str
    q: float
    fitness: float = 1.0


def type_fits(fits: Sequence[TypeFit]) -> tuple[TypeFit, ...]:
    """The fits of one place, best first, one per type (its best Q)."""
    best: dict[str, TypeFit] = {}
    for f in fits:
        if f.name not in best or f.q > best[f.name].q:
            best[f.name] = f
    return tuple(sorted(best.values(), key=lambda f: -f.q))


def fit_margin(fitness: float, margin: float = TYPE_MARGIN) -> float:
    """The share of the better Q within which two types fit alike, for the better fit's ``fitness``
    (TYPE_MARGIN, TYPE_NOISE)."""
    r = min(max(fitness, 1e-3), 1.0)
    return max(margin, TYPE_NOISE * math.sqrt((1.0 - r) / r))


def close_fit(fits: Sequence[TypeFit], margin: float = TYPE_MARGIN) -> bool:
    """Whether the two best types of one place (``fits`` best first) fit within :func:`fit_margin` of the better
    Q."""
    return len(fits) >= 2 and fits[0].q - fits[1].q <= fit_margin(fits[0].fitness, margin) * max(fits[0].q, 1e-9)
