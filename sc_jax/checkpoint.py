"""Orbax checkpoints with their config beside the weights (the project's one checkpoint style).

A checkpoint is a directory:

    <dir>/config.json    {"format": "sc-jax-checkpoint", "version": 1, "kind": ..., "config": {...}}
    <dir>/<step>/...      Orbax `CheckpointManager` step, one item per named pytree
                          (e.g. `params`, `adapters`, `train_state`)

`save` refuses to write into a directory that already holds a checkpoint unless
`overwrite=True`; `config.json` is written last (temp file + rename), so a directory with a
config holds complete weights. `restore` raises `CheckpointError` naming the directory and
what is wrong (missing, no config, another kind, mismatched config, unreadable weights).
Restoring against a `template` (a pytree of arrays or `jax.ShapeDtypeStruct`) gives back the
same pytree types (`LoRA`, `GateNets`, tuples); without one, Orbax returns nested dicts.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

FORMAT = "sc-jax-checkpoint"
VERSION = 1
CONFIG = "config.json"


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, foreign, mismatched or unreadable."""


def exists(directory: str | Path) -> bool:
    """Whether `directory` holds a complete checkpoint (its config.json is written last)."""
    return (Path(directory) / CONFIG).is_file()


def save(directory: str | Path, items: dict[str, Any], *, kind: str, config: dict,
         step: int = 0, overwrite: bool = False) -> Path:
    """Write `items` (name -> pytree) and `config` (JSON-serialisable) to `directory`.

    Args:
      directory: the checkpoint directory (created).
      items: named pytrees, each an Orbax item (`params`, `adapters`, ...).
      kind: what this is (`"policy"`, `"oracle-adapter"`, ...), checked by `restore`.
      config: everything needed to rebuild the pytrees (architecture, data, training).
      step: the Orbax step number.
      overwrite: replace an existing checkpoint in `directory` (otherwise refuse).
    """
    directory = Path(directory).absolute()
    if directory.exists() and any(directory.iterdir()):
        if not overwrite:
            raise CheckpointError(f"{directory} already holds files; pass overwrite=True "
                                  "(--overwrite) to replace it")
        shutil.rmtree(directory)
    directory.mkdir(parents=True, exist_ok=True)
    host = {k: jax.device_get(v) for k, v in items.items()}
    with ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(
            max_to_keep=1, create=True, enable_async_checkpointing=False)) as mngr:
        mngr.save(step, args=ocp.args.Composite(
            **{k: ocp.args.StandardSave(v) for k, v in host.items()}))
        mngr.wait_until_finished()
    meta = {"format": FORMAT, "version": VERSION, "kind": kind, "step": step,
            "items": sorted(items), "config": config}
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".config.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
    os.replace(tmp, directory / CONFIG)
    return directory


def load_config(directory: str | Path, kind: str | None = None) -> dict:
    """The metadata of a checkpoint (`config.json`); `CheckpointError` if absent or foreign."""
    directory = Path(directory)
    path = directory / CONFIG
    if not directory.exists():
        raise CheckpointError(f"no checkpoint at {directory} (the directory does not exist)")
    if not path.is_file():
        raise CheckpointError(f"{directory} has no {CONFIG}: not a checkpoint, or an "
                              "interrupted save; write it again")
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{path} is not readable JSON ({err})") from err
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise CheckpointError(f"{path}: format {meta.get('format')!r} v{meta.get('version')}, "
                              f"expected {FORMAT!r} v{VERSION}")
    if kind is not None and meta.get("kind") != kind:
        raise CheckpointError(f"{directory} holds a {meta.get('kind')!r} checkpoint, not {kind!r}")
    return meta


def config_mismatch(stored: dict, expected: dict, prefix: str = "") -> list[str]:
    """Keys where two (nested) config dicts differ, as `key: stored != expected` strings."""
    out = []
    for k in sorted(set(stored) | set(expected)):
        a, b = stored.get(k, "<missing>"), expected.get(k, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(config_mismatch(a, b, f"{prefix}{k}."))
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} != {b!r}")
    return out


def restore(directory: str | Path, *, kind: str | None = None,
            templates: dict[str, Any] | None = None, expect_config: dict | None = None,
            items: list[str] | None = None) -> tuple[dict[str, Any], dict]:
    """Read a checkpoint: `(items, metadata)`.

    Args:
      directory: the checkpoint directory.
      kind: if given, the stored kind must match.
      templates: name -> pytree of arrays / `ShapeDtypeStruct` to restore into (same types and
        shapes back; a shape mismatch is a `CheckpointError`).
      expect_config: if given, every key of it must equal the stored config (nested dicts
        compared key by key; the error lists the differences).
      items: which items to read (default: all stored).
    """
    directory = Path(directory).absolute()
    meta = load_config(directory, kind)
    if expect_config is not None:
        diff = config_mismatch({k: meta["config"].get(k) for k in expect_config}, expect_config)
        if diff:
            raise CheckpointError(f"{directory}: config differs from the expected one: "
                                  + "; ".join(diff))
    names = items or meta["items"]
    missing = [n for n in names if n not in meta["items"]]
    if missing:
        raise CheckpointError(f"{directory} has no item(s) {missing}; it holds {meta['items']}")
    templates = templates or {}

    def restore_arg(name):
        t = templates.get(name)
        if t is None:
            return ocp.args.StandardRestore()
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), t)
        return ocp.args.StandardRestore(abstract)

    try:
        with ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(
                create=False)) as mngr:
            step = meta.get("step", mngr.latest_step())
            if step not in mngr.all_steps():
                raise CheckpointError(f"{directory}: step {step} is missing (steps on disk: "
                                      f"{mngr.all_steps()}); the weights were deleted or moved")
            out = mngr.restore(step, args=ocp.args.Composite(
                **{n: restore_arg(n) for n in names}))
    except CheckpointError:
        raise
    except Exception as err:  # Orbax/TensorStore raise many types for damaged files
        msg = str(err)
        if "Structure mismatch" in msg or "not found in metadata" in msg:
            raise CheckpointError(
                f"{directory}: the stored parameters have another structure than this version "
                f"of sc_jax expects ({msg[:300]}…); it was written by an older model — train it "
                f"again") from err
        raise CheckpointError(f"{directory}: the weights cannot be read ({type(err).__name__}: "
                              f"{msg[:500]}); the checkpoint is corrupt — write it again") from err
    return {n: out[n] for n in names}, meta
