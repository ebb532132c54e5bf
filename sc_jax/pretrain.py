"""Pretrain the frozen base F_θ0 on the generic primitives: `python -m sc_jax.pretrain`.

    python -m sc_jax.pretrain [--preset default|demo] [--out runs/base] [--overwrite] [...]

1. Checks that no primitive phrasing is a skill's (`tasks.primitives.check_disjoint`).
2. Makes sure each primitive's demonstrations exist in `data_dir` (`<data_dir>/P1` …),
   generating the missing ones with the scripted experts (kept on disk for reruns).
3. Trains every base parameter by behaviour cloning (Eq. 4, + the trace term), one jitted
   epoch per call, the minibatch sharded over the host devices; 5% of the episodes are held
   out for a validation loss.
4. Writes an Orbax checkpoint (`params`) with its config beside it (`sc_jax.checkpoint`),
   and prints the timings (generation, compile + training) as JSON.

Presets: `default` (the project's base) and `demo` (the smaller one of the end-to-end demo).
Any field of `PretrainConfig` can be overridden on the command line (tyro).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sc_jax import policy as policy_lib

KIND = "base-policy"


@dataclass(frozen=True)
class PretrainConfig:
    """Pretraining of the base policy (generic primitives only; frozen afterwards)."""

    policy: policy_lib.PolicyConfig = field(default_factory=policy_lib.PolicyConfig)
    episodes: int = 384  # successful expert episodes per primitive environment
    epochs: int = 8
    batch_size: int = 256
    lr: float = 1e-3  # peak of a warm-up + cosine schedule (training from scratch)
    warmup_steps: int = 100
    trace_weight: float = 0.1
    val_fraction: float = 0.05
    seed: int = 0
    data_dir: str = "data/pretrain"
    text_cache: str = "data/text_cache.npz"
    out: str = "runs/base"
    overwrite: bool = False
    progress: bool = True


PRESETS = {
    "default": PretrainConfig(),
    "demo": PretrainConfig(episodes=128, epochs=6, out="runs/base_demo"),
}


def ensure_primitive_data(cfg: PretrainConfig, progress: bool = True) -> tuple[list, float]:
    """Load (generating where missing or too small) the demos of every primitive.

    Returns the `Demos` list and the seconds spent generating.
    """
    from tasks import dataset, generate
    from tasks import primitives as prim

    out, seconds = [], 0.0
    for p in prim.PRIMITIVES:
        try:
            d = dataset.load(cfg.data_dir, p.skill_id)
            if d.num_episodes < cfg.episodes:
                raise dataset.DatasetError(f"{d.num_episodes} < {cfg.episodes} episodes")
        except dataset.DatasetError as err:
            if progress:
                why = "none yet" if isinstance(err, dataset.DatasetMissing) else err
                print(f"generating {p.skill_id} ({p.scene}/{p.embodiment}): {why}",
                      file=sys.stderr)
            t0 = time.time()
            env = prim.make_primitive(p.skill_id)
            arrays, lens, var, instr, stats = generate.generate_demos(
                env, cfg.episodes, seed=cfg.seed, batch=cfg.episodes, progress=progress)
            meta = {"name": env.name, "embodiment": env.embodiment.name, "seed": cfg.seed,
                    "max_steps": env.max_episode_steps,
                    "variation_keys": [v.key for v in env.variations], **stats}
            dataset.write(cfg.data_dir, p.skill_id, arrays, lens, var, instr, meta)
            seconds += time.time() - t0
            d = dataset.load(cfg.data_dir, p.skill_id)
        out.append(d)
    return out, seconds


def split_episodes(demos, fraction: float, seed: int):
    """`(train, val)` copies of a `Demos` with a random `fraction` of its episodes held out."""
    from tasks import dataset

    rng = np.random.default_rng(seed)
    e = demos.num_episodes
    val = np.zeros(e, bool)
    val[rng.permutation(e)[: int(round(fraction * e))]] = True

    def subset(keep):
        rows = np.concatenate([np.arange(s, s + n) for s, n in
                               zip(demos.episode_start[keep], demos.episode_length[keep],
                                   strict=True)])
        lengths = demos.episode_length[keep]
        start = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        return dataset.Demos(
            skill_id=demos.skill_id, meta=demos.meta, proprio=demos.proprio[rows],
            objects=demos.objects[rows], mask=demos.mask[rows], action=demos.action[rows],
            episode_start=start, episode_length=lengths, variation=demos.variation[keep],
            instruction=[i for i, k in zip(demos.instruction, keep, strict=True) if k])

    return subset(~val), subset(val)


def pretrain(cfg: PretrainConfig) -> dict:
    """Run the whole pretraining; returns its summary (also stored in the checkpoint)."""
    import jax
    import optax

    from sc_jax import checkpoint, training
    from sc_jax import text as text_lib
    from tasks import primitives as prim

    t_start = time.time()
    if checkpoint.exists(cfg.out) and not cfg.overwrite:
        raise checkpoint.CheckpointError(f"{cfg.out} already holds a checkpoint; pass "
                                         "--overwrite to replace it")
    unchecked = prim.check_disjoint()
    demos, gen_seconds = ensure_primitive_data(cfg, cfg.progress)
    splits = [split_episodes(d, cfg.val_fraction, cfg.seed + i) for i, d in enumerate(demos)]
    encoder = text_lib.TextEncoder(cache_path=cfg.text_cache)
    chunk = cfg.policy.chunk
    train_host = training.host_samples([t for t, _ in splits], encoder, chunk)
    val_host = training.host_samples([v for _, v in splits if v.num_episodes], encoder, chunk)
    train = training.to_device(train_host)
    val = training.to_device(val_host)

    t_train = time.time()
    key = jax.random.key(cfg.seed)
    k_init, k_fit = jax.random.split(key)
    params = policy_lib.init_params(k_init, cfg.policy)
    steps = cfg.epochs * -(-int(train.count) // cfg.batch_size)
    schedule = optax.warmup_cosine_decay_schedule(0.0, cfg.lr, min(cfg.warmup_steps, steps - 1),
                                                  steps, end_value=cfg.lr * 0.05)
    opt = optax.adam(schedule)
    loss = training.bc_loss(cfg.policy, train="base", trace_weight=cfg.trace_weight)
    epoch = training.make_train_epoch(loss, opt, cfg.batch_size, mesh=training.host_mesh())
    state = training.init_state(params, opt)
    state, history = training.fit(epoch, state, None, train, k_fit, cfg.epochs,
                                  progress=cfg.progress, desc="pretrain")
    val_metrics = training.make_evaluate(loss)(state.trainable, None, val, jax.random.key(0))
    val_metrics = {k: float(v) for k, v in val_metrics.items()}
    train_seconds = time.time() - t_train

    summary = {
        "samples": int(train.count), "val_samples": int(val.count),
        "episodes": {d.skill_id: d.num_episodes for d in demos},
        "generate_seconds": round(gen_seconds, 1), "train_seconds": round(train_seconds, 1),
        "first_epoch_seconds": round(history[0]["seconds"], 1),
        "epoch_seconds": [round(h["seconds"], 1) for h in history],
        "train": {k: round(v, 4) for k, v in history[-1].items() if k != "seconds"},
        "val": {k: round(v, 4) for k, v in val_metrics.items()},
        "skills_unchecked_for_disjointness": unchecked,
    }
    config = {"policy": dataclasses.asdict(cfg.policy), "pretrain": dataclasses.asdict(cfg),
              "summary": summary}
    checkpoint.save(cfg.out, {"params": state.trainable}, kind=KIND, config=config,
                    overwrite=cfg.overwrite)
    summary["total_seconds"] = round(time.time() - t_start, 1)
    summary["out"] = cfg.out
    return summary


def load_base(directory: str | Path, config: policy_lib.PolicyConfig | None = None):
    """`(params, PolicyConfig, metadata)` of a pretrained base checkpoint.

    `config`, if given, must equal the stored architecture (`CheckpointError` otherwise).
    """
    import jax

    from sc_jax import checkpoint

    directory = Path(directory)
    if not checkpoint.exists(directory):
        raise checkpoint.CheckpointError(
            f"no pretrained base at {directory}; create it with "
            f"`python -m sc_jax.pretrain --out {directory}`")
    meta = checkpoint.load_config(directory, KIND)
    stored = policy_lib.PolicyConfig(**meta["config"]["policy"])
    if config is not None and config != stored:
        diff = checkpoint.config_mismatch(dataclasses.asdict(stored), dataclasses.asdict(config))
        raise checkpoint.CheckpointError(f"{directory}: architecture differs: " + "; ".join(diff))
    template = jax.eval_shape(lambda k: policy_lib.init_params(k, stored), jax.random.key(0))
    items, meta = checkpoint.restore(directory, kind=KIND, templates={"params": template})
    return items["params"], stored, meta


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", choices=sorted(PRESETS), default="default")
    known, rest = pre.parse_known_args(argv)
    import tyro

    cfg = tyro.cli(PretrainConfig, default=PRESETS[known.preset], args=rest,
                   description=__doc__)
    from sc_jax import runtime

    runtime.configure()
    print(json.dumps(pretrain(cfg)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
