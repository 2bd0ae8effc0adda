"""Temporal ensembling of overlapping action chunks."""

from __future__ import annotations

import numpy as np
import pytest

from tactilab.policy.runtime.ensemble import ChunkEnsemble


def chunk(x0: float, n: int = 4, quat=(0.0, 0.0, 0.0, 1.0)) -> np.ndarray:
    out = np.zeros((n, 7))
    out[:, 0] = x0 + 0.01 * np.arange(n)
    out[:, 3:] = quat
    return out


def test_one_chunk_passes_through_and_overlaps_are_weighted_oldest_first():
    ens = ChunkEnsemble(decay=0.0)
    ens.add(0, chunk(0.0))
    np.testing.assert_allclose(ens.blend(0), chunk(0.0))
    ens.add(1, chunk(0.1))
    blended = ens.blend(1)
    assert blended.shape == (4, 7)
    # Steps 1..3 are covered by both chunks (plain mean with decay 0); step 4 by the newest only.
    np.testing.assert_allclose(blended[:3, 0], (chunk(0.0)[1:, 0] + chunk(0.1)[:3, 0]) / 2)
    assert blended[3, 0] == pytest.approx(chunk(0.1)[3, 0])

    heavy = ChunkEnsemble(decay=5.0)
    heavy.add(0, chunk(0.0))
    heavy.add(1, chunk(0.1))
    w = np.exp(-5.0 * np.arange(2))
    assert heavy.blend(1)[0, 0] == pytest.approx((w[0] * 0.01 + w[1] * 0.1) / w.sum())


def test_old_chunks_drop_out_and_quaternion_signs_are_aligned():
    ens = ChunkEnsemble(decay=0.0)
    q = np.array([0.0, 0.0, np.sin(0.1), np.cos(0.1)])
    ens.add(0, chunk(0.0, 2, q))
    ens.add(1, chunk(0.0, 2, -q))  # the same rotation, other hemisphere
    np.testing.assert_allclose(np.abs(ens.blend(1)[0, 3:]), np.abs(q), atol=1e-12)
    ens.add(5, chunk(1.0, 2))
    np.testing.assert_allclose(ens.blend(5), chunk(1.0, 2))  # nothing older covers steps 5, 6
    with pytest.raises(ValueError, match="decay"):
        ChunkEnsemble(-1.0)
