"""Training configurations: one frozen dataclass and its named presets.

``paper`` is the paper's recipe (Sec. IV-C); ``cpu`` is what trains a useful model in about two
hours on two CPU cores; ``smoke`` runs end to end in well under two minutes (CI). Sizes are
``hw = (height, width)``. A run writes its resolved config (``dataclasses.asdict`` plus the exact
command line) into its workdir and every checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math

from jaxcal.nn import models
from jaxcal.synthesis.augment import AugmentConfig
from jaxcal.synthesis.resolution import MAX_INPUT_BLUR_PX
from jaxcal.synthesis.synth import CAMERA_DRAWS, KITTI_HW

# The paper's synthesis ranges (DESIGN.md), in the normalized convention of the output image, as
# hashable (name, (low, high)) pairs for the frozen config.
PAPER_RANGES = tuple(models.PAPER_RANGES.items())
REAL_SOURCE_KINDS = ("panoramas", "photos")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run.

    One *epoch* is ``synthetic_per_source`` synthetic images per source image (the paper draws 10
    per KITTI frame, about 300K images, and trains 6 epochs). Images are synthesized on the fly,
    so each pass over the sources draws fresh cameras: ``variants`` is how many of a step's
    ``batch_size`` images share one source image (1 = every image from a different source)."""

    preset: str = "paper"
    model: str = "deepsup"  # deepsup | multitask
    width: int = 64  # ResNet base width (64 = ResNet-34 proper)
    stage_sizes: tuple[int, ...] = (3, 4, 6, 3)  # ResNet-34; fewer blocks only for fast tests
    head_features: int | None = None  # channels of the heads' 3x3 convs (None: the layer3 width)
    compute_dtype: str = "float32"  # float32 | bfloat16 (parameters stay float32)
    init: str | None = None  # torchvision:PATH (the backbone) | jaxcal:PATH (the network)
    image_hw: tuple[int, int] = (320, 960)  # network input
    source_hw: tuple[int, int] = KITTI_HW  # calibrated source images fed to the synthesis
    # Focal length f_px / W of the rendered streets sources, every split (None: KITTI's 0.58).
    # Wider sources make more of the paper's (f, lam) box feasible (jaxcal.synthesis.synth).
    source_focal: float | None = None
    # Render the streets sources at this multiple of source_hw and area-average them down, every
    # split (jaxcal.data.streets): more rays a pixel than the renderer's two, as a lens and a
    # sensor integrate.
    source_render_scale: int = 1
    # The heads' output ranges (their centres and widths scale the regressed offsets,
    # jaxcal.nn.models)
    # and the loss's units; the synthesis draws cameras from them unless synthesis_ranges is set.
    ranges: tuple = PAPER_RANGES
    # Where the synthesis draws cameras (None: ranges). Separate, so that a network can be
    # fine-tuned on a wider box (--focal-range) without changing what its outputs mean.
    synthesis_ranges: tuple | None = None
    # Which of lam and f the synthesis draws uniformly first
    # (jaxcal.synthesis.synth.sample_cameras):
    # lam_first keeps lam uniform and thins f where strong distortion does not fit (low f, wide
    # cameras); f_first keeps f uniform and thins the strongest lam instead.
    camera_draw: str = "lam_first"
    # Warp at this multiple of image_hw and box-filter down (jaxcal.synthesis.synth.synthesize):
    # training
    # images antialiased as the predictor's area resize makes every input (1: the paper's warp).
    supersample: int = 1
    # Blur every network input, in training, validation and at inference alike, to this total
    # Gaussian sigma in network pixels, each by what it lacks (jaxcal.synthesis.resolution): a
    # narrow
    # camera's magnified source and a photograph's crisp pixels then look alike (0: off).
    input_blur: float = 0.0
    # Mirror this fraction of the training images left-right, cx following (jaxcal.synthesis.synth.
    # random_mirror; the paper: none). Validation images are never mirrored.
    mirror: float = 0.0
    distortion_target: str = "lam"  # lam | lam_image: what the distortion head regresses (models)
    data: str = "streets"  # streets | kitti:DIR | folder:DIR
    source_records: int | None = None  # use only the first N training sources (None: all)
    source_options: tuple = ()  # (name, value) pairs for the training split's make_source
    # Add one hand-held view (jaxcal.scenes viewpoint "handheld": any heading, tilted) of each of
    # the first N training scenes after the driving views (streets data; 0: driving views only).
    # A network that has seen only dash-camera views reads f from the street's perspective.
    handheld_scenes: int = 0
    # Add one indoor view (viewpoint "indoor": inside a furnished room, jaxcal.scenes.rooms) of
    # the room of each of the first N training seeds after those (0: none). Streets alone leave
    # a photograph of a room without any view like it.
    indoor_scenes: int = 0
    # Add one view from above (viewpoint "overlook": 4-60 m over a street, looking down) of
    # each of the first N training scenes after those (0: none). From the street, whole
    # buildings fill only a wide view; from above or afar, as in a landmark's photograph, a
    # narrow one.
    overlook_scenes: int = 0
    # Real imagery after all rendered views (training split only): data source specs,
    # "panoramas:DIR" (jaxcal.data.panoramas: views of DIR/train/*) or "photos:DIR" (every scene
    # folder of DIR/train/ with its calibration file, jaxcal.data.folder), each view then
    # distorted on device as the rendered ones are.
    real_sources: tuple = ()
    panorama_views: int = 32  # views cut from each training panorama
    # The network also predicts a Laplace scale per parameter (jaxcal.nn.models, "Spreads"), fitted
    # by its negative log-likelihood at this weight beside the values' L1 (jaxcal.training.train).
    spread: bool = False
    spread_weight: float = 0.25
    batch_size: int = 40  # synthetic images per step, over all devices and hosts
    variants: int = 1
    synthetic_per_source: int = 10
    epochs: float = 6.0
    max_steps: int | None = None  # overrides epochs when set
    learning_rate: float = 1e-3
    lr_schedule: str = "constant"  # constant | cosine (to 0 at the last step)
    warmup_steps: int = 0
    loss_scale: str = "range"  # range: L1 in units of each parameter's range width | none
    seed: int = 0
    val_images: int = 200  # fixed held-out synthetic set from the val split
    val_every_steps: int = 0  # 0: once per epoch (and at the end)
    log_every_steps: int = 10
    checkpoint_every_steps: int = 500
    keep_checkpoints: int = 3
    loader_workers: int = 0
    cache_sources: bool = False  # keep decoded training sources in memory (data.loader)
    # Photometric domain randomization after the synthesis, training images only
    # (jaxcal.synthesis.augment;
    # the paper had none: its sources were real photographs already).
    augment: AugmentConfig = AugmentConfig.none()

    @property
    def sources_per_step(self) -> int:
        return self.batch_size // self.variants

    def ranges_dict(self) -> dict[str, tuple[float, float]]:
        return {name: tuple(bounds) for name, bounds in self.ranges}

    def synthesis_ranges_dict(self) -> dict[str, tuple[float, float]]:
        ranges = self.ranges if self.synthesis_ranges is None else self.synthesis_ranges
        return {name: tuple(bounds) for name, bounds in ranges}

    def steps_per_epoch(self, num_sources: int) -> int:
        return max(1, math.ceil(num_sources * self.synthetic_per_source / self.batch_size))

    def total_steps(self, num_sources: int) -> int:
        if self.max_steps is not None:
            return self.max_steps
        return max(1, math.ceil(self.epochs * self.steps_per_epoch(num_sources)))

    def extra_viewpoint_scenes(self, *, nonzero: bool = True) -> list[tuple[str, int]]:
        """``(viewpoint, scenes)`` of the views added after the driving ones, in order."""
        pairs = [
            ("handheld", self.handheld_scenes),
            ("indoor", self.indoor_scenes),
            ("overlook", self.overlook_scenes),
        ]
        return [(name, n) for name, n in pairs if n or not nonzero]

    def validate(self) -> TrainConfig:
        """Raise ``ValueError`` on an inconsistent configuration."""
        if self.model not in ("deepsup", "multitask"):
            raise ValueError(f"model must be deepsup or multitask, got {self.model!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"compute_dtype must be float32 or bfloat16, got {self.compute_dtype}")
        if any(v % 32 for v in self.image_hw):
            raise ValueError(
                f"image_hw must be multiples of 32 (stride of layer4), got {self.image_hw}"
            )
        if self.batch_size < 1 or self.variants < 1 or self.batch_size % self.variants:
            raise ValueError(
                f"batch_size ({self.batch_size}) must be a positive multiple of variants "
                f"({self.variants})"
            )
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be constant or cosine, got {self.lr_schedule!r}")
        if self.loss_scale not in ("range", "none"):
            raise ValueError(f"loss_scale must be range or none, got {self.loss_scale!r}")
        if len(self.stage_sizes) != 4 or min(self.stage_sizes) < 1:
            raise ValueError(f"stage_sizes must be 4 positive block counts, got {self.stage_sizes}")
        if self.distortion_target not in models.DISTORTION_TARGETS:
            raise ValueError(
                f"distortion_target must be one of {models.DISTORTION_TARGETS}, "
                f"got {self.distortion_target!r}"
            )
        if self.source_focal is not None and not 0.05 <= self.source_focal <= 5.0:
            raise ValueError(f"source_focal must be in [0.05, 5], not {self.source_focal}")
        if self.source_focal is not None and self.data != "streets":
            raise ValueError(
                f"source_focal applies to rendered streets only, not {self.data!r} "
                "(--set source_focal=null)"
            )
        if not 1 <= self.source_render_scale <= 4:
            raise ValueError(
                f"source_render_scale must be an integer in [1, 4], got {self.source_render_scale}"
            )
        if self.source_render_scale != 1 and self.data != "streets":
            raise ValueError(
                f"source_render_scale applies to rendered streets only, not {self.data!r}"
            )
        for name, count in self.extra_viewpoint_scenes(nonzero=False):
            if count < 0:
                raise ValueError(f"{name}_scenes must be >= 0, got {count}")
            if count and self.data != "streets":
                raise ValueError(
                    f"{name}_scenes applies to rendered streets only, not {self.data!r}"
                )
        if not 1 <= self.supersample <= 8:
            raise ValueError(f"supersample must be an integer in [1, 8], got {self.supersample}")
        if not 0.0 <= self.input_blur <= MAX_INPUT_BLUR_PX:
            raise ValueError(
                f"input_blur must be in [0, {MAX_INPUT_BLUR_PX}] pixels, got {self.input_blur}"
            )
        if not 0.0 <= self.mirror <= 1.0:
            raise ValueError(f"mirror must be a probability in [0, 1], got {self.mirror}")
        if self.camera_draw not in CAMERA_DRAWS:
            names = " or ".join(CAMERA_DRAWS)
            raise ValueError(f"camera_draw must be {names}, got {self.camera_draw!r}")
        if self.camera_draw == "f_first" and self.synthesis_ranges_dict()["lam"][1] > 0:
            raise ValueError("camera_draw f_first needs barrel synthesis ranges (lam <= 0)")
        for label, ranges in (("ranges", self.ranges), ("synthesis_ranges", self.synthesis_ranges)):
            _check_ranges(label, ranges)
        if self.width < 1 or self.val_images < 1:
            raise ValueError("width and val_images must be positive")
        for spec in self.real_sources:
            if str(spec).partition(":")[0] not in REAL_SOURCE_KINDS or ":" not in str(spec):
                raise ValueError(
                    f"real_sources entries must be 'panoramas:DIR' or 'photos:DIR', got {spec!r}"
                )
        if self.panorama_views < 1:
            raise ValueError(f"panorama_views must be >= 1, got {self.panorama_views}")
        if not self.spread_weight >= 0:
            raise ValueError(f"spread_weight must be >= 0, got {self.spread_weight}")
        return self

    def to_json_dict(self) -> dict:
        """A JSON-able dict (tuples become lists; ``config_from_dict`` inverts it)."""
        return dataclasses.asdict(self)


def _check_ranges(label: str, ranges: tuple | None) -> None:
    """``ranges`` must give ``low < high`` for each of the four parameters (``None`` passes)."""
    if ranges is None:
        return
    bounds = dict(ranges)
    if sorted(bounds) != sorted(models.PAPER_RANGES):
        raise ValueError(f"{label} must name {sorted(models.PAPER_RANGES)}, got {sorted(bounds)}")
    for name, (low, high) in bounds.items():
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ValueError(f"{label}: {name} needs finite low < high, got ({low}, {high})")
    if bounds["f"][0] <= 0:
        raise ValueError(f"{label}: f must be positive, got {bounds['f']}")


def with_focal_range(config: TrainConfig, low: float, high: float) -> TrainConfig:
    """``config`` drawing its synthetic cameras' ``f`` from ``[low, high]``, the rest of
    ``synthesis_ranges`` (or ``ranges``) unchanged."""
    ranges = {**config.synthesis_ranges_dict(), "f": (float(low), float(high))}
    return dataclasses.replace(config, synthesis_ranges=tuple(ranges.items()))


def with_train_scenes(config: TrainConfig, n_scenes: int) -> TrainConfig:
    """``config`` training on the first ``n_scenes`` street scenes of the train split (more
    scenes, not more views of the same ones: a network that has seen each scene many times
    learns the scenes' street widths and building heights along with the lens)."""
    from jaxcal.data.streets import split_seeds

    if config.data.split(":", 1)[0] != "streets":
        raise ValueError(f"scenes apply to --data streets, not {config.data!r}")
    split_seeds("train", int(n_scenes))  # the split's own bounds check
    options = {**dict(config.source_options), "n_scenes": int(n_scenes)}
    return dataclasses.replace(config, source_options=tuple(options.items()))


def with_overrides(config: TrainConfig, items) -> TrainConfig:
    """``config`` with each ``"FIELD=VALUE"`` of ``items`` applied in order (``python -m
    jaxcal.train --set``): ``VALUE`` parsed as JSON, else taken as a string; ``augment.NAME``
    sets one :class:`AugmentConfig` field, ``augment=none`` and ``augment=default`` the whole of
    it. A field that does not exist, or a value it cannot take, raises ``ValueError``."""
    if not items:
        return config
    values = config.to_json_dict()
    augment_fields = {f.name for f in dataclasses.fields(AugmentConfig)}
    for item in items:
        key, sep, raw = str(item).partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if key == "augment" and value in ("none", "default"):
            chosen = AugmentConfig.none() if value == "none" else AugmentConfig()
            values["augment"] = chosen.to_json_dict()
        elif key.startswith("augment.") and key[len("augment.") :] in augment_fields:
            values["augment"] = {**values["augment"], key[len("augment.") :]: value}
        elif key in values and key != "preset":
            values[key] = value
        else:
            raise ValueError(f"--set {key}: not a TrainConfig field (jaxcal.training.configs)")
    try:
        return config_from_dict(values).validate()
    except (TypeError, ValueError) as error:
        raise ValueError(f"--set: {error}") from None


def config_from_dict(values: dict) -> TrainConfig:
    """Inverse of :meth:`TrainConfig.to_json_dict`; unknown keys raise ``ValueError``."""
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise ValueError(f"unknown config keys {unknown}")
    values = dict(values)
    for name in ("image_hw", "source_hw", "stage_sizes"):
        if name in values:
            values[name] = tuple(int(v) for v in values[name])
    if "real_sources" in values:
        values["real_sources"] = tuple(str(v) for v in values["real_sources"])
    if "source_options" in values:
        values["source_options"] = tuple((str(k), v) for k, v in values["source_options"])
    if isinstance(values.get("augment"), dict):
        values["augment"] = AugmentConfig.from_dict(values["augment"])
    for name in ("ranges", "synthesis_ranges"):
        if values.get(name) is not None:
            values[name] = tuple((str(n), (float(lo), float(hi))) for n, (lo, hi) in values[name])
    return TrainConfig(**values)


PRESETS = {
    # Zhuang et al. 2019, Sec. IV-C: 320x960, batch 40, Adam 1e-3, L1 weight 1.0 per parameter,
    # 6 epochs of 10 synthetic images per source image.
    "paper": TrainConfig(preset="paper"),
    # Two CPU cores, about an hour from scratch: ResNet-34's depth at a quarter width (16) on
    # 64x192 inputs (1:3, KITTI's aspect), the lam / f^2 distortion target, sources rendered at
    # 110 degrees across so that most of the paper's camera box is feasible; how it was chosen
    # and what it reaches: docs/history.md, "The cpu preset".
    "cpu": TrainConfig(
        preset="cpu",
        width=16,
        image_hw=(64, 192),
        source_hw=(320, 830),
        source_focal=0.35,
        distortion_target="lam_image",
        source_options=(("n_scenes", 1000), ("views_per_scene", 2)),
        batch_size=32,
        variants=2,
        epochs=14.0,
        learning_rate=1e-3,
        lr_schedule="cosine",
        warmup_steps=200,
        val_images=200,
        checkpoint_every_steps=250,
        augment=AugmentConfig(),
    ),
    # End to end in well under two minutes: a tiny network on tiny images.
    "smoke": TrainConfig(
        preset="smoke",
        width=8,
        head_features=16,
        image_hw=(64, 192),
        source_hw=(94, 310),
        source_records=16,
        batch_size=8,
        variants=2,
        max_steps=12,
        val_images=16,
        val_every_steps=6,
        log_every_steps=2,
        checkpoint_every_steps=6,
    ),
}


def preset(name: str, **overrides) -> TrainConfig:
    """The preset ``name`` with ``overrides`` applied and validated."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return dataclasses.replace(PRESETS[name], **overrides).validate()
