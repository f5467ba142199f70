"""Procedural street scenes: calibrated, distortion-free driving images and sequences.

A seed builds a grid city (``layout``): roads with lane markings and crosswalks, sidewalks
with curbs, rows of buildings with windows, doors and ledges, lamps, signs, trees, parked and
moving cars, a sky with clouds and a far skyline. A pure-JAX ray caster (``raycast``,
``shading``) renders it for any pinhole ``K`` and pose with sun and sky light, cast shadows,
antialiasing and domain randomization (``appearance``). ``render_sequence`` gives sequences
with exact camera-to-world poses (x right, y down, z forward); ``render_views`` gives random
independent views for training.
"""

from jaxcal.scenes.appearance import Look, Sensor, sample_look, sample_sensor
from jaxcal.scenes.layout import Scene, SceneConfig, make_scene
from jaxcal.scenes.raycast import TraceConfig
from jaxcal.scenes.rigs import (
    kitti_K,
    kitti_to_poses,
    make_poses,
    poses_to_kitti,
    poses_to_tum,
    relative_poses,
    tum_to_poses,
    wide_K,
)
from jaxcal.scenes.sequences import (
    MOTIONS,
    VIEWPOINTS,
    RenderOptions,
    render_sequence,
    render_views,
)
from jaxcal.scenes.shading import render_frame

# Bumped whenever the same seeds and options render different pixels (caches key on it).
RENDERER_VERSION = "1"

__all__ = [
    "MOTIONS",
    "RENDERER_VERSION",
    "Look",
    "RenderOptions",
    "Scene",
    "SceneConfig",
    "Sensor",
    "TraceConfig",
    "VIEWPOINTS",
    "kitti_K",
    "kitti_to_poses",
    "make_poses",
    "make_scene",
    "poses_to_kitti",
    "poses_to_tum",
    "relative_poses",
    "render_frame",
    "render_sequence",
    "render_views",
    "sample_look",
    "sample_sensor",
    "tum_to_poses",
    "wide_K",
]
