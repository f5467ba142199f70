"""Indoor scenes from a seed: a furnished room described by the arrays of a street scene.

A photograph taken indoors shows walls, floor and ceiling meeting at right angles, tiled or
panelled surfaces, shelves of books, cabinets, tables, windows, doors and boards on the
walls: long straight lines at every distance from half a metre to a dozen. A network that has
learnt focal length and distortion only from streets has no anchor for such a view (a room's
depth range and vanishing points are a street's seen from very close), so rooms are a second
kind of scene. They reuse the street renderer unchanged: everything is an axis-aligned box
with a material of ``layout``'s kinds (walls take the facade texture with its windows turned
off, so its panels, brick courses and door remain; floors the paving texture, its slabs as
tiles), and the ray caster and shader cannot tell a room from a street.

World frame as in ``layout``: ``X`` east, ``Y`` down, ``Z`` north, the floor at ``Y = 0``
(the road plane lies just below it and is never seen), metres. The room's inside is
``[x0, x1] x [z0, z1]``, ``height`` m high (``Scene.room``). Walls, floor and ceiling cast no
shadows, so the sun (the look's light) reaches the inside as through a skylight, and the
furniture's shadows fall on the floor and walls.
"""

from __future__ import annotations

import numpy as np

from jaxcal.scenes import layout
from jaxcal.scenes.layout import (
    DARK,
    FACADE,
    FACE_NEG_X,
    FACE_NEG_Z,
    FACE_POS_X,
    FACE_POS_Z,
    LAMP,
    METAL,
    PLAIN,
    SIDEWALK,
    SIGN,
    SIGN_COLOURS,
    STYLE_BRICK,
    STYLE_PANELS,
    TRIM_COLOURS,
    material,
)

WALL_THICK_M = 0.25
FLOOR_GAP_M = 0.004  # the floor's top above the road plane
WALL_COLOURS = np.array(
    [
        [0.80, 0.79, 0.74],  # white
        [0.76, 0.70, 0.58],  # cream
        [0.62, 0.62, 0.60],  # grey
        [0.70, 0.60, 0.48],  # beige
        [0.55, 0.66, 0.70],  # pale blue
        [0.64, 0.72, 0.56],  # pale green
        [0.78, 0.62, 0.55],  # salmon
        [0.42, 0.20, 0.13],  # brick
    ],
    np.float32,
)
WOOD_COLOURS = np.array(
    [[0.45, 0.28, 0.14], [0.62, 0.45, 0.28], [0.30, 0.18, 0.10], [0.70, 0.58, 0.42]], np.float32
)
FABRIC_COLOURS = np.array(
    [
        [0.30, 0.30, 0.32],
        [0.12, 0.16, 0.30],
        [0.45, 0.10, 0.08],
        [0.55, 0.50, 0.42],
        [0.20, 0.30, 0.18],
        [0.65, 0.65, 0.62],
    ],
    np.float32,
)
BOOK_COLOURS = np.concatenate([FABRIC_COLOURS, SIGN_COLOURS, [[0.80, 0.78, 0.70]]]).astype(
    np.float32
)


class _Room:
    """A room's inside ``[x0, x1] x [z0, z1]``, ``height`` m, and the boxes placed in it."""

    def __init__(self, rng: np.random.Generator, builder: layout.Builder, extents, height):
        self.rng, self.builder = rng, builder
        (self.x0, self.x1), (self.z0, self.z1) = extents
        self.height = height

    def box(self, lo_xhz, hi_xhz, mat, *, shadow=True):
        """A box from ``(x, height above the floor, z)`` corners."""
        lo = layout.xyz(lo_xhz[0], lo_xhz[1], lo_xhz[2])
        hi = layout.xyz(hi_xhz[0], hi_xhz[1], hi_xhz[2])
        self.builder.box(lo, hi, mat, shadow=shadow)

    def seed(self) -> float:
        return self.builder.seed()


class _Wall:
    """One wall's inner face: from ``origin`` along ``along`` (unit, in x-z), facing
    ``inward``; ``length`` metres; ``face`` the face code of that inner face."""

    def __init__(self, origin, along, inward, length, face):
        self.origin = np.asarray(origin, np.float64)
        self.along = np.asarray(along, np.float64)
        self.inward = np.asarray(inward, np.float64)
        self.length, self.face = float(length), face

    def point(self, a, n) -> np.ndarray:
        return self.origin + self.along * a + self.inward * n

    def slab(self, room: _Room, a0, a1, n0, n1, h0, h1, mat, *, shadow=True):
        """The box spanning ``[a0, a1]`` along the wall, ``[n0, n1]`` out from it, ``[h0, h1]``
        above the floor."""
        p, q = self.point(a0, n0), self.point(a1, n1)
        room.box((p[0], h0, p[1]), (q[0], h1, q[1]), mat, shadow=shadow)


def _walls(room: _Room) -> list[_Wall]:
    x0, x1, z0, z1 = room.x0, room.x1, room.z0, room.z1
    return [
        _Wall((x0, z0), (0, 1), (1, 0), z1 - z0, FACE_POS_X),  # the west wall, facing east
        _Wall((x1, z1), (0, -1), (-1, 0), z1 - z0, FACE_NEG_X),
        _Wall((x1, z0), (-1, 0), (0, 1), x1 - x0, FACE_POS_Z),  # the south wall, facing north
        _Wall((x0, z1), (1, 0), (0, -1), x1 - x0, FACE_NEG_Z),
    ]


def _jitter(rng, colour, spread=0.12) -> np.ndarray:
    return np.clip(np.asarray(colour) * rng.uniform(1 - spread, 1 + spread, 3), 0.02, 0.95)


def _pick(rng, palette) -> np.ndarray:
    return _jitter(rng, palette[rng.integers(len(palette))])


def _wall_material(rng, room: _Room, wall: _Wall, door: bool) -> np.ndarray:
    """The facade texture with its windows off (zero width): plain paint, panel seams or brick
    courses, and on the door wall a door (the texture's, snapped to a column)."""
    index = int(rng.integers(len(WALL_COLOURS)))
    colour = _jitter(rng, WALL_COLOURS[index])
    style = int(rng.choice([0, 0, STYLE_PANELS, STYLE_BRICK]))
    if index == len(WALL_COLOURS) - 1 and rng.random() < 0.7:  # the brick colour
        style = STYLE_BRICK
    column = rng.uniform(0.6, 1.6)  # panel seams every half column
    floor_h = rng.uniform(0.5, 1.3) if style == STYLE_PANELS else room.height + 1.0
    trim = _pick(rng, TRIM_COLOURS)
    door_at = rng.random()
    # The texture draws its door on the face its code names: the inner face where the wall is
    # long enough to leave furniture room beside the door, else the outer one (never seen).
    face = wall.face if door and wall.length > 2.5 else (wall.face ^ 1)
    params = (floor_h, column, 0.0, 0.0, room.height + 1.0, face, style, door_at, 0.5)
    return material(FACADE, colour, trim, params, room.seed())


def _shell(rng, room: _Room) -> list[_Wall]:
    """Walls, floor, ceiling, skirting boards and ceiling lights (none casts a shadow)."""
    b, t, h = room.builder, WALL_THICK_M, room.height
    x0, x1, z0, z1 = room.x0, room.x1, room.z0, room.z1
    walls = _walls(room)
    door_wall = int(rng.integers(4)) if rng.random() < 0.8 else -1
    for i, wall in enumerate(walls):
        mat = _wall_material(rng, room, wall, door=i == door_wall)
        wall.slab(room, -t, wall.length + t, -t, 0.0, 0.0, h, mat, shadow=False)
    # The floor reaches under the walls: the paving texture's lighter border stays hidden.
    if rng.random() < 0.55:
        tiles = _pick(rng, np.array([[0.6, 0.58, 0.55], [0.35, 0.33, 0.3], [0.75, 0.72, 0.66]]))
        floor = material(SIDEWALK, tiles, tiles, (0.0, 0.0, rng.uniform(0.25, 1.0)), room.seed())
    else:
        floor = material(PLAIN, _pick(rng, np.concatenate([WOOD_COLOURS, FABRIC_COLOURS])))
    lo = layout.xyz(x0 - t - 0.4, 0.0, z0 - t - 0.4)
    b.box(lo, layout.xyz(x1 + t + 0.4, FLOOR_GAP_M, z1 + t + 0.4), floor, shadow=False)
    # A ceiling faces away from the sun and the sky light (the shader's ambient falls to a fifth
    # on downward faces); its albedo is raised to stand for the light the room reflects up.
    ceiling = material(PLAIN, _jitter(rng, (0.82, 0.81, 0.78), 0.08) * rng.uniform(1.5, 3.5))
    room.box((x0 - t, h + 0.2, z0 - t), (x1 + t, h, z1 + t), ceiling, shadow=False)
    skirting = material(PLAIN, _pick(rng, np.concatenate([TRIM_COLOURS, WOOD_COLOURS])))
    board_h = rng.uniform(0.06, 0.14)
    for wall in walls:
        wall.slab(room, 0.0, wall.length, 0.0, 0.015, 0.0, board_h, skirting, shadow=False)
    _ceiling_lights(rng, room)
    return walls


def _ceiling_lights(rng, room: _Room):
    """A grid of light panels or a few small fittings on the ceiling (bright from below)."""
    h = room.height
    panel = rng.random() < 0.6
    size = (rng.uniform(0.5, 1.2), rng.uniform(0.3, 0.6)) if panel else (0.25, 0.25)
    spacing = rng.uniform(1.8, 3.2)
    rim = _pick(rng, TRIM_COLOURS)
    # Lit panels: an albedo far above one makes them the brightest thing in the view.
    glow = _jitter(rng, (0.78, 0.78, 0.72), 0.05) * rng.uniform(3.0, 6.0)
    mat = material(LAMP, glow, rim, seed=room.seed())
    margin = (max(spacing, size[0]) / 2 + 0.1, max(spacing, size[1]) / 2 + 0.1)
    for x in np.arange(room.x0 + margin[0], room.x1 - size[0] / 2 - 0.1, spacing):
        for z in np.arange(room.z0 + margin[1], room.z1 - size[1] / 2 - 0.1, spacing):
            room.box(
                (x - size[0] / 2, h, z - size[1] / 2),
                (x + size[0] / 2, h - 0.04, z + size[1] / 2),
                mat,
                shadow=False,
            )


# ---- on the walls ------------------------------------------------------------------------------


def _window(rng, room: _Room, wall: _Wall, a0: float, width: float):
    """A bright pane (the view out, over-exposed as it is from inside) in a frame with
    mullions and a sill."""
    sill_h = rng.uniform(0.7, 1.1)
    top = min(room.height - 0.25, sill_h + rng.uniform(1.0, 1.8))
    pane = material(PLAIN, _jitter(rng, (0.95, 0.95, 0.95), 0.03))
    frame = material(PLAIN, _pick(rng, np.concatenate([TRIM_COLOURS[:1], WOOD_COLOURS])))
    wall.slab(room, a0, a0 + width, 0.0, 0.01, sill_h, top, pane, shadow=False)
    bar = rng.uniform(0.04, 0.08)
    for a in (a0, a0 + width - bar):
        wall.slab(room, a, a + bar, 0.0, 0.05, sill_h, top, frame)
    for hh in (sill_h, top - bar):
        wall.slab(room, a0, a0 + width, 0.0, 0.05, hh, hh + bar, frame)
    n_panes = int(rng.integers(1, 4))
    for k in range(1, n_panes):
        a = a0 + width * k / n_panes - bar / 4
        wall.slab(room, a, a + bar / 2, 0.0, 0.04, sill_h, top, frame)
    if rng.random() < 0.5:
        mid = sill_h + (top - sill_h) * rng.uniform(0.55, 0.7)
        wall.slab(room, a0, a0 + width, 0.0, 0.04, mid, mid + bar / 2, frame)
    wall.slab(room, a0 - 0.05, a0 + width + 0.05, 0.0, 0.12, sill_h - 0.04, sill_h, frame)


def _board(rng, room: _Room, wall: _Wall, a0: float, width: float, depth: float = 0.0):
    """A picture or poster (the sign texture: a border and a glyph), a whiteboard, or a
    checkerboard of 5-12 by 4-9 squares on a white plate."""
    kind = rng.choice(["picture", "whiteboard", "checker"], p=[0.6, 0.25, 0.15])
    n = depth + 0.02
    low, room_h = 0.9, room.height - 0.25 - 0.9  # hung between 0.9 m and 25 cm under the ceiling
    if kind == "checker":
        cols, rows = int(rng.integers(5, 13)), int(rng.integers(4, 10))
        square = min(width / (cols + 1), room_h / (rows + 1), rng.uniform(0.03, 0.12))
        board_w, board_h = square * (cols + 1), square * (rows + 1)
        bottom = rng.uniform(low, low + room_h - board_h)
        white = material(PLAIN, _jitter(rng, (0.85, 0.85, 0.83), 0.05))
        black = material(DARK, _jitter(rng, (0.03, 0.03, 0.03), 0.2))
        wall.slab(room, a0, a0 + board_w, depth, n, bottom, bottom + board_h, white)
        for i in range(cols):
            for j in range(rows):
                if (i + j) % 2 == 0:
                    a = a0 + square * (0.5 + i)
                    hh = bottom + square * (0.5 + j)
                    wall.slab(
                        room, a, a + square, n, n + 0.002, hh, hh + square, black, shadow=False
                    )
        return
    board_h = min(width * rng.uniform(0.5, 1.2), room_h - 0.06)
    bottom = rng.uniform(low + 0.03, low + room_h - 0.03 - board_h)
    if kind == "whiteboard":
        plate = material(PLAIN, _jitter(rng, (0.88, 0.88, 0.86), 0.03))
        frame = material(METAL, (0.5, 0.5, 0.52))
        wall.slab(
            room,
            a0 - 0.03,
            a0 + width + 0.03,
            depth,
            n,
            bottom - 0.03,
            bottom + board_h + 0.03,
            frame,
        )
        wall.slab(room, a0, a0 + width, n, n + 0.005, bottom, bottom + board_h, plate, shadow=False)
        return
    colour = _pick(rng, np.concatenate([SIGN_COLOURS, FABRIC_COLOURS]))
    plate = material(SIGN, colour, _pick(rng, WALL_COLOURS), (float(rng.integers(3)),), room.seed())
    # The sign texture draws on the faces normal to a plate's thinnest axis.
    wall.slab(room, a0, a0 + width, depth, n, bottom, bottom + board_h, plate)


# ---- furniture ---------------------------------------------------------------------------------


def _bookcase(rng, room: _Room, wall: _Wall, a0: float, width: float):
    depth = rng.uniform(0.28, 0.42)
    top = min(room.height - 0.1, rng.uniform(1.2, 2.3))
    wood = material(PLAIN, _pick(rng, np.concatenate([WOOD_COLOURS, TRIM_COLOURS[:1]])))
    side = 0.025
    for a in (a0, a0 + width - side):
        wall.slab(room, a, a + side, 0.0, depth, 0.0, top, wood)
    wall.slab(room, a0, a0 + width, 0.0, 0.01, 0.0, top, wood)  # the back
    n_shelves = max(2, int(top / rng.uniform(0.3, 0.42)))
    levels = np.linspace(0.05, top - side, n_shelves + 1)
    for k, hh in enumerate(levels):
        wall.slab(room, a0, a0 + width, 0.0, depth, hh, hh + side, wood)
        if k == n_shelves or rng.random() < 0.15:
            continue
        # Books: runs of spines of varied width and height, now and then a gap.
        a, gap_h = a0 + side, levels[min(k + 1, n_shelves)] - hh - side
        while a < a0 + width - side - 0.05:
            if rng.random() < 0.08:
                a += rng.uniform(0.05, 0.3)
                continue
            w = rng.uniform(0.025, 0.07)
            book_h = gap_h * rng.uniform(0.6, 0.92)
            book = material(PLAIN, _pick(rng, BOOK_COLOURS))
            w = min(w, a0 + width - side - a)
            wall.slab(
                room,
                a,
                a + w,
                0.01,
                depth * rng.uniform(0.7, 0.95),
                hh + side,
                hh + side + book_h,
                book,
            )
            a += w


def _cabinet(rng, room: _Room, wall: _Wall, a0: float, width: float):
    """Cupboards or a wardrobe: a box with door seams (the facade texture's panels)."""
    depth = rng.uniform(0.4, 0.65)
    top = rng.choice([rng.uniform(0.7, 0.95), rng.uniform(1.8, min(2.3, room.height - 0.1))])
    colour = _pick(rng, np.concatenate([WOOD_COLOURS, TRIM_COLOURS[:1], WALL_COLOURS[:3]]))
    column = width / max(1, round(width / rng.uniform(0.4, 0.6))) * 2.0
    params = (
        top / rng.choice([1.0, 2.0, 3.0]),
        column,
        0.0,
        0.0,
        top + 1.0,
        wall.face,
        STYLE_PANELS,
        0.5,
        0.5,
    )
    mat = material(FACADE, colour, colour * 0.5, params, room.seed())
    wall.slab(room, a0, a0 + width, 0.0, depth, 0.0, top, mat)
    if top < 1.2 and rng.random() < 0.6:  # a worktop
        worktop = material(PLAIN, _pick(rng, np.concatenate([WOOD_COLOURS, TRIM_COLOURS])))
        wall.slab(room, a0 - 0.02, a0 + width + 0.02, 0.0, depth + 0.03, top, top + 0.04, worktop)
        if rng.random() < 0.5:
            _board(rng, room, wall, a0 + 0.1, max(0.3, width - 0.2), depth=0.0)


def _table(rng, room: _Room, centre, size, height):
    wood = material(PLAIN, _pick(rng, np.concatenate([WOOD_COLOURS, TRIM_COLOURS])))
    (cx, cz), (sx, sz) = centre, size
    room.box((cx - sx / 2, height, cz - sz / 2), (cx + sx / 2, height - 0.04, cz + sz / 2), wood)
    leg = 0.05
    for ex in (-1, 1):
        for ez in (-1, 1):
            lx, lz = cx + ex * (sx / 2 - 0.06), cz + ez * (sz / 2 - 0.06)
            room.box(
                (lx - leg / 2, height - 0.04, lz - leg / 2), (lx + leg / 2, 0.0, lz + leg / 2), wood
            )
    if rng.random() < 0.5:  # a monitor or a box of papers on it
        dark = material(DARK, _jitter(rng, (0.04, 0.04, 0.05), 0.2))
        w, d, h = rng.uniform(0.3, 0.6), rng.uniform(0.03, 0.3), rng.uniform(0.05, 0.4)
        w, d = min(w, 0.8 * sx), min(d, 0.8 * sz)
        ox, oz = rng.uniform(-0.5, 0.5) * (sx - w), rng.uniform(-0.5, 0.5) * (sz - d)
        room.box(
            (cx + ox - w / 2, height + h, cz + oz - d / 2),
            (cx + ox + w / 2, height, cz + oz + d / 2),
            dark,
        )


def _chair(rng, room: _Room, centre, facing_x: bool):
    fabric = material(PLAIN, _pick(rng, np.concatenate([FABRIC_COLOURS, WOOD_COLOURS])))
    cx, cz, s, seat = centre[0], centre[1], rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
    room.box((cx - s / 2, seat, cz - s / 2), (cx + s / 2, seat - 0.05, cz + s / 2), fabric)
    for ex in (-1, 1):
        for ez in (-1, 1):
            lx, lz = cx + ex * (s / 2 - 0.03), cz + ez * (s / 2 - 0.03)
            room.box((lx - 0.02, seat - 0.05, lz - 0.02), (lx + 0.02, 0.0, lz + 0.02), fabric)
    back = seat + rng.uniform(0.35, 0.5)
    if facing_x:
        room.box((cx + s / 2 - 0.04, back, cz - s / 2), (cx + s / 2, seat, cz + s / 2), fabric)
    else:
        room.box((cx - s / 2, back, cz + s / 2 - 0.04), (cx + s / 2, seat, cz + s / 2), fabric)


def _sofa(rng, room: _Room, wall: _Wall, a0: float, width: float):
    """A sofa, or a bed where the item is deep (one box-built piece against the wall)."""
    fabric = material(PLAIN, _pick(rng, FABRIC_COLOURS))
    bed = rng.random() < 0.35
    depth = rng.uniform(1.4, 2.0) if bed else rng.uniform(0.8, 0.95)
    seat = rng.uniform(0.4, 0.55)
    wall.slab(room, a0, a0 + width, 0.0, depth, 0.0, seat, fabric)
    wall.slab(room, a0, a0 + width, 0.0, 0.2, seat, seat + rng.uniform(0.3, 0.6), fabric)
    if not bed:
        for a in (a0, a0 + width - 0.2):
            wall.slab(room, a, a + 0.2, 0.2, depth, seat, seat + 0.2, fabric)


def _desk(rng, room: _Room, wall: _Wall, a0: float, width: float):
    depth = rng.uniform(0.6, 0.8)
    mid = wall.point(a0 + width / 2, depth / 2)
    along_x = abs(wall.along[0]) > 0.5
    size = (width, depth) if along_x else (depth, width)
    _table(rng, room, mid, size, rng.uniform(0.72, 0.78))
    if rng.random() < 0.7:
        chair = wall.point(a0 + width / 2, depth + 0.35)
        _chair(rng, room, chair, facing_x=not along_x)


FURNITURE = (_bookcase, _cabinet, _sofa, _desk)


def _furnish_wall(rng, room: _Room, wall: _Wall, door_gap: tuple[float, float] | None):
    """Walk along a wall placing furniture, windows and boards with gaps between them."""
    cursor = rng.uniform(0.0, 0.6)
    while cursor < wall.length - 0.6:
        width = min(rng.uniform(0.6, 2.4), wall.length - cursor - 0.05)
        a0, a1 = cursor, cursor + width
        cursor = a1 + rng.uniform(0.05, 1.2)
        if door_gap is not None and a1 > door_gap[0] and a0 < door_gap[1]:
            cursor = max(cursor, door_gap[1] + 0.1)
            continue
        choice = rng.random()
        if choice < 0.5 and width > 0.5:
            FURNITURE[rng.integers(len(FURNITURE))](rng, room, wall, a0, width)
            if rng.random() < 0.4 and width > 0.6:  # something on the wall above
                _board(rng, room, wall, a0 + 0.1, min(width - 0.2, 1.2), depth=0.0)
        elif choice < 0.7 and width > 0.6:
            _window(rng, room, wall, a0, width)
        elif choice < 0.85 and width > 0.3:
            _board(rng, room, wall, a0, min(width, 1.5))


def _door_gap(wall: _Wall, mat: np.ndarray) -> tuple[float, float] | None:
    """Where the facade texture draws its door on this wall (kept free of furniture)."""
    if int(mat[layout.M_P + 5]) != wall.face:
        return None
    column = float(mat[layout.M_P + 1])
    n_cols = max(np.floor((wall.length + 2 * WALL_THICK_M - 0.8) / column), 1.0)
    x0 = 0.5 * (wall.length + 2 * WALL_THICK_M - n_cols * column)
    centre = x0 + (np.floor(float(mat[layout.M_P + 7]) * n_cols) + 0.5) * column
    # The texture runs along +x or +z from the box's low corner; the wall runs either way.
    centre -= WALL_THICK_M
    if wall.along.sum() < 0:
        centre = wall.length - centre
    return centre - 0.8, centre + 0.8


def _middle(rng, room: _Room):
    """A table with chairs, or a rug, in the free middle of the room."""
    w, d = room.x1 - room.x0, room.z1 - room.z0
    if min(w, d) < 3.2:
        return
    cx, cz = 0.5 * (room.x0 + room.x1), 0.5 * (room.z0 + room.z1)
    cx += rng.uniform(-0.15, 0.15) * w
    cz += rng.uniform(-0.15, 0.15) * d
    if rng.random() < 0.5:
        sx, sz = rng.uniform(0.8, 2.2), rng.uniform(0.7, 1.2)
        _table(rng, room, (cx, cz), (sx, sz), rng.uniform(0.72, 0.78))
        for side in (-1, 1):
            if rng.random() < 0.7:
                _chair(rng, room, (cx, cz + side * (sz / 2 + 0.3)), facing_x=False)
    else:
        rug = material(PLAIN, _pick(rng, FABRIC_COLOURS))
        sx, sz = min(rng.uniform(1.2, 3.0), w - 1.0), min(rng.uniform(1.0, 2.2), d - 1.0)
        cx = np.clip(cx, room.x0 + sx / 2 + 0.1, room.x1 - sx / 2 - 0.1)
        cz = np.clip(cz, room.z0 + sz / 2 + 0.1, room.z1 - sz / 2 - 0.1)
        room.box(
            (cx - sx / 2, 0.012, cz - sz / 2), (cx + sx / 2, 0.0, cz + sz / 2), rug, shadow=False
        )


def make_room(seed: int, *, config: layout.SceneConfig | None = None) -> layout.Scene:
    """Generate the room of ``seed``: 3-10 by 3-12 m, 2.4-3.6 m high, furnished along its walls
    (bookcases, cupboards, sofas or beds, desks with chairs, windows, pictures, whiteboards and
    checkerboards) and in its middle (a table with chairs, or a rug). Deterministic; the
    arrays have a street scene's shapes, so one compiled renderer draws both."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"room seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(np.random.Philox(key=[int(seed), 0x1200]))
    builder = layout.Builder(rng)
    w, d = rng.uniform(3.0, 10.0), rng.uniform(3.0, 12.0)
    extents = ((-w / 2, w / 2), (-d / 2, d / 2))
    room = _Room(rng, builder, extents, rng.uniform(2.4, 3.6))
    walls = _shell(rng, room)
    wall_mats = builder.box_material[:4]
    for wall, mat in zip(walls, wall_mats, strict=True):
        _furnish_wall(rng, room, wall, _door_gap(wall, mat))
    _middle(rng, room)
    inside = np.array([room.x0, room.z0, room.x1, room.z1, room.height], np.float32)
    return layout.scene_from_builder(
        builder, int(seed), config or layout.SceneConfig(), room=inside
    )
