"""Street scenes from a seed: a grid city described by fixed-size numpy arrays.

The city is a grid of straight streets (some along ``Z``, some along ``X``) crossing at right
angles; the blocks between them carry sidewalks with curbs, rows of buildings with varied
setbacks, widths, depths and heights (dense city rows or residential houses with yards, hedges
and fences), street lamps, signs, traffic lights, trees, and parked and moving cars. Everything
is an axis-aligned box or, for tree crowns, an axis-aligned ellipsoid, so that the ray caster
needs only slab and quadric tests. Road markings, crosswalks, facade windows, doors and ledges
are procedural textures evaluated by the shader from the arrays below.

World frame (see ``rigs``): ``X`` east, ``Y`` down, ``Z`` north, road surface at ``Y = 0``,
lengths in metres. Arrays are padded to fixed capacities so that one compiled renderer serves
every scene: padded boxes sit far away, below the ground, and never reach a frame.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# ---- material vectors ------------------------------------------------------------------------
# One row of MAT_SIZE float32 per primitive: kind, two colours (linear RGB albedo), ten
# kind-specific parameters, a per-primitive random seed.
MAT_SIZE = 18
N_PARAMS = 10
M_KIND, M_RGB, M_RGB2, M_P, M_SEED = 0, slice(1, 4), slice(4, 7), 7, 17

(
    FACADE,
    SIDEWALK,
    CAR,
    GLASS,
    DARK,
    METAL,
    SIGN,
    TRUNK,
    HEDGE,
    FENCE,
    PLAIN,
    LAMP,
    FOLIAGE,
) = range(13)
KIND_NAMES = (
    "facade sidewalk car glass dark metal sign trunk hedge fence plain lamp foliage".split()
)

# Face codes: which side of a box faces the street (facade doors) or the driving direction (cars).
FACE_NEG_X, FACE_POS_X, FACE_NEG_Z, FACE_POS_Z = range(4)

# Facade style bits (parameter 6).
STYLE_SHOP, STYLE_LEDGES, STYLE_PANELS, STYLE_MULLIONS, STYLE_SILLS, STYLE_BRICK = (
    1,
    2,
    4,
    8,
    16,
    32,
)

# Street table columns.
S_POS, S_HALF, S_LANE_W, S_LANES, S_PARK, S_CENTRE, S_EDGE, S_CROSSWALK = range(8)
STREET_COLUMNS = 8
CENTRE_NONE, CENTRE_DASHED_WHITE, CENTRE_DOUBLE_YELLOW, CENTRE_DASHED_YELLOW = range(4)

FAR_AWAY = 1.0e6
CURB_M = 0.15
SKYLINE_RADIUS_M = 2500.0  # the far background's distance


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """What a seed may build; capacities fix array shapes (one compile for all scenes)."""

    n_streets: int = 5
    block_m: tuple[float, float] = (65.0, 150.0)
    outer_block_m: tuple[float, float] = (60.0, 90.0)
    urban: tuple[float, float] = (0.0, 1.0)
    # Capacities of the padded arrays (one compiled renderer for every seed). Over train seeds
    # 1000-1999 the largest scene needs 6713 boxes and 3186 ellipsoids (seed 1436; p99 6056 and
    # 2862); culling keeps the cost of the padding small.
    max_boxes: int = 8192
    max_ellipsoids: int = 4096
    max_streets: int = 12
    skyline_bins: int = 1024

    def __post_init__(self):
        if not 2 <= self.n_streets <= self.max_streets:
            raise ValueError(f"n_streets must be in [2, {self.max_streets}], got {self.n_streets}")
        if not 20.0 <= self.block_m[0] <= self.block_m[1]:
            raise ValueError(f"block_m must be an increasing range >= 20 m, got {self.block_m}")


@dataclasses.dataclass(frozen=True)
class Scene:
    """A city as padded arrays (shapes fixed by ``SceneConfig``); ``n_*`` count the real rows.

    boxes (NB, 6) ``[x0, y0, z0, x1, y1, z1]``; box_material (NB, 18); box_velocity (NB, 3) m/s
    (moving cars); box_flags (NB, 2) ``[casts_shadow, vehicle]``; ellipsoids (NE, 6)
    ``[cx, cy, cz, rx, ry, rz]``; ellipsoid_material (NE, 18); streets_x (S, 8) the streets
    running along ``Z`` (``S_POS`` is their ``X``), streets_z (S, 8) those along ``X``;
    skyline (NS, 2) ``[elevation rad, brightness]`` of the far background by azimuth bin;
    room (5,) ``[x0, z0, x1, z1, height]`` the inside of a room (``jaxcal.scenes.rooms``), or
    None for a street scene.
    """

    seed: int
    boxes: np.ndarray
    box_material: np.ndarray
    box_velocity: np.ndarray
    box_flags: np.ndarray
    ellipsoids: np.ndarray
    ellipsoid_material: np.ndarray
    streets_x: np.ndarray
    streets_z: np.ndarray
    skyline: np.ndarray
    n_boxes: int
    n_ellipsoids: int
    n_streets: int
    urban: float
    room: np.ndarray | None = None

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays the renderer takes, by name."""
        names = (
            "boxes box_material box_velocity box_flags ellipsoids ellipsoid_material "
            "streets_x streets_z skyline"
        ).split()
        return {name: getattr(self, name) for name in names}

    @property
    def street_x_positions(self) -> np.ndarray:
        return self.streets_x[: self.n_streets, S_POS].astype(np.float64)

    @property
    def street_z_positions(self) -> np.ndarray:
        return self.streets_z[: self.n_streets, S_POS].astype(np.float64)


# ---- palettes (linear RGB albedo) ------------------------------------------------------------

FACADE_COLOURS = np.array(
    [
        [0.42, 0.17, 0.11],  # red brick
        [0.55, 0.28, 0.18],  # light brick
        [0.70, 0.60, 0.44],  # sandstone
        [0.78, 0.76, 0.70],  # off-white render
        [0.55, 0.55, 0.53],  # concrete
        [0.30, 0.30, 0.32],  # dark grey panels
        [0.72, 0.56, 0.30],  # ochre
        [0.50, 0.58, 0.62],  # grey blue
        [0.60, 0.66, 0.52],  # pale green
        [0.40, 0.30, 0.22],  # brown
        [0.82, 0.70, 0.58],  # peach
        [0.62, 0.62, 0.66],  # light grey
    ],
    np.float32,
)
TRIM_COLOURS = np.array(
    [[0.85, 0.85, 0.82], [0.12, 0.12, 0.13], [0.45, 0.42, 0.38], [0.30, 0.20, 0.14]], np.float32
)
CAR_COLOURS = np.array(
    [
        [0.80, 0.80, 0.80],
        [0.05, 0.05, 0.06],
        [0.35, 0.36, 0.38],
        [0.55, 0.56, 0.58],
        [0.45, 0.04, 0.03],
        [0.05, 0.10, 0.35],
        [0.10, 0.20, 0.12],
        [0.60, 0.50, 0.35],
        [0.80, 0.70, 0.10],
        [0.20, 0.30, 0.50],
    ],
    np.float32,
)
SIGN_COLOURS = np.array(
    [[0.05, 0.15, 0.55], [0.65, 0.04, 0.03], [0.80, 0.65, 0.05], [0.05, 0.35, 0.12]], np.float32
)


def material(kind, rgb, rgb2=(0.0, 0.0, 0.0), params=(), seed=0.0) -> np.ndarray:
    """One material row ``(MAT_SIZE,) float32``."""
    if len(params) > N_PARAMS:
        raise ValueError(f"a material takes at most {N_PARAMS} parameters, got {len(params)}")
    row = np.zeros(MAT_SIZE, np.float32)
    row[M_KIND] = kind
    row[M_RGB] = rgb
    row[M_RGB2] = rgb2
    row[M_P : M_P + len(params)] = params
    row[M_SEED] = seed
    return row


class Builder:
    """Collects primitives while a scene is generated."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.boxes, self.box_material, self.box_velocity, self.box_flags = [], [], [], []
        self.ellipsoids, self.ellipsoid_material = [], []

    def seed(self) -> float:
        return float(self.rng.uniform(0.0, 1000.0))

    def box(self, lo, hi, mat, *, shadow=True, vehicle=False, velocity=(0.0, 0.0, 0.0)):
        lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
        self.boxes.append(np.concatenate([lo, hi]))
        self.box_material.append(mat)
        self.box_velocity.append(np.asarray(velocity, np.float32))
        self.box_flags.append(np.array([float(shadow), float(vehicle)], np.float32))

    def ellipsoid(self, centre, radii, mat):
        self.ellipsoids.append(np.concatenate([centre, radii]))
        self.ellipsoid_material.append(mat)


def xyz(x, height_m, z):
    """World point from ground coordinates and a height above the road (Y points down)."""
    return np.array([x, -height_m, z], np.float32)


# ---- the street grid ---------------------------------------------------------------------------


def _street_row(rng: np.random.Generator, position: float, urban: float) -> np.ndarray:
    lanes = int(rng.choice([1, 1, 2], p=[0.35, 0.35, 0.3]) if urban > 0.4 else 1)
    lane_w = rng.uniform(2.9, 3.6)
    parking = rng.uniform(2.0, 2.5) if rng.random() < 0.7 else 0.0
    half = lanes * lane_w + parking + 0.3
    if lanes == 2:
        centre = rng.choice([CENTRE_DOUBLE_YELLOW, CENTRE_DASHED_WHITE])
    else:
        centre = rng.choice(
            [CENTRE_NONE, CENTRE_DASHED_WHITE, CENTRE_DASHED_YELLOW, CENTRE_DOUBLE_YELLOW],
            p=[0.2, 0.4, 0.2, 0.2],
        )
    edge = float(rng.random() < 0.6)
    crosswalk = float(rng.uniform(0.2, 1.0) if rng.random() < 0.8 else 0.0)
    row = np.zeros(STREET_COLUMNS, np.float32)
    row[[S_POS, S_HALF, S_LANE_W, S_LANES, S_PARK, S_CENTRE, S_EDGE, S_CROSSWALK]] = (
        position,
        half,
        lane_w,
        lanes,
        parking,
        centre,
        edge,
        crosswalk,
    )
    return row


def _street_table(rng, cfg: SceneConfig, urban: float) -> np.ndarray:
    gaps = rng.uniform(*cfg.block_m, size=cfg.n_streets - 1)
    positions = np.concatenate([[0.0], np.cumsum(gaps)])
    positions -= positions.mean()
    table = np.zeros((cfg.max_streets, STREET_COLUMNS), np.float32)
    table[:, S_POS] = FAR_AWAY + np.arange(cfg.max_streets)
    for i, position in enumerate(positions):
        table[i] = _street_row(rng, position, urban)
    return table


# ---- buildings ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Side:
    """A block side: its curb line from ``origin`` along ``along``; buildings lie ``inward``."""

    origin: np.ndarray  # (2,) world (x, z) of the side's start on the curb line
    along: np.ndarray  # (2,) unit
    inward: np.ndarray  # (2,) unit, into the block
    length: float
    face: int  # face code of the street-facing facades
    street: np.ndarray  # the street table row this side faces
    depth_room: float  # metres from curb to the block's middle

    def point(self, a, n) -> np.ndarray:
        return self.origin + self.along * a + self.inward * n


def _facade_material(rng, builder: Builder, face: int, urban_row: bool, floors: int):
    palette = int(rng.integers(len(FACADE_COLOURS)))
    colour = FACADE_COLOURS[palette] * rng.uniform(0.8, 1.15, 3)
    trim = TRIM_COLOURS[rng.integers(len(TRIM_COLOURS))]
    floor_h = rng.uniform(2.9, 3.5) if urban_row else rng.uniform(2.6, 3.0)
    column = rng.uniform(1.5, 3.0) if urban_row else rng.uniform(2.2, 3.4)
    win_w = rng.uniform(0.4, 0.8) if urban_row else rng.uniform(0.35, 0.55)
    win_h = rng.uniform(0.4, 0.72)
    ground_h = rng.uniform(3.6, 5.0) if urban_row else floor_h
    style = 0
    if urban_row and rng.random() < 0.65:
        style |= STYLE_SHOP
    if rng.random() < 0.55:
        style |= STYLE_LEDGES
    if rng.random() < (0.35 if urban_row else 0.1):
        style |= STYLE_PANELS
    if rng.random() < 0.5:
        style |= STYLE_MULLIONS
    if rng.random() < 0.6:
        style |= STYLE_SILLS
    if palette < 2 and rng.random() < 0.8:  # the brick palettes
        style |= STYLE_BRICK
    door = rng.uniform(0.1, 0.9)
    glass = rng.uniform(0.3, 1.0)
    params = (floor_h, column, win_w, win_h, ground_h, face, style, door, glass)
    return material(FACADE, np.clip(colour, 0.02, 0.95), trim, params, builder.seed()), (
        ground_h + (floors - 1) * floor_h
    )


def _building_row(rng, builder: Builder, side: _Side, start: float, end: float, urban_row: bool):
    """Fill ``[start, end]`` of a side with buildings; returns ``(a0, a1, depth from curb)``."""
    cursor, claims = start, []
    sidewalk = 2.5 if urban_row else 1.8
    max_depth = max(4.0, side.depth_room - 1.0)
    while end - cursor > 5.0:
        if urban_row:
            width = min(rng.uniform(7.0, 28.0), end - cursor)
            setback = sidewalk + (
                rng.uniform(2.0, 6.0) if rng.random() < 0.15 else rng.uniform(0, 0.6)
            )
            depth = min(rng.uniform(10.0, 24.0), max_depth - setback)
            floors = int(rng.choice(np.arange(2, 13), p=_floor_weights()))
            gap_after = rng.uniform(2.0, 4.0) if rng.random() < 0.12 else 0.0
            if rng.random() < 0.05:  # a parking lot or a plaza
                cursor += rng.uniform(10.0, 25.0)
                continue
        else:
            width = min(rng.uniform(8.0, 15.0), end - cursor)
            setback = sidewalk + rng.uniform(3.5, 10.0)
            depth = min(rng.uniform(8.0, 13.0), max_depth - setback)
            floors = int(rng.choice([1, 2, 2, 3]))
            gap_after = rng.uniform(3.0, 9.0)
        if depth < 3.0 or width < 4.0:
            cursor += width
            continue
        mat, body_h = _facade_material(rng, builder, side.face, urban_row, floors)
        height = body_h + (rng.uniform(0.3, 1.5) if urban_row else rng.uniform(0.2, 0.6))
        p0 = side.point(cursor, setback)
        p1 = side.point(cursor + width, setback + depth)
        builder.box(xyz(p0[0], height, p0[1]), xyz(p1[0], 0.0, p1[1]), mat)
        if rng.random() < (0.25 if urban_row else 0.35):  # a set-back top storey or attic
            inset = rng.uniform(1.0, 2.5)
            if width > 2 * inset + 3 and depth > 2 * inset + 2:
                top = height + rng.uniform(2.0, 3.2)
                q0 = side.point(cursor + inset, setback + inset)
                q1 = side.point(cursor + width - inset, setback + depth - inset)
                roof_mat = mat.copy()
                roof_mat[M_SEED] = builder.seed()
                builder.box(xyz(q0[0], top, q0[1]), xyz(q1[0], height, q1[1]), roof_mat)
        if urban_row and rng.random() < 0.3:  # a cornice slab
            c0 = side.point(cursor - 0.2, setback - 0.35)
            c1 = side.point(cursor + width + 0.2, setback + 0.3)
            trim = material(PLAIN, mat[M_RGB2] * 0.9 + 0.05, params=(0.0,), seed=builder.seed())
            builder.box(xyz(c0[0], height + 0.35, c0[1]), xyz(c1[0], height, c1[1]), trim)
        if not urban_row:
            _front_yard(rng, builder, side, cursor, width, setback, sidewalk)
        claims.append((cursor, cursor + width, setback + depth))
        cursor += width + gap_after
    return claims


def _floor_weights() -> np.ndarray:
    w = np.array([6, 9, 10, 9, 7, 5, 4, 3, 2, 1.5, 1.0])
    return w / w.sum()


def _front_yard(rng, builder: Builder, side: _Side, a0: float, width: float, setback, sidewalk):
    """Hedge or fence on the property line with a driveway gap; sometimes a yard tree."""
    line = sidewalk + 0.4
    kind = rng.choice(["hedge", "fence", "none"], p=[0.4, 0.35, 0.25])
    gap0 = a0 + rng.uniform(0.2, 0.6) * width
    pieces = [(a0 - 1.0, gap0), (gap0 + rng.uniform(2.8, 4.0), a0 + width + 1.0)]
    for s0, s1 in pieces:
        if s1 - s0 < 1.0 or kind == "none":
            continue
        if kind == "hedge":
            thick, height = rng.uniform(0.6, 1.0), rng.uniform(0.8, 1.7)
            colour = np.array([0.10, 0.22, 0.07]) * rng.uniform(0.7, 1.3)
            mat = material(HEDGE, colour, colour * 0.6, seed=builder.seed())
        else:
            thick, height = 0.06, rng.uniform(0.9, 1.6)
            colour = TRIM_COLOURS[rng.integers(len(TRIM_COLOURS))] * rng.uniform(0.8, 1.1)
            mat = material(FENCE, colour, colour * 0.5, params=(rng.uniform(0.12, 0.25),))
            mat[M_SEED] = builder.seed()
        p0 = side.point(s0, line)
        p1 = side.point(s1, line + thick)
        builder.box(xyz(p0[0], height, p0[1]), xyz(p1[0], 0.0, p1[1]), mat)
    if rng.random() < 0.5 and setback - line > 3.0:
        spot = side.point(
            a0 + rng.uniform(0.1, 0.9) * width, line + rng.uniform(1.5, setback - line - 1.0)
        )
        _tree(rng, builder, spot, scale=rng.uniform(0.9, 1.4))


# ---- street furniture --------------------------------------------------------------------------


def _tree(rng, builder: Builder, spot, scale=1.0):
    trunk_h = rng.uniform(2.3, 3.6) * scale
    trunk_w = rng.uniform(0.2, 0.36) * scale
    radius = rng.uniform(1.3, 2.4) * scale
    bark = np.array([0.16, 0.11, 0.07]) * rng.uniform(0.7, 1.3)
    builder.box(
        xyz(spot[0] - trunk_w / 2, trunk_h + radius * 0.5, spot[1] - trunk_w / 2),
        xyz(spot[0] + trunk_w / 2, 0.0, spot[1] + trunk_w / 2),
        material(TRUNK, bark, seed=builder.seed()),
    )
    leaf = np.array([0.07, 0.16, 0.04]) * rng.uniform(0.6, 1.4, 3)
    if rng.random() < 0.12:  # autumn
        leaf = np.array([0.36, 0.2, 0.04]) * rng.uniform(0.7, 1.2, 3)
    radii = np.array([radius, radius * rng.uniform(0.85, 1.3), radius * rng.uniform(0.85, 1.15)])
    centre = xyz(spot[0], trunk_h + radii[1] * 0.85, spot[1])
    mat = material(FOLIAGE, leaf, leaf * 0.4, seed=builder.seed())
    builder.ellipsoid(centre, radii.astype(np.float32), mat)
    # Two smaller lobes break the ball into a clumpy crown.
    for _ in range(2):
        angle = rng.uniform(0, 2 * np.pi)
        shift = np.array([np.cos(angle), 0.0, np.sin(angle)]) * radius * rng.uniform(0.45, 0.7)
        shift[1] = -radius * rng.uniform(-0.4, 0.35)
        lobe = radii * rng.uniform(0.55, 0.75)
        builder.ellipsoid(centre + shift.astype(np.float32), lobe.astype(np.float32), mat)


def _lamp(rng, builder: Builder, side: _Side, a: float, height: float):
    base = side.point(a, 0.55)
    metal = np.array([0.22, 0.23, 0.24]) * rng.uniform(0.7, 1.4)
    mat = material(METAL, metal, seed=builder.seed())
    w = 0.09
    builder.box(xyz(base[0] - w, height, base[1] - w), xyz(base[0] + w, 0.0, base[1] + w), mat)
    tip = side.point(a, 0.55 - 1.8)
    arm_lo = np.minimum(base, tip) - 0.05
    arm_hi = np.maximum(base, tip) + 0.05
    builder.box(xyz(arm_lo[0], height, arm_lo[1]), xyz(arm_hi[0], height - 0.12, arm_hi[1]), mat)
    head0, head1 = side.point(a - 0.2, 0.55 - 1.9), side.point(a + 0.2, 0.55 - 1.3)
    builder.box(
        xyz(head0[0], height + 0.05, head0[1]),
        xyz(head1[0], height - 0.25, head1[1]),
        material(LAMP, (0.75, 0.75, 0.7), metal, seed=builder.seed()),
    )


def _sign(rng, builder: Builder, side: _Side, a: float):
    base = side.point(a, 0.4)
    pole_h = rng.uniform(2.2, 2.8)
    metal = material(METAL, (0.45, 0.46, 0.47), seed=builder.seed())
    w = 0.035
    builder.box(xyz(base[0] - w, pole_h, base[1] - w), xyz(base[0] + w, 0.0, base[1] + w), metal)
    size = rng.uniform(0.5, 0.8)
    tall = size * rng.choice([1.0, 1.0, 1.5])
    # The plate faces along the street: thin along the side direction.
    p0 = side.point(a - 0.03, 0.4 - size / 2)
    p1 = side.point(a + 0.03, 0.4 + size / 2)
    colour = SIGN_COLOURS[rng.integers(len(SIGN_COLOURS))]
    plate = material(
        SIGN, colour, (0.9, 0.9, 0.9), params=(float(rng.integers(3)),), seed=builder.seed()
    )
    builder.box(xyz(p0[0], pole_h + tall, p0[1]), xyz(p1[0], pole_h, p1[1]), plate)


def _traffic_light(rng, builder: Builder, side: _Side, a: float):
    base = side.point(a, 0.5)
    dark = material(DARK, (0.03, 0.03, 0.03), seed=builder.seed())
    w = 0.08
    builder.box(xyz(base[0] - w, 3.4, base[1] - w), xyz(base[0] + w, 0.0, base[1] + w), dark)
    h0, h1 = side.point(a - 0.15, 0.2), side.point(a + 0.15, 0.55)
    builder.box(xyz(h0[0], 3.6, h0[1]), xyz(h1[0], 2.6, h1[1]), dark)


def _car(rng, builder: Builder, centre_xz, heading_axis: int, direction: float, velocity=0.0):
    """A car as four boxes: body, cabin and two axles of wheels.

    ``heading_axis`` 0 drives along ``X``, 2 along ``Z``; ``direction`` is +1 or -1.
    """
    length = rng.uniform(3.8, 4.9)
    width = rng.uniform(1.7, 1.9)
    van = rng.random() < 0.15
    body_top = rng.uniform(0.95, 1.1) + (0.3 if van else 0.0)
    cabin_top = body_top + rng.uniform(0.42, 0.55)
    colour = CAR_COLOURS[rng.integers(len(CAR_COLOURS))] * rng.uniform(0.85, 1.1)
    face = (FACE_NEG_X, FACE_POS_X, FACE_NEG_Z, FACE_POS_Z)[
        (heading_axis // 2) * 2 + (direction > 0)
    ]
    body = material(CAR, np.clip(colour, 0, 1), params=(face,), seed=builder.seed())
    glass = material(GLASS, colour, params=(face,), seed=builder.seed())
    tyre = material(DARK, (0.025, 0.025, 0.025), seed=builder.seed())
    vel = np.zeros(3, np.float32)
    vel[heading_axis] = direction * velocity

    def box(a0, a1, w_half, y_top, y_bottom, mat):
        # a: along the car (front = +direction), w: across.
        lo, hi = np.zeros(2), np.zeros(2)
        ax = 0 if heading_axis == 0 else 1
        lo[ax], hi[ax] = centre_xz[ax] + direction * a0, centre_xz[ax] + direction * a1
        lo[1 - ax], hi[1 - ax] = centre_xz[1 - ax] - w_half, centre_xz[1 - ax] + w_half
        builder.box(
            xyz(lo[0], y_top, lo[1]), xyz(hi[0], y_bottom, hi[1]), mat, vehicle=True, velocity=vel
        )

    box(-length / 2, length / 2, width / 2, body_top, 0.28, body)
    cab_front = length * rng.uniform(0.05, 0.18) if not van else length * 0.35
    box(
        -length * rng.uniform(0.3, 0.42),
        cab_front,
        width / 2 - 0.08,
        cabin_top,
        body_top - 0.01,
        glass,
    )
    wheel_r = 0.32
    for at in (-length / 2 + 0.8, length / 2 - 0.85):
        box(at - wheel_r, at + wheel_r, width / 2 + 0.02, 2 * wheel_r, 0.0, tyre)


# Right-hand traffic: the direction cars park in along the curb of a side with this face code.
_PARKING_DIRECTION = {FACE_NEG_X: 1.0, FACE_POS_X: -1.0, FACE_NEG_Z: -1.0, FACE_POS_Z: 1.0}


def _furnish_side(
    rng, builder: Builder, side: _Side, urban_row: bool, tree_rate: float, car_rate: float
):
    street = side.street
    # Lamps on one side of the street, evenly spaced.
    if rng.random() < 0.75:
        spacing = rng.uniform(25.0, 40.0)
        height = rng.uniform(6.0, 8.5)
        for a in np.arange(rng.uniform(5, spacing), side.length - 5, spacing):
            _lamp(rng, builder, side, a, height)
    if rng.random() < tree_rate:
        spacing = rng.uniform(8.0, 14.0)
        offset = 1.5 if urban_row else 1.1
        for a in np.arange(rng.uniform(6, spacing), side.length - 6, spacing):
            if rng.random() < 0.85:
                _tree(
                    rng,
                    builder,
                    side.point(a + rng.uniform(-0.5, 0.5), offset),
                    scale=rng.uniform(0.8, 1.2),
                )
    for _ in range(rng.poisson(1.0)):
        _sign(rng, builder, side, rng.uniform(8.0, side.length - 8.0))
    if urban_row and rng.random() < 0.5:
        _traffic_light(rng, builder, side, 2.0)
        _traffic_light(rng, builder, side, side.length - 2.0)
    if street[S_PARK] > 0 and rng.random() < car_rate:
        cursor = rng.uniform(8.0, 14.0)
        fill = rng.uniform(0.3, 0.95)
        axis = 0 if abs(side.along[0]) > 0.5 else 2
        while cursor < side.length - 12.0:
            length = 5.5
            if rng.random() < fill:
                spot = side.point(cursor + length / 2, -street[S_PARK] / 2 - 0.1)
                _car(rng, builder, spot, axis, _PARKING_DIRECTION[side.face])
            cursor += length + rng.uniform(0.3, 3.0)


def _moving_cars(
    rng, builder: Builder, table: np.ndarray, n_streets: int, along_x: bool, span, density
):
    """Cars in the travel lanes (right-hand traffic), with a speed along the street."""
    for i in range(n_streets):
        street = table[i]
        for direction in (1.0, -1.0):
            for _ in range(rng.poisson(density * (span[1] - span[0]) / 100.0)):
                lane = rng.integers(int(street[S_LANES]))
                offset = (lane + 0.5) * street[S_LANE_W]
                along = rng.uniform(*span)
                speed = rng.uniform(4.0, 12.0)
                if along_x:  # driving +X keeps to the -Z side
                    centre = np.array([along, street[S_POS] - direction * offset])
                    _car(rng, builder, centre, 0, direction, speed)
                else:  # driving +Z keeps to the +X side
                    centre = np.array([street[S_POS] + direction * offset, along])
                    _car(rng, builder, centre, 2, direction, speed)


# ---- blocks ------------------------------------------------------------------------------------


def _block_edges(
    table: np.ndarray, n: int, outer, rng
) -> list[tuple[float, float, np.ndarray | None, np.ndarray | None]]:
    """Curb-to-curb extents between consecutive streets, with an outer ring beyond the last ones."""
    edges = [
        (
            table[0, S_POS] - table[0, S_HALF] - rng.uniform(*outer),
            table[0, S_POS] - table[0, S_HALF],
            None,
            table[0],
        )
    ]
    for k in range(n - 1):
        edges.append(
            (
                table[k, S_POS] + table[k, S_HALF],
                table[k + 1, S_POS] - table[k + 1, S_HALF],
                table[k],
                table[k + 1],
            )
        )
    last = table[n - 1]
    edges.append(
        (last[S_POS] + last[S_HALF], last[S_POS] + last[S_HALF] + rng.uniform(*outer), last, None)
    )
    return edges


def _sides_of_block(x0, x1, z0, z1, sx0, sx1, sz0, sz1) -> list[_Side]:
    """The block sides that face a street (outer-ring blocks face streets on fewer sides)."""
    half_x, half_z = (x1 - x0) / 2, (z1 - z0) / 2
    sides = []
    if sx0 is not None:  # west side, facing the street at x0
        sides.append(
            _Side(
                np.array([x0, z0]),
                np.array([0.0, 1.0]),
                np.array([1.0, 0.0]),
                z1 - z0,
                FACE_NEG_X,
                sx0,
                half_x,
            )
        )
    if sx1 is not None:
        sides.append(
            _Side(
                np.array([x1, z0]),
                np.array([0.0, 1.0]),
                np.array([-1.0, 0.0]),
                z1 - z0,
                FACE_POS_X,
                sx1,
                half_x,
            )
        )
    if sz0 is not None:
        sides.append(
            _Side(
                np.array([x0, z0]),
                np.array([1.0, 0.0]),
                np.array([0.0, 1.0]),
                x1 - x0,
                FACE_NEG_Z,
                sz0,
                half_z,
            )
        )
    if sz1 is not None:
        sides.append(
            _Side(
                np.array([x0, z1]),
                np.array([1.0, 0.0]),
                np.array([0.0, -1.0]),
                x1 - x0,
                FACE_POS_Z,
                sz1,
                half_z,
            )
        )
    return sides


def _block(rng, builder: Builder, extents, streets, urban: float):
    (x0, x1), (z0, z1) = extents
    sx0, sx1, sz0, sz1 = streets
    urban_row = bool(rng.random() < urban)
    sidewalk = 2.5 if urban_row else 1.8
    paving = np.array([0.42, 0.41, 0.39]) * rng.uniform(0.8, 1.2)
    inner = paving if urban_row else np.array([0.10, 0.20, 0.06]) * rng.uniform(0.7, 1.3, 3)
    top = material(
        SIDEWALK,
        paving,
        inner,
        params=(sidewalk, 0.0 if urban_row else 1.0, rng.uniform(0.4, 1.0)),
        seed=builder.seed(),
    )
    builder.box(xyz(x0, CURB_M, z0), xyz(x1, 0.0, z1), top, shadow=False)
    sides = _sides_of_block(x0, x1, z0, z1, sx0, sx1, sz0, sz1)
    claimed = []
    for side in sorted(sides, key=lambda s: -s.length):
        # Long sides run corner to corner; the others stop short of the corner buildings.
        start, end = sidewalk + 0.5, side.length - sidewalk - 0.5
        for other, claims in claimed:
            if abs(np.dot(other.along, side.along)) > 0.5:
                continue
            near_other_start = np.dot(side.origin - other.origin, other.along) < other.length / 2
            corner = [
                c[2]
                for c in claims
                if (c[0] < 10.0 if near_other_start else c[1] > other.length - 10.0)
            ]
            deepest = max(corner, default=0.0)
            if np.dot(other.origin - side.origin, side.along) < side.length / 2:
                start = max(start, deepest + 0.5)
            else:
                end = min(end, side.length - deepest - 0.5)
        claimed.append((side, _building_row(rng, builder, side, start, end, urban_row)))
        _furnish_side(
            rng, builder, side, urban_row, tree_rate=0.35 if urban_row else 0.8, car_rate=0.8
        )


def _skyline(rng, cfg: SceneConfig) -> np.ndarray:
    """Far-background silhouette: runs of distant buildings and low hills, by azimuth bin."""
    n = cfg.skyline_bins
    heights = np.zeros(n, np.float32)
    brightness = np.zeros(n, np.float32)
    i = 0
    while i < n:
        run = int(rng.integers(2, 14))
        heights[i : i + run] = (
            rng.uniform(8.0, 70.0) if rng.random() < 0.7 else rng.uniform(2.0, 10.0)
        )
        brightness[i : i + run] = rng.uniform(0.75, 1.15)
        i += run
    phase = rng.uniform(0, 2 * np.pi, 3)
    azimuth = np.arange(n) * 2 * np.pi / n
    hills = 25 + 15 * np.sin(azimuth * 2 + phase[0]) + 8 * np.sin(azimuth * 5 + phase[1])
    heights = np.maximum(heights, hills * rng.uniform(0.3, 1.0))
    elevation = np.arctan2(heights, SKYLINE_RADIUS_M)
    return np.stack([elevation, brightness], -1).astype(np.float32)


def _pad(rows: list, capacity: int, width: int, fill: np.ndarray, what: str) -> np.ndarray:
    if len(rows) > capacity:
        raise ValueError(f"scene needs {len(rows)} {what}, more than the capacity {capacity}")
    out = np.tile(fill.astype(np.float32), (capacity, 1))
    if rows:
        out[: len(rows)] = np.asarray(rows, np.float32).reshape(len(rows), width)
    return out


def make_scene(seed: int, *, config: SceneConfig = SceneConfig()) -> Scene:
    """Generate the city of ``seed`` (deterministic; a few tens of milliseconds)."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"scene seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(np.random.Philox(key=int(seed)))
    urban = float(rng.uniform(*config.urban))
    builder = Builder(rng)
    n = config.n_streets
    streets_x = _street_table(rng, config, urban)
    streets_z = _street_table(rng, config, urban)
    xs = _block_edges(streets_x, n, config.outer_block_m, rng)
    zs = _block_edges(streets_z, n, config.outer_block_m, rng)
    for x0, x1, sx0, sx1 in xs:
        for z0, z1, sz0, sz1 in zs:
            _block(rng, builder, ((x0, x1), (z0, z1)), (sx0, sx1, sz0, sz1), urban)
    span_x = (xs[0][1], xs[-1][0])
    span_z = (zs[0][1], zs[-1][0])
    density = 1.5 * (0.3 + urban)
    _moving_cars(rng, builder, streets_z, n, along_x=True, span=span_x, density=density)
    _moving_cars(rng, builder, streets_x, n, along_x=False, span=span_z, density=density)

    return scene_from_builder(
        builder,
        int(seed),
        config,
        streets_x=streets_x,
        streets_z=streets_z,
        skyline=_skyline(rng, config),
        n_streets=n,
        urban=urban,
    )


def _no_streets(config: SceneConfig) -> np.ndarray:
    table = np.zeros((config.max_streets, STREET_COLUMNS), np.float32)
    table[:, S_POS] = FAR_AWAY + np.arange(config.max_streets)
    return table


def scene_from_builder(
    builder: Builder,
    seed: int,
    config: SceneConfig,
    *,
    streets_x=None,
    streets_z=None,
    skyline=None,
    n_streets: int = 0,
    urban: float = 0.0,
    room=None,
) -> Scene:
    """The primitives a builder collected, padded to the config's capacities (no streets,
    no skyline unless given)."""
    far_box = np.array([FAR_AWAY, FAR_AWAY, FAR_AWAY, FAR_AWAY + 1, FAR_AWAY + 1, FAR_AWAY + 1])
    far_ell = np.array([FAR_AWAY, FAR_AWAY, FAR_AWAY, 1.0, 1.0, 1.0])
    return Scene(
        seed=int(seed),
        boxes=_pad(builder.boxes, config.max_boxes, 6, far_box, "boxes"),
        box_material=_pad(
            builder.box_material, config.max_boxes, MAT_SIZE, np.zeros(MAT_SIZE), "boxes"
        ),
        box_velocity=_pad(builder.box_velocity, config.max_boxes, 3, np.zeros(3), "boxes"),
        box_flags=_pad(builder.box_flags, config.max_boxes, 2, np.zeros(2), "boxes"),
        ellipsoids=_pad(builder.ellipsoids, config.max_ellipsoids, 6, far_ell, "ellipsoids"),
        ellipsoid_material=_pad(
            builder.ellipsoid_material,
            config.max_ellipsoids,
            MAT_SIZE,
            np.zeros(MAT_SIZE),
            "ellipsoids",
        ),
        streets_x=_no_streets(config) if streets_x is None else streets_x,
        streets_z=_no_streets(config) if streets_z is None else streets_z,
        skyline=np.zeros((config.skyline_bins, 2), np.float32) if skyline is None else skyline,
        n_boxes=len(builder.boxes),
        n_ellipsoids=len(builder.ellipsoids),
        n_streets=n_streets,
        urban=urban,
        room=room,
    )


def scene_from_primitives(
    boxes,
    box_material,
    *,
    ellipsoids=None,
    ellipsoid_material=None,
    streets_x=None,
    streets_z=None,
    config: SceneConfig = SceneConfig(),
) -> Scene:
    """A scene of explicit primitives, padded like generated ones (no recompile).

    boxes (N, 6) ``[x0, y0, z0, x1, y1, z1]`` world metres, box_material (N, MAT_SIZE) (see
    ``material``); ellipsoids (M, 6) ``[centre, radii]`` with their materials; streets_x /
    streets_z tables (S, 8) for the road markings (default: one two-lane street along ``Z``
    at ``X = 0``). All boxes cast shadows; none is a vehicle.
    """
    boxes = np.asarray(boxes, np.float32).reshape(-1, 6)
    box_material = np.asarray(box_material, np.float32).reshape(-1, MAT_SIZE)
    if len(boxes) != len(box_material):
        raise ValueError(f"{len(boxes)} boxes but {len(box_material)} box materials")
    if np.any(boxes[:, 3:] < boxes[:, :3]):
        raise ValueError("every box needs lo <= hi on all three axes")
    ellipsoids = (
        np.zeros((0, 6), np.float32) if ellipsoids is None else np.asarray(ellipsoids, np.float32)
    )
    if ellipsoid_material is None:
        ellipsoid_material = np.zeros((len(ellipsoids), MAT_SIZE), np.float32)
    if streets_x is None:
        streets_x = _no_streets(config)
        streets_x[0, [S_POS, S_HALF, S_LANE_W, S_LANES, S_CENTRE]] = (
            0.0,
            6.0,
            3.2,
            1,
            CENTRE_DASHED_WHITE,
        )
    builder = Builder(np.random.default_rng(0))
    for box, mat in zip(boxes, box_material, strict=True):
        builder.box(box[:3], box[3:], mat)
    for ellipsoid, mat in zip(ellipsoids, ellipsoid_material, strict=True):
        builder.ellipsoid(ellipsoid[:3], ellipsoid[3:], mat)
    return scene_from_builder(
        builder,
        0,
        config,
        streets_x=np.asarray(streets_x, np.float32),
        streets_z=None if streets_z is None else np.asarray(streets_z, np.float32),
        n_streets=1,
    )
