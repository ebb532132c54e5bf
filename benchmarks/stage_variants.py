"""One skill learned as one stage of a run, under SkillsCrafter config variants.

    python benchmarks/stage_variants.py runs/demo --skill S1 \
        --variant inject_bias=1 --variant inject_bias=5 --variant no_ggm=true
    python benchmarks/stage_variants.py runs/demo --skill S12 --after 11 \
        --variant no_ina=false --variant no_ina=true --variant no_sot=true

Isolates what a `SkillsCrafterConfig` field does to a single skill's success. By default
without the stream around it (stage 1: no earlier skills, no INA, no SOT, routing weight 1).
Each variant trains the skill with the run's own configuration (base, demonstrations,
training settings, seed and stage key of `train.py`) with the given fields replaced, and is
evaluated closed-loop on exactly the episodes of that run's SR_gt for the skill. Prints one
JSON object per variant: success, its Wilson 95% interval, the last epoch's NLL and training
inject rate, seconds.
This is how `SkillsCrafterConfig.inject_bias` was chosen (see its comment).

`--after N` learns the skill as stage N+1 instead, on top of the run's SkillsCrafter knowledge
base after its stage N (loaded read-only: the run is not touched), with train.py's key of
that stage and SR_gt routing over the N+1 skills — so INA and SOT act as in the stream. With
the run's own stream skill and no variant this reproduces that stage of the run.

`--train-seeds S …` trains each variant once per seed with train.py's stage key of a run of that
seed (the knowledge base and the evaluation episodes stay the run's): what a variant changes
can then be set against what the draw of the initialisation and the minibatch order alone
changes. Without it, the run's own seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_variant(text: str, fields: dict) -> dict:
    """`name=value[,name=value]` → field overrides, typed like the config's defaults."""
    out = {}
    for part in filter(None, text.split(",")):
        name, sep, value = part.partition("=")
        if not sep or name not in fields:
            raise SystemExit(f"error: bad variant {part!r}; fields: {', '.join(sorted(fields))}")
        kind = type(fields[name])
        if kind is bool:
            if value.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"error: {name} takes true/false, got {value!r}")
            out[name] = value.lower() in ("true", "1")
        else:
            out[name] = kind(value)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="a run directory written by train.py (its progress.json)")
    p.add_argument("--skill", default="S1")
    p.add_argument("--after", type=int, default=0,
                   help="learn on top of the run's knowledge base after this many stages")
    p.add_argument("--variant", action="append", default=[],
                   help="field overrides, e.g. inject_bias=3 or no_ggm=true (repeatable; "
                        "none: the run's own configuration)")
    p.add_argument("--train-seeds", type=int, nargs="+", default=None, metavar="SEED",
                   help="train with the stage keys of runs of these seeds (default: the run's)")
    args = p.parse_args(argv)

    from sc_jax import runtime

    runtime.configure()

    import tasks
    import train as train_mod
    from sc_jax import metrics
    from sc_jax.evaluation import episode_key
    from sc_jax.methods import base
    from sc_jax.methods.skillscrafter import SkillsCrafter
    from sc_jax.text import TextEncoder

    try:
        cfg, progress = train_mod.load_run(args.run)
    except FileNotFoundError as err:
        raise SystemExit(f"error: {err}") from None
    stages = progress["methods"].get("skillscrafter", {}).get("stages", [])
    if not 0 <= args.after <= len(stages):
        raise SystemExit(f"error: --after {args.after}: the run has {len(stages)} finished "
                         "SkillsCrafter stages")
    tasks.make(args.skill)  # unknown skill → a clear error before any work
    cfg = dataclasses.replace(cfg, stream=(args.skill,))
    params, pc = train_mod.ensure_base(cfg, lambda *a, **k: None)
    encoder = TextEncoder(cache_path=cfg.text_cache)
    demos = train_mod.ensure_demos(cfg, lambda *a, **k: None)
    env = tasks.make(args.skill)
    data = base.stage_data(env, demos[args.skill], encoder, pc)
    methods = list(cfg.methods)
    if "skillscrafter" not in methods:
        cfg = dataclasses.replace(cfg, methods=("skillscrafter", *methods))
    # train.py's keys for SkillsCrafter's stage `after + 1` (of a run of each training seed)
    # and this skill's SR_gt episodes (the run's).
    train_seeds = args.train_seeds or [cfg.seed]
    ev_key = episode_key(cfg.seed, args.skill)
    fields = {f.name: getattr(cfg.skillscrafter, f.name)
              for f in dataclasses.fields(cfg.skillscrafter)}
    # The run's knowledge base as it was after stage `after` (read only: nothing is saved).
    kb_version = stages[args.after - 1]["kb_version"] if args.after else None
    overs = [parse_variant(text, fields) for text in args.variant or [""]]
    for over, seed in itertools.product(overs, train_seeds):
        key = train_mod.stage_key(dataclasses.replace(cfg, seed=seed), "skillscrafter",
                                  args.after)
        method = SkillsCrafter(dataclasses.replace(cfg.skillscrafter, **over), pc, params,
                               cfg.train, encoder, progress=False)
        if kb_version is not None:
            method.load(Path(args.run) / "skillscrafter" / "kb", version=kb_version)
        t0 = time.perf_counter()
        meta = method.learn(args.after, data, key)
        res, _ = base.evaluate(env, method, ev_key, cfg.episodes, config=pc,
                               replan_every=cfg.replan_every, upto=args.after + 1)
        k = int(res.success.sum())
        print(json.dumps({"variant": over, "train_seed": seed, "skill": args.skill,
                          "after": args.after,
                          "episodes": cfg.episodes,
                          "success": k / cfg.episodes,
                          "ci95": metrics.wilson_interval(k, cfg.episodes),
                          "nll": meta["train"].get("nll"),
                          "inject_rate": meta["train"].get("inject_rate"),
                          "seconds": round(time.perf_counter() - t0, 1)}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
