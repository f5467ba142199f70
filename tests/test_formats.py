"""One list of image suffixes: the command line, the video reader and the folder source read the
same files of a folder."""

import cv2
import numpy as np

from jaxcal.calibration.inputs import expand_inputs
from jaxcal.calibration.video.calibration import read_folder
from jaxcal.data.folder import list_images


def _write_frames(folder):
    rng = np.random.default_rng(0)
    names = ["a.png", "b.PGM", "c.ppm", "d.pbm", "e.JPG", "notes.txt"]
    for name in names[:-1]:
        image = rng.integers(0, 255, (24, 40, 3), dtype=np.uint8)
        if name.lower().endswith((".pgm", ".pbm")):
            image = image[..., 0]
        ok, data = cv2.imencode("." + name.rsplit(".", 1)[1].lower(), image)
        assert ok
        (folder / name).write_bytes(data.tobytes())
    (folder / names[-1]).write_text("not an image")
    return sorted(folder / name for name in names[:-1])


def test_every_reader_lists_the_same_images(tmp_path):
    expected = _write_frames(tmp_path)
    assert [s.path for s in expand_inputs([str(tmp_path)])] == expected
    frames, paths = read_folder(tmp_path)
    assert paths == [str(p) for p in expected]
    assert all(frame.shape == (24, 40, 3) and frame.dtype == np.uint8 for frame in frames)
    assert list_images(tmp_path, recursive=False) == expected
