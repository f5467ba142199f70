"""``experiments.slam``: the source rig, COLMAP's camera conventions, ATE with evo, the summary
over runs, KITTI's sequence, and the whole experiment on a small rendered sequence.

The end-to-end test renders its sequence with a numpy stand-in (textured boxes along a street
with a turn, ray cast exactly for a pinhole ``K``), which has ``render_sequence``'s signature
and takes seconds where the JAX renderer would spend them compiling; everything after the
pinhole frames is the experiment's own code: the distortion into the study camera, calibration
by the network and by plumb lines, pycolmap, evo, figures and files.
"""

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

# The experiments are a top-level package beside jaxcal, not installed with it: `python -m pytest`
# finds them from the repository root, the `pytest` script needs the root on the path.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from test_inference import write_tiny_checkpoint  # noqa: E402
from test_kitti import write_date, write_drive  # noqa: E402

from experiments.slam import (  # noqa: E402
    camera_probe,
    colmap,
    evaluate,
    methods,
    sequence,
    video_calibration,
)
from experiments.slam import run as slam  # noqa: E402
from jaxcal.calibration.lines import lam_from_k_diag  # noqa: E402
from jaxcal.geometry.camera import Camera  # noqa: E402
from jaxcal.geometry.distortion import distort  # noqa: E402
from jaxcal.geometry.warp import distort_image  # noqa: E402

# ---- a stand-in renderer ---------------------------------------------------------------------

TEXTURE = 512
PX_PER_M = 24.0


def _texture(rng, windows: bool):
    """Value noise at three scales (corners for SIFT), optionally with dark windows: rectangles
    of random size and place (a periodic grid would give ambiguous matches)."""
    texture = np.zeros((TEXTURE, TEXTURE), np.float32)
    for cells, weight in ((8, 0.5), (32, 0.3), (128, 0.2)):
        coarse = rng.uniform(0, 1, (cells, cells)).astype(np.float32)
        texture += weight * cv2.resize(coarse, (TEXTURE, TEXTURE), interpolation=cv2.INTER_LINEAR)
    if windows:
        for _ in range(120):
            x, y = rng.integers(0, TEXTURE - 40, 2)
            w, h = rng.integers(12, 40, 2)
            texture[y : y + h, x : x + w] *= 0.25
    return texture


def _path(n_frames, extra=0, step=1.0, turn=np.pi / 3):
    """Camera centres 1.65 m above the road and headings: straight, a ``turn`` (60 degree)
    right turn over the middle half of ``n_frames``, straight (also for the ``extra`` frames
    after them)."""
    t = np.arange(n_frames + extra) / max(n_frames - 1, 1)
    ramp = np.clip((t - 0.25) / 0.5, 0, 1)
    heading = turn * (3 * ramp**2 - 2 * ramp**3)
    x = np.concatenate([[0.0], np.cumsum(step * np.sin(heading[1:]))])
    z = np.concatenate([[0.0], np.cumsum(step * np.cos(heading[1:]))])
    return np.stack([x, np.full(len(t), -1.65), z], 1), heading


def _buildings(rng, positions, heading):
    """Boxes ``(lo, hi)`` every 4 m on both sides, 8-12 m from the path, 6-16 m tall."""
    lo, hi = [], []
    for i in range(0, len(positions), 4):
        right = np.array([np.cos(heading[i]), 0.0, -np.sin(heading[i])])
        for side in (-1, 1):
            centre = positions[i] + side * rng.uniform(8, 12) * right
            half = rng.uniform([1.5, 3.0, 1.5], [3.5, 8.0, 3.5])
            lo.append([centre[0] - half[0], -2 * half[1], centre[2] - half[2]])
            hi.append([centre[0] + half[0], 0.0, centre[2] + half[2]])
    return np.array(lo), np.array(hi)


def render_stand_in(seed, n_frames, *, motion="drive", size, K, speed_mps=10.0):
    """``render_sequence``'s contract: ``images (N, H, W, 3) uint8``, ``K``, ``poses`` (N, 4, 4)
    camera-to-world (x right, y down, z forward; world y down). ``motion``: ``drive`` (a turn
    over the middle half) or ``forward`` (straight along the optical axis)."""
    assert motion in ("drive", "forward")
    rng = np.random.default_rng(seed)
    facade, ground = _texture(rng, True), _texture(rng, False)
    # 10 Hz frames; the buildings continue past the last one.
    turn = np.pi / 3 if motion == "drive" else 0.0
    positions, heading = _path(n_frames, extra=40, step=speed_mps / 10.0, turn=turn)
    lo, hi = _buildings(rng, positions, heading)
    positions, heading = positions[:n_frames], heading[:n_frames]
    offsets = rng.uniform(0, TEXTURE / PX_PER_M, len(lo))
    hw = tuple(size)
    K = np.asarray(K, np.float64)
    ys, xs = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float32)
    rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    rays = rays.astype(np.float32)  # float32 ray casting: the stand-in's pixels need no more
    images, poses = [], []
    for p, h in zip(positions, heading, strict=True):
        R = np.array([[np.cos(h), 0, np.sin(h)], [0, 1, 0], [-np.sin(h), 0, np.cos(h)]])
        d = rays.reshape(-1, 3) @ R.T.astype(np.float32)
        offset = 0.5 * (lo + hi) - p
        near = (np.linalg.norm(offset, axis=1) < 40.0) & (offset @ R[:, 2] > -6.0)
        inverse = 1.0 / np.where(np.abs(d) > 1e-9, d, 1e-9)
        lo_near, hi_near = (np.float32(b[near] - p)[None] for b in (lo, hi))
        t0, t1 = lo_near * inverse[:, None], hi_near * inverse[:, None]
        near_t, far_t = np.minimum(t0, t1), np.maximum(t0, t1)
        # Slab test; elementwise over the 3 axes (numpy's reductions over an axis of 3 are slow).
        t_in = np.maximum(np.maximum(near_t[..., 0], near_t[..., 1]), near_t[..., 2])
        t_out = np.minimum(np.minimum(far_t[..., 0], far_t[..., 1]), far_t[..., 2])
        t_box = np.where((t_in <= t_out) & (t_in > 0.1), t_in, np.inf)
        which, t_box = np.argmin(t_box, -1), t_box.min(-1)
        t_ground = np.where(d[:, 1] > 1e-6, -p[1] / np.maximum(d[:, 1], 1e-6), np.inf)
        on_box = t_box < t_ground
        t = np.minimum(t_box, t_ground)
        sky = ~np.isfinite(t)
        point = p + np.where(sky, 0.0, t)[:, None] * d
        along = point[:, 0] + point[:, 2] + offsets[near][which]
        u = np.where(on_box, along, point[:, 0]) * PX_PER_M
        v = np.where(on_box, point[:, 1], point[:, 2]) * PX_PER_M
        maps = [(c % TEXTURE).reshape(hw).astype(np.float32) for c in (u, v)]
        wall = cv2.remap(facade, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        road = cv2.remap(ground, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        value = np.where(sky.reshape(hw), 0.9, np.where(on_box.reshape(hw), wall, 0.7 * road))
        tint = np.array([1.0, 0.95, 0.9], np.float32)
        images.append(np.clip(value[..., None] * tint * 255, 0, 255).astype(np.uint8))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, p
        poses.append(pose)
    return {"images": np.stack(images), "poses": np.stack(poses), "K": K.astype(np.float32)}


# ---- pieces -----------------------------------------------------------------------------------


def test_source_rig_is_just_wide_enough_for_the_distorted_camera():
    camera, hw = sequence.study_camera(-0.39), (96, 320)
    K_src, src_hw = sequence.source_rig(camera, hw)
    assert K_src[0, 0] == pytest.approx(float(camera.f) * hw[1])  # no zoom at the centre
    white = np.full((*src_hw, 3), 255, np.uint8)
    _, valid = distort_image(white, K_src, camera, hw)
    assert bool(np.all(valid))
    # Cropping the source's right edge by the margin and a pixel more loses the right corners.
    narrower = white[:, : src_hw[1] - int(sequence.SOURCE_MARGIN_PX) - 2]
    _, valid = distort_image(narrower, K_src, camera, hw)
    assert not bool(np.all(valid[:, -1])) and bool(np.all(valid[:, 0]))


def test_colmap_cameras_project_as_jaxcal_does():
    pycolmap = colmap.load_pycolmap()
    hw = (96, 320)
    camera = Camera(0.6, 0.49, 0.47, -0.39)
    spec = methods.division_spec(camera, hw)
    colmap_camera = pycolmap.Camera(
        model=spec.model, width=hw[1], height=hw[0], params=list(spec.params)
    )
    points = np.array([[0.3, -0.1, 1.0], [-0.5, 0.2, 1.0], [0.05, 0.04, 1.0]])
    s_d, valid = distort(points[:, :2] / points[:, 2:], camera.lam)
    expected = camera.normalized_to_pixel(s_d, hw)
    assert bool(np.all(valid))
    projected = np.array([colmap_camera.img_from_cam(p) for p in points]) - 0.5
    np.testing.assert_allclose(projected, np.asarray(expected), atol=1e-3)
    # COLMAP's own default for an unknown camera is our default guess.
    default = pycolmap.Camera.create_from_model_name(
        1, "SIMPLE_PINHOLE", 1.2 * max(hw), hw[1], hw[0]
    )
    spec = methods.uncalibrated_method(hw).spec
    np.testing.assert_allclose(spec.params, default.params)
    with pytest.raises(ValueError, match="SIMPLE_DIVISION needs 4"):
        colmap.CameraSpec("SIMPLE_DIVISION", (1.0, 2.0, 3.0))


def _path_poses(n, rng):
    poses = np.tile(np.eye(4), (n, 1, 1))
    angles = np.cumsum(rng.normal(0, 0.05, n))
    poses[:, 0, 0] = poses[:, 2, 2] = np.cos(angles)
    poses[:, 0, 2], poses[:, 2, 0] = np.sin(angles), -np.sin(angles)
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 1, (n, 3)) * [1, 0.1, 1] + [0, 0, 1], axis=0)
    return poses


def test_ate_is_invariant_to_a_similarity_and_measures_the_noise(rng):
    truth = _path_poses(50, rng)
    angle, scale, shift = 0.7, 0.3, np.array([4.0, -2.0, 9.0])
    similarity = np.eye(4)
    similarity[:3, :3] = scale * cv2.Rodrigues(np.array([0.1, angle, -0.2]))[0]
    similarity[:3, 3] = shift
    frames = np.arange(0, 50, 2)
    estimate = similarity @ truth[frames]
    estimate[:, :3, :3] /= scale  # poses keep rotation matrices
    result = evaluate.ate(truth, frames, estimate)
    assert result["rmse"] < 1e-9 and result["scale"] == pytest.approx(1 / scale)
    noise = rng.normal(0, 0.05, (len(frames), 3))
    noisy = estimate.copy()
    noisy[:, :3, 3] += scale * noise
    result = evaluate.ate(truth, frames, noisy)
    # The alignment absorbs a little of the noise (7 of the 75 degrees of freedom).
    rms = math.sqrt(np.mean(np.sum(noise**2, axis=1)))
    assert 0.85 * rms < result["rmse"] <= rms
    with pytest.raises(ValueError, match="at least 3"):
        evaluate.ate(truth, frames[:2], estimate[:2])


def test_a_row_fails_when_its_median_run_failed():
    def scored(rmse):
        failed = None if rmse is not None else "10 of 40 frames registered"
        ate = None if rmse is None else {"rmse": rmse}
        return {"failed": failed, "ate": ate, "registered": 40 if rmse else 10}

    summary = evaluate.summarize([scored(v) for v in (3.0, None, 1.0, 2.0, None)])
    assert summary["ate_rmse_median"] == 3.0 and summary["succeeded"] == 3
    assert summary["median_run"] == 0 and summary["registered_median"] == 40
    summary = evaluate.summarize([scored(v) for v in (3.0, None, None, 2.0, None)])
    assert summary["ate_rmse_median"] is None and summary["ate_rmse_runs"][1] is None
    truth = _path_poses(40, np.random.default_rng(1))
    run = {
        "seed": 0,
        "frames": list(range(30)),
        "poses": truth[:30].tolist(),
        "models": [30, 5],
        "camera_params": None,
        "seconds": 1.0,
        "cpu_seconds": 1.0,
    }
    broken = evaluate.evaluate_run(run, truth, min_registered=0.9)
    assert broken["failed"] == "30 of 40 frames registered" and broken["ate"] is None
    assert broken["partial_ate"]["rmse"] < 1e-9 and len(broken["aligned"]) == 30  # for figures
    assert evaluate.evaluate_run(run, truth, min_registered=0.7)["ate"]["rmse"] < 1e-9


def test_kitti_sequence_has_oxts_poses_and_the_fitted_camera(tmp_path):
    root = tmp_path / "kitti"
    write_drive(
        write_date(root, "2011_10_03"),
        "2011_10_03_drive_0027",
        layout="extract",
        hw=(512, 1392),
        n_frames=3,
    )
    seq = sequence.kitti_sequence(root, None, scale=0.5)
    assert seq.frames.shape == (3, 256, 696, 3)
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-9)
    assert seq.info["heading_change_deg"] == pytest.approx(90.0, abs=0.5)  # the fake drive turns
    full = sequence.kitti_sequence(root, 2, scale=1.0)
    assert len(full.frames) == 2
    assert float(seq.camera.lam) == pytest.approx(float(full.camera.lam))
    assert float(seq.camera.f) == pytest.approx(float(full.camera.f), rel=1e-3)


# ---- end to end -------------------------------------------------------------------------------

N_FRAMES = 32


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("slam")
    checkpoint = write_tiny_checkpoint(out / "tiny.safetensors")
    config = slam.quick(slam.SlamConfig(checkpoints=(str(checkpoint),)))
    config = slam.dataclasses.replace(
        config, n_frames=N_FRAMES, calib_frames=6, hw=(96, 320), speed_mps=10.0
    )
    results = slam.run(config, out / "results", ["--quick"], renderer=render_stand_in)
    return out / "results", results


def test_quick_run_writes_every_output(quick_run):
    out, results = quick_run
    written = json.loads((out / "results.json").read_text())  # strict JSON: no NaN, no inf
    assert written["sequence"]["frames"] == N_FRAMES
    assert written["sequence"]["heading_change_deg"] == pytest.approx(60.0, abs=0.5)
    assert list(written["methods"]) == list(methods.METHODS)
    for name in results["figures"]:
        assert cv2.imread(str(out / name)) is not None
    table = (out / "table.md").read_text()
    assert sum(line.startswith("| ") for line in table.splitlines()) == 2 + len(methods.METHODS)
    assert "| jaxcal MultiTask | unavailable" in table
    assert written["database"]["matched_pairs"] >= N_FRAMES


def test_ground_truth_calibration_reconstructs_the_drive(quick_run):
    _, results = quick_run
    row = results["methods"]["ground_truth"]
    assert row["summary"]["succeeded"] == 1 and row["summary"]["registered_median"] == N_FRAMES
    # A few centimetres over a 31 m drive: the division camera, its COLMAP parameters and the
    # distorted frames agree (a half-pixel or sign slip would cost decimetres).
    assert row["summary"]["ate_rmse_median"] < 0.15
    uncalibrated = results["methods"]["uncalibrated"]["summary"]["ate_rmse_median"]
    assert uncalibrated is None or uncalibrated > 3 * row["summary"]["ate_rmse_median"]


def test_every_available_method_was_mapped_with_its_camera(quick_run):
    _, results = quick_run
    rows = results["methods"]
    deepsup = rows["deepsup"]
    assert deepsup["method"]["available"] and len(deepsup["runs"]) == 1
    params = deepsup["method"]["colmap_camera"]["params"]
    assert params[3] == pytest.approx(deepsup["method"]["calibration"]["lam"])
    for key in ("deepsup", "deepsup_lines", "handcrafted", "ground_truth", "uncalibrated"):
        (run,) = rows[key]["runs"]
        if run["camera_params"] is not None:  # a fixed camera stays fixed
            np.testing.assert_allclose(
                run["camera_params"], rows[key]["method"]["colmap_camera"]["params"]
            )
    # The network's focal length; k and the centre from the plumb lines of the same frames.
    lines_row = rows["deepsup_lines"]["method"]
    assert lines_row["available"], lines_row["note"]
    f_px, cx_px, cy_px, k = lines_row["colmap_camera"]["params"]
    assert f_px == pytest.approx(params[0])
    assert (cx_px, cy_px) != pytest.approx(tuple(params[1:3]))
    assert lines_row["calibration"]["lam"] == pytest.approx(
        lam_from_k_diag(lines_row["calibration"]["k_diag"], deepsup["method"]["calibration"]["f"],
                        (96, 320))
    )  # fmt: skip
    selfcal = rows["colmap_selfcal"]
    (run,) = selfcal["runs"]
    assert selfcal["method"]["refined_by_colmap"] and run["camera_params"] is not None
    assert run["camera_params"][0] != pytest.approx(selfcal["method"]["colmap_camera"]["params"][0])
    refined = rows["deepsup_refined"]  # DeepSup's camera, the start of COLMAP's refinement
    (run,) = refined["runs"]
    assert refined["method"]["refined_by_colmap"] and not deepsup["method"]["refined_by_colmap"]
    assert refined["method"]["colmap_camera"] == deepsup["method"]["colmap_camera"]
    assert run["camera_params"][0] != pytest.approx(refined["method"]["colmap_camera"]["params"][0])
    # Refined, then mapped again with the camera the refinement converged to, held fixed.
    for key, start in (
        ("deepsup_remapped", deepsup),
        ("colmap_selfcal_remapped", selfcal),
        ("deepsup_remapped_fk", deepsup),
        ("colmap_selfcal_remapped_fk", selfcal),
        ("ground_truth_remapped_fk", rows["ground_truth"]),
    ):
        row = rows[key]
        assert row["method"]["remapped_fixed"] and row["method"]["refined_by_colmap"]
        assert row["method"]["colmap_camera"] == start["method"]["colmap_camera"]
        (run,) = row["runs"]
        first = run["first_pass"]
        assert first is not None and first["camera_params"] is not None
        assert first["camera_params"][0] != pytest.approx(
            start["method"]["colmap_camera"]["params"][0]
        )
        np.testing.assert_allclose(run["camera_params"], first["camera_params"])
        assert run["seconds"] > first["seconds"]
        # The (f, c, k) rows' first pass refined the principal point as well; the (f, k) rows'
        # kept it.
        start_c = start["method"]["colmap_camera"]["params"][1:3]
        if key.endswith("_fk"):
            assert not row["method"]["principal_point_refined"]
            np.testing.assert_array_equal(first["camera_params"][1:3], start_c)
        else:
            assert row["method"]["principal_point_refined"]
            assert not np.allclose(first["camera_params"][1:3], start_c)
    # The same two passes from the plumb-line camera. The stand-in's few box edges at 320x96
    # make a poor one (k half again too strong), from which the first pass may not reconstruct;
    # the passes themselves are checked on the rows above.
    row = rows["deepsup_lines_remapped_fk"]["method"]
    assert row["remapped_fixed"] and row["refined_by_colmap"] and not row["principal_point_refined"]
    assert row["colmap_camera"] == lines_row["colmap_camera"]
    assert rows["deepsup_lines_remapped_fk"]["runs"][0]["first_pass"] is not None
    assert rows["deepsup"]["runs"][0]["first_pass"] is None
    assert rows["multitask"]["runs"] == [] and not rows["multitask"]["method"]["available"]
    assert results["verdict"]["multitask"] == {"available": False}
    for key in set(methods.NETWORK_METHODS) - {"multitask"}:
        assert set(results["verdict"][key]["ahead_of"]) == set(methods.PEER_METHODS)


@pytest.mark.parametrize("flag", ["remap", "refine_principal_point"])
def test_a_remapped_camera_must_be_refined_first(flag):
    with pytest.raises(ValueError, match="needs refine"):
        colmap.CameraSpec("SIMPLE_DIVISION", (300.0, 310.0, 94.0, -0.4), **{flag: True})


def test_command_line_rejects_a_distortion_outside_the_paper_range(tmp_path, capsys):
    assert slam.main(["--lam", "0.5", "--out", str(tmp_path)]) == 1
    assert (
        capsys.readouterr().err.strip()
        == "error: lam must be in the paper's range [-1, 0], got 0.5"
    )


def test_a_straight_drive_is_refused_before_mapping():
    poses = np.tile(np.eye(4), (10, 1, 1))
    poses[:, 2, 3] = np.arange(10.0)
    with pytest.raises(ValueError, match="straight line"):
        sequence.check_alignable(poses, "straight")
    poses[6:, 0, 3] = np.arange(4.0)  # a turn
    sequence.check_alignable(poses, "turning")


# ---- the camera probe -------------------------------------------------------------------------


def test_probe_spread_is_the_median_and_its_relative_error():
    rows = np.array([[0.5, 0.5, 0.5, -0.2], [0.6, 0.5, 0.5, -0.4], [0.7, 0.5, 0.5, -0.9]])
    summary = camera_probe.spread(rows, Camera(0.58, 0.5, 0.5, -0.39))
    assert summary["f"]["median"] == pytest.approx(0.6)
    assert summary["f"]["median_relative_error"] == pytest.approx(0.02 / 0.58)
    assert summary["lam"]["median_relative_error"] == pytest.approx(0.01 / 0.39)
    assert summary["f"]["p10"] == pytest.approx(0.52) and summary["f"]["p90"] == pytest.approx(0.68)
    assert summary["f"]["median_signed_error"] == pytest.approx(0.02 / 0.58)
    assert summary["lam"]["median_signed_error"] == pytest.approx(-0.01 / 0.39)


def test_probe_interval_collapses_on_a_constant_drive_and_widens_with_runs():
    truth = Camera(0.5, 0.5, 0.5, -0.4)
    constant = np.tile([0.6, 0.5, 0.5, -0.4], (40, 1))
    summary = camera_probe.spread(constant, truth)["f"]
    low, high = summary["median_signed_error_p5"], summary["median_signed_error_p95"]
    assert low == pytest.approx(0.2) and high == pytest.approx(0.2)
    # The same 100 readings, once in long runs (a drive whose street changes slowly) and once
    # shuffled: blocks of consecutive frames keep the runs, so the interval is wider for them,
    # and both intervals hold the sample median's error.
    readings = np.sort(np.random.default_rng(0).normal(0.6, 0.1, 100))
    shuffled = np.random.default_rng(1).permutation(readings)
    widths = []
    for f in (readings, shuffled):
        rows = np.column_stack([f, np.full(100, 0.5), np.full(100, 0.5), np.full(100, -0.4)])
        summary = camera_probe.spread(rows, truth)["f"]
        low, high = summary["median_signed_error_p5"], summary["median_signed_error_p95"]
        assert low <= summary["median_signed_error"] <= high
        widths.append(high - low)
    assert widths[0] > 2 * widths[1]
    # Resamples are made of whole runs of consecutive readings.
    medians = camera_probe.block_bootstrap_medians(np.arange(25.0), block=5)
    assert medians.shape == (camera_probe.BOOTSTRAP_RESAMPLES,)
    assert np.all((medians >= 2) & (medians <= 22))


def test_probe_sees_other_scenes_through_the_drive_camera(tmp_path, monkeypatch):
    import jaxcal.scenes

    asked = []

    def render_views(seed, n_views, *, size, K=None, view_seed=0, **options):
        asked.append((seed, tuple(size), np.asarray(K, np.float64)))
        return render_stand_in(seed, n_views, size=size, K=np.asarray(K, np.float32))

    monkeypatch.setattr(jaxcal.scenes, "render_views", render_views, raising=False)
    checkpoint = write_tiny_checkpoint(tmp_path / "tiny.safetensors")
    config = slam.SlamConfig(
        checkpoints=(str(checkpoint),), n_frames=12, calib_frames=6, hw=(96, 320)
    )
    results = camera_probe.probe(config, 4, renderer=render_stand_in)
    camera = sequence.study_camera(config.lam)
    K_src, src_hw = sequence.source_rig(camera, config.hw)
    # The other scenes: test-split seeds, not the drive's, rendered with the drive's own rig.
    seeds = results["other_scenes"]["scene_seeds"]
    assert [seed for seed, _, _ in asked] == seeds == [0, 1, 2, 3] and config.seed not in seeds
    for _, size, K in asked:
        assert size == src_hw
        np.testing.assert_allclose(K, K_src, atol=1e-4)
    row = results["networks"]["deepsup"]
    assert results["drive"]["frames"] == 6 and results["true_camera"]["lam"] == config.lam
    # Each set's figures are the network's own predictions on those frames (frame by frame).
    from experiments.calibration.networks import load_networks, predict_parameters

    frames, _ = camera_probe.other_scene_frames(camera, config.hw, 4)
    predictor = load_networks((str(checkpoint),))["deepsup"].predictor
    expected = camera_probe.spread(predict_parameters(predictor, frames), camera)
    for name in camera_probe.PROBED:
        assert row["other_scenes"][name] == pytest.approx(expected[name])
    table = camera_probe.markdown_table(results)
    assert "| deepsup | drive |" in table and "| deepsup | other scenes |" in table
    with pytest.raises(ValueError, match="views must be positive, got 0"):
        camera_probe.other_scene_frames(camera, config.hw, 0)


# ---- step (1) alone, over many drives ---------------------------------------------------------


def test_video_calibration_errors_against_hand_derived_values():
    truth = Camera(0.6, 0.5, 0.45, -0.3)
    exact = video_calibration.calibration_errors(methods._fields(truth), truth, (200, 600))
    assert all(value == 0 for value in exact.values())
    # f 10 % long with lam scaled by 1.21: the same distortion in image units.
    guess = {"f": 0.66, "cx": 0.51, "cy": 0.44, "lam": -0.3 * 1.21}
    errors = video_calibration.calibration_errors(guess, truth, (200, 600))
    assert errors["f"] == pytest.approx(0.1) and errors["f_signed"] == pytest.approx(0.1)
    assert errors["lam_image"] == pytest.approx(0.0, abs=1e-12)
    assert (errors["cx_px"], errors["cy_px"]) == pytest.approx((6.0, -2.0))
    assert errors["c_px"] == pytest.approx(math.hypot(6.0, 2.0))
    guess["lam"] = -0.3  # now too weak by 1 / 1.21 in image units
    assert video_calibration.calibration_errors(guess, truth, (200, 600))[
        "lam_image"
    ] == pytest.approx(1 - 1 / 1.21)


def test_video_calibration_draws_are_seeded_and_avoid_the_slam_drive():
    cameras = video_calibration.draw_cameras(20, seed=3)
    assert cameras == video_calibration.draw_cameras(20, seed=3)
    for camera in cameras:
        for name, (low, high) in video_calibration.CAMERA_RANGES.items():
            assert low <= getattr(camera, name) <= high
    seeds = video_calibration.drive_seeds(30, seed=3)
    assert len(set(seeds)) == 30 and slam.TEST_SCENE_SEED not in seeds
    assert all(0 <= s < 100 for s in seeds)  # the test split
    with pytest.raises(ValueError, match="at most 99 test scenes"):
        video_calibration.drive_seeds(100, seed=0)


def test_video_calibration_end_to_end(tmp_path):
    checkpoint = write_tiny_checkpoint(tmp_path / "tiny.safetensors")
    config = video_calibration.VideoConfig(
        drives=1, frames=6, hw=(96, 320), checkpoint=str(checkpoint)
    )
    results = video_calibration.evaluate_videos(config, renderer=render_stand_in)
    slam_drive, other = results["drives"]
    assert slam_drive["name"] == f"rendered seed {slam.TEST_SCENE_SEED}"
    assert other["true_camera"]["f"] != slam_drive["true_camera"]["f"]  # a drawn camera
    for drive in results["drives"]:
        network, with_lines = drive["network"], drive["network_lines"]
        assert network["available"] and with_lines["available"], with_lines["note"]
        assert with_lines["calibration"]["f"] == network["calibration"]["f"]
        assert with_lines["errors"]["f"] == network["errors"]["f"]
        assert with_lines["calibration"]["cx"] != network["calibration"]["cx"]
        # Street frames show no trusted vanishing points: fusing moves lam, and the medians of f
        # and the principal point stay the network's.
        fused = drive["network_fused"]
        assert fused["available"] and "fused" in fused["note"]
        for name in ("f", "cx", "cy"):
            assert fused["calibration"][name] == network["calibration"][name]
    assert results["summary"]["network_lines"]["drives"] == 2
    assert results["summary"]["network_fused"]["drives"] == 2
    table = video_calibration.markdown_table(results)
    assert sum(line.startswith("| rendered seed") for line in table.splitlines()) == 6


def test_frames_spread_evenly_with_both_ends():
    from experiments.slam.lines_frames import evenly_spaced

    assert evenly_spaced(100, 1).tolist() == [0]
    assert evenly_spaced(100, 2).tolist() == [0, 99]
    assert evenly_spaced(9, 5).tolist() == [0, 2, 4, 6, 8]
    assert evenly_spaced(5, 5).tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="cannot take 6 of 5"):
        evenly_spaced(5, 6)


def test_lines_frames_end_to_end(tmp_path):
    from experiments.slam import lines_frames

    checkpoint = write_tiny_checkpoint(tmp_path / "tiny.safetensors")
    config = video_calibration.VideoConfig(
        drives=1, frames=6, hw=(96, 320), checkpoint=str(checkpoint)
    )
    results = lines_frames.evaluate(config, (1, 6), renderer=render_stand_in)
    assert [len(d["rows"]) for d in results["drives"]] == [2, 2]
    for drive in results["drives"]:
        one, six = drive["rows"]
        assert (one["frames"], six["frames"]) == (1, 6)
        assert 0 < one["n_curves"] < six["n_curves"]  # pooling adds every frame's curves
        assert six["lines"]["c_px"] >= 0 and six["network"]["lam_image"] >= 0
    # The six-frame rows are video_calibration's "network" and "network + lines" ways.
    videos = video_calibration.evaluate_videos(config, renderer=render_stand_in)
    for drive, video in zip(results["drives"], videos["drives"], strict=True):
        six = drive["rows"][1]
        for name in ("lam_image", "c_px"):
            assert six["network"][name] == pytest.approx(abs(video["network"]["errors"][name]))
            assert six["lines"][name] == pytest.approx(
                abs(video["network_lines"]["errors"][name]), rel=1e-6, abs=1e-9
            )
    summary = results["summary"][1]
    assert summary["read"] == 2 and summary["frames"] == 6
    assert summary["lines_c_px"] == pytest.approx(
        np.median([d["rows"][1]["lines"]["c_px"] for d in results["drives"]])
    )
    table = lines_frames.markdown_table(results)
    assert table.count("| rendered seed") == 4


def test_video_calibration_groups_a_calibrated_folder_by_camera(tmp_path):
    from experiments.calibration.middlebury import calibration_entry, write_calibration

    hw = (96, 320)
    one, other = Camera(0.6, 0.49, 0.5, -0.3), Camera(0.8, 0.5, 0.52, -0.2)
    entries = []
    for index, camera in enumerate((one, other, one)):
        name = f"view{index}.png"
        image = np.random.default_rng(index).integers(0, 255, (*hw, 3), dtype=np.uint8)
        assert cv2.imwrite(str(tmp_path / name), image)
        entries.append(calibration_entry(name, hw, camera))
    write_calibration(tmp_path, entries)
    (group,) = video_calibration.photo_sequences(tmp_path)  # the lone view is left out
    assert group.info["files"] == ["view0.png", "view2.png"] and group.frames.shape == (2, *hw, 3)
    np.testing.assert_allclose(
        [float(getattr(group.camera, n)) for n in ("f", "cx", "cy", "lam")], [0.6, 0.49, 0.5, -0.3]
    )
    (tmp_path / "view2.png").unlink()
    write_calibration(tmp_path, entries[:2])
    with pytest.raises(ValueError, match="no camera with two or more calibrated views"):
        video_calibration.photo_sequences(tmp_path)
