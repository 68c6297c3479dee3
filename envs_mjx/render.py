"""Pure-JAX ray-casting renderer: an MJX scene to a small RGB uint8 image inside jit.

Every pixel ray is intersected exactly with every drawn geom, in the geom's local
frame, as dense [P, G] arrays (P = H*W pixels, G = drawn geoms); one reduction over
G picks the nearest hit. Shading then needs one gather per pixel from a [22, G]
table of the winner's pose, size and colour. No Python loops over pixels.
Cost: 4096 envs x 10 geoms x 48x48 render in 1.2 ms on one H200 (jit(vmap(render))).

  camera_rays(camera)          -> origin [3] f32, dirs [H, W, 3] f32 (unit length)
  renderer.render(data)        -> [H, W, 3] uint8
  renderer.geom_id_image(data) -> [H, W] int32, -1 where no geom is hit
  renderer.trace(data)         -> distance [H, W] f32 (-1 on a miss), geom id [H, W] i32

`data` is one mjx.Data (only geom_xpos [ngeom, 3] and geom_xmat [ngeom, 3, 3] are
read); `jax.vmap` the functions over a batch of envs. Static per-geom quantities
(type, size, colour, which geoms are drawn) come from the numpy MjModel.

Geom types: plane, sphere, capsule, ellipsoid, box, cylinder (mesh, hfield, sdf are
rejected at construction). Intersections follow MuJoCo's ray conventions (those of
mjx.ray), so geom ids and distances agree with it:
- plane: one-sided, seen only from its +z side; a finite rectangle |x| <= size[0],
  |y| <= size[1] along each axis whose size is > 0, infinite along an axis of size 0.
- a camera inside a closed geom sees that geom's inner surface.
Shading: Lambert from one directional light with two-sided normals, plus ambient:
  colour = rgb * (ambient + (1 - ambient) * max(0, n . light_dir)).
No shadows, specular, textures or transparency (alpha only decides whether a geom
is drawn). Colour follows MuJoCo's visualiser: the material's mat_rgba when
geom_matid >= 0 and the geom's rgba is the default (0.5, 0.5, 0.5, 1), else geom rgba.
Precision: float32, and no matmuls, so TF32 on GPUs does not touch the geometry.
"""

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

_MINVAL = mujoco.mjMINVAL
_GEOM = mujoco.mjtGeom
_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)


@dataclasses.dataclass(frozen=True)
class Camera:
  """Pinhole camera: eye `pos` looking at `lookat`; `fovy_deg` is the vertical field
  of view, pixels are square (horizontal extent scales with width / height)."""
  pos: tuple[float, float, float]
  lookat: tuple[float, float, float]
  up: tuple[float, float, float] = (0.0, 0.0, 1.0)
  fovy_deg: float = 45.0
  width: int = 48
  height: int = 48

  def __post_init__(self):
    for name in ("pos", "lookat", "up"):
      value = np.asarray(getattr(self, name), dtype=np.float64)
      if value.shape != (3,) or not np.all(np.isfinite(value)):
        raise ValueError(f"Camera.{name}={getattr(self, name)!r}: need 3 finite floats")
    if not 0.0 < self.fovy_deg < 180.0:
      raise ValueError(f"Camera.fovy_deg={self.fovy_deg!r}: allowed range (0, 180)")
    for name in ("width", "height"):
      value = getattr(self, name)
      if not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"Camera.{name}={value!r}: need an int >= 1")
    forward = np.subtract(self.lookat, self.pos, dtype=np.float64)
    if np.linalg.norm(forward) < 1e-9:
      raise ValueError(f"Camera.lookat={self.lookat!r} equals Camera.pos={self.pos!r}")
    up = np.asarray(self.up, dtype=np.float64)
    if np.linalg.norm(np.cross(forward, up)) <= 1e-6 * np.linalg.norm(forward) * np.linalg.norm(up):
      raise ValueError(f"Camera.up={self.up!r}: must be non-zero and not parallel to lookat - pos")


def _unit(v: np.ndarray) -> np.ndarray:
  return v / np.linalg.norm(v, axis=-1, keepdims=True)


def camera_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
  """Rays through pixel centres. Returns origin [3] f32 and unit dirs [H, W, 3] f32;
  row 0 is the top of the image, column 0 its left."""
  pos = np.asarray(camera.pos, np.float64)
  forward = _unit(np.asarray(camera.lookat, np.float64) - pos)
  right = _unit(np.cross(forward, np.asarray(camera.up, np.float64)))
  up = np.cross(right, forward)
  half_height = np.tan(np.deg2rad(camera.fovy_deg) / 2.0)
  half_width = half_height * camera.width / camera.height
  cols = ((np.arange(camera.width) + 0.5) / camera.width * 2.0 - 1.0) * half_width  # [W]
  rows = (1.0 - (np.arange(camera.height) + 0.5) / camera.height * 2.0) * half_height  # [H]
  dirs = forward + cols[None, :, None] * right + rows[:, None, None] * up  # [H, W, 3]
  return pos.astype(np.float32), _unit(dirs).astype(np.float32)


# ---------------------------------------------------------------------------------
# Exact ray / geom intersections in the geom's local frame. Vectors are tuples of 3
# components (structure of arrays, so XLA fuses each chain into one loop); components
# broadcast: origin (3 x [1, G]), direction (3 x [P, G]), size (3 x [1, G]). Each
# returns the ray parameter t [P, G] of the first surface hit at t >= 0, inf on a miss.
Vec3 = tuple[jax.Array, jax.Array, jax.Array]


def _dot(u: Vec3, v: Vec3) -> jax.Array:
  return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _safe_div(num: jax.Array, den: jax.Array) -> jax.Array:
  return num / (den + _MINVAL * (den == 0))


def _quadratic_roots(a, b, c) -> tuple[jax.Array, jax.Array]:
  """Roots (smaller, larger) of a t^2 + 2 b t + c = 0, a >= 0; inf if none or < 0."""
  det = b * b - a * c
  sqrt_det = jnp.sqrt(jnp.maximum(det, 0.0))
  t0, t1 = _safe_div(-b - sqrt_det, a), _safe_div(-b + sqrt_det, a)
  miss = det < _MINVAL
  return jnp.where(miss | (t0 < 0), jnp.inf, t0), jnp.where(miss | (t1 < 0), jnp.inf, t1)


def _first_root(a, b, c) -> jax.Array:
  t0, t1 = _quadratic_roots(a, b, c)
  return jnp.where(jnp.isinf(t0), t1, t0)


def _hit_plane(o: Vec3, d: Vec3, size: Vec3) -> jax.Array:
  t = -_safe_div(o[2], d[2])
  valid = (d[2] <= -_MINVAL) & (t >= 0)
  for k in (0, 1):  # finite rectangle along axes with size > 0
    valid &= (size[k] <= 0) | (jnp.abs(o[k] + t * d[k]) <= size[k])
  return jnp.where(valid, t, jnp.inf)


def _hit_sphere(o: Vec3, d: Vec3, size: Vec3) -> jax.Array:
  return _first_root(_dot(d, d), _dot(d, o), _dot(o, o) - size[0] * size[0])


def _hit_ellipsoid(o: Vec3, d: Vec3, size: Vec3) -> jax.Array:
  inv_sq = tuple(_safe_div(1.0, s * s) for s in size)
  scaled_d = tuple(w * x for w, x in zip(inv_sq, d))
  scaled_o = tuple(w * x for w, x in zip(inv_sq, o))
  return _first_root(_dot(scaled_d, d), _dot(scaled_d, o), _dot(scaled_o, o) - 1.0)


def _hit_round_side(o: Vec3, d: Vec3, radius, half_len) -> jax.Array:
  """Infinite cylinder |xy| = radius, clipped to |z| <= half_len."""
  a = d[0] * d[0] + d[1] * d[1]
  b = d[0] * o[0] + d[1] * o[1]
  c = o[0] * o[0] + o[1] * o[1] - radius * radius
  t = _first_root(a, b, c)
  return jnp.where(jnp.abs(o[2] + t * d[2]) <= half_len, t, jnp.inf)


def _hit_capsule(o: Vec3, d: Vec3, size: Vec3) -> jax.Array:
  radius, half_len = size[0], size[1]
  t = _hit_round_side(o, d, radius, half_len)
  for cap_sign in (1.0, -1.0):  # hemispherical caps at z = +-half_len
    rel = (o[0], o[1], o[2] - cap_sign * half_len)
    for t_cap in _quadratic_roots(_dot(d, d), _dot(d, rel), _dot(rel, rel) - radius * radius):
      on_cap = cap_sign * (o[2] + t_cap * d[2]) >= half_len
      t = jnp.where(on_cap & (t_cap < t), t_cap, t)
  return t


def _hit_cylinder(o: Vec3, d: Vec3, size: Vec3) -> jax.Array:
  radius, half_len = size[0], size[1]
  t = _hit_round_side(o, d, radius, half_len)
  for cap_sign in (1.0, -1.0):  # flat caps at z = +-half_len
    t_cap = _safe_div(cap_sign * half_len - o[2], d[2])
    x, y = o[0] + t_cap * d[0], o[1] + t_cap * d[1]
    t = jnp.where((t_cap >= 0) & (x * x + y * y <= radius * radius) & (t_cap < t), t_cap, t)
  return t


def _hit_box(o: Vec3, d: Vec3, size: Vec3) -> jax.Array:
  t = jnp.inf
  for axis, (u, v) in enumerate(((1, 2), (0, 2), (0, 1))):
    for sign in (1.0, -1.0):  # face at local coordinate[axis] = sign * size[axis]
      t_face = sign * _safe_div(size[axis] - sign * o[axis], d[axis])
      valid = (jnp.abs(o[u] + t_face * d[u]) <= size[u]) & (t_face >= 0)
      valid &= jnp.abs(o[v] + t_face * d[v]) <= size[v]
      t = jnp.where(valid & (t_face < t), t_face, t)
  return t


def _surface_normal(p: Vec3, size: Vec3, geom_type: jax.Array) -> Vec3:
  """Outward normal (not unit) at local surface point p of a geom of `geom_type`
  (mjtGeom codes); all components [P]."""
  radius, half_len = size[0], size[1]
  zero, one = jnp.zeros_like(p[0]), jnp.ones_like(p[0])
  on_flat_cap = half_len - jnp.abs(p[2]) < radius - jnp.sqrt(p[0] * p[0] + p[1] * p[1])
  scaled = [jnp.abs(x) / s for x, s in zip(p, size)]  # box: the face hit has the largest
  face_x = (scaled[0] >= scaled[1]) & (scaled[0] >= scaled[2])
  face_y = ~face_x & (scaled[1] >= scaled[2])
  box_face = (face_x, face_y, ~face_x & ~face_y)
  by_type = {
      _GEOM.mjGEOM_PLANE: (zero, zero, one),
      _GEOM.mjGEOM_ELLIPSOID: tuple(x / (s * s) for x, s in zip(p, size)),
      _GEOM.mjGEOM_CAPSULE: (p[0], p[1], p[2] - jnp.clip(p[2], -half_len, half_len)),
      _GEOM.mjGEOM_CYLINDER: (jnp.where(on_flat_cap, 0.0, p[0]), jnp.where(on_flat_cap, 0.0, p[1]),
                              jnp.where(on_flat_cap, jnp.sign(p[2]), 0.0)),
      _GEOM.mjGEOM_BOX: tuple(jnp.where(f, jnp.sign(x), 0.0) for f, x in zip(box_face, p)),
  }
  normal = p  # sphere
  for code, type_normal in by_type.items():
    normal = tuple(jnp.where(geom_type == int(code), n, m) for n, m in zip(type_normal, normal))
  return normal


def _to_local(v: jax.Array, xmat: jax.Array, axis: int) -> jax.Array:
  """Component `axis` of xmat[g]^T v for world vectors v [..., 3] (broadcast against
  G) and geom rotations xmat [G, 3, 3]; returns [..., G]."""
  return v[..., 0] * xmat[:, 0, axis] + v[..., 1] * xmat[:, 1, axis] + v[..., 2] * xmat[:, 2, axis]


def _min_and_argmin(t: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Min [P] and first index of the min [P] over the last axis of t [P, G], in one
  reduction (jnp.min + jnp.argmin would evaluate t's producers twice)."""
  index = jax.lax.broadcasted_iota(jnp.int32, t.shape, t.ndim - 1)

  def keep_smaller(a, b):
    a_wins = (a[0] < b[0]) | ((a[0] == b[0]) & (a[1] < b[1]))
    return jnp.where(a_wins, a[0], b[0]), jnp.where(a_wins, a[1], b[1])

  init = (jnp.array(jnp.inf, t.dtype), jnp.array(t.shape[-1], jnp.int32))
  return jax.lax.reduce((t, index), init, keep_smaller, (t.ndim - 1,))


# Dense geom axis order by type; the same order as mjx.ray, so exact ties break alike.
_HIT_FUNCTIONS = {
    _GEOM.mjGEOM_PLANE: _hit_plane,
    _GEOM.mjGEOM_SPHERE: _hit_sphere,
    _GEOM.mjGEOM_CAPSULE: _hit_capsule,
    _GEOM.mjGEOM_ELLIPSOID: _hit_ellipsoid,
    _GEOM.mjGEOM_BOX: _hit_box,
    _GEOM.mjGEOM_CYLINDER: _hit_cylinder,
}


def geom_rgba(mj_model: mujoco.MjModel) -> np.ndarray:
  """Displayed colour per geom [ngeom, 4], by the visualiser's material rule."""
  rgba = np.array(mj_model.geom_rgba, np.float32)
  use_material = (mj_model.geom_matid >= 0) & np.all(rgba == np.float32(_DEFAULT_RGBA), axis=1)
  rgba[use_material] = mj_model.mat_rgba[mj_model.geom_matid[use_material]]
  return rgba


def drawn_geom_ids(mj_model: mujoco.MjModel, geom_ids: Sequence[int] | None = None,
                   hidden_groups: Sequence[int] = (3, 4, 5)) -> np.ndarray:
  """Ids [G] of the geoms to draw, in dense-axis order (by type, then id).

  geom_ids=None draws every geom with displayed alpha > 0 outside `hidden_groups`;
  an explicit `geom_ids` is drawn as given. Unsupported types raise ValueError."""
  if geom_ids is None:
    visible = (geom_rgba(mj_model)[:, 3] > 0) & ~np.isin(mj_model.geom_group, list(hidden_groups))
    ids = np.flatnonzero(visible)
  else:
    ids = np.unique(np.asarray(geom_ids, np.int64))
    if ids.size and (ids.min() < 0 or ids.max() >= mj_model.ngeom):
      raise ValueError(f"geom_ids={list(geom_ids)!r}: allowed range [0, {mj_model.ngeom})")
  types = [int(t) for t in _HIT_FUNCTIONS]
  for i in ids:
    if mj_model.geom_type[i] not in types:
      raise ValueError(f"geom {i} has type {_GEOM(mj_model.geom_type[i]).name}: supported types are "
                       f"{[t.name for t in _HIT_FUNCTIONS]}; hide it (group/alpha) or pass geom_ids")
  if ids.size == 0:
    raise ValueError("no geom to draw: every geom is hidden, transparent or excluded by geom_ids")
  rank = np.array([types.index(mj_model.geom_type[i]) for i in ids])
  return ids[np.argsort(rank, kind="stable")].astype(np.int32)


class Renderer(NamedTuple):
  """Pure functions of one mjx.Data (vmap for batches); see the module docstring."""
  render: Callable[[Any], jax.Array]  # -> [H, W, 3] uint8
  geom_id_image: Callable[[Any], jax.Array]  # -> [H, W] int32, -1 on a miss
  trace: Callable[[Any], tuple[jax.Array, jax.Array]]  # -> distance [H, W], id [H, W]
  geom_ids: tuple[int, ...]  # drawn geoms, in dense-axis order
  camera: Camera


def make_renderer(mj_model: mujoco.MjModel, camera: Camera, *,
                  light_dir: Sequence[float] = (-0.3, -0.5, 1.0), ambient: float = 0.3,
                  background_rgb: Sequence[float] = (0.0, 0.0, 0.0),
                  geom_ids: Sequence[int] | None = None,
                  hidden_groups: Sequence[int] = (3, 4, 5)) -> Renderer:
  """Builds the renderer for a fixed model and camera.

  light_dir: world direction from surfaces towards the (directional) light.
  ambient: in [0, 1]; lit colour = rgb * (ambient + (1 - ambient) * lambert).
  background_rgb: 3 floats in [0, 1] for pixels that hit no geom.
  geom_ids / hidden_groups: which geoms are drawn, see `drawn_geom_ids`.
  """
  light = np.asarray(light_dir, np.float64)
  if light.shape != (3,) or not np.all(np.isfinite(light)) or np.linalg.norm(light) < 1e-9:
    raise ValueError(f"light_dir={light_dir!r}: need 3 finite floats, not all zero")
  if not 0.0 <= ambient <= 1.0:
    raise ValueError(f"ambient={ambient!r}: allowed range [0, 1]")
  background = np.asarray(background_rgb, np.float32)
  if background.shape != (3,) or not np.all((background >= 0) & (background <= 1)):
    raise ValueError(f"background_rgb={background_rgb!r}: need 3 floats in [0, 1]")
  if not all(0 <= g < mujoco.mjNGROUP for g in hidden_groups):
    raise ValueError(f"hidden_groups={hidden_groups!r}: allowed range [0, {mujoco.mjNGROUP})")

  ids = drawn_geom_ids(mj_model, geom_ids, hidden_groups)  # [G]
  sizes = np.asarray(mj_model.geom_size[ids], np.float32)  # [G, 3]
  size_columns = tuple(sizes[None, :, k] for k in range(3))  # 3 x [1, G]
  rgb = geom_rgba(mj_model)[ids, :3]  # [G, 3]
  types = mj_model.geom_type[ids]
  type_slices, start = [], 0  # (hit function, start, stop) of each type along G
  for geom_type, hit_fn in _HIT_FUNCTIONS.items():
    count = int(np.sum(types == int(geom_type)))
    if count:
      type_slices.append((hit_fn, start, start + count))
      start += count
  origin, dirs = camera_rays(camera)
  dirs = dirs.reshape(-1, 3)  # [P, 3]
  light = _unit(light).astype(np.float32)
  # Static per-geom rows picked for the winning geom: size 0:3, rgb 3:6, type 6.
  static_table = np.concatenate([sizes, rgb, types[:, None].astype(np.float32)], axis=1).T  # [7, G]
  height, width = camera.height, camera.width

  def nearest(data):
    """Per pixel: hit [P] bool, t [P] (inf on a miss), winner [P] in [0, G), and the
    winner's columns [22, P]: static_table 0:7, local eye 7:10, local light 10:13,
    xmat (row-major) 13:22. The one gather per pixel (from a [22, G] table, after the
    reduction) is far cheaper than a one-hot select over [22, P, G]."""
    xpos = jnp.asarray(data.geom_xpos, jnp.float32)[ids]  # [G, 3]
    xmat = jnp.asarray(data.geom_xmat, jnp.float32)[ids]  # [G, 3, 3], world = xmat @ local
    rel = origin - xpos  # [G, 3]
    local_origin = tuple(_to_local(rel, xmat, j)[None] for j in range(3))  # 3 x [1, G]
    local_dirs = tuple(_to_local(dirs[:, None, :], xmat, j) for j in range(3))  # 3 x [P, G]
    t = jnp.concatenate(
        [hit_fn(*(tuple(x[:, lo:hi] for x in v) for v in (local_origin, local_dirs, size_columns)))
         for hit_fn, lo, hi in type_slices], axis=-1)  # [P, G]
    t_min, winner = _min_and_argmin(t)  # [P], [P]
    local_light = jnp.stack([_to_local(light, xmat, j) for j in range(3)])  # [3, G]
    table = jnp.concatenate([static_table, jnp.concatenate(local_origin), local_light,
                             xmat.reshape(-1, 9).T])  # [22, G]
    return jnp.isfinite(t_min), t_min, winner, jnp.take(table, winner, axis=1, mode="clip")

  def trace(data) -> tuple[jax.Array, jax.Array]:
    hit, t_min, winner, _ = nearest(data)
    geom_id = jnp.where(hit, jnp.take(ids, winner, mode="clip"), -1)
    distance = jnp.where(hit, t_min, -1.0)
    return distance.reshape(height, width), geom_id.astype(jnp.int32).reshape(height, width)

  def geom_id_image(data) -> jax.Array:
    return trace(data)[1]

  def render(data) -> jax.Array:
    hit, t_min, _, columns = nearest(data)
    size, rgb_hit, geom_type = columns[0:3], columns[3:6], jnp.round(columns[6]).astype(jnp.int32)
    eye, light_local, xmat = columns[7:10], columns[10:13], columns[13:22]  # [3|9, P]
    d = tuple(sum(dirs[:, k] * xmat[3 * k + j] for k in range(3)) for j in range(3))  # local dir
    t_hit = jnp.where(hit, t_min, 0.0)
    normal = _surface_normal(tuple(eye[j] + t_hit * d[j] for j in range(3)), tuple(size), geom_type)
    facing = jnp.where(_dot(normal, d) > 0, -1.0, 1.0)  # two-sided: face the eye
    cosine = facing * _dot(normal, tuple(light_local)) * jax.lax.rsqrt(
        jnp.maximum(_dot(normal, normal), 1e-30))
    colour = rgb_hit.T * (ambient + (1.0 - ambient) * jnp.maximum(cosine, 0.0))[:, None]  # [P, 3]
    colour = jnp.where(hit[:, None], colour, background)
    pixels = jnp.round(jnp.clip(colour, 0.0, 1.0) * 255.0).astype(jnp.uint8)
    return pixels.reshape(height, width, 3)

  return Renderer(render, geom_id_image, trace, tuple(int(i) for i in ids), camera)
