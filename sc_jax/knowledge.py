"""The skill knowledge base (SPEC §2–4): per learned skill its adapters, gate networks, semantic
subspace, instructions and metadata; routing (Eq. 9–11) and aggregation (Eq. 12) over it.

On disk a knowledge base is a directory of immutable versions plus a pointer:

    <root>/
      LATEST                 name of the newest complete version, e.g. "v0003"
      v0003/
        manifest.json        format, version, base-model hash, config, per-skill metadata and
                             the sha256 of every array file
        skill_00.safetensors  adapters/…, gates/…, subspace of the first skill learned
        skill_01.safetensors  …

A save writes a new version directory under a temporary name, renames it into place and only
then replaces `LATEST` (a one-file atomic `os.replace`), so a crash at any point leaves the
previous version loadable. Loading checks the format, the checksums and that the knowledge
base was learned on the same frozen base model.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load_file, save_file

from sc_jax import lora as lora_lib
from sc_jax import subspace

FORMAT = "sc-jax-knowledge"
FORMAT_VERSION = 1
LATEST = "LATEST"
MANIFEST = "manifest.json"


class KnowledgeError(RuntimeError):
    """A knowledge base that is missing, corrupt, or learned on another base model."""


@dataclass
class SkillEntry:
    """What SkillsCrafter keeps of one learned skill (SPEC §2, last bullet).

    adapters: pytree of `lora.LoRA` (A: [r, in], B: [out, r]) mirroring the policy layers.
    gates: gate-network pytree H_t (e.g. `{"w": [L, d, 2], "b": [L, 2]}`), may be empty.
    subspace: `V_k: [d, r_s]` of the skill's instruction embeddings (Eq. 7–8).
    state: a method's own per-skill arrays, or None (e.g. EWC-LoRA's running Fisher diagonal
      after this skill, `methods.ewc`): saved beside the adapters, loaded given a template.
    """

    skill_id: str
    name: str
    embodiment: str
    adapters: Any
    gates: Any
    subspace: np.ndarray
    instructions: list[str]
    meta: dict = field(default_factory=dict)
    state: Any = None


def flatten(tree: Any, prefix: str) -> dict[str, np.ndarray]:
    """`{"prefix/path/to/leaf": array}` for every array leaf of a pytree."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        key = "/".join(_key_str(p) for p in path)
        out[f"{prefix}/{key}" if key else prefix] = np.asarray(leaf)
    return out


def unflatten(template: Any, flat: dict[str, np.ndarray], prefix: str) -> Any:
    """Inverse of `flatten` given a template pytree of the same structure."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    for path, leaf in paths:
        key = "/".join(_key_str(p) for p in path)
        name = f"{prefix}/{key}" if key else prefix
        if name not in flat:
            raise KnowledgeError(f"missing array {name!r} (stored with another policy layout?)")
        arr = flat[name]
        if tuple(arr.shape) != tuple(np.shape(leaf)):
            raise KnowledgeError(f"{name}: stored shape {arr.shape}, expected {np.shape(leaf)}")
        leaves.append(jnp.asarray(arr))
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _key_str(p: Any) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(p, attr):
            return str(getattr(p, attr))
    return str(p)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def tree_hash(tree: Any) -> str:
    """Content hash of a parameter pytree (paths, shapes, dtypes and bytes)."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update("/".join(_key_str(p) for p in path).encode())
        h.update(str(a.shape).encode() + str(a.dtype).encode())
        h.update(a.tobytes())
    return h.hexdigest()


class KnowledgeBase:
    """The learned skills in stream order, with stacked views for routing and aggregation."""

    def __init__(self, base_hash: str, config: dict | None = None,
                 entries: Sequence[SkillEntry] = ()):
        self.base_hash = base_hash
        self.config = dict(config or {})
        self.entries: list[SkillEntry] = list(entries)

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def skill_ids(self) -> list[str]:
        return [e.skill_id for e in self.entries]

    def add(self, entry: SkillEntry) -> None:
        if entry.skill_id in self.skill_ids:
            raise ValueError(f"{entry.skill_id} is already in the knowledge base")
        if self.entries:
            ref = jax.tree.structure(self.entries[0].adapters)
            if jax.tree.structure(entry.adapters) != ref:
                raise ValueError(f"{entry.skill_id}: adapter structure differs from the others")
        self.entries.append(entry)

    # ----- stacked views ------------------------------------------------------------------
    def stacked_adapters(self, upto: int | None = None) -> Any:
        """Adapters of skills `[0, upto)` stacked on a leading skill axis `[T, ...]`."""
        return lora_lib.stack([e.adapters for e in self._slice(upto)])

    def stacked_gates(self, upto: int | None = None) -> Any:
        return jax.tree.map(lambda *xs: jnp.stack(xs), *[e.gates for e in self._slice(upto)])

    def subspaces(self, upto: int | None = None) -> jax.Array:
        """`[T, d, r_s]` stacked semantic subspaces."""
        return jnp.stack([jnp.asarray(e.subspace) for e in self._slice(upto)])

    def _slice(self, upto: int | None) -> list[SkillEntry]:
        sel = self.entries[: len(self.entries) if upto is None else upto]
        if not sel:
            raise ValueError("the knowledge base is empty")
        return sel

    def route(self, embedding: jax.Array, gamma: float = 5.0, mode: str = "paper",
              top_floor: float | None = None, upto: int | None = None) -> jax.Array:
        """Eq. 9–11: aggregation weights `[T]` of a query embedding `[d]` over skills < upto."""
        return subspace.route(jnp.asarray(embedding), self.subspaces(upto), gamma, mode,
                              top_floor)

    def aggregate(self, weights: jax.Array, upto: int | None = None) -> Any:
        """Eq. 12 as one rank-`T·r` adapter per map (`lora.aggregate_tree`)."""
        return lora_lib.aggregate_tree(self.stacked_adapters(upto), weights)

    def mixture(self, weights: jax.Array, upto: int | None = None) -> Any:
        """Eq. 12 as `lora.Mixture` leaves (stacked adapters + weights; for vmapped episodes)."""
        return lora_lib.mixture_tree(self.stacked_adapters(upto), weights)

    # ----- persistence --------------------------------------------------------------------
    def save(self, root: str | Path) -> Path:
        """Write a new version atomically; returns its directory."""
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        version = _next_version(root)
        tmp = Path(tempfile.mkdtemp(prefix=f".{version}.", dir=root))
        try:
            skills, sums = [], {}
            for i, e in enumerate(self.entries):
                fname = f"skill_{i:02d}.safetensors"
                arrays = {**flatten(e.adapters, "adapters"), **flatten(e.gates, "gates"),
                          "subspace": np.asarray(e.subspace, np.float32)}
                if e.state is not None:
                    arrays.update(flatten(e.state, "state"))
                save_file(arrays, str(tmp / fname))
                sums[fname] = _sha256(tmp / fname)
                skills.append({"skill_id": e.skill_id, "name": e.name,
                               "embodiment": e.embodiment, "file": fname,
                               "instructions": list(e.instructions), "meta": e.meta})
            manifest = {"format": FORMAT, "version": FORMAT_VERSION, "kb_version": version,
                        "base_hash": self.base_hash, "config": self.config, "skills": skills,
                        "sha256": sums,
                        "saved": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
            (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, default=str))
            os.chmod(tmp, 0o755)
            final = root / version
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        pointer = root / f".{LATEST}.{os.getpid()}"
        pointer.write_text(version + "\n")
        os.replace(pointer, root / LATEST)
        return final

    @classmethod
    def load(cls, root: str | Path, adapter_template: Any, gate_template: Any,
             base_hash: str | None = None, version: str | None = None,
             state_template: Any = None, method: str | None = None) -> KnowledgeBase:
        """Load the newest (or a named) version.

        Args:
          adapter_template / gate_template: one skill's adapter and gate pytrees (any values)
            giving the structure and shapes to restore.
          base_hash: if given, the hash of the frozen base the caller will use; a knowledge
            base learned on another base fails with `KnowledgeError`.
          state_template: the structure of the entries' `state` (None: every entry's state is
            None, whatever was stored); an entry saved without one fails with
            `KnowledgeError`.
          method: if given, the name of the method that will use it: a knowledge base whose
            config names another method fails with `KnowledgeError` (one without a method
            name loads). Seq-FT, LwF and EWC store adapters of the same shapes, so without
            this one would load as another silently.
        """
        d, manifest = read_manifest(root, version)
        if manifest.get("format") != FORMAT or manifest.get("version") != FORMAT_VERSION:
            got = f"{manifest.get('format')!r} v{manifest.get('version')}"
            raise KnowledgeError(f"{d}: format {got}, expected {FORMAT!r} v{FORMAT_VERSION}")
        if base_hash is not None and manifest["base_hash"] != base_hash:
            raise KnowledgeError(
                f"{d} was learned on base model {manifest['base_hash'][:12]}…, not on the given "
                f"base {base_hash[:12]}…; load the base it was trained with")
        stored = (manifest.get("config") or {}).get("method")
        if method is not None and stored is not None and stored != method:
            raise KnowledgeError(f"{d} is a knowledge base of method {stored!r}, not of "
                                 f"{method!r}")
        kb = cls(manifest["base_hash"], manifest.get("config"))
        for s in manifest["skills"]:
            path = d / s["file"]
            if not path.exists() or manifest["sha256"].get(s["file"]) != _sha256(path):
                raise KnowledgeError(f"{path}: missing or checksum mismatch (corrupt)")
            flat = load_file(str(path))
            if state_template is not None and not any(
                    k == "state" or k.startswith("state/") for k in flat):
                raise KnowledgeError(f"{path}: no method state stored (a knowledge base of "
                                     "another method?)")
            kb.entries.append(SkillEntry(
                skill_id=s["skill_id"], name=s["name"], embodiment=s["embodiment"],
                adapters=unflatten(adapter_template, flat, "adapters"),
                gates=unflatten(gate_template, flat, "gates"),
                subspace=flat["subspace"], instructions=list(s["instructions"]),
                meta=s.get("meta", {}),
                state=None if state_template is None
                else unflatten(state_template, flat, "state")))
        return kb


def read_manifest(root: str | Path, version: str | None = None) -> tuple[Path, dict]:
    """The directory and the parsed `manifest.json` of the newest (or a named) version, without
    the skills' arrays: what `KnowledgeBase.load` starts from, and what a caller that only needs
    the metadata (e.g. the base hash) reads. Raises `KnowledgeError` if absent or unreadable."""
    root = Path(root)
    if version is None:
        ptr = root / LATEST
        if not ptr.exists():
            raise KnowledgeError(f"no knowledge base at {root} (no {LATEST} file)")
        version = ptr.read_text().strip()
    d = root / version
    try:
        return d, json.loads((d / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise KnowledgeError(f"{d / MANIFEST}: unreadable ({err})") from err


def _next_version(root: Path) -> str:
    nums = [int(p.name[1:]) for p in root.iterdir()
            if p.is_dir() and p.name.startswith("v") and p.name[1:].isdigit()]
    return f"v{max(nums, default=0) + 1:04d}"


def versions(root: str | Path) -> list[str]:
    """Complete versions present under `root`, oldest first."""
    root = Path(root)
    return sorted(p.name for p in root.iterdir()
                  if p.is_dir() and p.name.startswith("v") and (p / MANIFEST).exists())
