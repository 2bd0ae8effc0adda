"""`tactilab bench api` end to end at a small size: a real server, a campaign, the load, the durability check."""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_api_reports_latency_streams_and_no_lost_rows():
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "tactilab.app.cli",
            "bench",
            "api",
            "--json",
            "--duration",
            "1.5",
            "--rate",
            "40",
            "--repeats",
            "1",
            "--capacity-rates",
            "40",
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["lost_rows"] == 0 and out["errors"] == {"get_state": 0, "post_outcome": 0}
    assert out["acknowledged_posts_checked"] > 0 and out["campaign_workers"] == 1
    assert out["p99_ms_get_state"] > 0 and out["p99_ms_post_outcome"] > 0 and out["requests_per_s"] > 30
    assert set(out["stream_fps"]) == {"realsense", "gelsight", "evetac"} and out["stream_fps_min"] > 0
    assert [s["rate_hz"] for s in out["capacity_sweep"]] == [40.0] and out["capacity_rps"] in (None, 40.0)
