"""The README's commands work after the README's install (``pip install -e .``, no extras).

Two checks: every third-party module that the application and the examples import is installed
by the main dependencies (their requirement closure, read from ``pyproject.toml`` and the
installed distributions' metadata), and the cheap README commands run through the installed
``tactilab`` script at small size. Left out here, each run by its own tests: ``sim run``
(tests/test_sim_cli.py), ``demo collect`` (test_collect_cli.py), ``train`` / ``export`` /
``torchrun`` (minutes; test_training.py, test_policy_export.py), ``serve`` (test_server.py),
``study`` and ``study report`` (test_study.py), ``doctor`` (test_doctor.py) and every ``bench``
(minutes at their real sizes; test_bench_api.py) — together they would take this test past its budget.
"""

from __future__ import annotations

import ast
import importlib.metadata as md
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

from helpers.rosbags_fixture import write_ros1_bag
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parent.parent
TACTILAB = Path(sys.executable).with_name("tactilab")
IMPORT_NAME_DISTRIBUTIONS = {"pinocchio": "pin"}
"""Modules whose distribution the installed metadata does not name (pin installs under cmeel.prefix)."""
HARDWARE_EXTRAS = ("panda", "evetac", "realsense", "hardware")


def _normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _closure(requirements: list[str], extras_of: dict[str, set[str]] | None = None) -> set[str]:
    """Distribution names installed by ``requirements`` and, recursively, by what they require."""
    seen: set[str] = set()
    todo = [Requirement(r) for r in requirements]
    while todo:
        req = todo.pop()
        name = _normalise(req.name)
        if name in seen and not req.extras:
            continue
        seen.add(name)
        try:
            requires = md.distribution(req.name).requires or []
        except md.PackageNotFoundError:
            continue
        for text in requires:
            sub = Requirement(text)
            env_extras = req.extras or {""}
            if sub.marker is None or any(sub.marker.evaluate({"extra": e}) for e in env_extras):
                if _normalise(sub.name) not in seen or sub.extras:
                    todo.append(sub)
    return seen


def _third_party_imports() -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}
    for folder in ("app", "backend", "policy", "robot", "frontend", "examples"):
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else ([node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
                )
                for name in names:
                    top = name.split(".")[0]
                    if top not in sys.stdlib_module_names and top != "tactilab":
                        found.setdefault(top, []).append(str(path.relative_to(ROOT)))
    return found


def test_every_imported_module_comes_with_the_main_dependencies():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    installed = _closure(project["dependencies"])
    hardware = _closure([r for extra in HARDWARE_EXTRAS for r in project["optional-dependencies"][extra]])
    distributions = md.packages_distributions()
    missing = []
    for module, files in sorted(_third_party_imports().items()):
        names = {_normalise(d) for d in distributions.get(module, [IMPORT_NAME_DISTRIBUTIONS.get(module, module)])}
        if not names & (installed | hardware):
            missing.append(f"{module} ({', '.join(sorted(names))}) imported by {files[0]}")
    assert missing == [], "not installed by `pip install -e .`: " + "; ".join(missing)
    assert "httpx" in installed  # tactilab bench api, examples/api_client.py


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(TACTILAB), *args], capture_output=True, text=True, timeout=240, cwd=cwd)
    assert proc.returncode == 0, f"tactilab {' '.join(args)} exited {proc.returncode}: {proc.stderr[-2000:]}"
    return proc


def _last_json(proc: subprocess.CompletedProcess) -> dict:
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_readme_commands_run_from_the_installed_script(tmp_path):
    data = ["--data-dir", str(tmp_path / "data")]
    assert "dataset" in _run("--help", cwd=tmp_path).stdout
    demo = _last_json(
        _run("demo", "record", "--dataset", "D", "--coverage", "14", "--angle", "10", "--seed", "1", *data, cwd=tmp_path)
    )
    assert demo["status"] == "complete" and demo["frame_counts"]["proprio"] > 1000
    listing = _last_json(_run("demo", "list", "--dataset", "D", "--json", *data, cwd=tmp_path))
    assert [d["id"] for d in listing["demos"]] == [demo["id"]]
    stats = _last_json(_run("dataset", "stats", "D", "--json", *data, cwd=tmp_path))
    assert stats["complete"] == 1
    exported = _last_json(
        _run("dataset", "export-lerobot", "D", str(tmp_path / "lerobot"), "--fps", "5", "--json", *data, cwd=tmp_path)
    )
    assert exported["episodes"] == 1 and exported["video_files"] == 2

    # the thesis' topic map from examples/, on bags named as its labels file says
    bags = [str(write_ros1_bag(tmp_path / name, seconds=0.2)) for name in ("demo_001.bag", "demo_002.bag")]
    topics = str(ROOT / "examples" / "thesis_rosbag_topics.toml")
    imported = _last_json(
        _run("dataset", "import-rosbag", *bags, "--dataset", "ros", "--topics", topics, "--json", *data, cwd=tmp_path)
    )
    assert [d["outcome"] for d in imported["demos"]] == ["lit", "broken"]
