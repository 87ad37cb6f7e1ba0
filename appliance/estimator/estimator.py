"""The pallet pose estimator: thesis figure 3.1 as :meth:`Estimator.estimate`, one call per step.

The steps are the modules of this package; :class:`Estimator` holds only what lasts beyond a frame (settings,
the pallet type's templates, cumulative timings), and each frame's state is a
:class:`~appliance.estimator.context.FrameContext`.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import defaultdict
from collections.abc import Sequence

import cv2
import numpy as np

from appliance import target_rule
from appliance.estimator import (
    crop,
    face,
    face_align,
    face_plane,
    front_view,
    pallet_shape,
    pocket_check,
    pockets,
    quality,
    rectangles,
    refine,
    rough_pose,
    select,
    side_face,
    slicing,
    types,
)
from appliance.estimator.context import FrameContext, Slice, SliceRecord
from appliance.estimator.deadline import CLOCK, Deadline
from appliance.estimator.hole_filling import fill_small_holes
from appliance.estimator.hypothesis import Budget, Hypothesis
from appliance.estimator.level import (
    FLOOR_MARGIN_MM,
    FactorCache,
    LevelView,
    estimate_floor,
    level_frame,
    sanitize_depth,
)
from appliance.estimator.measurement import Candidate, Measurement
from appliance.estimator.model import PalletModel
from appliance.estimator.types import TypeFit, TypeSet
from appliance.geometry import Mount, PalletPose
from appliance.pallet_types import PalletType, epal
from appliance.settings import EstimatorSettings, TargetSettings, TrackingSettings
from drivers.base import Frame, frame_problem

log = logging.getLogger(__name__)

#: a slice must hold this fraction of a whole face's pixels to be searched
MIN_FACE_FRACTION = 0.3
#: fewer measured pixels than this fraction of the frame is no depth at all
MIN_VALID_FRACTION = 0.01
#: a cloud with fewer points cannot support a registration
MIN_CLOUD_POINTS = 200
#: the candidate finished as the target is the one within this of the focus (the tracked target), when given
FOCUS_RADIUS_MM = 300.0
#: a neighbour is registered only while this much of the frame's budget is left (the target's finishing steps,
#: ~5-8 ms here, and the target choice); :meth:`Estimator._neighbour`
NEIGHBOUR_RESERVE_MS = 10.0
#: its name in ``Deadline.cut`` and the reason of a neighbour left unregistered
NEIGHBOUR_STEP = "neighbours"
NOT_REGISTERED = "not_registered"
#: a face probed beside the chosen pallet is searched for (:meth:`Estimator._face_at`) only while this much of the
#: frame's budget is left (its match ~1 ms a type, its registration and finishing ~8 ms: the step may end a few ms
#: past the budget, where without it the frame is target_unclear: with 12 ms 10-14 of 360 rack frames were, with
#: 8 ms 4-6; docs/tuning.md, "The face probe's reserve"); and how far along its plane from the probe the search
#: reaches (mm: the probe steps by 50 mm from the first gap that shows a face)
PROBED_RESERVE_MS = 8.0
PROBED_REACH_MM = 250.0
#: ... and the template match that finds it there: below the whole-frame search's ``front_view.MIN_MATCH`` (0.78),
#: as the probe has seen a face on that plane already; the rack's bitten faces match 0.56-0.76
PROBED_MIN_MATCH = 0.55
PROBED_STEP = "probed face"
#: faces found so, one beside the other, before the target is called unclear (a rack bay of three beside the
#: neighbour found: rack 777 frame 21 found the middle one, the target stood beside it)
PROBED_FACES = 2
#: the tracker's default switch margin (``[tracking] switch_margin_mm``), for an Estimator made without a Pipeline
SWITCH_MARGIN_MM = TrackingSettings().switch_margin_mm


class Estimator:
    """Pallet pose estimation for one or several pallet types and one set of settings (state: their pallet
    models, the level factors and kiss-icp registrations it keeps, and its timings; nothing of a frame).

    ``pallets`` (several types at once, :mod:`~appliance.estimator.types`; the first the default type) replaces
    ``pallet`` (one type); neither: an EPAL."""

    def __init__(self, settings: EstimatorSettings | None = None, pallet: PalletType | None = None,
                 target: TargetSettings | None = None, focus_margin_mm: float = SWITCH_MARGIN_MM,
                 pallets: Sequence[PalletType] | None = None) -> None:
        self.settings = settings or EstimatorSettings()
        #: how much more the rule may prefer another pallet before the tracked target (the focus) is unclear:
        #: the tracker's ``switch_margin_mm`` (the Pipeline passes its setting)
        self.focus_margin_mm = focus_margin_mm
        configured = tuple(pallets) if pallets else (pallet or epal(),)
        depth = slicing.fitted_depth_mm(self.settings, *configured)
        if depth != self.settings.slice_depth_mm:
            widest = max(configured, key=lambda p: p.face_width_mm)
            log.info("estimator: slice depth %.0f -> %.0f mm, so that slices %.0f mm apart overlap by more than "
                     "the %.0f mm face of %r spans at %.0f deg yaw", self.settings.slice_depth_mm, depth,
                     self.settings.slice_step_mm, widest.face_width_mm, widest.name, self.settings.searched_yaw_deg)
            self.settings = dataclasses.replace(self.settings, slice_depth_mm=depth)
        self.target = target or TargetSettings()
        #: everything each pallet type derives (templates, face pattern, wall geometry), built once, and the one
        #: type the search is restricted to, if any (:meth:`restrict`)
        self.types = TypeSet.build(configured)
        #: the level frame's per-mount factor images and kiss-icp's registrations, kept across frames
        self.factors = FactorCache()
        self.registrations = refine.Registrations()
        self.starts = slicing.slice_starts(self.settings)
        #: the clock of each frame's deadline (``frame_budget_ms``; :mod:`~appliance.estimator.deadline`)
        self.clock = CLOCK
        #: stage timings summed over every frame (the benchmarks' table)
        self.timings: dict[str, float] = defaultdict(float)

    @property
    def model(self) -> PalletModel:
        """The default type's model (the first configured, or the one the search is restricted to)."""
        return self.types.default

    @property
    def pallet(self) -> PalletType:
        return self.types.default.pallet

    def restrict(self, name: str | None) -> None:
        """Search for the configured type ``name`` only (the PLC's ``pallet_type``), None: for every configured
        type again; ValueError for a type not configured."""
        self.types = self.types.restricted(name)

    def model_of(self, cand: Candidate) -> PalletModel:
        """The model a candidate was registered with."""
        return cand.model or self.model

    def estimate(self, frame: Frame, mount: Mount | None, focus: PalletPose | None = None,
                 seeds: Sequence[PalletPose] | None = None,
                 record: list[SliceRecord] | None = None, seed_types: Sequence[str | None] | None = None,
                 ) -> Measurement:
        """Figure 3.1 for one frame; never raises for bad input (the result says ``found: false`` and why).

        ``mount`` None: not known (the floor seen in the image levels the frame). ``focus`` (level frame): where
        the caller's target is expected (the accepted candidate within ``FOCUS_RADIUS_MM`` is finished as the
        target, else the target rule chooses). ``seeds`` (level frame: the tracked pallets' predicted poses)
        replace the pocket search: a tracking frame; ``seed_types``: each seed's pallet type (None: the default).
        ``record`` collects the slices' holes (``palletd inspect``).
        """
        ctx = FrameContext(frame, self.timings, record, deadline=Deadline(self.settings.frame_budget_ms, self.clock))
        try:
            problem = frame_problem(frame)
            if problem is not None:
                return ctx.measurement(problem.reason)
            if not self._level(ctx, mount):
                return ctx.measurement("no_depth")
            skipped: list[PalletModel] = []     # types whose front view waits for an unclear answer
            if seeds is None:
                self._slice(ctx)                                  # §3.3.1 segmentation, floor closing (§3.3.4)
                pairs = [p for sl in ctx.slices for p in self._pockets(ctx, sl)]  # §3.3.2-3.3.4
                if all(p.weak for _, p in pairs):     # none found from whole holes: look for whole faces too
                    pairs += self._front_view(ctx, self.types.active, wide=not pairs)
                else:
                    skipped = [m for m in self.types.active if all(pm is not m or p.weak for pm, p in pairs)]
                if not pairs:
                    return ctx.measurement("no_pockets")
                hypotheses = self._rough_poses(ctx, pairs)        # §3.3.5, one per pallet
            else:
                hypotheses = self._seeded(ctx, seeds, seed_types)
                if not hypotheses:
                    return ctx.measurement("not_in_view")
            # The likely target in full, judged once finished; the others short, judged now (:meth:`_pick`).
            likely = self._choose([h.rough for h in hypotheses], focus) if len(hypotheses) > 1 else 0
            full = Budget.FULL if seeds is None else Budget.TRACKING
            # The likely target in full as every type whose pockets it showed (one type: only itself), so that
            # the types' fits are compared at one effort.
            cands = [self._register(ctx, h, full) if k == likely or _other_type_at(h, hypotheses[likely])
                     else self._neighbour(ctx, h) for k, h in enumerate(hypotheses)]   # §3.4.1 crop; §3.4.2 ICP
            m = self._conclude(ctx, cands, focus, tracking=seeds is not None)   # Q = 10·r/ε, the target
            if skipped and not m.accepted:
                m = self._with_skipped(ctx, cands, skipped, [p for _, p in pairs if not p.weak], focus) or m
            # Types the target was not weighed against: the cut pass's, and the types the front view skipped as
            # another type's whole pockets were found (searched for a frame without a target, above, on the solids
            # those pockets do not explain only: challenged all the same, mixed 2718 frame 25)
            checked = [o for o in skipped if o not in ctx.unsearched]
            if m.accepted and (ctx.unsearched or checked):
                return self._challenged(ctx, m, ctx.unsearched, checked)
            return m
        except Exception:  # a bug must cost one frame, not the appliance
            log.exception("estimator: frame %s failed", getattr(frame, "frame_number", "?"))
            ctx.mount = None
            return ctx.measurement("internal_error")

    # detection -----------------------------------------------------------------------------------------------
    def _level(self, ctx: FrameContext, mount: Mount | None) -> bool:
        """The frame in the gravity-aligned level frame (:mod:`~appliance.estimator.level`); False: no depth.
        Without a mount, the floor seen in the image levels it when there is one (the level frame and the
        floor blanking need it; without it the floor fills every slice)."""
        frame = ctx.frame
        ctx.mount = mount if mount is not None else Mount()
        with ctx.stage("Level"):
            depth = sanitize_depth(frame.depth, frame.depth_scale_m)
            valid = np.count_nonzero(frame.depth)     # the uint16 image: half the bytes of the converted one
            if valid < MIN_VALID_FRACTION * depth.size:
                return False
            if mount is None:
                mount = estimate_floor(depth, frame.intrinsics)
                if mount is not None:
                    ctx.mount = mount
            known = mount is not None

            def level(d: np.ndarray) -> LevelView:
                return level_frame(d, frame.intrinsics, ctx.mount, floor_known=known, factors=self.factors)
            ctx.view = ctx.measured = level(depth)
        if self.settings.fill_holes:
            with ctx.stage("Hole filling"):
                filled = fill_small_holes(frame)
                if filled is not frame:
                    # what the search looks in: the depth slices, rectangles and front views (the face probe
                    # beside a choice looks at the measured depth: Estimator._beside)
                    ctx.view = level(sanitize_depth(filled.depth, frame.depth_scale_m))
        return True

    def _slice(self, ctx: FrameContext) -> None:
        """The depth slices holding enough pixels for a face, each with its mask, floor-closed (§3.3.4) where
        the floor is known, despeckled, and its borders followed (:mod:`~appliance.estimator.slicing`,
        :mod:`~appliance.estimator.rectangles`)."""
        view, s = ctx.view, self.settings
        occupied = slicing.occupied_slices(view.z, self.starts, s.slice_depth_mm, self._min_pixels(view))
        with ctx.stage("Rectangle detection"):
            lims = [types.union_limits([pockets.pixel_limits(view, m, s, z0) for m in self.types.active])
                    for z0 in occupied]
            masks, boxes = self._slice_masks(view, occupied, lims)
            for z0, lim, mask, box in zip(occupied, lims, masks, boxes, strict=True):
                box = slicing.grown_box(box, mask.shape)
                slicing.despeckle_in_box(mask, box)
                ctx.slices.append(Slice(z0, lim, mask, box, rectangles.contours(mask, box)))

    def _slice_masks(self, view: LevelView, starts: list[float],
                     lims: list[tuple[float, float, float, float]]) -> tuple[list[np.ndarray], list[slicing.Box]]:
        """The masks of the slices to search, with the floor closing of §3.3.4, and a box around each one's
        pixels (:func:`~appliance.estimator.slicing.slice_boxes`, with the closing's strips).

        Where the floor is known, the legs standing on it are joined *before* the borders are followed: from the
        800 mm side a floor pallet's pockets are open to the (blanked) floor in every slice, so the plain mask
        almost never holds them, and one border pass over the closed mask does the work of two. The joining
        strips run only between leg bottoms on the floor, so pockets already closed (a bottom board, a rack
        beam) keep their shape. All slices are closed at once (they share the frame's contact pixels).
        """
        s = self.settings
        boxes = slicing.slice_boxes(view.z, starts, s.slice_depth_mm)
        masks = slicing.slice_masks(view.z, starts, s.slice_depth_mm, boxes)
        if view.contacts is None:
            return list(masks), boxes
        drops = [round(FLOOR_MARGIN_MM * view.intrinsics.fy / view.step / max(z0 + s.slice_depth_mm / 2, 1.0))
                 for z0 in starts]
        closed = face.close_floor_contacts_slices(masks, view.contacts, [math.ceil(lim[2]) for lim in lims], drops)
        # A closed mask (a copy; the others are views of the stack) may have strips below its box: its own
        # bounding box (~14 µs, for the few slices with strips).
        for k, mask in enumerate(closed):
            if mask.base is not masks:
                x, y, w, h = cv2.boundingRect(mask)
                boxes[k] = (x, y, x + w, y + h)
        return closed, boxes

    def _pockets(self, ctx: FrameContext, sl: Slice) -> list[tuple[PalletModel, pockets.PocketPair]]:
        """Pocket pairs of one slice, each with the type whose pocket geometry it passes: the hole rectangles
        found and measured once, paired per type; for a type that paired none of them, its face closing
        (:meth:`_closed_pockets`), as that type alone would search the slice (a pallet of one type beside
        another's is found in the slice that holds both)."""
        s, view, mask, models = self.settings, ctx.view, sl.mask, self.types.active
        with ctx.stage("Rectangle detection"):
            holes = rectangles.find_rectangles(mask, *sl.limits, holes_only=True, borders=sl.borders)
        if ctx.record is not None:
            ctx.record.append((sl.z0, holes))
        with ctx.stage("Pocket / face best fit"):
            measured = pockets.measure_all(holes, mask, view, ctx.side_points) if len(models) > 1 else None
            paired = [pockets.best_pairs(holes, mask, view, m, s, sl.z0, ctx.side_points, measured) for m in models]
        return [(m, p) for m, pairs in zip(models, paired, strict=True)
                for p in (pairs or self._closed_pockets(ctx, sl, m))]

    def _closed_pockets(self, ctx: FrameContext, sl: Slice, model: PalletModel) -> list[pockets.PocketPair]:
        """Where a slice's holes (§3.3.2-3.3.3: its hole rectangles, best fit by eq. 3.1/3.2) paired for no pair
        of one type, the face closing of §3.3.4 for it: the face's solid rectangle, a line under it, the holes
        again."""
        s, pt, view, mask = self.settings, model.pallet, ctx.view, sl.mask
        with ctx.stage("Pocket / face best fit"):
            f = view.intrinsics.fx / view.step
            far, near = sl.z0 + s.slice_depth_mm, max(sl.z0, 200.0)
            solids = rectangles.find_rectangles(
                mask, pt.face_width_mm * 0.7 * f / far, pt.height_mm * 0.7 * f / far,
                pt.face_width_mm * 1.3 * f / near, pt.height_mm * 1.3 * f / near, solid_fill=0.45,
                borders=sl.borders, solids_only=True)
            found = face.find_face(solids, mask, view, model)
            if found is None:
                return []
            closed = face.close_face_bottom(mask, found, max(1, round(s.floor_closing_px / view.step)))
            holes = rectangles.find_rectangles(closed, *sl.limits, holes_only=True)
            return pockets.best_pairs(holes, closed, view, model, s, sl.z0, ctx.side_points)

    def _front_view(self, ctx: FrameContext, models: Sequence[PalletModel], known: Sequence[pockets.PocketPair] = (),
                    wide: bool = False) -> list[tuple[PalletModel, pockets.PocketPair]]:
        """Whole faces in rectified front views (:mod:`~appliance.estimator.front_view`), for frames where no
        slice held rectangular pockets (yawed faces, floor-cut or blob-bitten holes).

        Every second slice first: consecutive slices overlap by d − s, so two apart still share d − 2s (200 mm
        by default, a yawed face's depth spread), and each slice costs ~1 ms here; the others only when those
        found nothing. Several types: ``models``, the types that paired no whole holes, each slice matched with
        each one's face template in turn, on the solids no pair of another type (``known``) explains
        (:func:`~appliance.estimator.types.explained`); a type is searched until it found a face. What no type
        changes (a slice's solids, their face planes, a plane's rectified class image) is found once for all
        (:class:`~appliance.estimator.front_view.FaceViews`).

        This is the one step of a frame whose cost the image does not bound (every face-sized solid of every
        slice: ~40 ms in an empty aisle), so it runs within the frame's time budget: before each slice (and
        within one, each solid and plane, :func:`~appliance.estimator.front_view.find_pallets`) it stops when
        less than ``front_view.RESERVE_MS`` is left, keeping what it found; the measurement then says
        ``budget_exhausted``. The order is already the cheapest per find: near to far, every second slice
        first; on the simulated and real frames where it finds a face, 123 of 133 first finds come in the
        first three slices searched, a median 2.3 ms into the search (docs/tuning.md, "Frame time budget"),
        while a complete search costs up to ~50 ms. A reordering would also change which of two overlapping
        slices searches a face first (the ``seen`` list), and so frames that finish within the budget.

        Where both halves found no face of a type, every second slice once more with its solids' foot planes
        (:meth:`~appliance.estimator.front_view.FaceViews.foot_planes`: a pallet under a load that holds most
        of its solid); last, because only a frame that found nothing pays for it (the empty aisle ~+5 ms
        median without a budget, docs/tuning.md), and every second slice suffices (the overlap above). ``wide``
        (no slice held even a hole's core): where that found nothing either, of any type, every second slice once
        more with its solids' planes turned beyond the yaw the search is sized for (``search_yaw_deg``) up to
        ``max_yaw_deg`` (:meth:`~appliance.estimator.front_view.FaceViews.wide_planes`): a pallet a person set down
        turned further than the slices and pocket gates allow is found, not missed, and the gate judges it. A solid
        whose own plane the refinement already turned beyond the fan has its turned planes matched in the own pass,
        right after its own (:func:`~appliance.estimator.front_view.turned_beyond`), where a budget still holds. These
        last passes (``wide``, nothing found) score a face cut by the image's edge over its part in view
        (:func:`~appliance.estimator.front_view.in_view_scores`): first the own and foot planes whose view the edge
        cuts, matched once more (``"cut"``), then the turned planes. Only there, so that a rescored placement
        competes with no evidence the frame has (rescored in every pass, a placement a pocket pitch beside the real
        ToF frame 46's face, 8 % of it beyond the edge, outranked the slices' weak pair there as teach-pallet's
        taught type, and its registration diverged)."""
        pairs: list[tuple[PalletModel, pockets.PocketPair]] = []
        deadline = ctx.deadline
        with ctx.stage("Front view match"):
            views = front_view.FaceViews(models, ctx.front_planes)     # planes and class images, once for all
            todo = list(models)
            # what each kind of pass searched already, per type (find_pallets' ``seen``)
            searched: dict[str, dict[str, list]] = {kind: {m.pallet.name: [] for m in models}
                                                    for kind in ("own", "foot", "cut", "wide")}
            passes = ((ctx.slices[::2], "own"), (ctx.slices[1::2], "own"), (ctx.slices[::2], "foot"),
                      (ctx.slices[::2], "cut"), (ctx.slices[::2], "wide"))
            for half, planes in passes:
                if planes in ("cut", "wide") and (pairs or not wide):
                    break
                for sl in half:
                    if deadline.expired(front_view.RESERVE_MS):
                        deadline.cut_short(front_view.STEP)
                        break
                    for m in todo:
                        boxes = views.face_boxes(sl.borders, ctx.view, sl.z0, m, self.settings)
                        if known:
                            boxes = [b for b in boxes if not types.explained(b, known)]
                        # a frame whose last passes may search turned planes and no face of the type yet: a solid found
                        # turned beyond the fan in the own pass has them searched at once (find_pallets' turned_seen)
                        turned = searched["wide"][m.pallet.name] \
                            if wide and planes == "own" and all(pm is not m for pm, _ in pairs) else None
                        pairs += [(m, p) for p in front_view.find_pallets(
                            ctx.view, sl.mask, sl.z0, m, self.settings, boxes,
                            searched[planes][m.pallet.name], deadline, views, planes, turned)]
                if deadline.cut:
                    # every type this pass was searching, found or not: a find ends a type's search only once
                    # the pass is complete (mixed 777 frame 1: an EUR 6's ghost across a gap, its real face unseen)
                    ctx.unsearched += [m for m in todo if m not in ctx.unsearched]
                    break
                todo = [m for m in todo if all(pm is not m for pm, _ in pairs)]
                if not todo:
                    break
        return pairs

    def _rough_poses(self, ctx: FrameContext, pairs: list[tuple[PalletModel, pockets.PocketPair]],
                     ) -> list[Hypothesis]:
        """A rough pose from each pair's points A-E (§3.3.5), pairs of one pallet and type merged (the best
        scored kept, at most ``max_candidates`` a type; several types: best scored first), and the box each
        one's cloud is cropped from."""
        with ctx.stage("Rough pose estimation"):
            found = [(m, p, rough_pose.rough_pose(p)) for m, p in pairs]
            kept = []
            for model in self.types.active:
                mine = [(p, rough) for m, p, rough in found if m is model]
                merged = select.merge(mine, lambda f: f[1], lambda f: f[0].score)[: self.settings.max_candidates]
                kept += [(model, p, rough) for p, rough in merged]
            if len(self.types.active) > 1:
                kept.sort(key=lambda f: f[1].score)
        with ctx.stage("Cropping"):
            return [Hypothesis(p, rough, crop.roi(p, ctx.view, self.settings), m) for m, p, rough in kept]

    def _seeded(self, ctx: FrameContext, seeds: Sequence[PalletPose],
                seed_types: Sequence[str | None] | None = None) -> list[Hypothesis]:
        """A tracking frame's hypotheses: each tracked pallet where the tracker predicts it, if it is in view.
        Where the prediction is good to a few mm (p95 ~2 mm on approaches), the slices, rectangles and pockets
        would only say again where the pallet is; the quality gate still judges every pose from the frame's
        own depth. Each is registered as its track's type (``seed_types``)."""
        models = [self.types.named(t) for t in (seed_types if seed_types is not None else [None] * len(seeds))]
        boxes = [crop.seed_roi(ctx.view, p, m, self.settings) for p, m in zip(seeds, models, strict=True)]
        return [Hypothesis(None, p, b, m) for p, b, m in zip(seeds, boxes, models, strict=True) if b is not None]

    def _with_skipped(self, ctx: FrameContext, cands: list[Candidate], skipped: list[PalletModel],
                      known: list[pockets.PocketPair], focus: PalletPose | None) -> Measurement | None:
        """Several types: a frame whose answer is not a target, searched again for the types the front view
        skipped (other types' whole pockets were found, so it did not run), on the solids those pockets do not
        explain; the new pallets registered short and the target concluded again over all (None: nothing new).

        The front view is the costliest search (:meth:`_front_view`); run for every type that paired no whole
        holes it doubles a frame with three types (docs/tuning.md, "Several pallet types"), while a pallet only
        it finds matters where the answer is unclear: one beside the target that the face probe sees
        (``target_unclear``), or the target itself among others."""
        extra = self._front_view(ctx, skipped, known)
        if not extra:
            return None
        more = [self._neighbour(ctx, h) for h in self._rough_poses(ctx, extra)]
        return self._conclude(ctx, [*cands, *more], focus, tracking=False)

    def _challenged(self, ctx: FrameContext, m: Measurement, unsearched: Sequence[PalletModel],
                    skipped: Sequence[PalletModel] = ()) -> Measurement:
        """An accepted target matched, on its own face plane, against the types it was not weighed against: a
        rival face matching better than the target's own type does at the target, with a face in the target's
        (:func:`types.faces_collide`; the target's own type at its place is the target), challenges it.

        ``unsearched``: the types the front view's pass was searching when the frame budget cut it. Without the
        budget the search would have found that face, registered it and judged the two (:meth:`_collides`, the
        type fits); cut, the first face found stood unchallenged (mixed 4242 frame 53: a CP1's template fitted
        485 mm aside on a CP3's face, the CP3 never searched): the target is ``target_unclear``. ``skipped``: the
        types the front view skipped as other types' whole pockets were found (mixed 602 frame 20: a CP1 face
        fitted 453 mm beside the EPAL-long ahead, which no pocket pair showed): the winning rival is registered and
        judged, and the target is unclear where it collides with it as with any accepted pallet
        (:meth:`_collides`) — on the template alone, ghosts across the gaps between neighbours out-match right
        targets (docs/tuning.md). One rectified view, ~1 ms a type, where the whole search costs up to 50; the
        registration only where a skipped type wins and the budget has ``PROBED_RESERVE_MS`` left."""
        rivals = [*unsearched, *skipped]
        target = m.target
        model = self.model_of(target)
        pose = target.pose
        yaw, along, off = front_view.plane_of(pose)
        c, sn = math.cos(yaw), math.sin(yaw)
        # every face that can collide with the target's lies in the view: up to a whole rival face either side
        own_w, reach = model.pallet.face_width_mm, max(o.pallet.face_width_mm for o in rivals)
        height = max(o.pallet.height_mm for o in (model, *rivals))
        a0, b0 = along - own_w / 2.0 - reach, pose.y_mm - 1.5 * height
        nx = math.ceil((own_w + 2.0 * reach) / front_view.GRID_MM)
        ny = math.ceil(3.0 * height / front_view.GRID_MM)
        with ctx.stage("Front view match"):
            img = front_view.rectified(ctx.view, yaw, off, a0, b0, nx, ny)

            def matches(o: PalletModel, min_match: float) -> list[tuple[float, PalletPose, tuple]]:
                # each peak's reference point on the plane, back in the level frame, and the peak
                return [(q, PalletPose(c * a + sn * off, b, c * off - sn * a, pose.yaw_deg), (q, a, b))
                        for q, a, b in front_view.face_peaks(img, o, a0, b0, min_match)]

            own = max((q for q, p, _ in matches(model, 0.0) if select.same_pallet(p, pose)), default=0.0)
            for o in rivals:
                for q, p, peak in matches(o, front_view.MIN_MATCH):
                    # (the target's own type at its place is the target)
                    hit = not (o is model and select.same_pallet(p, pose)) and types.faces_collide(
                        pose, own_w, p, o.pallet.face_width_mm)
                    if not hit or q <= own:
                        continue
                    log.debug("frame %s: %s target (match %.3f) challenged: %s matches %.3f at x %.0f z %.0f",
                              getattr(ctx.frame, "frame_number", "?"), model.pallet.name, own, o.pallet.name, q,
                              p.x_mm, p.z_mm)
                    if o in unsearched:
                        return ctx.measurement("target_unclear", None, list(m.candidates), found=True)
                    other = self._rival_at(ctx, o, peak, (yaw, off, a0, b0), img)
                    if other is not None and self._collides(target, [other]):
                        return ctx.measurement("target_unclear", None, [*m.candidates, other], found=True)
        return m

    def _rival_at(self, ctx: FrameContext, model: PalletModel, peak: tuple[float, float, float],
                  plane: tuple[float, float, float, float], img: np.ndarray) -> Candidate | None:
        """A face peak of ``model`` (:func:`front_view.face_peaks`) in a challenge's rectified view of ``plane``
        (yaw rad, offset, its first cell's a0, b0), registered and judged as a neighbour (None where no time is
        left: the target then stands, as before the challenge)."""
        if ctx.deadline.expired(PROBED_RESERVE_MS):
            return None
        yaw, off, a0, b0 = plane
        pair = front_view.peak_pair(ctx.view, img, yaw, off, a0, b0, model, off - self.settings.slice_depth_mm / 2.0,
                                    peak)
        hyps = self._rough_poses(ctx, [(model, pair)])
        return self._gated(ctx, self._register(ctx, hyps[0], Budget.NEIGHBOUR)) if hyps else None

    # registration --------------------------------------------------------------------------------------------
    def _neighbour(self, ctx: FrameContext, hyp: Hypothesis) -> Candidate:
        """A candidate that is not the likely target, registered short and judged, within the frame's budget.

        Once the frame has less than ``NEIGHBOUR_RESERVE_MS`` left (what the target's finishing steps and the
        target choice still cost), the remaining neighbours are not registered: each is reported at its rough
        pose, reason ``NOT_REGISTERED``, and the measurement says ``budget_exhausted``. The likely target is the
        rule's choice by the rough poses, so a neighbour left out changes the answer only where the target
        fails its gate; in a rack bay of five pallets the neighbours are what pushed frames past 33 ms."""
        if ctx.deadline.expired(NEIGHBOUR_RESERVE_MS):
            ctx.deadline.cut_short(NEIGHBOUR_STEP)
            return Candidate(hyp.pair, hyp.rough, hyp.rough, quality.NO_FIT, NOT_REGISTERED, hyp.roi,
                             budget=Budget.NEIGHBOUR, judged=True, model=hyp.model or self.model)
        return self._gated(ctx, self._register(ctx, hyp, Budget.NEIGHBOUR))

    def _register(self, ctx: FrameContext, hyp: Hypothesis, budget: Budget) -> Candidate:
        """Crop, face-plane fit, kiss-icp, face-plane fit, floor prior — a pose good to a few mm, enough to
        track a neighbour and to choose the target; not yet judged (it counts as accepted until
        :meth:`_gated`)."""
        s, view, rough, model = self.settings, ctx.measured, hyp.rough, hyp.model or self.model
        with ctx.stage("PCD conversion"):
            cloud = crop.crop_cloud(view, hyp.roi, rough, model)
        if len(cloud) < MIN_CLOUD_POINTS:
            return Candidate(hyp.pair, rough, rough, quality.NO_FIT, "sparse_cloud", hyp.roi,
                             budget=budget, judged=True, model=model)
        pixel_mm = rough.z_mm / view.intrinsics.fx
        start = rough
        if hyp.from_pockets:
            # A rough pose from pockets is ~30 mm and a few degrees off: the face plane puts kiss-icp within a
            # voxel (a predicted pose is a few mm off already).
            with ctx.stage("Face plane fit"):
                start, _, _ = face_plane.fit_face_plane(
                    model, rough, face_plane.face_cloud(view, rough, model, budget.face_points), pixel_mm)
        with ctx.stage("ICP"):
            fine, coarse = model.icp_template, model.icp_coarse
            pose = refine.refine_coarse_to_fine(fine.points[quality.facing_mask(fine, start)],
                                                coarse.points[quality.facing_mask(coarse, start)], cloud, start,
                                                s.icp_voxel_mm, budget.icp_iterations(s.icp_max_iterations),
                                                self.registrations)
        with ctx.stage("Face plane fit"):
            pose, n_face, sigma = face_plane.fit_face_plane(
                model, pose, face_plane.face_cloud(view, pose, model, budget.face_points), pixel_mm)
        with ctx.stage("Face alignment"):
            snapped = face_align.floor_prior(view, pose, model, s.floor_snap_mm)
        return Candidate(hyp.pair, rough, snapped, quality.NO_FIT, None, hyp.roi, n_face,
                         sigma, pose, budget, model=model)

    def _gated(self, ctx: FrameContext, cand: Candidate) -> Candidate:
        """The quality gate (the sensor-aware r, ε, Q = 10·r/ε and the pose gates); a candidate registered from a
        tracked pose must also show its pockets, which nothing else has seen."""
        model = self.model_of(cand)
        with ctx.stage("Quality"):
            points, normals = quality.visible_surface(model.template, cand.pose)
            q = quality.measure_quality(points, ctx.measured, self.settings.inlier_distance_mm, normals)
            reason = quality.gate(cand.pose, cand.rough, q, ctx.measured, model, self.settings)
            # A pose no pocket search produced must show its pockets; so must every pose of a type whose face
            # pattern a wall or the face shifted by a pocket pitch matches (front_view.blind: what was found of it
            # is no evidence of where its pockets are).
            if reason is None and (cand.pair is None or model.pockets_must_show):
                # A pocket-search candidate of such a type is judged on the face samples that have depth: its
                # thin boards drop out on a D4xx, and no data is no evidence of a missing part.
                reason = pocket_check.check(ctx.measured, cand.pose, model, cand.face_sigma_mm,
                                            measured_only=cand.pair is not None)
                if reason == "pockets_missing" and cand.pair is not None:
                    # Found by its face alone, a face that proves nothing, and no pockets where it says: no pallet
                    # is there (not a partly found one that would hold up the target: a GMA's stringer ends one
                    # pocket pitch beside the pallet).
                    reason = "no_pockets"
        return dataclasses.replace(cand, quality=q, reason=reason, judged=True)

    def _finish(self, ctx: FrameContext, cand: Candidate) -> Candidate:
        """The target only: face alignment (height, lateral position from the face's edges) and the side-face
        yaw, then the quality gate again, and a face plane resting on one side of the face rejected. They cost
        ~3 ms a candidate and matter only where the forks go."""
        s, pose, model = self.settings, cand.face_pose or cand.pose, self.model_of(cand)
        with ctx.stage("Face alignment"):
            if s.face_alignment:
                # A stereo matcher's correlation window both smooths the depth noise and fattens the face into
                # the pockets: where the face's noise is smooth, the height comes from the off-face pixels alone.
                view = ctx.measured
                smooth = side_face.smoothness(face_plane.smooth_noise_share(
                    model, pose, face_plane.face_cloud(view, pose, model), pose.z_mm / view.intrinsics.fx,
                    cand.face_sigma_mm, view.intrinsics.width))
                pose, _ = face_align.align(view, pose, model, cand.face_sigma_mm,
                                           smooth >= face_align.FATTENED_FROM)
            pose = face_align.floor_prior(ctx.measured, pose, model, s.floor_snap_mm)
        yaw_sigma = math.nan
        with ctx.stage("Side face yaw"):
            if s.side_face_yaw:
                pose, yaw_sigma = side_face.combine(ctx.measured, pose, model, cand.face_points, cand.face_sigma_mm)
        judged = self._gated(ctx, dataclasses.replace(cand, pose=pose, yaw_sigma_deg=yaw_sigma))
        if judged.accepted:
            # A face plane on one side of the face only (face_plane.one_sided) is no pose to put the forks by.
            with ctx.stage("Face plane fit"):
                view = ctx.measured
                if face_plane.one_sided(view, model, pose, face_plane.face_cloud(view, pose, model),
                                        pose.z_mm / view.intrinsics.fx, cand.face_sigma_mm):
                    judged = dataclasses.replace(judged, reason="one_sided_face")
        return judged

    # the target ----------------------------------------------------------------------------------------------
    def _conclude(self, ctx: FrameContext, cands: list[Candidate], focus: PalletPose | None,
                  tracking: bool) -> Measurement:
        """Duplicates merged, the target chosen and finished, the measurement made. In a tracking frame the
        target is the tracked one or none (``target_lost``: the caller searches again).

        The upper pallets of a stack are never chosen (:func:`~appliance.estimator.select.stacked`), and a
        target the rule chose is not reported while a partly found pallet is preferred to it or holds it up
        (:func:`~appliance.estimator.select.unclear`), or stands in another accepted pallet that fits nearly as
        well (:meth:`_collides`): ``target_unclear``, found but not accepted, every candidate still reported."""
        # The unjudged likely target is judged before a merge weighs it against a duplicate.
        several = len(self.types.active) > 1
        cands = [self._gated(ctx, c) if not c.judged and (
            _has_duplicate(c, cands) or (several and self._overlaps(c, cands))) else c for c in cands]
        judged = cands          # before the merge: every type's fit of each place (several types configured)
        cands = select.merge(cands, lambda c: c.pose, lambda c: (not c.accepted, -c.quality.q))
        if several:             # two types' faces across one another are one pallet too
            cands = types.merge_faces(cands, lambda c: c.pose, lambda c: self.model_of(c).pallet.face_width_mm,
                                      lambda c: (not c.accepted, -c.quality.q))
        only_focus = tracking and focus is not None
        target = unfinished = None
        while target is None and (k := self._pick(ctx, cands, focus, only_focus)) is not None:
            if self._beside(ctx, cands[k], cands, self._margin(cands[k].pose, focus)) is not None:
                # A face the rule prefers (or ties with) stands beside the choice: the probe below decides first
                # (the pallet there, or none), so the choice is not finished before it (~5 ms, what kept rack
                # frames' probes out of the frame budget); it is judged as registered, as a neighbour is, and
                # finished only if it is still the target after the probe.
                cands[k] = cands[k] if cands[k].judged else self._gated(ctx, cands[k])
                if cands[k].accepted:
                    target = unfinished = cands[k]
                    continue
            cands[k] = self._finish(ctx, cands[k])
            target = cands[k] if cands[k].accepted else None
        # Accepted first, each part best first (the order of the merge, which ran before the target was judged).
        cands = sorted((c if c.judged else self._gated(ctx, c) for c in cands),
                       key=lambda c: (not c.accepted, -c.quality.q))
        # A pallet the frame budget left unregistered may be one the rule prefers: it holds the target up as a
        # partly found one does (mixed 501 frame 39: the CP1 ahead left so, a neighbour 1.1 m aside reported).
        partly = [c for c in cands if select.partly_found(c.reason) or c.reason == NOT_REGISTERED]
        accepted = [c for c in cands if c.accepted]
        margin = self._margin(target.pose, focus) if target is not None else -self.settings.tie_mm
        if target is not None and partly and select.unclear(
                target.pose, [c.rough for c in partly], self.target, self.pallet,
                [c.pose for c in accepted if c is not target], margin):
            return ctx.measurement("target_unclear", max(partly, key=lambda c: c.quality.q), cands, found=True)
        if target is not None:
            # A face beside the target that the rule prefers and no candidate holds: the pallet there, when its face
            # alone finds it (then again from it, up to PROBED_FACES times), else the target is unclear.
            for _ in range(PROBED_FACES + 1):
                beside = self._beside(ctx, target, cands, margin)
                if beside is None:
                    break
                probed = self._face_at(ctx, beside, cands, self.model_of(target))
                if probed is None:
                    return ctx.measurement("target_unclear", None, cands, found=True)
                # the probe looks where the rule prefers a pallet or ties with it: the probed one is the target
                # where the rule prefers it (a tie of the two is unclear, below), the chosen one stays otherwise
                keys = target_rule.preference([(p.z_mm, -p.x_mm) for p in (target.pose, probed.pose)], self.target)
                if keys is None or keys[1] < keys[0]:
                    target = probed
                cands, margin = [probed, *cands], -self.settings.tie_mm
            else:
                return ctx.measurement("target_unclear", None, cands, found=True)
            if target is unfinished:
                # the probed pallet beside it is not preferred to it: the choice stays, finished now
                finished = self._finish(ctx, target)
                cands = [finished if c is target else c for c in cands]
                if not finished.accepted:
                    return ctx.measurement(finished.reason or "no_target", finished, cands, found=True)
                target = finished
            # the upper pallet of a stack whose bottom pallet no slice found is not the target either, nor one the
            # rule prefers to another by less than the tie margin (the tracked target keeps its place), nor one
            # standing in another accepted pallet that fits nearly as well
            with ctx.stage("Target choice"):
                if self._collides(target, cands):
                    return ctx.measurement("target_unclear", None, cands, found=True)
                if select.pallet_under(ctx.view, target.pose, self.model_of(target).pallet) or (
                        not _near_focus(target.pose, focus) and select.tied(
                            target.pose, [c.pose for c in cands if c.accepted and c is not target], self.target,
                            self.model_of(target).pallet, self.settings.tie_mm)):
                    return ctx.measurement("target_unclear", None, cands, found=True)
        if target is None:
            best = max(cands, key=lambda c: c.quality.q)
            if accepted and partly and not only_focus:
                # accepted pallets, none of them a pick target, and one partly found (the stack's bottom, say)
                return ctx.measurement("target_unclear", max(partly, key=lambda c: c.quality.q), cands, found=True)
            # Only neighbours accepted: in a tracking frame the tracked target is lost (the caller searches again).
            lost = "target_lost" if only_focus else "no_target"
            reason = best.reason if not accepted else lost
            return ctx.measurement(reason or "no_target", best, cands,
                                   found=not tracking or bool(accepted))
        fits, by_shape = _type_fits(target, judged), False
        if several and types.close_fit(fits):
            with ctx.stage("Type by shape"):
                shaped = self._type_by_shape(ctx, target, fits)
            if shaped is not None:
                cands = [shaped[0] if c is target else c for c in cands]
                target, fits, by_shape = *shaped, True
        return ctx.measurement("ok", target, cands, found=True, accepted=True, type_fits=fits,
                               type_by_shape=by_shape)

    def _type_by_shape(self, ctx: FrameContext, target: Candidate,
                       fits: tuple[TypeFit, ...]) -> tuple[Candidate, tuple[TypeFit, ...]] | None:
        """Of the two types that fit the target's face alike, the one whose length the camera sees
        (:mod:`~appliance.estimator.pallet_shape`): the target as that type (its pose kept: the faces are
        alike) and the fits with it first; None where the camera cannot tell."""
        models = {m.pallet.name: m for m in self.types.active}
        pair = [models.get(fit.name) for fit in fits[:2]]
        if None in pair:
            return None
        # the target's own shape at its finished pose, at both lengths: the other type's registered pose is a
        # step less aligned, which biased the vote towards the target's own type (docs/tuning.md)
        won = pallet_shape.decide(ctx.measured, target.pose, self.model_of(target).pallet,
                                  (pair[0].pallet.length_mm, pair[1].pallet.length_mm))
        if won is None:
            return None
        model = pair[won]
        ordered = (fits[won], *(f for f in fits if f is not fits[won]))
        return (target if model.pallet.name == target.pallet_type
                else dataclasses.replace(target, model=model)), ordered

    def _margin(self, pose: PalletPose, focus: PalletPose | None) -> float:
        """How much more the rule must prefer another pallet before ``pose`` is not the target: the tracked target
        (at the focus) keeps its place within the tracker's switch margin, no further; any other gives way to a
        pallet the rule prefers or ties with it (``-tie_mm``)."""
        return self.focus_margin_mm if _near_focus(pose, focus) else -self.settings.tie_mm

    def _beside(self, ctx: FrameContext, target: Candidate, cands: Sequence[Candidate],
                margin_mm: float) -> PalletPose | None:
        """The face the probe sees beside ``target`` where the rule prefers a pallet by more than ``margin_mm``
        that no candidate holds (:func:`~appliance.estimator.select.face_beside`), or None. It looks at the depth
        as measured: a dark target's holes, filled for the search from the farthest depth around them, hid its
        face, and its lit neighbour was reported instead (docs/tuning.md)."""
        with ctx.stage("Target choice"):
            return select.face_beside(ctx.measured, target.pose, self.model_of(target).pallet, self.target,
                                      [p for c in cands for p in (c.pose, c.rough)], margin_mm)

    def _face_at(self, ctx: FrameContext, probe: PalletPose, cands: list[Candidate],
                 model: PalletModel) -> Candidate | None:
        """The pallet at a face probed beside the chosen one (:func:`~appliance.estimator.select.face_beside`),
        registered and finished as the target, or None (nothing found there, not accepted, or no time left).

        The probe says a face stands there, one the rule prefers, whose pockets no slice held (on a rack beam the
        D4xx bites them into holes no rectangle fits); the slices' whole-face search did not run, as the
        neighbour's pockets were found. The front view of the probed plane alone (``PROBED_REACH_MM`` either
        side of the probe along it) costs ~1 ms a type where the whole search costs up to 50. Every configured
        type is matched there, ``model``'s (the chosen pallet's) first; the best match is registered as its type."""
        if ctx.deadline.expired(PROBED_RESERVE_MS):
            ctx.deadline.cut_short(PROBED_STEP)
            return None
        s = self.settings
        yaw, along, off = front_view.plane_of(probe)
        found: list[tuple[float, PalletModel, pockets.PocketPair]] = []
        with ctx.stage("Front view match"):
            for m in (model, *(o for o in self.types.active if o is not model)):
                pallet = m.pallet
                a0 = along - pallet.face_width_mm / 2.0 - PROBED_REACH_MM
                b0 = probe.y_mm - 1.5 * pallet.height_mm
                nx = math.ceil((pallet.face_width_mm + 2.0 * PROBED_REACH_MM) / front_view.GRID_MM)
                ny = math.ceil(3.0 * pallet.height_mm / front_view.GRID_MM)
                # another type than the chosen pallet's is one the probe (the chosen one's face) did not see:
                # it must match as well as in the whole-frame search
                pairs = front_view.match_plane(ctx.view, yaw, off, a0, b0, nx, ny, m, off - s.slice_depth_mm / 2.0,
                                               PROBED_MIN_MATCH if m is model else front_view.MIN_MATCH)
                found += [(pairs[0].score, m, pairs[0])] if pairs else []
        if not found:
            return None
        _, model, pair = min(found, key=lambda f: f[0])
        hyps = self._rough_poses(ctx, [(model, pair)])
        if not hyps:
            return None
        hyp = hyps[0]
        if any(select.same_pallet(hyp.rough, c.pose) for c in cands):
            return None
        cand = self._finish(ctx, self._gated(ctx, self._register(ctx, hyp, Budget.FULL)))
        # ICP may slide a poor match onto a pallet already found: that is no new pallet
        if not cand.accepted or any(select.same_pallet(cand.pose, c.pose) for c in cands):
            return None
        return cand

    def _pick(self, ctx: FrameContext, cands: list[Candidate], focus: PalletPose | None,
              only_focus: bool) -> int | None:
        """The index of the candidate to finish as the target (None: no accepted one is chosen), registered in
        full. The likely target is judged only after its finishing steps when it is chosen (one quality gate
        less a frame); a choice of another waits until it has been judged, as the rule may count it. ``cands``
        is updated in place with what was judged or registered again. A partly found candidate holds up an
        accepted one standing on it (the upper pallet of a stack is not chosen)."""
        while True:
            accepted = [k for k, c in enumerate(cands) if c.accepted]
            partly = [c.rough for c in cands if select.partly_found(c.reason)]
            idx = self._choose([cands[k].pose for k in accepted], focus, only_focus, partly)
            if idx is None:
                return None
            k = accepted[idx]
            if cands[k].judged and not all(cands[j].judged for j in accepted):
                cands[:] = [c if c.judged else self._gated(ctx, c) for c in cands]
            elif cands[k].budget is Budget.NEIGHBOUR:
                c = cands[k]
                cands[k] = self._gated(ctx, self._register(ctx, Hypothesis(c.pair, c.rough, c.roi, c.model),
                                                           Budget.FULL))
                if cands[k].accepted:
                    return k
            else:
                return k

    def _choose(self, poses: list[PalletPose], focus: PalletPose | None, only_focus: bool = False,
                supports: Sequence[PalletPose] = ()) -> int | None:
        """Of the poses not standing on another (of ``poses`` or ``supports``: the upper pallets of a stack are
        never the target), the one at the focus when one is there (within ``FOCUS_RADIUS_MM`` horizontally, one
        pallet's height: :func:`_near_focus`), else the target rule's choice (``only_focus``: else none)."""
        free = [k for k, up in enumerate(select.stacked(poses, self.pallet, supports)) if not up]
        if focus is not None and free:
            dist = [math.hypot(poses[k].x_mm - focus.x_mm, poses[k].z_mm - focus.z_mm)
                    if _near_focus(poses[k], focus) else math.inf for k in free]
            j = int(np.argmin(dist))
            if math.isfinite(dist[j]):
                return free[j]
        if only_focus:
            return None
        k = select.choose([poses[k] for k in free], self.target)
        return None if k is None else free[k]

    def _collides(self, target: Candidate, cands: list[Candidate]) -> bool:
        """Whether the target's face stands in another accepted pallet's (:func:`types.faces_collide`) that fits
        nearly as well: one of the two is not where it was found, and it may be the target (a type's face fitted
        across a larger pallet's pocket and the gap beside it, its neighbour found right: mixed 4242 frames 32
        and 40, 427-457 mm off). Where the target fits more than ``types.COLLIDE_Q_RATIO`` times better the
        other is the ghost, and the target stands."""
        width = self.model_of(target).pallet.face_width_mm
        return any(c.accepted and c is not target
                   and c.quality.sensor_q * types.COLLIDE_Q_RATIO > target.quality.sensor_q
                   and types.faces_collide(target.pose, width, c.pose, self.model_of(c).pallet.face_width_mm)
                   for c in cands)

    def _overlaps(self, cand: Candidate, cands: list[Candidate]) -> bool:
        """Whether another candidate's face overlaps this one's (several types: :func:`types.faces_overlap`)."""
        width = self.model_of(cand).pallet.face_width_mm
        return any(o is not cand and types.faces_overlap(o.pose, self.model_of(o).pallet.face_width_mm, cand.pose,
                                                         width) for o in cands)

    def _min_pixels(self, view: LevelView) -> float:
        f = view.intrinsics.fx / view.step
        # Several types: the smallest face (a slice too sparse for it is too sparse for every one).
        return min(MIN_FACE_FRACTION * (m.pallet.face_width_mm * f / 1000.0) * (m.pallet.height_mm * f / 1000.0)
                   for m in self.types.active)


def _near_focus(pose: PalletPose, focus: PalletPose | None) -> bool:
    """Whether a pose is the focus's pallet: within ``FOCUS_RADIUS_MM`` of it horizontally and
    ``select.MERGE_HEIGHT_MM`` in height (not the pallet above or below it in a stack)."""
    return (focus is not None and math.hypot(pose.x_mm - focus.x_mm, pose.z_mm - focus.z_mm) <= FOCUS_RADIUS_MM
            and abs(pose.y_mm - focus.y_mm) < select.MERGE_HEIGHT_MM)


def _other_type_at(hyp: Hypothesis, likely: Hypothesis) -> bool:
    """Whether a hypothesis is the likely target's pallet as another type (registered in full beside it, never
    left unregistered by the frame budget): at its place, or its face across the likely target's
    (:func:`~appliance.estimator.types.faces_overlap`)."""
    if hyp.model is likely.model or hyp.model is None or likely.model is None:
        return False
    return select.same_pallet(hyp.rough, likely.rough) or types.faces_overlap(
        likely.rough, likely.model.pallet.face_width_mm, hyp.rough, hyp.model.pallet.face_width_mm)


def _type_fits(target: Candidate, judged: Sequence[Candidate]) -> tuple[TypeFit, ...]:
    """How each type fits the target's place, best first: the accepted candidates judged there before the merge
    (one a type, as registered: comparable efforts), the target's own type at its final Q where it was not
    judged before (no other type there)."""
    fits = [TypeFit(c.pallet_type or "", c.quality.q, c.quality.fitness) for c in judged
            if c.judged and c.accepted and select.same_pallet(c.pose, target.pose)]
    if not any(f.name == target.pallet_type for f in fits):
        fits.append(TypeFit(target.pallet_type or "", target.quality.q, target.quality.fitness))
    return types.type_fits(fits)


def _has_duplicate(cand: Candidate, cands: list[Candidate]) -> bool:
    """Whether another candidate lies within ``select.MERGE_MM`` of it (the merge keeps the better judged one)."""
    return any(o is not cand and select.same_pallet(o.pose, cand.pose) for o in cands)
