"""The file suffixes read as images and as videos (OpenCV's decoders), lower case: one list for
``python -m jaxcal.calibrate``, ``jaxcal.calibrate_video`` and the folder data source alike."""

from __future__ import annotations

from pathlib import Path

IMAGE_SUFFIXES = frozenset(
    {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pbm", ".jp2"}
)
VIDEO_SUFFIXES = frozenset(
    {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".ts"}
)


def is_image_file(path: Path) -> bool:
    """A file whose suffix is an image's (any case)."""
    return path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES


def is_video_file(path: Path) -> bool:
    """A path whose suffix is a video's (any case); existence is the caller's check."""
    return path.suffix.lower() in VIDEO_SUFFIXES


def known(suffixes) -> str:
    """``suffixes`` as a message lists them: sorted, space-separated."""
    return " ".join(sorted(suffixes))
