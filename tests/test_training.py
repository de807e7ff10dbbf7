"""Training code: samplers, match distribution, annotators, rewards and the policy-gradient loss on tiny tensors,
the data pipelines, and short real training runs (loss goes down, checkpoints resume exactly, export loads)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from glfeat import GLFeat, GLFeatConfig
from glfeat.training import config as tconfig
from glfeat.training.__main__ import main as training_main
from glfeat.training.config import TrainConfig, from_dict, load_config
from glfeat.training.data import (
    Camera,
    HomographyTriplets,
    PosedScene,
    PosedTriplets,
    fit_crop,
    list_images,
    pairwise_homographies,
    photometric,
    random_views,
    read_strecha_camera,
    scale_transform,
)
from glfeat.training.rewards import (
    annotate,
    epipolar_correct,
    epipolar_distances,
    fundamental_from_cameras,
    homography_correct,
    reinforce_loss,
    reward_matrix,
)
from glfeat.training.sampling import (
    MatchDistribution,
    calibrated,
    cell_log_probs,
    sample_keypoints,
    sampled_descriptors,
    score_logits,
    tile,
)
from glfeat.training.trainer import (
    Trainer,
    build_architecture,
    build_model,
    export_checkpoint,
    read_metrics,
    revalidate,
    schedule_at,
    step_generator,
    train,
    triplet_loss,
)
from tests.data_paths import data_root

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors: threading only adds overhead (and contention with a training run on the same machine)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


# ------------------------------------------------------------------------------------------------- helpers
def textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A uint8 RGB image with structure at several scales (blobs, lines, noise) for synthetic training."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for s in (4, 16, 64):
        small = rng.uniform(0, 1, size=(max(2, h // s), max(2, w // s), 3)).astype(np.float32)
        img += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    for _ in range(12):
        p0 = tuple(int(v) for v in rng.integers(0, [w, h]))
        p1 = tuple(int(v) for v in rng.integers(0, [w, h]))
        cv2.line(img, p0, p1, tuple(float(c) for c in rng.uniform(0, 3, 3)), 2)
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


def simple_camera(f: float = 100.0, cx: float = 50.0, cy: float = 40.0, centre=(0.0, 0.0, 0.0), rot=None) -> Camera:
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]], np.float64)
    r = np.eye(3) if rot is None else np.asarray(rot, np.float64)
    return Camera(K, r, np.asarray(centre, np.float64), (100, 80))


def rotation_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


@pytest.fixture
def photo_root(tmp_path: Path) -> Path:
    """A tiny data root: 4 training and 2 held-out photos, no posed scenes."""
    for i in range(4):
        (tmp_path / "photos" / "train").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / "photos" / "train" / f"{i}.png"), textured(120, 160, seed=i))
    for i in range(2):
        (tmp_path / "photos" / "val").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / "photos" / "val" / f"{i}.png"), textured(120, 160, seed=100 + i))
    return tmp_path


def tiny_config(**overrides) -> TrainConfig:
    base = {
        "name": "tiny",
        "seed": 3,
        "log_every": 1,
        "checkpoint_every": 2,
        "model": {"gem": True, "start": "scratch", "bn": "train"},
        "data": {
            "photo_dirs": ["photos"],
            "val_photo_dirs": ["photos/val"],
            "val_scene": None,
            "epipolar_fraction": 0.0,
            "homography": {"crop": 64, "source_scale": [1.2, 1.5], "tries": 5},
        },
        "schedule": {"steps": 4, "epoch_steps": 2, "penalty_warmup_steps": 2, "lr": 1e-3, "lr_pretrained": 1e-3},
        "validation": {"every": 2, "pairs": 2, "size": 64, "max_keypoints": 64},
    }
    for key, value in overrides.items():
        base[key] = {**base[key], **value} if isinstance(value, dict) else value
    return from_dict(base)


# -------------------------------------------------------------------------------------------------- config
def test_config_defaults_and_shipped_configs_load():
    cfg = TrainConfig()
    assert from_dict(cfg.to_dict()) == cfg
    for path in sorted((REPO / "configs").glob("*.json")):
        loaded = load_config(path)
        assert loaded.name == path.stem
        assert loaded.data.val_scene not in (loaded.data.train_scenes or ())


@pytest.mark.parametrize(
    "bad, message",
    [
        ({"loss": {"lambda_fp": 0.5}}, "lambda_fp"),
        ({"loss": {"lambda_kp": 0.01}}, "lambda_kp"),
        ({"loss": {"lambda_tp": -1.0}}, "lambda_tp"),
        ({"loss": {"cell": 7}}, "cell"),
        ({"schedule": {"lr": 0.0}}, "lr"),
        ({"bogus": 1}, "unknown config keys"),
        ({"schedule": {"bogus": 1}}, "schedule"),
        ({"data": {"photo_dirs": ["homography"]}}, "test set"),
        ({"data": {"epipolar_fraction": 1.5}}, "epipolar_fraction"),
        ({"data": {"homography": {"crop": 100}}}, "crop"),
    ],
)
def test_config_rejects_bad_values(bad, message):
    with pytest.raises(ValueError, match=message):
        from_dict(bad)


def test_load_config_rejects_unknown_suffix(tmp_path: Path):
    path = tmp_path / "c.yaml"
    path.write_text("name: x\n")
    with pytest.raises(ValueError, match=r"json or \.toml"):
        tconfig.load_config(path)
    toml = tmp_path / "c.toml"
    toml.write_text('name = "t"\n[schedule]\nsteps = 7\n')
    assert tconfig.load_config(toml).schedule.steps == 7


def test_schedule_theta_steps_and_penalty_ramp():
    cfg = from_dict(
        {
            "schedule": {
                "epoch_steps": 10,
                "penalty_warmup_steps": 5,
                "theta_start": 15,
                "theta_end": 50,
                "theta_epochs": 2,
                "adapt_steps": 3,
            }
        }
    )
    s = [schedule_at(i, cfg) for i in range(40)]
    assert {x["theta"] for x in s[:5]} == {15.0}  # warm-up epoch
    assert {x["theta"] for x in s[5:15]} == {15.0 + 35.0 / 2}  # constant inside an epoch, raised at its end
    assert s[30]["theta"] == 50.0
    assert [s[i]["ramp"] for i in (0, 4, 5, 14, 15, 25)] == pytest.approx([0.0, 0.0, 0.1, 0.1, 0.5, 0.7])
    assert s[0]["lambda_fp"] == 0.0 and s[20]["lambda_fp"] < 0 and s[20]["lambda_kp"] < 0
    assert [x["adapt_only"] for x in s[:4]] == [True, True, True, False]
    no_warmup = schedule_at(0, TrainConfig())
    assert no_warmup["ramp"] == 1.0 and no_warmup["lambda_fp"] == TrainConfig().loss.lambda_fp


# ------------------------------------------------------------------------------------------------- sampling
def test_tile_orders_cells_row_major():
    x = torch.arange(2 * 4 * 6, dtype=torch.float32).reshape(2, 4, 6)
    t = tile(x, 2)
    assert t.shape == (2, 2, 3, 4)
    assert t[1, 1, 2].tolist() == [x[1, 2, 4].item(), x[1, 2, 5].item(), x[1, 3, 4].item(), x[1, 3, 5].item()]
    with pytest.raises(ValueError, match="not divisible"):
        tile(torch.zeros(1, 5, 4), 2)


def test_cell_proposal_probabilities_sum_to_one():
    logits = torch.randn(2, 16, 24) * 3
    log_ps, tiles = cell_log_probs(logits, 8)
    assert log_ps.shape == (2, 2, 3, 64)
    torch.testing.assert_close(log_ps.exp().sum(-1), torch.ones(2, 2, 3))
    torch.testing.assert_close(tiles, tile(logits, 8))


def test_sample_keypoints_one_per_cell_with_exact_log_probs():
    torch.manual_seed(0)
    logits = (torch.randn(2, 16, 16) * 2).requires_grad_(True)
    kps = sample_keypoints(logits, 4, torch.Generator().manual_seed(1))
    assert len(kps) == 2
    for b, k in enumerate(kps):
        assert k.xy.dtype == torch.int64 and k.xy.shape[1] == 2 and k.logp.shape == (k.xy.shape[0],)
        cells = (k.xy // 4).tolist()
        assert len({tuple(c) for c in cells}) == len(cells)  # at most one keypoint per cell
        for (x, y), lp in zip(k.xy.tolist(), k.logp, strict=True):
            cx, cy = x // 4, y // 4
            cell = logits[b, cy * 4 : cy * 4 + 4, cx * 4 : cx * 4 + 4].reshape(-1)
            ps = torch.log_softmax(cell, 0)[(y % 4) * 4 + x % 4]  # eq. 4
            pa = F.logsigmoid(logits[b, y, x])  # eq. 5
            torch.testing.assert_close(lp, ps + pa)
    # same generator seed, same draw
    again = sample_keypoints(logits, 4, torch.Generator().manual_seed(1))
    assert all(torch.equal(a.xy, b.xy) for a, b in zip(kps, again, strict=True))
    # log-probabilities carry gradients to the score map
    sum(k.logp.sum() for k in kps).backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0


def test_acceptance_follows_the_sigmoid():
    high = torch.full((1, 8, 8), 20.0)
    low = torch.full((1, 8, 8), -20.0)
    assert sample_keypoints(high, 4, torch.Generator().manual_seed(0))[0].xy.shape[0] == 4
    assert sample_keypoints(low, 4, torch.Generator().manual_seed(0))[0].xy.shape[0] == 0
    zero = torch.zeros(1, 64, 64)  # P_a = 0.5 for 256 cells
    n = sample_keypoints(zero, 4, torch.Generator().manual_seed(0))[0].xy.shape[0]
    assert 90 < n < 166  # binomial(256, 0.5): mean 128, sd 8


def test_proposals_follow_the_cell_softmax():
    # one 2x2 cell repeated 4096 times: pixel 3 has 3x the weight of each other pixel, all accepted (+10 offset)
    cell = torch.tensor([[0.0, 0.0], [0.0, math.log(3.0)]]) + 10.0
    logits = cell.repeat(64, 64)[None]
    kp = sample_keypoints(logits, 2, torch.Generator().manual_seed(0))[0]
    frac = ((kp.xy[:, 0] % 2 == 1) & (kp.xy[:, 1] % 2 == 1)).float().mean().item()
    assert abs(frac - 0.5) < 0.03  # softmax: 3 / (1 + 1 + 1 + 3)


# ------------------------------------------------------------------------------------------------- matching
def test_match_distribution_rows_columns_and_cycle_product():
    torch.manual_seed(0)
    a = F.normalize(torch.randn(5, 8), dim=1)
    b = F.normalize(torch.randn(7, 8), dim=1)
    m = MatchDistribution(a, b, theta=10.0)
    torch.testing.assert_close(m.logp_ab.exp().sum(1), torch.ones(5))  # P_A->B: rows
    torch.testing.assert_close(m.logp_ba.exp().sum(0), torch.ones(7))  # P_B->A: columns
    d = torch.cdist(a, b)
    torch.testing.assert_close(m.logp_ab.exp(), torch.softmax(-10.0 * d, dim=1), atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(m.dense_p(), m.logp_ab.exp() * m.logp_ba.exp())  # eq. 6
    assert bool((m.dense_p() <= m.logp_ab.exp() + 1e-7).all())
    swapped = MatchDistribution(b, a, theta=10.0)
    torch.testing.assert_close(swapped.dense_p(), m.dense_p().t())
    with pytest.raises(ValueError, match="θ_M"):
        MatchDistribution(a, b, theta=0.0)


def test_match_distribution_of_identical_descriptors_is_sharp_and_mutual():
    a = F.normalize(torch.randn(6, 16, generator=torch.Generator().manual_seed(2)), dim=1)
    m = MatchDistribution(a, a.clone(), theta=50.0)
    assert m.mutual_argmax().tolist() == [[i, i] for i in range(6)]
    assert bool((torch.diagonal(m.dense_p()) > 0.9).all())


# -------------------------------------------------------------------------------------------------- annotators
def test_homography_annotation_hand_computed():
    h = torch.tensor([[1.0, 0.0, 5.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # shift x by 5
    a = torch.tensor([[10.0, 10.0], [20.0, 30.0]])
    b = torch.tensor([[15.0, 10.0], [18.0, 10.0], [25.0, 31.5], [15.0, 12.5]])
    c = homography_correct(a, b, h, eps=2.0)
    assert c.tolist() == [[True, False, False, False], [False, False, True, False]]
    # a scaling homography: errors are measured in both images (symmetric)
    s = torch.diag(torch.tensor([2.0, 2.0, 1.0]))
    assert homography_correct(torch.tensor([[10.0, 10.0]]), torch.tensor([[21.5, 20.0]]), s, eps=1.0).item() is False
    assert homography_correct(torch.tensor([[10.0, 10.0]]), torch.tensor([[21.5, 20.0]]), s, eps=1.6).item() is True
    # a point sent to infinity is never correct
    p = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.1, 0.0, 1.0]])
    assert homography_correct(torch.tensor([[-10.0, 0.0]]), torch.tensor([[0.0, 0.0]]), p, eps=1e6).item() is False


def test_epipolar_annotation_hand_computed():
    # camera B is camera A moved along x: epipolar lines are the image rows, dist = |y_b - y_a|
    cam_a, cam_b = simple_camera(), simple_camera(centre=(1.0, 0.0, 0.0))
    f = torch.from_numpy(fundamental_from_cameras(cam_a, cam_b))
    a = torch.tensor([[10.0, 20.0], [50.0, 60.0]])
    b = torch.tensor([[70.0, 21.0], [0.0, 63.0], [33.0, 60.5]])
    d_b, d_a = epipolar_distances(a, b, f)
    expected = torch.tensor([[1.0, 43.0, 40.5], [39.0, 3.0, 0.5]], dtype=torch.float64)
    torch.testing.assert_close(d_b, expected)
    torch.testing.assert_close(d_a, expected)
    c = epipolar_correct(a, b, f, eps=2.0)
    assert c.tolist() == [[True, False, False], [False, False, True]]
    assert torch.equal(annotate("epipolar", a, b, f, 2.0), c)
    with pytest.raises(ValueError, match="annotation kind"):
        annotate("depth", a, b, f, 2.0)


def test_epipolar_annotation_needs_both_directions():
    # with a rotation between the cameras the two point-line distances differ; eq. 7 needs both <= eps
    cam_a, cam_b = simple_camera(), simple_camera(centre=(1.0, 0.2, 0.1), rot=rotation_y(20.0))
    f = torch.from_numpy(fundamental_from_cameras(cam_a, cam_b))
    rng = np.random.default_rng(0)
    a = torch.from_numpy(rng.uniform(0, 100, size=(50, 2)))
    b = torch.from_numpy(rng.uniform(0, 100, size=(60, 2)))
    d_b, d_a = epipolar_distances(a, b, f)
    eps = float(torch.quantile(torch.minimum(d_a, d_b).flatten(), 0.2))
    c = epipolar_correct(a, b, f, eps)
    assert torch.equal(c, (d_b <= eps) & (d_a <= eps))
    assert bool(((d_b <= eps) ^ (d_a <= eps)).any())  # the two sides do disagree somewhere


def test_fundamental_matrix_of_projected_points_is_exact():
    cam_a = simple_camera(centre=(0.0, 0.0, 0.0))
    cam_b = simple_camera(f=120, cx=45, cy=35, centre=(2.0, -0.5, 0.3), rot=rotation_y(-15.0))
    rng = np.random.default_rng(1)
    pts = rng.uniform([-3, -3, 6], [3, 3, 12], size=(40, 3))
    pa, pb = torch.from_numpy(cam_a.project(pts)), torch.from_numpy(cam_b.project(pts))
    d_b, d_a = epipolar_distances(pa, pb, torch.from_numpy(fundamental_from_cameras(cam_a, cam_b)))
    assert float(torch.diagonal(d_b).max()) < 1e-6 and float(torch.diagonal(d_a).max()) < 1e-6


# ----------------------------------------------------------------------------------------------------- rewards
def test_reward_matrix_signs():
    correct = torch.tensor([[True, False], [False, True]])
    r = reward_matrix(correct, 1.0, -0.25)
    assert r.tolist() == [[1.0, -0.25], [-0.25, 1.0]]
    assert bool((r[correct] > 0).all()) and bool((r[~correct] < 0).all())
    with pytest.raises(ValueError, match="λ_fp"):
        reward_matrix(correct, 1.0, 0.5)
    with pytest.raises(ValueError, match="λ_tp"):
        reward_matrix(correct, 0.0, -0.5)


def test_reinforce_gradient_is_the_expected_reward_gradient():
    torch.manual_seed(0)
    da = torch.randn(6, 8, requires_grad=True)
    db = torch.randn(5, 8, requires_grad=True)
    rewards = reward_matrix(torch.rand(6, 5) > 0.6, 1.0, -0.25)
    logp_a, logp_b = torch.zeros(6), torch.zeros(5)  # keypoints fixed: only the matching part
    m = MatchDistribution(F.normalize(da, dim=1), F.normalize(db, dim=1), 20.0)
    loss, stats = reinforce_loss(m, rewards, logp_a, logp_b, lambda_kp=-0.01)
    ga, gb = torch.autograd.grad(loss, [da, db])
    m2 = MatchDistribution(F.normalize(da, dim=1), F.normalize(db, dim=1), 20.0)
    expected = (m2.dense_p() * rewards).sum()
    ea, eb = torch.autograd.grad(-expected, [da, db])
    torch.testing.assert_close(ga, ea, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(gb, eb, atol=1e-6, rtol=1e-5)
    assert stats["reward"] == pytest.approx(float(expected.detach()) - 0.01 * 11, rel=1e-5)
    assert stats["keypoints"] == 11


def test_reinforce_keypoint_gradient_is_the_score_function():
    torch.manual_seed(1)
    a, b = F.normalize(torch.randn(4, 8), dim=1), F.normalize(torch.randn(3, 8), dim=1)
    m = MatchDistribution(a, b, 15.0)
    rewards = reward_matrix(torch.rand(4, 3) > 0.5, 1.0, -0.25)
    logp_a = torch.zeros(4, requires_grad=True)
    logp_b = torch.zeros(3, requires_grad=True)
    lam = -0.05
    loss, _ = reinforce_loss(m, rewards, logp_a, logp_b, lam)
    ga, gb = torch.autograd.grad(loss, [logp_a, logp_b])
    p = m.dense_p()
    # d loss / d log p_i = -(expected reward of keypoint i's matches + λ_kp)
    torch.testing.assert_close(ga, -((p * rewards).sum(1) + lam))
    torch.testing.assert_close(gb, -((p * rewards).sum(0) + lam))


def test_keypoint_penalty_lowers_keypoint_probability():
    # no correct matches possible (all rewards λ_fp) and a keypoint penalty: descent must make keypoints rarer
    a, b = F.normalize(torch.randn(4, 8), dim=1), F.normalize(torch.randn(4, 8), dim=1)
    m = MatchDistribution(a, b, 15.0)
    rewards = reward_matrix(torch.zeros(4, 4, dtype=torch.bool), 1.0, -0.25)
    logit = torch.zeros(8, requires_grad=True)
    logp = F.logsigmoid(logit)
    loss, stats = reinforce_loss(m, rewards, logp[:4], logp[4:], -0.01)
    loss.backward()
    assert stats["reward"] < 0 and stats["tp"] == 0.0
    assert bool((logit.grad > 0).all())  # a gradient step lowers every acceptance logit
    with pytest.raises(ValueError, match="λ_kp"):
        reinforce_loss(m, rewards, logp[:4], logp[4:], 0.1)


# -------------------------------------------------------------------------------------------- network paths
def test_training_paths_equal_the_dense_network():
    torch.manual_seed(0)
    net = GLFeat(GLFeatConfig(gem=True)).train()
    x = torch.rand(2, 3, 64, 96)
    levels = net.levels(x)
    dense = net(x)
    torch.testing.assert_close(score_logits(net, levels), dense.logits[:, 0], atol=1e-5, rtol=1e-5)
    xy = torch.tensor([[0, 0], [95, 63], [17, 40], [50, 3]])
    desc = sampled_descriptors(net, levels, 1, xy)
    ref = F.normalize(dense.descriptors[1][:, xy[:, 1], xy[:, 0]].t(), dim=1)
    torch.testing.assert_close(desc, ref, atol=1e-5, rtol=1e-5)


def _homography_triplet(seed: int = 0, crop: int = 64):
    cfg = tiny_config()
    rng = np.random.default_rng(seed)
    views, homs = random_views(textured(120, 160, seed), rng, cfg.data.homography, 3, crop=crop)
    from glfeat.training.data import Triplet, to_tensor

    return Triplet(to_tensor(views), "homography", torch.from_numpy(pairwise_homographies(homs)), ("x",) * 3)


def test_gradients_flow_to_the_network():
    torch.manual_seed(0)
    cfg = tiny_config()
    net = GLFeat(GLFeatConfig(gem=True)).train()
    trip = _homography_triplet()
    sched = schedule_at(10, cfg)  # after the warm-up: penalties on
    loss, stats = triplet_loss(net, trip, cfg, sched, torch.Generator().manual_seed(0), torch.device("cpu"))
    assert loss is not None and stats["pairs"] == 3 and stats["keypoints_per_image"] > 0
    loss.backward()
    for name in ("block1.conv1.weight", "block4.conv2.weight", "conv1.weight", "conv4.weight", "convhead2.weight"):
        g = dict(net.named_parameters())[name].grad
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, name
    # the non-local block's output BN starts at zero scale (identity): its scale is what gets the first gradient
    assert net.gem.non_local.bn.weight.grad.abs().sum() > 0


def test_training_steps_raise_the_expected_reward_on_a_fixed_batch():
    # from scratch, with the warm-up rewards (DISK's first epoch: λ_fp = λ_kp = 0; with the penalties on, a random
    # network's best move is to reject every keypoint, which is why the warm-up exists)
    torch.manual_seed(0)
    cfg = tiny_config()
    net = GLFeat(GLFeatConfig(gem=True)).train()
    trip = _homography_triplet(seed=4)
    sched = schedule_at(0, cfg)
    assert sched["lambda_fp"] == 0.0 and sched["lambda_kp"] == 0.0
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    dev = torch.device("cpu")

    def expected_reward() -> float:
        with torch.no_grad():
            vals = [triplet_loss(net, trip, cfg, sched, step_generator(9, s, dev), dev)[1]["reward"] for s in range(4)]
        return float(np.mean(vals))

    before = expected_reward()
    for step in range(20):
        opt.zero_grad()
        loss, _ = triplet_loss(net, trip, cfg, sched, step_generator(0, step, dev), dev)
        assert loss is not None
        loss.backward()
        opt.step()
    after = expected_reward()
    assert after > 1.5 * before and after > before + 1.0, (before, after)


# ------------------------------------------------------------------------------------------------------- data
def test_pairwise_homographies_compose():
    rng = np.random.default_rng(0)
    cfg = tiny_config().data.homography
    _, homs = random_views(textured(120, 160), rng, cfg, 3, crop=64)
    h = pairwise_homographies(homs)
    np.testing.assert_allclose(h[0, 0], np.eye(3), atol=1e-9)
    comp = h[1, 2] @ h[0, 1]
    np.testing.assert_allclose(comp / comp[2, 2], h[0, 2], atol=1e-8)


def test_random_views_agree_with_their_homographies():
    rng = np.random.default_rng(5)
    cfg = from_dict({"data": {"homography": {"crop": 96, "source_scale": [2.0, 2.0]}}}).data.homography
    views, homs = random_views(textured(160, 200, seed=5), rng, cfg, 2, crop=96)
    h_ab = pairwise_homographies(homs)[0, 1]
    ys, xs = np.mgrid[8:88:4, 8:88:4]
    pa = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    q = np.c_[pa, np.ones(len(pa))] @ h_ab.T
    pb = q[:, :2] / q[:, 2:]
    inside = (pb > 1).all(1) & (pb < 94).all(1)
    va = views[0][pa[inside, 1].astype(int), pa[inside, 0].astype(int)]
    vb = cv2.remap(views[1], pb[inside, :1].astype(np.float32), pb[inside, 1:].astype(np.float32), cv2.INTER_LINEAR)
    assert inside.sum() > 50
    assert float(np.median(np.abs(va - vb[:, 0]))) < 0.03


def test_photometric_change_stays_an_image():
    rng = np.random.default_rng(0)
    img = textured(32, 48).astype(np.float32) / 255.0
    out = photometric(img, rng, TrainConfig().data.photometric)
    assert out.shape == img.shape and out.dtype == np.float32
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    assert not np.allclose(out, img)


def test_list_images_holds_out_the_validation_folder(photo_root: Path):
    train_paths = list_images(photo_root, ["photos"], exclude=["photos/val"])
    val_paths = list_images(photo_root, ["photos/val"])
    assert len(train_paths) == 4 and len(val_paths) == 2 and not set(train_paths) & set(val_paths)
    with pytest.raises(ValueError, match="does not exist"):
        list_images(photo_root, ["nope"])
    trip = HomographyTriplets(photo_root, train_paths, tiny_config().data.homography, TrainConfig().data.photometric)
    t = trip.sample(np.random.default_rng(0))
    assert t.images.shape == (3, 3, 64, 64) and t.kind == "homography" and t.geometry.shape == (3, 3, 3, 3)


def test_read_strecha_camera(tmp_path: Path):
    path = tmp_path / "0000.jpg.camera"
    path.write_text("100 0 50\n0 110 40\n0 0 1\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1.5 -2 3\n100 80\n")
    cam = read_strecha_camera(path)
    assert cam.K[1, 1] == 110 and cam.C.tolist() == [1.5, -2.0, 3.0] and cam.size == (100, 80)
    np.testing.assert_array_equal(cam.R, np.eye(3))
    path.write_text("1 2 3\n")
    with pytest.raises(ValueError, match="Strecha camera"):
        read_strecha_camera(path)


def test_resize_and_crop_keep_the_camera_consistent():
    cam = simple_camera(centre=(0.0, 0.0, -5.0))
    pts = np.random.default_rng(0).uniform([-1, -1, 0], [1, 1, 2], size=(20, 3))
    image = np.zeros((80, 100, 3), np.uint8)
    crop, new = fit_crop(image, cam, (64, 32), 1.2, np.random.default_rng(3))
    assert crop.shape == (32, 64, 3) and new.size == (64, 32)
    # the new camera's projection equals the original projection pushed through the same resize + crop
    s = max(64 / 100, 32 / 80) * 1.2
    rw, rh = max(64, math.ceil(100 * s)), max(32, math.ceil(80 * s))
    t = scale_transform(rw / 100, rh / 80)
    p_old = np.c_[cam.project(pts), np.ones(len(pts))] @ t.T
    offset = p_old[:, :2] - new.project(pts)
    np.testing.assert_allclose(offset, np.broadcast_to(offset[0], offset.shape), atol=1e-9)  # a pure shift
    assert float(offset[0, 0]) == round(float(offset[0, 0])) and float(offset[0, 0]) >= 0


@pytest.fixture(scope="module")
def strecha() -> Path:
    root = data_root() / "posed" / "strecha"
    if not (root / "fountain-P11" / "images").is_dir():
        pytest.skip(f"posed scenes not found under {root}")
    return root


def test_posed_triplets_are_covisible_and_epipolar_consistent(strecha: Path):
    cfg = TrainConfig().data
    scene = PosedScene(strecha / "fountain-P11")
    triplets = scene.covisible_triplets(cfg.posed)
    assert triplets and all(t[2] - t[0] <= cfg.posed.max_gap for t in triplets)
    sampler = PosedTriplets([scene], cfg.posed, cfg.photometric)
    t = sampler.sample(np.random.default_rng(0))
    w, h = cfg.posed.size
    assert t.images.shape == (3, 3, h, w) and t.kind == "epipolar"
    # the geometry is a proper fundamental matrix per ordered pair: F_ba = F_ab^T (up to scale and sign)
    for a, b in ((0, 1), (0, 2), (1, 2)):
        fab, fba = t.geometry[a, b], t.geometry[b, a]
        assert abs(abs(float((fab.t() * fba).sum())) - 1.0) < 1e-9
        assert abs(float(torch.linalg.det(fab))) < 1e-9


# ---------------------------------------------------------------------------------------------------- trainer
def test_tiny_run_validates_checkpoints_and_exports(photo_root: Path, tmp_path: Path):
    cfg = tiny_config()
    run = tmp_path / "run"
    result = train(cfg, run, data_root_override=photo_root, progress=False)
    assert result["step"] == 4
    for name in ("config.json", "manifest.json", "metrics.jsonl", "train_state.pth", "best.pth", "run_info.json"):
        assert (run / name).is_file(), name
    metrics = read_metrics(run)
    assert [r["step"] for r in metrics if r["type"] == "val"] == [0, 2, 4]
    assert [r["step"] for r in metrics if r["type"] == "train"] == [1, 2, 3, 4]
    assert all(0.0 <= r["hom_mma3"] <= 1.0 for r in metrics if r["type"] == "val")
    man = json.loads((run / "manifest.json").read_text())
    assert man["groups"]["train_photos"]["count"] == 4 and man["groups"]["val_photos"]["count"] == 2
    assert len(man["groups"]["train_photos"]["files"][0]["sha256"]) == 64
    assert json.loads((run / "config.json").read_text()) == cfg.to_dict()
    best = GLFeat.from_pretrained(run / "best.pth", device="cpu")
    assert best.config.gem
    out = tmp_path / "exported.pth"
    meta = export_checkpoint(run, out)
    assert meta["start"] == "scratch" and meta["validation_start"]["step"] == 0
    assert meta["data_manifest"]["groups"]["train_photos"]["count"] == 4
    loaded = GLFeat.from_pretrained(out, device="cpu")
    for k, v in best.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])
    ckpt = torch.load(out, weights_only=True)
    assert ckpt["steps"] == meta["steps"] and "training_config" in ckpt
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [f"step{i:06d}.pth" for i in (0, 2, 4)]
    at2 = export_checkpoint(run, tmp_path / "step2.pth", which="step2")
    assert at2["steps"] == 2 and at2["validation"]["score"] == next(
        r["score"] for r in metrics if r["step"] == 2 and r["type"] == "val"
    )
    last = export_checkpoint(run, tmp_path / "last.pth", which="last")
    assert last["steps"] == 4
    with pytest.raises(ValueError, match="not a training run"):
        export_checkpoint(tmp_path, out)
    with pytest.raises(ValueError, match="no validation at that step"):
        export_checkpoint(run, out, which="step3")


def test_resumed_run_equals_an_uninterrupted_one(photo_root: Path, tmp_path: Path):
    cfg = tiny_config(validation={"every": 100})
    straight = tmp_path / "straight"
    train(cfg, straight, data_root_override=photo_root, progress=False)
    split = tmp_path / "split"
    train(cfg.replace(schedule={**cfg.to_dict()["schedule"], "steps": 2}), split, photo_root, progress=False)
    train(cfg, split, data_root_override=photo_root, progress=False)  # resumes at step 2
    a = torch.load(straight / "train_state.pth", weights_only=False)
    b = torch.load(split / "train_state.pth", weights_only=False)
    assert a["step"] == b["step"] == 4
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert [r["step"] for r in read_metrics(split) if r["type"] == "train"] == [1, 2, 3, 4]
    # a different config on the same folder is refused
    with pytest.raises(ValueError, match="different config"):
        Trainer(cfg.replace(seed=99), split, photo_root).run(progress=False)


def test_calibration_divides_the_score_logit_only():
    torch.manual_seed(0)
    net = GLFeat(GLFeatConfig(gem=True)).eval()
    with torch.no_grad():
        net.convhead2.weight[-1].mul_(500.0)  # a trained-like, saturating score map
    x = torch.rand(1, 3, 64, 64)
    cal = calibrated(net, 8.0)
    with torch.no_grad():
        a, b = net(x), cal(x)
    torch.testing.assert_close(b.logits, a.logits / 8.0, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(b.descriptors, a.descriptors)
    assert calibrated(net, 1.0) is net and not torch.equal(net.convhead2.weight, cal.convhead2.weight)
    # saturation: float32 sigmoid ties many pixels at 1.0; the calibrated map keeps them apart
    assert int((torch.sigmoid(a.logits) == 1.0).sum()) > 0 == int((torch.sigmoid(b.logits) == 1.0).sum())


def test_revalidate_and_export_with_a_score_temperature(photo_root: Path, tmp_path: Path):
    cfg = tiny_config(validation={"every": 2, "score_temperature": 1.0})
    run = tmp_path / "run"
    train(cfg, run, data_root_override=photo_root, progress=False)
    result = revalidate(run, [1.0, 4.0], data_root_override=photo_root, progress=False)
    recs = result["records"]
    assert sorted({(r["step"], r["score_temperature"]) for r in recs}) == [
        (s, t) for s in (0, 2, 4) for t in (1.0, 4.0)
    ]
    best = result["best"]
    assert best["score"] == max(r["score"] for r in recs)
    out = tmp_path / "exp.pth"
    meta = export_checkpoint(run, out, which="revalidated")
    assert meta["steps"] == best["step"] and meta["score_temperature"] == best["score_temperature"]
    forced = export_checkpoint(run, tmp_path / "t4.pth", which="step4", score_temperature=4.0)
    assert forced["score_temperature"] == 4.0
    w4 = GLFeat.from_pretrained(tmp_path / "t4.pth", device="cpu").convhead2.weight
    w1 = GLFeat.from_pretrained(run / "checkpoints" / "step000004.pth", device="cpu").convhead2.weight
    torch.testing.assert_close(w4[-1], w1[-1] / 4.0)
    torch.testing.assert_close(w4[:-1], w1[:-1])
    # validation settings do not change training: a resumed run may change them
    Trainer(cfg.replace(validation={**cfg.to_dict()["validation"], "score_temperature": 4.0}), run, photo_root).run(
        progress=False
    )


def test_paths_are_given_not_looked_for(photo_root: Path, tmp_path: Path):
    """Without a data root (argument or ``data.root``) or the ALIKE-N checkpoint of an ``alike-n`` start, the
    errors name the command-line flag and the environment variable."""
    cfg = tiny_config()
    with pytest.raises(ValueError, match=r"--data DIR or \$GLFEAT_DATA"):
        Trainer(cfg, tmp_path / "run")
    assert Trainer(cfg.replace(data={**cfg.to_dict()["data"], "root": str(photo_root)}), tmp_path / "r").root == (
        photo_root
    )
    alike = cfg.replace(model={**cfg.to_dict()["model"], "start": "alike-n"})
    with pytest.raises(ValueError, match=r"--shared-weights DIR or \$GLFEAT_SHARED_WEIGHTS"):
        build_model(alike)
    with pytest.raises(ValueError, match="do not exist"):
        build_model(alike, tmp_path / "missing.pth")
    assert build_architecture(alike).config.gem  # exporting a state needs only the architecture


def test_training_command_line_takes_the_data_root_flag(photo_root: Path, tmp_path: Path):
    cfg_path = tmp_path / "tiny.json"
    cfg_path.write_text(json.dumps(tiny_config(schedule={"steps": 1}, validation={"every": 1}).to_dict()))
    run = tmp_path / "run"
    argv = ["--config", str(cfg_path), "--run-dir", str(run), "--no-progress"]
    assert training_main([*argv, "--data", str(photo_root)]) == 0
    assert read_metrics(run)[-1]["step"] == 1
    assert training_main([*argv, "--data", str(tmp_path / "nowhere")]) == 2
