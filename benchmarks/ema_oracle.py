"""The per-skill oracle's LoRA with an exponential moving average (EMA) of its weights.

    python benchmarks/ema_oracle.py --run runs/demo_s3 --skills S1 S3 S5 \
        --keys sc3 sc6 or3 or4 --decays 0.99 0.995 --out-json reports/ema_oracle.jsonl

Why: one skill's closed-loop success moves by tens of points with the training key while the
final training NLL barely moves (`reports/training_keys.md`). An EMA of the iterates (Polyak
averaging; Diffusion Policy and ACT evaluate EMA weights) is the usual cure for a noisy final
iterate. This measures it; nothing in the oracle or the methods uses it.

Each row trains one skill's rank-8 LoRA exactly as `sc_jax.oracle` does (`bc_loss`, constant
Adam, the run's demonstrations, data size, epochs, lr and batch size) under one pair of
training keys, keeping EMAs of the adapter weights beside the iterate (the EMA starts at 0 and
is bias-corrected, as Adam's moments: ema_t / (1 − d^t)). The final iterate and each EMA are
then evaluated closed-loop on the same 200 held-out-phrasing episodes (the oracle's episodes of
`--episode-seed`). Keys: `or<N>` are the oracle's keys of seed N (`Oracle.training_set`);
`sc<N>` are the initialisation and minibatch-order keys SkillsCrafter's stage of that skill
draws in a `train.py` run of seed N (`train.stage_key`, split as `SkillsCrafter.learn` splits
it), so a SkillsCrafter draw can be replayed without the gates. Prints a JSON line per row.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def ema_optimizer(lr: float, decays: tuple[float, ...]):
    """Adam with one `training.with_ema` per decay, nested (the last decay outermost)."""
    import optax

    from sc_jax import training

    opt = optax.adam(lr)
    for d in decays:
        opt = training.with_ema(opt, d)
    return opt


def ema_results(state, decays: tuple[float, ...]) -> dict:
    """{decay: bias-corrected EMA} of `ema_optimizer`'s state (`training.ema_params` per level)."""
    from sc_jax import training

    out, opt_state = {}, state.opt_state
    for d in reversed(decays):
        out[d] = training.ema_params(state.replace(opt_state=opt_state), d)
        opt_state = opt_state[0]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", default="runs/demo", help="a train.py run: its data and settings")
    p.add_argument("--skills", nargs="+", default=["S1"])
    p.add_argument("--keys", nargs="+", default=["or0", "or1"],
                   help="or<N>: the oracle's keys of seed N; sc<N>: SkillsCrafter's stage keys "
                        "in a run of seed N")
    p.add_argument("--decays", nargs="+", type=float, default=[0.99])
    p.add_argument("--episode-seed", type=int, default=None,
                   help="the oracle seed whose evaluation episodes every row uses "
                        "(default: the run's seed)")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--out-json", help="also append the rows to this JSONL file")
    args = p.parse_args(argv)
    for k in args.keys:
        if k[:2] not in ("or", "sc") or not k[2:].isdigit():
            p.error(f"key {k!r}: or<N> or sc<N>")
    if not all(0 < d < 1 for d in args.decays):
        p.error("decays must be in (0, 1)")

    from sc_jax import runtime

    runtime.configure()
    import jax
    import numpy as np

    import tasks
    import train as train_mod
    from sc_jax import agent, training
    from sc_jax import oracle as oracle_lib
    from sc_jax import policy as policy_lib
    from tasks import dataset, runner

    cfg, _ = train_mod.load_run(args.run)
    for s in args.skills:
        tasks.info(s)
    decays = tuple(args.decays)
    ocfg = oracle_lib.config_for(cfg.data, cfg.train, base=cfg.pretrain.out, out="/dev/null",
                                 report="/dev/null", progress=False)
    orc = oracle_lib.Oracle(ocfg)
    pc = orc.policy
    opt = ema_optimizer(ocfg.lr, decays)
    epoch = training.placed_epoch(orc.loss, opt, ocfg.batch_size, ocfg.shard)
    ep_seed = cfg.seed if args.episode_seed is None else args.episode_seed
    for skill in args.skills:
        demos = dataset.load(ocfg.demos, skill)
        env = tasks.make(skill)
        key_ep = oracle_lib.episode_key(ep_seed, skill)
        eps = runner.sample_episodes(env, key_ep, args.episodes, ocfg.split)
        ctx = orc.context(env, eps)
        for kname in args.keys:
            t0 = time.perf_counter()
            seed = int(kname[2:])
            data, k_init, k_fit = orc.training_set(demos, seed)
            if kname.startswith("sc"):
                stage = list(cfg.stream).index(skill)
                run_cfg = dataclasses.replace(cfg, seed=seed)
                k_init, _, k_fit = jax.random.split(
                    train_mod.stage_key(run_cfg, "skillscrafter", stage), 3)
            state = training.init_state(policy_lib.init_adapters(k_init, pc, ocfg.rank), opt)
            state, hist = training.fit(epoch, state, orc.params, data, k_fit,
                                       oracle_lib.train_epochs(ocfg, skill), progress=False)
            cands = {"final": state.trainable,
                     **{f"ema{d:g}": ema_results(state, decays)[d] for d in decays}}
            row = {"skill": skill, "key": kname, "episode_seed": ep_seed,
                   "episodes": args.episodes, "final_nll": round(hist[-1]["nll"], 4)}
            for name, params in cands.items():
                res = runner.rollout(agent.make_agent(pc, ocfg.replan_every), env, key_ep,
                                     args.episodes, episodes=eps,
                                     params=agent.agent_params(orc.params, params), context=ctx)
                row[name] = float(np.mean(np.asarray(res.success)))
            row["seconds"] = round(time.perf_counter() - t0, 1)
            line = json.dumps(row)
            print(line, flush=True)
            if args.out_json:
                with open(args.out_json, "a") as f:
                    f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
