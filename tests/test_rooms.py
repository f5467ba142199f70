"""Indoor scenes: closed, furnished rooms in the street renderer's arrays, cameras inside them.

Renders share test_scenes' image size and sample pattern, so the renderer compiles once.
"""

import math

import numpy as np
import pytest

from jaxcal import scenes
from jaxcal.scenes import layout, rooms, sequences

HW = (64, 224)
FAST = {"loops": 1}
SHELL = 6  # four walls, the floor and the ceiling come first


def _room_poses(room, n, seed):
    options = sequences.RenderOptions(viewpoint="indoor")
    return sequences.random_view_poses(room, n, np.random.default_rng(seed), options)


def test_rooms_are_deterministic_and_fit_the_street_arrays():
    a, b, other = rooms.make_room(7), rooms.make_room(7), rooms.make_room(8)
    street = layout.make_scene(7)
    for name, value in a.arrays().items():
        np.testing.assert_array_equal(value, b.arrays()[name])
        assert value.shape == street.arrays()[name].shape, name  # one compiled renderer
    assert not np.array_equal(a.boxes, other.boxes)
    with pytest.raises(ValueError, match="room seed must be a non-negative integer"):
        rooms.make_room(-1)


@pytest.mark.parametrize("seed", [*range(0, 1200, 15), 1436])
def test_a_room_is_closed_and_its_furniture_stands_inside(seed):
    room = rooms.make_room(seed)
    x0, z0, x1, z1, height = room.room
    assert 3.0 <= x1 - x0 <= 10.0 and 3.0 <= z1 - z0 <= 12.0 and 2.4 <= height <= 3.6
    boxes = room.boxes[: room.n_boxes]
    shell, inside = boxes[:SHELL], boxes[SHELL:]
    # The walls cover the inside's four sides floor to ceiling, corners overlapped.
    lo, hi = shell[:4, :3].min(0), shell[:4, 3:].max(0)
    np.testing.assert_allclose([lo[0], lo[2], hi[0], hi[2]], [x0, z0, x1, z1], atol=0.26)
    assert np.all(shell[:4, 1] <= -height + 1e-4) and np.all(shell[:4, 4] >= -1e-4)
    floor, ceiling = shell[4], shell[5]
    assert np.isclose(floor[1], -rooms.FLOOR_GAP_M) and floor[4] >= 0.0  # just above the road
    assert np.isclose(ceiling[4], -height)
    # Everything else stands within the inside (a window sill reaches 5 cm past its frame).
    tol = 0.06
    assert np.all(inside[:, 0] >= x0 - tol) and np.all(inside[:, 3] <= x1 + tol)
    assert np.all(inside[:, 2] >= z0 - tol) and np.all(inside[:, 5] <= z1 + tol)
    assert np.all(inside[:, 1] >= -height - 1e-4) and np.all(inside[:, 4] <= 1e-4)
    assert np.all(inside[:, 3:] > inside[:, :3])
    # Walls, floor and ceiling cast no shadow (the light comes in as through a skylight).
    assert np.all(room.box_flags[:SHELL, 0] == 0.0)


def test_indoor_cameras_stand_clear_inside_and_look_across_the_room():
    for seed in range(0, 40):
        room = rooms.make_room(seed)
        x0, z0, x1, z1, height = room.room
        poses = _room_poses(room, 5, seed)
        centres = poses[:, :3, 3]
        margin = sequences.ROOM_WALL_CLEARANCE_M - 1e-6
        assert np.all((centres[:, 0] >= x0 + margin) & (centres[:, 0] <= x1 - margin))
        assert np.all((centres[:, 2] >= z0 + margin) & (centres[:, 2] <= z1 - margin))
        assert np.all((-centres[:, 1] >= 0.9) & (-centres[:, 1] <= min(1.8, height - 0.3)))
        boxes = room.boxes[: room.n_boxes].astype(np.float64)
        gap = np.maximum(
            boxes[None, :, :3] - centres[:, None], centres[:, None] - boxes[None, :, 3:]
        )
        clearance = np.sqrt((np.maximum(gap, 0.0) ** 2).sum(-1)).min(1)
        assert np.all(clearance >= sequences.ROOM_FURNITURE_CLEARANCE_M)
        axes = poses[:, :3, 2]
        pitch = np.arcsin(-axes[:, 1])
        assert np.all((pitch >= -0.35 - 1e-9) & (pitch <= 0.26 + 1e-9))
        # The optical axis, level, meets a wall at least 1.8 m away (a hand-derived ray-box
        # distance, not the sampler's helper).
        for centre, axis in zip(centres, axes, strict=True):
            d = axis[[0, 2]] / np.linalg.norm(axis[[0, 2]])
            t = [
                ((hi if di > 0 else lo) - c) / di
                for c, di, lo, hi in zip(centre[[0, 2]], d, (x0, z0), (x1, z1), strict=True)
                if abs(di) > 1e-9
            ]
            assert min(t) >= sequences.ROOM_VIEW_DEPTH_M - 1e-6


def test_indoor_views_see_only_the_room():
    views = scenes.render_views(3, 2, size=HW, viewpoint="indoor", **FAST)
    room = sequences.room_of(3)
    x0, z0, x1, z1, height = room.room
    diagonal = math.sqrt((x1 - x0) ** 2 + (z1 - z0) ** 2 + height**2)
    depth = views["depth"]
    assert np.all(np.isfinite(depth))  # no sky: the room is closed
    assert depth.min() > 0.0 and depth.max() <= diagonal
    assert views["images"].std() > 10.0  # walls, furniture and light, not one flat colour


def test_the_indoor_viewpoint_needs_a_room():
    options = sequences.RenderOptions(viewpoint="indoor")
    with pytest.raises(ValueError, match="needs a room scene"):
        sequences.random_view_poses(layout.make_scene(3), 1, np.random.default_rng(0), options)


def test_the_door_the_texture_draws_is_kept_free_of_furniture():
    """The facade texture itself draws the door: sampled along the wall at 1 m, its door pixels
    lie inside the gap the furnishing left (``_door_gap``), and nothing placed along that wall
    stands in the gap (a piece along the next wall may reach across a door near a corner: not
    modelled, docs/scenes.md)."""
    import jax.numpy as jnp

    from jaxcal.scenes import textures

    doors = 0
    for seed in range(30):
        room = rooms.make_room(seed)
        x0, z0, x1, z1, height = room.room
        walls = rooms._walls(rooms._Room(None, None, ((x0, x1), (z0, z1)), height))
        for wall, mat in zip(walls, room.box_material[:4], strict=True):
            gap = rooms._door_gap(wall, mat)
            if gap is None:
                continue
            doors += 1
            face_w = wall.length + 2 * rooms.WALL_THICK_M
            u = np.linspace(0.0, face_w, 4001, dtype=np.float32)
            rgb, _ = textures.facade(
                jnp.asarray(u), face_w, 1.0, room.room[4], 1e-4, 1e-4, True,
                jnp.asarray(mat)[:, None], jnp.int32(0),
            )  # fmt: skip
            door_rgb = mat[layout.M_RGB2] * 0.35 + 0.03
            is_door = np.all(np.abs(np.asarray(rgb) - door_rgb[:, None]) < 2e-3, axis=0)
            assert is_door.any()
            a = u[is_door] - rooms.WALL_THICK_M
            if wall.along.sum() < 0:  # the wall runs against the texture's axis
                a = wall.length - a
            assert gap[0] <= a.min() and a.max() <= gap[1]
            # Nothing set against this wall stands in front of the door (up to its 2.3 m).
            lo, hi = wall.point(gap[0] + 0.05, 0.0), wall.point(gap[1] - 0.05, 0.05)
            x0, x1 = sorted((lo[0], hi[0]))
            z0, z1 = sorted((lo[1], hi[1]))
            boxes = room.boxes[SHELL + 4 : room.n_boxes]  # after the shell and skirting boards
            overlap = (boxes[:, 0] < x1) & (boxes[:, 3] > x0) & (boxes[:, 2] < z1) & (
                boxes[:, 5] > z0) & (boxes[:, 4] > -2.3)  # fmt: skip
            assert not overlap.any(), (seed, boxes[overlap])
    assert doors >= 10
