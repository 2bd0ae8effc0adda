"""Run the scripted demonstrator once in the simulated cell and look at what the sensors saw.

    python examples/sim_demo.py --coverage 21 --angle -10 --seed 4 --out /tmp/tactilab_demo

Prints the outcome and event times, and writes PNGs of the three sensor
images at first contact and mid-strike into ``--out``.
"""

from __future__ import annotations

import argparse
import math

from tactilab.robot.sim.cell import MatchPose, SimCellConfig
from tactilab.robot.sim.sim_bench import run_demo
from tactilab.robot.sim.snapshot import SnapshotRecorder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--coverage", type=float, default=14.0, help="coverage class, mm")
    parser.add_argument("--angle", type=float, default=10.0, help="angle class, degrees")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--out", default="sim_demo_snapshots")
    args = parser.parse_args()

    recorder = SnapshotRecorder(args.out)
    cell, demo, wall_s = run_demo(MatchPose(args.coverage, args.angle), args.seed, SimCellConfig(), observer=recorder.attach)
    result = cell.result()
    print(f"true pose: coverage {cell.true_coverage_m * 1e3:.1f} mm, angle {math.degrees(cell.true_angle_rad):.1f} deg")
    print(f"outcome: {result.outcome.value}")
    print(f"first contact {result.first_contact_t_s} s, ignition {result.ignition_t_s} s, end {result.end_t_s:.2f} s")
    print(f"phases: {', '.join(f'{name}@{t:.2f}s' for name, t in demo.phase_log)}")
    print(f"{cell.time_s():.1f} simulated s in {wall_s:.2f} wall s ({cell.time_s() / wall_s:.1f}x real time)")
    for path in recorder.write(cell, demo):
        print("wrote", path)


if __name__ == "__main__":
    main()
