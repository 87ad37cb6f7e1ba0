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
- the front-view search (whole faces, where no whole pockets were found) runs for each type that paired no
  whole holes, on the face-sized solids no other type's pair explains (:func:`explained`): a pallet of another
  type found by its pockets is not searched again as this one, while a pallet beside it still is;
- hypotheses of several types at one place are all registered; the merge of duplicates keeps the accepted one
  with the best Q, which is the type reported (:func:`type_fits` ranks them, :func:`close_fit` says when the two
  best fit within ``TYPE_MARGIN``: an EPAL's 800 mm side and an EUR 6's 800 mm side are nearly one face).

With one type configured every step runs exactly as before: the union of one type's limits is its limits, and no
two hypotheses of one type stand at one place (the rough poses are merged per type).

The PLC's ``pallet_type`` command restricts the search to one configured type (:meth:`TypeSet.restricted`):
"this type only".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from appliance.estimator.model import PalletModel
from appliance.estimator.pockets import PocketPair
from appliance.pallet_types import PalletType

#: pocket size limits of a slice (working px): min width, min height, max width, max height
Limits = tuple[float, float, float, float]

#: two types whose Q at one place differ by less than this fraction of the better one fit alike: the type is
#: reported, and flagged unclear (the tracker keeps a track's type through such frames)
TYPE_MARGIN = 0.05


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


def union_limits(limits: Sequence[Limits]) -> Limits:
    """The pocket size limits that admit every type's pockets: the smallest minima and the largest maxima."""
    return (min(lim[0] for lim in limits), min(lim[1] for lim in limits),
            max(lim[2] for lim in limits), max(lim[3] for lim in limits))


@dataclass(frozen=True)
class TypeFit:
    """How well one type fits a pallet: its name and the Q of that type's accepted candidate there."""

    name: str
    q: float


def type_fits(fits: Sequence[TypeFit]) -> tuple[TypeFit, ...]:
    """The fits of one place, best first, one per type (its best Q)."""
    best: dict[str, TypeFit] = {}
    for f in fits:
        if f.name not in best or f.q > best[f.name].q:
            best[f.name] = f
    return tuple(sorted(best.values(), key=lambda f: -f.q))


def close_fit(fits: Sequence[TypeFit], margin: float = TYPE_MARGIN) -> bool:
    """Whether the two best types of one place (``fits`` best first) fit within ``margin`` of the better Q."""
    return len(fits) >= 2 and fits[0].q - fits[1].q <= margin * max(fits[0].q, 1e-9)
