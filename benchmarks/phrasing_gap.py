"""How much of the per-skill oracle's gap is the held-out phrasing of the instruction?

    python benchmarks/phrasing_gap.py --skills S2 S3 S8 S13 --seeds 0

The oracle (`sc_jax.oracle`, at the `demo` preset's data size and optimisation) is trained on
the demonstrations' phrasings (`split=train`) and evaluated on held-out ones (`split=test`).
This evaluates the same trained LoRA (cached by `Oracle.adapter`, in `--out`) on the same
episodes — `tasks.runner.sample_episodes` with one key gives the same scenes and variations
for any split, only the phrasing drawn differs — once with held-out phrasings and once with
training phrasings, and the expert on those episodes. A policy that generalised over
phrasings perfectly would score the same on both; the difference is what the new wording
costs, the rest of the gap to the expert is the closed loop. Prints one JSON line per (skill,
seed), then a summary JSON object (`--out-json` also writes it with the rows).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    import train

    ap = train.oracle_benchmark_parser(__doc__, ["S2", "S3", "S8", "S13"])
    args = train.parse_oracle_benchmark(ap)

    from sc_jax import runtime

    runtime.configure()
    import jax.numpy as jnp
    import numpy as np

    import tasks
    from sc_jax.oracle import episode_key
    from tasks import runner

    o, _, _ = train.demo_oracle(args.skills, out=args.out, episodes=args.episodes,
                                 **train.oracle_overrides(args))

    rows = []
    for skill in args.skills:
        env = tasks.make(skill)
        for seed in args.seeds:
            adapters, _ = o.adapter(skill, seed)
            key = episode_key(seed, skill)
            row = {"skill": skill, "seed": seed}
            for split in ("test", "train"):
                eps = runner.sample_episodes(env, key, args.episodes, split)
                res = o.rollout(env, key, eps, adapters)
                row[f"oracle_{split}"] = float(np.mean(res.success))
                row[f"distinct_phrasings_{split}"] = len(set(eps.instruction))
            ctx = {"variation": jnp.asarray(eps.variation),
                   "mode": jnp.full((args.episodes,), runner.EXPERT, jnp.int32)}
            expert = runner.rollout(runner.scripted_policy(env), env, key, args.episodes,
                                    episodes=eps, context=ctx)
            row["expert"] = float(np.mean(expert.success))
            rows.append(row)
            print(json.dumps(row), flush=True)
        runtime.relieve_map_pressure(where=f"after {skill}")

    mean = {k: float(np.mean([r[k] for r in rows])) for k in ("oracle_test", "oracle_train",
                                                               "expert")}
    summary = {"skills": args.skills, "seeds": args.seeds, "episodes": args.episodes,
               "mean": mean}
    train.report_summary(summary, rows, args.out_json)


if __name__ == "__main__":
    main()
