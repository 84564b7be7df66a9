"""`crossmaps bench`: --quick runs small and says so; a bench that cannot run here exits 77 with
its reason; a missing data folder is an error in words."""

from __future__ import annotations

import json

import pytest

from crossmaps import cli


def test_quick_sets_the_bench_small_and_marks_its_json(capsys) -> None:
    assert cli.main(["bench", "render", "--frames", "100", "--json", "--quick"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["quick"] is True and result["frames"] == cli.BENCH_QUICK["render"]["frames"]
    # render times frames and has no probe of its own: the runner adds the machine's speed
    assert isinstance(result["machine_probe_ms"], float) and result["machine_probe_ms"] > 0


def test_every_bench_has_quick_settings_it_accepts() -> None:
    parser = cli.build_parser()
    for name in cli.BENCHES:
        args = parser.parse_args(["bench", name])
        assert set(cli.BENCH_QUICK[name]) <= set(vars(args)), name


def test_a_bench_that_cannot_run_here_says_why(monkeypatch, capsys) -> None:
    from crossmaps.tools import lossylink

    monkeypatch.setattr(lossylink, "unavailable_reason", lambda: "no /dev/net/tun")
    assert cli.main(["bench", "lossy-link", "--json", "--quick"]) == cli.BENCH_SKIPPED == 77
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "skipped: the lossy link cannot be built here: no /dev/net/tun" in captured.err


def test_a_missing_tum_folder_is_an_error_in_words(tmp_path, capsys) -> None:
    assert cli.main(["bench", "fusion", "--tum", str(tmp_path), "--json"]) == 2
    assert f"{tmp_path}: not a TUM RGB-D folder (no depth.txt)" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["fusion", "persistence"])
def test_the_shipped_frames_are_the_default(name: str) -> None:
    from crossmaps.bench.mapping import DEFAULT_TUM, tum_root

    assert tum_root(None) == DEFAULT_TUM and (DEFAULT_TUM / "README.md").is_file()
    assert len(list((DEFAULT_TUM / "depth").glob("*.png"))) == 30
    assert cli.build_parser().parse_args(["bench", name]).tum is None
