"""From frames to calibrations: the network (optionally fused with each image's straight lines)
or the hand-crafted plumb lines, per image, in batches; and a sequence's plumb lines pooled.

:func:`calibrate_images` is the library's entry point (``python -m jaxcal.calibrate`` runs the
same record generators, :func:`network_records` and :func:`lines_records`, over its inputs).
Records are the calibration document's JSON records (:mod:`jaxcal.calibration.export`);
:class:`jaxcal.calibration.result.Calibration` is their typed form.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np

from jaxcal.geometry import PARAMETER_NAMES

METHODS = ("network", "fused", "lines", "lines+ovp")
NETWORK_METHODS = ("network", "fused")


class InputError(ValueError):
    """An input that cannot be read or calibrated (skippable with ``--skip-errors``)."""


@dataclasses.dataclass(frozen=True)
class Frame:
    name: str  # the image's path, or "VIDEO#frame=N"
    image: np.ndarray  # (H, W, 3) uint8 RGB


def fused_record(
    image: np.ndarray,
    record: dict,
    *,
    lam_scale: float | None = None,
    lam_shape: float = 1.0,
    spreads: dict | None = None,
) -> dict:
    """A network ``record`` of ``image`` with the image's straight lines fused in
    (:func:`jaxcal.calibration.fusion.fuse_with_lines`: ``lam`` always, ``f`` where the vanishing
    points are trusted; ``K`` is rebuilt from the fused camera). ``lam_scale`` and ``lam_shape``:
    the network's error law of ``lam`` for this image (:mod:`jaxcal.calibration.uncertainty`),
    where it has spread heads; ``spreads``: the model file's measured fusion spreads
    (``Predictor.fusion_spreads``), the defaults of :mod:`jaxcal.calibration.fusion` without."""
    from jaxcal.calibration.export import calibration_record
    from jaxcal.calibration.fusion import (
        fuse_with_lines,
        fused_std,
        measured_spreads,
        network_log_spread,
    )

    spreads = spreads or measured_spreads({})
    table = spreads["lines"]
    spread = network_log_spread(record["lam"], lam_scale, default=spreads["network"])
    fusion = fuse_with_lines(
        image,
        *(record[name] for name in ("f", "cx", "cy", "lam")),
        network_spread=spread,
        table=table,
    )
    fused = calibration_record(
        image.shape[:2], f=fusion["f"], cx=record["cx"], cy=record["cy"], lam=fusion["lam"]
    )
    kept = ("network_f", "vanishing_f", "network_lam", "lines_lam", "n_curves", "weight")
    result = {**record, **fused, "fusion": {key: fusion[key] for key in kept}}
    fused = fused_std(record, fusion, spread, lam_shape, table)
    if fused is not None:
        result["std"], result["interval90"] = fused
    return with_warnings(result)


def with_warnings(record: dict, *, fused: bool = True) -> dict:
    """``record`` with ``warnings`` where it has any: a fused record's
    (:func:`jaxcal.calibration.fusion.evidence_warnings`, its spreads' included), a network record's
    spreads' alone (:func:`jaxcal.calibration.fusion.spread_warnings`)."""
    from jaxcal.calibration.fusion import evidence_warnings, spread_warnings

    warnings = evidence_warnings(record) if fused else spread_warnings(record)
    return {**record, "warnings": warnings} if warnings else record


def uncertainty_fields(scales: dict, shapes: dict) -> dict:
    """A record's ``std`` and ``interval90`` (half-widths of the central 90 % intervals) from
    each parameter's calibrated scale and shape (:mod:`jaxcal.calibration.uncertainty`)."""
    from jaxcal.calibration.uncertainty import half_width, standard_deviation

    return {
        "std": {n: float(standard_deviation(s, shapes.get(n, 1.0))) for n, s in scales.items()},
        "interval90": {n: float(half_width(s, 0.9, shapes.get(n, 1.0))) for n, s in scales.items()},
    }


def estimate_batch(predictor, images: list[np.ndarray]):
    """``(cameras, spreads)`` of a batch: the predictor's calibrated scales where it has spread
    heads (:meth:`jaxcal.calibration.inference.Predictor.estimate`), else ``None``."""
    batch = np.stack(images)
    if getattr(predictor, "has_spread", False):
        return predictor.estimate(batch)
    return predictor(batch), None


def network_records(
    predictor, frames: Iterator[Frame], *, batch_size: int, on_error, fuse: bool = False
):
    """The JSON record of every frame, predicted in batches of equal-shaped frames (``fuse``:
    with ``lam`` fused with the frame's plumb lines, :func:`fused_record`).

    Full batches have ``batch_size`` frames and the rest go one by one, so each image shape
    compiles the network at most twice."""
    from jaxcal.calibration.export import camera_record
    from jaxcal.calibration.inference import check_image_size

    pending: list[Frame] = []

    def flush(batch: list[Frame]):
        sizes = [batch_size] * (len(batch) // batch_size) + [1] * (len(batch) % batch_size)
        start = 0
        for size in sizes:
            group = batch[start : start + size]
            start += size
            cameras, spreads = estimate_batch(predictor, [frame.image for frame in group])
            fields = [np.asarray(getattr(cameras, n)) for n in PARAMETER_NAMES]
            shapes = getattr(predictor, "spread_shape", {})
            for i, frame in enumerate(group):
                camera = type(cameras)(*(values[i] for values in fields))
                record = {"path": frame.name, **camera_record(frame.image.shape[:2], camera)}
                scales = None
                if spreads is not None:
                    scales = {n: float(np.asarray(getattr(spreads, n))[i]) for n in PARAMETER_NAMES}
                    record.update(uncertainty_fields(scales, shapes))
                if fuse:
                    lam_scale = None if scales is None else scales["lam"]
                    yield fused_record(
                        frame.image,
                        record,
                        lam_scale=lam_scale,
                        lam_shape=shapes.get("lam", 1.0),
                        spreads=getattr(predictor, "fusion_spreads", None),
                    )
                else:
                    yield with_warnings(record, fused=False)

    for frame in frames:
        try:
            check_image_size(frame.image.shape[:2], predictor.net_hw, frame.name)
        except ValueError as error:
            on_error(frame.name, InputError(str(error)))
            continue
        if pending and pending[0].image.shape != frame.image.shape:
            yield from flush(pending)
            pending = []
        pending.append(frame)
        if len(pending) == batch_size:
            yield from flush(pending)
            pending = []
    yield from flush(pending)


def lines_records(frames: Iterator[Frame], *, method: str, focal: float | None, on_error):
    """The JSON record of the plumb-line estimator for every frame; ``f`` is the one ``lam`` is
    in units of (``--focal``, else the vanishing points'), or unknown."""
    from jaxcal.calibration.export import calibration_record
    from jaxcal.calibration.lines import estimate_lambda

    for frame in frames:
        try:
            result = estimate_lambda(frame.image, f=focal, vanishing_points=method == "lines+ovp")
        except ValueError as error:
            on_error(frame.name, InputError(f"{frame.name}: {error}"))
            continue
        extra = {k: result[k] for k in ("k_diag", "n_curves", "residual_px")}
        record = calibration_record(
            frame.image.shape[:2],
            f=result["f_for_lam"],
            cx=result["cx"],
            cy=result["cy"],
            lam=result["lam"],
            **extra,
        )
        yield {"path": frame.name, **record}


def plumb_line_aggregate(aggregate: dict, frames) -> dict:
    """``aggregate`` with ``lam`` and the principal point of one plumb-line fit to ``frames``
    (the images it was aggregated over); ``f`` stays. The fit is kept under ``distortion``."""
    from jaxcal.calibration.export import calibration_record
    from jaxcal.calibration.lines import estimate_lambda_frames

    if aggregate.get("f") is None:
        raise ValueError("the aggregate has no focal length to express the plumb lines' lam in")
    fit = estimate_lambda_frames(frames, f=aggregate["f"])
    hw = (aggregate["height"], aggregate["width"])
    camera = calibration_record(hw, f=aggregate["f"], cx=fit["cx"], cy=fit["cy"], lam=fit["lam"])
    kept = ("method", "k_diag", "n_frames", "frames_with_curves", "n_curves", "residual_px")
    network = {name: aggregate[name] for name in ("cx", "cy", "lam")}
    return {
        **aggregate,
        **camera,
        "distortion": {key: fit[key] for key in kept} | {"network": network},
    }


def _as_frames(images, names) -> list[Frame]:
    """``images`` (paths or ``(H, W, 3)`` RGB arrays, ``uint8`` or float in ``[0, 1]``) as
    frames, each checked before any work (:func:`jaxcal.validation.as_rgb_batch`)."""
    from pathlib import Path

    from jaxcal.data.images import read_image
    from jaxcal.validation import as_rgb_batch, unit_to_uint8

    if isinstance(images, (str, Path, np.ndarray)):
        images = [images] if not isinstance(images, np.ndarray) or images.ndim == 3 else images
    frames = []
    for i, image in enumerate(images):
        if isinstance(image, (str, Path)):
            name, pixels = str(image), read_image(image)
        else:
            name = names[i] if names is not None else f"image {i}"
            pixels = np.asarray(image)
        batch = as_rgb_batch(pixels, name)
        if batch.dtype != np.uint8:  # the records' pipeline reads 8-bit frames, as from files
            batch = unit_to_uint8(batch)
        frames.append(Frame(name, np.ascontiguousarray(batch[0])))
    return frames


def calibrate_images(
    images,
    *,
    method: str = "fused",
    predictor=None,
    checkpoint=None,
    names: list[str] | None = None,
    focal: float | None = None,
    batch_size: int = 8,
) -> list:
    """The :class:`~jaxcal.calibration.result.Calibration` of each image, in order, as
    ``python -m jaxcal.calibrate`` reads them one by one.

    Args:
      images: image paths, or ``(H, W, 3)`` RGB arrays (``uint8`` or float in ``[0, 1]``), or
        one ``(B, H, W, 3)`` array.
      method: ``fused`` (the network with each image's plumb lines and vanishing points),
        ``network``, ``lines`` or ``lines+ovp`` (:data:`METHODS`).
      predictor: a loaded predictor for the network methods (default: the model loaded from
        ``checkpoint``, ``None`` the shipped model).
      names: the images' names for errors and records (with arrays).
      focal: ``lines`` only: the ``f`` its ``lam`` is measured in units of.
      batch_size: images through the network at once.

    Raises:
      ValueError: one line naming the image or value, before any image is calibrated.
    """
    from jaxcal import __version__
    from jaxcal.calibration.result import Calibration

    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    frames = _as_frames(images, names)

    def fail(name, error):
        raise error

    provenance = {"jaxcal": __version__}
    if method in NETWORK_METHODS:
        from jaxcal.calibration.inference import check_image_size, load_predictor

        predictor = predictor if predictor is not None else load_predictor(checkpoint)
        for frame in frames:
            check_image_size(frame.image.shape[:2], predictor.net_hw, frame.name)
        provenance |= {"checkpoint": predictor.checkpoint, "mirror_averaged": predictor.mirror}
        records = network_records(
            predictor, iter(frames), batch_size=batch_size, on_error=fail, fuse=method == "fused"
        )
    else:
        records = lines_records(iter(frames), method=method, focal=focal, on_error=fail)
    return [Calibration.from_record(r, method=method, provenance=provenance) for r in records]
