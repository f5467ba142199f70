"""The command line of ``python -m jaxcal.train``, importable without jax.

A run is a preset or a recipe (``experiments/recipes/*.json``: TrainConfig fields over a preset)
with a few overrides: ``--set FIELD=VALUE`` for any field, and the flags that every run varies.
Building the parser needs only the names of the presets and models, kept here as plain tuples
(``tests/test_train.py`` checks them against :mod:`jaxcal.training.configs` and
:mod:`jaxcal.nn.models`), so ``--help`` and a bad argument answer before jax and flax load.
"""

from __future__ import annotations

import argparse

# The names in jaxcal.training.configs.PRESETS and jaxcal.nn.models.MODELS; those modules import
# jax.
PRESET_NAMES = ("cpu", "paper", "smoke")
MODELS = ("deepsup", "multitask")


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
        "run's configuration as data; --set and the flags below override it",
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
    parser.add_argument("--seed", type=int)
    parser.add_argument(
        "--set",
        action="append",
        dest="overrides",
        default=[],
        metavar="FIELD=VALUE",
        help="replace one TrainConfig field of the recipe or preset (VALUE as JSON, or a bare "
        "string): --set learning_rate=2e-4 --set image_hw=[96,288] --set augment.p_jpeg=0.3 "
        "--set augment=none; repeatable",
    )
    parser.add_argument(
        "--focal-range",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        help="draw the synthetic cameras' f from [LOW, HIGH] (default: the heads' range)",
    )
    parser.add_argument(
        "--scenes",
        type=int,
        help="street scenes in the training split (streets data; default: the preset's)",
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
