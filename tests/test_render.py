"""Tests for envs_mjx.render: geometry against mjx.ray and analytic answers, shading,
jit / vmap, motion and occlusion. Images are 48x48; everything runs on CPU."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import render

# Visible groups for mjx.ray, matching the renderer's default hidden_groups=(3, 4, 5).
VISIBLE_GROUPS = (1, 1, 1, 0, 0, 0)

ORACLE_SCENE = """
<mujoco>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="red" rgba="0.9 0.1 0.1 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="0.6 0.5 0.01" rgba="0.8 0.8 0.8 1"/>
    <geom name="box_rot" type="box" size="0.1 0.15 0.05" pos="0.2 0.1 0.12" euler="20 30 40" rgba="0 0 1 1"/>
    <geom name="sphere" type="sphere" size="0.08" pos="-0.2 0.1 0.15" material="red"/>
    <geom name="capsule" type="capsule" size="0.04 0.12" pos="0.02 -0.2 0.14" euler="60 10 0" rgba="0 1 0 1"/>
    <geom name="ellipsoid" type="ellipsoid" size="0.1 0.05 0.07" pos="-0.25 -0.2 0.1" euler="0 45 15"/>
    <body pos="0.0 0.25 0.1"><freejoint/>
      <geom name="cube" type="box" size="0.05 0.05 0.05" euler="45 0 30" rgba="1 1 0 1"/>
    </body>
    <geom name="cylinder" type="cylinder" size="0.05 0.06" pos="0.35 -0.25 0.22" euler="30 0 20" rgba="1 0 1 1"/>
    <geom name="hidden" type="sphere" size="0.1" pos="0 0 0.3" group="3"/>
    <geom name="transparent" type="box" size="0.1 0.1 0.1" pos="0.3 -0.3 0.1" rgba="1 1 1 0"/>
  </worldbody>
</mujoco>
"""

SLIDER_SCENE = """
<mujoco>
  <worldbody>
    <geom name="wall" type="box" size="0.5 0.05 0.5" pos="0 0.3 0.2" rgba="0.2 0.2 0.9 1"/>
    <body name="ball" pos="0 0 0.2">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <geom name="ball" type="sphere" size="0.1" rgba="0.9 0.2 0.2 1"/>
    </body>
  </worldbody>
</mujoco>
"""


def _on_a_silhouette(ids):
  """[H, W] bool: pixels whose 4-neighbourhood holds another geom id (or the background)."""
  padded = np.pad(ids, 1, mode="edge")
  centre = padded[1:-1, 1:-1]
  return ((padded[:-2, 1:-1] != centre) | (padded[2:, 1:-1] != centre)
          | (padded[1:-1, :-2] != centre) | (padded[1:-1, 2:] != centre))


def assert_ids_match(got, expected, most_differing=2):
  """Geom ids of two programs that trace the same rays: equal on every pixel but those on
  a silhouette, where a ray that grazes an edge is a tie the two may round either way;
  at most most_differing such pixels."""
  got, expected = np.asarray(got), np.asarray(expected)
  differ = got != expected
  assert not (differ & ~_on_a_silhouette(expected)).any(), np.argwhere(differ & ~_on_a_silhouette(expected))
  assert differ.sum() <= most_differing, np.argwhere(differ)


def _scene(xml):
  """(MjModel, mjx.Model, mjx.Data) with positions computed on the host."""
  mj_model = mujoco.MjModel.from_xml_string(xml)
  mj_data = mujoco.MjData(mj_model)
  mujoco.mj_forward(mj_model, mj_data)
  return mj_model, mjx.put_model(mj_model), mjx.put_data(mj_model, mj_data)


def _oracle(mx, dx, camera):
  """mjx.ray for every pixel ray: distance [H, W] (-1 on a miss), geom id [H, W]."""
  origin, dirs = render.camera_rays(camera)
  ray = lambda vec: mjx.ray(mx, dx, jnp.asarray(origin), vec, geomgroup=VISIBLE_GROUPS)
  dist, ids = jax.jit(jax.vmap(ray))(jnp.asarray(dirs.reshape(-1, 3)))
  return np.asarray(dist).reshape(dirs.shape[:2]), np.asarray(ids).reshape(dirs.shape[:2])


def _cylinder_analytic(origin, dirs, xpos, xmat, radius, half_len):
  """Slab method in float64: distance [...] (inf on a miss) and local hit z [...]."""
  o = xmat.T @ (origin.astype(np.float64) - xpos)
  d = dirs.astype(np.float64) @ xmat  # rows: xmat.T @ dir
  a = d[..., 0] ** 2 + d[..., 1] ** 2
  b = o[0] * d[..., 0] + o[1] * d[..., 1]
  c = o[0] ** 2 + o[1] ** 2 - radius ** 2
  disc = b * b - a * c
  root = np.sqrt(np.maximum(disc, 0.0))
  with np.errstate(divide="ignore", invalid="ignore"):
    side_in, side_out = (-b - root) / a, (-b + root) / a
    slab = np.stack([(-half_len - o[2]) / d[..., 2], (half_len - o[2]) / d[..., 2]])
  enter = np.maximum(side_in, slab.min(axis=0))
  leave = np.minimum(side_out, slab.max(axis=0))
  hit = (disc > 0) & (enter <= leave) & (leave >= 0)
  t = np.where(hit, np.where(enter >= 0, enter, leave), np.inf)
  return t, o[2] + np.where(hit, t, 0.0) * d[..., 2]


def test_camera_rays_geometry():
  camera = render.Camera(pos=(0.0, -1.0, 0.5), lookat=(0.0, 0.0, 0.5), fovy_deg=60.0)
  origin, dirs = render.camera_rays(camera)
  assert origin.shape == (3,) and dirs.shape == (48, 48, 3) and dirs.dtype == np.float32
  np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-6)
  centre = dirs[23:25, 23:25].reshape(-1, 3).mean(axis=0)
  np.testing.assert_allclose(centre / np.linalg.norm(centre), [0.0, 1.0, 0.0], atol=1e-6)
  assert dirs[0, 24, 2] > 0 > dirs[-1, 24, 2]  # row 0 is the top
  assert dirs[24, 0, 0] < 0 < dirs[24, -1, 0]  # column 0 is the left (-x here)
  # Pinhole: dir ~ forward + u * right + v * up with v = tan(fovy / 2) * (1 - (2 row + 1) / H).
  v = dirs[:, 5, 2] / dirs[:, 5, 1]  # forward = +y, up = +z
  expected_v = np.tan(np.deg2rad(30.0)) * (1.0 - (2.0 * np.arange(48) + 1.0) / 48.0)
  np.testing.assert_allclose(v, expected_v, atol=1e-6)


@pytest.mark.parametrize("camera", [
    render.Camera(pos=(0.9, -0.8, 0.7), lookat=(0.0, 0.0, 0.1), fovy_deg=50.0),
    render.Camera(pos=(-0.3, -0.7, 0.18), lookat=(0.1, 0.2, 0.1), fovy_deg=70.0),
])
def test_geom_ids_and_distances_match_mjx_ray(camera):
  """mjx.ray is the oracle for all types but cylinders (which it skips); the cylinder
  (kept clear of the other geoms) comes from the float64 slab method below."""
  mj_model, mx, dx = _scene(ORACLE_SCENE)
  renderer = render.make_renderer(mj_model, camera)
  distance, geom_id = jax.jit(renderer.trace)(dx)
  oracle_distance, oracle_id = _oracle(mx, dx, camera)
  cyl = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "cylinder")
  origin, dirs = render.camera_rays(camera)
  cyl_t, _ = _cylinder_analytic(origin, dirs, np.asarray(dx.geom_xpos[cyl], np.float64),
                                np.asarray(dx.geom_xmat[cyl], np.float64), *mj_model.geom_size[cyl, :2])
  cyl_wins = np.isfinite(cyl_t) & ((oracle_id < 0) | (cyl_t < oracle_distance))
  oracle_id = np.where(cyl_wins, cyl, oracle_id)
  oracle_distance = np.where(cyl_wins, cyl_t, oracle_distance)
  assert_ids_match(geom_id, oracle_id)  # every pixel but a grazing ray or two on an edge
  hit = (oracle_id >= 0) & (np.asarray(geom_id) == oracle_id)
  np.testing.assert_allclose(np.asarray(distance)[hit], oracle_distance[hit], atol=1e-4)
  assert np.all(np.asarray(distance)[np.asarray(geom_id) < 0] == -1.0)
  # Not vacuous: plane, background and several solids are in view; hidden ones are not.
  name = lambda i: mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, i)
  seen = {name(i) for i in np.unique(oracle_id) if i >= 0}
  assert {"floor", "box_rot", "sphere", "capsule", "ellipsoid", "cube", "cylinder"} <= seen, seen
  assert not {"hidden", "transparent"} & {name(i) for i in np.unique(np.asarray(geom_id)) if i >= 0}


def test_hidden_groups_and_alpha_decide_what_is_drawn():
  mj_model, _, dx = _scene(ORACLE_SCENE)
  hidden_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "hidden")
  transparent_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "transparent")
  assert hidden_id not in render.drawn_geom_ids(mj_model)
  assert transparent_id not in render.drawn_geom_ids(mj_model)
  camera = render.Camera(pos=(0.0, -1.0, 0.3), lookat=(0.0, 0.0, 0.3))
  renderer = render.make_renderer(mj_model, camera, hidden_groups=())
  assert hidden_id in np.asarray(jax.jit(renderer.geom_id_image)(dx))


@pytest.mark.parametrize("camera", [
    render.Camera(pos=(0.5, -0.6, 0.6), lookat=(0.0, 0.0, 0.2)),
    render.Camera(pos=(-0.4, 0.5, -0.3), lookat=(0.0, 0.0, 0.2), fovy_deg=40.0),
])
def test_cylinder_matches_analytic_intersection(camera):
  xml = """<mujoco><worldbody>
    <geom name="cyl" type="cylinder" size="0.12 0.15" pos="0.02 0.01 0.2" euler="25 -35 10" rgba="1 0.5 0.25 1"/>
  </worldbody></mujoco>"""
  mj_model, _, dx = _scene(xml)
  radius, half_len = mj_model.geom_size[0, :2]
  xpos, xmat = np.asarray(dx.geom_xpos[0], np.float64), np.asarray(dx.geom_xmat[0], np.float64)
  axis_world = xmat[:, 2]
  renderer = render.make_renderer(mj_model, camera, light_dir=tuple(axis_world), ambient=0.0)
  distance, geom_id = jax.jit(renderer.trace)(dx)
  origin, dirs = render.camera_rays(camera)
  expected_t, hit_z = _cylinder_analytic(origin, dirs, xpos, xmat, radius, half_len)
  hit = np.isfinite(expected_t)
  assert 100 < hit.sum() < hit.size  # the cylinder and the background are both in view
  assert_ids_match(geom_id, np.where(hit, 0, -1))
  hit = hit & (np.asarray(geom_id) == 0)
  np.testing.assert_allclose(np.asarray(distance)[hit], expected_t[hit], atol=1e-4)
  # Normals: light along the axis, no ambient -> a flat cap is fully lit (the +z cap;
  # the -z cap and the round side are black). Skip pixels within 1e-3 of a cap rim,
  # where float32 and float64 may classify the hit point differently.
  image = np.asarray(jax.jit(renderer.render)(dx)).astype(np.int32)
  on_top = hit & (np.abs(hit_z - half_len) < 1e-6)
  on_side = hit & (np.abs(hit_z) < half_len - 1e-3)
  on_bottom = hit & (np.abs(hit_z + half_len) < 1e-6)
  assert on_top.sum() + on_bottom.sum() > 10 and on_side.sum() > 20
  np.testing.assert_array_equal(image[on_top], np.broadcast_to([255, 128, 64], image[on_top].shape))
  assert image[on_side].max() <= 1 and image[on_bottom].max(initial=0) == 0
  assert np.all(image[~hit] == 0)


def test_lambert_shading_and_one_sided_plane():
  xml = """<mujoco><worldbody>
    <geom type="plane" size="0 0 1" rgba="0.4 0.8 1.0 1"/>
  </worldbody></mujoco>"""
  mj_model, _, dx = _scene(xml)
  light = (np.sin(np.pi / 3), 0.0, np.cos(np.pi / 3))  # 60 deg from the normal: lambert 0.5
  above = render.Camera(pos=(0.0, 0.0, 1.0), lookat=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
  renderer = render.make_renderer(mj_model, above, light_dir=light, ambient=0.2,
                                  background_rgb=(0.0, 1.0, 0.0))
  image = np.asarray(renderer.render(dx))
  # 255 * rgb * (0.2 + 0.8 * 0.5) = 255 * (0.24, 0.48, 0.6) -> (61, 122, 153)
  np.testing.assert_array_equal(image, np.broadcast_to(np.uint8([61, 122, 153]), image.shape))
  below = render.Camera(pos=(0.0, 0.0, -1.0), lookat=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
  renderer = render.make_renderer(mj_model, below, background_rgb=(0.0, 1.0, 0.0))
  assert np.all(np.asarray(renderer.geom_id_image(dx)) == -1)  # planes are one-sided
  assert np.all(np.asarray(renderer.render(dx)) == np.uint8([0, 255, 0]))


def test_shading_matches_analytic_normals():
  """White geoms, no ambient: each pixel is round(255 * max(0, n . light)) with n the
  analytic normal at the traced hit point (+-1 level for float32 vs float64), turned
  towards the eye (the dome encloses the camera: its inner side is seen)."""
  xml = """<mujoco><default><geom rgba="1 1 1 1"/></default><worldbody>
    <geom name="sphere" type="sphere" size="0.1" pos="-0.25 0 0.1"/>
    <geom name="capsule" type="capsule" size="0.05 0.1" pos="0 0.05 0.1" euler="40 20 0"/>
    <geom name="ellipsoid" type="ellipsoid" size="0.1 0.05 0.07" pos="0.25 0 0.1" euler="10 30 0"/>
    <geom name="box" type="box" size="0.06 0.08 0.05" pos="0 -0.2 0.1" euler="25 -20 35"/>
    <geom name="dome" type="sphere" size="3"/>
  </worldbody></mujoco>"""
  mj_model, _, dx = _scene(xml)
  camera = render.Camera(pos=(0.3, -0.9, 0.6), lookat=(0.0, 0.0, 0.1))
  light = np.array([0.4, -0.6, 0.7]) / np.linalg.norm([0.4, -0.6, 0.7])
  renderer = render.make_renderer(mj_model, camera, light_dir=tuple(light), ambient=0.0)
  distance, geom_id = map(np.asarray, jax.jit(renderer.trace)(dx))
  image = np.asarray(jax.jit(renderer.render)(dx)).astype(np.int32)
  assert np.all(image == image[..., :1])  # white geoms: grey levels
  origin, dirs = render.camera_rays(camera)
  hit_points = origin + distance[..., None].astype(np.float64) * dirs  # [H, W, 3]
  gid = lambda name: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)

  def local(name):  # hit points of that geom's pixels in its frame, and its frame
    i = gid(name)
    xmat = np.asarray(dx.geom_xmat[i], np.float64)
    return (hit_points[geom_id == i] - np.asarray(dx.geom_xpos[i])) @ xmat, xmat, mj_model.geom_size[i]

  expected_normals = {}
  p, xmat, size = local("sphere")
  expected_normals["sphere"] = p @ xmat.T
  p, xmat, size = local("dome")
  expected_normals["dome"] = -p @ xmat.T
  p, xmat, size = local("capsule")
  p[:, 2] -= np.clip(p[:, 2], -size[1], size[1])
  expected_normals["capsule"] = p @ xmat.T
  p, xmat, size = local("ellipsoid")
  expected_normals["ellipsoid"] = (p / size ** 2) @ xmat.T
  for name, normal in expected_normals.items():
    normal = normal / np.linalg.norm(normal, axis=1, keepdims=True)
    expected = np.round(255 * np.maximum(normal @ light, 0.0))
    assert len(expected) > 30, name
    np.testing.assert_allclose(image[geom_id == gid(name), 0], expected, atol=1, err_msg=name)
  # Box: the normal of the face the hit point lies on (skip points within 1e-4 of an edge).
  p, xmat, size = local("box")
  on_face = np.abs(np.abs(p) - size) < 1e-4  # [N, 3]
  single = on_face.sum(axis=1) == 1
  normal = (on_face * np.sign(p))[single] @ xmat.T
  expected = np.round(255 * np.maximum(normal @ light, 0.0))
  assert single.sum() > 30 and len(np.unique(expected)) >= 2
  np.testing.assert_allclose(image[geom_id == gid("box"), 0][single], expected, atol=1)


def _ball_batch(qpos_rows):
  """Renderer for SLIDER_SCENE plus a batch of mjx.Data, one per (x, y) row."""
  mj_model = mujoco.MjModel.from_xml_string(SLIDER_SCENE)
  mj_data = mujoco.MjData(mj_model)
  batch = []
  for qpos in qpos_rows:
    mj_data.qpos[:] = qpos
    mujoco.mj_forward(mj_model, mj_data)
    batch.append(mjx.put_data(mj_model, mj_data))
  camera = render.Camera(pos=(0.0, -1.0, 0.2), lookat=(0.0, 0.0, 0.2))
  return mj_model, render.make_renderer(mj_model, camera), jax.tree.map(lambda *x: jnp.stack(x), *batch)


def test_render_jit_vmap_motion_and_occlusion():
  qpos = [[0.0, 0.0], [0.15, 0.0], [0.0, 0.6]]  # centre; moved right (+x); behind wall
  mj_model, renderer, batch = _ball_batch(qpos)
  images = jax.jit(jax.vmap(renderer.render))(batch)
  distance, ids = map(np.asarray, jax.jit(jax.vmap(renderer.trace))(batch))
  assert images.shape == (3, 48, 48, 3) and images.dtype == jnp.uint8
  single = jax.jit(renderer.render)(jax.tree.map(lambda x: x[1], batch))
  # The single and the batched render are two programs: the same pixels to one grey level,
  # but a ray that grazes the ball's edge may land on either side of it.
  single_ids = jax.jit(renderer.geom_id_image)(jax.tree.map(lambda x: x[1], batch))
  assert_ids_match(single_ids, ids[1])
  same_geom = np.asarray(single_ids) == ids[1]
  assert np.abs(np.asarray(single, int) - np.asarray(images[1], int))[same_geom].max() <= 1
  ball = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "ball")
  wall = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "wall")
  ball_cols = [np.nonzero(ids[i] == ball)[1] for i in range(3)]
  assert ball_cols[0].size > 50 and abs(ball_cols[0].mean() - 23.5) < 0.5
  assert ball_cols[1].mean() > ball_cols[0].mean() + 5  # +x is image right
  # Ball in front occludes the wall at the centre; behind the wall it disappears.
  assert np.all(ids[0, 22:26, 22:26] == ball) and np.all(ids[2, 22:26, 22:26] == wall)
  assert ball_cols[2].size == 0
  # The same in the RGB images: the red ball's pixels move right, then vanish.
  red_cols = [np.nonzero(im[..., 0].astype(int) - im[..., 2] > 50)[1] for im in np.asarray(images)]
  assert red_cols[1].mean() > red_cols[0].mean() + 5 and red_cols[2].size == 0
  # Pixel-centre rays near the axis: the ball's front is 1 - r = 0.9 away, to ~1e-3.
  np.testing.assert_allclose(distance[0, 23:25, 23:25], 0.9, atol=2e-3)


def test_material_colour_rule():
  xml = """<mujoco><asset><material name="m" rgba="0.1 0.2 0.3 1"/></asset><worldbody>
    <geom type="sphere" size="0.1" material="m"/>
    <geom type="sphere" size="0.1" material="m" rgba="1 0 0 1"/>
    <geom type="sphere" size="0.1"/>
  </worldbody></mujoco>"""
  rgba = render.geom_rgba(mujoco.MjModel.from_xml_string(xml))
  np.testing.assert_allclose(rgba, [[0.1, 0.2, 0.3, 1], [1, 0, 0, 1], [0.5, 0.5, 0.5, 1]], atol=1e-7)


def test_config_errors_name_the_field():
  with pytest.raises(ValueError, match="fovy_deg"):
    render.Camera(pos=(0, 0, 1), lookat=(0, 0, 0), up=(0, 1, 0), fovy_deg=180.0)
  with pytest.raises(ValueError, match="Camera.up"):
    render.Camera(pos=(0, 0, 1), lookat=(0, 0, 0))  # up parallel to the view direction
  with pytest.raises(ValueError, match="lookat"):
    render.Camera(pos=(0, 0, 1), lookat=(0, 0, 1))
  mj_model = mujoco.MjModel.from_xml_string(SLIDER_SCENE)
  camera = render.Camera(pos=(0, -1, 0.2), lookat=(0, 0, 0.2))
  with pytest.raises(ValueError, match="ambient"):
    render.make_renderer(mj_model, camera, ambient=1.5)
  with pytest.raises(ValueError, match="geom_ids"):
    render.make_renderer(mj_model, camera, geom_ids=[7])
