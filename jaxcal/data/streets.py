"""The procedural street scenes of :mod:`jaxcal.scenes` as a data source, with an on-disk pool.

Record ``k`` of a split with ``n_scenes`` scenes is view ``k // n_scenes`` of scene
``first_seed + k % n_scenes``: consecutive records walk through the scenes first, so any prefix
of the records (a small training run) still spans many scenes. A view is
``jaxcal.scenes.render_views(seed, 1, size=size, K=K, view_seed=view, **render_options)``: a
random viewpoint along the street with its own lighting, deterministic in all of those. With
``render_scale = s`` the view is rendered at ``s`` times the size and area-averaged down.

Scene seeds of the splits are disjoint (:data:`SPLIT_SEEDS`, half-open ranges): test 0-99,
validation 100-999, train 1000 and up. A split asking for more scenes than its range holds is
an error, so the splits can never overlap.

With ``cache_dir``, each rendered view is written once as ``PNG + JSON`` (``K``, ``pose``, seed,
view) under ``cache_dir/<pool key>/<split>/``, where the pool key hashes everything that changes
the pixels (size, ``K``, render options, renderer version): later runs, and the other loader
workers, read the files instead of rendering. Writes are atomic, so concurrent workers never see
half a file; an unreadable cached file is rendered again. :meth:`StreetsSource.render_pool`
renders a whole split ahead of training.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path

import numpy as np

from jaxcal.data.images import (
    fit_to_size,
    read_image,
    resize_K,
    write_bytes_atomic,
    write_png,
)
from jaxcal.geometry.warp import check_positive_int
from jaxcal.validation import check_size

SPLIT_SEEDS = {"test": (0, 100), "val": (100, 1000), "train": (1000, 2**31)}
# Scenes x views per split by default: ~30K training views, as the paper's KITTI training set.
DEFAULT_SCENES = {"train": 1000, "val": 20, "test": 20}
DEFAULT_VIEWS = {"train": 30, "val": 10, "test": 10}


def viewpoint_render_options(viewpoint: str) -> dict:
    """The render options of a pool of ``viewpoint`` views (``jaxcal.scenes.VIEWPOINTS``): none
    for the drive views, the renderer's default, so that their pools keep the keys they had
    before viewpoints existed."""
    return {} if viewpoint == "drive" else {"viewpoint": viewpoint}


def split_seeds(split: str, n_scenes: int) -> range:
    """The scene seeds of ``split``'s first ``n_scenes`` scenes."""
    if split not in SPLIT_SEEDS:
        raise ValueError(f"split must be one of {tuple(SPLIT_SEEDS)}, got {split!r}")
    start, stop = SPLIT_SEEDS[split]
    if not 1 <= n_scenes <= stop - start:
        raise ValueError(
            f"n_scenes must be in [1, {stop - start}] for split {split!r} "
            f"(seeds {start}-{stop - 1}), got {n_scenes}"
        )
    return range(start, start + n_scenes)


class StreetsSource:
    """Rendered street views as ``{"image": uint8 (h, w, 3), "K": float32 (3, 3), "pose":
    float64 (4, 4)}`` (``pose`` camera-to-world, x right, y down, z forward)."""

    def __init__(
        self,
        split: str = "train",
        *,
        size=(375, 1242),
        n_scenes: int | None = None,
        views_per_scene: int | None = None,
        K=None,
        cache_dir: str | os.PathLike | None = None,
        render_options: dict | None = None,
        render_scale: int = 1,
    ):
        self.split = split
        self.n_scenes = int(n_scenes if n_scenes is not None else DEFAULT_SCENES.get(split, 1))
        self.seeds = split_seeds(split, self.n_scenes)
        self.views_per_scene = int(
            views_per_scene if views_per_scene is not None else DEFAULT_VIEWS[split]
        )
        if self.views_per_scene < 1:
            raise ValueError(f"views_per_scene must be positive, got {views_per_scene}")
        self.size = check_size(size)
        self.K = None if K is None else np.asarray(K, np.float64).tolist()
        if self.K is not None and np.shape(self.K) != (3, 3):
            raise ValueError(f"K must be 3x3, got shape {np.shape(self.K)}")
        self.render_options = dict(render_options or {})
        self.render_scale = check_positive_int(render_scale, "render_scale")
        self.cache_dir = None if cache_dir is None else Path(cache_dir)

    def __len__(self) -> int:
        return self.n_scenes * self.views_per_scene

    def scene_and_view(self, key: int) -> tuple[int, int]:
        """The ``(scene seed, view seed)`` of record ``key``."""
        if not 0 <= key < len(self):
            raise IndexError(f"record {key} outside [0, {len(self)})")
        view, scene = divmod(key, self.n_scenes)
        return self.seeds[scene], view

    # ---- rendering and the pool ---------------------------------------------------------

    def pool_config(self) -> dict:
        """Everything that determines the pixels of a view, besides its seeds."""
        from jaxcal import __version__, scenes

        version = getattr(scenes, "RENDERER_VERSION", __version__)
        config = {
            "size": list(self.size),
            "K": self.K,
            "render_options": self.render_options,
            "renderer": str(version),
        }
        if self.render_scale != 1:  # absent at 1: the pools rendered before it keep their keys
            config["render_scale"] = self.render_scale
        return config

    def pool_dir(self) -> Path | None:
        """``cache_dir/<pool key>/<split>`` (``None`` without a cache)."""
        if self.cache_dir is None:
            return None
        config = json.dumps(self.pool_config(), sort_keys=True, default=str)
        key = hashlib.sha256(config.encode()).hexdigest()[:16]
        pool = self.cache_dir / f"streets-{key}"
        if not (pool / "pool.json").exists():
            write_bytes_atomic(pool / "pool.json", (config + "\n").encode())
        return pool / self.split

    def render(self, seed: int, view: int) -> dict:
        """Render view ``view`` of scene ``seed`` (no cache)."""
        from jaxcal import scenes

        # render_scale: render larger and area-average down (fit_to_size), many rays a pixel
        # as a lens and sensor integrate, instead of the renderer's few.
        size = tuple(self.render_scale * v for v in self.size)
        K = None if self.K is None else resize_K(self.K, self.size, size).astype(np.float32)
        out = scenes.render_views(seed, 1, size=size, K=K, view_seed=view, **self.render_options)
        image = np.asarray(out["images"][0], np.uint8)
        K = np.asarray(out["K"], np.float64)
        if image.shape[:2] != self.size:  # rendered larger, or a renderer that rounds the size
            image, K = fit_to_size(image, K, self.size)
        return {
            "image": image,
            "K": np.asarray(K, np.float32),
            "pose": np.asarray(out["poses"][0], np.float64),
        }

    def _cached(self, pool: Path, seed: int, view: int) -> dict | None:
        stem = pool / f"s{seed:07d}_v{view:04d}"
        if not (stem.with_suffix(".png").exists() and stem.with_suffix(".json").exists()):
            return None
        try:
            meta = json.loads(stem.with_suffix(".json").read_text())
            image = read_image(stem.with_suffix(".png"))
            return {
                "image": image,
                "K": np.asarray(meta["K"], np.float32),
                "pose": np.asarray(meta["pose"], np.float64),
            }
        except (ValueError, KeyError) as error:
            warnings.warn(f"re-rendering an unreadable cached view: {error}", stacklevel=3)
            return None

    def _store(self, pool: Path, seed: int, view: int, element: dict) -> None:
        stem = pool / f"s{seed:07d}_v{view:04d}"
        meta = {
            "seed": seed,
            "view_seed": view,
            "size": list(self.size),
            "K": element["K"].astype(np.float64).tolist(),
            "pose": element["pose"].tolist(),
        }
        write_png(stem.with_suffix(".png"), element["image"])
        # The JSON goes last: a view counts as cached only once both files are complete.
        write_bytes_atomic(stem.with_suffix(".json"), json.dumps(meta).encode())

    def __getitem__(self, key: int) -> dict:
        seed, view = self.scene_and_view(int(key))
        pool = self.pool_dir()
        if pool is not None:
            cached = self._cached(pool, seed, view)
            if cached is not None:
                return cached
        element = self.render(seed, view)
        if pool is not None:
            self._store(pool, seed, view, element)
        return element

    def render_pool(self, *, worker_count: int = 0, progress: bool = False) -> int:
        """Render every view of the split into the cache (those not there yet); returns how many
        records the pool holds. ``worker_count`` processes render in parallel."""
        if self.cache_dir is None:
            raise ValueError("render_pool needs a cache_dir to write the pool to")
        from jaxcal.data.loader import DataLoader, IndexSampler

        loader = DataLoader(
            data_source=_Discard(self), sampler=IndexSampler(len(self)), worker_count=worker_count
        )
        iterator = iter(loader)
        if progress:
            from rich.progress import track

            iterator = track(iterator, total=len(self), description=f"streets {self.split}")
        for _ in iterator:
            pass
        return len(self)

    def __repr__(self) -> str:
        return (
            f"StreetsSource(split={self.split!r}, size={self.size}, n_scenes={self.n_scenes}, "
            f"views_per_scene={self.views_per_scene}, K={self.K}, "
            f"render_options={self.render_options}"
            + (f", render_scale={self.render_scale})" if self.render_scale != 1 else ")")
        )


class _Discard:
    """A source that renders (and caches) a record of ``source`` and returns nothing heavy."""

    def __init__(self, source: StreetsSource):
        self.source = source

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, key: int):
        self.source[key]
        return np.int64(key)

    def __repr__(self) -> str:
        return f"_Discard({self.source!r})"


def main(argv=None) -> int:
    """``python -m jaxcal.data.streets --cache DIR``: render a split's pool ahead of training."""
    from jaxcal import allocator

    allocator.tune()  # before the first computation: XLA's buffers (jaxcal.allocator)
    import argparse

    from jaxcal.scenes import VIEWPOINTS  # jax: only here, not in the loader's workers
    from jaxcal.synthesis.synth import centred_intrinsics

    parser = argparse.ArgumentParser(
        prog="python -m jaxcal.data.streets",
        description="Render the street views of a split into an on-disk pool (PNG + JSON).",
    )
    parser.add_argument("--cache", required=True, help="pool folder (as in --data streets:DIR)")
    parser.add_argument("--split", default="train", choices=tuple(SPLIT_SEEDS))
    parser.add_argument("--size", type=int, nargs=2, default=(375, 1242), metavar=("H", "W"))
    parser.add_argument("--scenes", type=int, help="scenes in the split (default per split)")
    parser.add_argument("--views", type=int, help="views per scene (default per split)")
    parser.add_argument(
        "--focal",
        type=float,
        help="f_px / W of a centred camera (as python -m jaxcal.train --source-focal; "
        "default: KITTI's intrinsics scaled to --size)",
    )
    parser.add_argument(
        "--render-scale",
        type=int,
        default=1,
        help="render this much larger, area-average down (as --source-render-scale)",
    )
    parser.add_argument(
        "--viewpoint",
        default="drive",
        choices=VIEWPOINTS,
        help="where the cameras stand and look (jaxcal.scenes.VIEWPOINTS)",
    )
    parser.add_argument("--workers", type=int, default=0, help="rendering processes")
    args = parser.parse_args(argv)
    try:
        source = StreetsSource(
            args.split,
            size=tuple(args.size),
            n_scenes=args.scenes,
            views_per_scene=args.views,
            K=None if args.focal is None else centred_intrinsics(args.size, args.focal),
            cache_dir=args.cache,
            render_scale=args.render_scale,
            render_options=viewpoint_render_options(args.viewpoint),
        )
    except ValueError as error:
        parser.error(str(error))
    count = source.render_pool(worker_count=args.workers, progress=True)
    print(f"{count} views of {source!r} in {source.pool_dir()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
