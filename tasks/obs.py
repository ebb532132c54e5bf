"""The observation layout shared by every skill, so that one policy reads all of them.

An observation is a dict of three arrays (unbatched shapes):
- `proprio: [PROPRIO_DIM]` — tool-centre-point position (3), yaw as (sin, cos) (2), finger
  opening in [0, 1] (1), last gripper command in {-1, 1} (1), embodiment one-hot (2: Franka,
  UR5), the steps the gripper has held its
  command (1, ÷ GRIP_AGE_MAX, saturating) and the newest (queued) gripper command (1).
- `objects: [MAX_OBJECTS, OBJECT_DIM]` — one feature vector per object slot:
  kind one-hot (`NUM_KINDS`), colour RGB (3), position (3), position relative to the TCP (3),
  yaw as (sin, cos) (2), half-size (3), joint state normalised to [0, 1] (1), latched
  activation flag (1, e.g. a button that has been pressed).
- `mask: [MAX_OBJECTS]` — 1 for a real object, 0 for padding (padded features are 0).

Positions are in metres in the world frame, table top at z = 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MAX_OBJECTS = 8
PROPRIO_DIM = 11
# No TCP velocity and no controller setpoint: both reveal the motion under way, and a policy
# cloned from demonstrations copied it (it continued the current motion) instead of reading the
# instruction and the objects (measured on S13: held-out target selection at chance).
GRIP_AGE_MAX = 20
POS_SCALE = 10.0  # object positions and sizes in decimetres
EMBODIMENT_IDS = {"franka": 0, "ur5": 1}

# Every kind of object slot in the 18 skills and the pretraining primitives. Appending is
# safe; reordering changes the meaning of stored datasets (bump tasks.dataset.FORMAT_VERSION).
KINDS = (
    "block", "target", "handle", "drawer", "button", "tap", "bulb", "socket",
    "jar", "lid", "bottle", "rack_slot", "money", "shelf", "dustpan", "dirt",
    "stick", "steak", "chicken", "grill", "doll", "toy_car", "ring", "duck",
    "box", "round_block", "square_block", "cap", "safe", "plate", "bin", "broom",
    "rack", "cabinet", "lamp", "faucet", "sphere", "cylinder", "tool", "other",
)
NUM_KINDS = len(KINDS)
KIND_INDEX = {k: i for i, k in enumerate(KINDS)}
OBJECT_DIM = NUM_KINDS + 3 + 3 + 3 + 2 + 3 + 1 + 1

# Offsets of the object feature groups, for readers of the layout.
F_KIND = slice(0, NUM_KINDS)
F_RGB = slice(NUM_KINDS, NUM_KINDS + 3)
F_POS = slice(NUM_KINDS + 3, NUM_KINDS + 6)
F_REL = slice(NUM_KINDS + 6, NUM_KINDS + 9)
F_YAW = slice(NUM_KINDS + 9, NUM_KINDS + 11)
F_SIZE = slice(NUM_KINDS + 11, NUM_KINDS + 14)
F_JOINT = NUM_KINDS + 14
F_LATCH = NUM_KINDS + 15

# Named colours of the paper's instructions (and distractors), as RGB in [0, 1].
COLORS = {
    "red": (0.85, 0.1, 0.1), "green": (0.1, 0.7, 0.2), "blue": (0.1, 0.25, 0.9),
    "yellow": (0.95, 0.85, 0.1), "maroon": (0.5, 0.0, 0.0), "purple": (0.5, 0.1, 0.6),
    "azure": (0.0, 0.5, 1.0), "silver": (0.75, 0.75, 0.75), "lime": (0.6, 1.0, 0.1),
    "magenta": (1.0, 0.0, 1.0), "navy": (0.0, 0.0, 0.5), "violet": (0.55, 0.35, 0.95),
    "olive": (0.5, 0.5, 0.0), "black": (0.05, 0.05, 0.05), "white": (0.95, 0.95, 0.95),
    "gray": (0.5, 0.5, 0.5), "orange": (1.0, 0.55, 0.0), "cyan": (0.0, 0.9, 0.9),
    "brown": (0.45, 0.25, 0.1), "pink": (1.0, 0.6, 0.7), "teal": (0.0, 0.5, 0.5),
    "wood": (0.7, 0.5, 0.3),
}


def rgb(name: str) -> tuple[float, float, float]:
    """RGB of a named colour; KeyError names the known colours."""
    try:
        return COLORS[name]
    except KeyError:
        raise KeyError(f"unknown colour {name!r}; known: {sorted(COLORS)}") from None


def rgba_str(name: str, alpha: float = 1.0) -> str:
    """`"r g b a"` for MJCF."""
    r, g, b = rgb(name)
    return f"{r:.3f} {g:.3f} {b:.3f} {alpha:g}"


def object_features(
    kind: jax.Array,
    color: jax.Array,
    pos: jax.Array,
    tcp: jax.Array,
    yaw: jax.Array,
    size: jax.Array,
    joint: jax.Array,
    latch: jax.Array,
) -> jax.Array:
    """Assemble object slot features `[K, OBJECT_DIM]` from per-object arrays.

    Args:
      kind: `[K]` int kind indices (`KIND_INDEX`).
      color: `[K, 3]` RGB.
      pos: `[K, 3]` world positions (m; the features hold them, the relative position and the
        half-sizes in decimetres, `POS_SCALE`: a 1 cm error is 0.1, which a small policy
        resolves far faster than 0.01).
      tcp: `[3]` tool-centre point, for the relative position.
      yaw: `[K]` yaw angles (rad).
      size: `[K, 3]` half-sizes.
      joint: `[K]` joint state normalised to [0, 1] (0 where the object has no joint).
      latch: `[K]` latched activation flags in {0, 1}.
    """
    k = pos.shape[0]
    parts = [
        jax.nn.one_hot(kind, NUM_KINDS),
        color,
        POS_SCALE * pos,
        POS_SCALE * (pos - tcp[None, :]),
        jnp.stack([jnp.sin(yaw), jnp.cos(yaw)], axis=-1),
        POS_SCALE * size,
        joint[:, None],
        latch[:, None],
    ]
    feats = jnp.concatenate([jnp.broadcast_to(p, (k,) + p.shape[1:]) for p in parts], axis=-1)
    return feats.astype(jnp.float32)


def pad_objects(feats: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Pad `[K, OBJECT_DIM]` (K ≤ MAX_OBJECTS) to `[MAX_OBJECTS, OBJECT_DIM]` and a mask."""
    k = feats.shape[0]
    if k > MAX_OBJECTS:
        raise ValueError(f"{k} objects exceed MAX_OBJECTS = {MAX_OBJECTS}")
    padded = jnp.zeros((MAX_OBJECTS, OBJECT_DIM), jnp.float32).at[:k].set(feats)
    mask = (jnp.arange(MAX_OBJECTS) < k).astype(jnp.float32)
    return padded, mask


def trim_slots(obs: dict, n: int) -> dict:
    """The observation(s) with only object slots 0 … n−1 (`objects [..., n, OBJECT_DIM]`,
    `mask [..., n]`); `proprio` as it is.

    `pad_objects` puts a scene's objects first, so cutting at the scene's object count (or
    more) drops padding only: the policy, which masks padded slots out, then computes the same
    outputs on fewer tokens (`sc_jax.policy.apply`).
    """
    if not 1 <= n <= MAX_OBJECTS:
        raise ValueError(f"{n} object slots: must be in 1 … {MAX_OBJECTS}")
    return {**obs, "objects": obs["objects"][..., :n, :], "mask": obs["mask"][..., :n]}


def translate(obs: dict, delta: jax.Array) -> dict:
    """The observation(s) of the same scene moved rigidly by `delta [..., 3]` metres.

    The TCP position (`proprio[..., :3]`) and every real object's position (`F_POS`, in
    decimetres) move by `delta`; positions relative to the TCP, yaws, sizes and the rest are
    unchanged, and padded slots (mask 0) stay 0. An expert whose waypoints are placed on the
    objects acts the same in the moved scene, so its action labels hold for the moved
    observation (`sc_jax.training.shift_scenes`).
    """
    proprio = obs["proprio"].at[..., :3].add(delta)
    moved = POS_SCALE * delta[..., None, :] * obs["mask"][..., None]
    objects = obs["objects"].at[..., F_POS].add(moved)
    return {**obs, "proprio": proprio, "objects": objects}


def spec() -> dict[str, tuple[int, ...]]:
    """Shapes of one unbatched observation."""
    return {
        "proprio": (PROPRIO_DIM,),
        "objects": (MAX_OBJECTS, OBJECT_DIM),
        "mask": (MAX_OBJECTS,),
    }
