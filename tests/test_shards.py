"""The shard ownership rule (`shared/shards.py`): stable weights, rendezvous, the table."""

from __future__ import annotations

import hashlib
import itertools
import subprocess
import sys

import numpy as np
import pytest

from crossmaps.shared.shards import (
    Membership,
    Ownership,
    ShardConfig,
    ShardError,
    parse_table,
    rendezvous_owner,
    shard_of_alive_key,
    weight,
)


def test_weight_is_blake2b_of_the_spelled_out_bytes() -> None:
    # "a", a zero byte, then rx = 1 and ry = -1 as little-endian int64, by hand.
    data = b"a\x00" + bytes([1, 0, 0, 0, 0, 0, 0, 0]) + bytes([0xFF] * 8)
    expected = int.from_bytes(hashlib.blake2b(data, digest_size=8).digest(), "little")
    assert weight("a", (1, -1)) == expected


def test_weights_are_pinned_across_processes() -> None:
    # Literal values: a change of the hash (or Python's salted hash()) would move every region.
    assert weight("a", (0, 0)) == 16417096793951574123
    assert weight("b", (0, 0)) == 15916723399370324318
    assert weight("c", (0, 0)) == 16768649195315087267
    code = ("from crossmaps.shared.shards import weight; "
            "print(weight('a', (0, 0)), weight('c', (1, 0)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={"PYTHONHASHSEED": "12345"})
    assert out.stdout.split() == ["16417096793951574123", "14810719174194791885"]


def test_rendezvous_picks_the_highest_weight_by_hand() -> None:
    # Region (0, 0): a 16417..., b 15916..., c 16768... -> c; without c, a.
    assert rendezvous_owner(["a", "b", "c"], (0, 0)) == "c"
    assert rendezvous_owner(["a", "b"], (0, 0)) == "a"
    # Region (1, 0): a 1221..., b 2898..., c 14810... -> c; without c, b.
    assert rendezvous_owner(["c", "b", "a"], (1, 0)) == "c"
    assert rendezvous_owner(["a", "b"], (1, 0)) == "b"
    # Region (-1, 2): a 6469..., b 7141..., c 4775... -> b with or without c.
    assert rendezvous_owner(["a", "b", "c"], (-1, 2)) == "b"
    with pytest.raises(ShardError):
        rendezvous_owner([], (0, 0))


def test_leaving_moves_only_the_leavers_regions_and_joining_only_the_joiners() -> None:
    regions = list(itertools.product(range(-8, 8), range(-8, 8)))
    three = Ownership(["a", "b", "c"], 128)
    two = Ownership(["a", "b"], 128)
    four = Ownership(["a", "b", "c", "d"], 128)
    moved_on_leave = [r for r in regions if three.owner(r) != two.owner(r)]
    assert moved_on_leave and all(three.owner(r) == "c" for r in moved_on_leave)
    assert all(two.owner(r) in ("a", "b") for r in regions)
    moved_on_join = [r for r in regions if three.owner(r) != four.owner(r)]
    assert moved_on_join and all(four.owner(r) == "d" for r in moved_on_join)
    # Balance: 256 regions over 3 shards, each far from empty.
    counts = {s: sum(three.owner(r) == s for r in regions) for s in "abc"}
    assert min(counts.values()) > 256 / 3 * 0.7, counts


def test_live_set_owners_by_hand() -> None:
    """The weights of test_rendezvous_picks_the_highest_weight_by_hand: with a, b and c live,
    (0, 0) and (1, 0) are c's and (-1, 2) b's; c's token goes: (0, 0) to a (a 16417... over
    b 15916...), (1, 0) to b (2898... over 1221...), (-1, 2) stays b's: only c's regions
    move, each to its second-highest shard. c back (its hold passed): as before."""
    clock = [0.0]
    members = Membership(["a", "b", "c"], hold_s=2.0, clock=lambda: clock[0])
    for shard in "abc":
        members.present(shard)  # first seen: counts at once
    regions = [(0, 0), (1, 0), (-1, 2)]

    def owners() -> list[str]:
        return [Ownership(members.live(), 128).owner(r) for r in regions]

    assert owners() == ["c", "c", "b"]
    clock[0] = 1.0
    members.gone("c")
    assert members.live() == {"a", "b"} and owners() == ["a", "b", "b"]
    clock[0] = 5.0
    members.present("c")  # back: counts from 7.0
    assert owners() == ["a", "b", "b"]
    clock[0] = 6.99
    assert owners() == ["a", "b", "b"]
    clock[0] = 7.0
    assert owners() == ["c", "c", "b"]
    assert members.counters() == {"shard.departures": 1, "shard.returns": 1,
                                  "shard.unknown_tokens": 0}


def test_a_blinking_token_moves_its_regions_away_once_and_back_once() -> None:
    clock = [0.0]
    members = Membership(["a", "b", "c"], hold_s=2.0, clock=lambda: clock[0])
    for shard in "abc":
        members.present(shard)
    live = []
    # c blinks every 0.5 s for 3 s (a frame each 0.1 s), then holds its token.
    for step in range(60):
        clock[0] = step * 0.1
        if step <= 30 and step % 5 == 0 and step:
            (members.gone if (step // 5) % 2 else members.present)("c")
        live.append("c" in members.live())
    changes = sum(a != b for a, b in itertools.pairwise(live))
    # Gone at 0.5 s; present again at 1.0, 2.0 and 3.0 s, each time restarting the hold:
    # back at 3.0 + 2.0 s, not before. One move away, one back.
    assert changes == 2
    assert live.index(False) == 5 and live[49] is False and live[50] is True
    # A present token reported again (a history replaying it) does not restart the hold.
    clock[0] = 10.0
    members.present("c")
    assert "c" in members.live()


def test_own_shard_always_counts_and_unknown_tokens_are_ignored() -> None:
    members = Membership(["a", "b"], hold_s=2.0, own="a", clock=lambda: 0.0)
    assert members.live() == {"a"}  # nobody seen yet: a shard alone owns all
    members.gone("a")
    members.present("z")
    assert members.live() == {"a"} and members.counters()["shard.unknown_tokens"] == 1
    members.present("b")
    assert members.live() == {"a", "b"}
    assert shard_of_alive_key("crossmaps/mapper/b/alive") == "b"
    assert shard_of_alive_key("site2/crossmaps/mapper/shard0/alive") == "shard0"
    assert shard_of_alive_key("crossmaps/mapper/alive") is None
    assert shard_of_alive_key("crossmaps/encoder/e/alive") is None
    with pytest.raises(ShardError):
        ShardConfig(shard_ids=("a", "b"), rejoin_hold_s=-1.0)


def test_cells_map_to_regions_by_floor_division() -> None:
    own = Ownership(["a", "b", "c"], 128)
    cells = np.array([[0, 0], [127, 127], [128, 0], [-1, 0], [-128, -129]])
    assert own.regions_of(cells).tolist() == [[0, 0], [0, 0], [1, 0], [-1, 0], [-1, -2]]
    mask = own.mask(cells, "c")
    # (0, 0) and (1, 0) are c's (above); (-1, 0) and (-1, -2) by their weights.
    assert mask.tolist() == [True, True, True, own.owner((-1, 0)) == "c",
                             own.owner((-1, -2)) == "c"]
    assert sum(own.mask(cells, s).astype(int) for s in "abc").tolist() == [1] * 5
    assert own.region_box_m((1, -1), 0.1) == pytest.approx((12.8, -12.8, 25.6, 0.0))


def test_the_static_table_wins_and_falls_back_when_its_shard_is_gone() -> None:
    table = parse_table({"0,0": "a", "-1,2": "c"})
    assert table == {(0, 0): "a", (-1, 2): "c"}
    own = Ownership(["a", "b", "c"], 128, table)
    assert own.owner((0, 0)) == "a"  # rendezvous says c
    assert own.owner((-1, 2)) == "c"  # rendezvous says b
    assert own.owner((1, 0)) == "c"
    without_c = Ownership(["a", "b"], 128, table)
    assert without_c.owner((-1, 2)) == "b"
    with pytest.raises(ShardError):
        parse_table({"0;0": "a"})
    with pytest.raises(ShardError):
        ShardConfig(shard_ids=("a", "b"), table={"0,0": "z"})


def test_config_checks() -> None:
    assert not ShardConfig().sharded
    assert ShardConfig(shard_ids=("a", "b")).sharded
    for bad in [(), ("a", "a"), ("a/b",), ("",)]:
        with pytest.raises(ShardError):
            ShardConfig(shard_ids=bad)
    with pytest.raises(ShardError):
        ShardConfig(region_chunks=0)
    own = Ownership.from_config(ShardConfig(shard_ids=("a", "b", "c")), 32, live=["a", "b"])
    assert own.shards == ("a", "b") and own.region_cells == 128


def test_the_deployed_shard_settings_load() -> None:
    """deploy/hosts/shard-host.env's mapper options parse and mapper-shards.toml gives the
    shard set and table every shard host shares."""
    import shlex
    from pathlib import Path

    from crossmaps.cli import build_parser
    from crossmaps.services.mapper.config import load_mapper_config

    deploy = Path(__file__).parents[1] / "deploy" / "hosts"
    env = dict(line.split("=", 1) for line in (deploy / "shard-host.env").read_text()
               .splitlines() if line and not line.startswith("#"))
    args = build_parser().parse_args(["mapper", "--connect", env["CROSSMAPS_CONNECT"],
                                      *shlex.split(env["CROSSMAPS_MAPPER_OPTS"])])
    config = load_mapper_config(deploy / "mapper-shards.toml", shard_id=args.shard_id)
    assert config.shard_id == "shard1"
    assert config.shards.shard_ids == ("shard0", "shard1")
    assert (config.shard_history_frames, config.shard_replay_frames) == (128, 512)
    own = Ownership.from_config(config.shards, config.mapping.fusion.chunk_cells)
    assert own.region_cells == 128 and own.owner((0, 0)) == "shard0"


@pytest.mark.parametrize("region_cells", [128, 96])
@pytest.mark.parametrize("spread", [300, 10**7])
def test_mask_equals_the_owner_of_each_cell(region_cells: int, spread: int) -> None:
    """The table lookup (dense cells) and the distinct regions (scattered ones) against the
    owner of each cell's region, floor-divided by hand."""
    rng = np.random.default_rng(region_cells + spread)
    cells = rng.integers(-spread, spread, size=(5000, 2))
    own = Ownership(["a", "b", "c"], region_cells)
    for shard in "abc":
        want = [own.owner((x // region_cells, y // region_cells)) == shard
                for x, y in cells.tolist()]
        assert own.mask(cells, shard).tolist() == want
