"""Rendered sequences (drive, forward, lateral, rotate) and random views, with exact poses.

Host side (numpy) builds the scene of a seed, the camera path and the per-frame looks; the
frames are rendered by one jitted ``vmap`` of ``shading.render_frame`` over cameras, compiled
once per image size, sample pattern and batch size.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxcal.scenes import appearance, layout, raycast, rigs, rooms, shading
from jaxcal.scenes.appearance import Look, Sensor
from jaxcal.validation import check_size, unit_to_uint8

MOTIONS = ("drive", "forward", "lateral", "rotate")
# Where render_views puts its cameras: "drive" looks along the street from the travel lanes, as a
# dash camera does; "handheld" stands in the same lanes but turns anywhere and tilts, as a
# person taking a photograph does (facades seen at a slant or square on, looking up); "indoor"
# stands inside a furnished room of the seed (jaxcal.scenes.rooms) instead of on its streets;
# "overlook" looks down on the city from above a street, as from a window, a roof or a drone:
# whole buildings, blocks away, fill a narrow view there, as in a photograph of a landmark.
VIEWPOINTS = ("drive", "handheld", "indoor", "overlook")
FPS = 10.0


# ---- rendering batches of cameras --------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _renderer(hw: tuple[int, int], cfg: raycast.TraceConfig, batch: int):
    """``jit(vmap(render_frame))`` over (key, pose, look, sensor, time); scene and K shared.

    A batch of one skips the ``vmap``: batching turns the renderer's per-chunk ``lax.cond``
    (skip the materials a chunk lacks) into selects that run every branch, which on a CPU
    costs more than the batch saves. Larger batches suit accelerators.
    """

    def one(key, scene, K, pose, look, sensor, time_s):
        return shading.render_frame(key, scene, K, pose, look, sensor, time_s, hw=hw, cfg=cfg)

    if batch > 1:
        return jax.jit(jax.vmap(one, in_axes=(0, None, None, 0, 0, 0, 0)))

    def single(keys, scene, K, poses, looks, sensors, times):
        first = functools.partial(jax.tree_util.tree_map, lambda a: a[0])
        image, depth = one(keys[0], scene, K, poses[0], first(looks), first(sensors), times[0])
        return image[None], depth[None]

    return jax.jit(single)


def render_cameras(
    scene: layout.Scene, K, poses, looks, sensors, times, keys, *, hw, cfg, batch: int
):
    """Render cameras in fixed-size batches (the last padded): float images and depths."""
    render = _renderer(tuple(hw), cfg, batch)
    arrays = {name: jnp.asarray(value) for name, value in scene.arrays().items()}
    n = len(poses)
    images, depths = [], []
    for start in range(0, n, batch):
        idx = np.minimum(np.arange(start, start + batch), n - 1)
        pick = functools.partial(_take, idx)
        image, depth = render(
            jnp.asarray(keys)[idx],
            arrays,
            jnp.asarray(K),
            jnp.asarray(poses[idx], jnp.float32),
            pick(looks),
            pick(sensors),
            jnp.asarray(times[idx], jnp.float32),
        )
        keep = min(batch, n - start)
        images.append(np.asarray(image)[:keep])
        depths.append(np.asarray(depth)[:keep])
    return np.concatenate(images), np.concatenate(depths)


def _take(index, tree):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)[index]), tree)


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    ok, data = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1]


# ---- options -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """Keyword options of ``render_sequence`` / ``render_views`` (``**opts``).

    antialias: "quincunx" (2 rays a pixel, default), "rgss" (5) or "none"; loops: independent
    chunk loops a frame runs on (about one a CPU core; each is compiled, so one compiles
    fastest); batch: cameras per compiled call (``vmap``; 1 is fastest on a CPU); look /
    sensor: a fixed appearance, or None for the default (sequences) or a random one per view
    (views); randomize: draw looks and sensors at random (views default True); jpeg:
    ``(q_min, q_max)`` quality range applied to half the views, or None; speed_mps: driving
    speed (10 m/s is 1 m a frame at 10 Hz); step_m: translation a frame for forward /
    lateral; rotate_deg: pan a frame for rotate; camera_height_m: None draws it (views) or
    uses 1.65 m; jitter_deg: amplitude of the smooth pitch / roll wobble of a drive;
    moving_cars: let the traffic move with time; viewpoint: where ``render_views`` puts its
    cameras (:data:`VIEWPOINTS`).
    """

    antialias: str = "quincunx"
    loops: int = 2
    batch: int = 1
    look: Look | None = None
    sensor: Sensor | None = None
    randomize: bool | None = None
    jpeg: tuple[int, int] | None = None
    speed_mps: float = 10.0
    step_m: float = 1.0
    rotate_deg: float = 2.0
    camera_height_m: float | None = None
    jitter_deg: float = 0.3
    moving_cars: bool = True
    viewpoint: str = "drive"
    scene_config: layout.SceneConfig = layout.SceneConfig()

    def trace_config(self) -> raycast.TraceConfig:
        return raycast.TraceConfig(antialias=self.antialias, loops=self.loops)


def _options(opts: dict) -> RenderOptions:
    names = {f.name for f in dataclasses.fields(RenderOptions)}
    unknown = sorted(set(opts) - names)
    if unknown:
        raise ValueError(f"unknown render option(s) {unknown}; known: {sorted(names)}")
    options = RenderOptions(**opts)
    if options.batch < 1:
        raise ValueError(f"batch must be >= 1, got {options.batch}")
    if options.viewpoint not in VIEWPOINTS:
        raise ValueError(f"viewpoint must be one of {VIEWPOINTS}, got {options.viewpoint!r}")
    return options


def _check_size(size) -> tuple[int, int]:
    height, width = check_size(size)
    if height < 8 or width < 8:
        raise ValueError(f"size (height, width) must be at least 8x8, got {size!r}")
    return height, width


def _check_count(n, what: str) -> int:
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{what} must be a positive integer, got {n!r}")
    return int(n)


# ---- camera paths ------------------------------------------------------------------------------


def _lane_offset(street: np.ndarray) -> float:
    """Lateral offset of the inner travel lane's centre from the street's centre line."""
    return 0.5 * float(street[layout.S_LANE_W])


@dataclasses.dataclass(frozen=True)
class Path:
    """A drive: straight legs joined by circular arcs, evaluated by arc length (metres)."""

    # ("line", start (2,), direction (2,), length) or ("arc", centre, a, b, radius, length)
    pieces: tuple

    @property
    def length(self) -> float:
        return float(sum(p[-1] for p in self.pieces))

    def evaluate(self, s: np.ndarray):
        """Positions ``(N, 2)`` (x, z) and unit tangents ``(N, 2)`` at arc lengths ``s``."""
        s = np.asarray(s, np.float64)
        ends = np.cumsum([p[-1] for p in self.pieces])
        starts = ends - np.array([p[-1] for p in self.pieces])
        index = np.clip(np.searchsorted(ends, s, side="right"), 0, len(self.pieces) - 1)
        points, tangents = np.zeros((len(s), 2)), np.zeros((len(s), 2))
        for k, piece in enumerate(self.pieces):
            m = index == k
            if not np.any(m):
                continue
            local = s[m] - starts[k]
            if piece[0] == "line":
                _, start, direction, _ = piece
                points[m] = start + local[:, None] * direction
                tangents[m] = direction
            else:
                _, centre, a, b, radius, _ = piece
                theta = (local / radius)[:, None]
                points[m] = centre + a * np.cos(theta) + b * np.sin(theta)
                tangents[m] = (-a * np.sin(theta) + b * np.cos(theta)) / radius
        return points, tangents


def _node_xz(scene: layout.Scene, node) -> np.ndarray:
    return np.array([scene.street_x_positions[node[0]], scene.street_z_positions[node[1]]])


def _street_of_leg(scene: layout.Scene, node, direction) -> np.ndarray:
    """The street a leg leaving ``node`` along grid ``direction`` (di, dj) drives on."""
    if direction[0] != 0:  # moving along X: a street of the Z table
        return scene.streets_z[node[1]]
    return scene.streets_x[node[0]]


def _random_route(scene: layout.Scene, rng: np.random.Generator, length_m: float) -> Path:
    """A random walk through the street grid, keeping right, turning at some intersections."""
    n = scene.n_streets
    node = (int(rng.integers(1, n - 1)), int(rng.integers(1, n - 1)))
    direction = [(1, 0), (-1, 0), (0, 1), (0, -1)][int(rng.integers(4))]
    legs = []  # (node where the leg starts, grid direction)
    approach = rng.uniform(25.0, 45.0)
    total = -approach
    while total < length_m + 60.0:
        options = []
        left, right = (-direction[1], direction[0]), (direction[1], -direction[0])
        for move, weight in ((direction, 0.55), (left, 0.2), (right, 0.25)):
            nxt = (node[0] + move[0], node[1] + move[1])
            if 0 <= nxt[0] < n and 0 <= nxt[1] < n:
                options.append((move, weight))
        if not options:
            options = [((-direction[0], -direction[1]), 1.0)]
        moves, weights = zip(*options, strict=True)
        weights = np.asarray(weights) / np.sum(weights)
        direction = moves[int(rng.choice(len(moves), p=weights))]
        legs.append((node, direction))
        nxt = (node[0] + direction[0], node[1] + direction[1])
        total += float(np.linalg.norm(_node_xz(scene, nxt) - _node_xz(scene, node)))
        node = nxt
    return _legs_to_path(scene, legs, approach)


def _right_of(direction: np.ndarray) -> np.ndarray:
    """The right-hand unit vector (x, z) of a travel direction (Y points down)."""
    return np.array([direction[1], -direction[0]])


def _turn_radius(desired, right_turn, offsets, halves, margin=0.4):
    """The radius nearest ``desired`` whose arc clears the inner curb corner by ``margin``.

    With the corner where the two lane lines cross, the inner curb corner sits ``a`` and
    ``b`` metres beyond it (curb half-width minus the lane offset for a right turn, plus it
    for a left one); the arc clears it when ``(r - a)^2 + (r - b)^2 <= (r - margin)^2``.
    """
    sign = -1.0 if right_turn else 1.0
    a, b = halves[1] + sign * offsets[1], halves[0] + sign * offsets[0]
    mid = a + b - margin
    root = math.sqrt(max(mid * mid - (a * a + b * b - margin * margin), 0.0))
    return float(np.clip(desired, mid - root, mid + root))


def _legs_to_path(scene: layout.Scene, legs, approach: float) -> Path:
    """Lane-centre path of grid legs with rounded corners; starts ``approach`` m before."""
    runs = []  # [direction, a point on the lane line, end node, lane offset, curb half-width]
    for node, grid_dir in legs:
        d = np.array(grid_dir, np.float64)
        end = (node[0] + grid_dir[0], node[1] + grid_dir[1])
        if runs and np.allclose(runs[-1][0], d):
            runs[-1][2] = end
            continue
        street = _street_of_leg(scene, node, grid_dir)
        offset = _lane_offset(street)
        runs.append(
            [
                d,
                _node_xz(scene, node) + _right_of(d) * offset,
                end,
                offset,
                float(street[layout.S_HALF]),
            ]
        )
    corners = [runs[0][1] - runs[0][0] * approach]
    for run_in, run_out in zip(runs[:-1], runs[1:], strict=True):
        d_in, line_in, line_out = run_in[0], run_in[1], run_out[1]
        # The corner is where the two lane lines cross.
        corners.append(line_in + d_in * np.dot(line_out - line_in, d_in))
    d_last, line_last, end_node = runs[-1][:3]
    corners.append(line_last + d_last * np.dot(_node_xz(scene, end_node) - line_last, d_last))

    pieces, cursor = [], corners[0]
    for k in range(1, len(corners) - 1):
        (d_in, *_, offset_in, half_in), (d_out, *_, offset_out, half_out) = runs[k - 1], runs[k]
        right_turn = np.dot(d_out, _right_of(d_in)) > 0
        radius = _turn_radius(
            7.0 if right_turn else 11.0, right_turn, (offset_in, offset_out), (half_in, half_out)
        )
        leg_in = np.linalg.norm(corners[k] - cursor)
        leg_out = np.linalg.norm(corners[k + 1] - corners[k])
        radius = min(radius, 0.45 * leg_in, 0.45 * leg_out)
        t1 = corners[k] - d_in * radius
        t2 = corners[k] + d_out * radius
        centre = t1 + d_out * radius
        pieces.append(("line", cursor, d_in, float(np.linalg.norm(t1 - cursor))))
        pieces.append(("arc", centre, t1 - centre, t2 - centre, radius, radius * math.pi / 2))
        cursor = t2
    pieces.append(("line", cursor, runs[-1][0], float(np.linalg.norm(corners[-1] - cursor))))
    return Path(tuple(pieces))


def _wobble(rng: np.random.Generator, times: np.ndarray, amplitude_rad: float) -> np.ndarray:
    """Smooth small oscillation (suspension, road): a sum of three sines."""
    out = np.zeros_like(times)
    for _ in range(3):
        out += (
            amplitude_rad
            / 3
            * np.sin(2 * np.pi * rng.uniform(0.2, 1.5) * times + rng.uniform(0, 2 * np.pi))
        )
    return out


def _straight_start(scene: layout.Scene, rng: np.random.Generator):
    """The start of a random interior street: centre-line point (x, z), heading, street row."""
    along_x = bool(rng.random() < 0.5)
    i = int(rng.integers(1, scene.n_streets - 1))
    sign = 1.0 if rng.random() < 0.5 else -1.0
    if along_x:
        street = scene.streets_z[i]
        span = scene.street_x_positions
        centre = np.array([span[0] if sign > 0 else span[-1], street[layout.S_POS]])
        heading = math.pi / 2 if sign > 0 else -math.pi / 2
    else:
        street = scene.streets_x[i]
        span = scene.street_z_positions
        centre = np.array([street[layout.S_POS], span[0] if sign > 0 else span[-1]])
        heading = 0.0 if sign > 0 else math.pi
    return centre, heading, street


def _unit(heading: float) -> np.ndarray:
    """Horizontal unit vector (x, z) of a heading."""
    return np.array([math.sin(heading), math.cos(heading)])


def camera_poses(
    scene: layout.Scene,
    n_frames: int,
    motion: str,
    rng: np.random.Generator,
    options: RenderOptions,
):
    """Camera-to-world poses ``(N, 4, 4)`` of a motion, and timestamps ``(N,)`` at 10 Hz."""
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
    times = np.arange(n_frames) / FPS
    height = options.camera_height_m or rigs.KITTI_CAMERA_HEIGHT_M
    frames = np.arange(n_frames)[:, None]
    if motion == "drive":
        step = options.speed_mps / FPS
        path = _random_route(scene, rng, n_frames * step)
        points, tangents = path.evaluate(np.arange(n_frames) * step)
        heading = np.arctan2(tangents[:, 0], tangents[:, 1])
        jitter = math.radians(options.jitter_deg)
        pitch = _wobble(rng, times, jitter)
        roll = _wobble(rng, times, jitter)
        positions = np.stack([points[:, 0], np.full(n_frames, -height), points[:, 1]], -1)
        return rigs.make_poses(positions, heading, pitch, roll), times
    centre, heading, street = _straight_start(scene, rng)
    lane = centre + _right_of(_unit(heading)) * _lane_offset(street)
    if motion == "forward":
        first = rigs.make_poses([[lane[0], -height, lane[1]]], heading)[0]
        positions = first[:3, 3] + frames * options.step_m * first[:3, 2]
        return rigs.make_poses(positions, np.full(n_frames, heading)), times
    if motion == "lateral":
        # Look across the street from near one curb at the far side's facades, moving along the
        # street: the translation is the camera's x axis.
        side = 1.0 if rng.random() < 0.5 else -1.0
        look_heading = heading + side * math.pi / 2
        near_curb = centre - _unit(look_heading) * (float(street[layout.S_HALF]) - 1.2)
        base = near_curb + _unit(heading) * 20.0
        first = rigs.make_poses([[base[0], -height, base[1]]], look_heading)[0]
        positions = first[:3, 3] + frames * options.step_m * first[:3, 0]
        return rigs.make_poses(positions, np.full(n_frames, look_heading)), times
    # rotate: pan about the camera's vertical axis from a fixed point in the lane.
    base = lane + _unit(heading) * rng.uniform(20.0, 60.0)
    headings = heading + np.radians(options.rotate_deg) * np.arange(n_frames)
    positions = np.tile([base[0], -height, base[1]], (n_frames, 1))
    return rigs.make_poses(positions, headings), times


def _lane_position(scene: layout.Scene, rng: np.random.Generator):
    """A random point in the travel lanes of a random street, between its first and last
    crossing (30 m beyond): ``(x, z)``, whether the street runs along ``X``, and its row."""
    along_x = rng.random() < 0.5
    table = scene.streets_z if along_x else scene.streets_x
    street = table[int(rng.integers(scene.n_streets))]
    span = scene.street_x_positions if along_x else scene.street_z_positions
    along = rng.uniform(span[0] - 30.0, span[-1] + 30.0)
    # Within the travel lanes, where a driving camera is (not in the parking lanes, which hold
    # parked cars, nor on the sidewalks, which hold lamps, signs and trees).
    travel = float(street[layout.S_LANES] * street[layout.S_LANE_W])
    lateral = rng.uniform(-1, 1) * max(travel - 0.9, 0.3)
    across = street[layout.S_POS] + lateral  # float32, as the pools rendered before have it
    position = (along, across) if along_x else (across, along)
    return position, along_x


def _drive_angles(rng: np.random.Generator, along_x: bool, fixed_height: float | None):
    """Heading along the street (either way) with a few degrees' spread (now and then up to
    40), camera height 1.25 to 1.9 m, pitch and roll of a degree or two (drawn in this order:
    the views rendered before the hand-held ones keep their pixels)."""
    sign = 1.0 if rng.random() < 0.5 else -1.0
    spread = rng.normal(0.0, math.radians(6.0)) if rng.random() < 0.85 else rng.uniform(-0.7, 0.7)
    if along_x:
        heading = (math.pi / 2 if sign > 0 else -math.pi / 2) + spread
    else:
        heading = (0.0 if sign > 0 else math.pi) + spread
    height = fixed_height or rng.uniform(1.25, 1.9)
    pitch = np.clip(rng.normal(0.0, math.radians(1.5)), -0.09, 0.09)
    roll = np.clip(rng.normal(0.0, math.radians(1.0)), -0.07, 0.07)
    return heading, pitch, roll, height


def _handheld_angles(rng: np.random.Generator, along_x: bool, fixed_height: float | None):
    """Any heading; eye height 1.4 to 1.9 m; pitch mostly level, up to 25 degrees up (a
    facade, a tower) and 12 down; roll of a few degrees."""
    heading = rng.uniform(-math.pi, math.pi)
    height = fixed_height or rng.uniform(1.4, 1.9)
    pitch = np.clip(rng.normal(math.radians(3.0), math.radians(8.0)), -0.21, 0.44)
    roll = np.clip(rng.normal(0.0, math.radians(2.5)), -0.1, 0.1)
    return heading, pitch, roll, height


OVERLOOK_HEIGHT_M = (4.0, 60.0)
OVERLOOK_CLEARANCE_M = 1.0


def _overlook_angles(rng: np.random.Generator, fixed_height: float | None):
    """Any heading; 4 to 60 m up (log-uniform: a window or a roof more often than a drone);
    pitch 3 to 45 degrees down; roll of a degree or two."""
    heading = rng.uniform(-math.pi, math.pi)
    height = fixed_height or math.exp(rng.uniform(*np.log(OVERLOOK_HEIGHT_M)))
    pitch = -rng.uniform(math.radians(3.0), math.radians(45.0))
    roll = np.clip(rng.normal(0.0, math.radians(1.5)), -0.07, 0.07)
    return heading, pitch, roll, height


def _clearance(centre: np.ndarray, boxes: np.ndarray) -> float:
    """Distance from ``centre`` to the nearest of ``boxes`` ``(N, 6)`` (0 inside one)."""
    boxes = boxes.astype(np.float64)
    gap = np.maximum(np.maximum(boxes[:, :3] - centre, centre - boxes[:, 3:]), 0.0)
    return float(np.sqrt((gap * gap).sum(-1)).min())


def _most_open(draw, solids: np.ndarray, needed_m: float, tries: int):
    """The first of up to ``tries`` draws whose camera centre is ``needed_m`` clear of
    ``solids`` (:func:`_clearance`), or the most open of them if none is. ``draw()`` returns
    ``(centre, pose)``; the pose is what is kept."""
    best, best_clearance = None, -1.0
    for _ in range(tries):
        centre, pose = draw()
        clearance = _clearance(centre, solids)
        if clearance > best_clearance:
            best, best_clearance = pose, clearance
        if clearance >= needed_m:
            break
    return best


def _solid_bounds(scene: layout.Scene) -> np.ndarray:
    """The boxes of ``scene`` and the bounding boxes of its tree crowns, ``(N, 6)``."""
    crowns = scene.ellipsoids[: scene.n_ellipsoids]
    crown_boxes = np.concatenate([crowns[:, :3] - crowns[:, 3:], crowns[:, :3] + crowns[:, 3:]], 1)
    return np.concatenate([scene.boxes[: scene.n_boxes], crown_boxes])


ROOM_WALL_CLEARANCE_M = 0.45
ROOM_FURNITURE_CLEARANCE_M = 0.3
ROOM_VIEW_DEPTH_M = 1.8


def _distance_to_wall(x, z, heading, room) -> float:
    """Horizontal distance from ``(x, z)`` along ``heading`` to the room's walls."""
    x0, z0, x1, z1 = room[:4]
    dx, dz = math.sin(heading), math.cos(heading)
    tx = (x1 - x) / dx if dx > 1e-9 else (x0 - x) / dx if dx < -1e-9 else math.inf
    tz = (z1 - z) / dz if dz > 1e-9 else (z0 - z) / dz if dz < -1e-9 else math.inf
    return min(tx, tz)


def _room_pose(scene: layout.Scene, rng: np.random.Generator, fixed_height: float | None):
    """A camera inside the room of ``scene``: at least 0.45 m from its walls and 0.3 m from
    any furniture, 0.9 to 1.8 m above the floor (at least 0.3 m below the ceiling), heading
    anywhere that looks at least 1.8 m across the room (a photograph frames the room, not the
    wall in front of it), pitch mostly a little down (a table, a shelf; -20 to +15 degrees),
    roll of a few degrees."""
    x0, z0, x1, z1, height = (float(v) for v in scene.room)

    def draw():
        x = rng.uniform(x0 + ROOM_WALL_CLEARANCE_M, x1 - ROOM_WALL_CLEARANCE_M)
        z = rng.uniform(z0 + ROOM_WALL_CLEARANCE_M, z1 - ROOM_WALL_CLEARANCE_M)
        h = fixed_height or rng.uniform(0.9, min(1.8, height - 0.3))
        centre = np.array([x, -h, z])
        return centre, centre

    # The most open of the tries, if none is clear (a crowded room).
    boxes = scene.boxes[: scene.n_boxes]
    centre = _most_open(draw, boxes, ROOM_FURNITURE_CLEARANCE_M, tries=200)
    x, z = centre[0], centre[2]
    headings = rng.uniform(-math.pi, math.pi, 32)
    depths = [_distance_to_wall(x, z, a, scene.room) for a in headings]
    deep = [a for a, depth in zip(headings, depths, strict=True) if depth >= ROOM_VIEW_DEPTH_M]
    heading = deep[0] if deep else headings[int(np.argmax(depths))]
    pitch = np.clip(rng.normal(math.radians(-3.0), math.radians(7.0)), -0.35, 0.26)
    roll = np.clip(rng.normal(0.0, math.radians(2.5)), -0.1, 0.1)
    return rigs.make_poses([centre], heading, pitch, roll)[0]


def random_view_poses(
    scene: layout.Scene, n_views: int, rng: np.random.Generator, options: RenderOptions
):
    """Independent random viewpoints in ``scene``: poses ``(N, 4, 4)``.

    On the streets (``options.viewpoint`` "drive" or "handheld"): anywhere along a random
    street between its first and last crossing, laterally within the travel lanes. "drive":
    looking along the street (either way) with a heading spread of a few degrees (now and then
    up to 40), pitch and roll of a degree or two, camera height 1.25 to 1.9 m. "handheld": any
    heading, pitch -12 to +25 degrees (3 up on average), roll of a few degrees, height 1.4 to
    1.9 m. "overlook": above the travel lanes, any heading, 4 to 60 m up, pitch 3 to 45
    degrees down (``_overlook_angles``). "indoor" (a room scene): see ``_room_pose``.
    """
    if options.viewpoint == "indoor":
        if scene.room is None:
            raise ValueError("the indoor viewpoint needs a room scene (jaxcal.scenes.rooms)")
        return np.stack([_room_pose(scene, rng, options.camera_height_m) for _ in range(n_views)])
    if options.viewpoint == "overlook":
        solids = _solid_bounds(scene)
        return np.stack(
            [_overlook_pose(scene, solids, rng, options.camera_height_m) for _ in range(n_views)]
        )
    angles = _handheld_angles if options.viewpoint == "handheld" else _drive_angles
    poses = np.zeros((n_views, 4, 4))
    for v in range(n_views):
        (x, z), along_x = _lane_position(scene, rng)
        heading, pitch, roll, height = angles(rng, along_x, options.camera_height_m)
        poses[v] = rigs.make_poses([[x, -height, z]], heading, pitch, roll)[0]
    return poses


def _overlook_pose(
    scene: layout.Scene, solids: np.ndarray, rng: np.random.Generator, fixed_height: float | None
):
    """A camera above the travel lanes (``_overlook_angles``), at least 1 m from any of
    ``solids`` (:func:`_solid_bounds`: boxes and tree crowns): a traffic light or a tree over
    the lane moves it to another spot (the most open of 50)."""

    def draw():
        (x, z), _ = _lane_position(scene, rng)
        heading, pitch, roll, height = _overlook_angles(rng, fixed_height)
        centre = np.array([x, -height, z])
        return centre, (centre, heading, pitch, roll)

    centre, heading, pitch, roll = _most_open(draw, solids, OVERLOOK_CLEARANCE_M, tries=50)
    return rigs.make_poses([centre], heading, pitch, roll)[0]


# ---- public entry points -----------------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def scene_of(seed: int, config: layout.SceneConfig | None = None) -> layout.Scene:
    """``layout.make_scene`` cached by seed: a data source asks for views of a scene often."""
    return layout.make_scene(seed, config=config or layout.SceneConfig())


@functools.lru_cache(maxsize=16)
def room_of(seed: int, config: layout.SceneConfig | None = None) -> layout.Scene:
    """``rooms.make_room`` cached by seed."""
    return rooms.make_room(seed, config=config or layout.SceneConfig())


def _result(images, depth, K, poses, times):
    return {
        "images": images,
        "depth": depth.astype(np.float32),
        "K": np.asarray(K, np.float32),
        "poses": np.asarray(poses, np.float64),
        "timestamps": np.asarray(times, np.float64),
    }


def _intrinsics(K, hw) -> np.ndarray:
    return rigs.kitti_K(hw) if K is None else rigs.check_K(K)


def _keys(seed: int, salt: int, n: int):
    base = jax.random.fold_in(jax.random.key(int(seed) % (2**31)), salt % (2**31))
    return jax.random.split(base, n)


def render_sequence(
    seed: int, n_frames: int, *, motion: str = "drive", size=rigs.KITTI_HW, K=None, **opts
) -> dict:
    """Render a sequence of the street scene ``seed`` with exact poses.

    Returns ``images (N, H, W, 3) uint8``, ``depth (N, H, W) float32`` (z-depth in metres,
    ``inf`` for the sky), ``K (3, 3) float32``, ``poses (N, 4, 4) float64`` camera-to-world
    (x right, y down, z forward), ``timestamps (N,)`` seconds at 10 Hz. Motions: ``drive``
    (about 1 m a frame along a random route, turning at intersections), ``forward`` (pure
    translation along the optical axis), ``lateral`` (a camera looking across the street,
    translating along its x axis), ``rotate`` (pure pan about the camera's y axis).
    ``opts``: see ``RenderOptions``.
    """
    options = _options(opts)
    n_frames = _check_count(n_frames, "n_frames")
    hw = _check_size(size)
    K = _intrinsics(K, hw)
    scene = scene_of(seed, options.scene_config)
    rng = np.random.default_rng(np.random.Philox(key=[int(seed), 0x5E0]))
    poses, times = camera_poses(scene, n_frames, motion, rng, options)
    look = options.look or (appearance.sample_look(rng) if options.randomize else Look())
    sensor = options.sensor or (appearance.sample_sensor(rng) if options.randomize else Sensor())
    looks = appearance.stack_pytrees([look] * n_frames)
    sensors = appearance.stack_pytrees([sensor] * n_frames)
    render_times = times if options.moving_cars else np.zeros_like(times)
    images, depth = render_cameras(
        scene,
        K,
        poses,
        looks,
        sensors,
        render_times,
        _keys(seed, 1, n_frames),
        hw=hw,
        cfg=options.trace_config(),
        batch=options.batch,
    )
    return _result(unit_to_uint8(images), depth, K, poses, times)


def render_views(
    seed: int, n_views: int, *, size=rigs.KITTI_HW, K=None, view_seed: int = 0, **opts
) -> dict:
    """Render ``n_views`` independent random views of the street scene ``seed`` (of its room
    with ``viewpoint="indoor"``, ``jaxcal.scenes.rooms``).

    Deterministic in ``(seed, view_seed, n_views, size, K, opts)``. Each view has its own
    position, heading, pitch, roll and camera height (``random_view_poses``), its own random
    look and sensor (unless ``randomize=False`` or a fixed ``look`` / ``sensor`` is given) and
    a random moment of the traffic. Returns the dict of ``render_sequence`` (timestamps are the
    traffic times).
    """
    options = _options(opts)
    n_views = _check_count(n_views, "n_views")
    if not isinstance(view_seed, (int, np.integer)) or view_seed < 0:
        raise ValueError(f"view_seed must be a non-negative integer, got {view_seed!r}")
    hw = _check_size(size)
    K = _intrinsics(K, hw)
    scene_maker = room_of if options.viewpoint == "indoor" else scene_of
    scene = scene_maker(seed, options.scene_config)
    rng = np.random.default_rng(np.random.Philox(key=[int(seed), int(view_seed) + 1]))
    poses = random_view_poses(scene, n_views, rng, options)
    randomize = True if options.randomize is None else options.randomize
    looks = [
        options.look or (appearance.sample_look(rng) if randomize else Look())
        for _ in range(n_views)
    ]
    sensors = [
        options.sensor or (appearance.sample_sensor(rng) if randomize else Sensor())
        for _ in range(n_views)
    ]
    times = rng.uniform(0.0, 30.0, n_views) if options.moving_cars else np.zeros(n_views)
    images, depth = render_cameras(
        scene,
        K,
        poses,
        appearance.stack_pytrees(looks),
        appearance.stack_pytrees(sensors),
        times,
        _keys(seed, 2 + int(view_seed), n_views),
        hw=hw,
        cfg=options.trace_config(),
        batch=options.batch,
    )
    images = unit_to_uint8(images)
    if options.jpeg is not None:
        lo, hi = options.jpeg
        for v in range(n_views):
            if rng.random() < 0.5:
                images[v] = _jpeg(images[v], int(rng.integers(lo, hi + 1)))
    return _result(images, depth, K, poses, times)
