"""schemathesis against a live uvicorn server: no server errors, every reply as the OpenAPI declares.

Two runs with a fixed seed and a bounded number of examples per operation: on an empty data
folder, then with a tiny dataset (one recorded demo, one discarded) so that ids resolve and
the gone paths are reached.
"""

from __future__ import annotations

from web_server import running_server

from tactilab.app.api_fuzz import fuzz_live_server
from tactilab.app.api_fuzz_bench import record_tiny_dataset

EXAMPLES_PER_OPERATION = 6
SEED = 20261218


def assert_clean(report: dict) -> None:
    assert report["fuzz_operations"] >= 40 and report["fuzz_requests"] > 5 * report["fuzz_operations"], report
    assert report["fuzz_server_errors"] == 0, report["fuzz_failures"]
    assert report["fuzz_schema_violations"] == 0, report["fuzz_failures"]


def test_fuzzing_finds_no_server_error_and_no_schema_violation(tmp_path):
    with running_server(tmp_path / "empty", idle_cell=False) as server:
        assert_clean(fuzz_live_server(server.url, server.token, seed=SEED, max_examples=EXAMPLES_PER_OPERATION))
    with running_server(tmp_path / "tiny", idle_cell=False) as server:
        record_tiny_dataset(server.url, server.token)
        assert_clean(fuzz_live_server(server.url, server.token, seed=SEED, max_examples=EXAMPLES_PER_OPERATION))
