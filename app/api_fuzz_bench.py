"""``python -m tactilab.app.api_fuzz_bench --json``: schemathesis against a fresh ``tactilab serve``.

Two passes, each with the same fixed seed: one on an empty data folder, then one after a
tiny dataset has been recorded (two demos, one of them discarded), so that ids resolve and
the "gone" paths are reached. One JSON object on the last line: the summed
``fuzz_server_errors`` / ``fuzz_schema_violations`` (targets: 0 and 0), the per-pass reports,
and the CPU model.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from tactilab.app.api_fuzz import fuzz_live_server
from tactilab.app.bench_server import ServerProcess
from tactilab.robot.machine import cpu_model


def record_tiny_dataset(base_url: str, token: str, timeout_s: float = 120.0) -> None:
    """Two demos of dataset ``tiny`` through the API, then discard the second."""
    import httpx

    headers = {"Authorization": f"Bearer {token}"}
    ids = []
    for seed in (3, 4):
        r = httpx.post(
            f"{base_url}/api/demos",
            headers=headers,
            timeout=30,
            json={"dataset": "tiny", "coverage_mm": 14, "angle_deg": 10, "seed": seed},
        )
        r.raise_for_status()
        ids.append(r.json()["id"])
        deadline = time.monotonic() + timeout_s
        while httpx.get(f"{base_url}/api/robot/state", timeout=10).json()["activity"] is not None:
            if time.monotonic() > deadline:
                raise RuntimeError("the tiny recording did not finish")
            time.sleep(0.2)
    httpx.post(f"{base_url}/api/demos/{ids[-1]}/discard", headers=headers, timeout=30).raise_for_status()


def _one_pass(data_dir: Path, seed: int, max_examples: int, with_dataset: bool) -> dict:
    with ServerProcess(data_dir, token="fuzz-token") as server:
        if with_dataset:
            record_tiny_dataset(server.base, server.token)
        return fuzz_live_server(server.base, server.token, seed=seed, max_examples=max_examples)


def bench_fuzz(seed: int = 0, max_examples: int = 10) -> dict:
    """Both passes; the summed keys first, then ``passes`` (``empty``, ``tiny_dataset``) and ``cpu``."""
    work = Path(tempfile.mkdtemp(prefix="tactilab-fuzz-"))
    passes = {
        "empty": _one_pass(work / "empty", seed, max_examples, with_dataset=False),
        "tiny_dataset": _one_pass(work / "tiny", seed, max_examples, with_dataset=True),
    }
    return {
        "fuzz_server_errors": sum(p["fuzz_server_errors"] for p in passes.values()),
        "fuzz_schema_violations": sum(p["fuzz_schema_violations"] for p in passes.values()),
        "fuzz_operations": max(p["fuzz_operations"] for p in passes.values()),
        "fuzz_requests": sum(p["fuzz_requests"] for p in passes.values()),
        "seed": seed,
        "max_examples": max_examples,
        "passes": passes,
        "cpu": cpu_model(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="schemathesis against a fresh tactilab server (empty, then a tiny dataset)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--examples", type=int, default=10, help="examples per operation and generation mode (default 10)")
    ap.add_argument("--json", action="store_true", help="only the JSON line")
    args = ap.parse_args(argv)
    result = bench_fuzz(seed=args.seed, max_examples=args.examples)
    if not args.json:
        print(
            f"server errors {result['fuzz_server_errors']}, schema violations {result['fuzz_schema_violations']} "
            f"over {result['fuzz_operations']} operations, {result['fuzz_requests']} requests ({result['cpu']})"
        )
    print(json.dumps(result))
    return 0 if result["fuzz_server_errors"] == 0 and result["fuzz_schema_violations"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
