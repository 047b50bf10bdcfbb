from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from gmac_graph.measure.depth import (
    DepthFormatError,
    DepthStack,
    read_depth_png,
    sample_level,
    smooth_depth,
    write_depth_png,
)


def test_png_round_trip_and_scale(tmp_path: Path):
    d = np.array([[0.0, 1.2345], [2.0, 65.535]])
    write_depth_png(tmp_path / "d.png", d, 1000.0)
    back = read_depth_png(tmp_path / "d.png", 1000.0)
    np.testing.assert_allclose(back, np.round(d * 1000) / 1000)
    assert back[0, 0] == 0.0
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16


def test_8bit_png_is_rejected_with_its_path(tmp_path: Path):
    cv2.imwrite(str(tmp_path / "d8.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(DepthFormatError, match=r"d8.png: expected a 16-bit single-channel PNG, got uint8"):
        read_depth_png(tmp_path / "d8.png", 1000.0)
    with pytest.raises(DepthFormatError, match="file not found"):
        read_depth_png(tmp_path / "missing.png", 1000.0)


def test_bilinear_sampling_values_gradients_and_mask():
    H, W = 20, 30
    vv, uu = np.mgrid[0:H, 0:W]
    D = 1.0 + 0.01 * uu + 0.02 * vv  # a plane in image coordinates: bilinear is exact
    D[10, 10] = 0.0  # a hole: the four cells around it are invalid
    D[:, 25:] += 0.5  # a depth jump between columns 24 and 25
    st = DepthStack(raw=D[None], grad_sigma_px=0.0)
    uv = np.array([[3.25, 4.5], [10.5, 9.5], [24.5, 3.0], [-0.1, 3.0], [28.9, 18.9], [np.nan, 1.0]])
    s = st.sample(np.zeros(len(uv), dtype=np.int64), uv)
    assert s.value[0] == pytest.approx(1.0 + 0.01 * 3.25 + 0.02 * 4.5)
    np.testing.assert_allclose(s.grad[0], [0.01, 0.02], atol=1e-6)  # float32 corner table
    assert s.valid.tolist() == [True, False, False, False, True, False]
    assert np.all(s.value[~s.valid] == 0.0) and np.all(s.grad[~s.valid] == 0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_raw_sampling_is_the_level_sampling_without_its_table(seed: int) -> None:
    """sample_raw (four corners per point) gives exactly the values and validity of the raw level's
    table lookup, on maps with holes and jumps and at points inside, outside and on the border."""
    rng = np.random.default_rng(seed)
    F, H, W = 2, 24, 32
    vv, uu = np.mgrid[0:H, 0:W]
    D = np.stack([1.0 + 0.013 * uu + 0.021 * vv + f * 0.3 for f in range(F)])
    D += rng.normal(0.0, 0.002, D.shape)
    D[rng.random(D.shape) < 0.05] = 0.0  # holes
    D[:, :, 20:] += 0.4  # a depth jump
    st = DepthStack(raw=D)
    N = 4000
    uv = np.stack([rng.uniform(-2.0, W + 1.0, N), rng.uniform(-2.0, H + 1.0, N)], axis=1)
    uv[:50] = np.round(uv[:50])  # on pixel centres, the border among them
    uv[50:60, 0] = np.nan
    frame = rng.integers(0, F, N)
    fast = st.sample_raw(frame, uv)
    ref = sample_level(st.level(0.0), frame, uv, want_grad=False)
    assert 0.3 * N < fast.valid.sum() < 0.9 * N  # both kinds of points present
    np.testing.assert_array_equal(fast.valid, ref.valid)
    np.testing.assert_array_equal(fast.value, ref.value)


def test_edge_preserving_smoothing_keeps_the_jump():
    D = np.full((40, 40), 1.0)
    D[:, 20:] = 2.0
    D += np.random.default_rng(0).normal(scale=0.003, size=D.shape)
    S = smooth_depth(D, 3.0, 0.02, 0.01)
    # both sides denoised, neither pulled towards the other next to the edge
    assert np.std(S[:, 2:15] - 1.0) < 0.5 * np.std(D[:, 2:15] - 1.0)
    assert abs(np.median(S[:, 19]) - 1.0) < 0.01
    assert abs(np.median(S[:, 20]) - 2.0) < 0.01


def test_distance_to_edge():
    D = np.full((30, 30), 1.0)
    D[:, 15:] = 0.0
    st = DepthStack(raw=D[None])
    dist = st.distance_to_edge(
        np.zeros(3, dtype=np.int64), np.array([[2.0, 10.0], [13.0, 10.0], [20.0, 10.0]])
    )
    assert dist[0] > dist[1] > 0
    assert dist[2] == 0
