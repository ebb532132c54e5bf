"""On-disk demonstration datasets (format `sc-jax-demos`, version 4).

A dataset of one skill is a directory:

    <root>/<skill_id>/
      meta.json           format, version, skill, embodiment, counts, per-episode instructions,
                          the observation layout, sha256 of arrays.safetensors
      arrays.safetensors  (safetensors, NumPy)
        proprio        float32 [S, PROPRIO_DIM]        S = total steps of all episodes
        objects        float32 [S, MAX_OBJECTS, OBJECT_DIM]
        mask           float32 [S, MAX_OBJECTS]
        action         float32 [S, 5]                  the command issued at that step
        episode_start  int64   [E]                     first row of each episode
        episode_length int64   [E]                     its number of steps
        variation      int32   [E]
        success        bool    [E]                     all True: failed episodes are kept out

Step `i` of episode `e` is row `episode_start[e] + i`; its observation is the one the command
`action` was chosen from. An episode ends with the step at which the skill succeeded. Writes go
to a temporary directory that replaces the old one in one rename, so an interrupted write
leaves the previous dataset intact.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

from tasks import obs as obs_lib

FORMAT = "sc-jax-demos"
FORMAT_VERSION = 5  # 2: + controller setpoint; 3: + gripper age, queued command; 4: dm;
# 5: actions are deltas from the measured pose; no velocity or setpoint in proprio
ARRAYS = "arrays.safetensors"
META = "meta.json"


class DatasetError(RuntimeError):
    """A dataset that is missing, of another format or version, or corrupt."""


class DatasetMissing(DatasetError):
    """No dataset at the path (nothing generated there yet)."""


@dataclass
class Demos:
    """A loaded dataset. Arrays as in the module docstring; `instruction[e]` per episode."""

    skill_id: str
    meta: dict
    proprio: np.ndarray
    objects: np.ndarray
    mask: np.ndarray
    action: np.ndarray
    episode_start: np.ndarray
    episode_length: np.ndarray
    variation: np.ndarray
    instruction: list[str]

    @property
    def num_episodes(self) -> int:
        return int(self.episode_start.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.action.shape[0])

    def episode_of_step(self) -> np.ndarray:
        """`[S]` episode index of every row."""
        return np.repeat(np.arange(self.num_episodes), self.episode_length)

    def obs(self) -> dict[str, np.ndarray]:
        return {"proprio": self.proprio, "objects": self.objects, "mask": self.mask}


def first_episodes(demos: Demos, n: int) -> Demos:
    """The first `n` episodes of `demos` (all of them if it has fewer): a larger dataset serves
    a smaller run, and gives that run the same episodes a fresh generation would (generation
    keeps successful episodes in batch order)."""
    if demos.num_episodes <= n:
        return demos
    rows = int(demos.episode_start[n])  # episodes are stored in order
    return dataclasses.replace(
        demos, proprio=demos.proprio[:rows], objects=demos.objects[:rows],
        mask=demos.mask[:rows], action=demos.action[:rows],
        episode_start=demos.episode_start[:n], episode_length=demos.episode_length[:n],
        variation=demos.variation[:n], instruction=demos.instruction[:n])


def select_episodes(demos: Demos, keep: np.ndarray) -> Demos:
    """The episodes of `demos` where `keep` (`[E]` bool), in order, as a new `Demos`."""
    keep = np.asarray(keep, bool)
    if keep.shape != (demos.num_episodes,):
        raise ValueError(f"keep has shape {keep.shape}, expected ({demos.num_episodes},)")
    lengths = demos.episode_length[keep]
    rows = np.concatenate([np.arange(s, s + n) for s, n in
                           zip(demos.episode_start[keep], lengths, strict=True)] or
                          [np.zeros(0, np.int64)])
    start = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)[: len(lengths)]
    return dataclasses.replace(
        demos, proprio=demos.proprio[rows], objects=demos.objects[rows],
        mask=demos.mask[rows], action=demos.action[rows], episode_start=start,
        episode_length=lengths, variation=demos.variation[keep],
        instruction=[i for i, k in zip(demos.instruction, keep, strict=True) if k])


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def from_trajectories(traj: dict, length: np.ndarray, keep: np.ndarray):
    """Flatten recorded rollouts `[N, T, ...]` to rows, keeping episodes where `keep`."""
    idx = np.flatnonzero(keep)
    rows = {k: [] for k in ("proprio", "objects", "mask", "action")}
    for i in idx:
        n = int(length[i])
        rows["proprio"].append(traj["obs"]["proprio"][i, :n])
        rows["objects"].append(traj["obs"]["objects"][i, :n])
        rows["mask"].append(traj["obs"]["mask"][i, :n])
        rows["action"].append(traj["action"][i, :n])
    lens = length[idx].astype(np.int64)
    out = {k: (np.concatenate(v) if v else np.zeros((0,) + traj_shape(k), np.float32))
           for k, v in rows.items()}
    return out, lens


def traj_shape(k: str) -> tuple[int, ...]:
    return {"action": (5,), **obs_lib.spec()}[k]


def write(root: str | Path, skill_id: str, arrays: dict[str, np.ndarray],
          episode_length: np.ndarray, variation: np.ndarray, instruction: list[str],
          meta_extra: dict) -> Path:
    """Write a dataset atomically; returns its directory."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    final = root / skill_id
    e = len(episode_length)
    if len(variation) != e or len(instruction) != e:
        raise ValueError("variation, instruction, episode_length: one entry per episode each")
    start = np.concatenate([[0], np.cumsum(episode_length)[:-1]]).astype(np.int64)
    tensors = {
        "proprio": arrays["proprio"].astype(np.float32),
        "objects": arrays["objects"].astype(np.float32),
        "mask": arrays["mask"].astype(np.float32),
        "action": arrays["action"].astype(np.float32),
        "episode_start": start[:e] if e else np.zeros((0,), np.int64),
        "episode_length": np.asarray(episode_length, np.int64),
        "variation": np.asarray(variation, np.int32),
        "success": np.ones((e,), bool),
    }
    tmp = Path(tempfile.mkdtemp(prefix=f".{skill_id}.", dir=root))
    os.chmod(tmp, 0o755)
    try:
        save_file(tensors, str(tmp / ARRAYS))
        meta = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "skill": skill_id,
            "episodes": e,
            "steps": int(tensors["action"].shape[0]),
            "instructions": list(instruction),
            "obs_spec": {k: list(v) for k, v in obs_lib.spec().items()},
            "kinds": list(obs_lib.KINDS),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "sha256": {ARRAYS: _sha256(tmp / ARRAYS)},
            **meta_extra,
        }
        (tmp / META).write_text(json.dumps(meta, indent=1))
        old = None
        if final.exists():
            old = root / f".{skill_id}.old.{os.getpid()}"
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def load(root: str | Path, skill_id: str, verify: bool = True) -> Demos:
    """Load `<root>/<skill_id>`; `DatasetError` with the reason if it cannot be used."""
    d = Path(root) / skill_id
    meta_path, arr_path = d / META, d / ARRAYS
    if not meta_path.exists() or not arr_path.exists():
        raise DatasetMissing(f"no dataset at {d} (expected {META} and {ARRAYS}); generate it with "
                           f"`python -m tasks.generate --skill {skill_id}`")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{meta_path} is not readable JSON: {err}") from err
    if meta.get("format") != FORMAT or meta.get("version") != FORMAT_VERSION:
        raise DatasetError(f"{d}: format {meta.get('format')!r} v{meta.get('version')}, expected "
                           f"{FORMAT!r} v{FORMAT_VERSION}; regenerate it")
    if meta.get("kinds") != list(obs_lib.KINDS) or meta.get("obs_spec") != {
            k: list(v) for k, v in obs_lib.spec().items()}:
        raise DatasetError(f"{d}: written with another observation layout; regenerate it")
    if verify and meta.get("sha256", {}).get(ARRAYS) != _sha256(arr_path):
        raise DatasetError(f"{arr_path}: checksum mismatch (corrupt or modified); regenerate it")
    try:
        t = load_file(str(arr_path))
    except Exception as err:  # safetensors raises its own error types
        raise DatasetError(f"{arr_path}: unreadable ({err})") from err
    return Demos(
        skill_id=skill_id, meta=meta, proprio=t["proprio"], objects=t["objects"], mask=t["mask"],
        action=t["action"], episode_start=t["episode_start"], episode_length=t["episode_length"],
        variation=t["variation"], instruction=list(meta["instructions"]),
    )
