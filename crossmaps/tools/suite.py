"""Evaluation suites: every fusion on a fixed split of generated worlds, one row per world and a
summary over the split (`crossmaps eval --suite train|test`).

A world (`shared/sim/generate.py`) is rendered and encoded once and fused by CrossMaps and the
baselines (`FUSIONS`); `evaluate_world` returns its row, `summarise` the split's figures. Per
fusion (a baseline answers every memory with its one map):

- `ltm_top1_mean`, `ltm_top1_ci95`: the mean over worlds of the LTM's top-1 success and the
  half-width of its 95% interval, 1.96 s / sqrt(n) (s the sample standard deviation);
- `stm_top1_mean`, `heatmap_ap_mean` (the LTM's), `ltm_precision_mean`, `ece_mean` (the LTM's
  cell-confidence calibration error): means over the worlds that define them;
- `transient_promotions`: summed over worlds;
- `adaptation_frames_median`: the median over worlds with a move of the STM's frames (steps of
  the fleet) until its top-1 reached the new place; `adaptation_never`: worlds where it did not;
- `ltm_stale_after_move`: over every move and removal of the split, the fraction whose old place
  still answers the object's class in the LTM at the end (`evaluation.stale_after_move`);
- `absent_false_positive_rate`: the fraction of absent queries (classes not in the world) whose
  LTM top-1 target has a calibrated probability at or above the threshold (found where nothing
  is); `present_miss_rate`: the fraction of present queries whose top-1 falls below it (or that
  have no target); `target_ece`: the calibration error of those probabilities against whether
  the top-1 is right (an absent query's never is). Probabilities come from
  `crossmaps.shared.calibration` (fitted on train: `--fit-calibration`), with each top-1's
  agreement (`shared/negatives.py`) where the calibration takes one.

Worlds run in a process pool (`jobs`, spawned workers with one BLAS thread each) with a progress
bar over worlds on stderr; rows come back in split order, so the output does not depend on jobs.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import statistics
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from typing import Any

import numpy as np
import torch

from crossmaps.shared.calibration import (
    TargetCalibration,
    fit_calibration,
    load_calibration,
    write_calibration,
)
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.progress import QUIET_ENV
from crossmaps.shared.progress import progress as progress_bar
from crossmaps.shared.sim.generate import PATH_STYLES, SPLITS, split_worlds
from crossmaps.shared.sim.scenario import Scenario
from crossmaps.shared.threads import one_thread_numerics
from crossmaps.tools.evaluation import (
    FUSIONS,
    GENERAL_PHRASES_ENV,
    encode_stream,
    expected_calibration_error,
    replace_between_markers,
    run_eval,
)

QUICK_WORLDS = len(PATH_STYLES)
"""`--quick`: the first six worlds of a split, one of every path style."""
CI95_Z = 1.96


def suite_markers(split: str) -> tuple[str, str]:
    """The README's markers around a split's summary table."""
    return (f"<!-- suite-table-{split} -->", f"<!-- /suite-table-{split} -->")


def world_style(name: str) -> str:
    """The path style a generated world's name ends with."""
    return next(s for s in PATH_STYLES if name.endswith(s))


def evaluate_world(scenario: Scenario, config: MappingConfig | None = None,
                   calibration: TargetCalibration | None = None) -> dict[str, Any]:
    """One world's row: every fusion's figures and its queries' top-1 targets."""
    config = config or MappingConfig()
    calibration = calibration or load_calibration()
    stream = encode_stream(scenario, tiling=config.tiling)
    row: dict[str, Any] = {
        "world": scenario.name, "style": world_style(scenario.name),
        "rovers": scenario.rover.count, "frames": len(stream.steps) * stream.rovers,
        "objects": sum(o.transient is None for o in scenario.objects),
        "moves": len(scenario.events), "removals": len(scenario.removals),
        "transients": sum(o.transient is not None for o in scenario.objects),
        "label_noise": scenario.noise.label_noise, "fusions": {},
    }
    for fusion in FUSIONS:
        result = run_eval(scenario, fusion, config, stream=stream)
        queries = []
        for q in result["queries"]:
            ltm = q["ltm"]
            if not (q["absent"] or q["present_at_end"]):
                continue
            queries.append({
                "class": q["class"], "absent": q["absent"], "score": ltm["top1_score"],
                "confidence": ltm["top1_confidence"], "agreement": ltm["top1_agreement"],
                "correct": (not q["absent"] and ltm["distance_m"] is not None
                            and ltm["distance_m"] <= 0.5),
            })
            queries[-1]["probability"] = query_probability(queries[-1], calibration)
        row["fusions"][fusion] = {
            "ltm_top1": result["ltm"]["top1_success"], "stm_top1": result["stm"]["top1_success"],
            "heatmap_ap": result["ltm"]["heatmap_ap"], "ltm_precision": result["ltm_precision"],
            "ece": result["ltm"]["calibration_ece"],
            "transient_promotions": result["transient_promotions"],
            "adaptation_frames": result["adaptation_frames"],
            "moved_or_removed": result["moved_or_removed"],
            "stale_after_move": result["stale_after_move"],
            "seconds": result["seconds"], "queries": queries,
        }
    return row


def query_probability(query: Mapping[str, Any],
                      calibration: TargetCalibration) -> float | None:
    """A suite query's top-1 probability (None without a target), with its agreement where
    the calibration takes one."""
    if query["score"] is None:
        return None
    if query["agreement"] is None:
        calibration = calibration.without_agreement()
    return calibration.probability(query["score"], query["confidence"], query["agreement"])


def _mean(values: Sequence[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return sum(kept) / len(kept) if kept else None


def ci95_half_width(values: Sequence[float]) -> float | None:
    """1.96 s / sqrt(n), s the sample standard deviation; None under two values."""
    if len(values) < 2:
        return None
    return CI95_Z * statistics.stdev(values) / math.sqrt(len(values))


def probability_ece(probabilities: Sequence[float], correct: Sequence[bool],
                    bins: int = 10) -> float | None:
    """Expected calibration error of probabilities against outcomes (10 equal bins)."""
    return expected_calibration_error(np.asarray(probabilities, np.float64),
                                      np.asarray(correct, bool), bins)


def summarise_fusion(rows: Sequence[Mapping[str, Any]], fusion: str,
                     threshold: float) -> dict[str, Any]:
    """The split's figures of one fusion (see the module doc)."""
    figures = [row["fusions"][fusion] for row in rows]
    top1 = [f["ltm_top1"] for f in figures if f["ltm_top1"] is not None]
    adaptation = [f["adaptation_frames"] for row, f in zip(rows, figures, strict=True)
                  if row["moves"]]
    events = sum(f["moved_or_removed"] for f in figures)
    queries = [q for f in figures for q in f["queries"]]
    absent = [q for q in queries if q["absent"]]
    present = [q for q in queries if not q["absent"]]

    def found(q: Mapping[str, Any]) -> bool:
        return q["probability"] is not None and q["probability"] >= threshold

    scored = [q for q in queries if q["probability"] is not None]
    adapted = [a for a in adaptation if a is not None]
    return {
        "worlds": len(rows),
        "ltm_top1_mean": _mean(top1), "ltm_top1_ci95": ci95_half_width(top1),
        "stm_top1_mean": _mean([f["stm_top1"] for f in figures]),
        "heatmap_ap_mean": _mean([f["heatmap_ap"] for f in figures]),
        "ltm_precision_mean": _mean([f["ltm_precision"] for f in figures]),
        "ece_mean": _mean([f["ece"] for f in figures]),
        "transient_promotions": sum(f["transient_promotions"] for f in figures),
        "adaptation_frames_median": statistics.median(adapted) if adapted else None,
        "adaptation_never": len(adaptation) - len(adapted),
        "ltm_stale_after_move": sum(f["stale_after_move"] for f in figures) / events
        if events else None,
        "moved_or_removed": events,
        "absent_queries": len(absent), "present_queries": len(present),
        "absent_false_positive_rate": (sum(found(q) for q in absent) / len(absent)
                                       if absent else None),
        "present_miss_rate": (sum(not found(q) for q in present) / len(present)
                              if present else None),
        "target_ece": probability_ece([q["probability"] for q in scored],
                                      [q["correct"] for q in scored]),
    }


def summarise(rows: Sequence[Mapping[str, Any]], threshold: float) -> dict[str, Any]:
    """CrossMaps' figures at the top level, every fusion's under `fusions`, and the baselines'
    headline figures as `<fusion>_<figure>` beside CrossMaps'."""
    fusions = list(rows[0]["fusions"]) if rows else []
    by_fusion = {f: summarise_fusion(rows, f, threshold) for f in fusions}
    out: dict[str, Any] = dict(by_fusion.get("crossmaps", {}))
    for fusion, figures in by_fusion.items():
        if fusion != "crossmaps":
            out.update({f"{fusion}_{key}": value for key, value in figures.items()
                        if key != "worlds"})
    out["found_threshold"] = threshold
    out["fusions"] = by_fusion
    return out


def _init_worker() -> None:
    os.environ[QUIET_ENV] = "1"
    one_thread_numerics()


def _evaluate(args: tuple[Scenario, MappingConfig, TargetCalibration]) -> dict[str, Any]:
    return evaluate_world(*args)


def run_suite(split: str, jobs: int = 1, quick: bool = False,
              config: MappingConfig | None = None,
              calibration: TargetCalibration | None = None,
              worlds: Sequence[Scenario] | None = None) -> dict[str, Any]:
    """Every world of a split (the first six with `quick`) by every fusion: rows and summary."""
    if jobs < 1:
        raise ValueError("jobs must be >= 1")
    config = config or MappingConfig()
    calibration = calibration or load_calibration()
    worlds = list(worlds if worlds is not None else split_worlds(split))
    if quick:
        worlds = worlds[:QUICK_WORLDS]
    rows: list[dict[str, Any] | None] = [None] * len(worlds)
    bar = progress_bar(total=len(worlds), desc=f"eval {split}", unit="world")
    work = [(w, config, calibration) for w in worlds]
    with bar:
        if jobs == 1:
            quiet = os.environ.get(QUIET_ENV)
            os.environ[QUIET_ENV] = "1"  # the per-run bars under the suite's own
            # One torch thread, as in a worker: a matrix product's last bits depend on its
            # thread count, and the rows must not depend on jobs.
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            try:
                for i, item in enumerate(work):
                    rows[i] = _evaluate(item)
                    bar.update()
            finally:
                torch.set_num_threads(threads)
                if quiet is None:
                    os.environ.pop(QUIET_ENV, None)
                else:
                    os.environ[QUIET_ENV] = quiet
        else:
            with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"),
                                     initializer=_init_worker) as pool:
                futures = {pool.submit(_evaluate, item): i for i, item in enumerate(work)}
                for future in as_completed(futures):
                    rows[futures[future]] = future.result()
                    bar.update()
    done = [r for r in rows if r is not None]
    seed, _ = SPLITS.get(split, (None, None))
    return {"suite": split, "seed": seed, "quick": quick, "jobs": jobs,
            "calibration": calibration.to_dict(), "worlds": done,
            "summary": summarise(done, calibration.threshold)}


_TABLE_FIGURES = (("ltm_top1_mean", "LTM top-1"), ("ltm_top1_ci95", "± 95%"),
                  ("stm_top1_mean", "STM top-1"), ("heatmap_ap_mean", "heatmap AP"),
                  ("ltm_precision_mean", "LTM precision"),
                  ("transient_promotions", "transient promotions"),
                  ("adaptation_frames_median", "adaptation frames (median)"),
                  ("ltm_stale_after_move", "stale after move"), ("ece_mean", "ECE"),
                  ("absent_false_positive_rate", "absent FP rate"),
                  ("present_miss_rate", "present miss rate"))


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.2f}"
    return str(value)


def summary_table(result: Mapping[str, Any]) -> str:
    """A Markdown table of a suite's summary: one row per fusion."""
    fusions = result["summary"]["fusions"]
    lines = ["| split | fusion | " + " | ".join(t for _, t in _TABLE_FIGURES) + " |",
             "|" + "|".join(" --- " for _ in range(len(_TABLE_FIGURES) + 2)) + "|"]
    for fusion in sorted(fusions, key=lambda f: FUSIONS.index(f) if f in FUSIONS else 99):
        figures = fusions[fusion]
        lines.append(f"| {result['suite']} ({figures['worlds']} worlds) | {fusion} | "
                     + " | ".join(_fmt(figures[k]) for k, _ in _TABLE_FIGURES) + " |")
    return "\n".join(lines)


def fit_suite_calibration(result: Mapping[str, Any]) -> TargetCalibration:
    """Target probabilities fitted on a train suite's CrossMaps LTM top-1 targets (present
    queries right within 0.5 m, absent ones never right); queries without a target are left
    out (they answer not found whatever the model)."""
    if result["suite"] != "train":
        raise ValueError("the calibration is fitted on train only")
    every = [q for row in result["worlds"] for q in row["fusions"]["crossmaps"]["queries"]]
    queries = [q for q in every if q["score"] is not None]
    absent = sum(q["absent"] for q in queries)
    fitted_on = (f"train{' --quick' if result['quick'] else ''}: {len(result['worlds'])} "
                 f"worlds, {len(queries) - absent} present and {absent} absent queries")
    args = ([q["score"] for q in queries], [q["confidence"] for q in queries],
            [q["correct"] for q in queries])
    plain = fit_calibration(*args)
    plain = dataclasses.replace(plain, threshold=_threshold(every, plain), fitted_on=fitted_on)
    model = fit_calibration(*args, agreements=[q["agreement"] for q in queries])
    model = dataclasses.replace(model, fallback=plain)
    return dataclasses.replace(model, threshold=_threshold(every, model), fitted_on=fitted_on)


def _threshold(queries: Sequence[Mapping[str, Any]], model: TargetCalibration) -> float:
    return balanced_threshold([query_probability(q, model) for q in queries],
                              [q["absent"] for q in queries])


def apply_calibration(result: Mapping[str, Any],
                      calibration: TargetCalibration) -> dict[str, Any]:
    """A suite result with every query's probability, and the summary, under another
    calibration (the rows keep each top-1's score and confidence)."""
    out = copy.deepcopy(dict(result))
    for row in out["worlds"]:
        for figures in row["fusions"].values():
            for q in figures["queries"]:
                q["probability"] = query_probability(q, calibration)
    out["calibration"] = calibration.to_dict()
    out["summary"] = summarise(out["worlds"], calibration.threshold)
    return out


THRESHOLD_GRID = tuple(round(0.05 + 0.01 * i, 2) for i in range(91))
"""Thresholds `balanced_threshold` tries: 0.05 to 0.95."""


def balanced_threshold(probabilities: Sequence[float | None], absent: Sequence[bool]) -> float:
    """The threshold of THRESHOLD_GRID with the smallest worse of the two error rates, the
    absent false-positive rate (absent queries at or above it) and the present miss rate
    (present ones below it, or without a target); ties go to the lower threshold."""
    p = np.array([-1.0 if v is None else v for v in probabilities])
    gone = np.asarray(absent, bool)
    if not gone.any() or gone.all():
        raise ValueError("need both absent and present queries to choose a threshold")
    worst = [max(float(np.mean(p[gone] >= t)), float(np.mean(p[~gone] < t)))
             for t in THRESHOLD_GRID]
    return THRESHOLD_GRID[int(np.argmin(worst))]


def main(argv: list[str] | None = None) -> int:
    """`crossmaps eval --suite train|test`: JSON rows and summary, a table, the README's table
    of the split rewritten, or (train) the calibration refitted."""
    parser = argparse.ArgumentParser(prog="crossmaps eval --suite",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--suite", choices=sorted(SPLITS), required=True,
                        help="every fusion on every generated world of a fixed split")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help="worlds evaluated in parallel processes (default: one per core)")
    parser.add_argument("--quick", action="store_true",
                        help="the split's first six worlds (one of every path style)")
    parser.add_argument("--json", action="store_true", help="print JSON (the default output)")
    parser.add_argument("--table", action="store_true", help="print the summary as Markdown")
    parser.add_argument("--update-readme", metavar="README", default=None,
                        help="rewrite the table between the README's suite-table-SPLIT markers")
    parser.add_argument("--fit-calibration", metavar="JSON", default=None,
                        help="train only: fit the target probabilities on it, write them")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--general-phrases", action="store_true",
                        help="contrast targets with the negative phrases that name no "
                             "simulator class only (what the others bring: README)")
    args = parser.parse_args(argv)
    if args.quiet:
        os.environ[QUIET_ENV] = "1"
    if args.general_phrases:
        os.environ[GENERAL_PHRASES_ENV] = "1"  # read by every worker's evaluation
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    if args.fit_calibration and args.suite != "train":
        parser.error("the calibration is fitted on train only")
    result = run_suite(args.suite, jobs=args.jobs, quick=args.quick)
    if args.fit_calibration:
        calibration = fit_suite_calibration(result)
        write_calibration(calibration, args.fit_calibration)
        fitted = apply_calibration(result, calibration)
        if args.update_readme:  # the split's table under the fit just written
            replace_between_markers(args.update_readme, suite_markers(args.suite),
                                    summary_table(fitted))
        print(json.dumps({"calibration": calibration.to_dict(), "summary": fitted["summary"]},
                         sort_keys=True))
    elif args.update_readme:
        table = summary_table(result)
        replace_between_markers(args.update_readme, suite_markers(args.suite), table)
        print(table)
    elif args.table:
        print(summary_table(result))
    else:
        print(json.dumps(result, sort_keys=True))
    return 0
