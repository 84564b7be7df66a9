"""A lossy radio link between a rover and its base (issue 9): two network namespaces and a
userspace forwarder between them (crossmaps/lossylink.py; netem is not available here).

The forwarder alone: UDP datagrams each way arrive no sooner than the one-way delay, the seeded
loss drops exactly the packets its generator says (about 10 %), and a blackout drops
everything. Then the whole scenario: one simulated rover streams through 100 ms delay and 10 %
loss each way and a 15 s blackout; the bridge's puts stay short, every frame is fused or
accounted for, none is half-fused, the stream resumes without restarting anything, and the
mapper's stored map equals the map rebuilt offline from exactly the frames it fused.
"""

from __future__ import annotations

import os
import socket
import subprocess
import threading
import time

import pytest

from crossmaps.tools.lossylink import (
    BASE_IP,
    DIRECTIONS,
    ROVER_IP,
    LinkConfig,
    LossyLink,
    loss_pattern,
    remove_stale_namespaces,
    run_lossy_link,
    socket_in,
    unavailable_reason,
)

REASON = unavailable_reason()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"no lossy link here: {REASON}")

PACKETS = 600
SPACING_S = 0.002
PORT = 40_000


def _exchange(net: LossyLink, packets: int) -> dict[str, dict[int, float]]:
    """Send `packets` numbered datagrams each way at once; per direction, seq -> one-way
    delay (seconds) of each that arrived within a second of the last send."""
    ends = {"rover_to_base": (net.rover_netns, net.base_netns, BASE_IP),
            "base_to_rover": (net.base_netns, net.rover_netns, ROVER_IP)}
    received: dict[str, dict[int, float]] = {d: {} for d in DIRECTIONS}
    receivers, senders = [], []
    for direction, (src_ns, dst_ns, dst_ip) in ends.items():
        rx = socket_in(dst_ns)
        rx.bind((dst_ip, PORT))
        rx.settimeout(0.2)
        tx = socket_in(src_ns)
        receivers.append((direction, rx))
        senders.append((tx, dst_ip))
    done = threading.Event()

    def receive(direction: str, rx: socket.socket) -> None:
        while not done.is_set():
            try:
                data = rx.recv(64)
            except TimeoutError:
                continue
            seq, sent = data.decode().split()
            received[direction][int(seq)] = time.monotonic() - float(sent)

    threads = [threading.Thread(target=receive, args=r) for r in receivers]
    for t in threads:
        t.start()
    for seq in range(packets):
        for tx, dst_ip in senders:
            tx.sendto(f"{seq} {time.monotonic()!r}".encode(), (dst_ip, PORT))
        time.sleep(SPACING_S)
    time.sleep(net.config.one_way_delay_s + 1.0)
    done.set()
    for t in threads:
        t.join()
    for _, sock in receivers:
        sock.close()
    for tx, _ in senders:
        tx.close()
    return received


def test_forwarder_delays_loses_as_seeded_and_blacks_out(tmp_path):
    config = LinkConfig(one_way_delay_s=0.1, loss_fraction=0.1, seed=7)
    with LossyLink(config, log_dir=tmp_path) as net:
        received = _exchange(net, PACKETS)
        stats = net.control.stats()
        for direction in DIRECTIONS:
            got = received[direction]
            lost = {i for i, drop in enumerate(loss_pattern(config, direction, PACKETS)) if drop}
            counts = getattr(stats, direction)
            assert counts.packets_in == PACKETS, "traffic other than the test's crossed the link"
            # the seeded generator decides, packet by packet
            assert set(got) == set(range(PACKETS)) - lost
            assert counts.packets_lost == len(lost)
            assert counts.packets_delivered == len(got)
            assert 0.06 * PACKETS <= len(lost) <= 0.14 * PACKETS
            delays = sorted(got.values())
            assert delays[0] >= config.one_way_delay_s
            assert delays[len(delays) // 2] < config.one_way_delay_s + 0.1

        net.control.blackout(True)
        during = _exchange(net, 100)
        after_blackout = net.control.stats()
        assert during == {d: {} for d in DIRECTIONS}
        for direction in DIRECTIONS:
            before, now = getattr(stats, direction), getattr(after_blackout, direction)
            assert now.packets_blacked_out - before.packets_blacked_out == 100
            assert now.packets_delivered == before.packets_delivered

        net.control.blackout(False)
        healed = _exchange(net, 100)
        assert all(len(healed[d]) >= 70 for d in DIRECTIONS)
    assert net.rover_netns not in _netns_list() and net.base_netns not in _netns_list()


def _netns_list() -> str:
    return subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout


def test_stale_namespaces_of_dead_harnesses_are_removed():
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale, live = f"cm-rover-{dead.pid}-1", f"cm-base-{os.getpid()}-999"
    for name in (stale, live):
        subprocess.run(["ip", "netns", "add", name], check=True)
    try:
        removed = remove_stale_namespaces()
        assert stale in removed and stale not in _netns_list()
        assert live not in removed and live in _netns_list()
    finally:
        for name in (stale, live):
            subprocess.run(["ip", "netns", "del", name], capture_output=True)


@pytest.mark.integration
def test_stream_survives_a_lossy_link_and_a_blackout(tmp_path):
    r = run_lossy_link(speed=1.25, lossy_s=6.0, blackout_s=15.0, log_dir=tmp_path)
    assert r.service_exits == {}, "a service died instead of riding out the blackout"
    assert r.bridge_exit == 0
    # the link really was lossy and really went dark
    assert r.link_stats.rover_to_base.packets_lost > 0
    assert r.link_stats.base_to_rover.packets_lost > 0
    assert r.link_stats.rover_to_base.packets_blacked_out > 0
    assert r.blackout_s >= 15.0
    # the bridge never blocks: a put that waited on the link would last seconds in the blackout
    assert r.max_put_ms < 1000.0
    # every frame is fused, dropped on the rover's side of the link, or counted by the mapper
    assert 0 < r.frames_fused < r.frames_sent
    assert r.frames_unexplained == 0
    assert r.half_fused == 0
    # the stream came back after the blackout without a restart
    assert r.resume_after_blackout_s > 0
    assert r.fresh_after_blackout_s > 0
    # the map is exactly what the fused frames make
    assert r.tiles_reencoded_equal == r.frames_fused
    assert r.map_cells > 0
    assert r.map_equal, f"stored map differs from the rebuild by {r.map_max_abs_diff}"
