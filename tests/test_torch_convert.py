"""torchvision ResNet-34 weights -> the jaxcal backbone: same features, same names."""

import jax
import numpy as np
import pytest
from flax import nnx

from jaxcal.nn import models, torch_convert

torch = pytest.importorskip("torch")

# A few of torchvision's resnet34 state-dict keys, as published (218 entries in all).
TORCHVISION_KEYS = (
    "conv1.weight",
    "bn1.running_mean",
    "layer1.2.conv2.weight",
    "layer2.0.downsample.0.weight",
    "layer2.0.downsample.1.running_var",
    "layer3.5.bn2.num_batches_tracked",
    "layer4.2.bn2.bias",
    "fc.weight",
)


def _randomized_torch_resnet(width):
    torch.manual_seed(0)
    model = torch_convert.torch_resnet34(width)
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                # Non-trivial statistics, so that a swapped mean/var or scale/bias shows.
                for tensor, (low, high) in (
                    (module.running_mean, (-0.5, 0.5)),
                    (module.running_var, (0.5, 2.0)),
                    (module.weight, (0.5, 1.5)),
                    (module.bias, (-0.2, 0.2)),
                ):
                    tensor.copy_(low + (high - low) * torch.rand(tensor.shape, generator=generator))
    return model.eval()


def test_reference_network_has_torchvision_state_dict_keys():
    model = torch_convert.torch_resnet34(64)
    state = model.state_dict()
    assert len(state) == 218
    assert set(TORCHVISION_KEYS) <= set(state)
    assert sum(p.numel() for p in model.parameters()) == 21_797_672  # torchvision's resnet34


def test_converted_backbone_computes_torch_features():
    width = 8
    torch_model = _randomized_torch_resnet(width)
    backbone = models.ResNet34(width=width, rngs=nnx.Rngs(0))
    torch_convert.load_torchvision_backbone(
        backbone, {k: v.numpy() for k, v in torch_model.state_dict().items()}
    )
    images = np.random.default_rng(0).uniform(size=(2, 64, 96, 3)).astype(np.float32)
    normalized = (images - np.float32(models.IMAGENET_MEAN)) / np.float32(models.IMAGENET_STD)
    with torch.no_grad():
        expected = torch_model(torch.from_numpy(normalized.transpose(0, 3, 1, 2))).numpy()
    graphdef, state = nnx.split(backbone)
    features = jax.jit(lambda s, x: nnx.merge(graphdef, s)(x, True)["layer4"])(state, images)
    np.testing.assert_allclose(np.asarray(features), expected.transpose(0, 2, 3, 1), atol=1e-4)


def test_full_width_conversion_fills_every_backbone_array():
    state = torch_convert.torch_resnet34(64).state_dict()
    converted = torch_convert.convert_state_dict({k: v.numpy() for k, v in state.items()})
    backbone = nnx.eval_shape(lambda: models.ResNet34(rngs=nnx.Rngs(0)))
    _, params, stats = nnx.split(backbone, nnx.Param, nnx.BatchStat)
    for collection, target in (("params", params), ("batch_stats", stats)):
        shapes = jax.tree.map(lambda x: x.shape, nnx.to_pure_dict(target))
        assert jax.tree.map(np.shape, converted[collection]) == shapes
    # PyTorch (out, in, kh, kw) -> Flax (kh, kw, in, out).
    np.testing.assert_array_equal(
        converted["params"]["layer2"][0]["downsample_conv"]["kernel"][0, 0],
        state["layer2.0.downsample.0.weight"].numpy()[:, :, 0, 0].T,
    )


def test_pth_and_safetensors_files_read_the_same(tmp_path):
    from safetensors.torch import save_file

    state = torch_convert.torch_resnet34(8).state_dict()
    torch.save(state, tmp_path / "resnet34.pth")
    save_file({k: v.contiguous() for k, v in state.items()}, tmp_path / "resnet34.safetensors")
    from_pth = torch_convert.read_state_dict(tmp_path / "resnet34.pth")
    from_safetensors = torch_convert.read_state_dict(tmp_path / "resnet34.safetensors")
    assert from_pth.keys() == from_safetensors.keys() == state.keys()
    for key, value in state.items():
        np.testing.assert_array_equal(from_pth[key], value.float().numpy())
        np.testing.assert_array_equal(from_safetensors[key], value.float().numpy())


def test_wrong_width_and_bad_files_are_clear_errors(tmp_path):
    state = {k: v.numpy() for k, v in torch_convert.torch_resnet34(8).state_dict().items()}
    backbone = models.ResNet34(width=4, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="wrong width"):
        torch_convert.load_torchvision_backbone(backbone, state)
    with pytest.raises(ValueError, match="lack"):
        torch_convert.load_torchvision_backbone(
            backbone, {k: v for k, v in state.items() if not k.startswith("layer4")}
        )
    (tmp_path / "junk.pth").write_bytes(b"not a state dict")
    with pytest.raises(ValueError, match="junk.pth is not a readable state dict"):
        torch_convert.read_state_dict(tmp_path / "junk.pth")
    with pytest.raises(ValueError, match="do not exist"):
        torch_convert.read_state_dict(tmp_path / "missing.pth")
