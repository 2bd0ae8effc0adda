"""Run one closed-loop trial of an exported policy in the simulated cell and print what it produced.

    python examples/run_trial.py [--policy EXPORT_DIR] [--coverage 14] [--angle 0] [--seed 1] [--chunk-samples 4]

Without ``--policy`` a tiny untrained policy is exported first (a few seconds): it will not
light the match, but every part of the loop runs — observation FIFO, ONNX encoders and
denoiser, interpolation to 1 kHz, the impedance controller, the match physics, the outcome.
``--chunk-samples K`` follows the mean of K draws per inference (what lifted the trained
full-sensor policies most, docs/results.md).
"""

from __future__ import annotations

import argparse
import tempfile

from tactilab.backend.trials.rollout import RolloutConfig, run_policy_trial
from tactilab.policy.runtime import OnnxPolicy
from tactilab.robot.sim.cell import MatchPose


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", help="export folder (tactilab export output)")
    parser.add_argument("--coverage", type=float, default=14.0)
    parser.add_argument("--angle", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--time-limit", type=float, default=6.0, help="simulated seconds at most")
    parser.add_argument("--chunk-samples", type=int, default=1, help="chunks drawn and averaged per inference")
    args = parser.parse_args()
    export_dir = args.policy
    if export_dir is None:
        from tactilab.policy.export.untrained import cached_export

        export_dir = cached_export(tempfile.mkdtemp(prefix="tactilab-example-"))[0]
    policy = OnnxPolicy(export_dir, chunk_samples=args.chunk_samples)
    config = RolloutConfig(time_limit_s=args.time_limit, chunk_samples=args.chunk_samples)
    rec = run_policy_trial(policy, MatchPose(args.coverage, args.angle), args.seed, config=config)
    s = rec.summary()
    print(f"outcome: {s['outcome']}  (first contact {s['first_contact_t_s']}, ignition {s['ignition_t_s']})")
    print(f"true in-hand pose: {s['true_coverage_mm']:.1f} mm, {s['true_angle_deg']:.1f} deg")
    print(f"inferences: {s['inferences']}  median ms: " + ", ".join(f"{k} {v:.1f}" for k, v in s["median_timing_ms"].items()))
    print("latents per modality: " + ", ".join(f"{k} {v.shape}" for k, v in rec.latents.items()))
    print(f"predicted chunks {rec.predicted.shape}, executed path {rec.executed.shape}, wall {s['wall_s']:.1f} s")


if __name__ == "__main__":
    main()
