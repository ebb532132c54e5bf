"""The two embodiments: a Franka-like and a UR5-like parallel gripper with end-effector control.

Both are floating grippers on slide joints (x, y, z) and a yaw hinge — deep hinge chains compile
to exponentially slow MJX code here (`../shared/MJX_NOTES.md`) — driven by position actuators
towards targets that the action moves. The UR5-like one is deliberately different, as the
paper's real-world domain is from its simulator: other geometry (wider, thicker pads, longer
fingers), workspace and table height of objects, softer gains, a slower control rate, one step
of actuation latency, and Gaussian noise on observed positions.

Action (both): `[dx, dy, dz, dyaw, grip]` in [-1, 1]: the controller setpoint of the next
control step is the *current* TCP pose plus the action scaled by `max_dpos` / `max_dyaw`
(clipped to the workspace); `grip > 0` closes the gripper, otherwise it opens. Deltas are taken
from the measured pose, not accumulated on the previous setpoint, so the setpoint is no hidden
state: an expert that steers at a waypoint acts as a function of what the robot observes, and
behaviour cloning can fit it (measured: with accumulated setpoints the action depended on the
unobserved setpoint lead; once the setpoint was added to the observation a policy copied its
lead instead of attending to the objects — held-out target selection at chance, 23–37% of 4
dolls, oracle success 2–3%).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

ACTION_DIM = 5


@dataclass(frozen=True)
class Embodiment:
    name: str
    home: tuple[float, float, float]  # TCP position at reset (before randomisation)
    lo: tuple[float, float, float]  # TCP workspace
    hi: tuple[float, float, float]
    max_dpos: float  # m the setpoint leads the TCP at |a| = 1 (bounds speed and push force)
    max_dyaw: float  # rad the yaw setpoint leads the yaw at |a| = 1
    yaw_limit: float
    sim_dt: float
    n_substeps: int
    kp_pos: float
    kv_pos: float
    kp_yaw: float
    kv_yaw: float
    kp_finger: float
    kv_finger: float
    finger_force: float  # N, per finger
    armature_pos: float
    armature_yaw: float
    finger_open: float  # half opening of the pad centres (m)
    pad_radius: float
    pad_half_len: float
    palm_half: tuple[float, float, float]
    tcp_drop: float  # hand origin to TCP (pad centres), straight down
    pad_friction: float
    latency: int  # control steps between command and actuation
    obs_noise: float  # σ (m) of the noise on observed positions
    home_jitter: float  # uniform ± jitter of the TCP at reset (m)

    @property
    def ctrl_dt(self) -> float:
        return self.sim_dt * self.n_substeps

    @property
    def index(self) -> int:
        return {"franka": 0, "ur5": 1}[self.name]

    @property
    def display(self) -> str:
        """Name used in the instruction template (SPEC §1)."""
        return {"franka": "Franka", "ur5": "UR5"}[self.name]

    def replace(self, **kw) -> Embodiment:
        return dataclasses.replace(self, **kw)


FRANKA = Embodiment(
    name="franka", home=(0.0, 0.0, 0.25), lo=(-0.35, -0.35, 0.005), hi=(0.35, 0.35, 0.45),
    max_dpos=0.06, max_dyaw=0.5, yaw_limit=2.0, sim_dt=0.01, n_substeps=4,
    kp_pos=600.0, kv_pos=49.0, kp_yaw=2.0, kv_yaw=0.3, kp_finger=50.0, kv_finger=3.5,
    finger_force=20.0, armature_pos=0.4, armature_yaw=0.01, finger_open=0.04,
    pad_radius=0.008, pad_half_len=0.02, palm_half=(0.02, 0.055, 0.012), tcp_drop=0.045,
    pad_friction=1.5, latency=0, obs_noise=0.0, home_jitter=0.03,
)

UR5 = Embodiment(
    name="ur5", home=(0.0, 0.05, 0.3), lo=(-0.3, -0.25, 0.005), hi=(0.3, 0.4, 0.5),
    max_dpos=0.06, max_dyaw=0.45, yaw_limit=2.0, sim_dt=0.01, n_substeps=5,
    kp_pos=400.0, kv_pos=45.0, kp_yaw=1.5, kv_yaw=0.25, kp_finger=40.0, kv_finger=3.0,
    finger_force=25.0, armature_pos=0.5, armature_yaw=0.012, finger_open=0.045,
    pad_radius=0.011, pad_half_len=0.025, palm_half=(0.03, 0.065, 0.02), tcp_drop=0.06,
    pad_friction=1.2, latency=1, obs_noise=0.003, home_jitter=0.04,
)

EMBODIMENTS = {"franka": FRANKA, "ur5": UR5}

# Joint order of the gripper in qpos/qvel/ctrl: the first GRIPPER_DOF entries of every scene.
GRIPPER_JOINTS = ("hand_x", "hand_y", "hand_z", "hand_yaw", "finger_l", "finger_r")
GRIPPER_DOF = len(GRIPPER_JOINTS)
PAD_GEOMS = ("pad_l", "pad_r")


def gripper_xml(e: Embodiment) -> str:
    """MJCF body of the gripper; joint qpos = 0 is the home pose (TCP at `e.home`)."""
    hx, hy, hz = e.home
    px, py, pz = e.palm_half
    z_hand = hz + e.tcp_drop
    pad = f'type="capsule" size="{e.pad_radius} {e.pad_half_len}" mass="0.05"'
    joint = f'armature="{e.armature_pos}" damping="0"'
    return f"""
    <body name="hand" pos="{hx} {hy} {z_hand}" gravcomp="1">
      <joint name="hand_x" type="slide" axis="1 0 0" {joint}/>
      <joint name="hand_y" type="slide" axis="0 1 0" {joint}/>
      <joint name="hand_z" type="slide" axis="0 0 1" {joint}/>
      <joint name="hand_yaw" type="hinge" axis="0 0 1" armature="{e.armature_yaw}"/>
      <geom name="palm" type="box" size="{px} {py} {pz}" mass="0.5" rgba=".3 .3 .35 1"/>
      <site name="tcp" pos="0 0 {-e.tcp_drop}" size="0.005"/>
      <body name="finger_l" pos="0 {e.finger_open} {-e.tcp_drop}" gravcomp="1">
        <joint name="finger_l" type="slide" axis="0 -1 0" armature="0.01"/>
        <geom name="pad_l" {pad} rgba=".2 .2 .2 1"/>
      </body>
      <body name="finger_r" pos="0 {-e.finger_open} {-e.tcp_drop}" gravcomp="1">
        <joint name="finger_r" type="slide" axis="0 1 0" armature="0.01"/>
        <geom name="pad_r" {pad} rgba=".2 .2 .2 1"/>
      </body>
    </body>"""


def actuator_xml(e: Embodiment) -> str:
    """Position actuators, in `GRIPPER_JOINTS` order."""
    f = e.finger_force
    fing = f'kp="{e.kp_finger}" kv="{e.kv_finger}" forcelimited="true" forcerange="{-f} {f}"'
    return f"""
    <position joint="hand_x" kp="{e.kp_pos}" kv="{e.kv_pos}"/>
    <position joint="hand_y" kp="{e.kp_pos}" kv="{e.kv_pos}"/>
    <position joint="hand_z" kp="{e.kp_pos}" kv="{e.kv_pos}"/>
    <position joint="hand_yaw" kp="{e.kp_yaw}" kv="{e.kv_yaw}"/>
    <position joint="finger_l" {fing}/>
    <position joint="finger_r" {fing}/>"""


def tcp_from_qpos(e: Embodiment, qpos: jax.Array) -> jax.Array:
    """TCP world position `[3]` from the gripper joints (slides are world-aligned)."""
    return jnp.asarray(e.home, qpos.dtype) + qpos[:3]


def finger_opening(e: Embodiment, qpos: jax.Array) -> jax.Array:
    """Finger opening in [0, 1]: 1 fully open, 0 closed (pad centres meet)."""
    closed = jnp.mean(qpos[4:6])
    return jnp.clip(1.0 - closed / e.finger_open, 0.0, 1.0)


def initial_target(e: Embodiment, tcp: jax.Array) -> jax.Array:
    """Controller target `[4]` (x, y, z, yaw) holding the gripper where it is."""
    return jnp.concatenate([tcp, jnp.zeros((1,), tcp.dtype)])


def setpoint_from_action(
    e: Embodiment, action: jax.Array, tcp: jax.Array, yaw: jax.Array
) -> jax.Array:
    """Controller setpoint `[4]` (x, y, z, yaw): the measured TCP pose moved by one (clipped)
    action, within the workspace and the yaw limits."""
    a = jnp.clip(action, -1.0, 1.0)
    lo, hi = jnp.asarray(e.lo), jnp.asarray(e.hi)
    pos = jnp.clip(tcp + a[:3] * e.max_dpos, lo, hi)
    yaw = jnp.clip(yaw + a[3] * e.max_dyaw, -e.yaw_limit, e.yaw_limit)
    return jnp.concatenate([pos, jnp.reshape(yaw, (1,))])


def ctrl_from_target(e: Embodiment, target: jax.Array, grip: jax.Array) -> jax.Array:
    """Actuator controls `[6]` for a target `[4]` and a grip command (> 0 closes)."""
    rel = target[:3] - jnp.asarray(e.home, target.dtype)
    close = jnp.where(grip > 0, e.finger_open, 0.0).astype(target.dtype)
    return jnp.concatenate([rel, target[3:4], jnp.stack([close, close])])


def describe(e: Embodiment) -> dict:
    """Plain-dict summary (for dataset metadata and reports)."""
    d = dataclasses.asdict(e)
    d["ctrl_dt"] = e.ctrl_dt
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


__all__ = [
    "ACTION_DIM", "EMBODIMENTS", "Embodiment", "FRANKA", "GRIPPER_DOF", "GRIPPER_JOINTS",
    "PAD_GEOMS", "UR5", "actuator_xml", "ctrl_from_target", "describe", "finger_opening",
    "gripper_xml", "initial_target", "setpoint_from_action", "tcp_from_qpos",
]
