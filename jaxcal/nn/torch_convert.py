"""ImageNet initialization: a torchvision ResNet-34 state dict -> the jaxcal backbone.

torchvision names (``conv1.weight``, ``bn1.running_mean``, ``layer2.0.downsample.0.weight``,
``layer2.0.downsample.1.bias``...) map one to one onto :class:`jaxcal.nn.models.ResNet`'s attributes
(``conv1/kernel``, ``bn1/mean``, ``layer2/0/downsample_conv/kernel``,
``layer2/0/downsample_bn/bias``); convolution kernels go from PyTorch's ``(out, in, kh, kw)`` to
Flax's ``(kh, kw, in, out)``. ``fc.*`` and ``num_batches_tracked`` are dropped. Both
frameworks compute BatchNorm in eval mode as ``(x - mean) / sqrt(var + eps) * scale + bias``
with the stored running statistics, so the converted backbone computes the same features.

Reading a ``.safetensors`` state dict needs only ``safetensors``; a ``.pth`` file is read with
``torch.load(weights_only=True)`` (no pickle code execution), importing torch only then.
:func:`torch_resnet34` builds the same network in PyTorch with torchvision's names (torchvision
itself is not required) — the reference the conversion test and the benchmark compare against.
"""

from __future__ import annotations

import pathlib

import numpy as np
from flax import nnx

_BATCH_NORM_PARAMS = {"weight": "scale", "bias": "bias"}
_BATCH_NORM_STATS = {"running_mean": "mean", "running_var": "var"}
_IGNORED_SUFFIXES = ("num_batches_tracked",)


def read_state_dict(path) -> dict[str, np.ndarray]:
    """A torchvision state dict from ``.safetensors`` or ``.pth``/``.pt`` as float32 numpy."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"torchvision weights {path} do not exist")
    if path.suffix == ".safetensors":
        from safetensors.numpy import load_file

        return {k: np.asarray(v, np.float32) for k, v in load_file(str(path)).items()}
    if path.suffix not in (".pth", ".pt"):
        raise ValueError(f"{path}: expected a .pth, .pt or .safetensors state dict")
    import torch

    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several types for a bad file
        raise ValueError(f"{path} is not a readable state dict: {error}".splitlines()[0]) from None
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise ValueError(f"{path} holds a {type(state).__name__}, not a state dict")
    return {k: v.detach().float().numpy() for k, v in state.items() if hasattr(v, "detach")}


def _flax_path(torch_key: str) -> tuple[str, tuple, str] | None:
    """``"layer2.0.downsample.1.running_var"`` -> ``("batch_stats", ("layer2", 0,
    "downsample_bn"), "var")``; ``None`` for keys the backbone has no use for."""
    parts = torch_key.split(".")
    if parts[0] == "fc" or parts[-1] in _IGNORED_SUFFIXES:
        return None
    *module, leaf = parts
    if module[:1] and module[0].startswith("layer"):
        module = [module[0], int(module[1]), *module[2:]]
    if module[-2:] == ["downsample", "0"]:
        module = [*module[:-2], "downsample_conv"]
    elif module[-2:] == ["downsample", "1"]:
        module = [*module[:-2], "downsample_bn"]
    name = module[-1]
    if name.startswith("conv") or name == "downsample_conv":
        if leaf != "weight":
            raise ValueError(f"unexpected convolution entry {torch_key!r}")
        return "params", tuple(module), "kernel"
    if leaf in _BATCH_NORM_PARAMS:
        return "params", tuple(module), _BATCH_NORM_PARAMS[leaf]
    if leaf in _BATCH_NORM_STATS:
        return "batch_stats", tuple(module), _BATCH_NORM_STATS[leaf]
    raise ValueError(f"unexpected state-dict entry {torch_key!r}")


def convert_state_dict(state_dict: dict) -> dict:
    """torchvision ResNet state dict -> ``{"params": ..., "batch_stats": ...}`` pure dicts in
    the layout of :class:`jaxcal.nn.models.ResNet`."""
    converted = {"params": {}, "batch_stats": {}}
    for key, value in state_dict.items():
        target = _flax_path(key)
        if target is None:
            continue
        collection, module, leaf = target
        value = np.asarray(value, np.float32)
        if leaf == "kernel":
            value = np.transpose(value, (2, 3, 1, 0))
        node = converted[collection]
        for part in module:
            node = node.setdefault(part, {})
        node[leaf] = value
    return converted


def _leaves(tree, prefix=()):
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from _leaves(value, (*prefix, key))
        else:
            yield (*prefix, key), value


def load_torchvision_backbone(backbone: nnx.Module, path_or_state_dict) -> None:
    """Overwrite ``backbone`` (a :class:`jaxcal.nn.models.ResNet`) with torchvision weights, in
    place. Every backbone array must be present with the right shape."""
    state_dict = (
        read_state_dict(path_or_state_dict)
        if isinstance(path_or_state_dict, str | pathlib.Path)
        else path_or_state_dict
    )
    converted = convert_state_dict(state_dict)
    _, params, batch_stats = nnx.split(backbone, nnx.Param, nnx.BatchStat)
    for collection, state in (("params", params), ("batch_stats", batch_stats)):
        expected = dict(_leaves(nnx.to_pure_dict(state)))
        given = dict(_leaves(converted[collection]))
        missing = sorted("/".join(map(str, k)) for k in set(expected) - set(given))
        if missing:
            raise ValueError(
                f"torchvision weights lack {len(missing)} backbone arrays: {missing[:3]}"
            )
        for name, value in expected.items():
            if given[name].shape != value.shape:
                raise ValueError(
                    f"torchvision weights: {'/'.join(map(str, name))} has shape "
                    f"{given[name].shape}, the backbone needs {value.shape} (wrong width?)"
                )
        nnx.replace_by_pure_dict(state, {k: v for k, v in converted[collection].items()})
    nnx.update(backbone, params, batch_stats)


def torch_resnet34(width: int = 64, *, channels_last: bool = False):
    """torchvision's ResNet-34 (BasicBlock, [3, 4, 6, 3]) in plain PyTorch, same state-dict
    keys, ``width`` base channels; its ``forward`` returns ``layer4``'s NCHW features."""
    import torch
    from torch import nn

    class BasicBlock(nn.Module):
        def __init__(self, in_features, features, stride):
            super().__init__()
            self.conv1 = nn.Conv2d(in_features, features, 3, stride, 1, bias=False)
            self.bn1 = nn.BatchNorm2d(features)
            self.relu = nn.ReLU(inplace=True)
            self.conv2 = nn.Conv2d(features, features, 3, 1, 1, bias=False)
            self.bn2 = nn.BatchNorm2d(features)
            self.downsample = None
            if stride != 1 or in_features != features:
                self.downsample = nn.Sequential(
                    nn.Conv2d(in_features, features, 1, stride, bias=False),
                    nn.BatchNorm2d(features),
                )

        def forward(self, x):
            identity = x if self.downsample is None else self.downsample(x)
            y = self.relu(self.bn1(self.conv1(x)))
            return self.relu(self.bn2(self.conv2(y)) + identity)

    class ResNet34(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
            self.bn1 = nn.BatchNorm2d(width)
            self.relu = nn.ReLU(inplace=True)
            self.maxpool = nn.MaxPool2d(3, 2, 1)
            in_features = width
            for index, blocks in enumerate((3, 4, 6, 3)):
                features = width * 2**index
                layer = []
                for j in range(blocks):
                    layer.append(BasicBlock(in_features, features, 2 if index and not j else 1))
                    in_features = features
                setattr(self, f"layer{index + 1}", nn.Sequential(*layer))
            self.fc = nn.Linear(in_features, 1000)

        def forward(self, x):
            x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
            return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    model = ResNet34()
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model
