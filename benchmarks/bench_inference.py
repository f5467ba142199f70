"""Inference latency: ``jaxcal.load_predictor`` against PyTorch eager on the same network.

The network is the paper's DeepSup at its input size, 320x960: ResNet-34 (width 64) with the
principal-point head on ``layer3`` and the focal/distortion head on ``layer4``. The PyTorch twin
is written here (the backbone from ``jaxcal.nn.torch_convert.torch_resnet34``, the heads below) and
receives the Flax model's weights, so both compute the same function; the run checks that their
outputs agree before timing anything.

Figures, in one run on the same machine (CPU):
- warm latency in ms per image at batch 1 and 16, input 320x960 ``uint8`` (the predictor's crop
  and resize are then the identity; the uint8 -> float conversion is timed on both sides), the
  contenders called in turns so that a change in the machine's load hits all alike;
- the same for jaxcal at the KITTI size 375x1242 (crop to 1:3 and area resize included);
- compile time of each batch size (first call minus a warm call);
- first prediction in a fresh process: load the checkpoint file, compile and predict one image
  (imports timed apart), and the same again with XLA's compilation cache filled (what a second
  run of ``python -m jaxcal.calibrate`` sees).

PyTorch runs eagerly under ``torch.inference_mode`` with as many threads as cores, in
``channels_last`` and in NCHW; the faster of the two is the reference. The last line of output
is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from jaxcal.calibration import inference
from jaxcal.nn import checkpoints
from jaxcal.training import configs

NET_HW = (320, 960)
KITTI_HW = (375, 1242)


# ---- the models ---------------------------------------------------------------------------


def paper_model(seed: int = 0):
    """The paper preset's DeepSup, randomly initialized, with BatchNorm scales, offsets and
    statistics drawn at random too (as after training; the initial ones make every residual
    branch vanish, and a comparison of the two frameworks would then test little)."""
    config = configs.preset("paper").to_json_dict()
    graphdef, state = checkpoints.split_model(checkpoints.create_model_from_config(config))
    rng = np.random.default_rng(seed)

    def perturb(path, value):
        name = checkpoints._path_name(path)
        if name.endswith(("scale", "var")):
            return rng.uniform(0.3, 0.8, value.shape).astype(np.float32)
        if name.endswith(("bias", "mean")):
            return rng.normal(0.0, 0.1, value.shape).astype(np.float32)
        return np.asarray(value)

    state = jax.tree_util.tree_map_with_path(perturb, state)
    return checkpoints.merge_model(graphdef, state), config


def save_model(model, config, path: Path) -> Path:
    """The model as a float32 ``.safetensors`` file that ``load_predictor`` reads."""
    from safetensors.numpy import save_file

    _, state = checkpoints.split_model(model)
    leaves = jax.tree_util.tree_leaves_with_path(state)
    tensors = {checkpoints._path_name(p): np.asarray(v, np.float32) for p, v in leaves}
    metadata = {
        "format": checkpoints.EXPORT_FORMAT,
        "version": str(checkpoints.VERSION),
        "config": json.dumps(config),
    }
    save_file(tensors, str(path), metadata=metadata)
    return path


def torch_deepsup(flax_state: dict, config: dict):
    """The same DeepSup in PyTorch (NCHW), carrying the Flax weights."""
    import torch
    from torch import nn

    from jaxcal.nn.models import IMAGENET_MEAN, IMAGENET_STD
    from jaxcal.nn.torch_convert import torch_resnet34

    ranges = dict(config["ranges"])

    class Head(nn.Module):
        """RegressionHead: coordinate channels, 3x3 conv + BN + ReLU twice, 1x1 convs,
        attention-weighted mean of the value maps."""

        def __init__(self, in_features, names, features, hidden):
            super().__init__()
            self.names = names
            self.centres = [0.5 * sum(ranges[n]) for n in names]
            self.widths = [ranges[n][1] - ranges[n][0] for n in names]
            self.convs = nn.ModuleList(
                nn.Conv2d((in_features if i == 0 else features) + 2, features, 3, 1, 1, bias=False)
                for i in range(2)
            )
            self.norms = nn.ModuleList(nn.BatchNorm2d(features) for _ in range(2))
            self.hidden = nn.Conv2d(features + 2, hidden, 1, bias=False)
            self.out = nn.Conv2d(hidden + 2, 2 * len(names), 1, bias=False)
            self._grids = {}

        def with_coordinates(self, x):
            batch, _, height, width = x.shape
            key = (height, width)
            if key not in self._grids:
                xs = 2.0 * (torch.arange(width) + 0.5) / width - 1.0
                ys = 2.0 * (torch.arange(height) + 0.5) / height - 1.0
                grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
                self._grids[key] = torch.stack([grid_x, grid_y])[None]
            grid = self._grids[key].expand(batch, -1, -1, -1)
            return torch.cat([x, grid.contiguous(memory_format=torch.channels_last)], 1)

        def forward(self, x):
            for conv, norm in zip(self.convs, self.norms, strict=True):
                x = torch.relu(norm(conv(self.with_coordinates(x))))
            x = torch.relu(self.hidden(self.with_coordinates(x)))
            x = self.out(self.with_coordinates(x)).flatten(2)
            n = len(self.names)
            offsets = (torch.softmax(x[:, n:], dim=2) * x[:, :n]).sum(2)
            return {
                name: self.centres[i] + self.widths[i] * offsets[:, i]
                for i, name in enumerate(self.names)
            }

    class DeepSup(nn.Module):
        def __init__(self, width):
            super().__init__()
            self.backbone = torch_resnet34(width)
            features = config.get("head_features") or 4 * width
            hidden = max(features // 2, 8)
            self.principal_point_head = Head(4 * width, ("cx", "cy"), features, hidden)
            self.focal_distortion_head = Head(8 * width, ("f", "lam"), features, hidden)
            self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
            self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

        def forward(self, images):
            b = self.backbone
            x = (images - self.mean) / self.std
            x = b.maxpool(b.relu(b.bn1(b.conv1(x))))
            layer3 = b.layer3(b.layer2(b.layer1(x)))
            return {
                **self.principal_point_head(layer3),
                **self.focal_distortion_head(b.layer4(layer3)),
            }

    model = DeepSup(int(config["width"]))
    model.load_state_dict(_torch_state_dict(model.state_dict(), flax_state))
    return model.eval().to(memory_format=torch.channels_last)


def _torch_state_dict(template: dict, flax_state: dict) -> dict:
    """Flax ``{"params", "batch_stats"}`` -> a state dict with ``template``'s keys."""
    import torch

    renames = {"downsample.0": "downsample_conv", "downsample.1": "downsample_bn"}
    leaves = {"running_mean": "mean", "running_var": "var", "bias": "bias"}
    result = {}
    for key, like in template.items():
        if key.endswith("num_batches_tracked") or key in ("mean", "std"):
            result[key] = like
            continue
        if key.startswith("backbone.fc."):
            result[key] = torch.zeros_like(like)
            continue
        module, leaf = key.rsplit(".", 1)
        for old, new in renames.items():
            module = module.replace(old, new)
        parts = [int(p) if p.isdigit() else p for p in module.split(".")]
        collection = "batch_stats" if leaf.startswith("running") else "params"
        name = leaves.get(leaf, "kernel" if like.ndim == 4 else "scale")
        node = flax_state[collection]
        for part in parts:
            node = node[part]
        value = np.asarray(node[name], np.float32)
        if value.ndim == 4:
            value = value.transpose(3, 2, 0, 1)
        result[key] = torch.from_numpy(np.array(value))
    return result


# ---- the measurements ---------------------------------------------------------------------


def first_prediction_in_fresh_process(checkpoint: Path, cache: Path | None = None) -> dict:
    """Seconds to import, load, compile and predict one KITTI-sized image in a new process
    (with XLA's persistent compilation cache in ``cache``, as the command line keeps it)."""
    cache_setup = (
        f"jax.config.update('jax_compilation_cache_dir', {str(cache)!r}); "
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 1.0)\n"
        if cache is not None
        else ""
    )
    script = (
        "import time; t0 = time.perf_counter()\n"
        "import numpy as np, jax, jaxcal\n"
        f"{cache_setup}"
        "t1 = time.perf_counter()\n"
        f"predictor = jaxcal.load_predictor({str(checkpoint)!r}, mirror=False)\n"
        f"camera = predictor(np.zeros({KITTI_HW + (3,)}, np.uint8))\n"
        "jax.block_until_ready(camera.f)\n"
        "t2 = time.perf_counter()\n"
        "print(t1 - t0, t2 - t1)\n"
    )
    output = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True
    ).stdout.split()
    imports, load_compile_predict = (float(v) for v in output[-2:])
    return {"imports_s": imports, "load_compile_predict_s": load_compile_predict}


def _jaxcal_call(predictor, images):
    return lambda: jax.block_until_ready(predictor(images).f)


def _torch_call(model, images, channels_last: bool):
    import torch

    layout = torch.channels_last if channels_last else torch.contiguous_format

    def call():
        with torch.inference_mode():
            batch = torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0)
            model(batch.contiguous(memory_format=layout))

    return call


def interleaved(calls: dict, repeats: int) -> dict:
    """Median seconds of each call, run in turns (a, b, c, a, b, c, ...) so that a change in
    the machine's load during the run affects every contender alike."""
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    return {name: float(np.median(values)) for name, values in times.items()}


def first_call_seconds(call) -> float:
    start = time.perf_counter()
    call()
    return time.perf_counter() - start


def check_same_network(predictor, torch_model, image: np.ndarray) -> float:
    """Largest difference between the two frameworks' outputs on one image (relative where
    an output exceeds 1)."""
    import torch

    camera = predictor(image)
    with torch.inference_mode():
        batch = torch.from_numpy(image[None]).permute(0, 3, 1, 2).float() / 255.0
        outputs = torch_model(batch.contiguous(memory_format=torch.channels_last))
    differences = []
    for name in ("f", "cx", "cy", "lam"):
        ours, theirs = float(np.asarray(getattr(camera, name))[0]), float(outputs[name][0])
        differences.append(abs(ours - theirs) / max(1.0, abs(theirs)))
    return max(differences)


def main(argv=None) -> None:
    from jaxcal import allocator

    allocator.tune()  # the heap the measurements assume (jaxcal.allocator)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(os.cpu_count())
    rng = np.random.default_rng(0)
    model, config = paper_model()
    with tempfile.TemporaryDirectory() as directory:
        checkpoint = save_model(model, config, Path(directory) / "deepsup.safetensors")
        fresh = first_prediction_in_fresh_process(checkpoint)
        cache = Path(directory) / "xla"
        first_prediction_in_fresh_process(checkpoint, cache)  # fills the cache
        cached = first_prediction_in_fresh_process(checkpoint, cache)
        start = time.perf_counter()
        predictor = inference.load_predictor(checkpoint, mirror=False)  # the network alone
        load_s = time.perf_counter() - start
    _, state = checkpoints.split_model(model)
    torch_model = torch_deepsup(jax.device_get(state), config)
    rows, figures = [], {"cpu_count": os.cpu_count(), "jax": jax.__version__,
                         "torch": torch.__version__, "load_s": load_s,
                         "first_prediction": fresh,
                         "first_prediction_compilation_cached": cached}  # fmt: skip
    for batch in args.batches:
        images = rng.integers(0, 256, (batch, *NET_HW, 3), dtype=np.uint8)
        kitti = rng.integers(0, 256, (batch, *KITTI_HW, 3), dtype=np.uint8)
        calls = {
            "jaxcal": _jaxcal_call(predictor, images),
            "jaxcal_kitti": _jaxcal_call(predictor, kitti),
            "torch_channels_last": _torch_call(torch_model, images, channels_last=True),
            "torch_nchw": _torch_call(torch_model, images, channels_last=False),
        }
        first = {name: first_call_seconds(call) for name, call in calls.items()}
        seconds = interleaved(calls, args.repeats)
        per_image = {name: 1e3 * t / batch for name, t in seconds.items()}
        torch_best = min(per_image["torch_channels_last"], per_image["torch_nchw"])
        speedup = torch_best / per_image["jaxcal"]
        compile_s = first["jaxcal"] - seconds["jaxcal"]
        figures[f"batch{batch}"] = {
            **{f"{name}_ms_per_image": value for name, value in per_image.items()},
            "jaxcal_speedup_over_torch": speedup,
            "jaxcal_compile_s": compile_s,
            "jaxcal_kitti_compile_s": first["jaxcal_kitti"] - seconds["jaxcal_kitti"],
        }
        rows.append(
            f"{batch:>5}  {per_image['jaxcal']:>11.1f}  {per_image['torch_channels_last']:>12.1f}"
            f"  {per_image['torch_nchw']:>10.1f}  {speedup:>7.2f}x  "
            f"{per_image['jaxcal_kitti']:>15.1f}  {compile_s:>9.1f}"
        )
    difference = check_same_network(predictor, torch_model, images[0])
    figures["max_output_difference"] = difference
    if difference > 1e-4:
        raise SystemExit(f"the two networks disagree by {difference:.3g}: not the same function")
    print(f"DeepSup {NET_HW[0]}x{NET_HW[1]} inference on CPU ({os.cpu_count()} cores), ms/image")
    print("batch  jaxcal(jit)  torch (NHWC)  torch NCHW  speedup  jaxcal 375x1242  compile s")
    print("\n".join(rows))
    print(
        f"first prediction in a fresh process: {fresh['load_compile_predict_s']:.2f} s "
        f"(load + compile + predict) + {fresh['imports_s']:.2f} s imports; "
        f"{cached['load_compile_predict_s']:.2f} s with the compilation cached"
    )
    print(f"jaxcal and PyTorch outputs agree to {difference:.2g}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
