"""DAgger for the per-skill oracle: the scripted expert labels the states the LoRA policy visits.

    python benchmarks/dagger_oracle.py --skills S3 S13 S2 S8 --iterations 2 --collect 50
    python benchmarks/dagger_oracle.py --skills S3 S13 --beta 0.5 --keep success
    python benchmarks/dagger_oracle.py --skills S3 S13 --labels first

`benchmarks/oracle_capacity.py` found the oracle's gap to the expert in the closed loop, not in
the LoRA's capacity: more capacity fits the demonstrations better and does not succeed more
often. The remedy it points to is DAgger (Ross, Gordon & Bagnell 2011): run the learner, have
the expert label the states the learner reaches, train on the aggregate. Per skill and seed,
at the `demo` preset's data size and optimisation (the first 100 Franka / 50 UR5
demonstrations of `data/demos`, batch 32, Adam 1e-3, the preset's epochs: 10 when its report
was made, 20 since 2eaa6f2; `--epochs 10` reproduces it):

  iteration 0  the oracle itself (`Oracle.train_adapter`): the baseline, in the same run;
  iteration k  `--collect` episodes (training phrasings, new scenes) of iteration k−1's policy,
               every step labelled by the expert (`tasks.runner.relabelled`: the learner's
               action is executed, the expert's recorded; the expert's phase machine advances
               on the learner's states); with `--beta b` each step executes the expert's
               action instead with probability b**k (Ross et al.'s mixture, β_k = b^k; the
               default b = 0 is pure DAgger); `--keep all` keeps every collected episode,
               `--keep success` only those that succeeded. A fresh LoRA (the oracle's init key
               and minibatch key) is trained for the same epochs on the demonstrations plus
               every collected set so far. The policy predicts a chunk of z actions and an
               end-effector trace; on a collected state only the first action is the expert's
               answer there (the later ones are its labels at states the learner reached, the
               trace is the learner's path): `--labels all` trains on them as on a
               demonstration, `--labels first` masks the rest of the chunk and the trace of
               the collected rows (`valid[:, 1:]`, `trace_valid` = 0).

Each iteration's policy is evaluated closed loop on the oracle's evaluation episodes of that
seed (held-out phrasings, `--episodes`, the same for every iteration). Prints one JSON line per
(skill, seed, iteration), then a summary JSON object (`--out` also writes it with the rows).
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
    ap.add_argument("--skills", nargs="+", default=["S3", "S13", "S2", "S8"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--iterations", type=int, default=2, help="DAgger rounds after the oracle")
    ap.add_argument("--collect", type=int, default=50,
                    help="learner episodes labelled by the expert per round")
    ap.add_argument("--episodes", type=int, default=200, help="evaluation episodes")
    ap.add_argument("--beta", type=float, default=0.0,
                    help="mixture base b: round k executes the expert's action with prob. b**k")
    ap.add_argument("--keep", choices=("all", "success"), default="all",
                    help="which collected episodes join the training set")
    ap.add_argument("--labels", choices=("all", "first"), default="all",
                    help="collected rows: train on the whole chunk and trace, or the first action")
    ap.add_argument("--out", default=None, help="also write the summary and rows (JSON) here")
    import train

    train.add_oracle_options(ap)
    args = ap.parse_args()
    train.check_oracle_options(ap, args)
    if args.iterations < 1 or args.collect < 1 or args.episodes < 1:
        ap.error("--iterations, --collect and --episodes must be positive")
    if not 0.0 <= args.beta <= 1.0:
        ap.error(f"--beta must lie in [0, 1], got {args.beta}")

    from sc_jax import runtime

    runtime.configure()
    import jax
    import jax.numpy as jnp
    import numpy as np

    import tasks
    from sc_jax import agent, training
    from sc_jax import policy as policy_lib
    from sc_jax.oracle import episode_key, train_epochs
    from tasks import dataset, runner

    # The demo's training sets.
    o, cfg, demos_all = train.demo_oracle(args.skills, **train.oracle_overrides(args))
    ocfg = o.cfg
    learner = agent.make_agent(o.policy, ocfg.replan_every)

    def collected_demos(env, eps, res, keep) -> dataset.Demos:
        rows, lens = dataset.from_trajectories(res.trajectory, res.length, keep)
        start = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
        return dataset.Demos(
            skill_id=env.skill_id, meta={"embodiment": env.embodiment.name},
            proprio=rows["proprio"], objects=rows["objects"], mask=rows["mask"],
            action=rows["action"], episode_start=start, episode_length=lens,
            variation=np.asarray(eps.variation)[keep],
            instruction=[t for t, k in zip(eps.instruction, keep, strict=True) if k])

    rows = []
    for skill in args.skills:
        env = tasks.make(skill)
        demos = demos_all[skill]
        labeller = runner.relabelled(learner, runner.expert_policy(env))
        for seed in args.seeds:
            ek = episode_key(seed, skill)
            eps = runner.sample_episodes(env, ek, args.episodes, "test")
            ctx = o.context(env, eps)
            _, k_init, k_fit = o.training_set(demos, seed)
            sets = [demos]
            adapters = None
            for it in range(args.iterations + 1):
                t0 = time.time()
                collect = {}
                if it == 0:
                    adapters, record = o.train_adapter(demos, seed)
                    samples, final_nll = record["samples"], record["final"]["nll"]
                else:
                    ck = jax.random.fold_in(jax.random.key(1000 + seed), 100 * it + int(skill[1:]))
                    ceps = runner.sample_episodes(env, ck, args.collect, "train")
                    cctx = {**o.context(env, ceps), "variation": jnp.asarray(ceps.variation)}
                    beta = args.beta ** it
                    if beta > 0:  # else the unmixed program (no draw)
                        cctx["beta"] = jnp.full((args.collect,), beta, jnp.float32)
                    tc = time.time()
                    res = runner.rollout(labeller, env, ck, args.collect, episodes=ceps,
                                         params=agent.agent_params(o.params, adapters),
                                         context=cctx, record=True)
                    keep = (np.asarray(res.success, bool) if args.keep == "success"
                            else np.ones(args.collect, bool))
                    collect = {"beta": beta, "collect_success": float(np.mean(res.success)),
                               "collect_kept": int(keep.sum())}
                    if keep.any():
                        new = collected_demos(env, ceps, res, keep)
                        sets.append(new)
                        collect["collect_steps"] = int(new.num_steps)
                    collect["collect_s"] = round(time.time() - tc, 1)
                    host = training.host_samples(sets, o.encoder, o.policy.chunk)
                    if args.labels == "first":  # rows after the demonstrations' are collected
                        host["valid"][demos.num_steps:, 1:] = 0.0
                        host["trace_valid"][demos.num_steps:] = 0.0
                    data = training.to_device(host)
                    state = training.init_state(
                        policy_lib.init_adapters(k_init, o.policy, ocfg.rank), o.opt)
                    state, hist = training.fit(o.epoch, state, o.params, data, k_fit,
                                               train_epochs(ocfg, skill), progress=False)
                    adapters, samples = state.trainable, int(data.count)
                    final_nll = hist[-1]["nll"]
                train_s = time.time() - t0
                res = o.rollout(env, ek, eps, adapters, ctx)
                row = {"skill": skill, "seed": seed, "iteration": it,
                       "success": float(np.mean(res.success)), "samples": samples,
                       "final_train_nll": round(float(final_nll), 4), **collect,
                       "train_s": round(train_s, 1), "total_s": round(time.time() - t0, 1)}
                rows.append(row)
                print(json.dumps(row), flush=True)
        runtime.relieve_map_pressure(where=f"after {skill}")

    its = range(args.iterations + 1)
    per = {s: {it: float(np.mean([r["success"] for r in rows
                                  if r["skill"] == s and r["iteration"] == it])) for it in its}
           for s in args.skills}
    summary = {"skills": args.skills, "seeds": args.seeds, "iterations": args.iterations,
               "collect": args.collect, "beta": args.beta, "keep": args.keep,
               "labels": args.labels,
               "episodes": args.episodes, "lr": cfg.train.lr,
               "epochs": cfg.train.epochs, "batch_size": cfg.train.batch_size,
               "success": per,
               "success_mean": {it: float(np.mean([per[s][it] for s in args.skills]))
                                for it in its}}
    train.report_summary(summary, rows, args.out)


if __name__ == "__main__":
    main()
