"""pycolmap's steps on the frames of one camera: features, sequential matches, verification,
incremental mapping, and what a reconstruction says about its camera.

What depends on the calibration and what does not:

- SIFT features and their raw (unverified) sequential matches depend on the frames only
  (:func:`build_database`).
- Geometric verification uses the camera (a calibrated camera is verified with an essential
  matrix on its undistorted rays, an uncalibrated one with a fundamental matrix):
  :func:`verify_for_method` writes a camera into a copy of such a database and verifies again.
- Incremental mapping (:func:`incremental_mapping`, :func:`map_sequence`) with that camera held
  fixed, or refined by the bundle adjustment (``f`` and ``k``, and the principal point when
  asked): COLMAP's self-calibration.

Cameras are COLMAP ``SIMPLE_DIVISION`` (``f, cx, cy, k``: jaxcal's model and units, see
:meth:`jaxcal.Camera.colmap_params`) or ``SIMPLE_PINHOLE``; one camera is shared by every frame
(``CameraMode.SINGLE``). The functions take and return plain, picklable values (paths, numbers,
dataclasses) and import nothing from JAX, so that they can run in worker processes.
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
    """pycolmap's settings (sized for a few hundred frames on two CPU cores)."""

    max_features: int = 2048  # SIFT features per frame
    overlap: int = 8  # sequential matching: each frame with the next `overlap` frames
    threads: int = 2  # extraction, matching and verification threads
    mapper_threads: int = 1  # per mapping job
    workers: int = 2  # mapping jobs in parallel (where a caller runs several)
    ba_global_frames_ratio: float = 1.3  # global BA after the model grew by this factor
    ba_global_max_num_iterations: int = 30
    ba_global_max_refinements: int = 2
    max_runtime_s: float = 1200.0  # a mapping job stops after this long (counts as it ended)
    verbose: bool = False  # COLMAP's own log on stderr


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """A COLMAP camera for every frame: ``model``, ``params`` in COLMAP's pixels, whether the
    mapper refines the focal length and ``k`` (COLMAP's self-calibration), whether the sequence
    is then mapped again from scratch with the camera that refinement converged to, fixed
    (``remap``, an experiment's two passes), and whether the refinement takes in the principal
    point as well (``refine_principal_point``)."""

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


def write_frames(frames, directory: Path) -> list[str]:
    """PNG files ``000000.png ...`` of ``frames`` (``(H, W, 3)`` RGB uint8 each); their names."""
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
    """A copy of the shared database with ``spec``'s camera, its matches verified with it
    (``db_path`` may be ``shared_db``: verified in place)."""
    pycolmap = load_pycolmap()
    _quiet(options)
    started, cpu = time.perf_counter(), _cpu_seconds()
    if Path(shared_db) != Path(db_path):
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


def incremental_mapping(
    db_path: Path,
    image_dir: Path,
    out_dir: Path,
    spec: CameraSpec,
    seed: int,
    options: ColmapOptions,
    *,
    on_frame=None,
) -> list:
    """pycolmap's incremental mapper; its models (``pycolmap.Reconstruction``), largest first.
    ``on_frame``: called after each frame it registers (a progress bar)."""
    pycolmap = load_pycolmap()
    _quiet(options)
    out_dir.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(
        db_path,
        image_dir,
        out_dir,
        options=mapper_options(spec, seed, options),
        next_image_callback=on_frame,
    )
    return sorted(models.values(), key=lambda m: m.num_reg_images(), reverse=True)


def trajectory(model) -> tuple[list[int], np.ndarray]:
    """The registered frames of a model (indices, sorted) and their camera-to-world poses
    ``(n, 4, 4)``."""
    images = sorted(
        (model.images[i] for i in model.reg_image_ids()), key=lambda i: frame_index(i.name)
    )
    poses = np.array([camera_to_world(image) for image in images]).reshape(-1, 4, 4)
    return [frame_index(image.name) for image in images], poses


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
    started, cpu = time.perf_counter(), _cpu_seconds()
    ranked = incremental_mapping(db_path, image_dir, out_dir, spec, seed, options)
    result = {"seed": int(seed), "models": [], "frames": [], "poses": [], "camera_params": None}
    if ranked:
        result["models"] = [int(m.num_reg_images()) for m in ranked]
        frames, poses = trajectory(ranked[0])
        result["frames"] = frames
        result["poses"] = poses.tolist()
        (camera,) = ranked[0].cameras.values()
        result["camera_params"] = [float(p) for p in camera.params]
    result["seconds"] = time.perf_counter() - started
    result["cpu_seconds"] = _cpu_seconds() - cpu
    return result


def reprojection_error_px(model) -> float:
    """The mean reprojection error of a model's points, in pixels."""
    return float(model.compute_mean_reprojection_error())


def intrinsics_covariance(model, spec: CameraSpec) -> np.ndarray | None:
    """The covariance of the model's camera parameters (COLMAP's order, pixels) from a final
    bundle adjustment of ``model`` refining what ``spec`` refines; ``None`` where pycolmap
    cannot estimate it.

    Ceres' covariance assumes unit-variance residuals; it is scaled by the reprojection
    residuals' own variance (per coordinate, from their mean length: ``mean = sigma
    sqrt(pi / 2)`` for a 2-D Gaussian), so that it is in pixels squared of the data. Rows and
    columns of parameters held constant are zero."""
    pycolmap = load_pycolmap()
    (camera_id,) = model.cameras.keys()
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = spec.refine
    options.refine_extra_params = spec.refine
    options.refine_principal_point = spec.refine_principal_point
    options.print_summary = False
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in model.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
    try:
        adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, model)
        adjuster.solve()
        estimate = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), model, adjuster)
    except (RuntimeError, ValueError):
        return None
    if estimate is None:
        return None
    camera = model.cameras[camera_id]
    block = estimate.get_other_params_cov(camera.params)
    if block is None:
        return None
    sigma2 = (reprojection_error_px(model) / np.sqrt(np.pi / 2)) ** 2
    full = np.zeros((len(camera.params),) * 2)
    variable = _variable_indices(camera, spec)
    if block.shape != (len(variable), len(variable)):
        return None
    full[np.ix_(variable, variable)] = block * sigma2
    return full


def _variable_indices(camera, spec: CameraSpec) -> list[int]:
    kept = set()
    if spec.refine:
        kept |= set(camera.focal_length_idxs()) | set(camera.extra_params_idxs())
    if spec.refine_principal_point:
        kept |= set(camera.principal_point_idxs())
    return sorted(kept)
