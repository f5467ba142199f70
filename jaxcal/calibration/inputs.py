"""What ``python -m jaxcal.calibrate`` reads: image files, folders (recursive, sorted), glob
patterns and videos (OpenCV), as :class:`jaxcal.calibration.pipeline.Frame` s in order; every
unreadable, truncated or inconsistent input an :class:`~jaxcal.calibration.pipeline.InputError`
naming the file."""

from __future__ import annotations

import dataclasses
import glob
from pathlib import Path

import numpy as np

from jaxcal.calibration.pipeline import Frame, InputError
from jaxcal.data.formats import IMAGE_SUFFIXES, is_image_file, is_video_file, known

DEFAULT_FPS = 30.0


@dataclasses.dataclass(frozen=True)
class Source:
    path: Path
    kind: str  # "image" | "video"


def _source(path: Path) -> Source:
    return Source(path, "video" if is_video_file(path) else "image")


def expand_inputs(arguments: list[str]) -> list[Source]:
    """Files, folders (recursive, sorted; images only) and glob patterns -> sources in order.

    Raises ``ValueError`` for a path that does not exist, a folder without images or a pattern
    that matches no file."""
    sources = []
    for argument in arguments:
        path = Path(argument)
        if path.is_dir():
            files = sorted(p for p in path.rglob("*") if is_image_file(p))
            if not files:
                raise ValueError(f"{argument}: folder holds no images ({known(IMAGE_SUFFIXES)})")
            sources += [Source(p, "image") for p in files]
        elif path.exists():
            sources.append(_source(path))
        elif glob.has_magic(argument):
            matches = sorted(Path(p) for p in glob.glob(argument, recursive=True))
            files = [p for p in matches if p.is_file()]
            if not files:
                raise ValueError(f"{argument}: no file matches")
            sources += [_source(p) for p in files]
        else:
            raise ValueError(f"{argument}: no such file or folder")
    return sources


def read_image(path: Path) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB (grey expanded, 16-bit reduced to 8 bits); ``InputError`` naming
    the file if it cannot be decoded or is cut short (:func:`jaxcal.data.images.read_image`)."""
    from jaxcal.data.images import read_image as decode

    try:
        return decode(path)
    except ValueError as error:
        raise InputError(str(error)) from None


def open_video(path: Path):
    """An open ``cv2.VideoCapture`` of ``path``; ``InputError`` naming it otherwise."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise InputError(f"{path}: cannot open as a video")
    return capture


def video_frames(path: Path, *, every: int = 1, max_frames: int | None = None):
    """``(index, image RGB)`` of every ``every``-th frame, at most ``max_frames`` of them."""
    import cv2

    capture = open_video(path)
    try:
        index = taken = 0
        while max_frames is None or taken < max_frames:
            if not capture.grab():
                break
            if index % every == 0:
                ok, image = capture.retrieve()
                if not ok or image is None:
                    raise InputError(f"{path}: cannot decode frame {index}")
                taken += 1
                yield index, cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
            index += 1
        reported = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        capture.release()
    if taken == 0:
        raise InputError(f"{path}: video holds no frames (empty, truncated or corrupt)")
    if max_frames is None or taken < max_frames:
        check_video_length(path, index, reported)


# Containers estimate their frame count from the duration; a few frames short is not a cut.
VIDEO_COUNT_SLACK = 0.02


def check_video_length(path: Path, decoded: int, reported: int) -> None:
    """``InputError`` if a video read to its end decoded clearly fewer frames than its container
    says it holds: the file was cut short (OpenCV stops at the cut without an error)."""
    if reported > 0 and decoded < reported * (1.0 - VIDEO_COUNT_SLACK) - 1:
        raise InputError(
            f"{path}: video ends after {decoded} of the {reported} frames its container lists "
            "(truncated or corrupt)"
        )


def video_info(path: Path) -> tuple[int, float]:
    """``(frame count, frames per second)`` as the container reports them (0 if unknown)."""
    import cv2

    capture = open_video(path)
    try:
        return int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), float(capture.get(cv2.CAP_PROP_FPS))
    finally:
        capture.release()


def iter_frames(sources: list[Source], *, every: int, max_frames: int | None, on_error):
    """Every frame of ``sources`` in order. An unreadable source goes to ``on_error(name,
    error)``, which re-raises or records it (then the rest of that source is skipped)."""
    for source in sources:
        try:
            if source.kind == "image":
                yield Frame(str(source.path), read_image(source.path))
                continue
            for index, image in video_frames(source.path, every=every, max_frames=max_frames):
                yield Frame(f"{source.path}#frame={index}", image)
        except InputError as error:
            on_error(str(source.path), error)
