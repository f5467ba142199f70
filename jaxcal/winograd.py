"""Winograd's F(2x2, 3x3) convolution for inference on CPU.

A 3x3 stride-1 convolution computes each 2x2 block of outputs from a 4x4 tile of inputs. In
Winograd's minimal filtering algorithm (Lavin and Gray, CVPR 2016) the tile and the kernel are
each transformed into 16 values per channel (``V = B^T d B``, ``U = G g G^T``), the 16 transformed
positions become 16 independent matrix products over the channels (``M = V U``, one GEMM each),
and ``A^T M A`` gives the 2x2 outputs: 16 multiplications per output block and channel pair where
the direct convolution needs 36, 2.25 times fewer.

XLA's CPU backend runs ``lax.conv_general_dilated`` through Eigen's spatial convolution, which
PyTorch's oneDNN kernels beat. Here the transforms are element-wise fusions and the products one
batched ``dot_general``, which XLA sends to its matrix kernels. The transforms read and write 4
times the activation, so they pay where the channels are many and the image is small. Measured
inside the whole of ResNet-34 (2-core x86; a probe routing each set of layers through it),
inference ran fastest with the layers of 128 and 256 channels through it: +16 % at 128x384 and
at 320x960 against XLA's convolution for all, ahead of 256 alone (+8 and +11 %), of 128-512 (+11 and
+17 %) and of 64-256 (+12 and +15 %). On their own the 64-channel layers (large images, few
channels) lost 3x, and the 512-channel layers lost too (their transformed kernels, 16 x 512 x
512, are made at each call). :data:`MIN_FEATURES` and :data:`MAX_FEATURES` keep that choice.
An inference network transforms its kernels once instead (``jaxcal.models.
prepare_for_inference``, which ``jaxcal.inference.Predictor`` calls at load;
:func:`conv3x3_prepared`), and then the layers of 128-512 channels gain
(:data:`PREPARED_FEATURES`, :data:`MIN_PREPARED_BLOCKS`). Against PyTorch
(``benchmarks/bench_train.py``, variants ``jaxcal``, ``jaxcal-unprepared`` and
``jaxcal-no-winograd``): see its docstring.

Only the value changes, by float32 rounding (about 1e-6 of the output's scale): a convolution
that is differentiated runs XLA's own convolution forward and backward (:func:`conv3x3`), so
training is as before.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

MIN_FEATURES = 128
MAX_FEATURES = 256
# Output blocks (2x2 each) over the batch below which the transforms' fixed cost wins: the shipped
# width-16 network's 128-channel layer 4 on one 64x192 image (3 blocks) ran 7.1 ms an image
# through it against 5.9 through XLA's convolution; the smallest layer measured faster had 300
# blocks (256 channels at 20x60).
MIN_BLOCKS = 256
# With the kernels transformed once at load (conv3x3_prepared, models.prepare_for_inference),
# what is left per call is the activations' transforms, and the 512-channel layers pay too.
# Measured in the whole network (2-core x86, prepared against per-call kernels): ResNet-34 at
# 128x384, batch 16, +17 % with 128-512 channels and no block limit (+5 % with 128-256, +13 %
# with 64-512); at 320x960, batch 4, +15 % (+2 %, +9 %). The shipped width-16 network at 64x192
# lost 9 % with its 128-channel layer 4 through it at a batch of 32 (96 blocks): hence the limit,
# under the smallest layer measured faster (512 channels at 192 blocks, 1.5x a direct one).
PREPARED_FEATURES = (128, 512)
MIN_PREPARED_BLOCKS = 128

# F(2x2, 3x3) in Lavin and Gray's notation: Y = A^T [(G g G^T) * (B^T d B)] A.
_B_T = np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float32)
_G = np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]], np.float32)
_A_T = np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float32)


def _combine(matrix: np.ndarray, parts: list) -> list:
    """``sum_i matrix[a, i] * parts[i]`` for every row ``a``, skipping zeros (all entries are
    0, +-1 or +-0.5, so XLA fuses the sums into the neighbouring element-wise work)."""
    return [
        sum(float(c) * part for c, part in zip(row, parts, strict=True) if c != 0) for row in matrix
    ]


def transformed_kernel(kernel: jax.Array) -> jax.Array:
    """``G g G^T`` of an HWIO kernel ``(3, 3, C, K)``: ``(16, C, K)``, row-major over ``(a, b)``."""
    u = jnp.einsum("ai,ijck,bj->abck", _G, kernel, _G, precision=lax.Precision.HIGHEST)
    return u.reshape(16, *kernel.shape[2:])


def winograd_conv3x3(x: jax.Array, kernel: jax.Array, transformed=None) -> jax.Array:
    """The 3x3 convolution of ``x (N, H, W, C)`` with ``kernel (3, 3, C, K)``, stride 1, one
    pixel of zero padding on every side (PyTorch's ``padding=1``): ``(N, H, W, K)``.
    ``transformed``: the kernel's :func:`transformed_kernel`, made once beforehand (else here)."""
    n, h, w, c = x.shape
    if kernel.shape[:3] != (3, 3, c):
        raise ValueError(f"kernel must be (3, 3, {c}, K) for input {x.shape}, got {kernel.shape}")
    if transformed is None:
        transformed = transformed_kernel(kernel)
    elif transformed.shape != (16, *kernel.shape[2:]):
        raise ValueError(
            f"transformed kernel must be (16, {c}, {kernel.shape[3]}), got {transformed.shape}"
        )
    tiles_h, tiles_w = -(-h // 2), -(-w // 2)  # the output blocks' grid
    # One pixel of padding in front, and behind enough for whole 4x4 tiles at stride 2.
    padded = jnp.pad(x, ((0, 0), (1, 2 * tiles_h + 1 - h), (1, 2 * tiles_w + 1 - w), (0, 0)))
    # B^T d B, separably: the tile's rows first, then its columns.
    rows = [padded[:, i : i + 2 * tiles_h : 2] for i in range(4)]
    values = []
    for row in _combine(_B_T, rows):
        columns = [row[:, :, j : j + 2 * tiles_w : 2] for j in range(4)]
        values += _combine(_B_T, columns)
    v = jnp.stack(values).reshape(16, n * tiles_h * tiles_w, c)
    m = lax.dot_general(v, transformed, (((2,), (1,)), ((0,), (0,))))
    m = m.reshape(4, 4, n, tiles_h, tiles_w, -1)
    # A^T M A: rows, then columns; then the 2x2 blocks interleaved back into the image.
    out_rows = _combine(_A_T, [m[a] for a in range(4)])
    blocks = [_combine(_A_T, [r[b] for b in range(4)]) for r in out_rows]
    y = jnp.stack([jnp.stack(block, axis=3) for block in blocks], axis=2)
    return y.reshape(n, 2 * tiles_h, 2 * tiles_w, -1)[:, :h, :w]


def _direct(x: jax.Array, kernel: jax.Array) -> jax.Array:
    return lax.conv_general_dilated(
        x, kernel, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


@jax.custom_vjp
def conv3x3(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """A padded 3x3 stride-1 convolution: Winograd's when evaluated, XLA's own (forward and
    backward) when differentiated."""
    return winograd_conv3x3(x, kernel)


def _conv3x3_backward(residuals, cotangent):
    return jax.vjp(_direct, *residuals)[1](cotangent)


conv3x3.defvjp(lambda x, kernel: (_direct(x, kernel), (x, kernel)), _conv3x3_backward)


@jax.custom_vjp
def conv3x3_prepared(x: jax.Array, kernel: jax.Array, transformed: jax.Array) -> jax.Array:
    """:func:`conv3x3` with the kernel's :func:`transformed_kernel` made beforehand (an
    inference network's, once at load: ``jaxcal.models.prepare_for_inference``). Differentiated,
    it is XLA's convolution of ``kernel`` and ignores ``transformed``."""
    return winograd_conv3x3(x, kernel, transformed)


def _prepared_backward(residuals, cotangent):
    x, kernel, transformed = residuals
    return (*_conv3x3_backward((x, kernel), cotangent), jnp.zeros_like(transformed))


conv3x3_prepared.defvjp(
    lambda x, kernel, transformed: (_direct(x, kernel), (x, kernel, transformed)),
    _prepared_backward,
)


def output_blocks(shape) -> int:
    """The 2x2 output blocks of a padded 3x3 stride-1 convolution of an NHWC ``shape``."""
    n, h, w = shape[:3]
    return n * -(-h // 2) * -(-w // 2)


def applies(
    in_features: int, out_features: int, dtype, blocks: int, prepared: bool = False
) -> bool:
    """Whether a 3x3 stride-1 convolution of these features, compute dtype and output blocks
    (:func:`output_blocks`) goes through :func:`conv3x3`: float32 on the CPU backend, both
    feature counts in the measured range, at least :data:`MIN_BLOCKS` blocks. With its kernel
    transformed beforehand (``prepared``), the range and the block limit are
    :data:`PREPARED_FEATURES` and :data:`MIN_PREPARED_BLOCKS`."""
    return (
        jax.default_backend() == "cpu"
        and jnp.dtype(dtype) == jnp.float32
        and features_in_range(in_features, out_features, prepared)
        and blocks >= (MIN_PREPARED_BLOCKS if prepared else MIN_BLOCKS)
    )


def features_in_range(in_features: int, out_features: int, prepared: bool = False) -> bool:
    """Both feature counts within the measured range: ``MIN_FEATURES`` to ``MAX_FEATURES``, or
    :data:`PREPARED_FEATURES` for a kernel transformed beforehand."""
    low, high = PREPARED_FEATURES if prepared else (MIN_FEATURES, MAX_FEATURES)
    return low <= in_features <= high and low <= out_features <= high
