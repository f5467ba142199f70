"""Step (2): pycolmap on the whole sequence, with the calibration of one method.

What depends on the calibration and what does not:

- SIFT features and their raw (unverified) sequential matches depend on the frames only: they are
  computed once per sequence in a shared database (:func:`build_database`).
- Geometric verification uses the camera (a calibrated camera is verified with an essential
  matrix on its undistorted rays, an uncalibrated one with a fundamental matrix): each method
  gets a copy of the shared database with its camera written in, verified again
  (:func:`verify_for_method`).
- Incremental mapping (:func:`map_sequence`) with that camera: fixed (``ba_refine_focal_length``,
  ``ba_refine_extra_params``, ``ba_refine_principal_point`` and the absolute-pose refinements all
  off), or refined from the default guess for COLMAP's own self-calibration (focal length and
  ``k``; the principal point stays fixed, COLMAP's default), or, for a ``remap`` row, refined
  (``f`` and ``k``, or ``f``, ``c`` and ``k``) and then mapped again with the result fixed.
  Runs differ by the mapper's random seed (initial-pair and registration RANSAC); a seed's ATE
  still varies between invocations, by up to 0.14 m in the ground-truth row of a 400-frame
  drive (experiments/slam/README.md).

Cameras are COLMAP ``SIMPLE_DIVISION`` (``f, cx, cy, k``: jaxcal's model and units, see
:meth:`jaxcal.Camera.colmap_params`) or ``SIMPLE_PINHOLE`` for the uncalibrated row; one camera is
shared by every frame (``CameraMode.SINGLE``). Jobs run in worker processes: the functions here
take and return plain, picklable values and import nothing from JAX.
"""

from __future__ import annotations

import dataclasses
import resource
import shutil
import time
from pathlib import Path

import numpy as np

CAMERA_MODELS = ("SIMPLE_DIVISION", "SIMPLE_PINHOLE")


@dataclasses.dataclass(frozen=True)
class ColmapOptions:
    """The pycolmap settings of the experiment (sized for 400 frames on two CPU cores)."""

    max_features: int = 2048  # SIFT features per frame
    overlap: int = 8  # sequential matching: each frame with the next `overlap` frames
    threads: int = 2  # extraction, matching and verification threads
    mapper_threads: int = 1  # per mapping job; jobs run side by side (ColmapOptions.workers)
    workers: int = 2  # mapping jobs in parallel
    ba_global_frames_ratio: float = 1.3  # global BA after the model grew by this factor
    ba_global_max_num_iterations: int = 30
    ba_global_max_refinements: int = 2
    max_runtime_s: float = 1200.0  # a mapping job stops after this long (counts as it ended)
    verbose: bool = False  # COLMAP's own log on stderr


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A COLMAP camera for every frame: ``model``, ``params`` in COLMAP's pixels, whether the
    mapper refines the focal length and ``k`` (COLMAP's self-calibration), and whether the
    sequence is then mapped again from scratch with the camera that refinement converged to,
    fixed (``remap``; see :func:`remap_with_refined_camera`), and whether the refinement takes
    in the principal point as well (``refine_principal_point``)."""

    model: str
    params: tuple[float, ...]
    refine: bool = False
    remap: bool = False
    refine_principal_point: bool = False

    def __post_init__(self):
        if self.model not in CAMERA_MODELS:
            raise ValueError(f"camera model must be one of {CAMERA_MODELS}, got {self.model!r}")
        expected = 4 if self.model == "SIMPLE_DIVISION" else 3
        if len(self.params) != expected or not all(np.isfinite(self.params)):
            raise ValueError(f"{self.model} needs {expected} finite parameters, got {self.params}")
        if self.remap and not self.refine:
            raise ValueError("remap maps again with the refined camera: it needs refine")
        if self.refine_principal_point and not self.refine:
            raise ValueError("refine_principal_point is a part of the refinement: it needs refine")


def load_pycolmap():
    """``pycolmap``, imported after Python's ``zlib``.

    The pycolmap wheel exports its own (zlib-ng) ``deflate``/``inflate`` symbols; a library
    loaded after it, such as Pillow's PNG encoder used by matplotlib, binds to those and
    corrupts the heap (``free(): invalid pointer`` on the next PNG written). Loading the
    system zlib first keeps every later library on it."""
    import zlib  # noqa: F401

    import pycolmap

    return pycolmap


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _quiet(options: ColmapOptions) -> None:
    pycolmap = load_pycolmap()
    pycolmap.logging.minloglevel = 0 if options.verbose else 2


def frame_names(n_frames: int) -> list[str]:
    return [f"{i:06d}.png" for i in range(n_frames)]


def frame_index(name: str) -> int:
    return int(Path(name).stem)


def write_frames(frames: np.ndarray, directory: Path) -> list[str]:
    """PNG files ``000000.png ...`` of ``frames (N, H, W, 3)`` RGB uint8; returns their names."""
    import cv2

    directory.mkdir(parents=True, exist_ok=True)
    names = frame_names(len(frames))
    for name, frame in zip(names, frames, strict=True):
        if not cv2.imwrite(str(directory / name), np.ascontiguousarray(frame[..., ::-1])):
            raise ValueError(f"{directory / name}: could not write the frame")
    return names


def _camera(spec: CameraSpec, hw: tuple[int, int], camera_id: int):
    pycolmap = load_pycolmap()
    return pycolmap.Camera(
        model=spec.model,
        width=int(hw[1]),
        height=int(hw[0]),
        params=list(spec.params),
        camera_id=camera_id,
        has_prior_focal_length=not spec.refine,
    )


def build_database(
    image_dir: Path, names: list[str], db_path: Path, hw, spec: CameraSpec, options: ColmapOptions
) -> dict:
    """SIFT features of every frame and the raw matches of sequential pairs (no verification)."""
    pycolmap = load_pycolmap()
    _quiet(options)
    started, cpu = time.perf_counter(), _cpu_seconds()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = spec.model
    reader.camera_params = ",".join(f"{p:.10g}" for p in spec.params)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.threads
    extraction.sift.max_num_features = options.max_features
    pycolmap.extract_features(
        db_path,
        image_dir,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    extracted = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.threads
    matching.skip_geometric_verification = True
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = options.overlap
    pairing.quadratic_overlap = False
    pycolmap.match_sequential(
        db_path, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
    )
    database = pycolmap.Database.open(str(db_path))
    try:
        keypoints = [
            database.num_keypoints_for_image(i.image_id) for i in database.read_all_images()
        ]
        pairs = database.num_matched_image_pairs()
    finally:
        database.close()
    if len(keypoints) != len(names):
        raise ValueError(f"{db_path}: {len(keypoints)} frames in the database, {len(names)} given")
    return {
        "frames": len(names),
        "median_keypoints": float(np.median(keypoints)),
        "matched_pairs": int(pairs),
        "extract_seconds": extracted - started,
        "match_seconds": time.perf_counter() - extracted,
        "cpu_seconds": _cpu_seconds() - cpu,
    }


def verify_for_method(
    shared_db: Path, db_path: Path, hw, spec: CameraSpec, options: ColmapOptions
) -> dict:
    """A copy of the shared database with ``spec``'s camera, its matches verified with it."""
    pycolmap = load_pycolmap()
    _quiet(options)
    started, cpu = time.perf_counter(), _cpu_seconds()
    shutil.copyfile(shared_db, db_path)
    database = pycolmap.Database.open(str(db_path))
    try:
        (camera,) = database.read_all_cameras()
        database.update_camera(_camera(spec, hw, camera.camera_id))
        database.clear_two_view_geometries()
    finally:
        database.close()
    verifier = pycolmap.GeometricVerifierOptions()
    verifier.num_threads = options.threads
    geometry = pycolmap.TwoViewGeometryOptions()
    geometry.ransac.random_seed = 0  # verification is part of the method, the same every run
    pycolmap.geometric_verification(
        db_path, verifier_options=verifier, two_view_geometry_options=geometry
    )
    database = pycolmap.Database.open(str(db_path))
    try:
        verified = database.num_verified_image_pairs()
    finally:
        database.close()
    return {
        "verified_pairs": int(verified),
        "seconds": time.perf_counter() - started,
        "cpu_seconds": _cpu_seconds() - cpu,
    }


def mapper_options(spec: CameraSpec, seed: int, options: ColmapOptions):
    pycolmap = load_pycolmap()
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = options.mapper_threads
    mapping.random_seed = int(seed)
    mapping.extract_colors = False
    mapping.ba_refine_focal_length = spec.refine
    mapping.ba_refine_extra_params = spec.refine
    # COLMAP keeps the principal point by default, as it is poorly constrained in general; a
    # full self-calibration refines it too (a long drive with turns may constrain it).
    mapping.ba_refine_principal_point = spec.refine_principal_point
    mapping.mapper.abs_pose_refine_focal_length = spec.refine
    mapping.mapper.abs_pose_refine_extra_params = spec.refine
    mapping.ba_global_frames_ratio = options.ba_global_frames_ratio
    mapping.ba_global_max_num_iterations = options.ba_global_max_num_iterations
    mapping.ba_global_max_refinements = options.ba_global_max_refinements
    mapping.max_runtime_seconds = int(options.max_runtime_s)
    return mapping


def camera_to_world(image) -> np.ndarray:
    """``(4, 4)`` camera-to-world pose of a registered pycolmap image."""
    cam_from_world = image.cam_from_world()
    pose = np.eye(4)
    pose[:3, :4] = np.asarray(cam_from_world.inverse().matrix())
    return pose


def map_sequence(
    db_path: Path,
    image_dir: Path,
    out_dir: Path,
    spec: CameraSpec,
    seed: int,
    options: ColmapOptions,
) -> dict:
    """Incremental mapping; the largest model's trajectory.

    Returns ``frames`` (indices of the registered frames, sorted), ``poses`` (their
    camera-to-world ``(n, 4, 4)`` as nested lists), ``models`` (frames per model, largest
    first), ``camera_params`` (the largest model's camera after mapping) and timings."""
    pycolmap = load_pycolmap()
    _quiet(options)
    started, cpu = time.perf_counter(), _cpu_seconds()
    out_dir.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(
        db_path, image_dir, out_dir, options=mapper_options(spec, seed, options)
    )
    result = {
        "seed": int(seed),
        "models": [],
        "frames": [],
        "poses": [],
        "camera_params": None,
    }
    if models:
        ranked = sorted(models.values(), key=lambda m: m.num_reg_images(), reverse=True)
        result["models"] = [int(m.num_reg_images()) for m in ranked]
        largest = ranked[0]
        images = sorted(
            (largest.images[i] for i in largest.reg_image_ids()), key=lambda i: frame_index(i.name)
        )
        result["frames"] = [frame_index(image.name) for image in images]
        result["poses"] = [camera_to_world(image).tolist() for image in images]
        (camera,) = largest.cameras.values()
        result["camera_params"] = [float(p) for p in camera.params]
    result["seconds"] = time.perf_counter() - started
    result["cpu_seconds"] = _cpu_seconds() - cpu
    return result


def remap_with_refined_camera(job: dict, first: dict) -> dict:
    """The second pass of a ``remap`` row: verification and incremental mapping from scratch
    with the camera the refining pass (``first``) converged to, fixed — as a fixed row would be
    mapped. Self-calibration bakes the early, wrong camera into the first frames' poses before
    it converges; mapping again with its final camera keeps the calibration and not the drift.

    Returns the second pass's result with ``first_pass`` (its camera, models and timings) and
    ``seconds``/``cpu_seconds`` over both passes; the first pass alone where it found no camera."""
    first_pass = {
        "camera_params": first["camera_params"],
        "models": first["models"],
        "registered": len(first["frames"]),
        "seconds": first["seconds"],
    }
    if first["camera_params"] is None:
        return first | {"first_pass": first_pass}
    spec = CameraSpec(job["spec"].model, tuple(first["camera_params"]))  # fixed
    db_path = Path(job["db_path"]).with_name(f"{job['method']}_{job['run']}_fixed.db")
    out_dir = Path(job["out_dir"]).with_name(Path(job["out_dir"]).name + "_fixed")
    verification = verify_for_method(
        Path(job["shared_db"]), db_path, job["hw"], spec, job["options"]
    )
    second = map_sequence(
        db_path, Path(job["image_dir"]), out_dir, spec, job["seed"], job["options"]
    )
    return second | {
        "first_pass": first_pass,
        "verification": verification,
        "seconds": first["seconds"] + verification["seconds"] + second["seconds"],
        "cpu_seconds": first["cpu_seconds"] + verification["cpu_seconds"] + second["cpu_seconds"],
    }


def mapping_job(job: dict) -> dict:
    """:func:`map_sequence` on a dict of arguments (a worker process's entry point), and the
    second, fixed pass of a ``remap`` row."""
    result = map_sequence(
        Path(job["db_path"]),
        Path(job["image_dir"]),
        Path(job["out_dir"]),
        job["spec"],
        job["seed"],
        job["options"],
    )
    if job["spec"].remap:
        result = remap_with_refined_camera(job, result)
    return {"method": job["method"], "run": job["run"]} | result
