"""Generated worlds: determinism, the splits' coverage, geometry the rover can drive, the TOML
round trip, the scenario format's removals / absent queries / fleet size, and the suite's
summary and calibration on hand-built rows."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
import subprocess
import sys
from typing import Any

import numpy as np
import pytest

from crossmaps.shared.calibration import (
    CalibrationError,
    TargetCalibration,
    fit_calibration,
    load_calibration,
)
from crossmaps.shared.sim import load_scenario, parse_scenario, scenario_from_toml
from crossmaps.shared.sim.generate import (
    PATH_CLEARANCE_M,
    PATH_STYLES,
    SPLITS,
    _footprint_distance,
    _path_samples,
    generate_world,
    make_path,
    scenario_toml,
    split_worlds,
    world_data,
)
from crossmaps.shared.sim.scenario import ScenarioError
from crossmaps.shared.sim.vocabulary import VOCABULARY
from crossmaps.tools.evaluation import BestClasses, footprint_distance_m, stale_after_move
from crossmaps.tools.suite import ci95_half_width, summarise, summary_table, world_style

# ---------------------------------------------------------------------------------------------
# The generator.


def test_worlds_are_deterministic_from_the_seed() -> None:
    assert world_data(5, 3) == world_data(5, 3)
    assert world_data(5, 3) != world_data(6, 3)
    assert world_data(5, 3) != world_data(5, 4)
    # Pinned: the same seed gives the same world on every machine and release of numpy that
    # keeps its Generator streams (PCG64 is stable by numpy's policy).
    digest = hashlib.sha256(scenario_toml(world_data(1, 0)).encode()).hexdigest()
    assert digest == "3248cda1aa0cde15839071fce6545345c91cf9846433234812b4afe7fa6fd346"


@pytest.fixture(scope="module")
def splits() -> dict[str, list[Any]]:
    return {name: split_worlds(name) for name in SPLITS}


def test_splits_are_large_disjoint_and_hold_every_style(splits) -> None:
    names = {name: {w.name for w in worlds} for name, worlds in splits.items()}
    assert not names["train"] & names["test"]
    for worlds in splits.values():
        assert len(worlds) >= 40
        styles = [world_style(w.name) for w in worlds]
        assert set(styles) == set(PATH_STYLES)
        assert min(styles.count(s) for s in PATH_STYLES) >= 6
        assert {w.rover.count for w in worlds} == {1, 2, 3, 4}
        assert any(w.events for w in worlds) and any(w.removals for w in worlds)
        assert any(o.transient is not None for w in worlds for o in w.objects)
        noise = [w.noise.label_noise for w in worlds]
        assert min(noise) >= 0.1 and max(noise) <= 0.4


def test_every_world_is_drivable_and_fair(splits) -> None:
    for world in splits["train"][:12]:
        lasting = [o for o in world.objects if o.transient is None]
        assert 5 <= len(lasting) <= 12
        assert len({o.class_name for o in world.objects}) == len(world.objects)
        samples = _path_samples(world.rover.waypoints_m, 0.05)
        for obj in world.placed_objects(0.0):
            # The fast distance against the evaluation's plain one, at the path's samples.
            plain = [footprint_distance_m(obj, x, y) for x, y in samples[::7]]
            assert np.allclose(_footprint_distance(obj, samples[::7]), plain)
            assert min(plain) >= PATH_CLEARANCE_M - 1e-9
        present = {o.class_name for o in world.objects}
        absent = [q for q in world.queries if q.absent]
        assert 2 <= len(absent) <= 3
        assert all(q.class_name not in present for q in absent)
        asked = {q.class_name for q in world.queries if not q.absent}
        assert asked == {o.class_name for o in lasting}


def test_vocabulary_is_large_with_paraphrases() -> None:
    lasting = [e for e in VOCABULARY if not e.transient]
    assert len(lasting) >= 60
    assert len({e.name for e in VOCABULARY}) == len(VOCABULARY)
    for entry in VOCABULARY:
        assert len(entry.queries) >= 2, entry.name
        assert all(a <= b for a, b in zip(entry.size_min_m, entry.size_max_m, strict=True))


def test_each_paraphrase_finds_its_class_first_among_the_whole_vocabulary() -> None:
    from crossmaps.services.encoder.oracle import LabelOracleEmbedder, class_embeddings

    names = ["floor", "wall", "ceiling", *(e.name for e in VOCABULARY)]
    classes = class_embeddings(names)
    texts = [(e.name, q) for e in VOCABULARY for q in e.queries]
    queries = LabelOracleEmbedder().embed_text([q for _, q in texts])
    cosine = queries @ classes.T
    for (name, text), row in zip(texts, cosine, strict=True):
        assert names[int(np.argmax(row))] == name, text


@pytest.mark.parametrize("style", PATH_STYLES)
def test_path_styles_stay_in_the_inner_room(style: str) -> None:
    rng = np.random.default_rng(3)
    for size in ((7.0, 5.0), (2.8, 10.0)):
        points = make_path(style, size, rng)
        assert len(points) >= 2
        for x, y in points:
            assert 0.8 - 1e-9 <= x <= size[0] - 0.8 + 1e-9
            assert 0.8 - 1e-9 <= y <= size[1] - 0.8 + 1e-9
        for a, b in zip(points, [*points[1:], points[0]], strict=True):
            assert a != b
    with pytest.raises(ScenarioError):
        make_path("spiral", (5.0, 5.0), rng)


def test_toml_round_trip_gives_the_same_scenario(tmp_path) -> None:
    for index in range(6):
        data = world_data(9, index)
        assert scenario_from_toml(scenario_toml(data, "a comment")) == parse_scenario(data)
    path = tmp_path / "w.toml"
    path.write_text(scenario_toml(world_data(9, 2)), "utf-8")
    assert load_scenario(path) == generate_world(9, 2)


def test_cli_generate_writes_loadable_worlds(tmp_path) -> None:
    out = subprocess.run([sys.executable, "-m", "crossmaps.cli", "scenarios", "generate",
                          "--seed", "4", "--count", "2", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120, check=True)
    paths = out.stdout.split()
    assert len(paths) == 2
    for index, path in enumerate(paths):
        assert load_scenario(path) == generate_world(4, index)
    bad = subprocess.run([sys.executable, "-m", "crossmaps.cli", "scenarios", "generate",
                          "--seed", "-1", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--seed" in bad.stderr


# ---------------------------------------------------------------------------------------------
# The scenario format's additions.

BASE: dict[str, Any] = {
    "name": "unit", "seed": 1, "world": {"size_m": [6.0, 5.0]},
    "rover": {"waypoints_m": [[1.0, 1.0], [5.0, 1.0], [5.0, 4.0], [1.0, 4.0]], "count": 2},
    "objects": [{"class": "crate", "center_m": [3.0, 2.5], "size_m": [0.6, 0.6, 0.6]},
                {"class": "plant", "center_m": [2.0, 2.5], "size_m": [0.4, 0.4, 1.0],
                 "shape": "cylinder"}],
    "events": [{"at_s": 5.0, "remove": "plant"},
               {"at_s": 3.0, "move": "crate", "to_m": [4.0, 2.5]}],
    "queries": [{"text": "a crate", "class": "crate"},
                {"text": "a unicorn", "class": "unicorn", "absent": True}],
}


def test_removal_events_absent_queries_and_fleet_size_parse() -> None:
    scenario = parse_scenario(BASE)
    assert scenario.rover.count == 2
    assert len(scenario.events) == 1 and len(scenario.removals) == 1
    assert [q.absent for q in scenario.queries] == [False, True]
    assert scenario.placed_objects(4.9)[1].present
    assert not scenario.placed_objects(5.0)[1].present
    assert "unicorn" not in scenario.class_names


@pytest.mark.parametrize(("change", "message"), [
    (lambda d: d["events"].append({"at_s": 1.0, "remove": "sofa"}), "no object of class"),
    (lambda d: d["events"].append({"at_s": 1.0, "remove": "plant"}), "removed only once"),
    (lambda d: d["events"].append({"at_s": 1.0, "remove": "plant", "move": "plant",
                                   "to_m": [1, 2]}), "either moves or removes"),
    (lambda d: d["queries"].append({"text": "x", "class": "crate", "absent": True}),
     "is in the scenario"),
    (lambda d: d["queries"].append({"text": "x", "class": "floor", "absent": True}),
     "is in the scenario"),
    (lambda d: d["queries"].append({"text": "x", "class": "crate", "absent": 1}),
     "true or false"),
    (lambda d: d["rover"].update(count=0), "rover.count"),
])
def test_bad_removals_absent_queries_and_counts_are_rejected(change, message) -> None:
    data = copy.deepcopy(BASE)
    change(data)
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(data)


def test_stale_after_move_looks_at_the_old_place_only() -> None:
    scenario = parse_scenario(BASE)
    res = 0.1
    crate, plant = scenario.class_names.index("crate"), scenario.class_names.index("plant")
    # Cells: one under the crate's old place (still crate), one under its new place, one under
    # the removed plant (now floor).
    cells = np.array([[30, 25], [40, 25], [20, 25]], np.int64)
    best = BestClasses(cells, np.array([crate, crate, 0]), np.ones(3))
    assert stale_after_move(scenario, best, res, end_s=10.0) == [True, False]
    best = BestClasses(cells, np.array([0, crate, plant]), np.ones(3))
    assert stale_after_move(scenario, best, res, end_s=10.0) == [False, True]
    # Before the removal happened only the move counts.
    assert stale_after_move(scenario, best, res, end_s=4.0) == [False]


# ---------------------------------------------------------------------------------------------
# Calibration.


def test_calibrated_probability_by_hand() -> None:
    calibration = TargetCalibration(bias=0.5, score_weight=2.0, confidence_weight=-1.0)
    # z = 0.5 + 2 * 0.25 - 1 * 0.5 = 0.5
    assert calibration.probability(0.25, 0.5) == pytest.approx(1.0 / (1.0 + math.exp(-0.5)))
    assert calibration.probability(-100.0, 0.0) == pytest.approx(0.0, abs=1e-40)
    assert calibration.found(0.5) and not calibration.found(0.4999)
    with pytest.raises(CalibrationError):
        TargetCalibration(bias=math.nan, score_weight=0.0, confidence_weight=0.0)
    with pytest.raises(CalibrationError):
        TargetCalibration.from_dict({"bias": 0, "score_weight": 0, "confidence_weight": 0,
                                     "slope": 1})


def test_fit_of_a_constant_feature_is_the_base_rate_logit() -> None:
    # Features all 0: only the bias moves, to logit(3/4) = ln 3.
    fitted = fit_calibration([0.0] * 4, [0.0] * 4, [True, True, True, False])
    assert fitted.bias == pytest.approx(math.log(3.0), abs=1e-8)
    assert fitted.score_weight == pytest.approx(0.0, abs=1e-12)


def test_fit_separates_high_from_low_scores() -> None:
    rng = np.random.default_rng(0)
    scores = np.r_[rng.normal(0.2, 0.05, 200), rng.normal(0.5, 0.05, 200)]
    correct = np.r_[np.zeros(200, bool), np.ones(200, bool)]
    fitted = fit_calibration(scores, np.full(400, 0.5), correct)
    assert fitted.probability(0.2, 0.5) < 0.05 < 0.95 < fitted.probability(0.5, 0.5)


def test_shipped_calibration_was_fitted_on_train() -> None:
    shipped = load_calibration()
    assert shipped.fitted_on.startswith("train:")
    assert shipped.score_weight > 0


# ---------------------------------------------------------------------------------------------
# The suite's summary on hand-built rows.


def _row(moves: int, top1: float, stale: int, events: int, adaptation: int | None,
         queries: list[dict[str, Any]]) -> dict[str, Any]:
    figures = {"ltm_top1": top1, "stm_top1": top1, "heatmap_ap": 0.5, "ltm_precision": 0.9,
               "ece": 0.1, "transient_promotions": 1, "adaptation_frames": adaptation,
               "moved_or_removed": events, "stale_after_move": stale, "seconds": 1.0,
               "queries": queries}
    return {"world": "w", "moves": moves, "fusions": {"crossmaps": figures,
                                                      "mean": dict(figures, ltm_top1=0.0)}}


def _q(absent: bool, probability: float | None, correct: bool) -> dict[str, Any]:
    return {"absent": absent, "probability": probability, "correct": correct,
            "score": None, "confidence": None, "agreement": None, "class": "x"}


def test_summary_figures_by_hand() -> None:
    rows = [
        _row(1, 1.0, 1, 2, 10, [_q(False, 0.9, True), _q(True, 0.7, False)]),
        _row(0, 0.5, 0, 0, None, [_q(False, 0.2, False), _q(True, 0.1, False)]),
        _row(1, 0.75, 0, 1, 30, [_q(False, None, False), _q(True, 0.3, False)]),
    ]
    summary = summarise(rows, threshold=0.5)
    assert summary["ltm_top1_mean"] == pytest.approx(0.75)
    # s = sqrt(((0.25)^2 + (0.25)^2 + 0) / 2) = 0.25; 1.96 * 0.25 / sqrt(3)
    assert summary["ltm_top1_ci95"] == pytest.approx(1.96 * 0.25 / math.sqrt(3))
    assert summary["transient_promotions"] == 3
    assert summary["adaptation_frames_median"] == 20
    assert summary["ltm_stale_after_move"] == pytest.approx(1 / 3)
    assert summary["absent_false_positive_rate"] == pytest.approx(1 / 3)
    assert summary["present_miss_rate"] == pytest.approx(2 / 3)
    # Two scored present queries and three absent ones; 0.9 right, 0.2, 0.7, 0.1, 0.3 wrong:
    # bins 9 (|1 - 0.9|), 2 (0.2), 7 (0.7), 1 (0.1), 3 (0.3): (0.1 + 0.2 + 0.7 + 0.1 + 0.3) / 5
    assert summary["target_ece"] == pytest.approx(1.4 / 5)
    assert summary["mean_ltm_top1_mean"] == 0.0
    assert ci95_half_width([1.0]) is None
    table = summary_table({"suite": "test", "summary": summary})
    assert "| test (3 worlds) | crossmaps | 0.75 |" in table


# ---------------------------------------------------------------------------------------------
# The suite end to end, on two shortened worlds.


def _short(index: int) -> Any:
    import dataclasses

    world = generate_world(11, index)
    return dataclasses.replace(world, rover=dataclasses.replace(world.rover,
                                                                laps=world.rover.laps / 3))


def _assert_same_rows(got: Any, want: Any, where: str = "rows") -> None:
    """The same structure and values, floats within 1e-4: a worker process and this one can
    compute the oracle's text embeddings a float32 step apart (this process may have made
    them before, on other torch threads), which moves a score in its 5th decimal."""
    if isinstance(want, float) and isinstance(got, float):
        assert math.isclose(got, want, rel_tol=0.0, abs_tol=1e-4), (where, got, want)
    elif isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), where
        for key in want:
            _assert_same_rows(got[key], want[key], f"{where}.{key}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            _assert_same_rows(g, w, f"{where}[{i}]")
    else:
        assert got == want, (where, got, want)


def _without_seconds(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = copy.deepcopy(rows)
    for row in out:
        for figures in row["fusions"].values():
            figures.pop("seconds")
    return out


def test_suite_rows_do_not_depend_on_jobs() -> None:
    from crossmaps.tools.suite import run_suite

    worlds = [_short(0), _short(2)]
    pooled = run_suite("train", jobs=2, worlds=worlds)
    alone = run_suite("train", jobs=1, worlds=worlds)
    assert [r["world"] for r in pooled["worlds"]] == [w.name for w in worlds]
    _assert_same_rows(_without_seconds(pooled["worlds"]), _without_seconds(alone["worlds"]))
    calibration = load_calibration()
    assert pooled["summary"] == summarise(pooled["worlds"], calibration.threshold) | {
        "found_threshold": calibration.threshold}
    for row in pooled["worlds"]:
        assert set(row["fusions"]) == {"crossmaps", "mean", "latest"}
        queries = row["fusions"]["crossmaps"]["queries"]
        assert sum(q["absent"] for q in queries) >= 2
        assert all(0.0 <= q["probability"] <= 1.0 for q in queries if q["score"] is not None)
        assert not any(q["correct"] for q in queries if q["absent"])


def test_balanced_threshold_minimises_the_worse_error_by_hand() -> None:
    from crossmaps.tools.suite import balanced_threshold

    # Absent at 0.2 and 0.6; present at 0.5, 0.7, 0.9 and one without a target.
    probabilities = [0.2, 0.6, 0.5, 0.7, 0.9, None]
    absent = [True, True, False, False, False, False]
    # t in (0.2, 0.5]: FP 1/2, miss 1/4; t in (0.6, 0.7]: FP 0, miss 2/4; the worse is 1/2
    # both ways; t in (0.5, 0.6] has FP 1/2 and miss 2/4; t <= 0.2: FP 1. The lowest worse
    # error, 1/2, first reached at t = 0.21.
    assert balanced_threshold(probabilities, absent) == pytest.approx(0.21)
    with pytest.raises(ValueError):
        balanced_threshold([0.5], [True])


def test_apply_calibration_recomputes_probabilities_and_summary() -> None:
    from crossmaps.tools.suite import apply_calibration

    q = {"absent": True, "probability": 0.9, "correct": False, "score": 0.5,
         "confidence": 1.0, "agreement": -2.0, "class": "x"}
    result = {"worlds": [_row(0, 1.0, 0, 0, None, [q, dict(q, agreement=None)])],
              "summary": {}}
    plain = TargetCalibration(bias=-1.0, score_weight=2.0, confidence_weight=-1.0,
                              threshold=0.3)
    out = apply_calibration(result, plain)
    # z = -1 + 2 * 0.5 - 1 = -1: p = 1 / (1 + e) = 0.269 < 0.3, so not a false positive.
    got = out["worlds"][0]["fusions"]["crossmaps"]["queries"][0]["probability"]
    assert got == pytest.approx(1.0 / (1.0 + math.e))
    assert out["summary"]["absent_false_positive_rate"] == 0.0
    assert result["worlds"][0]["fusions"]["crossmaps"]["queries"][0]["probability"] == 0.9
    # With the agreement: z = -1 + 2 * 0.5 - 1 + 0.5 * -2 = -2; a query without one takes the
    # fallback, z = 1 + 2 * 0.5 - 1 = 1.
    model = dataclasses.replace(plain, agreement_weight=0.5,
                                fallback=dataclasses.replace(plain, bias=1.0))
    out = apply_calibration(result, model)
    first, second = out["worlds"][0]["fusions"]["crossmaps"]["queries"]
    assert first["probability"] == pytest.approx(1.0 / (1.0 + math.exp(2.0)))
    assert second["probability"] == pytest.approx(1.0 / (1.0 + math.exp(-1.0)))
    assert out["summary"]["absent_false_positive_rate"] == 0.5


def test_cli_suite_refuses_to_fit_on_test() -> None:
    out = subprocess.run([sys.executable, "-m", "crossmaps.cli", "eval", "--suite", "test",
                          "--fit-calibration", "x.json"], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 2 and "fitted on train only" in out.stderr
