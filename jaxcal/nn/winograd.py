"""Winograd's F(4x4, 3x3) convolution on CPU, for inference and training.

A 3x3 stride-1 convolution computes each 4x4 block of outputs from a 6x6 tile of inputs. In
Winograd's minimal filtering algorithm (Lavin and Gray, CVPR 2016) the tile and the kernel are
each transformed into 36 values per channel (``V = B^T d B``, ``U = G g G^T``), the 36
transformed positions become 36 independent matrix products over the channels (``M = V U``, one
GEMM each), and ``A^T M A`` gives the 4x4 outputs: 36 multiplications per output block and
channel pair where the direct convolution needs 144, 4 times fewer.

XLA's CPU backend runs ``lax.conv_general_dilated`` through Eigen's spatial convolution, which
PyTorch's oneDNN kernels beat. Here the transforms are element-wise fusions and the products one
batched ``dot_general``, which XLA sends to its matrix kernels. The transforms read and write
2.25 times the activation (36 values per 16 outputs), so they pay where the channels are many
and the image is not too small: :func:`applies` says where, from the thresholds below. An
inference network transforms its kernels once (``jaxcal.nn.models.prepare_for_inference``, which
``jaxcal.calibration.inference.Predictor`` calls at load; :func:`conv3x3_prepared`), which
widens the range to 512 channels and fewer blocks; the transformed kernels take 2.25 times the
kernels' memory.

Differentiated (:func:`conv3x3`), the forward pass and the input's gradient run Winograd's
algorithm as well: the input's gradient of a padded 3x3 stride-1 convolution is the convolution
of the output's cotangent with the kernel turned half a turn, its channels swapped
(:func:`input_gradient`). The kernel's gradient stays XLA's (:func:`kernel_gradient`), which was
faster than its Winograd form. Only the values change, by float32 rounding, gradients alike:
about 2e-6 of the output's scale over 8 channels, 4e-5 over 128. What was measured to choose
F(4x4) over F(2x2) and the kernel gradient's form: docs/performance.md.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

# Where Winograd's algorithm runs, chosen from every backbone 3x3 convolution of the benchmark
# sweep's networks and batches (benchmarks/bench_winograd.py; the table and how each threshold
# was read off it: benchmarks/results/winograd/). Differentiated (the training step), it is
# never more than 5 % slower than XLA's at 64-256 channels from 48 output blocks on; with its
# kernels transformed once beforehand (inference), at 64-512 channels from 12 blocks on. Where
# fewer than half of the blocks' outputs fall inside the image (a 2x6 layer computes 32 outputs
# for 12), it loses at any count.
MIN_FEATURES = 64
MAX_FEATURES = 256
MIN_BLOCKS = 48
PREPARED_FEATURES = (64, 512)
MIN_PREPARED_BLOCKS = 12
MIN_TILE_FILL = 0.5

# F(4x4, 3x3) in Lavin and Gray's notation: Y = A^T [(G g G^T) * (B^T d B)] A, each 4x4 block
# of outputs from a 6x6 tile of inputs.
_B_T = np.array(
    [
        [4, 0, -5, 0, 1, 0],
        [0, -4, -4, 1, 1, 0],
        [0, 4, -4, -1, 1, 0],
        [0, -2, -1, 2, 1, 0],
        [0, 2, -1, -2, 1, 0],
        [0, 4, 0, -5, 0, 1],
    ],
    np.float32,
)
_G = np.array(
    [
        [1 / 4, 0, 0],
        [-1 / 6, -1 / 6, -1 / 6],
        [-1 / 6, 1 / 6, -1 / 6],
        [1 / 24, 1 / 12, 1 / 6],
        [1 / 24, -1 / 12, 1 / 6],
        [0, 0, 1],
    ],
    np.float32,
)
_A_T = np.array(
    [[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]],
    np.float32,
)
BLOCK = _A_T.shape[0]  # the side of a block of outputs
TILE = _B_T.shape[0]  # the side of its tile of inputs
POINTS = TILE * TILE  # transformed values per tile and channel: one matrix product each


def _combine(matrix: np.ndarray, parts: list) -> list:
    """``sum_i matrix[a, i] * parts[i]`` for every row ``a``, skipping zeros (all entries are
    0, +-1 or +-0.5, so XLA fuses the sums into the neighbouring element-wise work)."""
    return [
        sum(float(c) * part for c, part in zip(row, parts, strict=True) if c != 0) for row in matrix
    ]


def transformed_kernel(kernel: jax.Array) -> jax.Array:
    """``G g G^T`` of an HWIO kernel ``(3, 3, C, K)``: ``(POINTS, C, K)``, row-major over
    ``(a, b)``."""
    channels = kernel.shape[2:]
    g = kernel.reshape(3, 3, -1)
    # Two matrix products over the flattened channels: XLA's CPU einsum of the three operands
    # is several times slower.
    rows = jnp.tensordot(_G, g, axes=(1, 0), precision=lax.Precision.HIGHEST)  # (a, j, ck)
    u = jnp.tensordot(_G, rows, axes=(1, 1), precision=lax.Precision.HIGHEST)  # (b, a, ck)
    return jnp.swapaxes(u, 0, 1).reshape(POINTS, *channels)


def _tile_grid(h: int, w: int) -> tuple[int, int]:
    """The output blocks' grid of an ``h`` x ``w`` image (a partial block at a ragged edge)."""
    return -(-h // BLOCK), -(-w // BLOCK)


def _input_transform(x: jax.Array) -> jax.Array:
    """``B^T d B`` of every input tile of ``x (N, H, W, C)`` at stride ``BLOCK``:
    ``(POINTS, T, C)``."""
    n, h, w, c = x.shape
    tiles_h, tiles_w = _tile_grid(h, w)
    # One pixel of padding in front, and behind enough for whole tiles.
    padding = ((0, 0), (1, BLOCK * tiles_h + 1 - h), (1, BLOCK * tiles_w + 1 - w), (0, 0))
    padded = jnp.pad(x, padding)
    # Separably: the tile's rows first, then its columns.
    rows = [padded[:, i : i + BLOCK * tiles_h : BLOCK] for i in range(TILE)]
    values = []
    for row in _combine(_B_T, rows):
        columns = [row[:, :, j : j + BLOCK * tiles_w : BLOCK] for j in range(TILE)]
        values += _combine(_B_T, columns)
    return jnp.stack(values).reshape(POINTS, n * tiles_h * tiles_w, c)


def _output_transform(m: jax.Array, image_shape) -> jax.Array:
    """``A^T M A`` of the products ``m (POINTS, T, K)``, the blocks interleaved back into an
    image of ``image_shape (N, H, W)``: ``(N, H, W, K)``."""
    n, h, w = image_shape
    tiles_h, tiles_w = _tile_grid(h, w)
    m = m.reshape(TILE, TILE, n, tiles_h, tiles_w, -1)
    out_rows = _combine(_A_T, [m[a] for a in range(TILE)])
    blocks = [_combine(_A_T, [r[b] for b in range(TILE)]) for r in out_rows]
    y = jnp.stack([jnp.stack(block, axis=3) for block in blocks], axis=2)
    return y.reshape(n, BLOCK * tiles_h, BLOCK * tiles_w, -1)[:, :h, :w]


def winograd_conv3x3(x: jax.Array, kernel: jax.Array, transformed=None) -> jax.Array:
    """The 3x3 convolution of ``x (N, H, W, C)`` with ``kernel (3, 3, C, K)``, stride 1, one
    pixel of zero padding on every side (PyTorch's ``padding=1``): ``(N, H, W, K)``.
    ``transformed``: the kernel's :func:`transformed_kernel`, made once beforehand (else here)."""
    c = x.shape[-1]
    if kernel.shape[:3] != (3, 3, c):
        raise ValueError(f"kernel must be (3, 3, {c}, K) for input {x.shape}, got {kernel.shape}")
    if transformed is None:
        transformed = transformed_kernel(kernel)
    elif transformed.shape != (POINTS, *kernel.shape[2:]):
        raise ValueError(
            f"transformed kernel must be ({POINTS}, {c}, {kernel.shape[3]}), "
            f"got {transformed.shape}"
        )
    products = lax.dot_general(_input_transform(x), transformed, (((2,), (1,)), ((0,), (0,))))
    return _output_transform(products, x.shape[:3])


def xla_conv3x3(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """The same convolution through XLA's own (``lax.conv_general_dilated``)."""
    return lax.conv_general_dilated(
        x, kernel, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def input_gradient(cotangent: jax.Array, kernel: jax.Array) -> jax.Array:
    """The gradient of a padded 3x3 stride-1 convolution with respect to its input: the
    convolution of the output's ``cotangent`` with ``kernel`` turned half a turn and its
    channels swapped, itself padded, 3x3 and stride 1, so Winograd's as well."""
    return winograd_conv3x3(cotangent, jnp.flip(kernel, (0, 1)).transpose(0, 1, 3, 2))


def kernel_gradient(x: jax.Array, cotangent: jax.Array) -> jax.Array:
    """The gradient with respect to the kernel: XLA's (Winograd's form of it, 16 products over
    the blocks, was slower on CPU; see the module docstring)."""
    kernel = jax.ShapeDtypeStruct((3, 3, x.shape[-1], cotangent.shape[-1]), x.dtype)
    return jax.linear_transpose(lambda kernel: xla_conv3x3(x, kernel), kernel)(cotangent)[0]


@jax.custom_vjp
def conv3x3(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """A padded 3x3 stride-1 convolution through Winograd's algorithm, forward and for the
    input's gradient; the kernel's gradient is XLA's."""
    return winograd_conv3x3(x, kernel)


def _conv3x3_forward(x, kernel):
    return winograd_conv3x3(x, kernel), (x, kernel)


def _conv3x3_backward(residuals, cotangent):
    x, kernel = residuals
    return input_gradient(cotangent, kernel), kernel_gradient(x, cotangent)


conv3x3.defvjp(_conv3x3_forward, _conv3x3_backward)


@jax.custom_vjp
def conv3x3_prepared(x: jax.Array, kernel: jax.Array, transformed: jax.Array) -> jax.Array:
    """:func:`conv3x3` with the kernel's :func:`transformed_kernel` made beforehand (an
    inference network's, once at load: ``jaxcal.nn.models.prepare_for_inference``). Differentiated,
    its gradients are :func:`conv3x3`'s, from ``kernel``; ``transformed`` gets none."""
    return winograd_conv3x3(x, kernel, transformed)


def _prepared_backward(residuals, cotangent):
    x, kernel, transformed = residuals
    return (*_conv3x3_backward((x, kernel), cotangent), jnp.zeros_like(transformed))


conv3x3_prepared.defvjp(
    lambda x, kernel, transformed: (
        winograd_conv3x3(x, kernel, transformed),
        (x, kernel, transformed),
    ),
    _prepared_backward,
)


def output_blocks(shape) -> int:
    """The output blocks (``BLOCK`` x ``BLOCK``) of a padded 3x3 stride-1 convolution of an
    NHWC ``shape``."""
    tiles_h, tiles_w = _tile_grid(*shape[1:3])
    return shape[0] * tiles_h * tiles_w


def tile_fill(shape) -> float:
    """The fraction of the output blocks' values that lie inside the image of an NHWC
    ``shape`` (partial blocks at a ragged edge compute values that are cut away)."""
    tiles_h, tiles_w = _tile_grid(*shape[1:3])
    return shape[1] * shape[2] / (tiles_h * tiles_w * BLOCK * BLOCK)


def applies(in_features: int, out_features: int, dtype, shape, prepared: bool = False) -> bool:
    """Whether a 3x3 stride-1 convolution of these features and compute dtype, of an input of
    NHWC ``shape``, goes through :func:`conv3x3`: float32 on the CPU backend, both feature
    counts in the range, at least :data:`MIN_BLOCKS` output blocks (:func:`output_blocks`) and
    :data:`MIN_TILE_FILL` of them inside the image (:func:`tile_fill`). With its kernel
    transformed beforehand (``prepared``), the range and the block limit are
    :data:`PREPARED_FEATURES` and :data:`MIN_PREPARED_BLOCKS`."""
    return (
        jax.default_backend() == "cpu"
        and jnp.dtype(dtype) == jnp.float32
        and features_in_range(in_features, out_features, prepared)
        and output_blocks(shape) >= (MIN_PREPARED_BLOCKS if prepared else MIN_BLOCKS)
        and tile_fill(shape) >= MIN_TILE_FILL
    )


def features_in_range(in_features: int, out_features: int, prepared: bool = False) -> bool:
    """Both feature counts within the measured range: ``MIN_FEATURES`` to ``MAX_FEATURES``, or
    :data:`PREPARED_FEATURES` for a kernel transformed beforehand."""
    low, high = PREPARED_FEATURES if prepared else (MIN_FEATURES, MAX_FEATURES)
    return low <= in_features <= high and low <= out_features <= high
