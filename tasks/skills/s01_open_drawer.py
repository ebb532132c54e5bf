"""S1 open drawer (Franka): open the instructed drawer (top / middle / bottom) of a cabinet.

Scene: a cabinet (static, visual only) with three drawers on slide joints (0–20 cm, damped),
each with a vertical bar handle (capsule). Only the finger pads collide, and only with the
handles (6 capsule–capsule pairs); no free bodies. The cabinet's position and yaw are random
per episode, so the gripper must turn to the cabinet's yaw − 90° to straddle a handle with its
fingers. The expert: stand off in front of the handle, move in with open fingers, close them
on the bar (friction grasp), pull along the drawer's axis.
Success: the instructed drawer is open ≥ 10 cm (opening another drawer does not count).

Object slots (random order): one `drawer` per drawer (position of its handle, the cabinet's
yaw, opening in [0, 1]) and the `cabinet` (front centre). Which drawer is which is read from
the handle heights.

Per-episode poses of static bodies: MJX (3.17) places children of a `mocap` body at the
model's `body_pos` and ignores the mocap pose (`smooth.kinematics` writes `mocap_pos` after the
tree scan), so a mocap cabinet would leave its drawers behind. Instead the cabinet is an
ordinary static body whose `body_pos` / `body_quat` the env writes into the MJX model for each
episode (`PosedBodies`: the pose lives in `state.info`, the model is replaced inside the
vmapped `_reset` / `_step`). Jointed children (drawers, buttons, taps) then follow it exactly.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp
from mujoco import mjx

from tasks import expert as ex
from tasks.core import ObjectState, SkillEnv, Variation, quat_of_yaw
from tasks.embodiment import FRANKA
from tasks.obs import KIND_INDEX, rgb, rgba_str
from tasks.scene import pad_pairs, scene_xml


class PosedBodies:
    """Mixin: static bodies whose world pose is chosen per episode.

    A subclass lists the bodies in `posed_bodies` (children of the world, without joints) and
    puts `body_pos [n, 3]` and `body_quat [n, 4]` into the info returned by `init_objects`.
    `_reset` / `_step` write them into the MJX model before any physics, so kinematics,
    collisions and the jointed children of these bodies use the episode's pose.
    """

    posed_bodies: ClassVar[tuple[str, ...]] = ()

    def posed_model(self, model: mjx.Model, info: dict) -> mjx.Model:
        ids = jnp.asarray([self.id("body", b) for b in self.posed_bodies])
        return model.replace(
            body_pos=model.body_pos.at[ids].set(info["body_pos"]),
            body_quat=model.body_quat.at[ids].set(info["body_quat"]),
        )

    def _reset(self, model, key, variation=None):
        state = super()._reset(model, key, variation)
        # The base reset ran `forward` with the model's default pose; redo it with the episode's.
        data = mjx.forward(self.posed_model(model, state.info), state.data)
        info = self.update_info(data, dict(state.info))
        info["rng"], k_obs = jax.random.split(info["rng"])
        return state.replace(data=data, obs=self._observe(data, info, k_obs), info=info)

    def _step(self, model, state, action):
        return super()._step(self.posed_model(model, state.info), state, action)


def follow_straight(e, state, carry, waypoints):
    """`tasks.expert.follow`, but the translation keeps its direction when clipped.

    `follow` clips each axis to [-1, 1] on its own, so a long move with a small sideways part
    first takes the sideways part at full speed; that shoves a gripped handle sideways. Here
    the step is scaled as a whole (largest axis at most one full action).
    """
    action, new = ex.follow(e, state, carry, waypoints)
    phase = jnp.minimum(carry["phase"], len(waypoints) - 1)
    pos = jnp.stack([jnp.asarray(w.pos, jnp.float32) for w in waypoints])[phase]
    diff = (pos - ex.reference(e, state)[:3]) / e.max_dpos
    dpos = diff / jnp.maximum(1.0, jnp.max(jnp.abs(diff)))
    return action.at[:3].set(dpos), new


def rot2(yaw: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate `[..., 3]` vectors about world z by `yaw`."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    x, y = v[..., 0], v[..., 1]
    return jnp.stack([c * x - s * y, s * x + c * y, v[..., 2]], axis=-1)


class DrawerCabinet(PosedBodies, SkillEnv):
    """A cabinet of drawers on slide joints; variations name (drawer, goal state).

    Subclasses set the drawer names and handle heights, `goals` (per variation: drawer index,
    1 = open / 0 = close), the cabinet placement ranges and `other_open_prob` (chance that a
    drawer not named by the instruction starts open).
    """

    drawer_names: ClassVar[tuple[str, ...]]
    handle_z: ClassVar[tuple[float, ...]]
    goals: ClassVar[tuple[tuple[int, int], ...]]
    cab_x: ClassVar[tuple[float, float]] = (-0.08, 0.08)
    cab_y: ClassVar[tuple[float, float]] = (0.27, 0.31)
    cab_yaw: ClassVar[float] = 0.25
    standoff: ClassVar[float] = 0.045  # drawer front to handle axis
    travel: ClassVar[float] = 0.2
    open_thr: ClassVar[float] = 0.10
    closed_thr: ClassVar[float] = 0.015
    start_open: ClassVar[tuple[float, float]] = (0.13, 0.18)
    other_open_prob: ClassVar[float] = 0.0
    drawer_half: ClassVar[tuple[float, float, float]] = (0.14, 0.01, 0.042)
    handle_radius: ClassVar[float] = 0.01
    handle_half: ClassVar[float] = 0.025
    pull_to: ClassVar[float] = 0.17  # expert's target opening
    push_past: ClassVar[float] = 0.03  # expert's target beyond closed
    grip_offset: ClassVar[float] = 0.008  # expert grips this far past the bar's axis
    push_gap: ClassVar[float] = 0.02  # closing: closed pads this far in front of the bar
    posed_bodies = ("cabinet",)

    @property
    def num_drawers(self) -> int:
        return len(self.drawer_names)

    def build_xml(self) -> str:
        n = self.num_drawers
        top = max(self.handle_z) + self.drawer_half[2] + 0.03
        dx, dy, dz = self.drawer_half
        depth = 0.14
        r, h, so = self.handle_radius, self.handle_half, self.standoff
        vis = 'contype="0" conaffinity="0" mass="0"'
        drawers = []
        for i, z in enumerate(self.handle_z):
            drawers.append(f"""
      <body name="drawer_{i}" pos="0 0 {z}">
        <joint name="drawer_{i}" type="slide" axis="0 -1 0" range="0 {self.travel}"
               damping="6" armature="0.05"/>
        <geom name="front_{i}" type="box" size="{dx} {dy} {dz}" pos="0 {-dy} 0"
              rgba="{rgba_str('wood')}" {vis}/>
        <geom name="tray_{i}" type="box" size="{dx - 0.01} {depth} {dz - 0.01}"
              pos="0 {depth} 0" rgba=".55 .4 .25 1" {vis}/>
        <geom name="post_{i}a" type="capsule" fromto="0 {-so} {h} 0 -0.005 {h}" size="0.005"
              rgba="{rgba_str('silver')}" {vis}/>
        <geom name="post_{i}b" type="capsule" fromto="0 {-so} {-h} 0 -0.005 {-h}" size="0.005"
              rgba="{rgba_str('silver')}" {vis}/>
        <geom name="handle_{i}" type="capsule" size="{r} {h}" pos="0 {-so} 0" mass="0.4"
              rgba="{rgba_str('silver')}"/>
      </body>""")
        bodies = f"""
    <body name="cabinet" pos="0 0.3 0">
      <geom name="carcass" type="box" size="{dx + 0.02} {depth + 0.01} {top / 2}"
            pos="0 {depth + 0.012} {top / 2}" rgba=".6 .45 .3 1" {vis}/>{''.join(drawers)}
    </body>"""
        pairs = pad_pairs(self.embodiment, [f"handle_{i}" for i in range(n)])
        return scene_xml(self.embodiment, bodies, pairs, name=self.name)

    # ----- episode set-up -----------------------------------------------------------------
    def init_objects(self, key, variation, qpos):
        k_x, k_y, k_yaw, k_open, k_q, k_perm = jax.random.split(key, 6)
        n = self.num_drawers
        x = jax.random.uniform(k_x, (), minval=self.cab_x[0], maxval=self.cab_x[1])
        y = jax.random.uniform(k_y, (), minval=self.cab_y[0], maxval=self.cab_y[1])
        yaw = jax.random.uniform(k_yaw, (), minval=-self.cab_yaw, maxval=self.cab_yaw)
        goals = jnp.asarray(self.goals)
        named, goal_open = goals[variation, 0], goals[variation, 1]
        amount = jax.random.uniform(k_q, (n,), minval=self.start_open[0],
                                    maxval=self.start_open[1])
        others_open = jax.random.bernoulli(k_open, self.other_open_prob, (n,))
        is_named = jnp.arange(n) == named
        start_open = jnp.where(is_named, goal_open == 0, others_open)
        q0 = jnp.where(start_open, amount, 0.0)
        for i in range(n):
            qpos = qpos.at[self.qpos_adr(f"drawer_{i}")].set(q0[i])
        info = {
            "body_pos": jnp.stack([x, y, 0.0])[None],
            "body_quat": quat_of_yaw(yaw)[None],
            "cab_yaw": yaw,
            "q0": q0,
            "slot_perm": jax.random.permutation(k_perm, n + 1),
        }
        return qpos, info

    # ----- state --------------------------------------------------------------------------
    def openings(self, data) -> jax.Array:
        return jnp.stack([self.joint_q(data, f"drawer_{i}") for i in range(self.num_drawers)])

    def handles(self, data) -> jax.Array:
        return jnp.stack([self.geom_pos(data, f"handle_{i}") for i in range(self.num_drawers)])

    def closed_handle(self, info, i) -> jax.Array:
        """World position of drawer `i`'s handle when the drawer is closed."""
        local = jnp.array([0.0, -self.standoff, self.handle_z[i]])
        return info["body_pos"][0] + rot2(info["cab_yaw"], local)

    def pull_dir(self, info) -> jax.Array:
        return rot2(info["cab_yaw"], jnp.array([0.0, -1.0, 0.0]))

    def object_state(self, data, info):
        n = self.num_drawers
        top = max(self.handle_z) + self.drawer_half[2] + 0.03
        cab = info["body_pos"][0] + rot2(info["cab_yaw"], jnp.array([0.0, 0.0, top / 2]))
        pos = jnp.concatenate([self.handles(data), cab[None]], axis=0)
        perm = info["slot_perm"]
        kind = jnp.array([KIND_INDEX["drawer"]] * n + [KIND_INDEX["cabinet"]])
        color = jnp.array([rgb("silver")] * n + [rgb("wood")])
        dx, dy, dz = self.drawer_half
        size = jnp.array([[dx, dy, dz]] * n + [[dx + 0.02, 0.15, top / 2]])
        joint = jnp.concatenate([self.openings(data) / self.travel, jnp.zeros((1,))])
        return ObjectState(
            kind=kind[perm], color=color[perm], pos=pos[perm],
            yaw=jnp.full((n + 1,), info["cab_yaw"]), size=size[perm],
            joint=jnp.clip(joint, 0.0, 1.0)[perm], latch=jnp.zeros((n + 1,)),
        )

    def success(self, data, info):
        goals = jnp.asarray(self.goals)
        v = info["variation"]
        named, goal_open = goals[v, 0], goals[v, 1]
        q = self.openings(data)[named]
        q0 = info["q0"][named]
        opened = (q >= self.open_thr) & (q0 < self.closed_thr)
        closed = (q <= self.closed_thr) & (q0 >= self.open_thr)
        return jnp.where(goal_open == 1, opened, closed)

    # ----- expert -------------------------------------------------------------------------
    def expert(self, state, carry, variation):
        info = state.info
        goals = jnp.asarray(self.goals)
        named, goal_open = goals[variation, 0], goals[variation, 1]
        handle = self.handles(state.data)[named]
        closed = jnp.stack([self.closed_handle(info, i) for i in range(self.num_drawers)])[named]
        pull = self.pull_dir(info)
        yaw = info["cab_yaw"] - jnp.pi / 2
        sign = jnp.where(goal_open == 1, 1.0, -1.0)
        goal = closed + jnp.where(goal_open == 1, self.pull_to, -self.push_past) * pull
        # Grip slightly on the far side of the bar from the motion: the closed pads then hook
        # the bar (their contact normals point along the motion) besides squeezing it.
        grasp = handle - sign * self.grip_offset * pull
        # Closing: the fingers close first and push the bar from the robot's side like a
        # paddle. Gripping the bar and shoving it home pulled it out of the UR5's pads once
        # actions became deltas from the measured pose (S18 closing: 0 of 16 episodes).
        closing = goal_open == 0
        grasp = jnp.where(closing, handle + self.push_gap * pull, grasp)
        first = jnp.where(closing, ex.CLOSE, ex.OPEN)
        wps = [
            ex.Waypoint(handle + 0.09 * pull, yaw=yaw, grip=first, tol=0.02, timeout=40),
            ex.Waypoint(grasp, yaw=yaw, grip=first, tol=0.008, timeout=25),
            ex.Waypoint(grasp, yaw=yaw, grip=ex.CLOSE, tol=0.03, hold=4),
            ex.Waypoint(goal, yaw=yaw, grip=ex.CLOSE, tol=0.01, timeout=200),
        ]
        return follow_straight(self.embodiment, state, carry, wps)


DRAWERS = ("top", "middle", "bottom")


def _phrasings(p: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    train = (
        f"open the {p} drawer", f"pull open the {p} drawer",
        f"slide out the {p} drawer of the cabinet", f"pull the {p} drawer out",
        f"open the cabinet's {p} drawer",
    )
    test = (f"draw the {p} drawer out of the cabinet", f"get the {p} drawer of the cabinet open")
    return train, test


class OpenDrawer(DrawerCabinet):
    skill_id = "S1"
    name = "open-drawer"
    embodiment = FRANKA
    role = "train"
    variations = tuple(Variation(p, *_phrasings(p)) for p in DRAWERS)
    num_objects = 4
    max_episode_steps = 150
    description = "open the instructed drawer (top, middle or bottom) of a cabinet"
    drawer_names = DRAWERS
    handle_z = (0.27, 0.17, 0.07)
    goals = ((0, 1), (1, 1), (2, 1))
