"""Demonstrations from the scripted experts: `python -m tasks.generate --skill S5 --episodes 800`.

Episodes are rolled out in vmapped batches with the expert of each episode's own variation and
an instruction phrasing from the training split; episodes where the expert failed (or the
simulation diverged) are kept out and counted. Format: `tasks.dataset`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

DEFAULT_OUT = "data/demos"
# Episodes per vmapped generation batch: the evaluation's episodes per skill (`train.py`'s
# `episodes`, the oracle's), so that a skill's demonstrations and its evaluations run the same
# MJX programs (`tasks.runner.rollout`) and it compiles once. 256 until 2026-12-19: the same
# episodes are drawn either way, recorded at other rounding (≤ 1.1e-5 measured).
DEFAULT_BATCH = 200


def generate_demos(env, num_episodes: int, seed: int = 0, batch: int = DEFAULT_BATCH,
                   max_steps: int | None = None, progress: bool = True,
                   max_attempts: int | None = None, action_noise: float = 0.0):
    """Collect `num_episodes` successful expert episodes of `env`.

    `action_noise` σ > 0: DART-style noise injection (`tasks.runner.rollout`): the executed arm
    commands are the expert's plus N(0, σ²) and the recorded labels the expert's own, so the
    demonstrations visit states off the expert's path with the expert's correction as label.

    Returns `(arrays, episode_length, variation, instructions, stats)`; `arrays` holds the rows
    of `tasks.dataset` (`proprio`, `objects`, `mask`, `action`); `stats["compile"]` is this
    process's compile account of the generation (`sc_jax.runtime.compile_delta`; of
    `seconds`: tracing, lowering, compiling), which callers keep out of the stored metadata.
    """
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from sc_jax import runtime
    from tasks import dataset, runner

    if num_episodes <= 0:
        raise ValueError(f"--episodes must be positive, got {num_episodes}")
    max_steps = max_steps or env.max_episode_steps
    max_attempts = max_attempts or 3 * num_episodes + batch
    policy = runner.scripted_policy(env)
    key = jax.random.key(seed)
    chunks, lens, variations, instructions = [], [], [], []
    attempted = failed = diverged = 0
    bar = tqdm(total=num_episodes, desc=f"{env.skill_id} demos", unit="ep", disable=not progress,
               leave=False)
    t0, c0 = time.time(), runtime.compile_clock()
    while sum(len(x) for x in lens) < num_episodes and attempted < max_attempts:
        key, k = jax.random.split(key)
        ep = runner.sample_episodes(env, k, batch, split="train")
        ctx = {"variation": jnp.asarray(ep.variation), "mode": jnp.zeros(batch, jnp.int32)}
        if action_noise > 0:  # σ = 0 keeps the noise-free program (and its data) unchanged
            ctx["action_noise"] = jnp.full(batch, action_noise, jnp.float32)
        res = runner.rollout(policy, env, k, batch, max_steps, episodes=ep, context=ctx,
                             record=True)
        ok = res.success & ~res.nan
        attempted += batch
        failed += int((~ok).sum())
        diverged += int(res.nan.sum())
        need = num_episodes - sum(len(x) for x in lens)
        keep = np.flatnonzero(ok)[:need]
        mask = np.zeros(batch, bool)
        mask[keep] = True
        rows, ln = dataset.from_trajectories(res.trajectory, res.length, mask)
        chunks.append(rows)
        lens.append(ln)
        variations.append(res.variation[keep])
        instructions.extend(ep.instruction[i] for i in keep)
        bar.update(len(keep))
    bar.close()
    arrays = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    lens_all = np.concatenate(lens)
    stats = {"attempted": attempted, "failed": failed, "diverged": diverged,
             "episodes": int(len(lens_all)), "seconds": round(time.time() - t0, 2),
             "expert_success_rate": round(1 - failed / max(attempted, 1), 4),
             "compile": runtime.compile_delta(c0)}
    return arrays, lens_all, np.concatenate(variations), instructions, stats


def in_processes(fn, jobs: list[tuple], workers: int):
    """`fn(*job)` for every job, by `workers` spawned processes at once; yields the results as
    they finish (a failed job raises here, with its traceback, after the running ones end).

    For generation: each skill's demonstrations depend on its own seed only, and one process
    keeps ~1.3 of the 2 cores busy (generating is mostly tracing and compiling its rollout).
    `workers` ≤ 1 or a single job runs in this process, in order.
    """
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield fn(*job)
        return
    import concurrent.futures as cf
    import multiprocessing

    from sc_jax import runtime

    with cf.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                initializer=runtime.configure) as pool:
        for fut in cf.as_completed([pool.submit(fn, *job) for job in jobs]):
            yield fut.result()


def generate_skill(skill: str, episodes: int, out: str = DEFAULT_OUT, seed: int = 0,
                   batch: int = DEFAULT_BATCH, progress: bool = True,
                   action_noise: float = 0.0) -> dict:
    """Generate and write one skill's dataset; returns its statistics."""
    import tasks
    from tasks import dataset
    from tasks.embodiment import describe

    env = tasks.make(skill)
    arrays, lens, var, instr, stats = generate_demos(env, episodes, seed, batch,
                                                     progress=progress,
                                                     action_noise=action_noise)
    compile_s = stats.pop("compile")
    if stats["episodes"] < episodes:
        print(f"warning: {env.skill_id}: only {stats['episodes']} of {episodes} episodes "
              f"succeeded in {stats['attempted']} attempts", file=sys.stderr)
    meta = {"name": env.name, "embodiment": env.embodiment.name, "seed": seed,
            "max_steps": env.max_episode_steps, "variation_keys": [v.key for v in env.variations],
            "embodiment_config": describe(env.embodiment), "action_noise": action_noise,
            "batch": batch, **stats}
    path = dataset.write(out, env.skill_id, arrays, lens, var, instr, meta)
    stats["path"] = str(path)
    stats["skill"] = env.skill_id
    stats["compile"] = compile_s  # of `seconds`: tracing, lowering, compiling (not stored)
    return stats


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tasks.generate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--skill", nargs="+", help="skill ids or names, e.g. S5 push-buttons")
    g.add_argument("--all", action="store_true", help="every training skill (S1–S16)")
    p.add_argument("--episodes", type=int, default=800, help="successful episodes per skill")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"dataset root (default {DEFAULT_OUT})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=DEFAULT_BATCH,
                   help=f"episodes per vmapped batch (default {DEFAULT_BATCH}: as an evaluation, "
                        "whose MJX programs it then shares)")
    p.add_argument("--action-noise", type=float, default=0.0, metavar="SIGMA",
                   help="DART noise injection: σ of the Gaussian added to the executed arm "
                        "commands (labels stay the expert's; default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    if args.action_noise < 0:
        p.error("--action-noise must be ≥ 0")

    from sc_jax import runtime

    runtime.configure()
    import tasks

    try:
        skills = ([s.skill_id for s in tasks.train_skills()] if args.all
                  else [tasks.info(s).skill_id for s in args.skill])
    except KeyError as err:
        p.error(str(err.args[0]))
    t0 = time.time()
    for s in skills:
        stats = generate_skill(s, args.episodes, args.out, args.seed, args.batch,
                               progress=not args.quiet, action_noise=args.action_noise)
        print(json.dumps(stats))
        runtime.relieve_map_pressure(where=f"after {s}")
    print(json.dumps({"total_seconds": round(time.time() - t0, 1), "skills": len(skills)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
