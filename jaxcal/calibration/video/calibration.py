"""A video's camera: the single-frame estimate, then pycolmap's bundle adjustment, where the
video's motion lets it.

1. The single-frame estimate (:func:`single_frame_camera`): the network on each of the first
   100 frames, the per-parameter median, with ``lam`` and the principal point from one
   plumb-line fit to the same frames pooled (``python -m jaxcal.calibrate``'s default for a
   video).
2. pycolmap on the frames (at most ``max_frames``, evenly thinned): SIFT, sequential matches
   verified with that camera, incremental mapping from it refining ``f`` and ``k`` (the
   principal point stays the plumb lines': refined too, it moved only part of the way to the
   truth and mapped worse, experiments/slam/README.md).
3. The reconstruction's own poses measured window by window
(:mod:`jaxcal.calibration.video.motion`): where
   the camera never turns nor moves off its optical axis (the paper's degenerate forward
   motion), the bundle adjustment's ``f`` and ``lam`` drift with nothing to hold them, so the
   single-frame estimate is kept and a warning says so.

Held fixed for mapping, the camera of steps 1-2 gave 0.95x the ground truth camera's ATE on the
experiments' rendered drive, where the single-frame estimate gave 41x (its ``f`` 20 % long).
Cameras are jaxcal's normalized convention (DESIGN.md); COLMAP's are pixels (exact conversion,
:meth:`jaxcal.Camera.colmap_params`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from jaxcal.calibration.video import colmap, motion
from jaxcal.data.formats import IMAGE_SUFFIXES, VIDEO_SUFFIXES, is_image_file, is_video_file, known
from jaxcal.geometry.camera import Camera

PARAMETERS = ("f", "cx", "cy", "lam")
MIN_FRAMES = 10  # fewer frames than this cannot give a reconstruction to refine a camera in
MAX_FRAMES = 300
CALIB_FRAMES = 100  # the paper's: the single-frame estimate is the median over these
# Below this fraction of the frames registered the reconstruction broke: its camera is not used.
MIN_REGISTERED_FRACTION = 0.5
# A smaller model than the largest is used for its turn when it holds this many frames.
MIN_MODEL_FRAMES = 20
# A refined camera whose focal length the bundle adjustment's covariance leaves this uncertain
# (relative standard deviation) is not fixed by the video; a turn in a rendered drive fixes it
# to a few tenths of a per cent.
MAX_FOCAL_REL_STD = 0.05
# A refinement that moves f by more than this factor from the single-frame estimate fell into
# another minimum (a rendered drive's collapsed from 0.91 to 0.24, lam to 0): the network's f is
# within about 20 % on the drives, and a real correction stays inside this bound.
MAX_FOCAL_CHANGE = 1.5
LAM_RANGE = (-2.0, 1.0)  # beyond, the division model's refinement ran away


@dataclasses.dataclass(frozen=True)
class VideoCalibration:
    """A video's calibration and how it was obtained.

    Attributes:
      camera: the calibration (normalized convention).
      hw: the frames' ``(height, width)``.
      method: ``"bundle_adjusted"`` (the reconstruction's camera) or ``"single_frame"`` (the
        single-frame estimate kept: degenerate motion, or no usable reconstruction).
      initial: the single-frame estimate the refinement started from.
      std: per parameter, the standard deviation from the bundle adjustment's covariance
        (normalized units), ``None`` where not refined or not estimable.
      reprojection_error_px: the reconstruction's mean reprojection error with ``camera``.
      registered_frames, frames_used: frames in the largest model, of those given to pycolmap.
      degeneracy: :func:`jaxcal.calibration.video.motion.verdict` of the reconstruction's motion, or
        ``{"verdict": "unknown", ...}`` without a reconstruction.
      warnings: one line each (the caller prints them).
      provenance: the inputs, settings and timings.
    """

    camera: Camera
    hw: tuple[int, int]
    method: str
    initial: Camera
    std: dict
    reprojection_error_px: float | None
    registered_frames: int
    frames_used: int
    degeneracy: dict
    warnings: tuple[str, ...] = ()
    provenance: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "camera": camera_fields(self.camera),
            "width": int(self.hw[1]),
            "height": int(self.hw[0]),
            "method": self.method,
            "initial": camera_fields(self.initial),
            "std": dict(self.std),
            "reprojection_error_px": self.reprojection_error_px,
            "registered_frames": int(self.registered_frames),
            "frames_used": int(self.frames_used),
            "degeneracy": self.degeneracy,
            "warnings": list(self.warnings),
            "provenance": self.provenance,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, data: dict) -> VideoCalibration:
        return cls(
            camera=Camera(*(float(data["camera"][n]) for n in PARAMETERS)),
            hw=(int(data["height"]), int(data["width"])),
            method=data["method"],
            initial=Camera(*(float(data["initial"][n]) for n in PARAMETERS)),
            std=dict(data["std"]),
            reprojection_error_px=data["reprojection_error_px"],
            registered_frames=int(data["registered_frames"]),
            frames_used=int(data["frames_used"]),
            degeneracy=dict(data["degeneracy"]),
            warnings=tuple(data.get("warnings", ())),
            provenance=dict(data.get("provenance", {})),
        )

    @classmethod
    def from_json(cls, text: str) -> VideoCalibration:
        return cls.from_dict(json.loads(text))


def camera_fields(camera: Camera) -> dict:
    return {name: float(getattr(camera, name)) for name in PARAMETERS}


# ---- inputs ------------------------------------------------------------------------------------


def read_video(path: Path) -> tuple[list[np.ndarray], list[str]]:
    """Every frame of a video file (RGB uint8) and its name ``PATH#frame=N``."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise ValueError(f"{path}: cannot open as a video")
    frames = []
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(np.ascontiguousarray(frame[..., ::-1]))
    finally:
        capture.release()
    if not frames:
        raise ValueError(f"{path}: the video holds no readable frame (empty or corrupt)")
    return frames, [f"{path}#frame={i}" for i in range(len(frames))]


def read_folder(path: Path) -> tuple[list[np.ndarray], list[str]]:
    """The images of a folder (recursive, sorted), RGB uint8, and their paths."""
    from jaxcal.data.images import read_image

    files = sorted(p for p in path.rglob("*") if is_image_file(p))
    if not files:
        raise ValueError(f"{path}: folder holds no images ({known(IMAGE_SUFFIXES)})")
    check_one_camera(files)
    frames = []
    for file in files:
        try:
            frames.append(read_image(file))
        except (OSError, ValueError) as error:
            raise ValueError(f"{file}: cannot read the image ({error})") from None
    return frames, [str(file) for file in files]


def read_frames(source) -> tuple[list[np.ndarray], list[str]]:
    """A video file or a folder of frames."""
    path = Path(source)
    if path.is_dir():
        return read_folder(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file or folder")
    if is_video_file(path):
        return read_video(path)
    raise ValueError(f"{path}: not a video ({known(VIDEO_SUFFIXES)}) or a folder")


def _exif_camera(path: Path) -> tuple | None:
    """``(make, model, focal length)`` from an image's EXIF, ``None`` where it has none."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            exif = image.getexif()
            focal = exif.get_ifd(0x8769).get(0x920A)  # the Exif IFD's FocalLength
    except (OSError, ValueError):
        return None
    tags = (exif.get(0x010F), exif.get(0x0110), None if focal is None else float(focal))
    return None if all(t is None for t in tags) else tags


def check_one_camera(files: list[Path]) -> None:
    """Raise ``ValueError`` naming the first file whose EXIF camera (make, model, focal length)
    differs from the first file's: a folder of frames must hold one camera."""
    first, first_file = None, None
    for file in files:
        tags = _exif_camera(file)
        if tags is None:
            continue
        if first is None:
            first, first_file = tags, file
        elif tags != first:
            raise ValueError(
                f"{file}: taken with another camera ({_tags_text(tags)}) than {first_file} "
                f"({_tags_text(first)}): a sequence is one camera"
            )


def _tags_text(tags: tuple) -> str:
    make, model, focal = tags
    parts = [str(v).strip() for v in (make, model) if v] + ([f"{focal:g} mm"] if focal else [])
    return " ".join(parts) or "no camera tags"


def check_frames(frames, names: list[str] | None = None) -> np.ndarray:
    """``(N, H, W, 3)`` uint8 from the frames of one camera; a one-line ``ValueError`` naming
    the frame for fewer than :data:`MIN_FRAMES` frames or frames of different sizes."""
    frames = list(frames)
    names = names or [f"frame {i}" for i in range(len(frames))]
    if len(frames) < MIN_FRAMES:
        where = names[0].split("#frame=")[0] if names else "the input"
        raise ValueError(
            f"{where}: {len(frames)} frame(s); a video calibration needs at least {MIN_FRAMES}"
        )
    first = np.asarray(frames[0])
    for frame, name in zip(frames, names, strict=True):
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(
                f"{name}: not an (H, W, 3) uint8 RGB image ({frame.shape} {frame.dtype})"
            )
        if frame.shape != first.shape:
            raise ValueError(
                f"{name}: {frame.shape[1]}x{frame.shape[0]} pixels, the first frame "
                f"{first.shape[1]}x{first.shape[0]}: a sequence is one camera"
            )
    return np.stack(frames)


def thin(n_frames: int, max_frames: int) -> np.ndarray:
    """Indices of at most ``max_frames`` of ``n_frames`` frames, every ``ceil(n / max)``-th."""
    step = max(1, math.ceil(n_frames / max_frames))
    return np.arange(0, n_frames, step)


# ---- step 1: the single-frame estimate ------------------------------------------------------


def single_frame_camera(
    frames: np.ndarray, predictor, *, calib_frames: int = CALIB_FRAMES, progress=None
) -> tuple[Camera, dict]:
    """The network's median over the first ``calib_frames`` frames, with ``lam`` and the
    principal point from the pooled plumb lines where they hold at least
    :data:`jaxcal.calibration.lines.MIN_POOLED_CURVES` straight curves; and how it was
    obtained."""
    from jaxcal.calibration.inference import predict_rows
    from jaxcal.calibration.lines import MIN_POOLED_CURVES, estimate_lambda_frames

    used = frames[:calib_frames]
    advance = _stage(progress, "single-frame estimate", len(used))
    rows = predict_rows(predictor, used, advance=advance)
    network = Camera(*np.median(rows, axis=0))
    note = {"source": "network median", "n": len(used), "checkpoint": str(predictor.checkpoint)}
    try:
        fit = estimate_lambda_frames(used, f=float(network.f))
    except ValueError as error:
        return network, note | {"lines_failed": str(error)}
    if fit["n_curves"] < MIN_POOLED_CURVES:
        return network, note | {"lines_failed": f"{fit['n_curves']} straight curves"}
    camera = Camera(network.f, fit["cx"], fit["cy"], fit["lam"])
    return camera, note | {"source": "network f, plumb-line lam and c", "n_curves": fit["n_curves"]}


def _stage(progress, description: str, total: int | None):
    """The ``advance(n)`` of a progress stage (``progress(description, total)``), or a no-op."""
    if progress is None:
        return lambda n=1: None
    return progress(description, total)


# ---- step 2: pycolmap ----------------------------------------------------------------------


def _std(covariance: np.ndarray | None, hw: tuple[int, int], spec: colmap.CameraSpec) -> dict:
    """Per-parameter standard deviations in the normalized convention (``None`` where fixed)."""
    height, width = hw
    refined = {
        "f": spec.refine,
        "cx": spec.refine_principal_point,
        "cy": spec.refine_principal_point,
        "lam": spec.refine,
    }
    if covariance is None:
        return dict.fromkeys(PARAMETERS)
    scale = {"f": width, "cx": width, "cy": height, "lam": 1.0}
    diagonal = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    return {
        name: float(diagonal[i] / scale[name]) if refined[name] else None
        for i, name in enumerate(PARAMETERS)
    }


def _reconstruct(
    frames, hw, initial: Camera, work: Path, *, refine_principal_point, seed, options, progress
):
    """Features, verified matches and the refining incremental mapping; the largest model (or
    ``None``), the spec it was mapped with and the timings."""
    timings = {}
    started = time.perf_counter()
    advance = _stage(progress, "writing frames", None)
    names = colmap.write_frames(frames, work / "frames")
    advance(len(names))
    spec = colmap.CameraSpec(
        "SIMPLE_DIVISION", tuple(initial.colmap_params(hw)), refine=True,
        refine_principal_point=refine_principal_point,
    )  # fmt: skip
    database = work / "database.db"
    advance = _stage(progress, "features and matches", None)
    colmap.build_database(work / "frames", names, database, hw, spec, options)
    colmap.verify_for_method(database, database, hw, spec, options)
    advance(1)
    timings["features_seconds"] = time.perf_counter() - started
    advance = _stage(progress, "bundle adjustment", len(names))
    models = colmap.incremental_mapping(
        database, work / "frames", work / "sparse", spec, seed, options, on_frame=lambda: advance(1)
    )
    timings["mapping_seconds"] = time.perf_counter() - started - timings["features_seconds"]
    return models, spec, timings


def choose_model(models: list) -> tuple[object | None, dict | None]:
    """The model whose camera to use and the :func:`jaxcal.calibration.video.motion.verdict` of its
    poses:
    the largest model whose motion fixes ``f`` and ``lam`` and holds at least
    :data:`MIN_MODEL_FRAMES` frames, else the largest. Where the mapper broke the sequence into
    several models, the turn may lie in a smaller one."""
    judged = []
    for model in models:
        frames, poses = colmap.trajectory(model)
        judged.append((model, motion.verdict(motion.window_motion(frames, poses))))
    for model, verdict in judged:
        if verdict["verdict"] == "observable" and model.num_reg_images() >= MIN_MODEL_FRAMES:
            return model, verdict
    return judged[0] if judged else (None, None)


def _keep_initial(model, initial: Camera, hw) -> float:
    """The model bundle-adjusted again with ``initial``'s intrinsics held fixed; its mean
    reprojection error (pixels)."""
    pycolmap = colmap.load_pycolmap()
    (camera,) = model.cameras.values()
    camera.params = initial.colmap_params(hw)
    model.cameras[camera.camera_id] = camera
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = options.refine_extra_params = False
    options.refine_principal_point = False
    options.print_summary = False
    pycolmap.bundle_adjustment(model, options)
    return colmap.reprojection_error_px(model)


def calibrate_video(
    frames,
    *,
    names: list[str] | None = None,
    initial: Camera | None = None,
    checkpoint=None,
    predictor=None,
    max_frames: int = MAX_FRAMES,
    refine_principal_point: bool = False,
    seed: int = 0,
    options: colmap.ColmapOptions | None = None,
    progress=None,
    work_dir=None,
) -> VideoCalibration:
    """A video's camera: the single-frame estimate refined by pycolmap's bundle adjustment in
    ``f`` and ``k`` (and the principal point with ``refine_principal_point``), or kept where the
    video's motion cannot fix them.

    Args:
      frames: a video file or a folder of frames (a path), or ``(N, H, W, 3)`` uint8 RGB frames
        of one camera (an array or a list), in order.
      names: the frames' names for error messages (with an array).
      initial: the single-frame estimate to start from (``python -m jaxcal.calibrate``'s
        aggregate); ``None``: :func:`single_frame_camera` with ``predictor`` (or the network
        loaded from ``checkpoint``, ``None``: the shipped model).
      max_frames: pycolmap reconstructs at most this many frames, evenly thinned.
      seed: the mapper's random seed.
      progress: ``progress(description, total) -> advance(n)``, called once a stage.
      work_dir: keep pycolmap's frames, database and model there (default: a temporary folder).

    Returns:
      A :class:`VideoCalibration`.

    Raises:
      ValueError: one line naming the input: unreadable, fewer than :data:`MIN_FRAMES` frames,
        frames of different sizes or cameras.
    """
    if isinstance(frames, (str, Path)):
        frames, names = read_frames(frames)
    frames = check_frames(frames, names)
    hw = tuple(int(v) for v in frames.shape[1:3])
    options = options or colmap.ColmapOptions()
    provenance = {"frames_given": len(frames), "seed": int(seed)}
    if initial is None:
        if predictor is None:
            from jaxcal.calibration.inference import load_predictor

            predictor = load_predictor(checkpoint)
        initial, provenance["initial"] = single_frame_camera(frames, predictor, progress=progress)
    else:
        provenance["initial"] = {"source": "given"}
    kept = thin(len(frames), max_frames)
    provenance["stride"] = int(kept[1] - kept[0]) if len(kept) > 1 else 1
    with tempfile.TemporaryDirectory(prefix="jaxcal-video-") as temporary:
        work = Path(work_dir) if work_dir is not None else Path(temporary)
        try:
            models, spec, timings = _reconstruct(
                frames[kept], hw, initial, work, refine_principal_point=refine_principal_point,
                seed=seed, options=options, progress=progress,
            )  # fmt: skip
        except RuntimeError as error:  # pycolmap's own failures (no features, a broken model)
            message = str(error).strip().splitlines()[:1] or ["no reason given"]
            warning = f"pycolmap failed ({message[0]}); keeping the single-frame estimate"
            return _single_frame(initial, hw, len(kept), provenance, warning)
        provenance |= timings | {"models": [int(m.num_reg_images()) for m in models]}
        return _result(models, spec, initial, hw, len(kept), provenance)


def _single_frame(
    initial, hw, used, provenance, warning, *, registered=0, error=None, degeneracy=None
):
    degeneracy = degeneracy or {"verdict": "unknown", "unobservable": list(PARAMETERS)}
    return VideoCalibration(
        initial, hw, "single_frame", initial, dict.fromkeys(PARAMETERS), error, registered,
        used, degeneracy, (warning,), provenance,
    )  # fmt: skip


def _text(value) -> str:
    return "unknown" if value is None else f"{value:.3g}"


def refinement_holds(refined: Camera, initial: Camera, f_std: float | None) -> bool:
    """Whether the bundle adjustment fixed the camera it refined from ``initial``: ``f``'s
    standard deviation known and within :data:`MAX_FOCAL_REL_STD` of ``f`` (no covariance, a
    singular problem, fixes nothing), ``f`` within :data:`MAX_FOCAL_CHANGE` of the start and
    ``lam`` inside :data:`LAM_RANGE`."""
    f, start = float(refined.f), float(initial.f)
    fixed = f_std is not None and f_std <= MAX_FOCAL_REL_STD * f
    near = f > 0 and abs(math.log(f / start)) <= math.log(MAX_FOCAL_CHANGE)
    return fixed and near and LAM_RANGE[0] <= float(refined.lam) <= LAM_RANGE[1]


def _result(models, spec, initial: Camera, hw, used: int, provenance: dict) -> VideoCalibration:
    keep = "keeping the single-frame estimate"
    largest = int(models[0].num_reg_images()) if models else 0
    if largest < max(3, math.ceil(MIN_REGISTERED_FRACTION * used)):
        registered = largest
        warning = (
            f"the video could not be reconstructed ({registered} of {used} frames registered: "
            f"too little texture or motion?); {keep}"
        )
        return _single_frame(initial, hw, used, provenance, warning, registered=registered)
    model, degeneracy = choose_model(models)
    registered = int(model.num_reg_images())
    (camera,) = model.cameras.values()
    refined = Camera.from_colmap(list(camera.params), hw)
    if degeneracy["verdict"] == "degenerate":
        error = _keep_initial(model, initial, hw)
        warning = (
            f"forward motion only (the camera turns at most {degeneracy['max_rotation_deg']:.1f} "
            f"deg across {motion.WINDOW_FRAMES} frames): the video cannot fix "
            f"{' and '.join(degeneracy['unobservable'])}; {keep} for them"
        )
        provenance["drifted_camera"] = camera_fields(refined)
        return _single_frame(
            initial,
            hw,
            used,
            provenance,
            warning,
            registered=registered,
            error=error,
            degeneracy=degeneracy,
        )
    error = colmap.reprojection_error_px(model)
    std = _std(colmap.intrinsics_covariance(model, spec), hw, spec)
    if not refinement_holds(refined, initial, std["f"]):
        warning = (
            f"the bundle adjustment did not fix the camera (f {float(refined.f):.3f} from "
            f"{float(initial.f):.3f}, lam {float(refined.lam):+.3f}, f std {_text(std['f'])}); "
            f"{keep}"
        )
        provenance["drifted_camera"] = camera_fields(refined)
        return _single_frame(
            initial, hw, used, provenance, warning, registered=registered, degeneracy=degeneracy
        )
    return VideoCalibration(
        refined, hw, "bundle_adjusted", initial, std, error, registered, used, degeneracy,
        (), provenance,
    )  # fmt: skip
