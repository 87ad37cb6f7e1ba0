"""``make accuracy``: the estimator's accuracy targets on simulator scenarios, measured as a closing note reports them.

    python -m benchmarks.accuracy [--seeds 4242 777] [--frames 60] [--jobs N] [--json FILE] [--short]
                                  [--group standard|warehouse|catalogue|putaway] [--scenarios NAME ...]
    python -m benchmarks.accuracy --render docs/accuracy.md --from FILE

For every scenario and seed a recording is simulated exactly as ``palletd sim
--scenario S --frames N --seed K --out DIR`` writes it, replayed through the
appliance's own pipeline (``palletd replay``) and scored as ``palletd evaluate``
scores it, so the table says what those commands say, one recording at a time.
The seeds must be ones the code was not tuned on (tuning uses 100-199); the
still scenario runs five times as many frames (a pallet seen for ten seconds).
A table on stdout, every metric in ``--json``; ``docs/accuracy.md`` is rendered
from that JSON, never typed in.

Three groups of rows, each against its own targets: the standard scenarios
(pallets as built), the warehouse scenarios of issue 16 (damaged, dark,
wrapped, on a beam, tilted, stacked, close, partly in view), whose targets are
looser on found/accepted and on yaw beyond 2.5 m but count the wrong pallet
accepted as target as a false accept too, and the catalogue of issue 19: every
built-in pallet type alone (``type-NAME``), against the standard targets, with
that type configured first and the ``mixed`` scenario's types after it (several
types at once, so that the type reported can be wrong: the type-right column;
``--alone``: that type only, as before several types could be configured), and
``mixed`` (several types side by side and on a rack) with all its types.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from appliance import settings

REPO = Path(__file__).resolve().parents[1]
#: the scenarios with the pallet type they show (``palletd evaluate --pallet-type``)
SCENARIOS = (("floor", None), ("loaded", None), ("rack", None), ("pair", None), ("long", "epal-long"),
             ("turned", None), ("approach", None), ("rack-approach", None), ("still", None), ("empty", None))
#: the still scenario's frames per the others' (a pallet watched for a while, not a fresh scene per frame)
STILL_FACTOR = 5
DEFAULT_SEEDS = (4242, 777)
#: the estimator issue's targets, over frames with a pallet (false accept: > 50 mm or > 3°, as evaluate counts)
TARGETS = {"found_rate": 0.99, "accepted_rate": 0.97, "position_p95_mm": 10.0, "yaw_p95_deg": 0.5}
TARGETS_LINE = ("Targets: found ≥ 99 %, accepted ≥ 97 % of frames with a pallet; position error p95 ≤ 10 mm, "
                "yaw error p95 ≤ 0.5°; zero false accepts (> 50 mm or > 3°); zero accepts on empty scenes.")
#: issue 16's pallets as they are in a warehouse (every one shows an EPAL from its 800 mm side)
WAREHOUSE_SCENARIOS = tuple((s, None) for s in settings.WAREHOUSE_SCENARIOS)
#: issue 16's targets for them (meant with the realistic D4xx sensor model): the wrong pallet accepted as target
#: is a false accept here (``false_accepts_incl_wrong_pallet``), and yaw is banded by distance
WAREHOUSE_TARGETS = {"found_rate": 0.97, "accepted_rate": 0.95, "position_p95_mm": 10.0, "yaw_p95_near_deg": 0.5,
                     "yaw_p95_far_deg": 1.0, "yaw_split_mm": 2500.0}
WAREHOUSE_TARGETS_LINE = ("Warehouse scenarios (issue 16): found ≥ 97 %, accepted ≥ 95 % of frames; position error "
                          "p95 ≤ 10 mm; yaw error p95 ≤ 0.5° up to 2.5 m, ≤ 1.0° beyond; zero false accepts (> 50 mm "
                          "or > 3°, or the wrong pallet as target).")
#: issue 19's built-in pallet catalogue: every built-in type alone on the floor (``type-NAME``), the type
#: configured, against the standard targets
CATALOGUE_SCENARIOS = (*((s, s.removeprefix("type-")) for s in settings.TYPE_SCENARIOS),
                       ("mixed", ",".join(settings.MIXED_TYPES)))
#: the share of accepted frames naming the true type (issue 19): each type alone, and ``mixed``
TYPE_RIGHT_TARGET, MIXED_TYPE_RIGHT_TARGET = 0.99, 0.98
CATALOGUE_TARGETS_LINE = ("Built-in pallet catalogue (issue 19), each type alone (configured first, the `mixed` "
                          "types after it) and `mixed` (all its types configured): " +
                          TARGETS_LINE.removeprefix("Targets: ") + " The type right in ≥ 99 % of accepted frames "
                          "(`mixed`: ≥ 98 %), no type change of a tracked target.")
#: put-away (issue 20): the bay scenes, replayed in ``volume`` mode (the beam and its drop volume), and two scenes
#: without a rack (no beam may be reported there)
PUTAWAY_SCENARIOS = (("bay-empty", None), ("bay-occupied", None), ("bay-debris", None), ("floor", None),
                     ("loaded", None))
PUTAWAY_TARGETS = {"found_rate": 0.99, "height_p95_mm": 10.0, "distance_p95_mm": 10.0, "yaw_p95_deg": 0.5,
                   "free_rate_on_empty": 0.99}
PUTAWAY_TARGETS_LINE = ("Put-away (issue 20): beam found ≥ 99 % of frames with a bay, top-edge height, distance "
                        "p95 ≤ 10 mm, yaw p95 ≤ 0.5°, no beam where there is none nor one more than 50 mm off; "
                        "volume: no \"free\" on an occupied volume, ≥ 99 % \"free\" on empty volumes seen ≥ 80 %, "
                        "unknown otherwise.")
#: the groups of rows, in table order: their scenarios, targets and the line that states them
GROUPS = {"standard": (SCENARIOS, TARGETS, TARGETS_LINE),
          "warehouse": (WAREHOUSE_SCENARIOS, WAREHOUSE_TARGETS, WAREHOUSE_TARGETS_LINE),
          "catalogue": (CATALOGUE_SCENARIOS, TARGETS, CATALOGUE_TARGETS_LINE),
          "putaway": (PUTAWAY_SCENARIOS, PUTAWAY_TARGETS, PUTAWAY_TARGETS_LINE)}


def configured_types(pallet_type: str | None, alone: bool = False) -> list[str]:
    """The types a row configures, the default first: ``pallet_type`` (a name, or names joined by commas), a
    catalogue type followed by the ``mixed`` types unless ``alone``."""
    if not pallet_type:
        return ["epal"]
    names = pallet_type.split(",")
    if len(names) == 1 and not alone and f"type-{names[0]}" in settings.TYPE_SCENARIOS:
        names += [t for t in settings.MIXED_TYPES if t != names[0]]
    return names


def run_one(scenario: str, pallet_type: str | None, seed: int, frames: int, workdir: str,
            noise: str = "d415-real", alone: bool = False) -> dict[str, Any]:
    """Simulate one recording, replay and score it: the metrics of ``palletd evaluate --json`` (``pallet_type``
    and ``alone``: :func:`configured_types`)."""
    from dataclasses import replace

    from appliance.config import resolve_pallet_type
    from appliance.metrics import score, target_of
    from appliance.replay import replay_lines
    from appliance.settings import Settings
    from drivers.base import Frame
    from drivers.simulator import SEQUENCES, write_recording

    out = Path(workdir) / f"{scenario}{seed}"
    write_recording(scenario, frames, seed, out, noise=noise)
    settings = Settings()
    names = configured_types(pallet_type, alone)
    settings = replace(settings, pallet=replace(settings.pallet, type=names[0], types=names if len(names) > 1 else []))
    rows = [(r, target_of(item.ground_truth if isinstance(item, Frame) else None))
            for item, r in replay_lines(str(out), settings, resolve_pallet_type(settings.pallet),
                                        independent_frames=scenario not in SEQUENCES)]
    return {"scenario": scenario, "seed": seed, "pallet_type": names[0], "types": names, "frames": frames,
            "metrics": score(rows)}


def run_one_putaway(scenario: str, pallet_type: str | None, seed: int, frames: int, workdir: str,
                    noise: str = "d415-real") -> dict[str, Any]:
    """Simulate one recording, replay it in ``volume`` mode, score beam and volume: ``palletd evaluate --mode rack``
    and ``--mode volume`` in one replay (volume mode finds the beam too), plus put-away's cost per frame."""
    import numpy as np

    from appliance.config import resolve_pallet_type
    from appliance.putaway.metrics import score_rack, score_volume
    from appliance.replay import replay_lines
    from appliance.settings import Settings
    from drivers.base import Frame
    from drivers.simulator import write_recording

    out = Path(workdir) / f"putaway-{scenario}{seed}"
    write_recording(scenario, frames, seed, out, noise=noise)
    settings = Settings()
    pallet = resolve_pallet_type(settings.pallet)
    rows = [(r, item.ground_truth if isinstance(item, Frame) else None)
            for item, r in replay_lines(str(out), settings, pallet, mode="volume")]
    lat = [r["latency_ms"] for r, _ in rows if r.get("error") is None]
    return {"scenario": scenario, "seed": seed, "pallet_type": "epal", "frames": frames,
            "metrics": {"rack": score_rack(rows, settings), "volume": score_volume(rows, settings, pallet),
                        "cpu_ms": {"p50": round(float(np.percentile(lat, 50)), 2) if lat else None,
                                   "p95": round(float(np.percentile(lat, 95)), 2) if lat else None}}}


def _plan(groups: tuple[str, ...], only: list[str] | None) -> list[tuple[str, str | None, str]]:
    """(scenario, pallet type, group) in table order, limited to the scenarios named in ``only`` when given."""
    rows = [(s, pt, g) for g in groups for s, pt in GROUPS[g][0]]
    if only:
        unknown = sorted(set(only) - {s for s, _, _ in rows})
        if unknown:
            raise ValueError(f"not in the groups {', '.join(groups)}: {', '.join(unknown)}")
        rows = [r for r in rows if r[0] in only]
    return rows


def run(seeds: list[int], frames: int, jobs: int, workdir: str | None = None,
        groups: tuple[str, ...] = tuple(GROUPS), only: list[str] | None = None,
        noise: str = "d415-real", alone: bool = False) -> dict[str, Any]:
    """Every scenario of ``groups`` (or those of them in ``only``) × seed, ``jobs`` at a time (the numbers do not
    depend on how many run at once); the recordings are kept in ``workdir`` when given, else deleted."""
    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="palletd-accuracy-") as tmp:
            result = run(seeds, frames, jobs, tmp, groups, only, noise, alone)
        result["settings"]["workdir"] = None
        return result
    from benchmarks.bench_pipeline import machine_info

    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    plan = _plan(groups, only)
    todo = [(g, (s, pt, seed, frames * (STILL_FACTOR if s == "still" else 1), str(work), noise))
            for seed in seeds for s, pt, g in plan]
    results: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = [pool.submit(run_one_putaway, *t) if g == "putaway" else pool.submit(run_one, *t, alone)
                   for g, t in todo]
        for n, fut in enumerate(futures, 1):
            results.append({**fut.result(), "group": todo[n - 1][0]})
            r = results[-1]
            print(f"accuracy: {n}/{len(todo)} {r['scenario']} seed {r['seed']} done", file=sys.stderr, flush=True)
    results.sort(key=lambda r: list(GROUPS).index(r["group"]))        # group by group, seeds within as run
    return {"machine": machine_info(), "settings": {"seeds": seeds, "frames": frames, "still_frames":
                                                     frames * STILL_FACTOR, "workdir": str(work),
                                                     "groups": list(groups), "only": only,
                                                     "noise": noise, "alone": alone},
            "targets": TARGETS, "warehouse_targets": WAREHOUSE_TARGETS, "putaway_targets": PUTAWAY_TARGETS,
            "results": results}


def _misses(m: dict[str, Any], group: str = "standard", scenario: str = "") -> list[str]:
    """The targets a scenario's metrics miss (empty scenes: any accept or confirmed track), against its group's."""
    if not m["frames_with_pallet"]:
        return [k for k in ("accepts_on_empty", "tracked_on_empty") if m[k]]
    targets = GROUPS[group][1]
    out = []
    if group == "catalogue":
        right = m.get("type_right_rate")
        if right is not None and right < (MIXED_TYPE_RIGHT_TARGET if scenario == "mixed" else TYPE_RIGHT_TARGET):
            out.append("type")
        if m.get("tracked_type_changes"):
            out.append("type changes")
    if m["found_rate"] < targets["found_rate"]:
        out.append("found")
    if m["accepted_rate"] < targets["accepted_rate"]:
        out.append("accepted")
    pos = m["position_error_mm"]["p95"]
    if pos is None or pos > targets["position_p95_mm"]:
        out.append("position")
    if group == "warehouse":
        yb = m["yaw_p95_by_distance_deg"]
        # a band without accepted frames misses only when the other band has none either (then yaw is unmeasured)
        near_miss = yb["near"] is not None and yb["near"] > targets["yaw_p95_near_deg"]
        far_miss = yb["far"] is not None and yb["far"] > targets["yaw_p95_far_deg"]
        if near_miss or far_miss or (yb["near"] is None and yb["far"] is None):
            out.append("yaw")
        if m["false_accepts_incl_wrong_pallet"]:
            out.append("false accepts")
        return out
    yaw = m["yaw_error_deg"]["p95"]
    if yaw is None or yaw > targets["yaw_p95_deg"]:
        out.append("yaw")
    if m["false_accepts"]:
        out.append("false accepts")
    return out


def _f(v: float | None, digits: int) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def table(result: dict[str, Any]) -> str:
    """The markdown tables, one per group of rows present: one row per scenario and seed, targets checked."""
    parts = []
    for group in GROUPS:
        rows = [r for r in result["results"] if r.get("group", "standard") == group]
        if rows:
            if group == "warehouse":
                parts.append(_warehouse_table(rows))
            elif group == "putaway":
                parts.append(_putaway_table(rows))
            else:
                parts.append(_table(rows, GROUPS[group][2], group))
    return "\n\n".join(parts)


def _putaway_misses(m: dict[str, Any]) -> list[str]:
    """The put-away targets one recording's metrics miss (a recording without a bay: any beam reported)."""
    rack, vol, t = m["rack"], m["volume"], PUTAWAY_TARGETS
    if not rack["frames_with_bay"]:
        return ["beams where none"] if rack["beams_where_none"] else []
    out = []
    if rack["found_rate"] is None or rack["found_rate"] < t["found_rate"]:
        out.append("found")
    for key, name, limit in (("height_error_mm", "height", t["height_p95_mm"]),
                             ("distance_error_mm", "distance", t["distance_p95_mm"]),
                             ("yaw_error_deg", "yaw", t["yaw_p95_deg"])):
        if rack[key]["p95"] is None or rack[key]["p95"] > limit:
            out.append(name)
    if rack.get("wrong_beams"):
        out.append("wrong beams")
    if vol["free_on_occupied"]:
        out.append("free on occupied")
    if vol["free_rate_on_empty"] is not None and vol["free_rate_on_empty"] < t["free_rate_on_empty"]:
        out.append("free on empty")
    return out


def _putaway_table(results: list[dict[str, Any]]) -> str:
    """The put-away group's rows: the beam against the truth, the drop volume's verdicts by its true state."""
    lines = [PUTAWAY_TARGETS_LINE, "",
             "| scenario | seed | frames | beam found | height p95 (mm) | distance p95 (mm) | yaw p95 (°) | "
             "wrong beams (> 50 mm) | beams where none | free on occupied | free on empty (seen ≥ 80 %) | "
             "empty → occupied / unknown | unknown | CPU ms p50 / p95 | targets |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        m = r["metrics"]
        rack, vol = m["rack"], m["volume"]
        wrong = rack.get("wrong_beams", "—")         # a result file from before the count: not measured
        missed = _putaway_misses(m)
        mark = "✓" if not missed else "✗ " + ", ".join(missed)
        empty = vol["truth_vs_reported"].get("empty", {})
        fe = "—" if vol["free_rate_on_empty"] is None else \
            f"{vol['free_rate_on_empty']:.1%} of {vol['empty_seen_frames']}"
        found = "—" if rack["found_rate"] is None else f"{rack['found_rate']:.1%}"
        unknown = "—" if vol["unknown_rate"] is None else f"{vol['unknown_rate']:.1%}"
        lines.append(f"| {r['scenario']} | {r['seed']} | {rack['frames']} | {found} | "
                     f"{_f(rack['height_error_mm']['p95'], 1)} | {_f(rack['distance_error_mm']['p95'], 1)} | "
                     f"{_f(rack['yaw_error_deg']['p95'], 2)} | {wrong} | {rack['beams_where_none']} of "
                     f"{rack['frames_without_bay']} | {vol['free_on_occupied']} | {fe} | "
                     f"{empty.get('occupied', 0)} / {empty.get('unknown', 0)} | {unknown} | "
                     f"{_f(m['cpu_ms']['p50'], 1)} / {_f(m['cpu_ms']['p95'], 1)} | {mark} |")
    return "\n".join(lines)


def _warehouse_table(results: list[dict[str, Any]]) -> str:
    """The warehouse group's rows: yaw p95 up to and beyond 2.5 m, false accepts including the wrong pallet."""
    lines = [WAREHOUSE_TARGETS_LINE, "",
             "| scenario | seed | frames | found | accepted | position p95 (mm) | yaw p95 ≤ 2.5 m / beyond (°) | "
             "false accepts (wrong pose + wrong pallet) | targets |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        m = r["metrics"]
        missed = _misses(m, "warehouse")
        mark = "✓" if not missed else "✗ " + ", ".join(missed)
        yb = m["yaw_p95_by_distance_deg"]
        lines.append(f"| {r['scenario']} | {r['seed']} | {m['frames']} | {m['found_rate']:.1%} | "
                     f"{m['accepted_rate']:.1%} | {_f(m['position_error_mm']['p95'], 2)} | "
                     f"{_f(yb['near'], 3)} / {_f(yb['far'], 3)} | {m['false_accepts_incl_wrong_pallet']} "
                     f"({m['false_accepts']} + {m['other_pallet_chosen']}) | {mark} |")
    return "\n".join(lines)


def _table(results: list[dict[str, Any]], targets_line: str = TARGETS_LINE, group: str = "standard") -> str:
    """The standard group's rows (and the catalogue's: the same targets and columns, and the type right)."""
    typed = group == "catalogue"
    lines = [targets_line, "",
             "| scenario | seed | frames | found | accepted | position p95 (mm) | yaw p95 (°) | false accepts | "
             "other pallet chosen | tracked position / yaw p95 | empty: accepts / tracks | "
             + ("type right (of accepted) | " if typed else "") + "targets |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if typed else "")]
    for r in results:
        m = r["metrics"]
        missed = _misses(m, group, r["scenario"])
        mark = "✓" if not missed else "✗ " + ", ".join(missed)
        shown = r["pallet_type"] not in ("epal", r["scenario"].removeprefix("type-")) and r["scenario"] != "mixed"
        name = r["scenario"] + (f" ({r['pallet_type']})" if shown else "")
        right = ""
        if typed:
            rate = m.get("type_right_rate")
            right = ("—" if rate is None else f"{rate:.1%} of {m['type_judged_frames']} "
                     f"({m.get('type_wrong_not_unclear', 0)} wrong, not unclear)") + " | "
        if not m["frames_with_pallet"]:
            lines.append(f"| {name} | {r['seed']} | {m['frames']} | — | — | — | — | — | — | — | "
                         f"{m['accepts_on_empty']} / {m['tracked_on_empty']} | {right}{mark} |")
            continue
        tracked = "—"
        if m.get("tracked_rate"):
            tracked = (f"{_f(m['tracked_position_error_mm']['p95'], 2)} mm / "
                       f"{_f(m['tracked_yaw_error_deg']['p95'], 3)}°")
        lines.append(f"| {name} | {r['seed']} | {m['frames']} | {m['found_rate']:.1%} | {m['accepted_rate']:.1%} | "
                     f"{_f(m['position_error_mm']['p95'], 2)} | {_f(m['yaw_error_deg']['p95'], 3)} | "
                     f"{m['false_accepts']} | {m['other_pallet_chosen']} | {tracked} | — | {right}{mark} |")
    return "\n".join(lines)


def _speed_line(result: dict[str, Any]) -> str:
    """How fast the machine was: the pick rows run with the default frame budget (CPU time), which ends the front
    view's search sooner on a slower machine, so the rows whose frames need it move with the machine's speed."""
    floor = next((r for r in result["results"] if r["scenario"] == "floor" and "latency_ms" in r["metrics"]), None)
    speed = "" if floor is None else (
        f" This run's speed: `floor` seed {floor['seed']}'s median frame latency "
        f"{floor['metrics']['latency_ms']['p50']:.1f} ms.")
    return ("The pick rows run with the default 33 ms frame budget (`[estimator] frame_budget_ms`, the estimating "
            "thread's CPU time): on a slower or busier machine it ends the front view's search sooner, so the rows "
            "whose frames need that search (racks, `dark`, `turned`, `mixed`, the catalogue) move with the "
            "machine's speed from run to run; `palletd evaluate` with `frame_budget_ms = 0` measures the estimator "
            "alone." + speed)


def render(result: dict[str, Any]) -> str:
    """``docs/accuracy.md``: the table, where and how it was measured, how to rerun it."""
    mi, st = result["machine"], result["settings"]
    commit = (mi.get("git_commit") or "unknown") + (" (uncommitted changes)" if mi.get("git_dirty") else "")
    seeds = " ".join(str(s) for s in st["seeds"])
    return "\n".join([
        "# Accuracy on simulator scenarios",
        "",
        f"Measured {mi['date']} at commit {commit}; seeds {seeds} (never tuned on), {st['frames']} frames per "
        f"recording, {st['still_frames']} for `still`, depth model `{st.get('noise', 'd415')}`. Every number "
        "below comes from that run "
        "(`python -m benchmarks.accuracy --json FILE`, then `python -m benchmarks.accuracy --render "
        "docs/accuracy.md --from FILE`); nothing is typed in.",
        "",
        "Each row is one recording as `palletd sim --scenario S --frames N --seed K --out DIR` writes it, scored "
        "as `palletd evaluate DIR [--pallet-type epal-long]` scores it: found and accepted rates over frames with "
        "a pallet, the accepted target's position and yaw error (camera frame) p95, false accepts (> 50 mm or "
        "> 3°), an accepted pose of another pallet in view (a selection miss, not a false accept), the tracked "
        "output on the driving sequences, and accepts and confirmed tracks on empty scenes. The warehouse "
        "scenarios (issue 16) have targets of their own: yaw p95 up to and beyond 2.5 m (truth z), and the "
        "wrong pallet accepted as target counted as a false accept. The put-away rows (issue 20) replay the bay "
        "scenes in `volume` mode (`palletd evaluate DIR --mode rack|volume`): the beam's distance on the forward "
        "axis, top-edge height and yaw against the truth (vehicle frame), beams reported in scenes without a "
        "rack, and the drop volume's verdict by its true state (an object ≥ 50 mm in every dimension in it: "
        "occupied; nothing: empty); CPU ms is put-away's thread time a frame, rack and volume together.",
        "",
        _speed_line(result),
        "",
        table(result),
        "",
        "Rerun: `make accuracy` (about ten minutes on two cores; `ACCURACY_ARGS=\"--seeds 1 2 3\"` for other seeds).",
        "",
    ])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.accuracy", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(DEFAULT_SEEDS), help="simulator seeds (default "
                    "4242 777; tuning uses 100-199, so do not report those)")
    ap.add_argument("--frames", type=int, help="frames per recording (default 60, still x5; --short 3)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="recordings simulated and scored at once")
    ap.add_argument("--workdir", help="keep the recordings here (default: a temporary folder)")
    ap.add_argument("--json", type=Path, help="write every metric and the machine description to this file")
    ap.add_argument("--noise", choices=("ideal", "d415", "d415-real"), default="d415-real",
                    help="simulator depth model (default d415-real, calibrated on real D4xx frames)")
    ap.add_argument("--short", action="store_true", help="3 frames per recording, first seed only (CI smoke run)")
    ap.add_argument("--group", choices=tuple(GROUPS), help="only this group of rows (default: all)")
    ap.add_argument("--scenarios", nargs="+", metavar="NAME", help="only these scenarios (of --group's, or any)")
    ap.add_argument("--alone", action="store_true", help="catalogue rows: configure the row's type only (default: "
                    "it first, then the mixed scenario's types)")
    ap.add_argument("--render", type=Path, help="write docs/accuracy.md from --from FILE instead of running")
    ap.add_argument("--from", dest="source", type=Path, help="the JSON of a run (with --render)")
    args = ap.parse_args(argv)
    if args.render:
        if not args.source:
            ap.error("--render needs --from FILE")
        result = json.loads(args.source.read_text())
        if result["settings"].get("short"):
            ap.error(f"{args.source} is a --short smoke run: its numbers are not a measurement to publish")
        args.render.write_text(render(result))
        print(f"wrote {args.render}", file=sys.stderr)
        return 0
    frames = args.frames or (3 if args.short else 60)
    if frames < 1:
        ap.error("--frames must be >= 1")
    seeds = args.seeds[:1] if args.short else args.seeds
    groups = (args.group,) if args.group else tuple(GROUPS)
    try:
        _plan(groups, args.scenarios)
    except ValueError as exc:
        ap.error(str(exc))
    result = run(seeds, frames, args.jobs, args.workdir, groups, args.scenarios, args.noise, args.alone)
    result["settings"]["short"] = args.short
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.json}", file=sys.stderr)
    print(("SHORT smoke run: 3 frames a recording, indicative only.\n\n" if args.short else "") + table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
