"""``tactilab bench api``: API latency, durability and stream rate while a campaign runs.

A real server (``tactilab serve`` in its own process, SQLite, the simulator) runs a
campaign of a tiny exported policy in worker processes; meanwhile a loopback client sends
``GET /api/robot/state`` and ``POST /api/trials/{id}/outcome`` open-loop at ``rate_hz``
(each request starts on schedule, whether or not earlier ones returned) and one WebSocket
client per sensor counts the JPEG frames it receives. Afterwards every acknowledged outcome
post is looked up in its trial's append-only outcome log (``lost_rows``: acknowledged but not
logged). ``capacity_rps``: the highest rate of a sweep at which p99 ≤ 50 ms and at most 1 %
of the requests were shed (503), on the machine it runs on.
"""

from __future__ import annotations

import asyncio
import tempfile
import time
from pathlib import Path

import numpy as np

from tactilab.app.bench_server import ServerProcess
from tactilab.robot.machine import cpu_model

SENSORS = ("realsense", "gelsight", "evetac")
CAPACITY_P99_MS = 50.0
CAPACITY_MAX_SHED = 0.01
CAPACITY_RATES = (50.0, 100.0, 150.0, 200.0, 300.0, 400.0)


async def _load(base: str, token: str, trial_ids: list[int], rate_hz: float, duration_s: float) -> dict:
    import websockets

    from tactilab.app.bench_http import HttpPool

    headers = {"Authorization": f"Bearer {token}"}
    lat = {"get_state": [], "post_outcome": []}
    errors = {"get_state": 0, "post_outcome": 0}
    shed = {"get_state": 0, "post_outcome": 0}
    acked: list[tuple[int, int, str]] = []
    frames = {s: 0 for s in SENSORS}
    stop = asyncio.Event()

    async def watch(sensor: str) -> None:
        async with websockets.connect(f"{base.replace('http', 'ws')}/api/stream/sensors/{sensor}", max_size=2**22) as ws:
            while not stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), timeout=0.5)
                    frames[sensor] += 1
                except asyncio.TimeoutError:
                    continue

    # A raw HTTP/1.1 client (``bench_http``): with httpx the load generator's own event loop,
    # sharing the 2 cores with the server, stalled for hundreds of ms and timed itself.
    client = HttpPool(int(base.rsplit(":", 1)[1]))
    watchers = [asyncio.create_task(watch(s)) for s in SENSORS]
    await asyncio.sleep(1.0)  # streams connected and flowing
    # Open the pool's connections before timing: connection set-up is not what is measured.
    await client.warm(32, "/api/robot/state")
    start_frames = dict(frames)

    async def one(k: int) -> None:
        t0 = time.perf_counter()
        if k % 2 == 0:
            kind = "get_state"
            status, _ = await client.call("GET", "/api/robot/state")
        else:
            kind = "post_outcome"
            tid = trial_ids[(k // 2) % len(trial_ids)]
            note = f"bench-{k}"
            outcome = {"outcome": "success" if k % 3 else "weak_strike", "note": note}
            status, body = await client.call("POST", f"/api/trials/{tid}/outcome", outcome, headers)
            if status == 200:
                acked.append((tid, body["logged"]["id"], note))
        if status == 200:
            lat[kind].append((time.perf_counter() - t0) * 1e3)
        elif status == 503:  # shed: answered at once, counted apart from errors
            shed[kind] += 1
        else:
            errors[kind] += 1

    tasks = []
    t_start = time.perf_counter()
    n = int(rate_hz * duration_s)
    for k in range(n):
        delay = t_start + k / rate_hz - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(k)))
    await asyncio.gather(*tasks)
    elapsed = time.perf_counter() - t_start
    fps = {s: (frames[s] - start_frames[s]) / elapsed for s in SENSORS}
    stop.set()
    await asyncio.gather(*watchers, return_exceptions=True)
    logged = set()
    for tid in {a[0] for a in acked}:
        status, entries = await client.call("GET", f"/api/trials/{tid}/outcomes")
        logged |= {(tid, e["id"], e["note"]) for e in entries} if status == 200 else set()
    client.close()
    lost = sum(1 for a in acked if a not in logged)
    return {
        "lat": lat,
        "errors": errors,
        "shed": shed,
        "elapsed_s": elapsed,
        "requests": n,
        "fps": fps,
        "lost_rows": lost,
        "acked_posts": len(acked),
    }


def _start_load_target(server: ServerProcess, export_dir: str, workers: int, campaign: bool, say) -> tuple[int, list[int]]:
    """Register the policy and start the background campaign (or, for the baseline, make a few
    trial rows and cancel); returns the campaign id and its trial ids once the feed flows."""
    import httpx

    base, headers = server.base, server.headers
    pid = httpx.post(f"{base}/api/policies", json={"export_dir": export_dir, "name": "bench"}, headers=headers).json()["id"]
    r = httpx.post(
        f"{base}/api/campaigns",
        headers=headers,
        timeout=30.0,
        json={"policy_id": pid, "trials_per_pose": 20, "workers": workers if campaign else 1, "name": "bench"},
    )
    r.raise_for_status()
    campaign_id = r.json()["id"]

    def trial_ids() -> list[int]:
        return [t["id"] for t in httpx.get(f"{base}/api/trials", params={"campaign_id": campaign_id, "limit": 5000}).json()]

    deadline = time.monotonic() + 60
    while not trial_ids() and time.monotonic() < deadline:
        time.sleep(0.05)
    if not campaign:  # baseline: the idle cell streams; the trial rows stay, the campaign ends
        httpx.post(f"{base}/api/campaigns/cancel", headers=headers)
    say("waiting for the live feed" if campaign else "waiting for the idle cell")
    while time.monotonic() < deadline:
        state = httpx.get(f"{base}/api/robot/state").json()
        busy = state["activity"] is not None and state["activity"]["kind"] == "campaign"
        if state.get("robot") is not None and busy == campaign:
            break
        time.sleep(0.2)
    return campaign_id, trial_ids()


def _run_windows(server: ServerProcess, trial_ids: list[int], rate_hz: float, duration_s: float, windows: int) -> list[dict]:
    import gc

    gc.disable()  # the load generator's own collector pauses would read as server latency
    try:
        return [asyncio.run(_load(server.base, server.token, trial_ids, rate_hz, duration_s)) for _ in range(max(1, windows))]
    finally:
        gc.enable()


def _pct(values, q):
    return round(float(np.percentile(values, q)), 2) if values else None


def _med(values):
    return round(float(np.median(values)), 2)


def _window_p99(out: dict) -> float | None:
    both = out["lat"]["get_state"] + out["lat"]["post_outcome"]
    return _pct(both, 99)


def capacity_sweep(server: ServerProcess, trial_ids: list[int], rates: tuple[float, ...], duration_s: float, say) -> dict:
    """One window per rate, lowest first; ``capacity_rps``: the highest rate whose p99 (both
    kinds) is ≤ 50 ms with ≤ 1 % shed, before the first rate that misses (None if the lowest does)."""
    capacity, sweep = None, []
    for rate in sorted(rates):
        say(f"capacity: {rate:g} requests/s")
        out = _run_windows(server, trial_ids, rate, duration_s, 1)[0]
        p99 = _window_p99(out)
        shed = sum(out["shed"].values()) / max(1, out["requests"])
        sweep.append({"rate_hz": rate, "p99_ms": p99, "shed_fraction": round(shed, 4)})
        if p99 is None or p99 > CAPACITY_P99_MS or shed > CAPACITY_MAX_SHED or sum(out["errors"].values()):
            break
        capacity = rate
    return {"capacity_rps": capacity, "capacity_sweep": sweep}


def _summary(outs: list[dict]) -> dict:
    p99 = {k: [_pct(o["lat"][k], 99) for o in outs] for k in ("get_state", "post_outcome")}
    fps = {s: _med([o["fps"][s] for o in outs]) for s in SENSORS}
    return {
        "p99_ms_get_state": _med(p99["get_state"]),
        "p99_ms_post_outcome": _med(p99["post_outcome"]),
        "p99_ms_get_state_worst_window": max(p99["get_state"]),
        "p99_ms_post_outcome_worst_window": max(p99["post_outcome"]),
        "p50_ms_get_state": _med([_pct(o["lat"]["get_state"], 50) for o in outs]),
        "p50_ms_post_outcome": _med([_pct(o["lat"]["post_outcome"], 50) for o in outs]),
        "requests_per_s": _med([o["requests"] / o["elapsed_s"] for o in outs]),
        "errors": {k: sum(o["errors"][k] for o in outs) for k in ("get_state", "post_outcome")},
        "shed": {k: sum(o["shed"][k] for o in outs) for k in ("get_state", "post_outcome")},
        "lost_rows": sum(o["lost_rows"] for o in outs),
        "acknowledged_posts_checked": sum(o["acked_posts"] for o in outs),
        "stream_fps": fps,
        "stream_fps_min": min(fps.values()),
        "windows": len(outs),
    }


def bench_api(
    duration_s: float = 10.0,
    rate_hz: float = 100.0,
    workers: int = 1,
    export_dir: str | None = None,
    progress=None,
    campaign: bool = True,
    windows: int = 3,
    capacity_rates: tuple[float, ...] = CAPACITY_RATES,
) -> dict:
    """Run the benchmark; returns the JSON-ready result (see the module docstring).

    The load runs in ``windows`` windows of ``duration_s`` against the same server and
    campaign; the p99s reported are the medians over the windows (the shared machine has
    stalls of its own now and then), the worst window is reported beside them. Then the
    capacity sweep runs one window of ``duration_s`` per rate of ``capacity_rates`` (empty: none).
    """
    import httpx

    say = progress or (lambda _m: None)
    work = Path(tempfile.mkdtemp(prefix="tactilab-bench-api-"))
    if export_dir is None:
        from tactilab.policy.export.untrained import cached_export

        say("exporting a tiny policy")
        export_dir = str(cached_export(work / "export")[0])
    with ServerProcess(work / "data") as server:
        campaign_id, trial_ids = _start_load_target(server, str(export_dir), workers, campaign, say)
        say(f"load: {rate_hz:g} requests/s for {duration_s:g} s + 3 WebSocket streams")
        outs = _run_windows(server, trial_ids, rate_hz, duration_s, windows)
        capacity = capacity_sweep(server, trial_ids, capacity_rates, duration_s, say) if capacity_rates else {}
        done = sum(
            1
            for t in httpx.get(f"{server.base}/api/trials", params={"campaign_id": campaign_id, "limit": 5000}).json()
            if t["status"] != "running"
        )
        httpx.post(f"{server.base}/api/campaigns/cancel", headers=server.headers)
    return {
        **_summary(outs),
        "rate_hz": rate_hz,
        **capacity,
        "campaign_trials_done": done,
        "campaign_workers": workers if campaign else 0,
        "duration_s": duration_s,
        "cpu": cpu_model(),
    }
