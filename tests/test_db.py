"""The metadata database opened by several processes at once (server, CLI, collection workers)."""

from __future__ import annotations

import subprocess
import sys

from sqlalchemy import inspect

from tactilab.backend.storage.db import init_db


def test_processes_creating_the_same_fresh_database_at_once_all_succeed(tmp_path):
    url = f"sqlite:///{tmp_path / 'fresh.db'}"
    code = f"from tactilab.backend.storage.db import init_db; init_db({url!r})"
    procs = [subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True) for _ in range(6)]
    failures = [p.stderr.read()[-500:] for p in procs if p.wait(60) != 0]
    assert failures == []
    sessions = init_db(url)
    tables = set(inspect(sessions.kw["bind"]).get_table_names())
    assert {"datasets", "demos", "policies", "jobs", "campaigns", "trials", "perturbations", "analysis_cache"} <= tables
