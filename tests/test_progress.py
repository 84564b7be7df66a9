"""Progress bars: drawn on a terminal, never into a pipe or a log, never with --quiet."""

from __future__ import annotations

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios

import pytest

from crossmaps.shared.progress import QUIET_ENV, progress, progress_enabled


def _stderr_of(argv: list[str], env: dict[str, str], terminal: bool) -> str:
    """What a process writes to stderr, a pseudo-terminal or a pipe."""
    if not terminal:
        done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        return done.stderr
    leader, follower = pty.openpty()
    # A terminal of 24 x 100 characters (a new pseudo-terminal is 0 x 0: no room for a bar).
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=follower)
    os.close(follower)
    chunks = []
    while True:
        try:
            data = os.read(leader, 4096)
        except OSError:  # the process closed its end
            break
        if not data:
            break
        chunks.append(data)
    assert proc.wait(120) == 0
    os.close(leader)
    return b"".join(chunks).decode(errors="replace")


COUNT = [sys.executable, "-c", "import time\n"
         "from crossmaps.shared.progress import progress\n"
         "for _ in progress(range(5), desc='counting', unit='step', mininterval=0):\n"
         "    time.sleep(0.05)\n"]


@pytest.mark.parametrize(("terminal", "quiet", "drawn"), [
    (True, False, True), (True, True, False), (False, False, False)])
def test_a_bar_only_on_a_terminal_and_not_quiet(terminal: bool, quiet: bool, drawn: bool):
    env = {k: v for k, v in os.environ.items() if k != QUIET_ENV}
    if quiet:
        env[QUIET_ENV] = "1"
    text = _stderr_of(COUNT, env, terminal)
    assert ("counting" in text and "5/5" in text) is drawn, text


def test_cli_quiet_before_or_after_the_subcommand():
    env = {k: v for k, v in os.environ.items() if k != QUIET_ENV}
    argv = [sys.executable, "-m", "crossmaps.cli", "bench", "render", "--quick", "--json"]
    assert "bench render" in _stderr_of(argv, env, terminal=True)
    for quiet in ([*argv, "--quiet"], [*argv[:3], "--quiet", *argv[3:]]):
        assert "bench render" not in _stderr_of(quiet, env, terminal=True), quiet


def test_pytest_itself_draws_no_bar():
    assert not progress_enabled()  # stderr is captured here, not a terminal
    assert progress(range(3)).disable


def test_the_text_models_loading_bar_stays_out_of_a_log():
    """sentence-transformers draws its own "Loading weights" bar, terminal or not."""
    env = {k: v for k, v in os.environ.items() if k not in (QUIET_ENV,
                                                            "HF_HUB_DISABLE_PROGRESS_BARS")}
    code = ("from crossmaps.services.encoder.oracle import LabelOracleEmbedder\n"
            "LabelOracleEmbedder().embed_text(['a chair'])\n")
    assert "Loading weights" not in _stderr_of([sys.executable, "-c", code], env, False)
