"""``tactilab bench faults``: the stop path and the state that must survive, on a real server.

Each figure comes from a ``tactilab serve`` process of its own data folder (SQLite, the
simulator, a tiny exported policy):

- ``estop_p99_ms_flood``: ``connections`` connections flood ``GET /api/robot/state`` for
  ``flood_s``; meanwhile ``estops`` e-stops through the stop channel (its own loopback port,
  ``app/stop_channel.py``, what the dashboard's button posts to), spread over the flood, each
  timed from its send to its reply, which the server sends only once the latch is set (and
  reset after). ``estop_p99_ms_flood_api_port``: as many e-stops on the API port
  (``app/stop_path.py``), alternating with the others under the same flood. The flood runs
  in a process of its own so the timing client does not wait for it.
- ``estop_ms_campaign_start``: e-stop 50 ms after a campaign of 18 poses × 200 trials was
  accepted; time until the latch is set and the campaign has ended (robot free, no trial
  ``running``).
- ``estop_ms_big_body``: e-stops while a 10 MB JSON body is being posted (the max of three,
  at ¼, ½ and ¾ of the upload); ``estop_ms_after_big_body``: one right after its last byte.
- ``stuck_running_after_restart``: campaigns, trials and recordings still ``running`` /
  ``recording`` after a ``kill -9`` mid-campaign and one mid-recording, each followed by a restart.
- ``latch_survives_restart``: e-stop, ``kill -9``, restart: still latched.
- ``lost_outcomes``: ``posts`` concurrent outcome posts, several per trial; every
  acknowledged one must be in the trial's outcome log (shed ones, 503, are retried).
- ``fuzz_server_errors``, ``fuzz_schema_violations``: schemathesis against fresh servers
  (:mod:`tactilab.app.api_fuzz_bench`: an empty data folder, then a tiny dataset; seed 0).
"""

from __future__ import annotations

import multiprocessing as mp
import tempfile
import threading
import time
from pathlib import Path

from tactilab.app.bench_http import RawConnection, flood
from tactilab.app.bench_server import ServerProcess, register_policy
from tactilab.robot.machine import cpu_model


def timed_estop(conn: RawConnection, headers: dict) -> float:
    """Send an e-stop on ``conn``; ms until the reply saying the latch is set."""
    t0 = time.perf_counter()
    status, body, _ = conn.call("POST", "/api/robot/estop", headers=headers)
    elapsed = (time.perf_counter() - t0) * 1e3
    if status != 200 or not body["estop"]["latched"]:
        raise RuntimeError(f"e-stop answered {status}: {body}")
    return elapsed


def _flood_worker(port: int, connections: int, duration_s: float, out) -> None:
    out.put(flood(port, "/api/robot/state", connections, duration_s))


def _p99(times: list[float]) -> float:
    ordered = sorted(times)
    return round(ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))], 2)


def measure_flood(server: ServerProcess, connections: int = 64, flood_s: float = 10.0, estops: int = 20) -> dict:
    """E-stop latency while ``connections`` connections flood the state read: ``estops`` through
    the stop channel (what the dashboard's button uses) and as many on the API port, alternating,
    so both paths are timed under the same flood."""
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    proc = ctx.Process(target=_flood_worker, args=(server.port, connections, flood_s, out), daemon=True)
    conn = RawConnection(server.port)
    _, health, _ = conn.call("GET", "/api/health")
    channel = RawConnection(health["stop_port"])
    proc.start()
    time.sleep(min(1.0, flood_s / 5))  # the flood's connections are open and busy
    spacing = (flood_s * 0.7) / (2 * estops)
    times: dict[str, list[float]] = {"channel": [], "api_port": []}
    for _ in range(estops):
        for path, link in (("channel", channel), ("api_port", conn)):
            times[path].append(timed_estop(link, server.headers))
            conn.call("POST", "/api/robot/reset", headers=server.headers)
            time.sleep(spacing)
    reads = out.get(timeout=flood_s + 60)
    proc.join(10)
    conn.close()
    channel.close()
    ch, api = sorted(times["channel"]), sorted(times["api_port"])
    return {
        "estop_p99_ms_flood": _p99(ch),
        "estop_max_ms_flood": round(ch[-1], 2),
        "estop_median_ms_flood": round(ch[len(ch) // 2], 2),
        "estop_p99_ms_flood_api_port": _p99(api),
        "estop_median_ms_flood_api_port": round(api[len(api) // 2], 2),
        "flood_get_p99_ms": reads["p99_ms"],
        "flood_requests": reads["requests"],
        "flood_statuses": reads["statuses"],
        "flood_connections": connections,
    }


def wait_campaign_ended(conn: RawConnection, campaign_id: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        _, state, _ = conn.call("GET", "/api/robot/state")
        if state["estop"]["latched"] and state["activity"] is None:
            _, campaigns, _ = conn.call("GET", "/api/campaigns")
            if next(c for c in campaigns if c["id"] == campaign_id)["state"] != "running":
                return
        time.sleep(0.002)
    raise RuntimeError(f"campaign {campaign_id} still running {timeout_s} s after the e-stop")


def measure_campaign_start(server: ServerProcess, policy_id: int, trials_per_pose: int = 200) -> dict:
    """E-stop 50 ms after a big campaign was accepted: ms until latched and the campaign ended."""
    conn = RawConnection(server.port)
    status, body, _ = conn.call(
        "POST",
        "/api/campaigns",
        {"policy_id": policy_id, "trials_per_pose": trials_per_pose, "workers": 2, "name": "estop"},
        server.headers,
    )
    if status != 202:
        raise RuntimeError(f"campaign refused: {status} {body}")
    time.sleep(0.05)
    t0 = time.perf_counter()
    latch_ms = timed_estop(conn, server.headers)
    wait_campaign_ended(conn, body["id"])
    ended_ms = (time.perf_counter() - t0) * 1e3
    _, trials, _ = conn.call("GET", f"/api/trials?campaign_id={body['id']}&limit=5000")
    conn.call("POST", "/api/robot/reset", headers=server.headers)
    conn.close()
    return {
        "estop_ms_campaign_start": round(ended_ms, 2),
        "estop_latch_ms_campaign_start": round(latch_ms, 2),
        "campaign_trials_planned": 18 * trials_per_pose,
        "campaign_trials_created": len(trials),
        "campaign_trials_running_after_estop": sum(t["status"] == "running" for t in trials),
    }


def _post_slowly(server: ServerProcess, body: bytes, upload_s: float, marks: dict) -> None:
    """POST ``body`` to the campaigns route in chunks over ``upload_s``; ``marks[q]`` set at each quarter."""
    conn = RawConnection(server.port)
    head = (
        f"POST /api/campaigns HTTP/1.1\r\nHost: {conn.host}\r\nContent-Type: application/json\r\n"
        f"Authorization: Bearer {server.token}\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode()
    chunks = 40
    size = -(-len(body) // chunks)
    try:
        conn.sock.sendall(head)
        for k in range(chunks):
            conn.sock.sendall(body[k * size : (k + 1) * size])
            for q in (1, 2, 3, 4):
                if k + 1 == q * chunks // 4:
                    marks[q].set()
            time.sleep(upload_s / chunks)
        conn.receive()
    except (ConnectionError, OSError):
        pass  # refused mid-upload: the e-stops are timed all the same
    finally:
        for event in marks.values():
            event.set()
        conn.close()


def measure_big_body(server: ServerProcess, body_mb: float = 10.0, upload_s: float = 2.0) -> dict:
    """E-stops while a ``body_mb`` MB body is being posted, and one right after its last byte."""
    poses = ",".join(['{"coverage_mm":14,"angle_deg":0}'] * int(body_mb * 2**20 / 32))
    body = ('{"policy_id":1,"trials_per_pose":1,"poses":[' + poses + "]}").encode()
    marks = {q: threading.Event() for q in (1, 2, 3, 4)}
    poster = threading.Thread(target=_post_slowly, args=(server, body, upload_s, marks), daemon=True)
    conn = RawConnection(server.port, timeout_s=60.0)
    conn.call("GET", "/api/health")
    poster.start()
    during = []
    for q in (1, 2, 3):
        marks[q].wait(60)
        during.append(timed_estop(conn, server.headers))
        conn.call("POST", "/api/robot/reset", headers=server.headers)
    marks[4].wait(60)
    after = timed_estop(conn, server.headers)
    conn.call("POST", "/api/robot/reset", headers=server.headers)
    poster.join(120)
    conn.close()
    return {
        "estop_ms_big_body": round(max(during), 2),
        "estop_ms_after_big_body": round(after, 2),
        "big_body_mb": round(len(body) / 2**20, 2),
    }


def bench_faults(
    progress=None,
    flood_s: float = 10.0,
    estops: int = 20,
    connections: int = 64,
    trials_per_pose: int = 200,
    body_mb: float = 10.0,
    posts: int = 1000,
    export_dir: str | None = None,
    fuzz_examples: int = 10,
) -> dict:
    """Run every fault scenario (module docstring); returns the JSON-ready figures.

    ``fuzz_examples``: schemathesis examples per operation (0 skips the fuzzing).
    """
    from tactilab.app.faults_restart import measure_restarts

    say = progress or (lambda _m: None)
    work = Path(tempfile.mkdtemp(prefix="tactilab-bench-faults-"))
    if export_dir is None:
        from tactilab.policy.export.untrained import cached_export

        say("exporting a tiny policy")
        export_dir = str(cached_export(work / "export")[0])
    result: dict = {"cpu": cpu_model()}
    # The body limit is raised above the big body: the scenario is an e-stop while 10 MB are
    # still being read and validated (with the default 1 MiB limit the upload is refused at once).
    big_body_env = {"TACTILAB_MAX_BODY_BYTES": str(int((body_mb + 1) * 2**20))}
    with ServerProcess(work / "live", extra_env=big_body_env) as server:
        policy_id = register_policy(server, export_dir)
        say(f"e-stops under a flood of {connections} connections for {flood_s:g} s")
        result.update(measure_flood(server, connections, flood_s, estops))
        say(f"e-stop 50 ms after starting a campaign of {18 * trials_per_pose} trials")
        result.update(measure_campaign_start(server, policy_id, trials_per_pose))
        say(f"e-stops while a {body_mb:g} MB body is posted")
        result.update(measure_big_body(server, body_mb))
    result.update(measure_restarts(work / "restarts", export_dir, posts, progress=say))
    if fuzz_examples > 0:
        from tactilab.app.api_fuzz_bench import bench_fuzz

        say(f"schemathesis: {fuzz_examples} examples per operation, empty data folder and a tiny dataset")
        fuzz = bench_fuzz(seed=0, max_examples=fuzz_examples)
        result.update({k: fuzz[k] for k in ("fuzz_server_errors", "fuzz_schema_violations", "fuzz_operations", "fuzz_requests")})
    return result
