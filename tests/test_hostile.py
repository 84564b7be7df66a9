"""Hostile payloads for every wire message type (lying headers, cross-type payloads, nesting and
amplification bombs) under a memory bound, and Zenoh's own size limit on a real session pair.

tests/test_wire.py already fuzzes random bytes, truncations, field mutations and byte flips;
this file adds the header attacks for all of `wire.MESSAGE_TYPES` and the memory bound. The
number of examples is CROSSMAPS_FUZZ_EXAMPLES (default 300); the bench runs 100,000.
"""

from __future__ import annotations

import os
import random
import threading
import time
import tracemalloc

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crossmaps.shared import wire
from crossmaps.shared.transport import MAX_MESSAGE_SIZE_BYTES, ZenohFlags, open_session, run_router
from crossmaps.tools.faults import (
    HOSTILE_KINDS,
    check_hostile,
    hostile_payload,
    memory_bound_bytes,
    run_fuzz,
    sample_messages,
)
from crossmaps.tools.procs import free_port

EXAMPLES = int(os.environ.get("CROSSMAPS_FUZZ_EXAMPLES", "300"))
SEEDS = sample_messages()
PAYLOADS = {type(m): wire.encode(m) for m in SEEDS}
TYPES = list(wire.MESSAGE_TYPES.values())


def test_every_message_type_is_fuzzed_and_round_trips():
    assert set(PAYLOADS) == set(TYPES)
    for kind, payload in PAYLOADS.items():
        assert check_hostile(payload, kind) == "accepted"


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(index=st.integers(0, len(TYPES) - 1), kind=st.sampled_from(HOSTILE_KINDS),
       seed=st.integers(0, 2**32 - 1))
def test_hostile_payloads_are_refused_within_the_memory_bound(index, kind, seed):
    expected = TYPES[index]
    rng = random.Random(seed)
    other = PAYLOADS[TYPES[(index + 1 + rng.randrange(len(TYPES) - 1)) % len(TYPES)]]
    payload = hostile_payload(rng, kind, PAYLOADS[expected], other)
    tracemalloc.start()
    try:
        outcome = check_hostile(payload, expected)  # AssertionError on a broken contract
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= memory_bound_bytes(len(payload)), (kind, expected.TYPE, peak)
    if kind in ("length_bomb", "deep_nesting", "amplification", "other_type", "trailing"):
        assert outcome != "accepted", (kind, expected.TYPE)


def test_bulk_fuzz_never_crashes():
    report = run_fuzz(count=3 * len(TYPES) * len(HOSTILE_KINDS), seed=3, timing_samples=0)
    assert report.crashes == 0 and report.peak_over_bound == 0
    assert sum(report.refused.values()) + report.accepted == report.payloads_fuzzed
    assert report.refused.get("too_large", 0) > 0 and report.refused.get("msgpack", 0) > 0


@pytest.fixture
def router_endpoint():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    thread = threading.Thread(target=run_router, args=([endpoint],), kwargs={"stop": stop},
                              daemon=True)
    thread.start()
    time.sleep(0.5)
    yield endpoint
    stop.set()
    thread.join(5)


def test_zenoh_drops_messages_over_our_max_message_size(router_endpoint):
    flags = ZenohFlags(connect=(router_endpoint,))
    sizes: list[int] = []
    with open_session(flags) as sub_session, open_session(flags) as pub_session:
        subscriber = sub_session.declare_subscriber(
            "crossmaps/test/size", lambda s: sizes.append(len(s.payload.to_bytes())))
        # The router learns of the subscriber asynchronously; probe until it routes to it,
        # so a slow machine cannot turn a late declaration into a "lost" 1 MiB message.
        probe_size = 7
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and probe_size not in sizes:
            pub_session.put("crossmaps/test/size", b"\x00" * probe_size)
            time.sleep(0.1)
        assert probe_size in sizes, "the subscriber never became reachable through the router"
        big = MAX_MESSAGE_SIZE_BYTES + 1024 * 1024  # 17 MiB
        for size in (1024 * 1024, big, 1024):
            # BLOCK: under load a dropping put can lose a 1 MiB message to congestion, which
            # is not what this test is about.
            pub_session.put("crossmaps/test/size", b"\x00" * size,
                            congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + (3.0 if size == big else 10.0)
            while time.monotonic() < deadline and size not in sizes:
                time.sleep(0.05)
        subscriber.undeclare()
    assert 1024 * 1024 in sizes, "a 1 MiB message must arrive"
    assert big not in sizes, "a 17 MiB message must be dropped"
    assert 1024 in sizes, "the link must survive the oversized message"
