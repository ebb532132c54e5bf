"""Does the per-skill oracle succeed on the very scenes it was trained on?

    python benchmarks/seen_scenes.py --skills S1 S3 S8 S13 --out runs/oracle_demo

The oracle (`sc_jax.oracle`, at the `demo` preset's data size and optimisation) is trained on
a skill's first 100 (Franka) / 50 (UR5) demonstrations. `tasks.generate` draws those from its
first vmapped batch (`runner.sample_episodes` under `split(key(seed))[1]`, training phrasings)
and keeps the episodes the expert solved, in order. This runs the expert and then the oracle on
that whole batch again: the first `n` episodes the expert solves are the demonstrations' own
scenes and instructions ("seen"), the others it solves are fresh scenes of the same
distribution with training phrasings ("unseen"). Every seen episode's first observation is
checked against its demonstration's first row, and their instructions against the
demonstrations', so "seen" is the scenes the LoRA was fitted on, not the same key by assumption.

A policy that fails on its own training scenes as often as on new ones does not lack data of
those scenes: it loses them in the closed loop (the expert's states are left after a few
steps). One that succeeds on seen scenes and fails on unseen ones overfits the few scenes it
has. Prints one JSON line per (skill, seed), then a summary JSON object (`--out-json` also
writes it with the rows).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def ci(k: int, n: int) -> list[float]:
    """The Wilson 95% interval of k successes in n episodes, in %."""
    from sc_jax.metrics import wilson_interval

    return [round(100 * x, 1) for x in wilson_interval(k, n)]


def main() -> None:
    import train

    ap = train.oracle_benchmark_parser(__doc__, ["S1", "S3", "S8", "S13"])
    ap.add_argument("--lr", type=float, default=None,
                    help="the oracle's Adam learning rate (default: the demo preset's)")
    args = train.parse_oracle_benchmark(ap)
    if args.lr is not None and not args.lr > 0:
        ap.error("--lr must be positive")

    from sc_jax import runtime

    runtime.configure()
    import jax
    import jax.numpy as jnp
    import numpy as np

    import tasks
    from sc_jax import oracle as oracle_lib
    from tasks import dataset, runner

    more = {} if args.lr is None else {"lr": args.lr}
    o, _, _ = train.demo_oracle(args.skills, out=args.out, **train.oracle_overrides(args), **more)

    rows = []
    for skill in args.skills:
        env = tasks.make(skill)
        demos = dataset.load(o.cfg.demos, skill)
        meta = demos.meta
        n = min(oracle_lib.train_episodes(o.cfg, skill), demos.num_episodes)
        batch = int(meta["batch"])
        if meta.get("action_noise", 0):
            raise SystemExit(f"{skill}: demonstrations recorded with action noise; this "
                             "comparison needs the expert's own episodes")
        _, k = jax.random.split(jax.random.key(int(meta["seed"])))
        eps = runner.sample_episodes(env, k, batch, split="train")
        # Generation kept the batch's successful episodes in order: the expert on it again, in
        # the generator's own recorded program, says which (bit for bit the same outcome), and
        # its first recorded observations are the demonstrations' first rows.
        ctx = {"variation": jnp.asarray(eps.variation), "mode": jnp.zeros(batch, jnp.int32)}
        expert = runner.rollout(runner.scripted_policy(env), env, k, batch, env.max_episode_steps,
                                episodes=eps, context=ctx, record=True)
        ok_expert = np.asarray(expert.success) & ~np.asarray(expert.nan)
        seen = np.flatnonzero(ok_expert)[:n]
        if len(seen) < n or n >= batch:
            raise SystemExit(f"{skill}: the first generation batch has {len(seen)} successful "
                             f"episodes of {batch}; the {n} demonstrations are not all in it")
        unseen = np.setdiff1d(np.flatnonzero(ok_expert), seen)  # fresh scenes the expert solves
        if [eps.instruction[i] for i in seen] != list(meta["instructions"][:n]):
            raise SystemExit(f"{skill}: the re-drawn instructions differ from the "
                             "demonstrations'; the batch is not theirs")
        starts = demos.episode_start[:n]
        diff = max(float(np.abs(expert.trajectory["obs"][f][seen, 0]
                                - getattr(demos, f)[starts]).max())
                   for f in ("proprio", "objects"))
        if diff > 1e-4:
            raise SystemExit(f"{skill}: the seen episodes start {diff:.3g} away from their "
                             "demonstrations; they are not the training scenes")
        agent_ctx = o.context(env, eps)  # the instructions' embeddings, for every seed
        for seed in args.seeds:
            adapters, _ = o.adapter(skill, seed)
            res = o.rollout(env, k, eps, adapters, agent_ctx)
            ok = np.asarray(res.success)
            row = {"skill": skill, "seed": seed, "seen_episodes": n,
                   "unseen_episodes": len(unseen),
                   "seen": round(100 * float(ok[seen].mean()), 1),
                   "seen_ci": ci(int(ok[seen].sum()), n),
                   "unseen": round(100 * float(ok[unseen].mean()), 1),
                   "unseen_ci": ci(int(ok[unseen].sum()), len(unseen)),
                   "expert_batch": round(100 * float(ok_expert.mean()), 1),
                   "first_obs_max_diff": diff}
            rows.append(row)
            print(json.dumps(row), flush=True)
        runtime.relieve_map_pressure(where=f"after {skill}")

    mean = {k: round(float(np.mean([r[k] for r in rows])), 1) for k in ("seen", "unseen")}
    summary = {"skills": args.skills, "seeds": args.seeds, "mean": mean,
               "oracle": {"ema": o.cfg.ema, "epochs": o.cfg.epochs, "lr": o.cfg.lr,
                          "shift": o.cfg.shift, "out": args.out}}
    train.report_summary(summary, rows, args.out_json)


if __name__ == "__main__":
    main()
