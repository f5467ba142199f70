"""Undistorted frames: the pinhole camera of an undistorted image (the same ``K``, or a new one
between only-valid-pixels and all-source-pixels) and ``calibrate --undistort DIR``'s PNGs with
their ``calibration.json``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcal.calibration.pipeline import Frame
from jaxcal.validation import unit_to_uint8


def record_camera(record: dict):
    """``(Camera, hw)`` that undistorts as ``record`` says: its own camera, or for plumb lines
    without a focal length, one built from ``k_diag`` (the undistorted image needs no ``f``)."""
    from jaxcal.calibration.export import camera_from_record
    from jaxcal.calibration.lines import camera_for_undistortion

    hw = (int(record["height"]), int(record["width"]))
    if record.get("f") is None or record.get("lam") is None:
        if record.get("k_diag") is None:
            raise ValueError(f"{record.get('path', 'aggregate')}: no distortion estimate")
        return camera_for_undistortion(record, hw), hw
    return camera_from_record(record, source=record.get("path", "aggregate"))


def undistorted_camera(camera, hw: tuple[int, int], alpha: float | None):
    """The pinhole camera (``lam = 0``) of the undistorted image, at the same size ``hw``.

    ``alpha=None`` keeps ``K``. Otherwise, as OpenCV's ``getOptimalNewCameraMatrix`` but with
    square pixels: the image border is undistorted, ``alpha = 0`` zooms so that every output
    pixel is valid (the largest axis-aligned rectangle inside the undistorted border), ``alpha =
    1`` so that every source pixel is kept (its bounding box), in between interpolates."""
    from jaxcal.geometry.camera import Camera

    f, cx, cy = (float(v) for v in (camera.f, camera.cx, camera.cy))
    if alpha is None:
        return Camera(f, cx, cy, 0.0)
    sides = _undistorted_border(camera, hw)
    every = np.concatenate(list(sides.values()))
    outer = np.concatenate([every.min(0), every.max(0)])
    inner = np.array(
        [
            sides["left"][:, 0].max(),
            sides["top"][:, 1].max(),
            sides["right"][:, 0].min(),
            sides["bottom"][:, 1].min(),
        ]
    )
    # Pixel edges span W and H pixels: the rectangles are widened by half a pixel each side.
    height, width = hw
    extent = np.array([width, height], np.float64)

    def zoom(rect, pick):
        size = rect[2:] - rect[:2] + 1.0
        return pick(size / extent), 0.5 * (rect[:2] + rect[2:])

    scale_in, centre_in = zoom(inner, np.min)
    scale_out, centre_out = zoom(outer, np.max)
    scale = (1.0 - alpha) * scale_in + alpha * scale_out
    centre = (1.0 - alpha) * centre_in + alpha * centre_out
    f_px, cx_px, cy_px = camera.pixel_params(hw)
    # Output pixel x' looks along the ray of camera pixel c + scale (x' - c').
    new_f_px = float(f_px) / scale
    new_c = (extent - 1.0) / 2.0 - (centre - np.array([float(cx_px), float(cy_px)])) / scale
    return Camera(new_f_px / width, new_c[0] / width, new_c[1] / height, 0.0)


def _undistorted_border(camera, hw, count: int = 64) -> dict[str, np.ndarray]:
    """The image border's pixels, undistorted into the pinhole pixels of ``camera``'s ``K``:
    ``{"top", "bottom", "left", "right"}`` each ``(n, 2)``; points beyond a barrel pole (whose
    rays point behind the camera) are left out."""
    from jaxcal.geometry.distortion import undistort_with_valid

    height, width = hw
    xs = np.linspace(0.0, width - 1.0, count)
    ys = np.linspace(0.0, height - 1.0, count)
    sides = {
        "top": np.stack([xs, np.zeros(count)], 1),
        "bottom": np.stack([xs, np.full(count, height - 1.0)], 1),
        "left": np.stack([np.zeros(count), ys], 1),
        "right": np.stack([np.full(count, width - 1.0), ys], 1),
    }
    result = {}
    for name, pixels in sides.items():
        s_d = camera.pixel_to_normalized(pixels.astype(np.float32), hw)
        s_u, valid = undistort_with_valid(s_d, camera.lam)
        undistorted = np.asarray(camera.normalized_to_pixel(s_u, hw), np.float64)
        result[name] = undistorted[np.asarray(valid)]
        if not len(result[name]):
            raise ValueError(
                f"lam = {float(camera.lam):.3g} puts the whole {name} border "
                "beyond the distortion's pole: no undistorted view to fit"
            )
    return result


def undistort_to(image, camera, new_camera):
    """Undistort ``image`` (``camera``'s view) into the pinhole ``new_camera`` at the same size.

    Pure ``jnp``: output pixel -> ray of ``new_camera`` -> the same ray in ``camera``'s pinhole
    pixels -> distorted pixel (closed form) -> bilinear sample. Returns ``(image float32,
    valid)``."""
    import jax.numpy as jnp

    from jaxcal.geometry.warp import bilinear_sample

    hw = image.shape[:2]
    ys, xs = jnp.meshgrid(jnp.arange(hw[0]), jnp.arange(hw[1]), indexing="ij")
    out_xy = jnp.stack([xs, ys], -1).astype(jnp.float32)
    rays = new_camera.pixel_to_normalized(out_xy, hw)
    pinhole_xy = camera.normalized_to_pixel(rays, hw)
    source_xy, root_valid = camera.distort_pixels(pinhole_xy, hw)
    values, inside = bilinear_sample(image, source_xy)
    valid = root_valid & inside
    return jnp.where(valid[..., None], values, 0.0), valid


def _undistorted_name(frame: Frame, taken: set[str]) -> str:
    source, _, index = frame.name.partition("#frame=")
    stem = Path(source).stem + (f"_{int(index):06d}" if index else "")
    name, n = f"{stem}.png", 1
    while name in taken:
        name, n = f"{stem}_{n}.png", n + 1
    taken.add(name)
    return name


def write_undistorted(frames, cameras_of, directory: Path, *, alpha, checkpoint, progress):
    """Undistort every frame into ``directory`` as PNG; write ``calibration.json`` with the new
    (pinhole) calibration of each. ``cameras_of(frame)`` gives ``(Camera, hw)`` or ``None`` to
    skip the frame."""
    import jax

    from jaxcal.calibration.export import calibration_document, camera_record, write_json
    from jaxcal.data.images import write_png
    from jaxcal.geometry.warp import undistort_image

    directory.mkdir(parents=True, exist_ok=True)
    same_K = jax.jit(undistort_image)
    new_K = jax.jit(undistort_to)
    records, taken = [], set()
    for frame in frames:
        found = cameras_of(frame)
        if found is None:
            continue
        camera, hw = found
        new_camera = undistorted_camera(camera, hw, alpha)
        if alpha is None:
            image, _ = same_K(frame.image, camera)
        else:
            image, _ = new_K(frame.image, camera, new_camera)
        pixels = unit_to_uint8(image)
        name = _undistorted_name(frame, taken)
        write_png(directory / name, pixels)  # atomic: a killed run leaves no half image
        records.append({"path": name, **camera_record(hw, new_camera, source=frame.name)})
        progress()
    document = calibration_document(records, checkpoint=checkpoint, method="undistorted")
    write_json(directory / "calibration.json", document)
    return len(records)
