"""Run an exported tactilab policy with numpy and onnxruntime alone: no tactilab, torch or OpenCV.

    python examples/standalone_policy.py EXPORT_DIR [--sampler ddim-10] [--seed 0]

Everything it does is written down in docs/policy-format.md; this file is that document as code.
Given an export folder (``tactilab export``), it builds an observation from grey frames of the
recorded sizes and the pose in ``--pose`` (default: the centre of the pose normaliser), runs the
encoders, the condition graph and the sampler, and prints the action chunk as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import onnxruntime as ort

SUPPORTED_FORMAT = "tactilab.policy.onnx/1"


# ------------------------------------------------------------------ images
def area_taps(n_in: int, n_out: int) -> list[list[tuple[int, np.float32]]]:
    """Per output pixel along one axis: the (input index, weight) pairs of an area-averaging shrink.

    Output pixel i covers input [i·s, (i+1)·s) with s = n_in / n_out; each input pixel it touches
    counts with its overlap / s (float32, as OpenCV's INTER_AREA computes them).
    """
    scale = n_in / n_out
    taps = []
    for i in range(n_out):
        start, end = i * scale, (i + 1) * scale
        cell = min(scale, n_in - start)
        first, last = math.ceil(start), min(math.floor(end), n_in - 1)
        first = min(first, last)
        row = []
        if first - start > 1e-3:
            row.append((first - 1, np.float32((first - start) / cell)))
        row += [(j, np.float32(1.0 / cell)) for j in range(first, last)]
        if end - last > 1e-3:
            row.append((last, np.float32(min(end - last, 1.0, cell) / cell)))
        taps.append(row)
    return taps


def resize_area(image: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """(H, W, C) uint8 → (h, w, C) uint8, OpenCV's ``cv2.resize(…, interpolation=cv2.INTER_AREA)`` when shrinking.

    Whole-number factors: the box mean rounded half up (OpenCV's integer path). Otherwise rows
    then columns accumulated in float32 in input order, rounded half to even — the same pixels.
    """
    H, W = image.shape[:2]
    h, w = out_hw
    if H % h == 0 and W % w == 0:
        fy, fx = H // h, W // w
        sums = image.astype(np.int64).reshape(h, fy, w, fx, -1).sum(axis=(1, 3))
        return ((sums + fy * fx // 2) // (fy * fx)).astype(np.uint8)
    src = image.astype(np.float32)
    across = np.stack([sum((src[:, j] * wt for j, wt in row), np.zeros_like(src[:, 0])) for row in area_taps(W, w)], axis=1)
    down = np.stack([sum((across[j] * wt for j, wt in row), np.zeros_like(across[0])) for row in area_taps(H, h)], axis=0)
    return np.clip(np.rint(down), 0, 255).astype(np.uint8)


def preprocess(frame: np.ndarray, spec: dict, norm: dict) -> np.ndarray:
    """A recorded frame (H, W[, C]) uint8 → the encoder input (C, h, w) float32."""
    if spec["interpolation"] not in ("INTER_AREA", 3):  # format 1 wrote OpenCV's flag: 3 is INTER_AREA
        raise ValueError(f"this example implements INTER_AREA only, the manifest asks for {spec['interpolation']!r}")
    frame = frame[..., None] if frame.ndim == 2 else frame
    H, W = frame.shape[:2]
    if spec.get("roi_hw"):
        h, w = spec["roi_hw"]
        dy, dx = spec.get("roi_offset", (0, 0))
        y0, x0 = (H - h) // 2 + dy, (W - w) // 2 + dx
        frame = frame[y0 : y0 + h, x0 : x0 + w]
    out_hw = tuple(spec["out_hw"])
    if frame.shape[:2] != out_hw:
        frame = resize_area(frame, out_hw)
    mean = np.asarray(norm["mean"], np.float64)
    std = np.asarray(norm["std"], np.float64)
    std = np.where(std < norm.get("eps", 1e-3), 1.0, std)
    scale = (1.0 / (255.0 * std)).astype(np.float32).reshape(-1, 1, 1)
    bias = (-mean / std).astype(np.float32).reshape(-1, 1, 1)
    return frame.transpose(2, 0, 1).astype(np.float32) * scale + bias


# ------------------------------------------------------------------ poses
def minmax(norm: dict) -> tuple[np.ndarray, np.ndarray]:
    """(centre, half range) of a min-max normaliser; a range below eps gets half range 1."""
    lo, hi = np.asarray(norm["min"], np.float64), np.asarray(norm["max"], np.float64)
    half = (hi - lo) / 2.0
    return (hi + lo) / 2.0, np.where(half * 2.0 < norm.get("eps", 1e-6), 1.0, half)


def normalize_pose(pose: np.ndarray, norms: dict) -> np.ndarray:
    """[x, y, z, qx, qy, qz, qw] → normalised float32: quaternion hemisphere, then [-1, 1] scaling."""
    pose = np.asarray(pose, np.float64).copy()
    reference = norms.get("quat_reference")
    if reference is not None and pose[3:7] @ np.asarray(reference, np.float64) < 0:
        pose[3:7] = -pose[3:7]
    centre, half = minmax(norms["lowdim"]["obs.ee_pose"])
    return ((pose - centre) / half).astype(np.float32)


# ------------------------------------------------------------------ the policy
class StandalonePolicy:
    """An export folder on onnxruntime: :meth:`act` turns T_o observations into T_a poses."""

    def __init__(self, export_dir: str | Path):
        self.dir = Path(export_dir)
        self.manifest = m = json.loads((self.dir / "manifest.json").read_text())
        if m.get("format") != SUPPORTED_FORMAT:
            raise ValueError(f"{export_dir}: format {m.get('format')!r}, this reader knows {SUPPORTED_FORMAT!r}")
        self.norms = json.loads((self.dir / m["normalizers"]).read_text())
        self.scheduler = json.loads((self.dir / m["scheduler"]).read_text())
        self.sensors = list(m["sensors"])
        files = m["files"]["fp32"]
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1

        def session(name: str):
            return ort.InferenceSession(str(self.dir / name), options, providers=["CPUExecutionProvider"])

        self.encoders = {s: session(files["encoders"][s]) for s in self.sensors}
        self.condition = session(files["condition"])
        self.denoiser = session(files["denoiser"])

    def memory(self, frames: dict[str, list[np.ndarray]], poses: list[np.ndarray]) -> np.ndarray:
        """The condition graph's output for T_o recorded frames per sensor and T_o poses (oldest first)."""
        io = self.manifest["io"]
        feeds = {}
        for s in self.sensors:
            images = np.stack([preprocess(f, self.manifest["image_specs"][s], self.norms["images"][s]) for f in frames[s]])
            latent = self.encoders[s].run([io["encoder"]["output"]], {io["encoder"]["input"]: images})[0]
            feeds[io["condition"]["inputs"][s]] = latent[None]
        feeds[io["condition"]["inputs"]["ee_pose"]] = np.stack([normalize_pose(p, self.norms) for p in poses])[None]
        return self.condition.run([io["condition"]["output"]], feeds)[0]

    def sample(self, memory: np.ndarray, sampler: str, noise: np.ndarray, step_noise: np.ndarray | None) -> np.ndarray:
        """The normalised chunk (1, T_p, 7): one denoiser call and one update per exported step
        (DDPM / DDIM: ε-prediction updates; flow: velocity Euler steps)."""
        table = self.scheduler["samplers"][sampler]
        names = self.manifest["io"]["denoiser"]
        x = noise.astype(np.float32)
        if table["kind"] == "flow":  # rectified flow: K Euler steps x += dt * v, clipped once after the last
            for c in table["coefficients"]:
                feeds = {
                    names["inputs"]["noisy"]: x,
                    names["inputs"]["timestep"]: np.array([c["t"]], np.int64),
                    names["inputs"]["memory"]: memory,
                }
                x = (x + c["dt"] * self.denoiser.run([names["output"]], feeds)[0]).astype(np.float32)
            return np.clip(x, -1.0, 1.0) if self.scheduler["clip_sample"] else x
        for i, c in enumerate(table["coefficients"]):
            feeds = {
                names["inputs"]["noisy"]: x,
                names["inputs"]["timestep"]: np.array([c["t"]], np.int64),
                names["inputs"]["memory"]: memory,
            }
            eps = self.denoiser.run([names["output"]], feeds)[0]
            x0 = (x - c["sqrt_one_minus_ab_t"] * eps) / c["sqrt_ab_t"]
            if self.scheduler["clip_sample"]:
                x0 = np.clip(x0, -1.0, 1.0)
            x = c["c_x0"] * x0 + (c["c_xt"] * x if table["kind"] == "ddpm" else c["c_eps"] * eps)
            if c["sigma"] > 0.0:
                x = x + c["sigma"] * step_noise[i]
            x = x.astype(np.float32)
        return x

    def act(self, frames, poses, sampler: str | None = None, noise=None, step_noise=None, seed: int = 0) -> np.ndarray:
        """(T_a, 7) TCP poses from T_o observations: sample, undo the action scaling, keep T_a rows, unit quaternions."""
        sampler = sampler or self.scheduler["default"]
        h = self.manifest["horizons"]
        rng = np.random.default_rng(seed)
        shape = (1, int(h["pred"]), 7)
        noise = rng.standard_normal(shape, dtype=np.float32) if noise is None else np.asarray(noise, np.float32).reshape(shape)
        steps = len(self.scheduler["samplers"][sampler]["coefficients"])
        if step_noise is None:
            step_noise = rng.standard_normal((steps, *shape), dtype=np.float32)
        step_noise = np.asarray(step_noise, np.float32).reshape(steps, *shape)
        chunk = self.sample(self.memory(frames, poses), sampler, noise, step_noise)[0]
        centre, half = minmax(self.norms["lowdim"]["action"])
        start = int(h.get("action_start", int(h["obs"]) - 1))
        actions = (chunk.astype(np.float64) * half + centre)[start : start + int(h["action"])]
        if self.manifest.get("action_frame") == "relative_position":
            actions[:, :3] += np.asarray(poses[-1], np.float64)[:3]
        actions[:, 3:7] /= np.maximum(np.linalg.norm(actions[:, 3:7], axis=1, keepdims=True), 1e-12)
        return actions


RECORDED_SHAPES = {"gelsight": (120, 160, 3), "evetac": (120, 160), "realsense": (240, 320, 3)}
"""Frame sizes the simulator records (the real drivers record GelSight and Evetac alike)."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("export_dir")
    parser.add_argument("--sampler", default=None, help="an exported sampler key (default: the manifest's)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    policy = StandalonePolicy(args.export_dir)
    T_o = int(policy.manifest["horizons"]["obs"])
    frames = {s: [np.full(RECORDED_SHAPES[s], 127, np.uint8)] * T_o for s in policy.sensors}
    pose = minmax(policy.norms["lowdim"]["obs.ee_pose"])[0]
    actions = policy.act(frames, [pose] * T_o, args.sampler, seed=args.seed)
    print(json.dumps({"sampler": args.sampler or policy.scheduler["default"], "actions": actions.round(6).tolist()}))


if __name__ == "__main__":
    main()
