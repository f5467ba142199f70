"""Calibrated source images for training and evaluation, and the loader that reads them.

Every source is a grain-style random-access data source (``__len__``, ``__getitem__``,
``__repr__``) whose elements are dicts of numpy arrays: ``"image"`` ``uint8 (h, w, 3)`` at
the source size ``size = (h, w)``, ``"K"`` ``float32 (3, 3)`` for that image, and where known
``"pose"`` ``float64 (4, 4)`` (camera-to-world) and ``"lam"`` (division-model distortion of an
unrectified image). Images of other sizes are centre-cropped to ``size``'s aspect and resized,
``K`` following exactly (:mod:`jaxcal.data.images`).

- :mod:`jaxcal.data.streets` — the procedural street scenes, rendered on demand, optionally
  cached on disk as a pool;
- :mod:`jaxcal.data.kitti` — KITTI Raw (rectified and unrectified layouts, the paper's splits,
  OXTS poses);
- :mod:`jaxcal.data.folder` — a folder of the user's own calibrated images;
- :mod:`jaxcal.data.panoramas` — views of equirectangular panoramas at seeded orientations;
- :mod:`jaxcal.data.loader` — sampler, operations and the multi-process ``DataLoader``.
"""

from __future__ import annotations

import os

SOURCE_KINDS = ("streets", "kitti", "folder")


def make_source(spec: str, *, split: str = "train", size=(375, 1242), **options):
    """The data source named by ``spec``, for ``split`` at ``size = (h, w)``.

    ``spec`` is ``"streets"`` (rendered on demand), ``"streets:DIR"`` (rendered views cached
    in ``DIR``), ``"kitti:DIR"`` (KITTI Raw under ``DIR``) or ``"folder:DIR"`` (images and a
    calibration file in ``DIR``). ``options`` go to the source's constructor."""
    kind, _, where = str(spec).partition(":")
    if kind not in SOURCE_KINDS:
        raise ValueError(
            f"data source spec must be 'streets', 'streets:DIR', 'kitti:DIR' or 'folder:DIR', "
            f"got {spec!r}"
        )
    if kind == "streets":
        from jaxcal.data.streets import StreetsSource

        if where:
            options.setdefault("cache_dir", os.path.expanduser(where))
        return StreetsSource(split, size=size, **options)
    if not where:
        raise ValueError(f"data source {kind!r} needs a folder: '{kind}:DIR', got {spec!r}")
    root = os.path.expanduser(where)
    if kind == "kitti":
        from jaxcal.data.kitti import KittiSource

        return KittiSource(root, split=split, size=size, **options)
    from jaxcal.data.folder import FolderSource

    return FolderSource(root, split=split, size=size, **options)
