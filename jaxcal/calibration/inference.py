"""Inference: load a checkpoint once, predict the calibration of images of any size, and
aggregate the per-frame estimates of a sequence.

The predictor follows the paper's procedure for images whose aspect ratio differs from the
network's (DESIGN.md): centre-crop to the network's aspect (:func:`jaxcal.aspect_crop_box`),
resize to the network input, predict, and convert the prediction back to the original image
(:meth:`jaxcal.Camera.from_network`: ``f_px`` and ``cx_px`` follow the resize, ``cy_px`` also the
crop offset, ``lam`` is unchanged). Crop, resize, network and conversion are one jit-compiled
function of the input; ``jax.jit`` compiles it once per input shape and dtype.

The resize is an antialiased *area* filter when shrinking (every output pixel averages the input
pixels it covers, with fractional weights at its borders: what ``cv2.resize(..., INTER_AREA)``
computes) and linear interpolation between pixel centres when enlarging. It is written as a few
weighted gathers along each axis whose indices and weights are computed on the host from the
static shapes.
"""

from __future__ import annotations

import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal.calibration import programs as program_cache
from jaxcal.calibration.fusion import measured_spreads
from jaxcal.geometry.camera import PARAMETER_NAMES, Camera, aspect_crop_box, mirrored_cx
from jaxcal.nn import compilation
from jaxcal.synthesis import resolution
from jaxcal.validation import as_rgb_batch

DEFAULT_CHECKPOINT = pathlib.Path(__file__).resolve().parents[1] / "assets" / "model.safetensors"
# A crop smaller than this on its shorter side holds too little image to calibrate.
MIN_CROP_SIDE = 16
# The paper calibrates a video by the median over its first 100 frames.
SEQUENCE_FRAMES = 100
# Huber's tuning constant: 95 % efficiency at the normal distribution.
HUBER_C = 1.345
# MAD -> standard deviation at the normal distribution.
MAD_TO_STD = 1.4826
# An estimate this close (relative) to an end of the focal lengths a network was trained on
# counts as at that end. A network reads cameras near an end towards the middle of its range, and
# lenses beyond it about as that end: the shipped file reads cameras of f 0.40-0.50, wider than
# any it saw, as 0.571-0.576 in the median, 15 % above its 0.5 end (experiments/calibration/
# README.md, "Wider sources").
FOCAL_EDGE_MARGIN = 0.2


# ---- the resize ----------------------------------------------------------------------------


def resize_taps(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """1-D resampling as taps: ``out[o] = sum_t weights[o, t] * in[indices[o, t]]``.

    Shrinking (``out_size < in_size``): output pixel ``o`` covers ``[o s, (o + 1) s)`` of the
    input (pixel ``i`` covers ``[i, i + 1)``, ``s = in_size / out_size``); the weights are the
    overlaps divided by ``s`` (area averaging, as OpenCV's ``INTER_AREA``). Otherwise linear
    interpolation at ``(o + 0.5) s - 0.5``, clamped to the image (pixel centres aligned).

    Returns ``(indices (out_size, T) int32, weights (out_size, T) float32)``; rows sum to 1."""
    scale = in_size / out_size
    if out_size < in_size:
        taps = math.ceil(scale) + 1
        start = np.floor(np.arange(out_size) * scale).astype(np.int64)
        indices = start[:, None] + np.arange(taps)[None, :]
        low = np.arange(out_size)[:, None] * scale
        overlap = np.minimum(indices + 1, low + scale) - np.maximum(indices, low)
        weights = np.clip(overlap, 0.0, None) / scale
    else:
        centre = np.clip((np.arange(out_size) + 0.5) * scale - 0.5, 0.0, in_size - 1)
        left = np.minimum(np.floor(centre).astype(np.int64), max(in_size - 2, 0))
        fraction = centre - left
        indices = np.stack([left, left + 1], axis=1)
        weights = np.stack([1.0 - fraction, fraction], axis=1)
    indices = np.clip(indices, 0, in_size - 1)
    return indices.astype(np.int32), weights.astype(np.float32)


def _resample_axis(images: jnp.ndarray, axis: int, out_size: int) -> jnp.ndarray:
    indices, weights = resize_taps(images.shape[axis], out_size)
    if images.shape[axis] == out_size:
        return images
    shape = [1] * images.ndim
    shape[axis] = out_size
    result = 0.0
    for t in range(indices.shape[1]):
        taken = jnp.take(images, jnp.asarray(indices[:, t]), axis=axis)
        result = result + taken * jnp.asarray(weights[:, t]).reshape(shape)
    return result


def resize_images(images: jnp.ndarray, out_hw: tuple[int, int]) -> jnp.ndarray:
    """``(B, H, W, C)`` float -> ``(B, h, w, C)``: area filter when shrinking, linear when
    enlarging, separably (pure ``jnp``; shapes are static)."""
    return _resample_axis(_resample_axis(images, 1, out_hw[0]), 2, out_hw[1])


# ---- the predictor ---------------------------------------------------------------------------


def check_image_size(hw: tuple[int, int], net_hw: tuple[int, int], name: str = "image") -> None:
    """Raise ``ValueError`` if the crop of ``hw`` to ``net_hw``'s aspect is too small."""
    _, (crop_h, crop_w) = aspect_crop_box(hw, net_hw)
    if min(crop_h, crop_w) < MIN_CROP_SIDE:
        raise ValueError(
            f"{name}: {hw[1]}x{hw[0]} pixels is too small to calibrate (its crop to the network's "
            f"aspect is {crop_w}x{crop_h}; at least {MIN_CROP_SIDE} pixels a side are needed)"
        )


def network_input(
    images: jnp.ndarray, net_hw: tuple[int, int], *, input_blur: float = 0.0
) -> jnp.ndarray:
    """``(B, H, W, 3)`` uint8 or float in [0, 1] -> the network's ``(B, h, w, 3)`` float32:
    centre-crop to ``net_hw``'s aspect, resize, and blur to ``input_blur`` pixels as in the
    network's training (``TrainConfig.input_blur``, :mod:`jaxcal.synthesis.resolution`)."""
    (x0, y0), (crop_h, crop_w) = aspect_crop_box(images.shape[1:3], net_hw)
    crop = images[:, y0 : y0 + crop_h, x0 : x0 + crop_w]
    if crop.dtype == jnp.uint8:
        crop = crop.astype(jnp.float32) / 255.0
    resized = resize_images(crop.astype(jnp.float32), net_hw)
    return resolution.blur_to(resized, net_hw[1] / crop_w, input_blur)


def mirror_averaged(model, x: jnp.ndarray) -> dict:
    """The network's outputs on ``x (B, h, w, 3)`` averaged with its outputs on the mirrored
    images, the mirror's ``cx`` mapped back (:func:`jaxcal.geometry.camera.mirrored_cx`; ``f``,
    ``cy``, ``lam`` are mirror-invariant): a prediction that mirroring the input mirrors exactly,
    and
    the mean of two looks at each image."""
    n = x.shape[0]
    both = model(jnp.concatenate([x, x[:, :, ::-1]]), train=False)
    on_mirror = {
        **{k: v[n:] for k, v in both.items()},
        "cx": mirrored_cx(both["cx"][n:], x.shape[2]),
    }
    return {name: 0.5 * (both[name][:n] + on_mirror[name]) for name in both}


def predict_cameras(
    graphdef,
    state,
    images: jnp.ndarray,
    net_hw: tuple[int, int],
    *,
    mirror: bool = False,
    input_blur: float = 0.0,
) -> tuple[Camera, Camera | None]:
    """The network's calibration of ``images (B, H, W, 3)``, in the images' own normalized
    convention: a :class:`Camera` with ``(B,)`` fields, and for a network with spread heads its
    Laplace scales in the same units as a :class:`Camera` of spreads (``None`` without).
    ``mirror`` averages both with the mirrored images' (:func:`mirror_averaged`);
    ``input_blur`` is the network's training config's (:func:`network_input`). Pure; jit it
    with ``net_hw``, ``mirror``, ``input_blur`` static."""
    from flax import nnx

    model = nnx.merge(graphdef, state)
    x = network_input(images, net_hw, input_blur=input_blur)
    outputs = mirror_averaged(model, x) if mirror else model(x, train=False)
    at_network = Camera(*(outputs[name].astype(jnp.float32) for name in PARAMETER_NAMES))
    camera = at_network.from_network(images.shape[1:3], net_hw)
    if "spread_f" not in outputs:
        return camera, None
    # The conversion is affine per field: a spread maps as the difference it makes.
    shifted = Camera(*(getattr(at_network, n) + outputs[f"spread_{n}"] for n in PARAMETER_NAMES))
    moved = shifted.from_network(images.shape[1:3], net_hw)
    spreads = Camera(*(getattr(moved, n) - getattr(camera, n) for n in PARAMETER_NAMES))
    return camera, spreads


class Predictor:
    """A loaded network, compiled once per input shape: ``predictor(images) -> Camera``.

    ``network`` is the model (an ``nnx.Module`` with its final weights) or a model file's
    tensors by name (:mod:`jaxcal.nn.model_file`), from which the network is built only if a
    program must be traced. Each program is a function of the weights and the images, kept
    between processes by :mod:`jaxcal.calibration.programs`.

    Attributes:
      config: the training config dict of the checkpoint.
      checkpoint: where it was loaded from (a string).
      net_hw: the network input size ``(h, w)``.
      input_blur: the Gaussian sigma every input is blurred to (``TrainConfig.input_blur``).
      trained_focal_range: ``(low, high)``, the ``f`` its training cameras were drawn from.
      has_spread: whether the network predicts spreads (:meth:`estimate` gives them).
      spread_temperature: ``{name: t}`` the raw spreads are multiplied by (measured on
        validation sets and stored in the model file, ``measurements["spread_temperature"]``;
        1 where none was stored).
      spread_shape: ``{name: k}``, the shape of each parameter's error law
        (:mod:`jaxcal.calibration.uncertainty`; ``measurements["spread_shape"]``, 1 where none
        was stored: the Laplace law).
      fusion_spreads: ``{"network": spread, "lines": table}`` that weigh this network against
        the plumb lines (:mod:`jaxcal.calibration.fusion`), measured on this model file
        (``measurements["network_log_spread"]``, ``["lines_log_spread"]``) or the defaults.
      traces: how many programs were traced (those not read from the program cache).
    """

    def __init__(
        self,
        network,
        config: dict,
        checkpoint: str,
        *,
        mirror: bool = False,
        measurements: dict | None = None,
    ):
        self.config = config
        self.measurements = dict(measurements or {})
        self.has_spread = bool(config.get("spread", False))
        stored = self.measurements.get("spread_temperature", {})
        self.spread_temperature = {n: float(stored.get(n, 1.0)) for n in PARAMETER_NAMES}
        shapes = self.measurements.get("spread_shape", {})
        self.spread_shape = {n: float(shapes.get(n, 1.0)) for n in PARAMETER_NAMES}
        self.fusion_spreads = measured_spreads(self.measurements)
        self._mirror = bool(mirror)
        self.checkpoint = checkpoint
        self.net_hw = tuple(int(v) for v in config["image_hw"])
        # Checkpoints from before the option blurred nothing.
        self.input_blur = float(config.get("input_blur", 0.0))
        self.trained_focal_range = trained_focal_range(config)
        if isinstance(network, dict):
            self._model, tensors = None, network
        else:
            from jaxcal.nn.checkpoints import split_model, state_arrays

            self._model, tensors = network, state_arrays(split_model(network)[1])
        self._names = tuple(sorted(tensors))
        self._layout = [[n, list(np.shape(tensors[n]))] for n in self._names]
        self._structure = None
        self._programs = {}
        self.traces = 0
        # Cast on the host (on the device, each distinct shape would compile a conversion), and
        # sent in one transfer.
        weights = jax.device_put(tuple(np.asarray(tensors[n], np.float32) for n in self._names))
        # Kernels that Winograd's algorithm evaluates are transformed once here, not per call.
        self._weights = self._cached_program("prepare", weights, self._export_prepare)(weights)

    def _cached_program(self, name: str, example, export):
        """The compiled program ``name`` for arguments like ``example``: made once per process,
        read from the program cache where an earlier process kept it, else ``export(example)``
        (a ``jax.export.Exported``) traced and kept."""
        signature = (name, tuple((np.shape(x), str(x.dtype)) for x in jax.tree.leaves(example)))
        if signature not in self._programs:
            # The cache key (a hash of all that determines the program) only on a miss: every
            # prediction passes here.
            description = {
                "program": name,
                "config": self.config,
                "layout": self._layout,
                "arguments": [[list(shape), dtype] for shape, dtype in signature[1]],
                "mirror": self._mirror,
                "input_blur": self.input_blur,
            }
            key = program_cache.entry_key(description)
            exported = program_cache.load_program(key)
            if exported is None:
                self.traces += 1
                exported = export(example)
                program_cache.store_program(key, exported)
            self._programs[signature] = compilation.jit(exported.call)
        return self._programs[signature]

    def _network_structure(self):
        """``(graphdef, state)`` of the network and ``(graphdef, treedef)`` of its inference
        form (kernels transformed), built only when a program must be traced."""
        if self._structure is None:
            from flax import nnx

            from jaxcal.nn import checkpoints

            if self._model is not None:
                graphdef, target = checkpoints.split_model(self._model)
            else:
                graphdef, target = checkpoints.abstract_model_state(self.config)
            ready = nnx.eval_shape(
                lambda state: self._inference_network(graphdef, state, None), target
            )
            ready_graphdef, ready_state = nnx.split(ready)
            self._structure = (graphdef, target), (ready_graphdef, jax.tree.structure(ready_state))
        return self._structure

    def _inference_network(self, graphdef, target, weights):
        """The network of ``graphdef`` with ``weights`` (in name order; ``target``'s own arrays
        for ``None``), its Winograd kernels transformed."""
        from jaxcal.nn import checkpoints, models

        if weights is not None:
            target = checkpoints.state_from_arrays(
                target, dict(zip(self._names, weights, strict=True))
            )
        return models.prepare_for_inference(checkpoints.merge_model(graphdef, target))

    def _export_prepare(self, weights):
        """weights in name order -> the inference network's state leaves, exported."""
        import jax.export
        from flax import nnx

        (graphdef, target), _ = self._network_structure()

        def prepare(weights):
            network = self._inference_network(graphdef, target, weights)
            return tuple(jax.tree.leaves(nnx.split(network)[1]))

        return jax.export.export(jax.jit(prepare))(weights)

    def _export_predict(self, arguments):
        """``(inference state leaves, images)`` -> the fields of the camera (and of the spreads,
        for a network with spread heads), exported."""
        import jax.export

        _, (ready_graphdef, treedef) = self._network_structure()

        def predict(leaves, images):
            state = jax.tree.unflatten(treedef, leaves)
            camera, spreads = predict_cameras(
                ready_graphdef,
                state,
                images,
                self.net_hw,
                mirror=self._mirror,
                input_blur=self.input_blur,
            )
            cameras = (camera,) if spreads is None else (camera, spreads)
            return tuple(getattr(c, n) for c in cameras for n in PARAMETER_NAMES)

        weights, images = arguments
        specs = jax.ShapeDtypeStruct(images.shape, images.dtype)
        return jax.export.export(jax.jit(predict))(weights, specs)

    def _run(self, images) -> tuple[Camera, Camera | None]:
        arguments = (self._weights, images)
        fields = self._cached_program("predict", arguments, self._export_predict)(*arguments)
        n = len(PARAMETER_NAMES)
        spreads = Camera(*fields[n:]) if len(fields) > n else None
        return Camera(*fields[:n]), spreads

    @property
    def programs(self) -> int:
        """How many programs this predictor holds: the kernels' preparation, and a prediction
        per input shape and dtype it has seen (:attr:`traces` counts those it had to trace
        rather than read from the program cache)."""
        return len(self._programs)

    @property
    def mirror(self) -> bool:
        """Whether each prediction is averaged with the mirrored image's (fixed at construction:
        the compiled function holds it)."""
        return self._mirror

    def check_images(self, images, name: str = "images"):
        """``images`` as a ``(B, H, W, 3)`` uint8 or float32 array in [0, 1], RGB
        (:func:`jaxcal.validation.as_rgb_batch`: uint16 scaled, grey repeated); ``ValueError``
        otherwise, float values outside [0, 1] (0-255 floats) included."""
        images = as_rgb_batch(images, name)
        check_image_size(images.shape[1:3], self.net_hw, name)
        return images

    def __call__(self, images) -> Camera:
        """``images (B, H, W, 3)`` or ``(H, W, 3)``, RGB, uint8 or float in [0, 1] (uint16 and
        grey as :mod:`jaxcal.validation` says) -> :class:`Camera` with ``(B,)`` fields in the
        images' normalized convention (``(1,)`` for one image)."""
        return self.predict_checked(self.check_images(images))

    def predict_checked(self, images) -> Camera:
        """:meth:`__call__` for images :meth:`check_images` has already returned."""
        return self._run(images)[0]

    def estimate(self, images) -> tuple[Camera, Camera | None]:
        """``(camera, spreads)``: :meth:`__call__`'s camera and, for a network with spread
        heads, each parameter's calibrated scale ``s`` (the error's median is ``s ln 2``; its
        intervals and standard deviation follow with :attr:`spread_shape`,
        :mod:`jaxcal.calibration.uncertainty`) as a :class:`Camera` of ``(B,)`` fields; ``None``
        without spread heads."""
        camera, spreads = self._run(self.check_images(images))
        if spreads is None:
            return camera, None
        t = self.spread_temperature
        return camera, Camera(*(getattr(spreads, n) * t[n] for n in PARAMETER_NAMES))


def padded_batches(images, batch: int):
    """``(chunk, count)`` over ``images (N, H, W, 3)`` in order: every chunk ``batch`` long (the
    last padded with repeats of its last image, ``count`` the real ones), so that a jitted
    predictor compiles once."""
    for start in range(0, len(images), batch):
        chunk = np.asarray(images[start : start + batch])
        count = len(chunk)
        if count < batch:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], batch - count, axis=0)])
        yield chunk, count


def camera_rows(camera: Camera, count: int) -> np.ndarray:
    """The first ``count`` estimates of a batched ``camera`` as ``(count, 4)`` float64 rows in
    :data:`jaxcal.geometry.camera.PARAMETER_NAMES` order ``(f, cx, cy, lam)``."""
    return np.stack([np.asarray(getattr(camera, n), np.float64) for n in PARAMETER_NAMES], 1)[
        :count
    ]


def predict_rows(predictor, images, *, batch: int = 8, advance=None) -> np.ndarray:
    """The predictor's ``(f, cx, cy, lam)`` ``(N, 4)`` float64 for ``images (N, H, W, 3)`` of
    one size, in :func:`padded_batches`; ``advance(count)`` after each (a progress bar)."""
    rows = []
    for chunk, count in padded_batches(images, batch):
        rows.append(camera_rows(predictor(chunk), count))
        if advance is not None:
            advance(count)
    return np.concatenate(rows) if rows else np.zeros((0, 4))


def average_cameras(cameras) -> Camera:
    """One :class:`Camera` from several estimates of the same images: ``f`` their geometric
    mean (its errors are relative), ``cx``, ``cy`` and ``lam`` their arithmetic means."""
    fields = {name: jnp.stack([getattr(c, name) for c in cameras]) for name in PARAMETER_NAMES}
    return Camera(
        jnp.exp(jnp.mean(jnp.log(fields["f"]), axis=0)),
        *(jnp.mean(fields[name], axis=0) for name in ("cx", "cy", "lam")),
    )


class EnsemblePredictor:
    """Several :class:`Predictor` of one input aspect, their estimates averaged
    (:func:`average_cameras`); used like one. Networks that see the image differently (another
    input size) err differently, and the average errs less: the shipped file and its 96 x 288
    fine-tune read the synthetic KITTI-like `f` to 0.069 together, 0.076 and 0.073 apart
    (experiments/calibration/README.md, "Ensembles").

    Attributes are the first member's (``config``, ``net_hw``, ``input_blur``, ``mirror``) but
    ``checkpoint``, ``members`` and ``trained_focal_range`` (the members' common range)."""

    def __init__(self, members, checkpoint: str):
        members = list(members)
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two members, got {len(members)}")
        aspects = {round(m.net_hw[1] / m.net_hw[0], 6) for m in members}
        if len(aspects) > 1:
            sizes = ", ".join(f"{m.net_hw[1]}x{m.net_hw[0]}" for m in members)
            raise ValueError(f"{checkpoint}: ensemble members see different aspects ({sizes})")
        self.members = members
        self.checkpoint = checkpoint
        first = members[0]
        self.config, self.net_hw, self.input_blur = first.config, first.net_hw, first.input_blur
        lows, highs = zip(*(m.trained_focal_range for m in members), strict=True)
        self.trained_focal_range = (max(lows), min(highs))

    @property
    def mirror(self) -> bool:
        return self.members[0].mirror

    @property
    def traces(self) -> int:
        return sum(member.traces for member in self.members)

    @property
    def programs(self) -> int:
        return sum(member.programs for member in self.members)

    def check_images(self, images, name: str = "images"):
        return self.members[0].check_images(images, name)

    def __call__(self, images) -> Camera:
        images = self.check_images(images)  # once: the members share the check
        return average_cameras([member.predict_checked(images) for member in self.members])


def trained_focal_range(config: dict) -> tuple[float, float]:
    """The normalized ``f`` a training ``config``'s synthetic cameras were drawn from: its
    ``synthesis_ranges``, else (checkpoints from before they existed) its ``ranges``."""
    ranges = dict(config.get("synthesis_ranges") or config["ranges"])
    low, high = ranges["f"]
    return float(low), float(high)


def focal_edge(f: float, focal_range: tuple[float, float], margin: float = FOCAL_EDGE_MARGIN):
    """``"wide"`` or ``"narrow"`` where ``f`` is within ``margin`` (relative) of, or beyond, that
    end of ``focal_range``; ``None`` inside it."""
    low, high = focal_range
    if f <= low * (1.0 + margin):
        return "wide"
    if f >= high / (1.0 + margin):
        return "narrow"
    return None


def network_layout(config: dict) -> dict[str, tuple]:
    """``{name: shape}`` of the arrays the network of a training ``config`` holds, as a model
    file stores them: from the program cache, else from the network built without allocating
    (:func:`jaxcal.nn.checkpoints.abstract_model_state`) and kept there."""
    key = program_cache.entry_key({"layout_of": config})
    cached = program_cache.load_json(key)
    if isinstance(cached, dict):
        return {name: tuple(shape) for name, shape in cached.items()}
    from jaxcal.nn import checkpoints

    layout = checkpoints.state_layout(checkpoints.abstract_model_state(config)[1])
    program_cache.store_json(key, {name: list(shape) for name, shape in layout.items()})
    return layout


def load_predictor(checkpoint=None, *, mirror: bool = True) -> Predictor | EnsemblePredictor:
    """A :class:`Predictor` from a training workdir, an orbax checkpoint or an exported
    ``.safetensors`` model (an :class:`EnsemblePredictor` from an ensemble file,
    ``python -m jaxcal.nn.checkpoints ensemble``); ``None`` loads the model shipped in the package.
    ``mirror`` (default) averages each prediction with the mirrored image's
    (:func:`mirror_averaged`: lower ``lam`` and ``f`` errors for the shipped model,
    experiments/calibration/README.md) at twice the network's work; ``False`` gives the network
    alone.

    The predictor takes RGB images (``cv2.imread`` gives BGR: convert first), ``uint8`` or
    float in ``[0, 1]``; anything else is a ``ValueError`` before the network runs."""
    from jaxcal.nn import model_file

    if checkpoint is None:
        if not DEFAULT_CHECKPOINT.is_file():
            raise ValueError(
                f"no model is shipped at {DEFAULT_CHECKPOINT}: train one with "
                "`python -m jaxcal.train` and pass its workdir as the checkpoint "
                "(--checkpoint DIR)"
            )
        checkpoint = DEFAULT_CHECKPOINT
    if pathlib.Path(checkpoint).is_file():
        loaded = []
        for tensors, config, where in model_file.read_members(checkpoint):
            model_file.check_layout(tensors, network_layout(config), where)
            loaded.append((tensors, config))
    else:
        from jaxcal.nn.checkpoints import load_models_for_inference

        loaded = load_models_for_inference(checkpoint)
    measurements = model_file.read_measurements(checkpoint)
    members = [
        Predictor(network, config, str(checkpoint), mirror=mirror, measurements=measurements)
        for network, config in loaded
    ]
    return members[0] if len(members) == 1 else EnsemblePredictor(members, str(checkpoint))


# ---- sequences ---------------------------------------------------------------------------


def huber_location(values: np.ndarray, *, c: float = HUBER_C, iterations: int = 50) -> float:
    """Huber's M-estimate of location: IRLS from the median, scale fixed at the normalized MAD.

    Values within ``c`` robust standard deviations of the estimate count fully, farther ones
    with weight ``c sigma / |residual|``: the mean's efficiency on clean data, the median's
    resistance to the odd frame (a tunnel, a bridge, the bonnet filling the view)."""
    values = np.asarray(values, np.float64)
    location = float(np.median(values))
    scale = MAD_TO_STD * float(np.median(np.abs(values - location)))
    if scale == 0.0:
        return location
    for _ in range(iterations):
        residual = np.abs(values - location)
        weights = np.minimum(1.0, c * scale / np.maximum(residual, 1e-300))
        updated = float(np.sum(weights * values) / np.sum(weights))
        if abs(updated - location) <= 1e-12 * max(1.0, abs(location)):
            return updated
        location = updated
    return location


def spread(values: np.ndarray) -> dict:
    """How much the per-frame estimates vary: standard deviation, normalized MAD, the 10th and
    90th percentiles."""
    values = np.asarray(values, np.float64)
    median = np.median(values)
    return {
        "std": float(np.std(values)),
        "mad": float(MAD_TO_STD * np.median(np.abs(values - median))),
        "p10": float(np.percentile(values, 10)),
        "p90": float(np.percentile(values, 90)),
    }


_AGGREGATED = (*PARAMETER_NAMES, "k_diag")
_ESTIMATORS = {"median": lambda v: float(np.median(v)), "huber": huber_location}


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """The value at which the cumulative weight (values sorted) first reaches half the total;
    where it lands exactly on half, the mean of that value and the next (so that equal weights
    give ``np.median``)."""
    order = np.argsort(values)
    values, weights = np.asarray(values, np.float64)[order], np.asarray(weights)[order]
    cumulative = np.cumsum(weights) / np.sum(weights)
    below = int(np.searchsorted(cumulative, 0.5))
    if np.isclose(cumulative[below], 0.5) and below + 1 < len(values):
        return float(0.5 * (values[below] + values[below + 1]))
    return float(values[below])


def frame_weights(records: list[dict], name: str) -> np.ndarray | None:
    """Inverse-variance weights ``1 / std^2`` of parameter ``name`` over ``records`` where every
    one carries its standard deviation (a network with spread heads), else ``None``."""
    stds = [(r.get("std") or {}).get(name) for r in records]
    if any(v is None or not v > 0 for v in stds):
        return None
    return 1.0 / np.square(np.asarray(stds, np.float64))


def aggregate_records(
    records: list[dict], *, first: int = SEQUENCE_FRAMES, method: str = "median"
) -> dict:
    """One calibration for a sequence from its per-frame records (the JSON ``images`` entries).

    The paper's estimate is the per-parameter median over the first ``first`` frames; the Huber
    M-estimate over the same frames is reported beside it, with each parameter's
    :func:`spread`. ``method`` ("median" | "huber") chooses which one is the aggregate itself;
    the other is its ``alternative``.
    A parameter unknown (``None``) in any frame stays unknown. Returns the JSON ``aggregate``."""
    from jaxcal.calibration.export import calibration_record

    if method not in _ESTIMATORS:
        raise ValueError(f"aggregate method must be one of {sorted(_ESTIMATORS)}, got {method!r}")
    if not records:
        raise ValueError("no frames to aggregate")
    used = records[: max(1, first)]
    hw = (used[0]["height"], used[0]["width"])
    for record in used:
        if (record["height"], record["width"]) != hw:
            raise ValueError(
                f"{record.get('path', 'a frame')}: {record['width']}x{record['height']} pixels, "
                f"the first frame {hw[1]}x{hw[0]}: a sequence needs frames of one size"
            )
    columns = {}
    for name in _AGGREGATED:
        values = [r.get(name) for r in used]
        if all(v is not None for v in values):
            columns[name] = np.asarray(values, np.float64)
        elif name != "k_diag":
            columns[name] = None

    weights = {n: frame_weights(used, n) for n in PARAMETER_NAMES}

    def estimate(estimator_name):
        def one(name, v):
            if v is None:
                return None
            if estimator_name == "median" and weights.get(name) is not None:
                return weighted_median(v, weights[name])
            return _ESTIMATORS[estimator_name](v)

        values = {n: one(n, v) for n, v in columns.items()}
        extra = {"k_diag": values.pop("k_diag")} if "k_diag" in values else {}
        return calibration_record(hw, **values, **extra)

    other = "huber" if method == "median" else "median"
    aggregate = {"method": method, "n": len(used), **estimate(method)}
    aggregate["spread"] = {n: spread(v) for n, v in columns.items() if v is not None}
    if all(w is not None for w in weights.values()):
        # The frames of one video share their camera and most of their scene, so their errors
        # do not average out: the aggregate keeps a typical frame's standard deviation.
        aggregate["weighted_by"] = "1 / std^2 of each frame (the network's own spreads)"
        for key in ("std", "interval90"):
            if all(key in r for r in used):
                aggregate[key] = {
                    n: float(np.median([r[key][n] for r in used])) for n in PARAMETER_NAMES
                }
    alternative = estimate(other)
    del alternative["width"], alternative["height"]
    aggregate["alternative"] = {"method": other, **alternative}
    return aggregate
