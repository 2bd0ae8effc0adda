"""Evaluate two exported policies alone and as one ensemble on the same protocol trials.

    python examples/evaluate_ensemble.py [--policy DIR --policy DIR2] [--trials-per-pose 1] [--time-limit 14]

Without ``--policy`` two tiny untrained policies (two seeds) are exported first (a few seconds each):
they will not light the match, but the protocol runs as in a study's evaluation — 18 poses with grasp
error, the study's trial seeds — and prints each policy's success with its Wilson 95 % interval, then
the ensemble's (the arm follows the mean of both policies' chunks). ``tactilab evaluate`` is the same
from the command line.
"""

from __future__ import annotations

import argparse
import tempfile

from tactilab.backend.trials.protocol_eval import evaluate_exports
from tactilab.backend.trials.rollout import RolloutConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", action="append", help="export folder; give it twice (default: two tiny untrained exports)")
    parser.add_argument("--trials-per-pose", type=int, default=1)
    parser.add_argument("--time-limit", type=float, default=14.0, help="simulated seconds per trial at most")
    args = parser.parse_args()
    policies = args.policy
    if not policies:
        from tactilab.policy.export.untrained import cached_export

        root = tempfile.mkdtemp(prefix="tactilab-example-")
        policies = [str(cached_export(root, seed=seed)[0]) for seed in (0, 1)]
    if len(policies) != 2:
        parser.error("give --policy twice (or not at all)")
    rollout = RolloutConfig(time_limit_s=args.time_limit)
    for name, members in (("policy 1", policies[:1]), ("policy 2", policies[1:]), ("ensemble", policies)):
        r = evaluate_exports(members, args.trials_per_pose, rollout)
        lo, hi = r["success_ci95"]
        outcomes = ", ".join(f"{k} {v}" for k, v in r["outcomes"].items())
        print(f"{name}: lit {r['lit']} of {r['trials']} (Wilson 95 % {100 * lo:.0f}–{100 * hi:.0f} %): {outcomes}")


if __name__ == "__main__":
    main()
