"""Scripted experts as phase machines over waypoints: pure JAX, vmapped with the env.

A skill's expert computes, every step, the list of its waypoints from the (privileged,
noise-free) state — e.g. "above the blue button", "on the blue button", "above it again" — and
`follow` moves through them: it steers the controller target straight at the current waypoint
(at most one full action per step), and advances when the TCP has been within `tol` of it for
`hold` steps, or after `timeout` steps in the phase.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from tasks.core import State
from tasks.embodiment import Embodiment, tcp_from_qpos

OPEN, CLOSE = -1.0, 1.0


class Waypoint(NamedTuple):
    pos: jax.Array  # [3] TCP goal
    yaw: jax.Array | float = 0.0  # gripper yaw goal (rad)
    grip: float | jax.Array = OPEN  # held during the phase
    tol: float = 0.012  # m
    hold: int = 1  # steps within tol before advancing (time for the fingers to close, ...)
    timeout: int = 60  # steps before advancing anyway
    yaw_tol: float = 0.08  # rad


def init_carry() -> dict[str, jax.Array]:
    return {"phase": jnp.zeros((), jnp.int32), "t": jnp.zeros((), jnp.int32),
            "held": jnp.zeros((), jnp.int32)}


def reference(e: Embodiment, state: State) -> jax.Array:
    """The pose `[4]` (TCP xyz, yaw) that an action is a delta from: the measured one."""
    return jnp.concatenate([tcp_from_qpos(e, state.data.qpos), state.data.qpos[3:4]])


def follow(
    e: Embodiment, state: State, carry: dict[str, jax.Array], waypoints: list[Waypoint]
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Action `[5]` towards the current waypoint, and the advanced phase carry."""
    n = len(waypoints)
    phase = jnp.minimum(carry["phase"], n - 1)

    def pick(field):
        vals = [jnp.asarray(getattr(w, field), jnp.float32) for w in waypoints]
        return jnp.stack(vals)[phase]

    pos, yaw, grip = pick("pos"), pick("yaw"), pick("grip")
    tol, yaw_tol = pick("tol"), pick("yaw_tol")
    hold = jnp.asarray([w.hold for w in waypoints])[phase]
    timeout = jnp.asarray([w.timeout for w in waypoints])[phase]

    target = reference(e, state)
    dpos = jnp.clip((pos - target[:3]) / e.max_dpos, -1.0, 1.0)
    dyaw = jnp.clip((yaw - target[3]) / e.max_dyaw, -1.0, 1.0)
    action = jnp.concatenate([dpos, dyaw[None], jnp.asarray(grip, jnp.float32)[None]])

    tcp = tcp_from_qpos(e, state.data.qpos)
    near = (jnp.linalg.norm(tcp - pos) < tol) & (jnp.abs(state.data.qpos[3] - yaw) < yaw_tol)
    held = jnp.where(near, carry["held"] + 1, 0)
    advance = (held >= hold) | (carry["t"] + 1 >= timeout)
    new_phase = jnp.where(advance, jnp.minimum(carry["phase"] + 1, n), carry["phase"])
    return action, {
        "phase": new_phase,
        "t": jnp.where(advance, 0, carry["t"] + 1),
        "held": jnp.where(advance, 0, held),
    }


def select(variation: jax.Array, options: jax.Array) -> jax.Array:
    """`options[variation]` for a traced variation index (`options: [V, ...]`)."""
    return jnp.asarray(options)[variation]


def yaw_across(angle: jax.Array, current: jax.Array, limit: float) -> jax.Array:
    """Gripper yaw putting the gripper x axis along direction `angle` (so the pad line, or a
    held tool's head, lies across it): of the two equivalent yaws (π apart) the one nearer to
    `current`, folded back into ±`limit`."""
    d = jnp.mod(angle - current + jnp.pi / 2, jnp.pi) - jnp.pi / 2
    yaw = current + d
    return jnp.where(yaw > limit, yaw - jnp.pi, jnp.where(yaw < -limit, yaw + jnp.pi, yaw))
