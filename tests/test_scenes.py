"""Street-scene renderer: geometry against hand-derived projections, poses, file formats.

Every render shares one image size and sample pattern, so the renderer compiles once.
"""

import math

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxcal import scenes
from jaxcal.scenes import layout, raycast, rigs, sequences
from jaxcal.scenes.appearance import Look, Sensor

HW = (64, 224)
FAST = {"loops": 1}  # one chunk loop compiles twice as fast as the default two
CFG = raycast.TraceConfig(**FAST)
HEIGHT = 1.65
CLEAR = Look(cloud_cover=np.float32(0.0), colour_jitter=np.float32(0.0))


def _render(scene, poses, look=CLEAR):
    """Render camera-to-world poses (N, 4, 4) of ``scene`` with the KITTI rig at HW."""
    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    n = len(poses)
    looks = scenes.appearance.stack_pytrees([look] * n)
    sensors = scenes.appearance.stack_pytrees([Sensor()] * n)
    keys = jax.random.split(jax.random.key(0), n)
    return sequences.render_cameras(
        scene, rigs.kitti_K(HW), poses, looks, sensors, np.zeros(n), keys, hw=HW, cfg=CFG, batch=1
    )


def _plain(rgb):
    return layout.material(layout.PLAIN, rgb)


def _pixel_rays(K, rotation):
    """World directions (H, W, 3) with camera z = 1 of every pixel centre."""
    ys, xs = np.mgrid[0 : HW[0], 0 : HW[1]].astype(np.float64)
    cam = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    return cam @ rotation.T


@pytest.fixture(scope="module")
def empty_scene():
    return layout.scene_from_primitives(np.zeros((0, 6)), np.zeros((0, layout.MAT_SIZE)))


def test_road_depth_is_height_over_ray_y(empty_scene):
    pose = rigs.make_poses([[0.3, -HEIGHT, 0.0]], heading=0.2, pitch=-0.05, roll=0.03)[0]
    _, depth = _render(empty_scene, pose)
    ray = _pixel_rays(rigs.kitti_K(HW).astype(np.float64), pose[:3, :3])
    below = ray[..., 1] > 0.02  # rays that meet the road within about 80 m
    assert below.sum() > 0.3 * below.size
    np.testing.assert_allclose(depth[0][below], HEIGHT / ray[..., 1][below], rtol=2e-5)
    assert np.all(np.isinf(depth[0][ray[..., 1] < -0.01]))  # sky above the horizon


def test_box_corner_projects_onto_a_depth_discontinuity():
    lo, hi = np.array([1.0, -3.0, 10.0]), np.array([4.0, 0.0, 14.0])
    scene = layout.scene_from_primitives(
        np.concatenate([lo, hi])[None], _plain((0.5, 0.4, 0.3))[None]
    )
    pose = rigs.make_poses([[0.0, -HEIGHT, 0.0]], heading=0.0)[0]
    _, depth = _render(scene, pose)
    K = rigs.kitti_K(HW).astype(np.float64)
    # The near top-right corner: sky lies right of it and above it (camera axes = world axes).
    corner = np.array([hi[0], lo[1], lo[2]]) - pose[:3, 3]
    u = K[0, 0] * corner[0] / corner[2] + K[0, 2]
    v = K[1, 1] * corner[1] / corner[2] + K[1, 2]
    on_face = np.isclose(depth[0], 10.0, atol=1e-3)
    row, col = math.ceil(v) + 2, math.floor(u) - 2
    last_col = HW[1] - 1 - np.argmax(on_face[row, ::-1])  # right end of the face on a row
    first_row = np.argmax(on_face[:, col])  # top of the face in a column
    assert last_col == math.floor(u) and first_row == math.ceil(v)
    assert np.isinf(depth[0][row, last_col + 1]) and np.isinf(depth[0][first_row - 1, col])


def _edge_crossings(channel, threshold, rows):
    """Sub-pixel x where each row's intensity first crosses ``threshold`` (linear interp)."""
    xs = []
    for r in rows:
        line = channel[r] - threshold
        k = np.nonzero(np.sign(line[:-1]) != np.sign(line[1:]))[0][0]
        xs.append(k + line[k] / (line[k] - line[k + 1]))
    return np.array(xs)


def test_straight_3d_edges_render_straight_and_antialiased():
    # A tall dark box ahead and left, its right face out of sight (the camera is at x = 0 <
    # 0.5): rolled and turned, the silhouette edge x = 0.5, z = 20 is a slanted line.
    lo, hi = np.array([-30.0, -60.0, 20.0]), np.array([0.5, 0.0, 40.0])
    scene = layout.scene_from_primitives(
        np.concatenate([lo, hi])[None], _plain((0.05, 0.05, 0.06))[None]
    )
    pose = rigs.make_poses([[0.0, -HEIGHT, 0.0]], heading=-0.12, pitch=0.15, roll=0.12)[0]
    images, _ = _render(scene, pose)
    green = images[0][..., 1].astype(np.float64)
    K = rigs.kitti_K(HW).astype(np.float64)
    # The analytic image of the edge: project two of its points.
    ends = [pose[:3, :3].T @ (np.array([hi[0], y, lo[2]]) - pose[:3, 3]) for y in (-40.0, -2.0)]
    (x0, y0), (x1, y1) = [
        (K[0, 0] * p[0] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]) for p in ends
    ]
    rows = np.arange(4, HW[0] - 4)
    rows = rows[(rows > min(y0, y1) + 1) & (rows < max(y0, y1) - 1)]
    assert len(rows) > 20
    threshold = 0.5 * (np.median(green[rows, :5]) + np.median(green[rows, -5:]))
    xs = _edge_crossings(green, threshold, rows)
    slope, intercept = np.polyfit(rows, xs, 1)
    residual = xs - (slope * rows + intercept)
    assert np.max(np.abs(residual)) < 0.5
    expected = x0 + (rows - y0) * (x1 - x0) / (y1 - y0)
    assert np.max(np.abs(xs - expected)) < 0.5
    # Antialiasing: pixels on the edge take values strictly between the two sides.
    lo_v, hi_v = np.sort([np.median(green[rows, :5]), np.median(green[rows, -5:])])
    between = (green[rows] > lo_v + 0.15 * (hi_v - lo_v)) & (
        green[rows] < hi_v - 0.15 * (hi_v - lo_v)
    )
    assert between.any(axis=1).mean() > 0.9


def test_cast_shadow_darkens_the_road():
    box = np.array([1.5, -12.0, 14.0, 6.0, 0.0, 22.0])
    scene = layout.scene_from_primitives(box[None], _plain((0.5, 0.5, 0.5))[None])
    to_sun = np.array([0.5, -0.6, 0.62])
    to_sun /= np.linalg.norm(to_sun)
    look = Look(
        to_sun=to_sun.astype(np.float32), cloud_cover=np.float32(0.0), colour_jitter=np.float32(0.0)
    )
    pose = rigs.make_poses([[0.0, -HEIGHT, 0.0]], heading=0.0, pitch=-0.1)[0]
    images, depth = _render(scene, pose, look)
    ray = _pixel_rays(rigs.kitti_K(HW).astype(np.float64), pose[:3, :3])
    road = np.isclose(depth[0], HEIGHT / np.where(ray[..., 1] > 0, ray[..., 1], np.nan), rtol=1e-4)
    points = pose[:3, 3] + depth[0][..., None] * ray
    # A road point is shaded when its ray towards the sun passes through the box (slab test).
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (box[:3] - points) / to_sun, (box[3:] - points) / to_sun
    shaded = (np.max(np.minimum(t0, t1), -1) <= np.min(np.maximum(t0, t1), -1)) & road
    lit = road & ~shaded
    near = depth[0] < 30.0
    assert (shaded & near).sum() > 20 and (lit & near).sum() > 20
    luma = images[0].astype(np.float64).mean(-1)
    assert np.median(luma[shaded & near]) < 0.7 * np.median(luma[lit & near])


def _view_angles(poses):
    """Heading (0 along +Z), pitch (positive up) and the optical axes of camera-to-world poses."""
    axis = poses[:, :3, 2]
    return np.arctan2(axis[:, 0], axis[:, 2]), np.arcsin(-axis[:, 1])


def test_hand_held_views_turn_anywhere_and_tilt_from_the_travel_lanes():
    scene = sequences.scene_of(1000)

    def poses(viewpoint):
        options = sequences.RenderOptions(viewpoint=viewpoint)
        return sequences.random_view_poses(scene, 400, np.random.default_rng(0), options)

    drive, hand = poses("drive"), poses("handheld")
    # Angle to the nearest street direction (the streets run along X and Z).
    off_axis = [np.abs((h + math.pi / 4) % (math.pi / 2) - math.pi / 4) for h, _ in map(
        _view_angles, (drive, hand))]  # fmt: skip
    assert np.median(off_axis[0]) < math.radians(5.0)
    assert np.mean(off_axis[1] > math.radians(20.0)) > 0.45  # uniform headings: 0.56
    pitch_drive, pitch_hand = _view_angles(drive)[1], _view_angles(hand)[1]
    assert np.abs(pitch_drive).max() <= 0.09 + 1e-9
    assert pitch_hand.min() >= -0.21 - 1e-9 and pitch_hand.max() <= 0.44 + 1e-9
    assert np.mean(pitch_hand > math.radians(10.0)) > 0.1  # looking up at a facade
    assert np.all((-hand[:, 1, 3] >= 1.4) & (-hand[:, 1, 3] <= 1.9))
    # No camera stands inside a building, car, lamp or any other box of the scene.
    boxes = scene.boxes[: scene.n_boxes]
    centres = hand[:, :3, 3]
    inside = np.all(
        (centres[:, None] > boxes[None, :, :3]) & (centres[:, None] < boxes[None, :, 3:]), -1
    )
    assert not inside.any()


def test_overlook_views_look_down_from_above_the_street_clear_of_every_solid():
    scene = sequences.scene_of(1000)
    options = sequences.RenderOptions(viewpoint="overlook")
    poses = sequences.random_view_poses(scene, 300, np.random.default_rng(0), options)
    heights = -poses[:, 1, 3]
    assert heights.min() >= 4.0 and heights.max() <= 60.0
    # Log-uniform: as many views below the geometric middle (15.5 m) as above it.
    assert 0.4 < np.mean(heights < math.sqrt(4.0 * 60.0)) < 0.6
    pitch = _view_angles(poses)[1]
    assert pitch.max() <= -math.radians(3.0) + 1e-9 and pitch.min() >= -math.radians(45.0) - 1e-9
    # At least 1 m from every box and from the bounding box of every tree crown.
    crowns = scene.ellipsoids[: scene.n_ellipsoids]
    solids = np.concatenate([
        scene.boxes[: scene.n_boxes],
        np.concatenate([crowns[:, :3] - crowns[:, 3:], crowns[:, :3] + crowns[:, 3:]], 1),
    ])  # fmt: skip
    centres = poses[:, None, :3, 3]
    gap = np.maximum(np.maximum(solids[None, :, :3] - centres, centres - solids[None, :, 3:]), 0)
    assert np.sqrt((gap**2).sum(-1)).min() >= 1.0
    again = sequences.random_view_poses(scene, 300, np.random.default_rng(0), options)
    np.testing.assert_array_equal(poses, again)


def test_the_contact_sheet_renders_the_viewpoint_asked_for(tmp_path, monkeypatch):
    from jaxcal.scenes import __main__ as cli

    calls = []

    def fake_views(seed, n_views, **options):
        calls.append((seed, options))
        return {"images": np.full((n_views, *HW, 3), seed, np.uint8)}

    monkeypatch.setattr(sequences, "render_views", fake_views)
    argv = ["sheet", str(tmp_path / "s.png"), "--seeds", "4", "5", "--size", *map(str, HW)]
    assert cli.main([*argv, "--viewpoint", "handheld", "--example", str(tmp_path / "e.png")]) == 0
    assert [seed for seed, _ in calls] == [4, 5]
    assert all(options["viewpoint"] == "handheld" for _, options in calls)
    assert (tmp_path / "s.png").is_file() and (tmp_path / "e.png").is_file()
    assert cli.main(argv) == 0 and calls[-1][1]["viewpoint"] == "drive"


def test_an_unknown_viewpoint_is_refused():
    with pytest.raises(ValueError, match="viewpoint must be one of"):
        scenes.render_views(11, 1, size=HW, viewpoint="aerial")


def test_views_are_deterministic_and_differ_between_seeds():
    a = scenes.render_views(11, 2, size=HW, view_seed=3, **FAST)
    b = scenes.render_views(11, 2, size=HW, view_seed=3, **FAST)
    c = scenes.render_views(12, 2, size=HW, view_seed=3, **FAST)
    d = scenes.render_views(11, 2, size=HW, view_seed=4, **FAST)
    np.testing.assert_array_equal(a["images"], b["images"])
    np.testing.assert_array_equal(a["depth"], b["depth"])
    assert a["images"].shape == (2, *HW, 3) and a["images"].dtype == np.uint8
    assert a["depth"].shape == (2, *HW) and a["depth"].dtype == np.float32
    np.testing.assert_allclose(a["K"], rigs.kitti_K(HW))
    for other in (c, d):
        assert np.mean(np.abs(a["images"].astype(int) - other["images"].astype(int))) > 5.0
    depth = a["depth"][np.isfinite(a["depth"])]
    assert depth.size > 0 and depth.min() > 0.0


@pytest.mark.parametrize(
    ("motion", "expected"),
    [
        ("forward", lambda o: rigs.make_poses([[0.0, 0.0, o.step_m]], 0.0)[0]),
        ("lateral", lambda o: rigs.make_poses([[o.step_m, 0.0, 0.0]], 0.0)[0]),
        ("rotate", lambda o: rigs.make_poses([[0.0, 0.0, 0.0]], math.radians(o.rotate_deg))[0]),
    ],
)
def test_relative_poses_match_the_motion(motion, expected):
    out = scenes.render_sequence(4, 3, motion=motion, size=HW, **FAST)
    relative = rigs.relative_poses(out["poses"])
    options = sequences.RenderOptions()
    np.testing.assert_allclose(
        relative, np.broadcast_to(expected(options), relative.shape), atol=1e-9
    )
    np.testing.assert_allclose(np.diff(out["timestamps"]), 0.1)
    assert out["images"].shape == (3, *HW, 3)


def test_drive_keeps_its_speed_stays_on_roads_and_turns():
    scene = layout.make_scene(4)
    rng = np.random.default_rng(0)
    poses, times = sequences.camera_poses(scene, 1500, "drive", rng, sequences.RenderOptions())
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=-1)
    np.testing.assert_allclose(steps, 1.0, atol=2e-3)  # 10 m/s at 10 Hz; arcs shorten chords
    relative = rigs.relative_poses(poses)
    yaw = np.arctan2(relative[:, 0, 2], relative[:, 2, 2])
    assert np.max(np.abs(yaw)) < math.radians(12.0)  # smooth: no jumps between frames
    heading = np.unwrap(np.arctan2(poses[:, 0, 2], poses[:, 2, 2]))
    assert np.ptp(heading) > math.radians(80.0)  # it turned at an intersection
    x, z = poses[:, 0, 3], poses[:, 2, 3]
    on_x = (
        np.abs(x[:, None] - scene.streets_x[: scene.n_streets, layout.S_POS])
        < scene.streets_x[: scene.n_streets, layout.S_HALF]
    )
    on_z = (
        np.abs(z[:, None] - scene.streets_z[: scene.n_streets, layout.S_POS])
        < scene.streets_z[: scene.n_streets, layout.S_HALF]
    )
    assert np.all(on_x.any(1) | on_z.any(1))
    np.testing.assert_allclose(poses[:, 1, 3], -HEIGHT)


def test_tum_and_kitti_round_trip(rng):
    rotations = Rotation.random(5, random_state=1).as_matrix()
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, :3] = rotations
    poses[:, :3, 3] = rng.normal(0.0, 50.0, (5, 3))
    times = np.arange(5) * 0.1
    tum = rigs.poses_to_tum(poses, times)
    rows = np.array([line.split() for line in tum.splitlines()], float)
    q_ref = Rotation.from_matrix(rotations).as_quat()  # (x, y, z, w)
    q_ref *= np.sign(q_ref[:, 3:4])
    np.testing.assert_allclose(rows[:, 4:], q_ref, atol=1e-8)
    back, back_times = rigs.tum_to_poses(tum)
    np.testing.assert_allclose(back, poses, atol=1e-7)
    np.testing.assert_allclose(back_times, times)
    kitti = rigs.poses_to_kitti(poses)
    assert all(len(line.split()) == 12 for line in kitti.splitlines())
    np.testing.assert_allclose(rigs.kitti_to_poses(kitti), poses, atol=1e-7)
    with pytest.raises(ValueError, match="timestamps"):
        rigs.poses_to_tum(poses, times[:3])


def test_rigs_scale_exactly_and_reject_bad_input():
    np.testing.assert_allclose(
        rigs.kitti_K(), [[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1]], rtol=1e-6
    )
    double = rigs.kitti_K((750, 2484))  # the same field of view on a pixel grid twice as fine
    np.testing.assert_allclose(
        double, [[1443.0, 0, 1219.7], [0, 1443.0, 346.3], [0, 0, 1]], rtol=1e-6
    )
    wide = rigs.wide_K((320, 960), 0.4)
    np.testing.assert_allclose(wide, [[384.0, 0, 479.5], [0, 384.0, 159.5], [0, 0, 1]])
    with pytest.raises(ValueError, match="f_over_w"):
        rigs.wide_K((320, 960), 0.0)
    with pytest.raises(ValueError, match="motion"):
        scenes.render_sequence(1, 2, motion="fly", size=HW)
    with pytest.raises(ValueError, match="seed"):
        scenes.render_views(-1, 2, size=HW)
    with pytest.raises(ValueError, match="unknown render option"):
        scenes.render_views(1, 2, size=HW, colour="red")
    with pytest.raises(ValueError, match="n_views"):
        scenes.render_views(1, 0, size=HW)
    with pytest.raises(ValueError, match="K"):
        scenes.render_views(1, 1, size=HW, K=np.eye(2))


def test_vmap_over_cameras_matches_a_loop():
    scene = {k: jax.numpy.asarray(v) for k, v in layout.make_scene(2).arrays().items()}
    K = jax.numpy.asarray(rigs.kitti_K(HW))
    to_sun = jax.numpy.asarray(Look().to_sun)
    tiles = jax.numpy.arange(raycast.tile_count(HW, CFG))

    def first_hits(pose):
        camera = (pose[:3, :3], pose[:3, 3], K)
        geometry = raycast.frame_geometry(scene, camera, to_sun, 0.0, HW, CFG)
        rays = raycast.tile_rays(camera, tiles, HW, CFG)
        chunk = raycast.select_tiles(geometry, tiles)
        return raycast.cast_primary(camera[1], rays, chunk, CFG.near_m)[0]

    centres = layout.make_scene(2).street_x_positions[1:3]
    poses = rigs.make_poses([[x + 1.6, -HEIGHT, 0.0] for x in centres], [0.0, 0.3], 0.02, -0.01)
    poses = jax.numpy.asarray(poses, jax.numpy.float32)
    batched = jax.jit(jax.vmap(first_hits))(poses)
    looped = [jax.jit(first_hits)(pose) for pose in poses]
    np.testing.assert_allclose(np.asarray(batched), np.stack(looped), rtol=1e-4)  # fusion order
    assert np.isfinite(np.asarray(batched)).mean() > 0.3  # both cameras see the scene
