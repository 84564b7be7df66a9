"""`crossmaps up` as a new user runs it: a service that cannot start ends the stack at once, with
its reason."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration
TUM_DIR = Path(__file__).parents[1] / "crossmaps" / "bench" / "data" / "tum-fr1-xyz-30"


def test_up_reports_a_service_that_fails_to_start(tmp_path: Path) -> None:
    # Before, `up` waited its whole start-up timeout (120 s) and then said only that the
    # encoder had not come up; the subprocess timeout here is shorter than that.
    done = subprocess.run(
        [sys.executable, "-m", "crossmaps.cli", "up", "--source", f"tum:{TUM_DIR}",
         "--encoder", "open_clip", "--embedder-option", "model=ViT-S-32",
         "--embedder-option", "pretrained=no-such-tag", "--http", "", "--exit-when-done"],
        capture_output=True, text=True, timeout=90, cwd=tmp_path)
    assert done.returncode == 1, done.stderr[-3000:]
    report = done.stderr[done.stderr.index("encoder exited with status 2; its last lines:"):]
    assert "pretrained='no-such-tag' is neither a tag of ViT-S-32" in report
    assert "stopping the stack" in report
    assert "did not come up" not in done.stderr
    assert "did not stop; killing it" not in done.stderr
