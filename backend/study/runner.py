"""Run a study end to end, resumably: collect → (screen →) train → export → evaluate → robustness → analyses.

State lives in ``<data>/studies/<name>/study.json`` (each stage: ``done``, start / end times,
outputs) and in the database (demos, policies, trials keyed by ``plan_key``). A rerun
skips finished stages; a training stage resumes from its last checkpoint; a trial stage
runs only the trials that have no finished row, so a killed study loses at most the trials
in flight (their rows stay ``running`` and are marked ``failed`` on the next start).
"""

from __future__ import annotations

import json
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import sessionmaker

from tactilab.backend.storage.models import TrialRow
from tactilab.backend.study.lock import study_lock
from tactilab.backend.study.plan import StudyPlan
from tactilab.backend.study.screen import candidate_run_dir, candidate_seed, choose_candidate, screen_row
from tactilab.backend.study.stages import ComboStages, combo_slug
from tactilab.backend.study.study_trials import Progress, mark_interrupted, run_trials
from tactilab.backend.training.policies import register_policy


class StudyState:
    """The study's ``study.json``: stage records, written atomically after every change."""

    def __init__(self, folder: Path, plan: StudyPlan):
        self.folder = Path(folder)
        self.path = self.folder / "study.json"
        self.folder.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        if self.path.exists():
            self.data = json.loads(self.path.read_text())
        else:
            self.data = {"plan": plan.as_dict(), "stages": {}, "created_at": time.time()}
            self.save()

    def save(self) -> None:
        with self._lock:
            self._write()

    def _write(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1, default=str))
        tmp.replace(self.path)

    def stage(self, key: str) -> dict:
        return self.data["stages"].setdefault(key, {"done": False})

    def begin(self, key: str) -> dict:
        st = self.stage(key)
        st.setdefault("started_at", time.time())
        st["resumed"] = st.get("resumed", -1) + 1
        self.save()
        return st

    @contextmanager
    def running(self, key: str, heartbeat_s: float = 30.0) -> Iterator[None]:
        """Add the block's wall time to the stage's ``active_s``, saved every ``heartbeat_s``.

        A stage resumed in a later session would otherwise count the hours nobody ran it;
        a killed run loses at most one heartbeat of the count.
        """
        st = self.stage(key)
        mark = [time.time()]
        stop = threading.Event()

        def add_elapsed() -> None:
            with self._lock:  # the heartbeat thread and the stage's own thread both get here
                now = time.time()
                st["active_s"] = round(st.get("active_s", 0.0) + now - mark[0], 3)
                mark[0] = now
                self._write()

        def beat() -> None:
            while not stop.wait(heartbeat_s):
                add_elapsed()

        thread = threading.Thread(target=beat, name=f"study-heartbeat-{key}", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()
            add_elapsed()

    def finish(self, key: str, **outputs) -> None:
        """Mark the stage done; ``minutes`` is its running time (``wall_minutes``: first start to end)."""
        st = self.stage(key)
        st.update(outputs, done=True, finished_at=time.time())
        st["wall_minutes"] = round((st["finished_at"] - st["started_at"]) / 60.0, 3)
        st["minutes"] = round(st["active_s"] / 60.0, 3) if "active_s" in st else st["wall_minutes"]
        self.save()


def _stage(state: StudyState, key: str, progress: Progress | None, fn: Callable[[dict], dict]) -> dict:
    st = state.stage(key)
    if st.get("done"):
        return st
    st = state.begin(key)
    if progress:
        progress("stage", {"stage": key, "state": "running"})
    with state.running(key):
        outputs = fn(st) or {}
    state.finish(key, **outputs)
    if progress:
        progress("stage", {"stage": key, "state": "done", "minutes": state.stage(key)["minutes"]})
    return state.stage(key)


def run_study(
    data_dir: Path,
    sessions: sessionmaker,
    plan: StudyPlan,
    name: str | None = None,
    progress: Progress | None = None,
    database_url: str | None = None,
    only: tuple[str, ...] | None = None,
) -> dict:
    """Run (or continue) the study; returns its state (stage records).

    ``only``: combination slugs (``RS-GS``) to work on this time, in the plan's order; the
    others are left for a later run (ValueError for a slug the plan does not have).
    StudyRunning if another process works on this study now.
    """
    name = name or plan.name
    combinations = _chosen_combinations(plan, only)
    if plan.dataset:
        recorded_demo_count(sessions, plan.dataset)  # no demos to train on: refused before the study's folder exists
    with study_lock(Path(data_dir) / "studies" / name, name):
        return _run_stages(Path(data_dir), sessions, plan, name, combinations, progress, database_url)


def _run_stages(
    data_dir: Path,
    sessions: sessionmaker,
    plan: StudyPlan,
    name: str,
    combinations,
    progress: Progress | None,
    database_url: str | None,
) -> dict:
    state = StudyState(data_dir / "studies" / name, plan)
    # A later run with more seeds extends the study; the report reads how many were asked for here.
    state.data["plan"]["seeds"] = max(int(state.data["plan"].get("seeds", 1)), plan.seeds)
    state.save()
    study = _StudyRun(data_dir, sessions, plan, name, state, progress, database_url)
    mark_interrupted(sessions, name)

    def collect_stage(_st):
        from tactilab.backend.demos.collection import collect

        if plan.dataset:
            return {"dataset": study.dataset, "recorded": 0, "total": recorded_demo_count(sessions, study.dataset)}
        summary = collect(data_dir, sessions, study.dataset, plan.collection_plan, resume=True, workers=plan.workers)
        return {"dataset": study.dataset, "recorded": summary["recorded"], "total": summary["total"]}

    _stage(state, "collect", progress, collect_stage)
    for sensors in combinations:
        for seed in range(plan.seeds):
            study.combination(tuple(sensors), seed)
    return state.data


class _StudyRun:
    """The stages of one combination and training seed: train → export → evaluate (→ at its own
    latency → robustness → pose recovery, seed 0 only)."""

    def __init__(
        self,
        data_dir: Path,
        sessions: sessionmaker,
        plan: StudyPlan,
        name: str,
        state: StudyState,
        progress: Progress | None,
        database_url: str | None,
    ):
        self.data_dir, self.sessions, self.plan, self.name = data_dir, sessions, plan, name
        self.state, self.progress, self.database_url = state, progress, database_url
        self.dataset = plan.dataset_of(name)

    def combination(self, sensors: tuple[str, ...], seed: int) -> None:
        keys = ComboStages.of(sensors, seed)
        run_dir, train_seed = self.state.folder / "runs" / keys.tag, seed
        if self.plan.screen_candidates > 1:
            screened = _stage(self.state, keys.screen, self.progress, lambda _st: self._screen(sensors, seed, run_dir, keys))
            run_dir, train_seed = Path(screened["chosen_run_dir"]), int(screened["chosen_seed"])
        _stage(self.state, keys.train, self.progress, lambda _st: self._train(sensors, train_seed, run_dir, keys))
        exported = _stage(self.state, keys.export, self.progress, lambda _st: self._export(run_dir, keys))
        policy_id, export_dir = exported["policy_id"], exported["export_dir"]
        self._add_int8_models(run_dir, export_dir)
        plan = self.plan
        jobs = [(p, 1000 * k + i, None) for k in range(plan.eval_trials_per_pose) for i, p in enumerate(plan.eval_poses)]
        evaluated = _stage(self.state, keys.eval, self.progress, lambda _st: self._trials(keys.eval, policy_id, export_dir, jobs))
        if seed:
            return
        if plan.latency_eval:
            latency_ms = evaluated.get("median_inference_ms") or self._median_inference_ms(keys.eval) or 0.0
            self.state.stage(keys.eval_latency)["latency_ms"] = latency_ms  # the report shows it while the stage runs
            self.state.save()
            _stage(
                self.state,
                keys.eval_latency,
                self.progress,
                lambda _st: {
                    **self._trials(keys.eval_latency, policy_id, export_dir, jobs, latency_s=latency_ms / 1e3),
                    "latency_ms": latency_ms,
                },
            )
        for kind in plan.perturbations:
            rjobs = [(plan.eval_poses[k % len(plan.eval_poses)], 500_000 + k, kind) for k in range(plan.robustness_trials)]
            _stage(
                self.state,
                keys.robust(kind),
                self.progress,
                lambda _st, rjobs=rjobs, key=keys.robust(kind): self._trials(key, policy_id, export_dir, rjobs),
            )
        if plan.pose_recovery:
            _stage(self.state, keys.pose_recovery, self.progress, lambda _st: _pose_recovery(export_dir))

    def _screen(self, sensors: tuple[str, ...], seed: int, run_dir: Path, keys: ComboStages) -> dict:
        """Train each candidate seed to the screen epoch; the lowest held-out score goes on (:mod:`.screen`)."""
        plan, candidates = self.plan, []
        for j in range(plan.screen_candidates):
            cand_seed, cand_dir = candidate_seed(seed, j), candidate_run_dir(run_dir, j)
            self._train(sensors, cand_seed, cand_dir, keys, until_epoch=plan.screen_epochs, stage=keys.screen)
            row = screen_row(cand_dir, plan.screen_epochs)
            candidates.append(
                {"candidate": j, "seed": cand_seed, "run_dir": str(cand_dir), "epoch": row.get("epoch")}
                | {k: row.get(f"test_action_{k}") for k in ("score", "err_mm", "err_deg")}
            )
        chosen = choose_candidate(candidates)
        return {"candidates": candidates, "chosen_seed": chosen["seed"], "chosen_run_dir": chosen["run_dir"]}

    def _train(
        self,
        sensors: tuple[str, ...],
        seed: int,
        run_dir: Path,
        keys: ComboStages,
        until_epoch: int | None = None,
        stage: str | None = None,
    ) -> dict:
        from tactilab.backend.training.demo_source import demos_for
        from tactilab.policy.train import runlog
        from tactilab.policy.train.cpu_threads import usable_cores
        from tactilab.policy.train.trainer import TrainConfig, train
        from tactilab.robot.machine import cpu_model

        plan = self.plan
        config = TrainConfig(
            dataset=self.dataset,
            sensors=sensors,
            preset=plan.preset,
            epochs=plan.train_epochs,
            max_steps=plan.train_max_steps,
            split=plan.train_split,
            data_dir=str(self.data_dir),
            database_url=self.database_url,
            run_dir=str(run_dir),
            preset_overrides=plan.train_overrides(),
            seed=seed,
            **plan.train_options,
        )
        resume = (run_dir / "latest.pt").exists()

        def report(event: dict) -> None:
            if self.progress and event.get("kind") == "epoch":
                self.progress(
                    "epoch",
                    {
                        "stage": stage or keys.train,
                        "seed": seed,
                        **{k: event.get(k) for k in ("epoch", "epochs", "train_loss", "test_action_err_mm")},
                    },
                )

        summary = train(config, report, demos=demos_for(config), resume=resume, until_epoch=until_epoch)
        final = summary.get("final") or {}
        epoch_s = [r["epoch_s"] for r in runlog.read_metrics(run_dir) if r.get("epoch_s")]
        return {
            # The minutes only compare on one machine in one state: the CPU and the epoch time say which.
            "machine": cpu_model(),
            "threads": usable_cores(),
            "epoch_s_median": round(float(np.median(epoch_s)), 2) if epoch_s else None,
            "run_dir": str(run_dir),
            "seed": seed,
            "best_epoch": summary.get("best_epoch"),
            "epochs": summary.get("epochs"),
            "steps": summary.get("steps"),
            "train_wall_s": summary.get("wall_s"),
            "test_action_err_mm": final.get("test_action_err_mm"),
            "test_action_err_deg": final.get("test_action_err_deg"),
            "test_action_score": final.get("test_action_score"),
        }

    def _int8_trials(self) -> bool:
        return self.plan.rollout_options.get("precision") == "int8"

    def _write_export(self, run_dir: Path, out: Path) -> None:
        from tactilab.policy.export import export_policy

        export_policy(run_dir / "best.pt", out_dir=out, exporter=self.plan.exporter, int8=self._int8_trials())

    def _export(self, run_dir: Path, keys: ComboStages) -> dict:
        out = run_dir / "onnx"
        self._write_export(run_dir, out)
        info = register_policy(self.sessions, out, name=f"study-{self.name}-{keys.tag}", run_dir=run_dir, dataset=self.dataset)
        return {"policy_id": info.id, "export_dir": str(out)}

    def _add_int8_models(self, run_dir: Path, export_dir: str) -> None:
        """Re-export with the int8 models when the trials ask for them and the export (made before the
        study was resumed with ``--precision int8``) lacks them; same weights, same folder."""
        from tactilab.policy.runtime.sessions import load_manifest

        if self._int8_trials() and "int8" not in load_manifest(export_dir)["files"]:
            self._write_export(run_dir, Path(export_dir))

    def _trials(self, stage: str, policy_id: int, export_dir: str, jobs, latency_s: float = 0.0) -> dict:
        out = run_trials(
            self.data_dir,
            self.sessions,
            self.plan,
            self.name,
            stage,
            policy_id,
            export_dir,
            jobs,
            self.progress,
            latency_s=latency_s,
        )
        return {**out, "median_inference_ms": self._median_inference_ms(stage)}

    def _median_inference_ms(self, stage: str) -> float | None:
        """Median over the stage's trials of each trial's median inference time (observation to chunk), ms:
        the policy's own latency on this machine, measured while the trials ran."""
        with self.sessions() as session:
            rows = session.scalars(
                select(TrialRow).where(TrialRow.plan_key.like(f"study:{self.name}:{stage}:%"), TrialRow.status == "complete")
            ).all()
            totals = [float(t) for r in rows if (t := ((r.timing or {}).get("median_ms") or {}).get("total")) is not None]
        return round(float(np.median(totals)), 3) if totals else None


def _pose_recovery(export_dir: str) -> dict:
    from tactilab.backend.analysis import collect_pose_latents

    result = collect_pose_latents(export_dir, seed=0)
    return {"labels": result.labels, "similarity": result.similarity.round(4).tolist()}


def recorded_demo_count(sessions: sessionmaker, dataset: str) -> int:
    """How many kept demos ``dataset`` holds (ValueError naming it when it has none)."""
    from sqlalchemy import func

    from tactilab.backend.storage.models import DatasetRow, DemoRow, DemoStatus

    with sessions() as session:
        n = session.scalar(
            select(func.count(DemoRow.id))
            .join(DatasetRow)
            .where(DatasetRow.name == dataset, DemoRow.status == DemoStatus.COMPLETE.value)
        )
    if not n:
        raise ValueError(f"dataset {dataset!r} has no recorded demos: record it first (or leave out --demos-from)")
    return n


def _chosen_combinations(plan: StudyPlan, only: tuple[str, ...] | None) -> tuple[tuple[str, ...], ...]:
    if not only:
        return plan.combinations
    slugs = {combo_slug(c): c for c in plan.combinations}
    unknown = [s for s in only if s not in slugs]
    if unknown:
        raise ValueError(f"plan {plan.name!r} has no combination {', '.join(unknown)}; it has {', '.join(slugs)}")
    return tuple(c for slug, c in slugs.items() if slug in only)
