"""``tactilab bench api``: API latency, durability and stream rate while a campaign runs.

A real server (``tactilab serve`` in its own process, SQLite, the simulator) runs a
campaign of a tiny exported policy in worker processes; meanwhile a loopback client sends
``GET /api/robot/state`` and ``POST /api/trials/{id}/outcome`` open-loop at ``rate_hz``
(each request starts on schedule, whether or not earlier ones returned) and one WebSocket
client per sensor counts the JPEG frames it receives. Afterwards every acknowledged outcome
post is checked in the database (``lost_rows``: acknowledged but not stored).
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SENSORS = ("realsense", "gelsight", "evetac")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_up(base: str, timeout_s: float = 60.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/api/health", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError("server did not come up")


async def _load(base: str, token: str, trial_ids: list[int], rate_hz: float, duration_s: float) -> dict:
    import httpx
    import websockets

    headers = {"Authorization": f"Bearer {token}"}
    lat = {"get_state": [], "post_outcome": []}
    errors = {"get_state": 0, "post_outcome": 0}
    acked: dict[int, str] = {}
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

    limits = httpx.Limits(max_connections=64, max_keepalive_connections=64)
    async with httpx.AsyncClient(base_url=base, limits=limits, timeout=10.0) as client:
        watchers = [asyncio.create_task(watch(s)) for s in SENSORS]
        await asyncio.sleep(1.0)  # streams connected and flowing
        # Open the pool's connections before timing: connection set-up is not what is measured.
        await asyncio.gather(*(client.get("/api/robot/state") for _ in range(32)))
        start_frames = dict(frames)

        async def one(k: int) -> None:
            t0 = time.perf_counter()
            if k % 2 == 0:
                kind = "get_state"
                r = await client.get("/api/robot/state")
            else:
                kind = "post_outcome"
                tid = trial_ids[(k // 2) % len(trial_ids)]
                note = f"bench-{k}"
                r = await client.post(f"/api/trials/{tid}/outcome", json={"outcome": "success" if k % 3 else "weak_strike", "note": note},
                                      headers=headers)
                if r.status_code == 200:
                    acked[tid] = note
            if r.status_code == 200:
                lat[kind].append((time.perf_counter() - t0) * 1e3)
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
        stored = {}
        for tid in acked:
            r = await client.get(f"/api/trials/{tid}")
            stored[tid] = r.json().get("operator_note") if r.status_code == 200 else None
    lost = sum(1 for tid, note in acked.items() if stored.get(tid) != note)
    return {"lat": lat, "errors": errors, "elapsed_s": elapsed, "requests": n, "fps": fps, "lost_rows": lost,
            "acked_trials": len(acked)}


def bench_api(duration_s: float = 10.0, rate_hz: float = 200.0, workers: int = 1, export_dir: str | None = None,
              progress=None, campaign: bool = True, windows: int = 3) -> dict:
    """Run the benchmark; returns the JSON-ready result (see the module docstring).

    The load runs in ``windows`` windows of ``duration_s`` against the same server and
    campaign; the p99s reported are the medians over the windows (the shared machine has
    stalls of its own now and then), the worst window is reported beside them.
    """
    import httpx

    say = progress or (lambda _m: None)
    work = Path(tempfile.mkdtemp(prefix="tactilab-bench-api-"))
    if export_dir is None:
        from tactilab.policy.export.untrained import cached_export

        say("exporting a tiny policy")
        export_dir = str(cached_export(work / "export")[0])
    port, token = free_port(), "bench-token"
    base = f"http://127.0.0.1:{port}"
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    server = subprocess.Popen([sys.executable, "-m", "tactilab.app.cli", "serve", "--port", str(port), "--data-dir", str(work / "data"),
                               "--token", token, "--no-viser"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait_up(base)
        headers = {"Authorization": f"Bearer {token}"}
        pid = httpx.post(f"{base}/api/policies", json={"export_dir": export_dir, "name": "bench"}, headers=headers).json()["id"]
        if campaign:
            r = httpx.post(f"{base}/api/campaigns", headers=headers, timeout=30.0,
                           json={"policy_id": pid, "trials_per_pose": 20, "workers": workers, "name": "bench"})
            r.raise_for_status()
            campaign_id = r.json()["id"]
            say("campaign started; waiting for its workers' first frames")
        else:  # baseline: the idle cell streams, trial rows come from one short campaign cancelled at once
            r = httpx.post(f"{base}/api/campaigns", headers=headers, timeout=30.0,
                           json={"policy_id": pid, "trials_per_pose": 20, "workers": 1, "name": "rows"})
            campaign_id = r.json()["id"]
            httpx.post(f"{base}/api/campaigns/cancel", headers=headers)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            state = httpx.get(f"{base}/api/robot/state").json()
            busy = state["activity"] is not None and state["activity"]["kind"] == "campaign"
            if state.get("robot") is not None and busy == campaign:
                break
            time.sleep(0.2)
        trial_ids = [t["id"] for t in httpx.get(f"{base}/api/trials", params={"campaign_id": campaign_id, "limit": 5000}).json()]
        say(f"load: {rate_hz:g} requests/s for {duration_s:g} s + 3 WebSocket streams")
        import gc

        gc.disable()  # the load generator's own collector pauses would read as server latency
        try:
            outs = [asyncio.run(_load(base, token, trial_ids, rate_hz, duration_s)) for _ in range(max(1, windows))]
        finally:
            gc.enable()
        done = sum(1 for t in httpx.get(f"{base}/api/trials", params={"campaign_id": campaign_id, "limit": 5000}).json()
                   if t["status"] != "running")
        httpx.post(f"{base}/api/campaigns/cancel", headers=headers)
    finally:
        server.terminate()
        try:
            server.wait(15)
        except subprocess.TimeoutExpired:
            server.kill()

    def pct(v, q):
        return round(float(np.percentile(v, q)), 2) if v else None

    def med(values):
        return round(float(np.median(values)), 2)

    p99 = {k: [pct(o["lat"][k], 99) for o in outs] for k in ("get_state", "post_outcome")}
    fps = {s: med([o["fps"][s] for o in outs]) for s in SENSORS}
    return {
        "p99_ms_get_state": med(p99["get_state"]),
        "p99_ms_post_outcome": med(p99["post_outcome"]),
        "p99_ms_get_state_worst_window": max(p99["get_state"]),
        "p99_ms_post_outcome_worst_window": max(p99["post_outcome"]),
        "p50_ms_get_state": med([pct(o["lat"]["get_state"], 50) for o in outs]),
        "p50_ms_post_outcome": med([pct(o["lat"]["post_outcome"], 50) for o in outs]),
        "requests_per_s": med([o["requests"] / o["elapsed_s"] for o in outs]),
        "errors": {k: sum(o["errors"][k] for o in outs) for k in ("get_state", "post_outcome")},
        "lost_rows": sum(o["lost_rows"] for o in outs),
        "acknowledged_posts_checked": sum(o["acked_trials"] for o in outs),
        "stream_fps": fps,
        "stream_fps_min": min(fps.values()),
        "windows": len(outs),
        "campaign_trials_done": done,
        "campaign_workers": workers if campaign else 0,
        "duration_s": duration_s,
    }

