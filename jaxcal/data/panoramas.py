"""Equirectangular panoramas as a source of exact camera views.

A panorama holds every ray from one point, so any camera that turns about that point sees a view
of it with exact labels: the orientation, the focal length, the principal point and the
distortion are whatever the warp says. :func:`panorama_view` samples the sphere straight into
the (distorted) output camera in one pull warp: output pixel -> distorted normalized ``s_d`` ->
ray ``(s_d, 1 + lam |s_d|^2)`` (the division model's ray, DESIGN.md; its direction is defined
for every pixel, also past 90 degrees) -> world ray through ``rotation`` -> longitude and
latitude -> panorama pixel -> bilinear sample, wrapping across the 180-degree meridian.

Conventions:

- camera frame as everywhere in jaxcal: ``x`` right, ``y`` down, ``z`` forward;
- ``rotation`` is camera-to-world; the world frame at ``yaw = pitch = roll = 0`` is the camera's
  own: :func:`rotation_matrix` turns it by ``yaw`` about the vertical (positive turns right),
  ``pitch`` about the camera's ``x`` (positive looks up) and ``roll`` about its ``z``;
- a panorama ``(H, W)`` maps longitude ``lon = atan2(x, z)`` in ``[-pi, pi)`` to columns and
  latitude ``lat = asin(-y / |r|)`` (up positive) to rows, with pixel centres at integers: column
  ``(lon / (2 pi) + 1/2) W - 1/2``, row ``(1/2 - lat / pi) H - 1/2``; its centre column looks
  along ``z``.

:class:`PanoramaSource` is a data source of the loader (``jaxcal.data``): record ``k`` is one
pinhole view of one panorama at a fixed, seeded orientation (any heading, pitch and roll within
stated ranges), rendered at the source size with a centred principal point and ``f_px / W`` =
``focal``; ``synthesize`` then distorts it on device as it distorts the rendered streets.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np

from jaxcal.validation import unit_to_uint8

PANORAMA_SUFFIXES = (".png", ".jpg", ".jpeg")
# Every panorama is resampled once to this size before views are cut from it: one compiled warp
# for all, and about 1.5 panorama pixels per view pixel at the sources' 110-degree views.
WORKING_HW = (1024, 2048)


def rotation_matrix(yaw, pitch, roll):
    """Camera-to-world rotations ``(..., 3, 3)`` from angles in radians (module docstring):
    ``R = R_yaw @ R_pitch @ R_roll``, each about the axis it names, in the camera frame."""
    import jax.numpy as jnp

    yaw, pitch, roll = (jnp.asarray(a, jnp.float32) for a in (yaw, pitch, roll))
    zero, one = jnp.zeros_like(yaw), jnp.ones_like(yaw)

    def stack(rows):
        return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)

    cy_, sy_ = jnp.cos(yaw), jnp.sin(yaw)
    cp, sp = jnp.cos(pitch), jnp.sin(pitch)
    cr, sr = jnp.cos(roll), jnp.sin(roll)
    # Yaw about y (down): +yaw turns z towards +x (right). Pitch about x: +pitch turns z towards
    # -y (up). Roll about z: +roll turns x towards +y.
    r_yaw = stack([[cy_, zero, sy_], [zero, one, zero], [-sy_, zero, cy_]])
    r_pitch = stack([[one, zero, zero], [zero, cp, -sp], [zero, sp, cp]])
    r_roll = stack([[cr, -sr, zero], [sr, cr, zero], [zero, zero, one]])
    return r_yaw @ r_pitch @ r_roll


def camera_rays(camera, out_hw):
    """Rays ``(*S, h, w, 3)`` (not normalized) of every output pixel of ``camera`` (fields of
    batch shape ``S``) at ``out_hw``: ``(s_x, s_y, 1 + lam |s|^2)`` with ``s`` the pixel's
    distorted normalized coordinates."""
    import jax.numpy as jnp

    height, width = out_hw
    f_px, cx_px, cy_px = (
        jnp.asarray(v, jnp.float32)[..., None, None] for v in camera.pixel_params(out_hw)
    )
    lam = jnp.asarray(camera.lam, jnp.float32)[..., None, None]
    s_x = (jnp.arange(width, dtype=jnp.float32)[None, :] - cx_px) / f_px
    s_y = (jnp.arange(height, dtype=jnp.float32)[:, None] - cy_px) / f_px
    s_x, s_y = jnp.broadcast_arrays(s_x, s_y)
    return jnp.stack([s_x, s_y, 1.0 + lam * (s_x * s_x + s_y * s_y)], axis=-1)


def equirectangular_pixels(rays, panorama_hw):
    """World rays ``(..., 3)`` -> panorama pixel coordinates ``(x, y)``, each ``(...)``."""
    import jax.numpy as jnp

    height, width = panorama_hw
    lon = jnp.arctan2(rays[..., 0], rays[..., 2])
    lat = jnp.arctan2(-rays[..., 1], jnp.hypot(rays[..., 0], rays[..., 2]))
    x = (lon / (2.0 * math.pi) + 0.5) * width - 0.5
    y = (0.5 - lat / math.pi) * height - 0.5
    return x, y


def sample_wrapped(panorama, x, y):
    """Bilinear samples ``(..., C)`` float32 of ``panorama (H, W, C)`` (``uint8`` read as
    ``value / 255``) at ``x``, ``y``: columns wrap around (the sphere is closed across the
    180-degree meridian), rows clamp to the poles' rows."""
    import jax.numpy as jnp

    height, width, channels = panorama.shape
    y = jnp.clip(y, 0.0, height - 1.0)
    x0, y0 = jnp.floor(x), jnp.minimum(jnp.floor(y), height - 2.0)
    wx, wy = (x - x0)[..., None], (y - y0)[..., None]
    columns = (x0.astype(jnp.int32) % width, (x0.astype(jnp.int32) + 1) % width)
    row = y0.astype(jnp.int32)
    pixels = panorama.reshape(-1, channels)

    def read(r, c):
        return pixels.at[r * width + c].get(mode="promise_in_bounds").astype(jnp.float32)

    top = read(row, columns[0]) * (1.0 - wx) + read(row, columns[1]) * wx
    bottom = read(row + 1, columns[0]) * (1.0 - wx) + read(row + 1, columns[1]) * wx
    values = top * (1.0 - wy) + bottom * wy
    return values / 255.0 if panorama.dtype == jnp.uint8 else values


def panorama_view(panorama, rotation, camera, out_hw, *, supersample: int = 1):
    """The view ``(h, w, C)`` float32 of ``panorama (H, W, C)`` by ``camera`` (a
    :class:`jaxcal.Camera` of scalars, normalized for ``out_hw``) turned by ``rotation (3, 3)``
    (camera-to-world): one pull warp from the sphere into the distorted camera, every pixel
    valid. ``supersample`` warps at that multiple of ``out_hw`` and area-averages down (for
    panoramas finer than the view). Pure ``jnp``: ``jit`` (``out_hw`` and ``supersample``
    static), ``vmap`` over panoramas, rotations and cameras, and ``grad`` work."""
    import jax.numpy as jnp

    from jaxcal.synthesis.synth import box_downsample

    height, width = out_hw
    fine_hw = (height * supersample, width * supersample)
    rays = camera_rays(_camera_at(camera, out_hw, supersample), fine_hw)
    world = jnp.einsum("ij,hwj->hwi", jnp.asarray(rotation, jnp.float32), rays)
    x, y = equirectangular_pixels(world, panorama.shape[:2])
    view = sample_wrapped(jnp.asarray(panorama), x, y)
    return box_downsample(view[None], supersample)[0]


def _camera_at(camera, out_hw, factor: int):
    """``camera`` (normalized for ``out_hw``) for the grid ``factor`` times finer, whose pixel
    block ``(i, j)`` covers pixel ``(i, j)`` of ``out_hw``: centres move by ``(factor - 1) / 2``
    fine pixels."""
    if factor == 1:
        return camera
    from jaxcal.geometry.camera import Camera

    height, width = out_hw
    shift = (factor - 1) / 2.0
    cx = (camera.cx * width * factor + shift) / (width * factor)
    cy = (camera.cy * height * factor + shift) / (height * factor)
    return Camera(camera.f, cx, cy, camera.lam)


# ---- the data source ---------------------------------------------------------------------


def scenes_of_pool(pool_json: Path) -> dict[str, str] | None:
    """File name -> scene of the panoramas a pool's ``pool.json`` lists (the format
    ``experiments.panoramas.build`` writes: ``{"entries": [{"kind", "scene", "output"}]}``), or
    ``None`` without one."""
    import json

    if not pool_json.is_file():
        return None
    entries = json.loads(pool_json.read_text()).get("entries", [])
    return {Path(e["output"]).name: e["scene"] for e in entries if e.get("kind") == "panorama"}


def list_panoramas(folder: Path) -> list[Path]:
    """The panorama files directly in ``folder``, sorted by name."""
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in PANORAMA_SUFFIXES)


def read_panorama(path: Path, hw=WORKING_HW) -> np.ndarray:
    """``path`` decoded to RGB ``uint8`` and resampled to ``hw`` (area when shrinking, cubic
    when enlarging); a panorama must be 2:1 within 1 %."""
    import cv2

    from jaxcal.data.images import read_image

    image = read_image(path)
    height, width = image.shape[:2]
    if abs(width / height - 2.0) > 0.02:
        raise ValueError(f"{path}: a panorama must be 2:1 (equirectangular), got {width}x{height}")
    shrink = width >= hw[1]
    return cv2.resize(
        image, (hw[1], hw[0]), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC
    )


@functools.cache
def _jitted_view(out_hw: tuple[int, int], supersample: int):
    import jax

    return jax.jit(functools.partial(panorama_view, out_hw=out_hw, supersample=supersample))


class PanoramaSource:
    """Views of the panoramas of ``root/<split>/`` (``.png``/``.jpg``, 2:1) as calibrated
    pinhole sources: ``{"image": uint8 (h, w, 3), "K": float32 (3, 3), "panorama": index}``.

    Each panorama gives ``views_per_panorama`` consecutive records, or, with ``scene_of`` (file
    name -> scene), each *scene* does, shared among its panoramas (at least one each): a place
    photographed from many viewpoints weighs as one place. Every record has the seeded
    orientation :meth:`orientation` gives: heading uniform over the circle, pitch and roll
    uniform in ``pitch_deg`` and ``roll_deg``. The view's ``K`` has ``f_px = focal * w`` and the
    principal point at the image centre; it carries no distortion (``synthesize`` adds it)."""

    def __init__(
        self,
        root,
        split: str = "train",
        size=(400, 1040),
        *,
        focal: float = 0.35,
        views_per_panorama: int = 32,
        pitch_deg=(-25.0, 25.0),
        roll_deg=(-10.0, 10.0),
        seed: int = 0,
        supersample: int = 1,
        scene_of: dict[str, str] | None = None,
    ):
        from jaxcal.synthesis.synth import centred_intrinsics
        from jaxcal.validation import check_size

        self.folder = Path(root).expanduser() / split
        if not self.folder.is_dir():
            raise ValueError(f"panorama source: no folder {self.folder}")
        self.paths = list_panoramas(self.folder)
        if not self.paths:
            raise ValueError(f"panorama source: no .png or .jpg panorama in {self.folder}")
        if views_per_panorama < 1:
            raise ValueError(f"views_per_panorama must be >= 1, got {views_per_panorama}")
        if not focal > 0:
            raise ValueError(f"panorama source: focal must be positive, got {focal}")
        self.size = check_size(size)
        self.views = int(views_per_panorama)
        scenes = [(scene_of or {}).get(p.name, p.name) for p in self.paths]
        counts = {scene: scenes.count(scene) for scene in scenes}
        per_panorama = [max(1, round(self.views / counts[scene])) for scene in scenes]
        self.starts = np.concatenate([[0], np.cumsum(per_panorama)])
        self.scenes = len(counts)
        self.pitch_deg, self.roll_deg = tuple(pitch_deg), tuple(roll_deg)
        self.seed, self.supersample = int(seed), int(supersample)
        self.K = centred_intrinsics(self.size, focal)
        self._decoded: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return int(self.starts[-1])

    def orientation(self, key: int) -> tuple[float, float, float]:
        """``(yaw, pitch, roll)`` in radians of record ``key``, from ``(seed, key)`` alone."""
        rng = np.random.default_rng((self.seed, key))
        yaw = rng.uniform(-math.pi, math.pi)
        pitch, roll = (math.radians(rng.uniform(*r)) for r in (self.pitch_deg, self.roll_deg))
        return yaw, pitch, roll

    def _panorama(self, index: int) -> np.ndarray:
        # Each panorama is decoded once (shuffled records visit them in any order); at the
        # working size the whole pool stays in memory (6 MB a panorama).
        if index not in self._decoded:
            self._decoded[index] = read_panorama(self.paths[index])
        return self._decoded[index]

    def __getitem__(self, key: int) -> dict:
        from jaxcal.geometry.camera import Camera

        key = int(key)
        if not 0 <= key < len(self):
            raise IndexError(f"record {key} out of range for {self!r}")
        index = int(np.searchsorted(self.starts, key, side="right")) - 1
        height, width = self.size
        camera = Camera(float(self.K[0, 0] / width), 0.5 - 0.5 / width, 0.5 - 0.5 / height, 0.0)
        rotation = rotation_matrix(*self.orientation(key))
        view = _jitted_view(self.size, self.supersample)(self._panorama(index), rotation, camera)
        image = unit_to_uint8(view)
        return {"image": image, "K": self.K.copy(), "panorama": np.int32(index)}

    def __repr__(self) -> str:
        return (
            f"PanoramaSource({str(self.folder)!r}, {len(self.paths)} panoramas of "
            f"{self.scenes} scenes, {len(self)} views, size={self.size}, "
            f"pitch={self.pitch_deg}, roll={self.roll_deg}, seed={self.seed})"
        )
