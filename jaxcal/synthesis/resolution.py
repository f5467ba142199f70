"""One sharpness for every network input: blur each image to a common Gaussian sigma.

A synthetic training image is as sharp as its source allows at the camera drawn for it: a narrow
camera magnifies the source, so its image is softer than a wide camera's from the same source
(about 0.64 network pixels of edge spread at ``f = 1.8`` from the ``cpu`` preset's 400 x 1040
sources, 0.42 at ``f = 0.5``), and a network learns "soft means narrow". A photograph resized to
the network's input is sharper than any of them (0.35), and the network reads it as a wide camera
(docs/synthesis.md, "One sharpness for every input"). Blurring every input, in training and
at inference, to the same total sigma ``T`` (``TrainConfig.input_blur``) by the amount each one
lacks, ``sqrt(T**2 - own**2)``, leaves the sharpness no cue to take.

``own`` is the blur an image already carries, modelled as the quadrature sum of a floor (what
resampling to the network's grid leaves, :data:`RESAMPLING_BLUR_PX`) and the source's own pixel
blur (:data:`SOURCE_BLUR_PX` source pixels) scaled by the magnification, network pixels per
source pixel. Both constants were measured on a sharp edge through the synthesis and through the
predictor's area resize (tests/test_resolution.py measures the result).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxcal.synthesis.augment import gaussian_blur

# Gaussian-equivalent blur of one pixel of a source (an area-averaged render, a photograph's
# demosaiced pixel), in source pixels.
SOURCE_BLUR_PX = 0.5
# Edge spread, in output pixels, of a sharp edge resampled to the output grid when the source is
# much finer (0.42-0.49 through the supersampled warp, 0.35 through an area resize).
RESAMPLING_BLUR_PX = 0.45
# The largest target a config may ask for (the blur kernel's radius follows from it).
MAX_INPUT_BLUR_PX = 3.0


def own_blur(magnification):
    """The blur, in output pixels, of an image made from a source at ``magnification`` output
    pixels per source pixel (traced or not)."""
    return jnp.sqrt(RESAMPLING_BLUR_PX**2 + (SOURCE_BLUR_PX * magnification) ** 2)


def matching_sigma(target: float, magnification):
    """The Gaussian sigma that takes an image at ``magnification`` to ``target`` total blur
    (0 where it is already softer)."""
    return jnp.sqrt(jnp.maximum(target**2 - own_blur(magnification) ** 2, 0.0))


def blur_radius(target: float) -> int:
    """The static kernel radius for blurs up to ``target``: three sigmas."""
    return max(1, math.ceil(3.0 * target))


def blur_to(images, magnification, target: float):
    """``images (B, H, W, C)`` float, each blurred to ``target`` (static) total sigma from its
    ``magnification`` (a scalar or ``(B,)``); ``target = 0`` returns them unchanged."""
    if target <= 0:
        return images
    if target > MAX_INPUT_BLUR_PX:
        raise ValueError(f"input blur must be in (0, {MAX_INPUT_BLUR_PX}] pixels, got {target}")
    sigmas = jnp.broadcast_to(matching_sigma(target, magnification), images.shape[:1])
    radius = blur_radius(target)

    def one(image, sigma):
        planes = jnp.moveaxis(image, -1, 0)
        return jnp.moveaxis(gaussian_blur(planes, sigma, radius=radius), 0, -1)

    return jax.vmap(one)(images, sigmas)


def synthesis_magnification(f, out_width: int, source_focal_px):
    """Output pixels per source pixel at the centre of a synthesized image: its focal length in
    output pixels (``f`` normalized, ``(B,)``) over its source's (``(B,)`` pixels)."""
    return f * out_width / source_focal_px
