"""Every frame counted exactly once: the account of `tools/accounting.py` for each way a frame
is lost, against hand-counted fleets."""

from __future__ import annotations

import pytest

from crossmaps.tools.accounting import (
    MAPPER_FRAME_LOSSES,
    MAPPER_JOINED_LOSSES,
    account_frames,
    settle,
)


@pytest.mark.parametrize("reason", [r for r in MAPPER_FRAME_LOSSES
                                    if r not in MAPPER_JOINED_LOSSES])
def test_a_frame_lost_in_the_join_is_counted_once(reason: str) -> None:
    # 10 sent, 7 joined and fused, 3 lost in the join; the encoder dropped 2 of their tiles
    # (the double count: superseded at the encoder *and* orphaned at the mapper).
    account = account_frames(10, 7, {"join.joined": 7, reason: 3},
                             [{"drop.superseded": 2, "frames_encoded": 8}])
    assert account.dropped == {f"mapper.{reason}": 3}
    assert account.causes == {"encoder.drop.superseded": 2}
    assert account.unaccounted == 0


@pytest.mark.parametrize("reason", MAPPER_JOINED_LOSSES)
def test_a_joined_frame_not_fused_is_counted_once(reason: str) -> None:
    account = account_frames(10, 9, {"join.joined": 10, reason: 1}, [])
    assert account.dropped == {f"mapper.{reason}": 1} and account.unaccounted == 0


def test_frames_that_never_reached_the_mapper_are_transport_losses() -> None:
    account = account_frames(12, 6, {"join.joined": 6, "join.orphan_frame": 2}, [{}, {}])
    assert account.dropped == {"mapper.join.orphan_frame": 2, "transport.not_received": 4}
    assert account.unaccounted == 0


def test_several_encoders_causes_add_up() -> None:
    account = account_frames(5, 5, {"join.joined": 5}, [{"drop.overloaded": 1},
                                                         {"drop.overloaded": 2}])
    assert account.causes == {"encoder.drop.overloaded": 3} and account.dropped == {}


def test_a_count_that_is_off_shows_as_unaccounted() -> None:
    # A frame both fused and counted orphaned: -1; a joined frame neither fused nor counted: +1.
    assert account_frames(10, 10, {"join.joined": 10, "join.orphan_frame": 1},
                          []).unaccounted == -1
    assert account_frames(10, 9, {"join.joined": 10}, []).unaccounted == 1


def test_the_line_adds_up() -> None:
    line = account_frames(10, 7, {"join.joined": 7, "join.orphan_frame": 3},
                          [{"drop.superseded": 3}]).line()
    assert line == ("frames: 10 sent = 7 fused + 3 dropped (mapper.join.orphan_frame 3) + 0 "
                    "unaccounted; encoder drops behind them: encoder.drop.superseded 3")


def test_settle_waits_until_the_mapper_holds_nothing() -> None:
    readings = iter([{"join_pending": 2, "queue": 0}, {"join_pending": 0, "queue": 1},
                     {"join_pending": 0, "queue": 0, "join.joined": 4}])
    assert settle(lambda: next(readings), period_s=0.0) == {
        "join_pending": 0, "queue": 0, "join.joined": 4}
