"""How often a policy's Evetac observation shows the contact onset, with and without the window.

    python docs/evetac_onset.py DATASET_DIR [--windows 1 10]

For every recorded demonstration of DATASET_DIR (``<data-dir>/datasets/<name>``) it takes the
observations a 10 Hz policy gets, finds the first firm contact (|F| > 0.8 N after the
demonstrator's pushes are over, t > 2 s) and counts the clustered events of each observation
(event pixels with at least two event neighbours: shot noise is isolated, a pressed gel moves
whole dots). A demo "shows the onset" when one of the observations of the first 0.3 s of
contact has more clustered events than the 99th percentile of the approach's observations (and
at least 20). Prints one JSON line; the numbers of docs/results.md come from it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from tactilab.policy.episodes.reader import EpisodeReader
from tactilab.robot.evetac_frames import NO_EVENT, merge_frames

F_DS_HZ = 10.0
FIRM_CONTACT_N = 0.8
PUSHES_OVER_S = 2.0
ONSET_S = 0.3


def clustered_events(frame: np.ndarray) -> int:
    """Event pixels of ``frame`` with at least two event pixels among their 8 neighbours."""
    events = (frame != NO_EVENT).astype(np.float32)
    neighbours = cv2.boxFilter(events, -1, (3, 3), normalize=False) - events
    return int(np.count_nonzero((events > 0) & (neighbours >= 2)))


def demo_counts(path: Path, window: int) -> tuple[np.ndarray, np.ndarray]:
    """(approach counts, onset counts) of one demo's observations with a ``window``-frame Evetac window."""
    reader = EpisodeReader(path)
    frame_t, frames = reader.timestamps("evetac"), reader.read("evetac", "frames")
    proprio_t = reader.timestamps("proprio")
    force_n = np.linalg.norm(reader.read("proprio", "wrench")[:, :3], axis=1)
    firm = (force_n > FIRM_CONTACT_N) & (proprio_t > PUSHES_OVER_S)
    contact_t = proprio_t[np.argmax(firm)]
    ticks = np.arange(1.0 / F_DS_HZ, min(frame_t[-1], proprio_t[-1]), 1.0 / F_DS_HZ)
    latest = np.searchsorted(frame_t, ticks + 1e-6) - 1
    counts = np.array([clustered_events(merge_frames(frames[max(0, i - window + 1) : i + 1])) for i in latest])
    since = ticks - contact_t
    return counts[(since < -ONSET_S) & (ticks > PUSHES_OVER_S)], counts[(since >= 0) & (since < ONSET_S)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset_dir", type=Path)
    parser.add_argument("--windows", type=int, nargs="+", default=[1, 10])
    args = parser.parse_args()
    demos = sorted((args.dataset_dir / "episodes").glob("*.zarr"))
    if not demos:
        raise SystemExit(f"no episodes under {args.dataset_dir / 'episodes'}")
    out: dict = {"demos": len(demos)}
    for window in args.windows:
        per_demo = [demo_counts(d, window) for d in demos]
        threshold = max(float(np.percentile(np.concatenate([a for a, _ in per_demo]), 99)), 20.0)
        shown = sum(bool((onset > threshold).any()) for _, onset in per_demo)
        out[f"window_{window}"] = {
            "onset_shown": shown,
            "approach_p99": threshold,
            "onset_median": float(np.median(np.concatenate([o for _, o in per_demo]))),
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
