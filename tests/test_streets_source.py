"""The streets source: split seeds, record layout, the on-disk pool, make_source specs."""

import dataclasses
import json

import cv2
import numpy as np
import pytest

import jaxcal.scenes
from jaxcal.data import make_source
from jaxcal.data.folder import FolderSource
from jaxcal.data.images import resize_K, write_png
from jaxcal.data.kitti import KittiSource
from jaxcal.data.streets import SPLIT_SEEDS, StreetsSource, split_seeds


class FakeRenderer:
    """Stands in for ``jaxcal.scenes.render_views``: pixels encode (seed, view), counts calls."""

    def __init__(self):
        self.calls = []

    def __call__(self, seed, n_views, *, size, K=None, view_seed=0, **options):
        self.calls.append((seed, view_seed))
        height, width = size
        images = np.zeros((n_views, height, width, 3), np.uint8)
        images[..., 0] = seed % 256
        images[..., 1] = view_seed
        images[..., 2] = np.arange(width, dtype=np.uint8)
        K = np.array([[0.58 * width, 0, 0.49 * width], [0, 0.58 * width, 0.46 * height], [0, 0, 1]])
        poses = np.tile(np.eye(4), (n_views, 1, 1))
        poses[:, 0, 3] = view_seed + 0.25
        depth = np.ones((n_views, height, width), np.float32)
        return {"images": images, "depth": depth, "K": K.astype(np.float32), "poses": poses}


@pytest.fixture
def renderer(monkeypatch):
    fake = FakeRenderer()
    monkeypatch.setattr(jaxcal.scenes, "render_views", fake, raising=False)
    return fake


def test_split_seeds_are_disjoint_and_bounded():
    ranges = sorted(SPLIT_SEEDS.values())
    assert all(a[1] <= b[0] for a, b in zip(ranges, ranges[1:], strict=False))
    assert list(split_seeds("val", 3)) == [100, 101, 102]
    with pytest.raises(ValueError, match="n_scenes must be in"):
        split_seeds("test", 101)  # would reach the validation seeds
    with pytest.raises(ValueError, match="split must be"):
        split_seeds("holdout", 1)


def test_records_walk_scenes_first(renderer):
    source = StreetsSource("val", size=(12, 36), n_scenes=3, views_per_scene=2)
    assert len(source) == 6
    assert [source.scene_and_view(k) for k in range(6)] == [
        (100, 0), (101, 0), (102, 0), (100, 1), (101, 1), (102, 1)
    ]  # fmt: skip
    element = source[4]
    assert element["image"].shape == (12, 36, 3) and element["image"].dtype == np.uint8
    assert (element["image"][0, 0, 0], element["image"][0, 0, 1]) == (101, 1)
    assert element["K"].dtype == np.float32 and element["pose"].dtype == np.float64
    assert element["pose"][0, 3] == 1.25
    with pytest.raises(IndexError):
        source[6]


def test_pool_is_rendered_once_and_reused(renderer, tmp_path):
    first = StreetsSource("test", size=(12, 36), n_scenes=2, views_per_scene=2, cache_dir=tmp_path)
    assert first.render_pool() == 4
    assert len(renderer.calls) == 4
    pool = first.pool_dir()
    assert len(list(pool.glob("*.png"))) == 4 and len(list(pool.glob("*.json"))) == 4
    meta = json.loads((pool / "s0000001_v0001.json").read_text())
    assert meta["seed"] == 1 and meta["view_seed"] == 1
    rendered = [first.render(*first.scene_and_view(k)) for k in range(4)]
    renderer.calls.clear()
    again = StreetsSource("test", size=(12, 36), n_scenes=2, views_per_scene=2, cache_dir=tmp_path)
    for k in range(4):  # a later run reads the pool, bit for bit
        element = again[k]
        for name in ("image", "K", "pose"):
            np.testing.assert_array_equal(element[name], rendered[k][name])
    assert renderer.calls == []
    other = StreetsSource("test", size=(12, 48), n_scenes=2, views_per_scene=2, cache_dir=tmp_path)
    assert other.pool_dir() != pool  # another size is another pool


def test_render_scale_renders_larger_and_area_averages_down(renderer, tmp_path):
    plain = StreetsSource("test", size=(12, 36), n_scenes=1, views_per_scene=1, cache_dir=tmp_path)
    scaled = StreetsSource(
        "test", size=(12, 36), n_scenes=1, views_per_scene=1, cache_dir=tmp_path, render_scale=2
    )
    large = renderer(0, 1, size=(24, 72))
    element = scaled[0]
    assert element["image"].shape == (12, 36, 3)
    area = cv2.resize(large["images"][0], (36, 12), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(element["image"], area)
    np.testing.assert_allclose(element["K"], resize_K(large["K"], (24, 72), (12, 36)), rtol=1e-6)
    assert scaled.pool_dir() != plain.pool_dir()
    assert "render_scale" not in plain.pool_config()  # the pools rendered before keep their key
    with pytest.raises(ValueError, match="render_scale must be an integer >= 1, got 0"):
        StreetsSource("test", size=(12, 36), render_scale=0)


def test_unreadable_cached_view_is_rendered_again(renderer, tmp_path):
    source = StreetsSource("test", size=(12, 36), n_scenes=1, views_per_scene=1, cache_dir=tmp_path)
    expected = source[0]["image"]
    (source.pool_dir() / "s0000000_v0000.png").write_bytes(b"broken")
    renderer.calls.clear()
    with pytest.warns(UserWarning, match="re-rendering"):
        np.testing.assert_array_equal(source[0]["image"], expected)
    assert renderer.calls == [(0, 0)]


def test_make_source_specs(renderer, tmp_path):
    streets = make_source("streets", split="val", size=(12, 36))
    assert isinstance(streets, StreetsSource) and streets.cache_dir is None
    cached = make_source(f"streets:{tmp_path}", split="val", size=(12, 36), n_scenes=2)
    assert cached.cache_dir == tmp_path and len(cached) == 2 * cached.views_per_scene
    write_png(tmp_path / "images" / "a.png", np.zeros((20, 60, 3), np.uint8))
    (tmp_path / "images" / "calibration.json").write_text(
        json.dumps({"version": 1, "aggregate": {"f": 0.5, "cx": 0.5, "cy": 0.5}})
    )
    folder = make_source(f"folder:{tmp_path / 'images'}", split="test", size=(10, 30))
    assert isinstance(folder, FolderSource) and folder[0]["image"].shape == (10, 30, 3)
    with pytest.raises(ValueError, match="no drive found"):
        make_source(f"kitti:{tmp_path}", split="val")
    with pytest.raises(ValueError, match="needs a folder"):
        make_source("kitti")
    with pytest.raises(ValueError, match="data source spec"):
        make_source("imagenet:/data")
    assert KittiSource  # the kitti source is what kitti: builds (tests/test_kitti.py)


@pytest.mark.skipif(
    not hasattr(jaxcal.scenes, "render_views"), reason="jaxcal.scenes.render_views not available"
)
def test_real_renderer_at_a_tiny_size(tmp_path):
    size = (24, 72)
    source = StreetsSource("val", size=size, n_scenes=2, views_per_scene=1, cache_dir=tmp_path)
    element = source[1]
    assert element["image"].shape == (*size, 3) and element["image"].dtype == np.uint8
    assert element["image"].std() > 0  # a scene, not a blank frame
    np.testing.assert_allclose(element["K"], jaxcal.scenes.kitti_K(size), rtol=1e-5)
    assert element["pose"].shape == (4, 4)
    reread = StreetsSource("val", size=size, n_scenes=2, views_per_scene=1, cache_dir=tmp_path)[1]
    np.testing.assert_array_equal(reread["image"], element["image"])


def test_pool_cli_renders_the_pool_that_training_reads(renderer, tmp_path):
    # python -m jaxcal.data.streets with --focal and --render-scale fills the very pool that
    # python -m jaxcal.train --source-focal --source-render-scale then reads without rendering.
    from jaxcal.data import streets
    from jaxcal.training import train

    cli = ["--cache", str(tmp_path), "--split", "test", "--size", "12", "36", "--scenes", "2"]
    assert streets.main([*cli, "--views", "1", "--focal", "0.35", "--render-scale", "2"]) == 0
    assert sorted(renderer.calls) == [(0, 0), (1, 0)]
    config = train.PRESETS["smoke"]
    config = dataclasses.replace(
        config, data=f"streets:{tmp_path}", source_hw=(12, 36), source_focal=0.35,
        source_render_scale=2,
    )  # fmt: skip
    source = train.make_data_source(config, "test")
    renderer.calls.clear()
    assert source[0]["image"].shape == (12, 36, 3) and renderer.calls == []
    assert len(list(source.pool_dir().glob("*.png"))) == 2
    with pytest.raises(SystemExit):
        streets.main([*cli, "--render-scale", "0"])
