"""Child process of the SIGKILL test in tests/test_episode_store.py.

Records a seeded simulated demonstration into the episode at ``argv[1]``
and prints ``t=<simulated s>`` every 0.25 s of simulated time (after the
samples up to that time have been handed to the writer). ``argv[2]`` (optional,
default 2) caps the pace at that many simulated seconds per wall second, about
the pace of a real recording (the writer's lag, in simulated seconds, grows with
the pace); 0 runs unpaced. It never closes the episode: once the demonstration
is over it waits to be killed, so the parent's SIGKILL always lands on a recording.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from tactilab.policy.episodes.format import default_stream_specs
from tactilab.policy.episodes.writer import EpisodeWriter
from tactilab.robot.sim.cell import MatchPose, SimCellConfig, SimWorkCell
from tactilab.robot.sim.demonstrator import Demonstrator


def main() -> None:
    path = Path(sys.argv[1])
    pace = float(sys.argv[2]) if len(sys.argv) > 2 else 2.0
    cell = SimWorkCell(SimCellConfig(), MatchPose(14.0, 10.0), seed=3)
    writer = EpisodeWriter(path, default_stream_specs(), {"seed": 3, "pose": [14.0, 10.0]})
    cell.subscribe(writer.append)
    demonstrator = Demonstrator(cell)
    next_report = [0.25]
    started = time.perf_counter()

    def driver(c: SimWorkCell) -> bool:
        t = c.time_s()
        if t >= next_report[0]:
            if pace > 0:
                time.sleep(max(0.0, started + t / pace - time.perf_counter()))
            print(f"t={t:.3f}", flush=True)
            next_report[0] += 0.25
        return demonstrator(c)

    print("recording", flush=True)
    started = time.perf_counter()
    cell.run(20.0, driver=driver)
    print(f"finished t={cell.time_s():.3f}", flush=True)
    time.sleep(120.0)  # wait for the SIGKILL; never close


if __name__ == "__main__":
    main()
