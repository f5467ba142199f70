"""The predictor's programs kept between processes, beside XLA's compilation cache.

jax's persistent compilation cache keeps XLA's compiled code, but every process still builds the
network, traces it and lowers it before the cache is consulted: most of a cold ``python -m
jaxcal.calibrate``. This cache keeps the lowered program itself (``jax.export``: a StableHLO
module, serialized as a flatbuffer, never a pickle) and the array layout a network's config
implies, in ``jaxcal-programs/`` under the compilation cache's folder, so that only reading the
model file, deserializing and XLA's cached compilation remain.

An entry is keyed by everything that determines it: what the caller describes (the network's
config and array layout, the input's shape and dtype, the predictor's options), the source of
the ``jaxcal`` package, the versions of jax, jaxlib, flax and numpy, and the backend. The weights
are arguments of a program, not part of it. An entry that cannot be read is ignored and written
again. With the compilation cache off (no ``jax_compilation_cache_dir``) nothing is kept.
"""

from __future__ import annotations

import functools
import hashlib
import json
import pathlib
from importlib import metadata

SUBDIR = "jaxcal-programs"
_PACKAGE = pathlib.Path(__file__).resolve().parents[1]


def cache_dir() -> pathlib.Path | None:
    """``jaxcal-programs/`` under jax's compilation cache folder; ``None`` when it is off."""
    import jax

    directory = jax.config.jax_compilation_cache_dir
    return pathlib.Path(directory) / SUBDIR if directory else None


@functools.cache
def source_fingerprint() -> str:
    """sha256 of the ``jaxcal`` package's Python sources (paths and contents): any change to
    the code a program was traced from makes its entries stale."""
    digest = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        digest.update(path.relative_to(_PACKAGE).as_posix().encode() + b"\0")
        digest.update(path.read_bytes())
    return digest.hexdigest()


@functools.cache
def environment() -> dict:
    """What besides a program's description determines it: jaxcal's source, the versions of
    what traces it, the backend and device."""
    import jax
    import jaxlib

    return {
        "jaxcal": source_fingerprint(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        # What the programs are traced with; read from the installed metadata, not imported.
        "flax": metadata.version("flax"),
        "numpy": metadata.version("numpy"),
        "backend": jax.default_backend(),
        "device": jax.devices()[0].device_kind,
    }


def entry_key(description: dict) -> str:
    """The cache key of ``description`` (JSON-able) with the :func:`environment`."""
    full = {"description": description, **environment()}
    text = json.dumps(full, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:40]


def _path(key: str, suffix: str) -> pathlib.Path | None:
    directory = cache_dir()
    return None if directory is None else directory / f"{key}{suffix}"


def _read(path: pathlib.Path | None) -> bytes | None:
    if path is None:
        return None
    try:
        return path.read_bytes()
    except OSError:
        return None


def _write(path: pathlib.Path | None, data: bytes) -> None:
    if path is None:
        return
    from jaxcal.validation import write_bytes_atomic

    try:
        write_bytes_atomic(path, data)
    except (OSError, ValueError):
        pass  # a read-only or full cache costs the next process a trace, nothing else


def load_program(key: str):
    """The ``jax.export.Exported`` stored under ``key``, or ``None``."""
    import jax.export

    data = _read(_path(key, ".program"))
    if data is None:
        return None
    try:
        return jax.export.deserialize(bytearray(data))
    except Exception:  # a truncated or foreign entry: trace again and overwrite it
        return None


def store_program(key: str, exported) -> None:
    """Keep ``exported`` (a ``jax.export.Exported``) under ``key``."""
    if cache_dir() is not None:
        _write(_path(key, ".program"), bytes(exported.serialize()))


def load_json(key: str):
    """The JSON value stored under ``key``, or ``None``."""
    data = _read(_path(key, ".json"))
    if data is None:
        return None
    try:
        return json.loads(data)
    except ValueError:
        return None


def store_json(key: str, value) -> None:
    """Keep the JSON-able ``value`` under ``key``."""
    _write(_path(key, ".json"), json.dumps(value, sort_keys=True).encode())
