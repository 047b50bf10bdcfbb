"""The cycle, photometric and keypoint factors' Jacobians against central differences on the Pose3
manifold, per key, float64; Jacobians only when asked; the photometric residual vanishes where the
images agree. (The plane factor's own checks are in test_planes.py.)"""

from __future__ import annotations

import cv2
import gtsam
import numpy as np
import pytest

from gmac_graph.factors.common import robust_unit
from gmac_graph.factors.cycle import CycleMeasurement, cycle_factor, cycle_residual
from gmac_graph.factors.keypoints import KeypointMeasurement, keypoint_factor
from gmac_graph.factors.photo import PhotoMeasurement, photo_factor, photo_residual
from gmac_graph.geometry import backproject, invert, matrix_from_pose, project
from gmac_graph.measure.photometric import band_pass, band_values, bilinear
from gmac_graph.synthetic.generator import SyntheticOptions, make_rig
from tests.manifold import check_factor_jacobians

H, W = 120, 160
K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])


def poses(n: int, seed: int = 3) -> list[gtsam.Pose3]:
    rng = np.random.default_rng(seed)
    return [
        gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(scale=0.02, size=3)), rng.normal(scale=0.04, size=3))
        for _ in range(n)
    ]


def sample_uv(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(5, W - 6, n), rng.uniform(5, H - 6, n)], axis=1)


def planes(n: int, seed: int, slope: float = 0.004) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return sample_uv(n, seed), rng.uniform(1.5, 2.5, n), rng.normal(scale=slope, size=(n, 2))


def cycle_measurement(n: int, slope: float = 0.004) -> CycleMeasurement:
    uv = sample_uv(n, seed=4)
    X = backproject(K, uv, np.random.default_rng(5).uniform(1.5, 2.5, n))
    return CycleMeasurement(
        uv_i=uv,
        X_i=X,
        K_i=K,
        K_j=K,
        K_k=K,
        plane_j=planes(n, 6, slope),
        plane_k=planes(n, 7, slope),
        weight=0.7,
    )


def test_cycle_jacobians_through_both_frozen_planes():
    m = cycle_measurement(80)
    J = check_factor_jacobians(cycle_factor((0, 1, 2), m, robust_unit(160, "none", 1.0)), [0, 1, 2], poses(3))
    assert all(np.abs(j).sum(axis=1).min() > 0 for j in J)  # no masked rows: validity is frozen
    # the planes' slopes enter the Jacobians through both lifts
    flat = cycle_measurement(80, slope=0.0)
    J_flat = check_factor_jacobians(
        cycle_factor((0, 1, 2), flat, robust_unit(160, "none", 1.0)), [0, 1, 2], poses(3)
    )
    assert not np.allclose(J[1], J_flat[1])


def photo_measurement(n: int, n_sources: int) -> PhotoMeasurement:
    rng = np.random.default_rng(9)
    uv = sample_uv(n, seed=10)
    return PhotoMeasurement(
        X=backproject(K, uv, rng.uniform(1.0, 3.0, n)),
        source=rng.integers(0, n_sources, n),
        uv0=uv + rng.normal(scale=1.0, size=(n, 2)),
        d0=rng.normal(scale=0.5, size=n),
        grad=rng.normal(scale=0.3, size=(n, 2)),
        inv_sigma=rng.uniform(0.5, 2.0, n),
        K_j=K,
    )


def test_photo_jacobians_per_key_for_one_and_several_sources():
    for n_sources in (1, 2):
        m = photo_measurement(90, n_sources)
        keys = list(range(n_sources + 1))
        f = photo_factor(0, keys[1:], m, robust_unit(90, "none", 1.0))
        J = check_factor_jacobians(f, keys, poses(n_sources + 1, seed=11))
        for s in range(n_sources):  # each source's block holds only its own rows
            assert np.all(J[s + 1][m.source != s] == 0.0) and np.abs(J[s + 1][m.source == s]).sum() > 0


@pytest.mark.parametrize("band", [(1.5, 6.0), (1.0, 4.0)])
@pytest.mark.parametrize("shape", [(480, 640), (121, 161)])
def test_band_pass_at_half_resolution_matches_the_full_resolution_blur(
    band: tuple[float, float], shape: tuple[int, int]
) -> None:
    """The fine bands' wide blurs run at half resolution (pyrDown, blur, pyrUp): on a rendered
    room (smooth shading and texture at every scale) the band-passed image is within 0.5 % rms and
    3 % at worst of its spread of the one from full-resolution Gaussians, over the whole image,
    borders included (the half-resolution grid's borders lie a pixel off the image's at its right
    and bottom: unpadded, the last rows differ by 9 % on average, up to 33 %), odd sizes
    included."""
    rig = make_rig(
        SyntheticOptions(width=shape[1], height=shape[0], fx=0.8 * shape[1], n_cameras=2, n_frames=1)
    )
    img = rig.frames[0].images[rig.camera_ids[1]]
    got = band_values([img], band)[0]
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0
    dog = cv2.GaussianBlur(g, (0, 0), band[0]) - cv2.GaussianBlur(g, (0, 0), band[1])
    sub = dog[::4, ::4].ravel()
    dog /= 1.4826 * np.median(np.abs(sub - np.median(sub)))
    err = got - dog
    assert np.sqrt(np.mean(err**2)) < 0.005 * dog.std()
    assert np.abs(err).max() < 0.03 * dog.std()


def test_band_gradients_sampled_are_the_bilinear_central_differences() -> None:
    """``BandImages.sample``'s gradients equal the bilinear interpolation of the central-difference
    images (what the photometric rows' Jacobians read), to float32 rounding, inside the border."""
    rng = np.random.default_rng(3)
    img = (rng.random((60, 80, 3)) * 255).astype(np.uint8)
    band = band_pass([img, img[::-1].copy()])
    V = band.value.astype(np.float64)
    gu = np.zeros_like(V)
    gv = np.zeros_like(V)
    gu[:, :, 1:-1] = 0.5 * (V[:, :, 2:] - V[:, :, :-2])
    gv[:, 1:-1, :] = 0.5 * (V[:, 2:, :] - V[:, :-2, :])
    uv = np.stack([rng.uniform(1.0, 78.0, 500), rng.uniform(1.0, 58.0, 500)], axis=1)
    frame = rng.integers(0, 2, 500)
    value, g_u, g_v = band.sample(frame, uv)
    np.testing.assert_allclose(value, bilinear(band.value, frame, uv), rtol=0, atol=1e-12)
    np.testing.assert_allclose(g_u, bilinear(gu.astype(np.float32), frame, uv), rtol=0, atol=1e-5)
    np.testing.assert_allclose(g_v, bilinear(gv.astype(np.float32), frame, uv), rtol=0, atol=1e-5)
    assert np.abs(g_u).max() > 0.1 and np.abs(g_v).max() > 0.1


def test_photo_residual_vanishes_where_the_images_agree():
    """A textured plane seen by two cameras: at the true relative pose, i's band-passed intensity
    equals j's where the point lands; a 1 px shift of camera j is seen."""
    rng = np.random.default_rng(0)
    tex = (rng.random((H // 4, W // 4)) * 255).astype(np.uint8)
    img = np.asarray(np.kron(tex, np.ones((4, 4), dtype=np.uint8)), dtype=np.uint8)
    img = np.ascontiguousarray(np.stack([img] * 3, axis=-1))
    band = band_pass([img])
    # both cameras look at a fronto-parallel plane at 2 m; j is i shifted so that pixels move 2 px
    z = 2.0
    T_ref_j = np.eye(4)
    T_ref_j[0, 3] = 2.0 * z / K[0, 0]
    shifted = np.ascontiguousarray(np.roll(img, -2, axis=1))
    band_j = band_pass([shifted])
    uv = sample_uv(200, seed=1)
    uv[:, 0] = np.clip(uv[:, 0], 10, W - 12)
    X = backproject(K, uv, np.full(len(uv), z))
    frame = np.zeros(len(uv), dtype=np.int64)
    p = X @ invert(T_ref_j)[:3, :3].T + invert(T_ref_j)[:3, 3]
    uv_j = project(K, p)
    i0 = bilinear(band_j.value, frame, uv_j)
    c_i = bilinear(band.value, frame, uv)
    c_i *= float(c_i @ i0) / float(c_i @ c_i)  # each image is normalized by its own spread: the pair's gain
    _, g_u, g_v = band_j.sample(frame, uv_j)
    grad = np.stack([g_u, g_v], 1)
    m = PhotoMeasurement(
        X=X,
        source=np.zeros(len(uv), np.int64),
        uv0=uv_j,
        d0=i0 - c_i,
        grad=grad,
        inv_sigma=np.ones(len(uv)),
        K_j=K,
    )
    eye = (np.eye(3), np.zeros(3))
    r, _, _ = photo_residual([eye], (T_ref_j[:3, :3], T_ref_j[:3, 3]), m, False)
    assert np.median(np.abs(r)) < 0.05 * np.median(np.abs(c_i))
    off = T_ref_j.copy()
    off[0, 3] += z / K[0, 0]
    r_off, _, _ = photo_residual([eye], (off[:3, :3], off[:3, 3]), m, False)
    assert np.median(np.abs(r_off)) > 5 * np.median(np.abs(r))


def test_keypoint_jacobians():
    rng = np.random.default_rng(7)
    uv = sample_uv(50, seed=8)
    X = backproject(K, uv, rng.uniform(1.0, 3.0, 50))
    m = KeypointMeasurement(X_i=X, uv_j=uv + rng.normal(scale=2.0, size=uv.shape), K_j=K, inv_sigma_px=0.5)
    check_factor_jacobians(keypoint_factor(0, 1, m, robust_unit(100, "none", 1.0)), [0, 1], poses(2))


def test_jacobians_only_when_asked():
    T = [matrix_from_pose(p) for p in poses(3)]
    P = [(t[:3, :3], t[:3, 3]) for t in T]
    assert cycle_residual((P[0], P[1], P[2]), cycle_measurement(20), False).J is None
    m = photo_measurement(20, 1)
    r, J_s, J_t = photo_residual([P[0]], P[1], m, False)
    r2, J_s2, _J_t2 = photo_residual([P[0]], P[1], m, True)
    assert J_s is None and J_t is None and J_s2 is not None and J_s2.shape == (20, 6)
    np.testing.assert_array_equal(r, r2)


def test_a_factor_evaluated_again_at_the_same_values_answers_the_same_and_elsewhere_afresh():
    """A factor's callback remembers its last evaluation (iSAM2 relinearizes at unchanged values):
    at the same values again it gives the same residual and Jacobians, at other values (another
    linearization point, or a Jacobian-free error in between) what a fresh factor gives there."""
    m = photo_measurement(60, 2)
    f = photo_factor(0, [1, 2], m, robust_unit(60, "none", 1.0))

    def at(ps: list[gtsam.Pose3]) -> gtsam.Values:
        v = gtsam.Values()
        for k, p in enumerate(ps):
            v.insert(k, p)
        return v

    a, b = at(poses(3, seed=3)), at(poses(3, seed=4))
    for values in (a, a, b, a, b, b):
        fresh = photo_factor(0, [1, 2], m, robust_unit(60, "none", 1.0))
        assert f.error(values) == fresh.error(values)  # a Jacobian-free call in between
        got, want = f.linearize(values), fresh.linearize(values)
        assert np.array_equal(got.jacobian()[0], want.jacobian()[0])
        assert np.array_equal(got.jacobian()[1], want.jacobian()[1])
    assert not np.allclose(f.linearize(a).jacobian()[1], f.linearize(b).jacobian()[1])
