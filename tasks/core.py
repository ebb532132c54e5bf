"""The environment API: unbatched pure `reset(key)` / `step(state, action)` over a `State` pytree.

Written in the convention of brax / mujoco_playground: a skill is a `SkillEnv` subclass that
builds its MJCF and says how to place objects, what its object slots are, when it succeeds and
how its scripted expert acts; batching is `jax.vmap` of `reset` / `step` (see
`tasks.rollout`). Every function here is jittable and traced once per skill.

A subclass provides:
- class attributes `skill_id`, `name`, `embodiment`, `role`, `variations`, `num_objects`;
- `build_xml()` — the scene (`tasks.scene.scene_xml`);
- `init_objects(key, variation, qpos) -> (qpos, info)` — randomised object placement;
- `object_state(data, info) -> ObjectState` — the object slots of the observation;
- `success(data, info) -> bool[]` — the instruction's own goal;
- optionally `update_info(data, info) -> info` (latches such as a pressed button);
- `expert(state, carry, variation) -> (action, carry)` and `expert_init(state, variation)`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
from flax import struct
from mujoco import mjx

from tasks import embodiment as emb
from tasks import mjx_patch
from tasks import obs as obs_lib


@struct.dataclass
class State:
    """One environment's state. `obs` is the dict of `tasks.obs`; `metrics["success"]` latches."""

    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


@dataclass(frozen=True)
class Variation:
    """One meaning of a skill's instruction (the paper's instruction examples are variations).

    `train` phrasings are used for demonstrations, skill subspaces and routing; `test`
    phrasings are held out and used only in evaluation. The paper's own string, when there is
    one, is the first training phrasing.
    """

    key: str
    train: tuple[str, ...]
    test: tuple[str, ...]
    paper: bool = True

    @property
    def phrasings(self) -> tuple[str, ...]:
        return self.train + self.test


class ObjectState(NamedTuple):
    """Per-object quantities `[K, ...]` from which `tasks.obs.object_features` builds the slots."""

    kind: jax.Array  # [K] int
    color: jax.Array  # [K, 3]
    pos: jax.Array  # [K, 3]
    yaw: jax.Array  # [K]
    size: jax.Array  # [K, 3]
    joint: jax.Array  # [K] in [0, 1]
    latch: jax.Array  # [K] in {0, 1}


def tree_where(cond: jax.Array, a: Any, b: Any) -> Any:
    """Elementwise `cond ? a : b` over two pytrees of the same structure (scalar cond)."""
    return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)


def yaw_of_quat(q: jax.Array) -> jax.Array:
    """Yaw (rotation about world z) of a unit quaternion `[..., 4]` (w, x, y, z)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_of_yaw(yaw: jax.Array) -> jax.Array:
    """Unit quaternion `[..., 4]` of a rotation `yaw` about world z."""
    h = 0.5 * yaw
    zero = jnp.zeros_like(h)
    return jnp.stack([jnp.cos(h), zero, zero, jnp.sin(h)], axis=-1)


def up_z(q: jax.Array) -> jax.Array:
    """z component of the body's z axis (1 upright, 0 lying on its side) from a quaternion."""
    x, y = q[..., 1], q[..., 2]
    return 1 - 2 * (x * x + y * y)


def pending_grip(e: emb.Embodiment, info: dict[str, Any]) -> jax.Array:
    """The newest gripper command `[]` in {-1, 1}: queued (latency) or executed."""
    if e.latency > 0:
        return jnp.where(info["queue"][-1, 4] > 0, 1.0, -1.0)
    return info["grip"]


class SkillEnv:
    """Base class of the 18 skills (and the pretraining primitives)."""

    skill_id: ClassVar[str]
    name: ClassVar[str]
    embodiment: ClassVar[emb.Embodiment]
    role: ClassVar[str] = "train"  # "train": in the stream S1…S16; "test": never trained
    variations: ClassVar[tuple[Variation, ...]]
    num_objects: ClassVar[int]
    max_episode_steps: ClassVar[int] = 150
    description: ClassVar[str] = ""

    def __init__(self) -> None:
        mjx_patch.install()
        self.mj_model = mujoco.MjModel.from_xml_string(self.build_xml())
        self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
        self._ids: dict[tuple[str, str], int] = {}

    # ----- to be provided by skills -------------------------------------------------------
    def build_xml(self) -> str:
        raise NotImplementedError

    def init_objects(
        self, key: jax.Array, variation: jax.Array, qpos: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        raise NotImplementedError

    def object_state(self, data: mjx.Data, info: dict[str, Any]) -> ObjectState:
        raise NotImplementedError

    def success(self, data: mjx.Data, info: dict[str, Any]) -> jax.Array:
        raise NotImplementedError

    def update_info(self, data: mjx.Data, info: dict[str, Any]) -> dict[str, Any]:
        return info

    def expert_init(self, state: State, variation: jax.Array) -> Any:
        return {"phase": jnp.zeros((), jnp.int32), "t": jnp.zeros((), jnp.int32),
                "held": jnp.zeros((), jnp.int32)}

    def expert(self, state: State, carry: Any, variation: jax.Array) -> tuple[jax.Array, Any]:
        raise NotImplementedError

    # ----- model lookups ------------------------------------------------------------------
    def id(self, kind: str, name: str) -> int:
        """MuJoCo id of a named element (`kind` in body, geom, joint, site, actuator)."""
        k = (kind, name)
        if k not in self._ids:
            obj = getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}")
            i = mujoco.mj_name2id(self.mj_model, obj, name)
            if i < 0:
                raise KeyError(f"{self.skill_id}: no {kind} named {name!r}")
            self._ids[k] = i
        return self._ids[k]

    def qpos_adr(self, joint: str) -> int:
        return int(self.mj_model.jnt_qposadr[self.id("joint", joint)])

    def qvel_adr(self, joint: str) -> int:
        return int(self.mj_model.jnt_dofadr[self.id("joint", joint)])

    @property
    def num_variations(self) -> int:
        return len(self.variations)

    # ----- the API ------------------------------------------------------------------------
    @property
    def observation_spec(self) -> dict[str, tuple[int, ...]]:
        return obs_lib.spec()

    @property
    def action_size(self) -> int:
        return emb.ACTION_DIM

    def reset(self, key: jax.Array, variation: jax.Array | int | None = None) -> State:
        """A fresh episode: random gripper start, object poses and (unless given) variation."""
        return self._reset(self.mjx_model, key, variation)

    def step(self, state: State, action: jax.Array) -> State:
        """One control step: latency queue, target update, `n_substeps` physics steps."""
        return self._step(self.mjx_model, state, action)

    def _reset(self, model: mjx.Model, key: jax.Array, variation=None) -> State:
        e = self.embodiment
        k_var, k_hand, k_obj, k_rng = jax.random.split(key, 4)
        if variation is None:
            variation = jax.random.randint(k_var, (), 0, self.num_variations)
        variation = jnp.asarray(variation, jnp.int32)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        jitter = jax.random.uniform(k_hand, (3,), minval=-e.home_jitter, maxval=e.home_jitter)
        qpos = qpos.at[:3].set(jitter)
        qpos, skill_info = self.init_objects(k_obj, variation, qpos)
        tcp = emb.tcp_from_qpos(e, qpos)
        target = emb.initial_target(e, tcp)
        grip = -jnp.ones(())
        data = mjx.make_data(model)
        data = data.replace(qpos=qpos, ctrl=emb.ctrl_from_target(e, target, grip))
        # Kinematic (mocap) bodies are placed through `info`: `mocap_pos [nmocap, 3]`.
        if "mocap_pos" in skill_info:
            data = data.replace(mocap_pos=skill_info["mocap_pos"])
        if "mocap_quat" in skill_info:
            data = data.replace(mocap_quat=skill_info["mocap_quat"])
        data = mjx.forward(model, data)
        info = {
            "variation": variation,
            "step": jnp.zeros((), jnp.int32),
            "target": target,
            "grip": grip,
            "grip_age": jnp.zeros((), jnp.int32),
            "queue": jnp.zeros((max(e.latency, 1), emb.ACTION_DIM)),
            "rng": k_rng,
            **skill_info,
        }
        info = self.update_info(data, info)
        info["rng"], k_obs = jax.random.split(info["rng"])
        metrics = {"success": jnp.zeros((), bool), "nan": jnp.zeros((), bool)}
        return State(
            data=data,
            obs=self._observe(data, info, k_obs),
            reward=jnp.zeros(()),
            done=jnp.zeros((), bool),
            metrics=metrics,
            info=info,
        )

    def _step(self, model: mjx.Model, state: State, action: jax.Array) -> State:
        e = self.embodiment
        info = dict(state.info)
        action = jnp.clip(action.astype(jnp.float32), -1.0, 1.0)
        if e.latency > 0:
            executed = info["queue"][0]
            info["queue"] = jnp.concatenate([info["queue"][1:], action[None]], axis=0)
        else:
            executed = action
        tcp = emb.tcp_from_qpos(e, state.data.qpos)
        info["target"] = emb.setpoint_from_action(e, executed, tcp, state.data.qpos[3])
        grip = jnp.where(executed[4] > 0, 1.0, -1.0)
        info["grip_age"] = jnp.where(grip == info["grip"], info["grip_age"] + 1, 0)
        info["grip"] = grip
        ctrl = emb.ctrl_from_target(e, info["target"], info["grip"])
        data = state.data.replace(ctrl=ctrl)
        data = jax.lax.fori_loop(0, e.n_substeps, lambda _, d: mjx.step(model, d), data)
        bad = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
        # A diverged simulation ends the episode as a failure; its last finite state is kept so
        # that no NaN reaches observations, datasets or policies.
        data = tree_where(bad, state.data, data)
        info["step"] = state.info["step"] + 1
        info = self.update_info(data, info)
        info["rng"], k_obs = jax.random.split(info["rng"])
        succ = self.success(data, info) & ~bad
        success = state.metrics["success"] | succ
        nan = state.metrics["nan"] | bad
        done = success | nan | (info["step"] >= self.max_episode_steps)
        return State(
            data=data,
            obs=self._observe(data, info, k_obs),
            reward=succ.astype(jnp.float32),
            done=done,
            metrics={"success": success, "nan": nan},
            info=info,
        )

    def _observe(self, data: mjx.Data, info: dict[str, Any], key: jax.Array) -> dict:
        e = self.embodiment
        k_tcp, k_obj = jax.random.split(key)
        tcp = emb.tcp_from_qpos(e, data.qpos)
        tcp_obs = tcp + e.obs_noise * jax.random.normal(k_tcp, (3,))
        yaw = data.qpos[3]
        proprio = jnp.concatenate([
            tcp_obs,
            jnp.stack([jnp.sin(yaw), jnp.cos(yaw)]),
            emb.finger_opening(e, data.qpos)[None],
            info["grip"][None],
            jax.nn.one_hot(e.index, 2),
            # How long the gripper has held its command (a robot's own clock: experts wait
            # for a grasp to settle before lifting), and the command still in the queue.
            jnp.minimum(info["grip_age"], obs_lib.GRIP_AGE_MAX)[None] / obs_lib.GRIP_AGE_MAX,
            pending_grip(e, info)[None],
        ]).astype(jnp.float32)
        o = self.object_state(data, info)
        pos = o.pos + e.obs_noise * jax.random.normal(k_obj, o.pos.shape)
        feats = obs_lib.object_features(
            o.kind, o.color, pos, tcp_obs, o.yaw, o.size, o.joint, o.latch
        )
        objects, mask = obs_lib.pad_objects(feats)
        return {"proprio": proprio, "objects": objects, "mask": mask}

    # ----- helpers for skills -------------------------------------------------------------
    def tcp(self, data: mjx.Data) -> jax.Array:
        return emb.tcp_from_qpos(self.embodiment, data.qpos)

    def body_pos(self, data: mjx.Data, body: str) -> jax.Array:
        return data.xpos[self.id("body", body)]

    def body_quat(self, data: mjx.Data, body: str) -> jax.Array:
        return data.xquat[self.id("body", body)]

    def geom_pos(self, data: mjx.Data, geom: str) -> jax.Array:
        return data.geom_xpos[self.id("geom", geom)]

    def joint_q(self, data: mjx.Data, joint: str) -> jax.Array:
        return data.qpos[self.qpos_adr(joint)]

    def set_free(self, qpos: jax.Array, joint: str, pos: jax.Array, yaw=None) -> jax.Array:
        """Place a free joint's body at `pos` with yaw `yaw` (upright)."""
        a = self.qpos_adr(joint)
        qpos = qpos.at[a : a + 3].set(pos)
        quat = quat_of_yaw(jnp.zeros(()) if yaw is None else yaw)
        return qpos.at[a + 3 : a + 7].set(quat)

    def instructions(self, split: str = "train") -> list[tuple[int, str]]:
        """All `(variation, phrasing)` pairs of a split (`train` | `test` | `all`)."""
        if split not in ("train", "test", "all"):
            raise ValueError(f"split must be 'train', 'test' or 'all', not {split!r}")
        out = []
        for v, var in enumerate(self.variations):
            phr = var.phrasings if split == "all" else getattr(var, split)
            out.extend((v, p) for p in phr)
        return out

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.skill_id} {self.name} ({self.embodiment.name})>"


@functools.cache
def _cached(cls: type[SkillEnv]) -> SkillEnv:
    return cls()
