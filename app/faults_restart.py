"""The restart figures of ``tactilab bench faults`` (see :mod:`tactilab.app.faults_bench`):
``kill -9`` mid-campaign and mid-recording, restarts, the latch across a restart, and the
outcome log under concurrent posts."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

from tactilab.app.bench_server import ServerProcess, register_policy


def wait_for(predicate, timeout_s: float, what: str, period_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period_s)
    raise RuntimeError(f"timed out waiting for {what}")


def running_rows(server: ServerProcess) -> dict:
    """What a restarted server still shows as running: campaigns, trials, recordings."""
    import httpx

    campaigns = httpx.get(f"{server.base}/api/campaigns").json()
    trials = httpx.get(f"{server.base}/api/trials", params={"limit": 5000}).json()
    demos = httpx.get(f"{server.base}/api/demos").json()
    return {
        "campaigns": sum(c["state"] == "running" for c in campaigns),
        "trials": sum(t["status"] == "running" for t in trials),
        "recordings": sum(d["status"] == "recording" for d in demos),
    }


def kill_mid_campaign(server: ServerProcess, policy_id: int, trials_per_pose: int = 2) -> int:
    """Start a campaign of the 18 thesis poses × ``trials_per_pose``, wait for its first finished
    trial, SIGKILL the server (and its workers); returns the campaign id."""
    import httpx

    r = httpx.post(
        f"{server.base}/api/campaigns",
        headers=server.headers,
        timeout=30.0,
        json={"policy_id": policy_id, "trials_per_pose": trials_per_pose, "workers": 2, "name": "killed"},
    )
    r.raise_for_status()
    cid = r.json()["id"]

    def one_done() -> bool:
        trials = httpx.get(f"{server.base}/api/trials", params={"campaign_id": cid}).json()
        return any(t["status"] == "complete" for t in trials) and any(t["status"] == "running" for t in trials)

    wait_for(one_done, 240, "a finished trial while others run")
    server.kill9()
    return cid


def kill_mid_recording(server: ServerProcess) -> None:
    import httpx

    r = httpx.post(
        f"{server.base}/api/demos", headers=server.headers, json={"dataset": "faults", "coverage_mm": 14, "angle_deg": 0}
    )
    r.raise_for_status()
    wait_for(lambda: httpx.get(f"{server.base}/api/robot/state").json()["activity"] is not None, 30, "the recording")
    time.sleep(1.0)
    server.kill9()


def measure_restarts(data_dir: Path, export_dir: str, posts: int = 1000, progress=None) -> dict:
    """Kill -9 mid-campaign, mid-recording and latched, restarting after each; then the outcome log."""
    import httpx

    say = progress or (lambda _m: None)
    server = ServerProcess(data_dir).start()
    try:  # a scenario that raises must not leave its server running
        policy_id = register_policy(server, export_dir)
        say("kill -9 mid-campaign")
        cid = kill_mid_campaign(server, policy_id)
        server.start()
        stuck = running_rows(server)
        states = {c["id"]: c["state"] for c in httpx.get(f"{server.base}/api/campaigns").json()}
        say("kill -9 mid-recording")
        kill_mid_recording(server)
        server.start()
        after = running_rows(server)
        say("e-stop, kill -9, restart")
        httpx.post(f"{server.base}/api/robot/estop", headers=server.headers).raise_for_status()
        server.kill9()
        server.start()
        latched = httpx.get(f"{server.base}/api/robot/state").json()["estop"]["latched"]
        trial_ids = [t["id"] for t in httpx.get(f"{server.base}/api/trials", params={"campaign_id": cid}).json()]
        say(f"{posts} concurrent outcome posts on {len(trial_ids)} trials")
        log = asyncio.run(post_outcomes(server, trial_ids, posts))
    finally:
        server.stop()
    return {
        "stuck_running_after_restart": sum(stuck.values()) + sum(after.values()),
        "stuck_detail": {"after_campaign_kill": stuck, "after_recording_kill": after},
        "killed_campaign_state": states.get(cid),
        "latch_survives_restart": bool(latched),
        **log,
    }


async def post_outcomes(server: ServerProcess, trial_ids: list[int], posts: int, concurrency: int = 64) -> dict:
    """``posts`` outcome posts spread over ``trial_ids``, ``concurrency`` at a time; then every
    acknowledged one is looked up in its trial's outcome log (``lost_outcomes``)."""
    import httpx

    acked: list[tuple[int, int, str]] = []
    shed = dropped = 0
    gate = asyncio.Semaphore(concurrency)
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=server.base, headers=server.headers, limits=limits, timeout=60.0) as client:

        async def one(k: int) -> None:
            nonlocal shed, dropped
            tid = trial_ids[k % len(trial_ids)]
            note = f"verdict-{k}"
            async with gate:
                while True:
                    try:
                        r = await client.post(
                            f"/api/trials/{tid}/outcome", json={"outcome": "success" if k % 2 else "weak_strike", "note": note}
                        )
                    except httpx.TransportError:  # a kept-alive connection the server closed: not acknowledged, sent again
                        dropped += 1
                        if dropped > posts:
                            raise
                        continue
                    if r.status_code != 503:
                        break
                    shed += 1
                    await asyncio.sleep(float(r.headers.get("retry-after", 1)))
            if r.status_code == 200:
                acked.append((tid, r.json()["logged"]["id"], note))

        await asyncio.gather(*(one(k) for k in range(posts)))
        logs = {tid: (await client.get(f"/api/trials/{tid}/outcomes")).json() for tid in set(trial_ids)}
        effective = {tid: (await client.get(f"/api/trials/{tid}")).json()["operator_outcome"] for tid in logs}
    logged = {(tid, e["id"], e["note"]) for tid, entries in logs.items() for e in entries}
    lost = sum(1 for a in acked if a not in logged)
    wrong = sum(1 for tid, entries in logs.items() if entries and effective[tid] != entries[-1]["outcome"])
    return {
        "lost_outcomes": lost,
        "outcome_posts_acknowledged": len(acked),
        "outcome_posts": posts,
        "outcome_posts_shed_and_retried": shed,
        "outcome_posts_connection_dropped_and_retried": dropped,
        "outcome_trials": len(trial_ids),
        "effective_outcome_not_latest": wrong,
    }
