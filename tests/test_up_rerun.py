"""`crossmaps up --rerun FILE`: the whole stack as processes records the live map, and the
recording loads back with rerun-sdk with every entity: each rover's track and pose, the LTM's
landmarks, each of the scenario's questions' heatmap and targets."""

from __future__ import annotations

import subprocess
import sys

import pytest

from crossmaps.shared.sim.scenario import load_scenario
from crossmaps.tools.recording import read_entities

pytestmark = pytest.mark.integration


def test_up_records_the_live_map_for_rerun(tmp_path) -> None:
    path = tmp_path / "live.rrd"
    done = subprocess.run(
        [sys.executable, "-m", "crossmaps.cli", "--log-level", "warning", "up", "--scenario",
         "small-clean", "--rovers", "2", "--speed", "max", "--http", "", "--exit-when-done",
         "--rerun", str(path)], capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "'a chair'" in done.stdout  # up's own report of the answers
    entities = read_entities(path)
    for rover in ("rover0", "rover1"):
        track = entities[f"/map/rovers/{rover}/track"]
        assert track["LineStrips2D:strips"] >= 1
        pose = entities[f"/map/rovers/{rover}/pose"]
        assert pose["Points2D:positions"] == pose["Arrows2D:vectors"] >= 1
    assert entities["/map/landmarks"]["Points2D:positions"] > 100
    for spec in load_scenario("small-clean").queries:
        name = spec.text.replace(" ", "\\ ")
        assert entities[f"/map/heatmap/ltm/{name}"]["Image:buffer"] == 1
        assert 1 <= entities[f"/map/targets/ltm/{name}"]["Points2D:positions"] <= 5
