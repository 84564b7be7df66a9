"""`crossmaps bench soak`: the stack under a steady fleet load for minutes, watching its memory.

A router, the mapper and a label-oracle encoder run as processes (as deployed) while N simulated
rovers stream a scenario in real time, lap after lap: a bridge exits at the end of its scenario
and is started again as the same rover (a rover rebooting; its frame numbers start over). Every
`sample_period_s` the bench asks every service for its health (MapClient.health(): counters and
rss_mb) and reads the router's resident memory from /proc (the router has no health queryable).

Memory is judged after warm-up (the first `warmup_fraction` of the run: the map fills its cells
during the first lap, caches reach their bounds, the allocator settles): `rss_mb_start` is the
mean of the first `window_samples` samples after warm-up, `rss_mb_end` the mean of the last
`window_samples`, `growth_percent` their relative difference; `growth_mb_per_min` is the slope
of a least-squares line through every sample after warm-up, and `rss_mb_series` holds every
(elapsed_s, rss_mb) sample, to tell a plateau from a leak. The target is growth <= 5 %.

RSS counts the shared memory a process has touched, and with Zenoh's shared-memory transport
every restarted bridge brings new SHM segments that the router, the encoder and the mapper map
as they read its frames. So for the router, the mapper and the encoder (local processes) the
bench also reads /proc: `anon_*` is private memory (the heap: a leak shows there), `shmem_*`
the SHM pages. `shared_memory=False` runs the stack without SHM, as with remote rovers.

When the time is up no bridge is restarted and the running laps finish, so every frame sent is
in a whole lap: frames_sent = laps x frames per lap, and the mapper's counters say how many were
fused and why the others were dropped.
"""

from __future__ import annotations

import logging
import re
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from crossmaps.shared.client import MapClient
from crossmaps.shared.transport import ZenohFlags, open_session
from crossmaps.tools.procs import Services, free_port, services, sim_bridge_argv, wait_port

logger = logging.getLogger(__name__)

SCENARIO = "fleet-bench"
STARTUP_TIMEOUT_S = 120.0
LAP_TIMEOUT_S = 600.0
TARGET_GROWTH_PERCENT = 5.0
_LOSS_PREFIXES = ("drop.", "join.orphan", "join.late", "join.evicted", "join.duplicate")
LONG_LIVED = ("router", "mapper", "encoder")
_ERROR_RE = re.compile(r"\b(ERROR|CRITICAL)\b|Traceback \(most recent call last\)")


class SoakError(RuntimeError):
    """The soak could not run (a service did not start)."""


@dataclass
class _Series:
    """(elapsed_s, rss_mb) samples of one process."""

    samples: list[tuple[float, float]] = field(default_factory=list)

    def summary(self, warmup_s: float, window: int) -> dict:
        after = [(t, m) for t, m in self.samples if t >= warmup_s]
        if len(after) < 2:
            return {"samples": len(self.samples), "rss_mb_start": None, "rss_mb_end": None,
                    "growth_percent": None, "growth_mb_per_min": None,
                    "rss_mb_max": max((m for _, m in self.samples), default=None),
                    "rss_mb_series": [[round(t), round(m, 1)] for t, m in self.samples]}
        window = max(1, min(window, len(after) // 2))
        start = float(np.mean([m for _, m in after[:window]]))
        end = float(np.mean([m for _, m in after[-window:]]))
        t = np.array([s for s, _ in after]) / 60.0
        slope = float(np.polyfit(t, np.array([m for _, m in after]), 1)[0])
        return {"samples": len(self.samples), "rss_mb_start": round(start, 1),
                "rss_mb_end": round(end, 1),
                "growth_percent": round(100.0 * (end - start) / start, 2) if start else None,
                "growth_mb_per_min": round(slope, 3),
                "rss_mb_max": round(max(m for _, m in self.samples), 1),
                "rss_mb_series": [[round(t), round(m, 1)] for t, m in self.samples]}


def _proc_memory_mb(pid: int) -> dict[str, float] | None:
    """Resident memory of a local process by kind (/proc/<pid>/status): "rss" in all, "anon"
    (its private heap), "shmem" (shared memory it has touched: Zenoh's SHM segments)."""
    fields = {"VmRSS": "rss", "RssAnon": "anon", "RssShmem": "shmem"}
    out: dict[str, float] = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                name, _, value = line.partition(":")
                if name in fields:
                    out[fields[name]] = int(value.split()[0]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return out if len(out) == len(fields) else None


def _error_lines(log_dir: Path) -> dict[str, int]:
    out = {}
    for log in sorted(log_dir.glob("*.log")):
        count = sum(1 for line in log.read_text(errors="replace").splitlines()
                    if _ERROR_RE.search(line))
        if count:
            out[log.stem] = count
    return out


def bench_soak(minutes: float = 10.0, rovers: int = 4, speed: float = 1.0,
               scenario: str = SCENARIO, sample_period_s: float = 5.0,
               warmup_fraction: float = 0.2, window_samples: int = 3,
               shared_memory: bool = True, log_dir: str | Path | None = None) -> dict:
    """Run the stack for `minutes` under `rovers` real-time rovers (`speed` x sensor time) and
    return per-process memory (start after warm-up, end, growth), frames and errors.

    The clock starts at the first fused frame (the bridges first render their laps).
    `shared_memory` False runs every process with --no-shm, as with remote rovers."""
    if not minutes > 0 or rovers < 1 or not 0 <= warmup_fraction < 1:
        raise ValueError("minutes must be > 0, rovers >= 1, 0 <= warmup_fraction < 1")
    from crossmaps.shared.sim.world import SimWorld

    frames_per_lap = {i: SimWorld(scenario, rover_index=i, rover_count=rovers).frame_count
                      for i in range(rovers)}
    duration_s = 60.0 * minutes
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    shm = [] if shared_memory else ["--no-shm"]
    series: dict[str, _Series] = {}
    missing_replies: Counter[str] = Counter()
    laps: Counter[int] = Counter()
    bridge_failures: list[int] = []
    last_counters: dict[str, dict[str, int]] = {}
    with services(log_dir) as procs:
        procs.spawn("router", "router", "--listen", endpoint, *shm)
        wait_port(port)
        procs.spawn("mapper", "mapper", "--connect", endpoint, *shm)
        procs.spawn("encoder", "encoder", "--connect", endpoint, *shm, "--encoder", "oracle",
                    "--embedder-option", "label_noise=0.3")
        with open_session(ZenohFlags(connect=(endpoint,), shared_memory=False)) as session:
            client = MapClient(session, timeout_s=10.0)
            deadline = time.monotonic() + STARTUP_TIMEOUT_S
            while not all(client.alive().values()):
                if time.monotonic() > deadline or procs.exited("mapper", "encoder"):
                    raise SoakError(f"services did not come up\n{procs.logs()}")
                time.sleep(0.3)
            bridge = {i: f"bridge{i}" for i in range(rovers)}
            argv = {i: sim_bridge_argv(["--connect", endpoint, *shm], scenario, i, rovers,
                                       f"{speed:g}", "--source-option", "preload=true")
                    for i in range(rovers)}
            streaming = {i: procs.spawn(bridge[i], *argv[i]) for i in range(rovers)}
            _wait_first_fusion(client, procs)
            started = time.monotonic()
            next_sample = started
            while True:
                now = time.monotonic()
                elapsed = now - started
                finishing = elapsed >= duration_s
                for i, proc in list(streaming.items()):
                    code = proc.poll()
                    if code is None:
                        continue
                    if code == 0:
                        laps[i] += 1
                    else:
                        bridge_failures.append(code)
                    if finishing:
                        del streaming[i]
                    else:
                        streaming[i] = procs.spawn(bridge[i], *argv[i])
                if not streaming:
                    break
                if finishing and elapsed > duration_s + LAP_TIMEOUT_S:
                    raise SoakError(f"bridges did not finish their laps\n{procs.logs()}")
                if now >= next_sample:
                    next_sample += sample_period_s
                    _sample(client, procs, elapsed, series, missing_replies, last_counters)
                if procs.exited("router", "mapper", "encoder"):
                    break
                time.sleep(0.2)
            soak_s = time.monotonic() - started
            time.sleep(2.0)  # the last frames through the encoder and the mapper
            _sample(client, procs, time.monotonic() - started, series, missing_replies,
                    last_counters)
        exits = procs.exited("router", "mapper", "encoder")
        errors = _error_lines(procs.log_dir)
    frames_sent = sum(laps[i] * frames_per_lap[i] for i in range(rovers))
    mapper = last_counters.get("mapper", {})
    dropped: Counter[str] = Counter()
    for service, counters in last_counters.items():
        for key, value in counters.items():
            if value and key.startswith(_LOSS_PREFIXES):
                dropped[f"{service}.{key}"] += value
    warmup_s = warmup_fraction * duration_s
    memory = {name: s.summary(warmup_s, window_samples) for name, s in sorted(series.items())
              if "." not in name}
    for name, s in sorted(series.items()):
        if "." in name:
            service, kind = name.split(".")
            summary = s.summary(warmup_s, window_samples)
            memory.setdefault(service, {}).update({
                f"{kind}_mb_start": summary["rss_mb_start"],
                f"{kind}_mb_end": summary["rss_mb_end"],
                f"{kind}_growth_percent": summary["growth_percent"]})

    def worst(key: str) -> float | None:
        values = [memory[n][key] for n in LONG_LIVED
                  if memory.get(n, {}).get(key) is not None]
        return max(values) if values else None

    return {
        "minutes": minutes,
        "soak_s": round(soak_s, 1),
        "rovers": rovers,
        "scenario": scenario,
        "speed": speed,
        "warmup_s": round(warmup_s, 1),
        "sample_period_s": sample_period_s,
        "services": memory,
        "shared_memory": shared_memory,
        "max_growth_percent": worst("growth_percent"),
        "max_anon_growth_percent": worst("anon_growth_percent"),
        "target_growth_percent": TARGET_GROWTH_PERCENT,
        "laps": sum(laps.values()),
        "frames_sent": frames_sent,
        "frames_fused": mapper.get("frames_fused", 0),
        "frames_dropped": dict(dropped),
        "errors": {
            "service_exits": exits,
            "bridge_failures": len(bridge_failures),
            "health_not_answered": dict(missing_replies),
            "log_error_lines": errors,
        },
    }


def _wait_first_fusion(client: MapClient, procs: Services) -> None:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        if any(h.counters.get("frames_fused", 0) > 0 for h in client.health("mapper")):
            return
        if procs.exited("router", "mapper", "encoder"):
            break
        time.sleep(0.5)
    raise SoakError(f"no frame fused within {STARTUP_TIMEOUT_S:.0f} s\n{procs.logs()}")


def _sample(client: MapClient, procs: Services, elapsed_s: float, series: dict[str, _Series],
            missing: Counter[str], last_counters: dict[str, dict[str, int]]) -> None:
    """One memory sample of every service (health) and of the router (/proc)."""
    answered = set()
    for health in client.health(timeout_s=3.0):
        # Bridges restart each lap: one series per rover, the long-lived services by name.
        name = health.service if health.service != "bridge" else f"bridge:{health.instance_id}"
        series.setdefault(name, _Series()).samples.append((elapsed_s, health.rss_mb))
        answered.add(health.service)
        if health.service != "bridge":
            last_counters[health.service] = dict(health.counters)
    for service in ("mapper", "encoder"):
        if service not in answered:
            missing[service] += 1
    for name in LONG_LIVED:
        proc = procs.running[name]
        memory = _proc_memory_mb(proc.pid) if proc.poll() is None else None
        for kind, mb in (memory or {}).items():
            if name == "router" and kind == "rss":
                series.setdefault("router", _Series()).samples.append((elapsed_s, mb))
            elif kind != "rss":
                series.setdefault(f"{name}.{kind}", _Series()).samples.append((elapsed_s, mb))
    logger.debug("soak sample at %.0f s: %s", elapsed_s,
                 {n: s.samples[-1][1] for n, s in series.items() if s.samples})

