"""CPU renderer: projection vs masks, depth, occlusion, room, clipping, robustness.

References are computed independently of the rasterizer: per-pixel viewing rays from
``Camera.rays`` (OpenCV pixel centres, exact undistortion) intersected analytically with
boxes and planes.
"""

import numba
import numpy as np
import pytest

from appliance.geometry.camera import Camera
from appliance.render import Mesh, Renderer, RenderResult, Room, point_visibility
from appliance.render.primitives import box, subdivided_box, synthetic_person, uv_ellipsoid
from appliance.sim.rig import make_rig

SIZE = 256
BOX_CENTER = np.array([0.2, -0.1, 1.0])
BOX_SIZE = np.array([0.6, 0.5, 0.7])


def box_mesh(center=BOX_CENTER, size=BOX_SIZE, instance=0, color=(200, 80, 40), n=8):
    v, f = subdivided_box(center, size, n)
    return Mesh(v, f, np.broadcast_to(np.array(color, np.uint8), v.shape), instance=instance)


def pixel_grid(cam):
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    return np.stack([u, v], -1)


def ray_box_depth(cam, center, size):
    """Camera-frame z (H, W) of the first hit of each pixel's ray with a box; inf if none."""
    dirs = cam.rays(pixel_grid(cam))
    o = cam.center
    lo, hi = center - size / 2, center + size / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / dirs
        t2 = (hi - o) / dirs
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tmax >= tmin) & (tmin > 0)
    z = tmin * (dirs @ cam.R[2])  # distance along the ray -> camera z
    return np.where(hit, z, np.inf)


def ray_plane_z_depth(cam, height):
    """Camera-frame z of each pixel's ray hitting the horizontal plane z = height; inf if none."""
    dirs = cam.rays(pixel_grid(cam))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (height - cam.center[2]) / dirs[..., 2]
    z = s * (dirs @ cam.R[2])
    return np.where(s > 0, z, np.inf)


@pytest.fixture(scope="module")
def rigs():
    return {True: make_rig(num_cameras=6, width=SIZE, height=SIZE, seed=0, distortion=True),
            False: make_rig(num_cameras=6, width=SIZE, height=SIZE, seed=0, distortion=False)}


@pytest.fixture(scope="module")
def renderer():
    return Renderer(SIZE, SIZE, room=False)


@pytest.mark.parametrize("distortion", [False, True])
def test_projection_agrees_with_mask(rigs, renderer, distortion):
    mesh = box_mesh()
    for cam in rigs[distortion]:
        assert cam.has_distortion == distortion
        res = renderer.render(cam, [mesh])
        mask = res.instance == 0
        ref = np.isfinite(ray_box_depth(cam, BOX_CENTER, BOX_SIZE))
        assert mask.sum() > 500
        # same silhouette as the exact ray-cast reference, up to boundary pixels
        assert (mask != ref).sum() <= 0.02 * ref.sum() + 4 * np.sqrt(ref.sum())
        # projected vertices (Camera.project) land inside the (1-px dilated) mask
        uv = np.rint(cam.project(mesh.vertices)).astype(int)
        padded = np.pad(mask, 1)
        dilated = np.zeros_like(mask)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                dilated |= padded[dy:dy + SIZE, dx:dx + SIZE]
        assert dilated[uv[:, 1], uv[:, 0]].all()
        # mask centroid within 1 px of the reference centroid and of the projected box centre
        vs, us = np.nonzero(mask)
        rv, ru = np.nonzero(ref)
        assert np.hypot(us.mean() - ru.mean(), vs.mean() - rv.mean()) < 0.5
        # a small cube: its mask centroid is its projected centre (perspective skew is tiny)
        small = renderer.render(cam, [box_mesh(BOX_CENTER, np.array([0.12, 0.12, 0.12]), n=2)])
        vs, us = np.nonzero(small.instance == 0)
        c = cam.project(BOX_CENTER[None])[0]
        assert len(us) > 20
        assert np.hypot(us.mean() - c[0], vs.mean() - c[1]) < 1.0


@pytest.mark.parametrize("distortion", [False, True])
def test_depth_is_camera_frame_z_of_the_surface(rigs, renderer, distortion):
    mesh = box_mesh()
    for cam in rigs[distortion][:3]:
        res = renderer.render(cam, [mesh])
        assert res.depth.dtype == np.float32 and res.depth.shape == (SIZE, SIZE)
        ref = ray_box_depth(cam, BOX_CENTER, BOX_SIZE)
        both = (res.instance == 0) & np.isfinite(ref)
        # interior: both this pixel and its 4 neighbours covered in both images
        inner = both.copy()
        inner[1:-1, 1:-1] &= both[:-2, 1:-1] & both[2:, 1:-1] & both[1:-1, :-2] & both[1:-1, 2:]
        err = np.abs(res.depth[inner] - ref[inner])
        assert inner.sum() > 300
        assert np.median(err) < 1e-4 and err.max() < (2e-3 if distortion else 5e-4)
        assert np.all(np.isinf(res.depth[res.instance == -1]))


def test_nearer_object_hides_farther(rigs, renderer):
    cam = rigs[True][0]
    # put a small box between the camera and the big one
    toward_cam = cam.center - BOX_CENTER
    near_center = BOX_CENTER + 0.4 * toward_cam
    near = box_mesh(near_center, np.array([0.2, 0.2, 0.2]), instance=1, color=(20, 200, 20))
    far = box_mesh(instance=0)
    for order in ([near, far], [far, near]):
        res = renderer.render(cam, order)
        ref_near = np.isfinite(ray_box_depth(cam, near_center, np.array([0.2, 0.2, 0.2])))
        core = ref_near.copy()
        core[1:-1, 1:-1] &= ref_near[:-2, 1:-1] & ref_near[2:, 1:-1] & ref_near[1:-1, :-2] & ref_near[1:-1, 2:]
        assert core.sum() > 50
        assert np.all(res.instance[core] == 1)
        assert (res.instance == 0).sum() > 100  # the far box still shows around it
        d_near = np.linalg.norm(near_center - cam.center)
        assert np.all(res.depth[core] < d_near + 0.2)


def test_room_floor_depth_and_wall_occlusion(rigs):
    r = Renderer(SIZE, SIZE, room=True)
    for distortion in (False, True):
        cam = rigs[distortion][1]
        res = r.render(cam, [])
        floor_ref = ray_plane_z_depth(cam, 0.0)
        room = Room()
        # pixels whose floor hit lies well inside the room must show the floor
        dirs = cam.rays(pixel_grid(cam))
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -cam.center[2] / dirs[..., 2]
        hit = cam.center + s[..., None] * dirs
        inside = (s > 0) & (np.abs(hit[..., 0]) < room.half_x - 0.05) & (np.abs(hit[..., 1]) < room.half_y - 0.05)
        assert inside.sum() > 1000
        assert np.allclose(res.depth[inside], floor_ref[inside], rtol=1e-4, atol=1e-4)
        assert np.all(res.instance == -1)
        assert np.all(np.isfinite(res.depth[inside]))
        # checkered floor: two tile colours
        colours = np.unique(res.rgb[inside].reshape(-1, 3), axis=0)
        assert len(colours) >= 2
    # a box outside the room, behind a wall, is hidden by that wall
    cam = rigs[False][0]
    direction = BOX_CENTER - cam.center
    direction[2] = 0
    direction /= np.linalg.norm(direction)
    behind_wall = BOX_CENTER + direction * 6.0
    behind_wall[2] = 1.0
    hidden = box_mesh(behind_wall, np.array([0.5, 0.5, 0.5]), instance=3)
    res_room = r.render(cam, [hidden])
    res_free = Renderer(SIZE, SIZE, room=False).render(cam, [hidden])
    assert (res_free.instance == 3).sum() > 20
    assert (res_room.instance == 3).sum() == 0


def test_person_in_room_stands_on_floor(rigs):
    r = Renderer(SIZE, SIZE, room=True)
    person = synthetic_person((0.0, 0.0), instance=0, detail=0.4)
    for cam in rigs[True][:2]:
        res = r.render(cam, [person])
        assert res.rgb.dtype == np.uint8 and res.rgb.shape == (SIZE, SIZE, 3)
        assert res.instance.dtype == np.int16
        assert (res.instance == 0).sum() > 300
        # person pixels are nearer than the room behind them would be
        empty = r.render(cam, [])
        m = res.instance == 0
        assert np.all(res.depth[m] < empty.depth[m])
        # shading differs from the room: person pixels changed colour
        assert np.mean(np.any(res.rgb[m] != empty.rgb[m], axis=-1)) > 0.95


def test_near_plane_clipping_matches_plane_depth(rigs):
    """A huge quad through and behind the camera is clipped, not dropped or mangled."""
    cam = rigs[False][2]
    height = cam.center[2] - 0.4
    c = cam.center
    v = np.array([[c[0] - 20, c[1] - 20, height], [c[0] + 20, c[1] - 20, height],
                  [c[0] + 20, c[1] + 20, height], [c[0] - 20, c[1] + 20, height]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    quad = Mesh(v, f, np.full((4, 3), 128, np.uint8), instance=2)
    # sanity: both triangles cross the near plane
    z = cam.world_to_camera(v)[:, 2]
    assert (z < 0.05).any() and (z > 0.05).any()
    r = Renderer(SIZE, SIZE, room=False)
    res = r.render(cam, [quad])
    ref = ray_plane_z_depth(cam, height)
    dirs = cam.rays(pixel_grid(cam))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (height - c[2]) / dirs[..., 2]
    hit = c + s[..., None] * dirs
    covered = np.isfinite(ref) & (np.abs(hit[..., 0] - c[0]) < 19.9) & (np.abs(hit[..., 1] - c[1]) < 19.9)
    edge = np.isfinite(ref) & ~covered & (np.abs(hit[..., 0] - c[0]) < 20.1) & (np.abs(hit[..., 1] - c[1]) < 20.1)
    assert covered.sum() > 1000
    drawn = res.instance == 2
    assert np.all(drawn[covered]) and not np.any(drawn[~covered & ~edge])
    assert np.allclose(res.depth[covered], ref[covered], rtol=1e-4)
    assert np.all(res.depth[covered] >= 0.05 * 0.999)


def test_degenerate_offscreen_and_behind_geometry_do_not_crash(rigs):
    cam = rigs[True][0]
    r = Renderer(SIZE, SIZE, room=True)
    # zero-area triangles (one point, repeated index, collinear) and a NaN vertex draw nothing
    v = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [np.nan, 0, 1], [0.2, 0, 1], [0.1, 0, 1]], np.float32)
    f = np.array([[0, 1, 2], [0, 3, 5], [4, 5, 0], [0, 0, 5]], np.int32)
    junk = Mesh(v, f, np.zeros((6, 3), np.uint8), instance=0)
    behind = box_mesh(cam.center - 2.0 * cam.R[2], np.array([0.5, 0.5, 0.5]), instance=1)
    far_off = box_mesh(cam.center + 3.0 * cam.R[0] * 10, np.array([0.5, 0.5, 0.5]), instance=2)
    around = box_mesh(cam.center, np.array([1.0, 1.0, 1.0]), instance=3)  # camera inside a box
    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.uint8), instance=4)
    base = r.render(cam, [])
    res = r.render(cam, [junk, behind, far_off, empty])
    assert np.array_equal(res.instance, base.instance)
    assert np.array_equal(res.depth, base.depth)
    # far-away and behind-the-camera vertices: drawn or dropped, never garbage
    huge = Mesh(np.array([[1e9, 1e9, 1e9], [0.1, 0, 1], [0, 0, 1], *(cam.center - 1e9 * cam.R[2])[None]], np.float32),
                np.array([[0, 1, 2], [3, 1, 2], [0, 3, 1]], np.int32), np.zeros((4, 3), np.uint8), instance=5)
    res = r.render(cam, [huge])
    assert set(np.unique(res.instance)) <= {-1, 5}
    assert np.all(res.depth[res.instance == 5] >= 0.05 * 0.999)
    assert not np.isnan(res.depth).any()
    inside = r.render(cam, [around])
    assert np.all(inside.instance == 3)  # the walls of the box around the camera fill the view
    assert np.all(inside.depth <= 0.9) and np.all(inside.depth >= 0.05 * 0.999)


def test_culling_and_thread_count_do_not_change_the_image(rigs):
    cam = rigs[True][3]
    people = [synthetic_person((0.0, 0.0), instance=0, detail=0.4),
              synthetic_person((0.6, 0.4), yaw=1.0, instance=1, detail=0.4, shirt=(200, 40, 40))]
    ref = Renderer(SIZE, SIZE, cull_backfaces=False, threads=1).render(cam, people)
    for kwargs in ({"cull_backfaces": True, "threads": 1}, {"cull_backfaces": True, "threads": None},
                   {"cull_backfaces": False, "threads": numba.config.NUMBA_NUM_THREADS}):
        res = Renderer(SIZE, SIZE, **kwargs).render(cam, people)
        assert np.array_equal(res.instance, ref.instance)
        assert np.array_equal(res.depth, ref.depth)
        assert np.abs(res.rgb.astype(int) - ref.rgb.astype(int)).max() <= 1


def test_winding_does_not_matter(rigs):
    cam = rigs[True][0]
    v, f = uv_ellipsoid(BOX_CENTER, (0.3, 0.3, 0.3), 12, 16)
    colors = np.full(v.shape, 180, np.uint8)
    r = Renderer(SIZE, SIZE, room=False)
    a = r.render(cam, [Mesh(v, f, colors)])
    b = r.render(cam, [Mesh(v, f[:, ::-1], colors)])
    assert np.array_equal(a.instance, b.instance)
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max() <= 1
    # lit side is brighter than the unlit side: shading is not flat
    lum = a.rgb[a.instance == 0].astype(float).sum(-1)
    assert lum.max() - lum.min() > 60


def test_instance_depth_fast_path_matches(rigs):
    cam = rigs[True][4]
    meshes = [box_mesh(), synthetic_person((0.5, 0.5), instance=1, detail=0.3)]
    r = Renderer(SIZE, SIZE, room=True)
    full = r.render(cam, meshes)
    fast = r.render_instance_depth(cam, meshes)
    assert isinstance(fast, RenderResult) and fast.rgb is None
    assert np.array_equal(full.instance, fast.instance)
    assert np.array_equal(full.depth, fast.depth)
    # repeated renders are identical (buffers are reset between calls)
    again = r.render(cam, meshes)
    assert np.array_equal(again.rgb, full.rgb) and np.array_equal(again.depth, full.depth)


def test_point_visibility(rigs):
    cam = rigs[False][0]
    toward_cam = cam.center - BOX_CENTER
    toward_cam /= np.linalg.norm(toward_cam)
    # a small blocker in front of the target's left part (not in front of its centre)
    blocker_center = BOX_CENTER + 0.8 * toward_cam - 0.2 * cam.R[0]
    blocker = box_mesh(blocker_center, np.array([0.12, 0.12, 0.12]), instance=1)
    target = box_mesh(instance=0)
    r = Renderer(SIZE, SIZE, room=True)
    res = r.render_instance_depth(cam, [target, blocker])
    # the face of the target box turned to the camera: pick a visible surface point
    vs, us = np.nonzero(res.instance == 0)
    k = len(vs) // 2
    surface = cam.center + cam.rays(np.array([[us[k], vs[k]]], float))[0] * (
        res.depth[vs[k], us[k]] / (cam.rays(np.array([[us[k], vs[k]]], float))[0] @ cam.R[2]))
    points = np.array([
        surface,                          # on the visible surface: visible
        BOX_CENTER,                       # inside its own body, pixel shows the person: visible
        BOX_CENTER - 0.4 * toward_cam,    # behind the box centre, still own pixels: visible
        cam.center + 1.25 * (blocker_center - cam.center),  # hidden behind the blocker: not visible
        cam.center - cam.R[2],            # behind the camera
        cam.center + 5 * cam.R[0] + 0.1 * cam.R[2],  # far outside the image
        [np.nan, 0, 0],
    ])
    vis = point_visibility(res, cam, points, instance=0)
    assert vis.tolist() == [True, True, True, False, False, False, False]
    # the blocker itself is visible as person 1
    assert point_visibility(res, cam, blocker_center[None], instance=1)[0]


def test_bad_inputs_raise_clear_errors(rigs):
    cam = rigs[True][0]
    r = Renderer(128, 128)
    with pytest.raises(ValueError, match="128x128"):
        r.render(cam, [])
    with pytest.raises(ValueError, match="faces"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 5]]), np.zeros((3, 3), np.uint8))
    with pytest.raises(ValueError, match="colors"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.zeros((2, 3), np.uint8))
    with pytest.raises(ValueError, match="instance"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), np.zeros((3, 3), np.uint8), instance=-1)
    with pytest.raises(TypeError, match="Mesh"):
        Renderer(SIZE, SIZE).render(cam, [np.zeros(3)])
    with pytest.raises(ValueError, match="points"):
        point_visibility(Renderer(SIZE, SIZE).render(cam, []), cam, np.zeros((3, 2)), 0)


def test_non_square_image_and_skew_free_camera():
    cam = make_rig(num_cameras=1, width=320, height=200, seed=2)[0]
    assert isinstance(cam, Camera)
    r = Renderer(320, 200, room=False)
    res = r.render(cam, [box_mesh()])
    assert res.instance.shape == (200, 320) and res.rgb.shape == (200, 320, 3)
    ref = np.isfinite(ray_box_depth(cam, BOX_CENTER, BOX_SIZE))
    assert ((res.instance == 0) != ref).sum() <= 0.05 * ref.sum() + 10


def test_plain_box_primitive_renders(rigs):
    v, f = box(BOX_CENTER, BOX_SIZE)
    cam = rigs[False][0]
    res = Renderer(SIZE, SIZE, room=False).render(cam, [Mesh(v, f, np.full((8, 3), 99, np.uint8))])
    ref = np.isfinite(ray_box_depth(cam, BOX_CENTER, BOX_SIZE))
    assert ((res.instance == 0) != ref).sum() <= 0.02 * ref.sum() + 4 * np.sqrt(ref.sum())
