"""Shared test setup: CPU only, float32, deterministic."""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

# One XLA compilation cache for the whole run, shared by the pytest-xdist workers and the
# command-line runs the tests start (they inherit the environment): the same renderer and tiny
# networks are compiled in many modules and processes, and compiling is most of their time. The
# controller (the first process to get here) makes the folder and removes it at exit; a cache
# the user set is left alone.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="jaxcal-tests-xla-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    # jaxcal's own command lines point JAX at this variable's folder (jaxcal.calibration.calibrate).
    os.environ.setdefault("JAXCAL_COMPILATION_CACHE", _cache)

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def rng():
    return np.random.default_rng(0)
