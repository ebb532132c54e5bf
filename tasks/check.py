"""Expert, zero-action, random and wrong-variation success per skill.

    python -m tasks.check --episodes 512 [--json] [--skill S5 S13]

`wrong_variation`: the expert acts for a different variation of the same skill than the one the
episode asks for (the red doll when the blue one is named); a skill whose success depends on
its words has this near 0. With `--json`, one JSON object per skill per line with the keys
`skill`, `expert`, `zero`, `random`, `wrong_variation` (rates) and `episodes`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def check_skill(env, episodes: int, seed: int = 0) -> dict:
    """The four success rates of one skill over `episodes` episodes each."""
    import jax
    import jax.numpy as jnp

    from tasks import runner

    policy = runner.scripted_policy(env)
    key = jax.random.key(seed)
    out = {"skill": env.skill_id, "name": env.name, "episodes": episodes}
    nv = env.num_variations
    t0 = time.time()
    for label, mode in (("expert", runner.EXPERT), ("zero", runner.ZERO),
                        ("random", runner.RANDOM), ("wrong_variation", runner.EXPERT)):
        key, k = jax.random.split(key)
        ep = runner.sample_episodes(env, k, episodes, split="all")
        acting = ep.variation
        if label == "wrong_variation":
            shift = np.random.default_rng(seed).integers(1, nv, size=episodes) if nv > 1 else 0
            acting = (ep.variation + shift) % nv
        ctx = {"variation": jnp.asarray(acting, jnp.int32),
               "mode": jnp.full((episodes,), mode, jnp.int32)}
        res = runner.rollout(policy, env, k, episodes, env.max_episode_steps, episodes=ep,
                             context=ctx)
        out[label] = float(np.mean(res.success))
        if label == "expert":
            out["expert_mean_length"] = float(np.mean(res.length[res.success])) if \
                res.success.any() else None
            out["nan"] = float(np.mean(res.nan))
    out["seconds"] = round(time.time() - t0, 1)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tasks.check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=512)
    p.add_argument("--skill", nargs="+", help="only these skills (default: all 18)")
    p.add_argument("--json", action="store_true", help="one JSON object per skill per line")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    from sc_jax import runtime

    runtime.configure()
    import tasks

    try:
        skills = ([tasks.info(s).skill_id for s in args.skill] if args.skill
                  else [s.skill_id for s in tasks.SKILLS])
    except KeyError as err:
        p.error(str(err.args[0]))
    if not args.json:
        print(f"{'skill':<5} {'name':<16} {'expert':>7} {'zero':>6} {'random':>7} "
              f"{'wrong':>6} {'len':>5} {'s':>6}")
    for s in skills:
        r = check_skill(tasks.make(s), args.episodes, args.seed)
        if args.json:
            print(json.dumps(r), flush=True)
        else:
            ln = r["expert_mean_length"]
            print(f"{r['skill']:<5} {r['name']:<16} {r['expert']:7.3f} {r['zero']:6.3f} "
                  f"{r['random']:7.3f} {r['wrong_variation']:6.3f} "
                  f"{ln if ln is None else round(ln):>5} {r['seconds']:6.1f}", flush=True)
        runtime.relieve_map_pressure(where=f"after {s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
