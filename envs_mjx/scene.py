"""Shared pieces of the MJX task scenes: colours, and pure geometry helpers for the
scripted controllers. Scenes use only planes, spheres, capsules and boxes (the MJX JAX
backend has no cylinder-box or box-ellipsoid collisions).

Geom groups: 0-2 are drawn by envs_mjx.render (its default hides groups 3-5); collision-only
helpers go to group 3.
"""

import jax
import jax.numpy as jnp

# Strongly contrasting colours (RGBA strings for MJCF), background is black.
TABLE_RGBA = "0.55 0.55 0.55 1"
HAND_RGBA = "0.1 0.35 1.0 1"
OBJECT_RGBA = "1.0 0.2 0.05 1"
DOOR_RGBA = "0.95 0.8 0.1 1"
HANDLE_RGBA = "1.0 1.0 1.0 1"
MARKER_RGBA = "0.05 0.1 0.35 1"
ARM_RGBA = "0.7 0.15 0.15 1"  # a Sawyer-red forearm (Door's draw_arm)


def option_xml(timestep: float, gravity: bool, impratio: float = 1.0) -> str:
    """MJCF <compiler> (angles in radians) and <option> blocks: implicitfast integrator
    (implicit damping, stable stiff servos), the Newton solver (its iteration limits come from
    EnvConfig.solver_iterations and line_search_iterations, set on the model).
    impratio > 1 stiffens friction relative to normal contact (less creep of gripped objects)."""
    flag = "" if gravity else '<flag gravity="disable"/>'
    return ('<compiler angle="radian"/>'
            f'<option timestep="{timestep}" integrator="implicitfast" solver="Newton" '
            f'impratio="{impratio}">{flag}</option>')


def proportional_action(position: jax.Array, target: jax.Array, action_scale: float) -> jax.Array:
    """Action [k] in [-1, 1] that moves position [k] towards target [k] (full speed when
    farther than one step)."""
    return jnp.clip((target - position) / action_scale, -1.0, 1.0)


def detour_around(start: jax.Array, target: jax.Array, obstacle: jax.Array, clearance: float) -> jax.Array:
    """Waypoint [2] for going from start [2] to target [2] around a disc obstacle [2] of
    radius `clearance`: target itself when the straight segment keeps clear; else a point
    30 degrees further around the obstacle (towards the target's side) at radius
    max(1.3 * clearance, current radius), so each move has an outward radial component and
    never pushes the obstacle."""
    segment = target - start
    length_sq = jnp.maximum(jnp.dot(segment, segment), 1e-12)
    along = jnp.clip(jnp.dot(obstacle - start, segment) / length_sq, 0.0, 1.0)
    gap = jnp.linalg.norm(start + along * segment - obstacle)
    blocked = (gap < clearance) & (along > 0.0) & (along < 1.0)
    relative = start - obstacle
    radius = jnp.maximum(jnp.linalg.norm(relative), 1e-6)
    unit = relative / radius
    to_target = target - obstacle
    side = jnp.where(unit[0] * to_target[1] - unit[1] * to_target[0] >= 0.0, 1.0, -1.0)
    cos, sin = jnp.cos(jnp.pi / 6), side * jnp.sin(jnp.pi / 6)
    rotated = jnp.array([cos * unit[0] - sin * unit[1], sin * unit[0] + cos * unit[1]])
    waypoint = obstacle + jnp.maximum(1.3 * clearance, radius) * rotated
    return jnp.where(blocked, waypoint, target)
