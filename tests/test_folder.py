"""A user's folder of calibrated images: OpenCV YAML and jaxcal JSON, sizes, splits, bad input."""

import json
import warnings

import cv2
import numpy as np
import pytest

from jaxcal.data.folder import FolderSource
from jaxcal.data.images import fit_to_size, write_png
from jaxcal.geometry.camera import Camera

K_KITTI = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])


def write_images(folder, n, hw=(375, 1242), start=0):
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(start, start + n):
        image = np.zeros((*hw, 3), np.uint8)
        image[..., 0] = i
        image[..., 1] = np.linspace(0, 255, hw[1]).astype(np.uint8)  # a horizontal ramp
        write_png(folder / f"frame_{i:03d}.png", image)


def write_opencv_yaml(path, K, dist, hw):
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", hw[1])
    storage.write("image_height", hw[0])
    storage.write("camera_matrix", np.asarray(K, np.float64))
    storage.write("distortion_coefficients", np.asarray(dist, np.float64).reshape(1, -1))
    storage.release()


# The OpenCV calibration YAML as calibration tools write it (REFERENCE.md).
HANDWRITTEN_YAML = """%YAML:1.0
---
image_width: 1242
image_height: 375
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 7.215377e+02, 0., 6.095593e+02, 0., 7.215377e+02,
       1.728540e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0., 0., 0., 0., 0. ]
"""


def test_opencv_yaml_pinhole(tmp_path):
    write_images(tmp_path, 2)
    write_opencv_yaml(tmp_path / "calibration.yaml", K_KITTI, np.zeros(5), (375, 1242))
    source = FolderSource(tmp_path, size=(375, 1242))
    element = source[1]
    assert len(source) == 2 and element["image"][0, 0, 0] == 1
    np.testing.assert_allclose(element["K"], K_KITTI, rtol=1e-6)
    assert "lam" not in element


def test_opencv_yaml_with_distortion_gives_lam(tmp_path):
    write_images(tmp_path, 1, hw=(512, 1392))
    K = np.array([[959.791, 0.0, 696.0217], [0.0, 956.9251, 224.1806], [0.0, 0.0, 1.0]])
    dist = [-0.3691481, 0.1968681, 0.001353473, 0.0005677587, -0.06770705]
    write_opencv_yaml(tmp_path / "camera.yml", K, dist, (512, 1392))
    element = FolderSource(tmp_path, size=(512, 1392))[0]
    expected = Camera.from_opencv(K, dist, (512, 1392))
    assert float(element["lam"]) == pytest.approx(float(expected.lam), rel=1e-5)
    assert element["K"][0, 0] == pytest.approx((959.791 + 956.9251) / 2, rel=1e-5)
    # Without image_width / image_height the fit spans the images' own size.
    storage = cv2.FileStorage(str(tmp_path / "camera.yml"), cv2.FILE_STORAGE_WRITE)
    storage.write("camera_matrix", K)
    storage.write("distortion_coefficients", np.asarray(dist).reshape(1, 5))
    storage.release()
    unsized = FolderSource(tmp_path, size=(512, 1392))[0]
    assert float(unsized["lam"]) == pytest.approx(float(expected.lam), rel=1e-5)


def test_jaxcal_json_per_image_and_aggregate(tmp_path):
    write_images(tmp_path, 3, hw=(188, 621))
    document = {
        "version": 1,
        "images": [
            {
                "path": "frame_001.png",
                "width": 1242,
                "height": 375,
                "f": 0.5,
                "cx": 0.5,
                "cy": 0.5,
                "lam": -0.2,
            }
        ],
        "aggregate": {"f": 0.58, "cx": 0.49, "cy": 0.46, "lam": 0.0},
    }
    (tmp_path / "calibration.json").write_text(json.dumps(document, indent=1))
    source = FolderSource(tmp_path, size=(188, 621))
    # Normalized aggregate applied at the image's own size.
    np.testing.assert_allclose(source[0]["K"][0], [0.58 * 621, 0.0, 0.49 * 621], rtol=1e-6)
    assert source[0]["lam"] == 0.0  # every element has "lam" once one image does
    # Frame 1's entry is for 1242x375: scaled to 621x188 with the pixel-centre rule.
    listed = source[1]
    assert float(listed["lam"]) == pytest.approx(-0.2)
    assert listed["K"][0, 2] == pytest.approx((0.5 * 1242 + 0.5) * 621 / 1242 - 0.5, rel=1e-6)
    assert listed["K"][1, 2] == pytest.approx((0.5 * 375 + 0.5) * 188 / 375 - 0.5, rel=1e-6)


def test_images_of_another_aspect_are_cropped_and_resized_with_K(tmp_path):
    write_images(tmp_path, 1, hw=(480, 640))
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    write_opencv_yaml(tmp_path / "calibration.yaml", K, np.zeros(5), (480, 640))
    element = FolderSource(tmp_path, size=(100, 300))[0]
    assert element["image"].shape == (100, 300, 3)
    # Reference: the same crop + resize through jaxcal.geometry.camera.Camera (a square-pixel
    # model).
    reference = Camera.from_K(K, (480, 640)).to_network((480, 640), (100, 300)).K((100, 300))
    np.testing.assert_allclose(element["K"], np.asarray(reference), rtol=2e-3)
    # The ramp's value at a pixel tells where it came from: x' = (x - x0 + 0.5) s - 0.5.
    x0, crop_w = 0, 640  # the 640x213 window at y = 133
    scale = 300 / crop_w
    ramp = np.linspace(0, 255, 640).astype(np.uint8).astype(float)
    column = 150
    source_x = (column + 0.5) / scale - 0.5 + x0
    assert element["image"][50, column, 1] == pytest.approx(
        np.interp(source_x, np.arange(640), ramp), abs=2
    )


def test_fit_to_size_K_matches_camera_for_uniform_scale():
    image = np.zeros((375, 1242, 3), np.uint8)
    small, K = fit_to_size(image, K_KITTI, (125, 414))
    reference = Camera.from_K(K_KITTI, (375, 1242)).resize((375, 1242), (125, 414)).K((125, 414))
    np.testing.assert_allclose(K, np.asarray(reference), rtol=1e-6)
    assert small.shape == (125, 414, 3)


def test_splits_by_subfolder_or_stable_hash(tmp_path):
    write_images(tmp_path, 20)
    write_opencv_yaml(tmp_path / "calibration.yaml", K_KITTI, np.zeros(5), (375, 1242))
    train = FolderSource(tmp_path, split="train")
    val = FolderSource(tmp_path, split="val")
    assert len(train) + len(val) == 20 and len(val) >= 1
    assert not set(train.paths) & set(val.paths)
    write_images(tmp_path, 5, start=20)  # new images never move old ones between splits
    assert set(val.paths) <= set(FolderSource(tmp_path, split="val").paths)
    write_images(tmp_path / "test", 2)
    assert len(FolderSource(tmp_path, split="test")) == 2  # uses the top calibration


# ---- bad input -----------------------------------------------------------------------------


def test_malformed_yaml_names_key_and_line(tmp_path):
    write_images(tmp_path, 1)
    path = tmp_path / "calibration.yaml"
    path.write_text(HANDWRITTEN_YAML)
    np.testing.assert_allclose(FolderSource(tmp_path)[0]["K"], K_KITTI, rtol=1e-6)
    # A missing comma in camera_matrix's data, on line 10.
    path.write_text(HANDWRITTEN_YAML.replace("1.728540e+02, 0.", "1.728540e+02 0."))
    with pytest.raises(ValueError, match=r"calibration.yaml:10: key 'camera_matrix'"):
        FolderSource(tmp_path)
    path.write_text(HANDWRITTEN_YAML.replace("rows: 3", "rows: 2"))
    with pytest.raises(ValueError, match=r"calibration.yaml:\d+: key 'camera_matrix'"):
        FolderSource(tmp_path)
    path.write_text(HANDWRITTEN_YAML.replace("camera_matrix", "cam_matrix"))
    with pytest.raises(ValueError, match="key 'camera_matrix': missing"):
        FolderSource(tmp_path)


def test_malformed_json_names_key_and_line(tmp_path):
    write_images(tmp_path, 2)
    path = tmp_path / "calibration.json"
    entries = [
        {"path": "frame_000.png", "K": K_KITTI.tolist()},
        {"path": "frame_001.png", "f": "wide"},
    ]
    path.write_text(json.dumps({"version": 1, "images": entries}, indent=1))
    line = next(i for i, row in enumerate(path.read_text().splitlines(), 1) if '"wide"' in row)
    with pytest.raises(
        ValueError, match=rf"calibration.json:{line}: key 'f': expected a finite number"
    ):
        FolderSource(tmp_path)
    path.write_text('{"version": 1,\n "images": [\n')
    with pytest.raises(ValueError, match=r"calibration.json:3: not valid JSON"):
        FolderSource(tmp_path)
    path.write_text(json.dumps({"version": 1, "images": entries[:1]}))
    with pytest.raises(ValueError, match="no entry for image 'frame_001.png'"):
        FolderSource(tmp_path)
    plumb_lines = {"f": None, "cx": 0.5, "cy": 0.5, "lam": -0.3, "K": None}
    path.write_text(json.dumps({"version": 1, "aggregate": plumb_lines}))
    with pytest.raises(ValueError, match="key 'f': unknown"):
        FolderSource(tmp_path)


def test_empty_folder_missing_calibration_and_corrupt_image(tmp_path):
    with pytest.raises(ValueError, match="no images"):
        FolderSource(tmp_path)
    write_images(tmp_path, 3)
    with pytest.raises(ValueError, match="no calibration file"):
        FolderSource(tmp_path)
    write_opencv_yaml(tmp_path / "calibration.yaml", K_KITTI, np.zeros(5), (375, 1242))
    (tmp_path / "frame_001.png").write_bytes(b"\x89PNG not really")
    source = FolderSource(tmp_path)
    with pytest.raises(ValueError, match="frame_001.png: not a decodable image"):
        source[1]
    skipping = FolderSource(tmp_path, on_error="skip")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert skipping[1]["image"][0, 0, 0] == 2
    assert "frame_001.png" in str(caught[0].message) and len(skipping.skipped) == 1


def test_folder_through_the_loader_with_a_worker(tmp_path):
    from jaxcal.data.loader import Batch, DataLoader, IndexSampler

    write_images(tmp_path, 5, hw=(60, 200))
    write_opencv_yaml(tmp_path / "calibration.yaml", K_KITTI / 6.21, np.zeros(5), (60, 200))
    source = FolderSource(tmp_path, size=(30, 100))

    def batches(workers):
        sampler = IndexSampler(len(source), shuffle=True, num_epochs=1, seed=3)
        loader = DataLoader(
            data_source=source, sampler=sampler, operations=[Batch(2)], worker_count=workers
        )
        with iter(loader) as iterator:
            return list(iterator)

    serial, parallel = batches(0), batches(1)
    assert [b["image"].shape for b in parallel] == [(2, 30, 100, 3)] * 2 + [(1, 30, 100, 3)]
    assert sorted(np.concatenate([b["image"][:, 0, 0, 0] for b in parallel])) == [0, 1, 2, 3, 4]
    for a, b in zip(serial, parallel, strict=True):
        np.testing.assert_array_equal(a["image"], b["image"])
        np.testing.assert_array_equal(a["K"], b["K"])
