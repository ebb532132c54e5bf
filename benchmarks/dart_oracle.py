"""Does DART-style noise injection in the demonstrations raise the per-skill oracle?

    python benchmarks/dart_oracle.py --skills S2 S3 S4 S7 S13 --sigmas 0 0.2 0.5 --seeds 0 1

For every σ (σ = 0 is the baseline, measured in the same run): the skills' demonstrations at the
`demo` preset's size (100 per Franka skill, 50 per UR5 skill), generated with
`tasks.generate --action-noise σ` into `<data>/dart<σ>/` if missing; then, per skill and seed,
the oracle of `sc_jax.oracle` (a fresh rank-8 LoRA on the frozen base, the `demo` preset's
optimisation: lr 1e-3, batch 32, its epochs — 10 when `reports/dart_oracle.md` was made, 20
since 2eaa6f2; adapters cached in `<out><σ>/`) and its success
over 200 held-out-phrasing episodes — the oracle's episodes (`key(seed + 1)`), the same for
every σ. Prints one JSON line per (skill, σ, seed), then a summary JSON object, and writes a
markdown table to `--report`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--skills", nargs="+", default=["S2", "S3", "S4", "S7", "S13"])
    ap.add_argument("--sigmas", nargs="+", type=float, default=[0.0, 0.2, 0.5])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--base", default="runs/base_demo")
    ap.add_argument("--data", default="data/exp_", help="demonstrations go to <data>dart<σ>/")
    ap.add_argument("--out", default="runs/exp_oracle", help="adapters go to <out><σ>/")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--report", default="reports/dart_oracle.md")
    args = ap.parse_args()
    if 0.0 not in args.sigmas:
        ap.error("--sigmas must include 0 (the baseline)")

    from sc_jax import runtime

    runtime.configure()
    import dataclasses

    import numpy as np

    import tasks
    import train
    from sc_jax.oracle import Oracle, config_for, episode_key
    from tasks import dataset, generate, runner

    demo = train.presets()["demo"][1]  # its data size and optimisation
    rows = []
    gen = {}
    for sig in args.sigmas:
        root = f"{args.data}dart{sig}"
        data = dataclasses.replace(demo.data, root=root, action_noise=sig)
        for skill in args.skills:
            franka = tasks.info(skill).embodiment == "franka"
            want = data.sim_episodes if franka else data.real_episodes
            try:
                d = dataset.load(root, skill)
                ok = train.demos_unfit(d.meta, d.num_episodes, want, data) is None
                gen[(skill, sig)] = d.meta.get("expert_success_rate")
            except dataset.DatasetError:
                ok = False
            if not ok:
                stats = generate.generate_skill(skill, want, root, data.seed, data.batch,
                                                progress=False, action_noise=sig)
                gen[(skill, sig)] = stats["expert_success_rate"]
    for skill in args.skills:
        env = tasks.make(skill)
        for sig in args.sigmas:
            for seed in args.seeds:
                cfg = config_for(demo.data, demo.train, base=args.base,
                                 demos=f"{args.data}dart{sig}", out=f"{args.out}{sig}",
                                 seeds=(seed,), progress=False)
                o = Oracle(cfg)
                t0 = time.time()
                adapters, record = o.adapter(skill, seed)
                key = episode_key(seed, skill)
                eps = runner.sample_episodes(env, key, args.episodes, "test")
                res = o.rollout(env, key, eps, adapters)
                row = {"skill": skill, "sigma": sig, "seed": seed,
                       "oracle": float(np.mean(res.success)),
                       "expert_under_noise": gen[(skill, sig)],
                       "train_nll": record["final"].get("nll"), "samples": record["samples"],
                       "seconds": round(time.time() - t0, 1)}
                rows.append(row)
                print(json.dumps(row), flush=True)
        runtime.relieve_map_pressure(where=f"after {skill}")

    def mean(skill, sig):
        return float(np.mean([r["oracle"] for r in rows
                              if r["skill"] == skill and r["sigma"] == sig]))

    per = {s: {str(sig): mean(s, sig) for sig in args.sigmas} for s in args.skills}
    means = {str(sig): float(np.mean([per[s][str(sig)] for s in args.skills]))
             for sig in args.sigmas}
    summary = {"skills": args.skills, "seeds": args.seeds, "episodes": args.episodes,
               "oracle_mean": means,
               "ratio_to_sigma0": {k: (v / means["0.0"] if means["0.0"] else None)
                                   for k, v in means.items()},
               "per_skill": per}
    print(json.dumps(summary))
    lines = [
        "# DART noise injection vs the expert's own demonstrations: the per-skill oracle", "",
        f"`python benchmarks/dart_oracle.py --skills {' '.join(args.skills)} --sigmas "
        f"{' '.join(str(s) for s in args.sigmas)} --seeds {' '.join(map(str, args.seeds))}` "
        f"(base `{args.base}`; the `demo` preset's data size and optimisation). Oracle success "
        f"in % over {args.episodes} held-out-phrasing episodes, mean over seeds "
        f"{', '.join(map(str, args.seeds))} (per seed in brackets); expert = the scripted "
        "expert's success while its commands are perturbed (the share of attempts kept).", "",
        "| skill | " + " | ".join(f"oracle σ={s}" for s in args.sigmas) + " | "
        + " | ".join(f"expert σ={s}" for s in args.sigmas) + " |",
        "|---|" + "---|" * (2 * len(args.sigmas))]
    for s in args.skills:
        cells = []
        for sig in args.sigmas:
            seeds = [r["oracle"] for r in rows if r["skill"] == s and r["sigma"] == sig]
            cells.append(f"{100 * per[s][str(sig)]:.1f} ("
                         + " / ".join(f"{100 * x:.1f}" for x in seeds) + ")")
        cells += [f"{100 * gen[(s, sig)]:.1f}" for sig in args.sigmas]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines.append("| mean | " + " | ".join(f"{100 * means[str(s)]:.1f}" for s in args.sigmas)
                 + " |" + " |" * len(args.sigmas))
    Path(args.report).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.report}", file=sys.stderr)


if __name__ == "__main__":
    main()
