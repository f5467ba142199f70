"""KITTI Raw: a fake tree in the real formats; K, lam, poses, splits and bad input."""

import warnings

import cv2
import numpy as np
import pytest

from jaxcal.data import kitti
from jaxcal.data.images import write_png


def calib_text(*entries):
    """A KITTI calibration file: one ``key: values`` line per entry."""
    return "".join(f"{key}: {values}\n" for key, values in entries)


# The published 2011_09_26 calibration files (camera 00 as in REFERENCE.md).
CAM_TO_CAM = calib_text(
    ("calib_time", "09-Jan-2012 13:57:47"),
    ("corner_dist", "9.950000e-02"),
    ("S_00", "1.392000e+03 5.120000e+02"),
    (
        "K_00",
        "9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 "
        "2.331966e+02 0.000000e+00 0.000000e+00 1.000000e+00",
    ),
    ("D_00", "-3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02"),
    (
        "R_00",
        "1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 "
        "0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00",
    ),
    ("T_00", "2.573699e-16 -1.059758e-16 1.614870e-16"),
    ("S_rect_00", "1.242000e+03 3.750000e+02"),
    (
        "R_rect_00",
        "9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 "
        "-4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01",
    ),
    (
        "P_rect_00",
        "7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 "
        "7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 "
        "1.000000e+00 0.000000e+00",
    ),
    ("S_01", "1.392000e+03 5.120000e+02"),
    (
        "K_01",
        "9.895267e+02 0.000000e+00 7.020000e+02 0.000000e+00 9.878386e+02 "
        "2.455590e+02 0.000000e+00 0.000000e+00 1.000000e+00",
    ),
    ("D_01", "-3.644661e-01 1.790019e-01 1.148107e-03 -6.298563e-04 -5.314062e-02"),
    (
        "R_01",
        "9.993513e-01 1.860866e-02 -3.083487e-02 -1.887662e-02 9.997863e-01 "
        "-8.421873e-03 3.067156e-02 8.998467e-03 9.994890e-01",
    ),
    ("T_01", "-5.370000e-01 4.822061e-03 -1.252488e-02"),
    ("S_rect_01", "1.242000e+03 3.750000e+02"),
    (
        "R_rect_01",
        "9.996878e-01 -8.976826e-03 2.331651e-02 8.876121e-03 9.999508e-01 "
        "4.418952e-03 -2.335503e-02 -4.210612e-03 9.997184e-01",
    ),
    (
        "P_rect_01",
        "7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 "
        "7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 "
        "1.000000e+00 0.000000e+00",
    ),
    ("S_02", "1.392000e+03 5.120000e+02"),
    (
        "K_02",
        "9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 "
        "2.241806e+02 0.000000e+00 0.000000e+00 1.000000e+00",
    ),
    ("D_02", "-3.691481e-01 1.968681e-01 1.353473e-03 5.677587e-04 -6.770705e-02"),
    (
        "R_02",
        "9.999758e-01 -5.267463e-03 -4.552439e-03 5.251945e-03 9.999804e-01 "
        "-3.413835e-03 4.570332e-03 3.389843e-03 9.999838e-01",
    ),
    ("T_02", "5.956621e-02 2.900141e-04 2.577209e-03"),
    ("S_rect_02", "1.242000e+03 3.750000e+02"),
    (
        "R_rect_02",
        "9.998817e-01 1.511453e-02 -2.841595e-03 -1.511724e-02 9.998853e-01 "
        "-9.338510e-04 2.827154e-03 9.766976e-04 9.999955e-01",
    ),
    (
        "P_rect_02",
        "7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 "
        "7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 "
        "1.000000e+00 2.745884e-03",
    ),
    ("S_03", "1.392000e+03 5.120000e+02"),
    (
        "K_03",
        "9.037596e+02 0.000000e+00 6.957519e+02 0.000000e+00 9.019653e+02 "
        "2.242509e+02 0.000000e+00 0.000000e+00 1.000000e+00",
    ),
    ("D_03", "-3.639558e-01 1.788651e-01 6.029694e-04 -3.922424e-04 -5.382460e-02"),
    (
        "R_03",
        "9.995599e-01 1.699522e-02 -2.431313e-02 -1.704422e-02 9.998531e-01 "
        "-1.809756e-03 2.427880e-02 2.223358e-03 9.997028e-01",
    ),
    ("T_03", "-4.731050e-01 5.551470e-03 -5.250882e-03"),
    ("S_rect_03", "1.242000e+03 3.750000e+02"),
    (
        "R_rect_03",
        "9.998321e-01 -7.193136e-03 1.685599e-02 7.232804e-03 9.999712e-01 "
        "-2.293585e-03 -1.683901e-02 2.415116e-03 9.998553e-01",
    ),
    (
        "P_rect_03",
        "7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 "
        "7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 "
        "1.000000e+00 2.729905e-03",
    ),
)
VELO_TO_CAM = calib_text(
    ("calib_time", "15-Mar-2012 11:37:16"),
    (
        "R",
        "7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 "
        "-9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02",
    ),
    ("T", "-4.069766e-03 -7.631618e-02 -2.717806e-01"),
    ("delta_f", "0.000000e+00 0.000000e+00"),
    ("delta_c", "0.000000e+00 0.000000e+00"),
)
IMU_TO_VELO = calib_text(
    ("calib_time", "25-May-2012 16:47:16"),
    (
        "R",
        "9.999976e-01 7.553071e-04 -2.035826e-03 -7.854027e-04 9.998898e-01 "
        "-1.482298e-02 2.024406e-03 1.482454e-02 9.998881e-01",
    ),
    ("T", "-8.086759e-01 3.195559e-01 -7.997231e-01"),
)
P_RECT_02 = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
# 1e-5 degree of longitude at latitude 49: 6378137 m * pi / 180 * 1e-5 * cos(49 deg)
#   = 1.1131949 m * 0.6560590 = 0.7303216 m (east, in the Mercator frame of the first frame).
EAST_STEP_M = 0.7303216


def oxts_line(lat=49.0, lon=8.4, alt=110.0, roll=0.0, pitch=0.0, yaw=0.0):
    # 30 fields: lat lon alt roll pitch yaw, velocities, accelerations, rates, accuracies, modes.
    rest = " ".join(["0.1"] * 17) + " 0.05 0.02 4 10 4 4 6"
    return f"{lat:.12f} {lon:.12f} {alt:.4f} {roll:.12f} {pitch:.12f} {yaw:.12f} {rest}\n"


# Three frames: rest, 1e-5 deg east (heading east), the same place turned 90 deg left.
OXTS_LINES = [oxts_line(), oxts_line(lon=8.4 + 1e-5), oxts_line(lon=8.4 + 1e-5, yaw=np.pi / 2)]


def write_drive(date_dir, drive, *, layout="sync", hw=(125, 414), n_frames=3, oxts=OXTS_LINES):
    folder = date_dir / f"{drive}_{layout}"
    for camera in (2, 3):
        data = folder / f"image_{camera:02d}" / "data"
        for i in range(n_frames):
            image = np.zeros((*hw, 3), np.uint8)
            image[..., 0] = 40 * i + camera  # frame number and camera, readable back
            image[..., 1] = np.linspace(0, 255, hw[1]).astype(np.uint8)
            write_png(data / f"{i:010d}.png", image)
    oxts_data = folder / "oxts" / "data"
    oxts_data.mkdir(parents=True)
    for i, line in enumerate(oxts):
        (oxts_data / f"{i:010d}.txt").write_text(line)
    return folder


def write_date(root, date, extrinsics=True):
    date_dir = root / date
    date_dir.mkdir(parents=True, exist_ok=True)
    (date_dir / "calib_cam_to_cam.txt").write_text(CAM_TO_CAM)
    if extrinsics:
        (date_dir / "calib_velo_to_cam.txt").write_text(VELO_TO_CAM)
        (date_dir / "calib_imu_to_velo.txt").write_text(IMU_TO_VELO)
    return date_dir


@pytest.fixture
def tree(tmp_path):
    """Train drive 0001 (frames at a third of 1242x375), static 0017, validation 0071 (full
    size), the unrectified test drive; 2011_09_29 without extrinsic files."""
    root = tmp_path / "kitti"
    d26 = write_date(root, "2011_09_26")
    write_drive(d26, "2011_09_26_drive_0001")
    write_drive(d26, "2011_09_26_drive_0017")
    write_drive(
        write_date(root, "2011_09_29", extrinsics=False), "2011_09_29_drive_0071", hw=(375, 1242)
    )
    write_drive(
        write_date(root, "2011_10_03"),
        "2011_10_03_drive_0027",
        layout="extract",
        hw=(512, 1392),
        n_frames=2,
        oxts=OXTS_LINES[:2],
    )
    return root


def quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*args, **kwargs)


# ---- splits --------------------------------------------------------------------------------


def test_paper_split_counts_and_disjointness():
    splits = kitti.PAPER_SPLITS
    assert len(splits["train"]) == 42  # the paper's count
    assert set(kitti.CITY_DRIVES).isdisjoint(kitti.RESIDENTIAL_DRIVES)
    assert not set(splits["train"]) & (set(splits["val"]) | set(splits["test"]))
    assert not set(splits["train"]) & set(kitti.STATIC_DRIVES)
    assert "2011_10_03_drive_0027" in kitti.RESIDENTIAL_DRIVES
    assert "2011_09_29_drive_0071" in kitti.CITY_DRIVES


def test_train_split_reads_listed_drives_and_reports_the_missing(tree):
    with pytest.warns(UserWarning, match="1 of 42 drives") as caught:
        source = kitti.KittiSource(tree, split="train", size=(375, 1242))
    assert "2011_09_30_drive_0028" in str(caught[0].message)
    assert [d.name for d in source.drives] == ["2011_09_26_drive_0001"]  # 0017 is excluded
    assert len(source.missing) == 41 and len(source) == 3
    with pytest.raises(ValueError, match="missing: "):
        kitti.KittiSource(tree, split="train", allow_missing=False)


def test_val_and_test_splits(tree):
    val = kitti.KittiSource(tree, split="val")
    assert [d.name for d in val.drives] == ["2011_09_29_drive_0071"] and val.layout == "sync"
    test = kitti.KittiSource(tree, split="test", size=(512, 1392))
    assert test.layout == "extract" and len(test) == 2


# ---- intrinsics ----------------------------------------------------------------------------


def test_K_is_P_rect_at_the_calibration_size(tree):
    source = kitti.KittiSource(tree, split="val", size=(375, 1242))
    element = source[1]
    assert element["image"].shape == (375, 1242, 3) and element["image"].dtype == np.uint8
    assert element["image"][0, 0, 0] == 40 + 2  # frame 1 of camera 2
    np.testing.assert_allclose(element["K"], P_RECT_02, rtol=1e-6)
    assert element["K"].dtype == np.float32
    right = kitti.KittiSource(tree, split="val", camera=3)[0]
    assert right["image"][0, 0, 0] == 3


def test_K_follows_images_stored_at_another_size(tree):
    from jaxcal.geometry.camera import Camera

    # Drive 0001's frames are 1242x375 shrunk by 3: P_rect scales with the pixel-centre rule.
    source = quiet(kitti.KittiSource, tree, split="train", size=(125, 414))
    K = source[0]["K"]
    expected = Camera.from_K(P_RECT_02, (375, 1242)).resize((375, 1242), (125, 414)).K((125, 414))
    np.testing.assert_allclose(K, np.asarray(expected), rtol=1e-5)
    assert K[0, 0] == pytest.approx(721.5377 / 3, rel=1e-6)
    assert K[0, 2] == pytest.approx((609.5593 + 0.5) / 3 - 0.5, rel=1e-6)
    # Brought up to 1242x375 again, K is P_rect again.
    up = quiet(kitti.KittiSource, tree, split="train", size=(375, 1242))[0]
    np.testing.assert_allclose(up["K"], P_RECT_02, rtol=1e-5)


def test_unrectified_layout_is_the_division_model_of_K_D(tree):
    element = kitti.KittiSource(tree, split="test", size=(512, 1392))[0]
    K, lam = element["K"].astype(np.float64), float(element["lam"])
    assert -1.0 < lam < 0.0
    calib = kitti.read_calib_file(tree / "2011_10_03" / "calib_cam_to_cam.txt")
    K_cv = kitti.calib_matrix(calib, "K_02", (3, 3))
    D_cv = kitti.calib_matrix(calib, "D_02", (5,))
    # Independent check: OpenCV's undistortion of image pixels vs. the division model.
    xy = np.array([[100.0, 80.0], [1300.0, 450.0], [700.0, 250.0], [200.0, 400.0]])
    undistorted = cv2.undistortPoints(xy[:, None], K_cv, D_cv, P=K_cv).reshape(-1, 2)
    s_d = (xy - K[:2, 2]) / K[0, 0]
    s_u = s_d / (1.0 + lam * np.sum(s_d**2, axis=1, keepdims=True))
    error = np.linalg.norm(s_u * K[0, 0] + K[:2, 2] - undistorted, axis=1)
    displacement = np.linalg.norm(xy - undistorted, axis=1)
    assert displacement.max() > 60.0  # the lens bends the corners by tens of pixels ...
    assert np.all(error <= 0.05 * displacement + 0.5)  # ... and lam reproduces it to 5 %


# ---- poses ---------------------------------------------------------------------------------


def test_oxts_to_imu_poses_hand_computed():
    oxts = np.array([[float(v) for v in line.split()] for line in OXTS_LINES])
    poses = kitti.oxts_to_imu_poses(oxts)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(poses[1][:3, 3], [EAST_STEP_M, 0.0, 0.0], atol=1e-6)
    # yaw = 90 deg: the IMU's forward axis points north.
    np.testing.assert_allclose(poses[2][:3, 0], [0.0, 1.0, 0.0], atol=1e-12)
    # R = Rz(yaw) Ry(pitch) Rx(roll), right-handed: pitch 0.1 rad about the left axis tips the
    # nose down to (cos 0.1, 0, -sin 0.1); roll 0.2 rad lifts the left axis to
    # (0, cos 0.2, sin 0.2), which the pitch then turns to
    # (sin 0.1 sin 0.2, cos 0.2, cos 0.1 sin 0.2).
    tilted = np.array([[float(v) for v in oxts_line(pitch=0.1, roll=0.2).split()]])
    rotation = kitti.oxts_to_imu_poses(tilted)[0][:3, :3]
    np.testing.assert_allclose(rotation[:, 0], [0.9950042, 0.0, -0.0998334], atol=1e-7)
    np.testing.assert_allclose(
        rotation[:, 1], [0.0998334 * 0.1986693, 0.9800666, 0.9950042 * 0.1986693], atol=1e-7
    )


def test_camera_poses_with_nominal_axes(tree):
    with pytest.warns(UserWarning, match="nominal"):
        drive = kitti.load_drive(
            tree / "2011_09_29" / "2011_09_29_drive_0071_sync", with_poses=True
        )
    assert drive.pose_source == "nominal IMU-to-camera axes"
    np.testing.assert_allclose(drive.poses[0], np.eye(4), atol=1e-12)
    # Driving east, heading east: the camera moves straight forward (+z) by the hand value.
    np.testing.assert_allclose(drive.poses[1][:3, 3], [0.0, 0.0, EAST_STEP_M], atol=1e-6)
    np.testing.assert_allclose(drive.poses[1][:3, :3], np.eye(3), atol=1e-12)
    # Turned 90 deg left: the camera now looks along the first camera's -x (its left).
    np.testing.assert_allclose(drive.poses[2][:3, 2], [-1.0, 0.0, 0.0], atol=1e-12)


def test_camera_poses_use_the_imu_velo_cam_chain(tree):
    drive = kitti.load_drive(tree / "2011_09_26" / "2011_09_26_drive_0001_sync", with_poses=True)
    assert "calib_imu_to_velo.txt" in drive.pose_source
    velo = kitti.read_calib_file(tree / "2011_09_26" / "calib_velo_to_cam.txt")
    imu = kitti.read_calib_file(tree / "2011_09_26" / "calib_imu_to_velo.txt")
    cam = kitti.read_calib_file(tree / "2011_09_26" / "calib_cam_to_cam.txt")
    rotation = (
        kitti.calib_matrix(cam, "R_rect_00", (3, 3))
        @ kitti.calib_matrix(velo, "R", (3, 3))
        @ kitti.calib_matrix(imu, "R", (3, 3))
    )
    # A pure translation of the IMU by d east appears in the camera frame as rotation @ (d, 0, 0).
    np.testing.assert_allclose(drive.poses[1][:3, 3], rotation @ [EAST_STEP_M, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(drive.poses[1][:3, :3], np.eye(3), atol=1e-9)
    with pytest.warns(UserWarning, match="nominal"):
        element = kitti.KittiSource(tree, split="val", with_poses=True)[2]
    assert element["pose"].shape == (4, 4) and element["pose"].dtype == np.float64


def test_unsynced_frames_take_the_nearest_oxts_record(tree):
    folder = tree / "2011_10_03" / "2011_10_03_drive_0027_extract"
    records = [*OXTS_LINES, oxts_line(lon=8.5)]
    for i, line in enumerate(records):
        (folder / "oxts" / "data" / f"{i:010d}.txt").write_text(line)

    def stamps(*seconds):
        return "".join(f"2011-10-03 12:55:{t:012.9f}\n" for t in seconds)

    (folder / "oxts" / "timestamps.txt").write_text(stamps(1.0, 1.05, 1.1, 1.15))
    (folder / "image_02" / "timestamps.txt").write_text(stamps(1.01, 1.09))
    drive = kitti.load_drive(folder, with_poses=True)
    assert "unrectified camera 02" in drive.pose_source
    # Frames at 1.01 s and 1.09 s pair with OXTS records 0 and 2.
    oxts = np.array([[float(v) for v in records[i].split()] for i in (0, 2)])
    calib = kitti.read_calib_file(tree / "2011_10_03" / "calib_cam_to_cam.txt")
    transform, _ = kitti.camera_from_imu(tree / "2011_10_03", calib, 2, rectified=False)
    expected = kitti.camera_poses(kitti.oxts_to_imu_poses(oxts), transform)
    np.testing.assert_allclose(drive.poses, expected, atol=1e-9)
    (folder / "image_02" / "timestamps.txt").unlink()
    with pytest.raises(ValueError, match="2 frames and 4 OXTS records need timestamps.txt"):
        kitti.load_drive(folder, with_poses=True)


# ---- bad input -----------------------------------------------------------------------------


def test_mismatched_frame_and_oxts_counts(tree):
    folder = tree / "2011_09_26" / "2011_09_26_drive_0001_sync"
    (folder / "oxts" / "data" / "0000000002.txt").unlink()
    with pytest.raises(ValueError, match="3 frames in image_02 but 2 OXTS"):
        kitti.load_drive(folder, with_poses=True)


def test_malformed_calibration_names_key_and_line(tree):
    path = tree / "2011_09_29" / "calib_cam_to_cam.txt"
    path.write_text(CAM_TO_CAM.replace("P_rect_02: 7.215377e+02", "P_rect_02: 7.21x+02"))
    with pytest.raises(ValueError, match=r"calib_cam_to_cam.txt:26: key 'P_rect_02'"):
        kitti.KittiSource(tree, split="val")
    lines = [line for line in CAM_TO_CAM.splitlines() if not line.startswith("P_rect_02")]
    path.write_text("\n".join(lines))
    with pytest.raises(ValueError, match="key 'P_rect_02': missing"):
        kitti.KittiSource(tree, split="val")
    path.write_text(CAM_TO_CAM.replace("S_rect_02: 1.242000e+03 3.750000e+02", "S_rect_02: 1242"))
    with pytest.raises(ValueError, match=r":24: key 'S_rect_02': expected 2 numbers, got 1"):
        kitti.KittiSource(tree, split="val")


def test_corrupt_frame_raises_or_is_skipped(tree):
    frame = (
        tree / "2011_09_29" / "2011_09_29_drive_0071_sync" / "image_02" / "data" / "0000000001.png"
    )
    frame.write_bytes(frame.read_bytes()[:100])  # truncated
    source = kitti.KittiSource(tree, split="val")
    with pytest.raises(ValueError, match="0000000001.png: truncated PNG"):
        source[1]
    skipping = kitti.KittiSource(tree, split="val", on_error="skip")
    with pytest.warns(UserWarning, match="1 unreadable so far"):
        element = skipping[1]
    assert element["image"][0, 0, 0] == 2 * 40 + 2  # the next frame stands in
    frame.unlink()  # listed when the source was made, gone when read
    with pytest.raises(ValueError, match="0000000001.png: image file not found"):
        source[1]


def test_empty_or_missing_root(tmp_path):
    with pytest.raises(ValueError, match="no drive found"):
        kitti.KittiSource(tmp_path, split="train")
    with pytest.raises(ValueError, match="root folder not found"):
        kitti.KittiSource(tmp_path / "nope")
    empty = tmp_path / "2011_09_29" / "2011_09_29_drive_0071_sync" / "image_02" / "data"
    empty.mkdir(parents=True)
    with pytest.raises(ValueError, match="no PNG frames"):
        kitti.KittiSource(tmp_path, split="val")


def test_split_report_command(tree, capsys):
    assert kitti.main([str(tree)]) == 1  # train drives are missing
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("KITTI train (sync): 1 of 42 drives")
    assert out[1].startswith("KITTI val (sync): 1 of 1 drives") and "missing" not in out[1]
    assert out[2].startswith("KITTI test (extract): 1 of 1 drives")
