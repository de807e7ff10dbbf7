"""Matching (mutual NN, ratio test, Hamming) and robust geometry (homography, fundamental) on synthetic data."""

import numpy as np
import pytest
import torch

from glfeat.match import GEOMETRY_MODELS, mutual_nn_match, mutual_nn_match_hamming, verify_geometry

torch.set_num_threads(1)


def unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def random_descriptors(n, d=128, seed=0):
    return unit(np.random.default_rng(seed).normal(size=(n, d)))


# ------------------------------------------------------------------------------------------------ mutual NN
def test_permutation_recovered_exactly_numpy():
    desc0 = random_descriptors(300)
    perm = np.random.default_rng(1).permutation(300)
    noisy = unit(desc0[perm] + 0.05 * np.random.default_rng(2).normal(size=desc0.shape))
    matches, scores = mutual_nn_match(desc0, noisy)
    assert matches.dtype == np.int64 and scores.dtype == np.float32
    assert matches.shape == (300, 2) and scores.shape == (300,)
    # noisy[j] is desc0[perm[j]]: match (i, j) must have perm[j] == i, and every i matched in increasing order
    np.testing.assert_array_equal(matches[:, 0], np.arange(300))
    np.testing.assert_array_equal(perm[matches[:, 1]], matches[:, 0])
    np.testing.assert_allclose(scores, np.sum(desc0[matches[:, 0]] * noisy[matches[:, 1]], axis=1), atol=1e-5)


def test_torch_input_gives_torch_output_equal_to_numpy():
    desc0 = random_descriptors(200, seed=3)
    desc1 = unit(desc0[::-1] + 0.3 * np.random.default_rng(4).normal(size=desc0.shape))
    m_np, s_np = mutual_nn_match(desc0, desc1, ratio=0.9)
    m_t, s_t = mutual_nn_match(torch.from_numpy(desc0), torch.from_numpy(desc1), ratio=0.9)
    assert isinstance(m_t, torch.Tensor) and m_t.dtype == torch.int64 and m_t.device.type == "cpu"
    assert isinstance(s_t, torch.Tensor) and s_t.dtype == torch.float32
    np.testing.assert_array_equal(m_t.numpy(), m_np)
    np.testing.assert_allclose(s_t.numpy(), s_np, atol=1e-6)
    assert 0 < len(m_np) <= 200


def test_only_mutual_pairs_are_kept():
    # desc1[0] and desc1[1] are both closest to desc0[0]; desc1[1] is closer, so only (0, 1) is mutual
    desc0 = unit(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    desc1 = unit(np.array([[1.0, 0.5, 0.0], [1.0, 0.1, 0.0]]))
    matches, _ = mutual_nn_match(desc0, desc1)
    np.testing.assert_array_equal(matches, [[0, 1]])


def test_exact_ties_go_to_the_lowest_index():
    desc1 = random_descriptors(6, seed=16)
    desc0 = desc1[[0, 1, 2, 3, 3, 4, 5]]  # rows 3 and 4 are the same descriptor
    matches, _ = mutual_nn_match(desc0, desc1)
    np.testing.assert_array_equal(matches, [[0, 0], [1, 1], [2, 2], [3, 3], [5, 4], [6, 5]])
    bits = np.random.default_rng(17).integers(0, 256, size=(6, 32), dtype=np.uint8)
    hm, hd = mutual_nn_match_hamming(bits[[0, 1, 2, 3, 3, 4, 5]], bits)
    np.testing.assert_array_equal(hm, matches)
    assert (hd == 0).all()


def test_ratio_test_removes_ambiguous_matches():
    base = random_descriptors(50, seed=5)
    desc0 = base.copy()
    desc1 = unit(base + 0.01 * np.random.default_rng(6).normal(size=base.shape))
    # image 1 gets a near-copy of desc1[7]: desc0[7] has two almost equally near candidates (0->1 ambiguity)
    desc1 = np.concatenate([desc1, unit(desc1[7:8] + 1e-3 * np.random.default_rng(7).normal(size=(1, 128)))])
    # image 0 gets a near-copy of desc0[20]: desc1[20] has two candidates in image 0 (1->0 ambiguity)
    desc0 = np.concatenate([desc0, unit(desc0[20:21] + 1e-3 * np.random.default_rng(8).normal(size=(1, 128)))])

    plain, _ = mutual_nn_match(desc0, desc1)
    pairs = {tuple(p) for p in plain.tolist()}
    clean = {(i, i) for i in range(50) if i not in (7, 20)}
    assert clean <= pairs and len(pairs) == 50
    assert len(pairs & {(7, 7), (7, 50)}) == 1 and len(pairs & {(20, 20), (50, 20)}) == 1

    filtered, _ = mutual_nn_match(desc0, desc1, ratio=0.8)
    kept = {tuple(p) for p in filtered.tolist()}
    assert not any(p[0] == 7 for p in kept), "ambiguous 0->1 match survived the ratio test"
    assert not any(p[1] == 20 for p in kept), "ambiguous 1->0 match survived the ratio test"
    assert kept == clean


def reference_mutual(sim: np.ndarray, ratio: float | None) -> set[tuple[int, int]]:
    """Mutual NN with the two-way ratio test, element by element over the same similarity matrix (sorted rows and
    columns, first index among ties)."""
    dist = np.sqrt(np.clip(2.0 - 2.0 * sim.astype(np.float64), 0.0, None))
    out = set()
    for i in range(sim.shape[0]):
        j = int(np.argmax(sim[i]))
        if int(np.argmax(sim[:, j])) != i:
            continue
        if ratio is not None:
            row, col = np.sort(dist[i]), np.sort(dist[:, j])
            if len(row) > 1 and not row[0] < ratio * row[1]:
                continue
            if len(col) > 1 and not col[0] < ratio * col[1]:
                continue
        out.add((i, j))
    return out


@pytest.mark.parametrize("ratio", [None, 0.8, 0.95, 1.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_equal_an_element_by_element_reference(ratio, seed):
    rng = np.random.default_rng(seed)
    desc1 = random_descriptors(300, d=16, seed=seed)
    desc0 = unit(desc1[rng.integers(0, 300, 260)] + 0.2 * rng.normal(size=(260, 16)))
    desc0[:20] = desc1[rng.integers(0, 300, 20)]  # exact copies: ties in rows and columns
    desc1[rng.integers(0, 300, 10)] = desc1[rng.integers(0, 300, 10)]
    sim = torch.from_numpy(desc0) @ torch.from_numpy(desc1).t()
    matches, scores = mutual_nn_match(desc0, desc1, ratio=ratio)
    assert {tuple(m) for m in matches.tolist()} == reference_mutual(sim.numpy(), ratio)
    np.testing.assert_array_equal(scores, sim.numpy()[matches[:, 0], matches[:, 1]])


def test_min_similarity_removes_weak_matches():
    desc0 = random_descriptors(40, seed=9)
    desc1 = desc0.copy()
    desc1[30:] = random_descriptors(10, seed=10)  # unrelated: any mutual match there has low similarity
    matches, scores = mutual_nn_match(desc0, desc1, min_similarity=0.9)
    np.testing.assert_array_equal(matches, np.stack([np.arange(30)] * 2, axis=1))
    assert (scores >= 0.9).all()
    loose, _ = mutual_nn_match(desc0, desc1)
    assert len(loose) > 30


@pytest.mark.parametrize("n0,n1", [(0, 10), (10, 0), (0, 0)])
def test_empty_inputs_give_typed_empty_results(n0, n1):
    desc0, desc1 = random_descriptors(max(n0, 1))[:n0], random_descriptors(max(n1, 1))[:n1]
    m, s = mutual_nn_match(desc0, desc1, ratio=0.8)
    assert m.shape == (0, 2) and m.dtype == np.int64 and s.shape == (0,) and s.dtype == np.float32
    mt, st = mutual_nn_match(torch.from_numpy(desc0), torch.from_numpy(desc1))
    assert mt.shape == (0, 2) and mt.dtype == torch.int64 and st.dtype == torch.float32
    bm, bd = mutual_nn_match_hamming(np.zeros((n0, 32), np.uint8), np.zeros((n1, 32), np.uint8))
    assert bm.shape == (0, 2) and bm.dtype == np.int64 and bd.shape == (0,)


def test_single_candidate_passes_ratio_test():
    desc0 = random_descriptors(5, seed=11)
    matches, _ = mutual_nn_match(desc0, desc0[2:3], ratio=0.5)
    np.testing.assert_array_equal(matches, [[2, 0]])


def test_invalid_inputs_raise():
    d = random_descriptors(5)
    with pytest.raises(ValueError, match="dimensions"):
        mutual_nn_match(d, d[:, :64])
    with pytest.raises(TypeError, match="numpy arrays or two torch tensors"):
        mutual_nn_match(d, torch.from_numpy(d))
    with pytest.raises(TypeError, match="mutual_nn_match_hamming"):
        mutual_nn_match(np.zeros((3, 32), np.uint8), np.zeros((3, 32), np.uint8))
    with pytest.raises(ValueError, match="ratio"):
        mutual_nn_match(d, d, ratio=1.5)
    with pytest.raises(ValueError, match="min_similarity"):
        mutual_nn_match(d, d, min_similarity=2.0)
    with pytest.raises(ValueError, match="2-D"):
        mutual_nn_match(d[0], d)
    with pytest.raises(TypeError, match="uint8"):
        mutual_nn_match_hamming(d, d)


def test_hamming_matches_and_distances():
    rng = np.random.default_rng(12)
    desc0 = rng.integers(0, 256, size=(200, 32), dtype=np.uint8)
    perm = rng.permutation(200)
    desc1 = desc0[perm].copy()
    # flip 3 random bits of every descriptor of image 1
    for row in desc1:
        for bit in rng.choice(256, size=3, replace=False):
            row[bit // 8] ^= np.uint8(1 << (bit % 8))
    matches, dists = mutual_nn_match_hamming(desc0, desc1)
    assert matches.shape == (200, 2) and dists.dtype == np.int64
    np.testing.assert_array_equal(perm[matches[:, 1]], matches[:, 0])
    brute = np.unpackbits(desc0[matches[:, 0]] ^ desc1[matches[:, 1]], axis=1).sum(1)
    np.testing.assert_array_equal(dists, brute)
    assert (dists == 3).all()
    mt, dt = mutual_nn_match_hamming(torch.from_numpy(desc0), torch.from_numpy(desc1), max_distance=3)
    assert isinstance(mt, torch.Tensor) and isinstance(dt, torch.Tensor)
    np.testing.assert_array_equal(mt.numpy(), matches)
    none, _ = mutual_nn_match_hamming(desc0, desc1, max_distance=2)
    assert none.shape == (0, 2)


# ------------------------------------------------------------------------------------------------- geometry
def project(h, pts):
    p = np.c_[pts, np.ones(len(pts))] @ h.T
    return p[:, :2] / p[:, 2:]


def test_homography_recovered_with_outliers():
    rng = np.random.default_rng(13)
    h_true = np.array([[0.9, 0.1, 30.0], [-0.05, 1.1, 10.0], [2e-4, -1e-4, 1.0]])
    pts0 = rng.uniform(0, 640, size=(300, 2))
    pts1 = project(h_true, pts0) + rng.normal(scale=0.3, size=(300, 2))
    outlier = np.zeros(300, bool)
    outlier[rng.choice(300, 90, replace=False)] = True
    pts1[outlier] = rng.uniform(0, 640, size=(90, 2))
    far = np.linalg.norm(project(h_true, pts0) - pts1, axis=1) > 20
    assert (far == outlier).all()  # the synthetic outliers really are off the model
    matches = np.stack([np.arange(300)] * 2, axis=1)
    res = verify_geometry(pts0, pts1, matches, "homography", threshold=3.0)
    assert res.model == "homography" and res.matrix.shape == (3, 3) and res.matrix.dtype == np.float64
    np.testing.assert_array_equal(res.inliers, ~outlier)
    corners = np.array([[0, 0], [639, 0], [0, 479], [639, 479]], float)
    assert np.abs(project(res.matrix, corners) - project(h_true, corners)).max() < 1.0


def test_fundamental_from_two_view_scene():
    rng = np.random.default_rng(14)
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    X = np.c_[rng.uniform(-2, 2, 400), rng.uniform(-1.5, 1.5, 400), rng.uniform(4, 9, 400)]
    angle = np.radians(8)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([-0.8, 0.05, 0.1])
    x0 = (X @ K.T)[:, :2] / X[:, 2:]
    Xc1 = X @ R.T + t
    x1 = (Xc1 @ K.T)[:, :2] / Xc1[:, 2:]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F_true = np.linalg.inv(K).T @ tx @ R @ np.linalg.inv(K)

    def epipolar_distance(F, a, b):
        lines = np.c_[a, np.ones(len(a))] @ F.T
        return np.abs(np.sum(lines * np.c_[b, np.ones(len(b))], axis=1)) / np.linalg.norm(lines[:, :2], axis=1)

    outlier = np.zeros(400, bool)
    outlier[rng.choice(400, 100, replace=False)] = True
    x1[outlier] = rng.uniform(0, 640, size=(100, 2))
    far = epipolar_distance(F_true, x0, x1) > 10  # keep only outliers far from their epipolar line
    keep = ~outlier | far
    x0, x1, outlier = x0[keep], x1[keep], outlier[keep]
    matches = np.stack([np.arange(len(x0))] * 2, axis=1)
    res = verify_geometry(x0, x1, matches, model="fundamental", threshold=1.0)
    assert res.model == "fundamental" and res.matrix.shape == (3, 3)
    np.testing.assert_array_equal(res.inliers, ~outlier)
    assert epipolar_distance(res.matrix, x0[~outlier], x1[~outlier]).max() < 0.5
    assert abs(np.linalg.det(res.matrix)) < 1e-6 * np.linalg.norm(res.matrix) ** 3  # rank 2


@pytest.mark.parametrize("model", sorted(GEOMETRY_MODELS))
def test_too_few_matches_give_no_model(model):
    n = GEOMETRY_MODELS[model] - 1
    pts = np.random.default_rng(15).uniform(0, 100, size=(n, 2))
    res = verify_geometry(pts, pts + 1, np.stack([np.arange(n)] * 2, axis=1), model=model)
    assert res.matrix is None and res.inliers.shape == (n,) and not res.inliers.any()
    empty = verify_geometry(pts, pts, np.zeros((0, 2), np.int64), model=model)
    assert empty.matrix is None and empty.inliers.shape == (0,)


def test_degenerate_points_do_not_raise():
    pts = np.zeros((20, 2))
    res = verify_geometry(pts, pts, np.stack([np.arange(20)] * 2, axis=1))
    assert res.matrix is None and not res.inliers.any()


def test_verify_geometry_accepts_torch_and_validates():
    pts = torch.rand(10, 2) * 100
    matches, _ = mutual_nn_match(torch.eye(10), torch.eye(10))
    res = verify_geometry(pts, pts + 5, matches, "homography")
    assert res.matrix is not None and res.inliers.all()
    np.testing.assert_allclose(res.matrix / res.matrix[2, 2], [[1, 0, 5], [0, 1, 5], [0, 0, 1]], atol=1e-3)
    with pytest.raises(ValueError, match="fundamental"):
        verify_geometry(pts, pts, matches, model="affine")
    with pytest.raises(ValueError, match="out of range"):
        verify_geometry(pts, pts, np.array([[0, 10]]))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        verify_geometry(np.zeros((5, 3)), pts, matches[:5])
