"""Router crashes under a live stream, and services started before their router (issue 9).

A real stack of processes on 127.0.0.1 (crossmaps.tools.faults starts it): the router is SIGKILLed
and restarted on its port five times while one simulated rover streams at real-time speed. No
service is restarted; traffic and the mapper's queryables must come back each time, every frame
must be fused or accounted for, and corrections published while the router is down (or just
after it is back) must reach the mapper through the advanced publisher/subscriber pair.
"""

from __future__ import annotations

import pytest

from crossmaps.tools.faults import run_router_restarts, run_start_order

pytestmark = pytest.mark.integration

RESTARTS = 5
FPS = 6.0  # small-clean's camera


@pytest.fixture(scope="module")
def restarts(tmp_path_factory: pytest.TempPathFactory):
    return run_router_restarts(restarts=RESTARTS, log_dir=tmp_path_factory.mktemp("router"))


def test_traffic_and_queries_resume_after_every_router_restart(restarts):
    assert restarts.router_restarts == RESTARTS
    assert restarts.service_exits == {}, "a service died instead of reconnecting"
    assert len(restarts.resume_s) == RESTARTS and all(r > 0 for r in restarts.resume_s)
    assert len(restarts.stats_answer_s) == RESTARTS
    assert restarts.score_answered == RESTARTS


def test_every_frame_is_fused_or_accounted_for(restarts):
    r = restarts
    # update events were recovered from the mapper's cache or counted as missed
    assert r.updates_distinct + r.updates_missed >= r.frames_fused
    # frames that never reached the map were sent during an outage or counted by a service
    assert r.frames_unexplained <= r.frames_counted
    assert r.frames_fused + r.frames_counted + r.frames_lost_in_outages >= r.frames_sent
    # an outage loses at most the frames sent while traffic was down (plus one in flight)
    outage_s = sum(r.resume_s) + RESTARTS * (0.5 + 0.4)
    assert r.frames_lost_in_outages <= FPS * outage_s + RESTARTS
    assert r.frames_fused >= 0.6 * r.frames_sent


def test_corrections_survive_router_restarts(restarts):
    assert restarts.corrections_published == 2
    assert restarts.corrections_applied == 2  # each exactly once, none lost
    assert restarts.corrections_missed == 0


def test_services_started_before_the_router_converge(tmp_path):
    report = run_start_order(log_dir=tmp_path)
    assert report.frames_fused >= report.frames_sent - 10  # the first may beat subscriptions
