"""`tactilab demo collect` through real subprocesses: SIGKILL mid-collection, then --resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from sqlalchemy import select

from tactilab.backend.storage.db import default_database_url, init_db
from tactilab.backend.storage.models import DemoRow


def tactilab(*args: str, data_dir) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "tactilab.app.cli", *args, "--data-dir", str(data_dir)],
        capture_output=True,
        text=True,
        timeout=240,
    )


def statuses(data_dir) -> list[tuple[str | None, str]]:
    sessions = init_db(default_database_url(data_dir))
    try:
        with sessions() as session:
            return [(row.plan_key, row.status) for row in session.scalars(select(DemoRow).order_by(DemoRow.id))]
    finally:  # polled every 50 ms: no engine's connections left open for the garbage collector
        sessions.kw["bind"].dispose()


def test_killed_collection_resumes_without_duplicates(tmp_path):
    data_dir = tmp_path / "data"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tactilab.app.cli",
            "demo",
            "collect",
            "--dataset",
            "k",
            "--plan",
            "tiny",
            "--workers",
            "1",
            "--data-dir",
            str(data_dir),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, "collection ended before it could be killed"
            assert time.monotonic() < deadline, "no demo completed in time"
            rows = statuses(data_dir) if (data_dir / "tactilab.db").exists() else []
            if any(status == "complete" for _, status in rows) and any(status == "recording" for _, status in rows):
                break
            time.sleep(0.05)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    # The pool's worker notices its parent is gone and exits (it polls every 0.5 s).
    time.sleep(1.5)

    resumed = tactilab("demo", "collect", "--dataset", "k", "--plan", "tiny", "--resume", "--json", data_dir=data_dir)
    assert resumed.returncode == 0, resumed.stderr
    summary = json.loads(resumed.stdout.strip().splitlines()[-1])
    assert summary["total"] == 3 and summary["recorded"] + summary["already_present"] == 3

    rows = statuses(data_dir)
    complete = [key for key, status in rows if status == "complete"]
    assert sorted(complete) == ["tiny:000", "tiny:001", "tiny:002"], rows
    assert all(status in ("complete", "incomplete") for _, status in rows)

    orphans = subprocess.run(["pgrep", "-f", f"--data-dir {data_dir}"], capture_output=True, text=True).stdout.split()
    assert orphans == [], f"collection workers outlived their killed parent: {orphans}"

    stats = tactilab("dataset", "stats", "k", "--json", data_dir=data_dir)
    assert stats.returncode == 0, stats.stderr
    grid = json.loads(stats.stdout.strip().splitlines()[-1])["counts_grid"]
    assert grid["14"]["-10"] == 2 and grid["21"]["20"] == 1


def test_collect_cli_rejects_bad_input_without_writing(tmp_path):
    data_dir = tmp_path / "data"
    unknown = tactilab("demo", "collect", "--dataset", "x", "--plan", "huge", data_dir=data_dir)
    assert unknown.returncode == 2 and "unknown plan 'huge'" in unknown.stderr
    bad_seed = tactilab(
        "demo", "record", "--dataset", "x", "--coverage", "14", "--angle", "10", "--seed", "-4", data_dir=data_dir
    )
    assert bad_seed.returncode == 2 and "--seed" in bad_seed.stderr
    bad_pose = tactilab("demo", "record", "--dataset", "x", "--coverage", "13", "--angle", "10", data_dir=data_dir)
    assert bad_pose.returncode == 2 and "coverage 13 mm is not a class" in bad_pose.stderr
    missing = tactilab("dataset", "stats", "nope", data_dir=data_dir)
    assert missing.returncode == 2 and "no dataset named 'nope'" in missing.stderr
    assert statuses(data_dir) == []


def test_the_plan_help_names_every_collection_plan():
    import argparse

    from tactilab.app.cli import build_parser
    from tactilab.backend.demos.collection import PLANS

    def subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
        action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        return action.choices[name]

    collect = subparser(subparser(build_parser(), "demo"), "collect")
    help_text = next(a.help for a in collect._actions if "--plan" in a.option_strings)
    named = {word.strip(",;()") for word in help_text.split()}
    assert set(PLANS) <= named, sorted(set(PLANS) - named)
