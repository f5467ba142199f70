"""The test sets: synthetic images from the test split's street scenes, and KITTI's test drive.

Synthetic: calibrated views of the ``test`` split's scene seeds (:data:`jaxcal.data.streets.
SPLIT_SEEDS`, disjoint from training and validation) are warped by :func:`jaxcal.synthesize` to
random cameras in the paper's ranges, exactly as training images are made; the labels are the
cameras, in the normalized convention of the synthesized image. Images are quantized to uint8,
as any photograph is.

Photos: every image of a calibrated folder (jaxcal.data.folder's format: a calibration file, per
image or shared, with ``lam``), brought to the first image's size; the labels are each image's
own calibration (``python -m experiments.calibration.middlebury`` writes such a folder of real
photographs).

KITTI: every ``every``-th frame of ``2011_10_03_drive_0027`` (camera 2, unrectified "extract"
layout, 1392x512); one ground truth for all frames, the division model fitted to the drive's
OpenCV calibration (:func:`jaxcal.data.kitti.load_drive`, :meth:`jaxcal.Camera.from_opencv`).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np

from jaxcal.geometry.camera import PARAMETER_NAMES, Camera


@dataclasses.dataclass(frozen=True)
class TestSet:
    """``images`` (``(N, H, W, 3)`` uint8 of one size, or :class:`ImageFiles` read on demand),
    ``labels (N, 4)`` float64 ``(f, cx, cy, lam)`` normalized for those images, and a JSON-able
    description."""

    name: str
    images: np.ndarray
    labels: np.ndarray
    info: dict


class ImageFiles:
    """Image files indexed like an array of images (an index or a slice reads them)."""

    def __init__(self, paths):
        self.paths = [Path(p) for p in paths]

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index):
        from jaxcal.data.images import read_image

        if isinstance(index, slice):
            return np.stack([read_image(p) for p in self.paths[index]])
        return read_image(self.paths[index])


def _labels(camera: Camera) -> np.ndarray:
    return np.stack([np.asarray(getattr(camera, n), np.float64) for n in PARAMETER_NAMES], -1)


def synthetic_test_set(
    *,
    n_scenes: int,
    views_per_scene: int,
    variants: int,
    out_hw: tuple[int, int],
    source_hw: tuple[int, int],
    source_focal: float | None = None,
    source_render_scale: int = 1,
    focal_range: tuple[float, float] | None = None,
    seed: int = 0,
    cache_dir: str | None = None,
    source=None,
    batch_sources: int = 4,
    supersample: int = 1,
    split: str = "test",
    viewpoint: str = "drive",
) -> TestSet:
    """``n_scenes x views_per_scene`` test-split views, ``variants`` random cameras each
    (``split="train"``: the first training scenes instead, to measure how much of the error is
    scenes the network never saw).

    ``source_focal`` renders the street views with that normalized focal length (a wider lens
    than the default KITTI-like one, as the ``cpu`` training preset does); ``source_render_scale``
    renders them that much larger and area-averages down (as ``--source-render-scale`` does for
    training: the same views, cameras and labels, with many rays a pixel). ``source`` (a data
    source of ``{"image", "K"}`` records) replaces the streets source; the cameras come from
    ``jax.random.key(seed)``, one fold per batch of sources, ``f`` from ``focal_range`` (the
    paper's by default) and the rest from the paper's ranges; ``supersample`` goes to
    :func:`jaxcal.synthesize`; ``viewpoint`` "handheld" renders the views as a person with a
    camera takes them (``jaxcal.scenes.VIEWPOINTS``) instead of a dash camera."""
    import jax

    from jaxcal.synthesis.synth import SynthesisRanges, synthesize

    ranges = SynthesisRanges() if focal_range is None else SynthesisRanges(f=tuple(focal_range))

    if source is None:
        from jaxcal.data import make_source
        from jaxcal.synthesis.synth import centred_intrinsics

        spec = "streets" if cache_dir is None else f"streets:{cache_dir}"
        options = {} if source_focal is None else {"K": centred_intrinsics(source_hw, source_focal)}
        from jaxcal.data.streets import viewpoint_render_options

        options["render_options"] = viewpoint_render_options(viewpoint)
        source = make_source(
            spec,
            split=split,
            size=source_hw,
            n_scenes=n_scenes,
            views_per_scene=views_per_scene,
            render_scale=source_render_scale,  # the pool key leaves out 1: old pools keep theirs
            **options,
        )
    warp = jax.jit(
        functools.partial(
            synthesize,
            out_hw=tuple(out_hw),
            ranges=ranges,
            variants=variants,
            supersample=supersample,
        )
    )
    key = jax.random.key(seed)
    images, labels = [], []
    for start in range(0, len(source), batch_sources):
        records = [source[i] for i in range(start, min(start + batch_sources, len(source)))]
        # A short last batch is padded with repeats (one compiled shape) and trimmed after.
        count = len(records)
        records += [records[-1]] * (batch_sources - count)
        sources = np.stack([r["image"] for r in records])
        K = np.stack([np.asarray(r["K"], np.float32) for r in records])
        warped, cameras = warp(jax.random.fold_in(key, start), sources, K)
        keep = count * variants
        quantized = np.clip(np.round(np.asarray(warped[:keep]) * 255.0), 0, 255)
        images.append(quantized.astype(np.uint8))
        labels.append(_labels(cameras)[:keep])
    info = {
        "kind": "synthetic",
        "split": split,
        "sources": len(source),
        "source": repr(source),
        "variants": variants,
        "out_hw": list(out_hw),
        "source_focal": source_focal,
        "source_render_scale": source_render_scale,
        "viewpoint": viewpoint,
        "focal_range": None if focal_range is None else list(focal_range),
        "seed": seed,
        "supersample": supersample,
    }
    return TestSet("synthetic", np.concatenate(images), np.concatenate(labels), info)


def kitti_test_set(root, *, every: int = 10, max_frames: int | None = None) -> TestSet:
    """Every ``every``-th frame of KITTI's test drive (at most ``max_frames``)."""
    from jaxcal.data import kitti

    if every < 1:
        raise ValueError(f"every must be positive, got {every}")
    (drive_name,) = kitti.TEST_DRIVES
    drive_dir = kitti.find_drive(Path(root).expanduser(), drive_name, "extract")
    if drive_dir is None:
        raise ValueError(f"{root}: no {drive_name}_extract drive under it (KITTI Raw, unsynced)")
    drive = kitti.load_drive(drive_dir, camera=2)
    names = drive.frames[::every][:max_frames]
    images = ImageFiles(drive.path / "image_02" / "data" / n for n in names)
    hw = images[0].shape[:2]
    # The calibration is for the drive's image size; frames stored at another size follow it.
    truth = Camera.from_K(drive.K, drive.image_hw, drive.lam).resize(drive.image_hw, hw)
    labels = np.repeat(_labels(truth)[None], len(names), axis=0)
    info = {
        "kind": "kitti",
        "drive": drive_name,
        "frames": len(names),
        "every": every,
        "hw": list(hw),
        "ground_truth": dict(zip(PARAMETER_NAMES, labels[0].tolist(), strict=True)),
    }
    return TestSet(f"KITTI {drive_name}", images, labels, info)


def photos_test_set(root) -> TestSet:
    """Every image of the calibrated folder ``root`` at its first image's size (any other is
    centre-cropped to that aspect and resized, its calibration following)."""
    from jaxcal.data.folder import FolderSource, list_images
    from jaxcal.data.images import read_image

    root = Path(root).expanduser()
    first = list_images(root, False)[:1] if root.is_dir() else []
    if not first:
        raise ValueError(f"{root}: no calibrated images (a folder with images and calibration)")
    hw = read_image(first[0]).shape[:2]
    source = FolderSource(root, split="all", size=hw)
    records = [source[i] for i in range(len(source))]
    labels = np.stack(
        [_labels(Camera.from_K(r["K"], hw, float(r.get("lam", 0.0)))) for r in records]
    )
    info = {
        "kind": "photos",
        "folder": root.name,
        "files": [Path(p).name for p in source.paths],
        "hw": list(hw),
    }
    return TestSet(f"photos {root.name}", np.stack([r["image"] for r in records]), labels, info)
