"""COLMAP through the service on a real posed scene (Strecha Herz-Jesus-P8, 8 images): ``glfeat-client sfm``
registers every image and the camera centres agree with the laser-scan ground truth after a similarity alignment;
an image held out of the reconstruction is localized against the rest."""

from __future__ import annotations

import json

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from glfeat.evaluation.pose import load_scene  # noqa: E402
from glfeat_client import ExtractOptions, GLFeatClient, hloc, sfm  # noqa: E402

SCENE = "Herz-Jesus-P8"
HELD_OUT = "0004.jpg"
#: Small enough for two shared cores: 640-pixel network input, 2048 keypoints.
OPTIONS = ExtractOptions(max_keypoints=2048, resize=640)


@pytest.fixture(scope="module")
def scene(strecha):
    folder = strecha / SCENE
    if not folder.is_dir():
        pytest.skip(f"{folder} not found")
    cams = {name: cam for name, _, cam in load_scene(folder)}
    centres = np.array([c.C for c in cams.values()])
    diameter = float(np.linalg.norm(centres.max(0) - centres.min(0)))
    return folder, cams, diameter


def test_sfm_cli_registers_every_image_of_a_real_scene(cli, url, scene, tmp_path):
    folder, cams, diameter = scene
    out = tmp_path / "sfm"
    run = cli("sfm", folder / "images", "--out", out, "--url", url, "--max-keypoints", "2048", "--resize", "640",
              "--camera-mode", "single", "--threads", "1", "--no-progress")  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["images"] == summary["registered"] == len(cams) == 8

    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == 8 and rec.num_cameras() == 1
    assert rec.compute_mean_track_length() > 3 and rec.compute_mean_reprojection_error() < 1.5
    errors, _ = sfm.centre_errors(sfm.model_centres(rec), {n: c.C for n, c in cams.items()})
    assert len(errors) == 8 and np.median(list(errors.values())) < 0.005 * diameter
    assert_principal_point_refined(rec, cams["0000.jpg"])

    # the database holds the h5 keypoints with COLMAP's +0.5 and the raw matches of every pair
    with pycolmap.Database.open(str(out / "database.db")) as db:
        assert db.num_images() == 8 and db.num_frames() == 8 and db.num_matched_image_pairs() == 28
        image = db.read_image_with_name("0000.jpg")
        want = hloc.read_features(out / "features.h5", "0000.jpg").keypoints
        np.testing.assert_allclose(db.read_keypoints(image.image_id)[:, :2], want + 0.5, atol=1e-5)
    assert len(hloc.read_pairs(out / "pairs.txt")) == 28

    # without a ratio flag the service matched with the SfM default ratio test (same rules as the local matcher)
    f0, f1 = (hloc.read_features(out / "features.h5", n) for n in ("0000.jpg", "0001.jpg"))
    got, _ = hloc.read_matches(out / "matches.h5", "0000.jpg", "0001.jpg")
    want, _ = hloc.mutual_nn(f0.descriptors, f1.descriptors, ratio=sfm.SFM_RATIO)
    plain, _ = hloc.mutual_nn(f0.descriptors, f1.descriptors)
    np.testing.assert_array_equal(got, want)
    assert len(want) < len(plain)


def assert_principal_point_refined(rec, truth) -> None:
    """The model's one camera (8 registered images) has a refined principal point, nearer the ground truth's (about
    6 px off the centre) than the centre; a refinement that needs more images or one moving it less is not made."""
    (cam,) = rec.cameras.values()
    centre = np.array([cam.width / 2, cam.height / 2])
    true_pp = truth.K[:2, 2] + 0.5  # COLMAP's pixel centres are at +0.5
    got = np.array([cam.principal_point_x, cam.principal_point_y])
    assert np.linalg.norm(got - true_pp) < np.linalg.norm(centre - true_pp) - 2.0, (got, true_pp)
    unrefined = pycolmap.Reconstruction(rec)
    unrefined.cameras[cam.camera_id].principal_point_x, unrefined.cameras[cam.camera_id].principal_point_y = centre
    assert sfm.refine_principal_points(unrefined, min_images=9) is unrefined
    assert sfm.refine_principal_points(unrefined, max_shift=1e-4) is unrefined
    refined = sfm.refine_principal_points(unrefined)
    assert refined is not unrefined and unrefined.cameras[cam.camera_id].principal_point_x == centre[0]
    np.testing.assert_allclose(refined.cameras[cam.camera_id].principal_point_x, got[0], atol=1.0)


def test_localize_a_held_out_image(cli, url, scene, tmp_path):
    folder, cams, diameter = scene
    names = sorted(n for n in cams if n != HELD_OUT)
    out = tmp_path / "sfm"
    with GLFeatClient(url) as client:
        result = sfm.run_sfm(
            client, folder / "images", out, names=names, options=OPTIONS, camera_mode="single",
            num_threads=1, progress=False,
        )  # fmt: skip
        assert result.registered == names
        # the same seed on the same features and matches (reused from `out`): the same model
        again = sfm.run_sfm(
            client, folder / "images", out, names=names, options=OPTIONS, camera_mode="single",
            num_threads=1, progress=False, seed=0,
        )  # fmt: skip
        first, second = sfm.model_centres(result.reconstruction), sfm.model_centres(again.reconstruction)
        assert first.keys() == second.keys() and all(np.array_equal(first[n], second[n]) for n in first)
        # 7 registered images: fewer than refine_principal_points needs, the principal point stays at the centre
        (cam,) = result.reconstruction.cameras.values()
        assert (cam.principal_point_x, cam.principal_point_y) == (cam.width / 2, cam.height / 2)
        loc = sfm.localize(folder / "images" / HELD_OUT, result.reconstruction, result.features, client=client)
    assert loc.success and loc.num_inliers > 100 and loc.references == names
    assert hloc.read_options(result.features) == OPTIONS  # the query was extracted as the references were

    _, (s, rot, t) = sfm.centre_errors(sfm.model_centres(result.reconstruction), {n: cams[n].C for n in names})
    gt = cams[HELD_OUT]
    centre = s * rot @ loc.centre + t
    assert np.linalg.norm(centre - gt.C) < 0.01 * diameter
    # camera-from-world rotation in the ground-truth frame: R_q R_align^T, against R_gt^T (R is camera-to-world)
    r_est = np.asarray(loc.cam_from_world.rotation.matrix()) @ rot.T
    angle = np.degrees(np.arccos(np.clip((np.trace(r_est @ gt.R) - 1) / 2, -1, 1)))
    assert angle < 1.0

    poses = tmp_path / "poses.txt"
    run = cli("localize", folder / "images" / HELD_OUT, "--model", out, "--url", url, "--out", poses, "--no-progress")
    assert run.returncode == 0, run.stderr[-3000:]
    name, *values = poses.read_text().split()
    qwxyz, txyz = np.array(values[:4], float), np.array(values[4:], float)
    assert name == HELD_OUT
    x, y, z, w = loc.cam_from_world.rotation.quat  # pycolmap: xyzw; the file: wxyz, as hloc writes poses
    np.testing.assert_allclose(np.abs(qwxyz @ [w, x, y, z]), 1.0, atol=1e-4)
    np.testing.assert_allclose(txyz, loc.cam_from_world.translation, atol=1e-3 * diameter)
