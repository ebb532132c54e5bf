"""Executing the policy's action chunks: receding horizon against temporal ensembling (ACT),
and decoding the action bins: their mean, their argmax, or the mean of the argmax's mode.

    python benchmarks/temporal_ensemble.py --skills S3 S5 S13 --modes rh 0 -0.5 -1
    python benchmarks/temporal_ensemble.py --out runs/oracle_demo_c --out-json r.json
    python benchmarks/temporal_ensemble.py --skills S1 S8 S11 --modes rh --decodes mean argmax local

The policy predicts z = 4 action steps per forward pass. The agent's default
(`sc_jax.agent.make_agent(config, 1)`, `OracleConfig.replan_every = 1`) is a receding horizon:
plan at every step and execute only the first action of the chunk (`rh`). Temporal ensembling
(Zhao et al. 2023, ACT) also plans at every step, but executes the weighted mean of all the
predictions made for the current step by the last z chunks. The chunk made j steps ago is
weighted ∝ exp(m·j) (`make_agent(config, 1, ensemble=m)`; m = 0 is the plain mean, m < 0
favours the newest).

`--decodes` turns each action-bin distribution into an action (`PolicyConfig.decode`): `mean`
(the policy's default: the expected bin centre), `argmax` (the most likely bin's centre, RT-2's
token), `local` (the expected centre within `policy.LOCAL_WINDOW` bins of the argmax: one
mode's mean, where `mean` averages two, e.g. the ways to two look-alike objects) or `hybrid`
(`local` for the arm, `mean`'s grip). Every mode runs with every decoding; the baseline of the
differences is `rh` with the first decoding given.

Each mode is evaluated on the same cached per-skill oracle LoRA (`Oracle.adapter`, trained at
the `demo` preset's data size and optimisation in `--out`) and the oracle's 200 held-out-phrasing
episodes of each seed. Only the execution of the chunks differs between the modes. Prints one
JSON line per (skill, seed, mode), then a summary JSON object with each mode's mean and its
mean difference to `rh` over the skills (`--out-json` also writes the rows).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _mode(text: str) -> float | None:
    if text == "rh":
        return None
    try:
        m = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a mode is 'rh' or a decay m, not {text!r}") from None
    if not math.isfinite(m):
        raise argparse.ArgumentTypeError(f"the decay must be finite, not {text!r}")
    return m


def main() -> None:
    import train
    from sc_jax.policy import DECODE_MODES  # imports JAX without starting its backend

    ap = train.oracle_benchmark_parser(__doc__, ["S3", "S5", "S13"])
    ap.add_argument("--modes", nargs="+", type=_mode, default=[None, 0.0, -0.5],
                    help="'rh' (receding horizon) or an ensembling decay m")
    ap.add_argument("--decodes", nargs="+", default=None, choices=DECODE_MODES,
                    help="action-bin decodings (default: the base policy's own)")
    args = train.parse_oracle_benchmark(ap)

    from sc_jax import runtime

    runtime.configure()
    import dataclasses

    import numpy as np

    import tasks
    from sc_jax import agent
    from sc_jax.oracle import episode_key
    from tasks import runner

    o, _, _ = train.demo_oracle(args.skills, out=args.out, episodes=args.episodes,
                                 **train.oracle_overrides(args))
    decodes = args.decodes or [o.policy.decode]

    def name(m, dec):
        """A variant's label: the chunk mode, and the decoding unless only the default runs."""
        m = "rh" if m is None else str(m)
        return m if args.decodes is None else f"{m}/{dec}"

    rows = []
    for skill in args.skills:
        env = tasks.make(skill)
        for seed in args.seeds:
            adapters, _ = o.adapter(skill, seed)
            key = episode_key(seed, skill)
            eps = runner.sample_episodes(env, key, args.episodes, "test")
            ctx = o.context(env, eps)
            for m, dec in ((m, d) for m in args.modes for d in decodes):
                pc = dataclasses.replace(o.policy, decode=dec)
                pol = agent.make_agent(pc, 1, ensemble=m)
                t0 = time.time()
                res = runner.rollout(pol, env, key, args.episodes, episodes=eps,
                                     params=agent.agent_params(o.params, adapters), context=ctx)
                row = {"skill": skill, "seed": seed, "mode": name(m, dec),
                       "success": float(np.mean(res.success)),
                       "mean_length": float(np.mean(res.length)),
                       "seconds": round(time.time() - t0, 1)}
                rows.append(row)
                print(json.dumps(row), flush=True)
        runtime.relieve_map_pressure(where=f"after {skill}")

    ref = name(None, decodes[0])
    base = {(r["skill"], r["seed"]): r["success"] for r in rows if r["mode"] == ref}

    def mean(mode, rh=False):
        """Mean success of `mode` over skills and seeds (`rh`: minus the baseline's)."""
        return float(np.mean([r["success"] - (base[r["skill"], r["seed"]] if rh else 0.0)
                              for r in rows if r["mode"] == mode]))

    modes = [name(m, d) for m in args.modes for d in decodes]
    summary = {"skills": args.skills, "seeds": args.seeds, "episodes": args.episodes,
               "baseline": ref if ref in modes else None,
               "mean_success": {str(m): mean(m) for m in modes},
               "mean_minus_rh": ({str(m): mean(m, rh=True) for m in modes}
                                 if ref in modes else None)}
    train.report_summary(summary, rows, args.out_json)


if __name__ == "__main__":
    main()
