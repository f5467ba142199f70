"""The command line of ``python -m jaxcal.train``, importable without jax.

Building the parser needs only the names of the presets and choices, kept here as plain tuples
(``tests/test_train.py`` checks them against :mod:`jaxcal.training.configs`,
:mod:`jaxcal.nn.models` and :mod:`jaxcal.synthesis.synth`), so ``--help`` and a bad argument answer
before jax and flax load.
"""

from __future__ import annotations

import argparse

# The names in jaxcal.training.configs.PRESETS, jaxcal.nn.models.DISTORTION_TARGETS and
# jaxcal.synthesis.synth.CAMERA_DRAWS; those modules import jax.
PRESET_NAMES = ("cpu", "paper", "smoke")
MODELS = ("deepsup", "multitask")
DISTORTION_TARGETS = ("lam", "lam_image")
CAMERA_DRAWS = ("lam_first", "f_first")


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``python -m jaxcal.train``."""
    parser = argparse.ArgumentParser(
        prog="python -m jaxcal.train",
        description="Train the single-image calibration network (DeepSup or MultiTask).",
    )
    parser.add_argument("--preset", choices=sorted(PRESET_NAMES), default="cpu")
    parser.add_argument(
        "--recipe",
        help="a JSON file of TrainConfig fields over its 'preset' (experiments/recipes): the "
        "run's configuration as data; the flags below override it",
    )
    parser.add_argument("--data", help="streets (default) | kitti:DIR | folder:DIR")
    parser.add_argument("--model", choices=MODELS)
    parser.add_argument("--workdir", help="default: runs/PRESET-MODEL")
    parser.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    parser.add_argument(
        "--init",
        help="torchvision:PATH (a .pth or .safetensors ResNet-34: the backbone) | jaxcal:PATH "
        "(a workdir, checkpoint or exported model of the same network: all of it)",
    )
    parser.add_argument("--steps", type=int, dest="max_steps", help="stop after this many steps")
    parser.add_argument("--epochs", type=float)
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--variants", type=int, help="synthetic images per source per step")
    parser.add_argument("--lr", type=float, dest="learning_rate")
    parser.add_argument("--width", type=int, help="ResNet base width (64 = ResNet-34)")
    parser.add_argument("--image-hw", type=int, nargs=2, metavar=("H", "W"), help="network input")
    parser.add_argument(
        "--source-hw", type=int, nargs=2, metavar=("H", "W"), help="source images are fit to this"
    )
    parser.add_argument(
        "--stage-sizes", type=int, nargs=4, metavar="N",
        help="ResNet blocks per stage (3 4 6 3 = ResNet-34; fewer only for quick tests)",
    )  # fmt: skip
    parser.add_argument("--compute-dtype", choices=("float32", "bfloat16"))
    parser.add_argument(
        "--distortion-target",
        choices=DISTORTION_TARGETS,
        help="what the distortion head regresses (jaxcal.nn.models)",
    )
    parser.add_argument("--source-focal", type=float, help="f_px / W of rendered sources")
    parser.add_argument(
        "--source-render-scale", type=int, help="render sources this much larger, area-average down"
    )
    parser.add_argument(
        "--cache-sources",
        action="store_true",
        default=None,
        help="keep the decoded training sources in memory (large sources decode slowly)",
    )
    parser.add_argument(
        "--supersample", type=int, help="warp at this multiple of the input size, box-filter down"
    )
    parser.add_argument(
        "--input-blur",
        type=float,
        metavar="SIGMA",
        help="blur every network input to this Gaussian sigma in pixels, in training and at "
        "inference (jaxcal.synthesis.resolution; default 0: off)",
    )
    parser.add_argument(
        "--mirror",
        type=float,
        metavar="P",
        help="mirror this fraction of the training images left-right (cx follows)",
    )
    parser.add_argument(
        "--focal-range",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        help="draw the synthetic cameras' f from [LOW, HIGH] (default: the heads' range)",
    )
    parser.add_argument(
        "--camera-draw",
        choices=CAMERA_DRAWS,
        help="which of lam and f the synthetic cameras draw uniformly first (default: lam_first)",
    )
    parser.add_argument(
        "--scenes",
        type=int,
        help="street scenes in the training split (streets data; default: the preset's)",
    )
    parser.add_argument(
        "--handheld-scenes",
        type=int,
        metavar="N",
        help="add one hand-held view (any heading, tilted) of each of the first N training "
        "scenes to the driving views (streets data)",
    )
    parser.add_argument(
        "--indoor-scenes",
        type=int,
        metavar="N",
        help="add one indoor view (inside a furnished room) of the room of each of the first N "
        "training seeds after the driving and hand-held views (streets data)",
    )
    parser.add_argument(
        "--overlook-scenes",
        type=int,
        metavar="N",
        help="add one view from above (4-60 m over a street, looking down) of each of the "
        "first N training scenes after the driving, hand-held and indoor views (streets data)",
    )
    parser.add_argument(
        "--real-source",
        action="append",
        dest="real_sources",
        metavar="KIND:DIR",
        help="add real imagery to the training split: panoramas:DIR (equirectangular "
        "panoramas in DIR/train) or photos:DIR (calibrated scene folders in DIR/train); "
        "repeatable",
    )
    parser.add_argument("--panorama-views", type=int, help="views cut from each panorama")
    parser.add_argument(
        "--spread",
        action="store_true",
        default=None,
        help="also predict a Laplace scale per parameter (its uncertainty)",
    )
    parser.add_argument("--seed", type=int)
    parser.add_argument("--source-records", type=int, help="train on the first N sources")
    parser.add_argument("--val-images", type=int)
    parser.add_argument("--val-every", type=int, dest="val_every_steps")
    parser.add_argument("--checkpoint-every", type=int, dest="checkpoint_every_steps")
    parser.add_argument("--log-every", type=int, dest="log_every_steps")
    parser.add_argument("--workers", type=int, dest="loader_workers")
    parser.add_argument(
        "--augment",
        choices=("none", "default"),
        dest="augment_mode",
        help="photometric domain randomization of training images (default: the preset's)",
    )
    parser.add_argument(
        "--sharpen",
        type=float,
        metavar="P",
        help="unsharp-mask this fraction of the training images (jaxcal.synthesis.augment "
        "p_sharpen, on top of --augment; default: the preset's)",
    )
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="multi-host: jax.distributed.initialize() (cluster auto-detection, or the three "
        "flags below)",
    )
    parser.add_argument("--coordinator", help="with --distributed: HOST:PORT of process 0")
    parser.add_argument("--num-processes", type=int, help="with --distributed")
    parser.add_argument("--process-id", type=int, help="with --distributed")
    parser.add_argument("--no-progress", action="store_true", help="log lines instead of a bar")
    return parser


def parse_args(argv=None) -> argparse.Namespace:
    """The arguments of ``python -m jaxcal.train`` (``sys.argv`` when ``argv`` is None)."""
    return build_parser().parse_args(argv)
