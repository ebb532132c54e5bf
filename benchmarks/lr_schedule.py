"""Does a decaying learning rate raise the per-skill oracle? Constant Adam vs cosine decay.

    python benchmarks/lr_schedule.py --skills S1 S3 S4 S5 S12 S13 --seeds 0 1

The LoRA of `sc_jax.oracle` (a fresh rank-8 adapter on the frozen base, the `demo` preset's data
size and optimisation: 100 Franka / 50 UR5 demonstrations, the preset's epochs — 10 when its
report was made, 20 since 2eaa6f2, `--epochs 10` reproduces it — batch 32, peak lr 1e-3),
trained per skill and seed with each schedule — `constant` (Adam at the peak lr throughout,
what every method uses today) is the baseline measured in the same run; `cosine` decays the
lr from the peak to 0 over the run's optimiser steps (`optax.cosine_decay_schedule`) — from
the same init and minibatch order, then evaluated closed loop over `--episodes` held-out-phrasing
episodes (the oracle's episodes of that seed). The base and the demonstrations are the `demo`
preset's (made here with `train.ensure_base` / `train.ensure_demos` when missing). Prints one
JSON line per (skill, schedule, seed), then a summary JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SCHEDULES = ("constant", "cosine")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--skills", nargs="+", default=["S1", "S3", "S4", "S5", "S12", "S13"])
    ap.add_argument("--schedules", nargs="+", default=list(SCHEDULES), choices=SCHEDULES)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--out", default=None, help="also write the summary JSON here")
    import train

    train.add_oracle_options(ap)
    args = ap.parse_args()
    train.check_oracle_options(ap, args)
    if "constant" not in args.schedules:
        ap.error("--schedules must include constant (the baseline)")

    from sc_jax import runtime

    runtime.configure()
    import math

    import numpy as np
    import optax

    import tasks
    from sc_jax.oracle import episode_key, train_episodes
    from tasks import dataset, runner

    o, cfg, _ = train.demo_oracle(args.skills, **train.oracle_overrides(args))
    t, ocfg = cfg.train, o.cfg

    def optimizer(name: str, steps: int):
        """None: the oracle's own constant-rate Adam (its compiled epoch)."""
        return None if name == "constant" else optax.adam(optax.cosine_decay_schedule(t.lr, steps))

    rows = []
    for skill in args.skills:
        env = tasks.make(skill)
        demos = dataset.load(cfg.data.root, skill)
        # One sample per demonstration step of the episodes the oracle trains on.
        samples = dataset.first_episodes(
            demos, min(train_episodes(ocfg, skill), demos.num_episodes)).num_steps
        steps = t.epochs * math.ceil(samples / t.batch_size)
        for seed in args.seeds:
            ek = episode_key(seed, skill)
            eps = runner.sample_episodes(env, ek, args.episodes, "test")
            for name in args.schedules:
                t0 = time.time()
                # `Oracle.train_adapter`: the oracle's data, init and minibatch order (not cached).
                adapters, record = o.train_adapter(demos, seed, optimizer(name, steps))
                if record["samples"] != samples:
                    raise RuntimeError(f"{skill}: {record['samples']} samples, expected {samples}")
                res = o.rollout(env, ek, eps, adapters)
                row = {"skill": skill, "schedule": name, "seed": seed,
                       "success": float(np.mean(res.success)),
                       "final_train_nll": record["final"]["nll"],
                       "samples": samples, "steps": steps,
                       "train_s": record["seconds"], "total_s": round(time.time() - t0, 1)}
                rows.append(row)
                print(json.dumps(row), flush=True)
        runtime.relieve_map_pressure(where=f"after {skill}")

    def mean(skill, name):
        return float(np.mean([r["success"] for r in rows
                              if r["skill"] == skill and r["schedule"] == name]))

    per = {s: {n: mean(s, n) for n in args.schedules} for s in args.skills}
    means = {n: float(np.mean([per[s][n] for s in args.skills])) for n in args.schedules}
    nll = {n: float(np.mean([r["final_train_nll"] for r in rows if r["schedule"] == n]))
           for n in args.schedules}
    summary = {"skills": args.skills, "seeds": args.seeds, "episodes": args.episodes,
               "lr": t.lr, "epochs": t.epochs, "batch_size": t.batch_size,
               "success_mean": means,
               "ratio_to_constant": {n: (v / means["constant"] if means["constant"] else None)
                                     for n, v in means.items()},
               "final_train_nll_mean": nll, "per_skill": per}
    train.report_summary(summary, rows, args.out)


if __name__ == "__main__":
    main()
