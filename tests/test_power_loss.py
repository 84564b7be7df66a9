"""Power loss of the map file: the production MapStore (WAL, synchronous FULL, one writer) over
a crash VFS that keeps a random prefix of the writes since each file's last fsync."""

from __future__ import annotations

import random

import apsw
import pytest

from crossmaps.tools.crashvfs import CrashVFS, PowerCutError, run_power_losses

POWER_LOSSES = 30


def test_the_crash_vfs_keeps_synced_writes_and_loses_unsynced_ones(tmp_path):
    vfs = CrashVFS("crossmaps-crash-unit")
    db = apsw.Connection(str(tmp_path / "t.db"), vfs=vfs.name)
    for sql in ("PRAGMA journal_mode=DELETE", "PRAGMA synchronous=FULL", "CREATE TABLE t(x)"):
        db.execute(sql).fetchall()
    db.execute("INSERT INTO t VALUES (1)")  # synced by its commit
    db.execute("PRAGMA synchronous=OFF")
    db.execute("INSERT INTO t VALUES (2)")  # never synced
    vfs.power_cut()
    with pytest.raises((apsw.Error, PowerCutError)):
        db.execute("INSERT INTO t VALUES (3)")
    db.close()
    undone = vfs.lose_unsynced(random.Random(0))  # seed 0 keeps none of the 1-op tail
    survivors = [r[0] for r in apsw.Connection(str(tmp_path / "t.db")).execute(
        "SELECT x FROM t ORDER BY x")]
    assert undone >= 1
    assert survivors[0] == 1 and 3 not in survivors


def test_production_settings_survive_power_losses(tmp_path):
    report = run_power_losses(POWER_LOSSES, seed=9, directory=tmp_path)
    assert report.trials == POWER_LOSSES
    assert report.corrupt == 0
    assert report.lost_acknowledged == 0
    assert report.partial == 0
    assert report.max_rounds_lost <= 1  # only the commit in flight at the cut
    assert report.cuts_mid_commit >= 3 and report.operations_undone > 0  # the cuts did bite


def test_without_fsync_the_same_cuts_lose_commits(tmp_path):
    """The control: synchronous=OFF under the same VFS loses or damages (so the VFS can tell)."""
    report = run_power_losses(10, seed=1, synchronous="OFF", directory=tmp_path)
    assert report.corrupt + report.lost_acknowledged > 0
