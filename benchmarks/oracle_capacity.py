"""Where is the per-skill oracle lost: in the LoRA's capacity, in generalisation, or closed loop?

    python benchmarks/oracle_capacity.py --skills S2 S3 S8 --seeds 0 --demos data/demos_cap

Issue 5's oracle (a fresh rank-8 LoRA per skill on the frozen base) stays far below the expert
on some skills (S2 slide-block, S8 screw-bulb) at every data size and schedule measured. This
trains, per skill and seed, on exactly the oracle's data, keys and optimisation (the `demo`
preset's: the first 100 Franka / 50 UR5 demonstrations, batch 32, Adam 1e-3, its epochs: 10 when
`reports/oracle_capacity.md` was made, 20 since 2eaa6f2):

  lora8   the oracle's own LoRA (`Oracle.train_adapter`): the baseline, in the same run;
  lora32  a rank-32 LoRA (scale s = α / r kept at the oracle's 2: α = 2r), same init key;
  full    no adapter: every parameter of the base trained from the base (same optimiser);

and measures for each, in eval mode after training:
  - the NLL on the training demonstrations and on held-out demonstrations (the expert's own,
    in new scenes: the demonstrations after the training ones in `--demos`, which must hold
    more than the oracle's 100 / 50), with the NLL floor of each set (the entropy of the soft
    labels: a predictor that puts exactly the label distribution on every token scores it), so
    `excess = NLL − floor` is the model's own error (a KL divergence, ≥ 0);
  - the open-loop error of the executed action (the mean-decoded a_t, as the agent executes it
    with `replan_every = 1`) against the expert's, mean |Δ| over the 4 arm dimensions in action
    units ([-1, 1]), and the share of wrong gripper signs;
  - closed-loop success over `--episodes` held-out-phrasing episodes (the oracle's episodes of
    that seed, for every variant).

A low training excess with a high held-out one is overfitting; low on both with a low success
is the closed loop (compounding error, states the expert never visits); high on the training
set for the LoRA but low for `full` is the adapter's capacity. Prints one JSON line per
(skill, variant, seed), then a summary JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VARIANTS = ("lora8", "lora32", "full")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--skills", nargs="+", default=["S2", "S3", "S8"])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--demos", default="data/demos_cap",
                    help="dataset root with more demonstrations per skill than the oracle trains "
                         "on (e.g. `python -m tasks.generate --skill S2 --episodes 150 --out "
                         "data/demos_cap`); the rest are the held-out set")
    ap.add_argument("--out", default=None, help="also write the summary and rows (JSON) here")
    args = ap.parse_args()
    if "lora8" not in args.variants:
        ap.error("--variants must include lora8 (the baseline)")

    from sc_jax import runtime

    runtime.configure()
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    import tasks
    import train
    from sc_jax import policy as policy_lib
    from sc_jax import training
    from sc_jax.oracle import Oracle, config_for, episode_key, train_episodes, train_epochs
    from tasks import dataset, runner

    cfg = dataclasses.replace(train.presets()["demo"][1], stream=tuple(args.skills),
                              progress=False)
    train.ensure_base(cfg, train.Log(Path("/dev/null")))
    runtime.release_compiled()
    t = cfg.train
    ocfg = config_for(cfg.data, t, base=cfg.pretrain.out, demos=args.demos, progress=False)
    o = Oracle(ocfg)
    mesh = training.host_mesh()

    # One compiled epoch and evaluation per variant (the oracle's own for lora8).
    wide = dataclasses.replace(o.policy, lora_rank=32, lora_alpha=2.0 * 32)
    assert wide.lora_scale == o.policy.lora_scale
    policies = {"lora8": o.policy, "lora32": wide, "full": o.policy}
    losses = {"lora8": o.loss, "lora32": training.bc_loss(wide, train="adapters"),
              "full": training.bc_loss(o.policy, train="base")}
    epochs = {v: (o.epoch if v == "lora8" else
                  training.make_train_epoch(losses[v], optax.adam(t.lr), t.batch_size, mesh=mesh))
              for v in args.variants}

    def probe(policy, train_what):
        """Eval-mode metrics of a sample set: NLL, its label-entropy floor, a_t's errors."""
        def metrics(trainable, frozen, batch, key):
            params, adapters = (frozen, trainable) if train_what == "adapters" else (trainable,
                                                                                     None)
            logits, _ = policy_lib.apply(params, adapters, None, batch.obs, batch.instruction,
                                         config=policy)
            nll = policy_lib.batch_nll(logits, batch.actions, batch.valid, policy)
            q = policy_lib.soft_labels(batch.actions, policy.num_bins, policy.label_sigma)
            ent = -jnp.sum(jnp.where(q > 0, q * jnp.log(jnp.where(q > 0, q, 1.0)), 0.0), -1)
            w = batch.valid.astype(ent.dtype)  # [B, z]; floor reduced as `action_nll` reduces
            floor = jnp.sum(ent * w[..., None], (1, 2)) / (5 * jnp.maximum(w.sum(1), 1.0))
            a0 = policy_lib.decode_logits(logits, policy.decode)[:, 0]  # executed: step t
            err = jnp.mean(jnp.abs(a0[:, :4] - batch.actions[:, 0, :4]), -1)
            grip = (a0[:, 4] > 0) != (batch.actions[:, 0, 4] > 0)
            m = {"nll": nll, "floor": floor, "arm_mae": err, "grip_wrong": grip}
            return 0.0, {k: training.weighted_mean(v.astype(jnp.float32), batch.weight)
                         for k, v in m.items()}
        return training.make_evaluate(metrics)

    probes = {v: probe(policies[v], "base" if v == "full" else "adapters")
              for v in args.variants}

    rows = []
    for skill in args.skills:
        env = tasks.make(skill)
        demos = dataset.load(args.demos, skill)
        n = train_episodes(ocfg, skill)
        if demos.num_episodes <= n:
            raise SystemExit(f"{skill}: {demos.num_episodes} demonstrations in {args.demos}, "
                             f"need more than the {n} the oracle trains on")
        held = dataset.select_episodes(demos, np.arange(demos.num_episodes) >= n)
        held_set = training.to_device(training.host_samples([held], o.encoder, o.policy.chunk))
        for seed in args.seeds:
            ek = episode_key(seed, skill)
            eps = runner.sample_episodes(env, ek, args.episodes, "test")
            ctx = o.context(env, eps)
            train_set, k_init, k_fit = o.training_set(demos, seed)
            for v in args.variants:
                t0 = time.time()
                frozen = None if v == "full" else o.params  # what the loss does not train
                if v == "lora8":
                    trainable, record = o.train_adapter(demos, seed)
                    final_nll = record["final"]["nll"]
                else:
                    trainable = (jax.tree.map(jnp.copy, o.params) if v == "full" else
                                 policy_lib.init_adapters(k_init, wide, 32))
                    state = training.init_state(trainable, optax.adam(t.lr))
                    state, hist = training.fit(epochs[v], state, frozen, train_set, k_fit,
                                               train_epochs(ocfg, skill), progress=False)
                    trainable, final_nll = state.trainable, hist[-1]["nll"]
                train_s = time.time() - t0
                sets = {"train": train_set, "held_out": held_set}
                probed = {name: {k: float(x) for k, x in probes[v](
                    trainable, frozen, data, jax.random.key(0)).items()}
                    for name, data in sets.items()}
                if v == "full":
                    res = o.rollout(env, ek, eps, None, ctx, base=trainable)
                else:
                    res = o.rollout(env, ek, eps, trainable, ctx, policy=policies[v])
                row = {"skill": skill, "variant": v, "seed": seed,
                       "success": float(np.mean(res.success)),
                       "final_train_nll": round(final_nll, 4),
                       **{f"{name}_{k}": round(x, 4) for name, p in probed.items()
                          for k, x in p.items()},
                       **{f"{name}_excess": round(p["nll"] - p["floor"], 4)
                          for name, p in probed.items()},
                       "train_samples": int(train_set.count), "held_samples": int(held_set.count),
                       "train_s": round(train_s, 1), "total_s": round(time.time() - t0, 1)}
                rows.append(row)
                print(json.dumps(row), flush=True)
        runtime.relieve_map_pressure(where=f"after {skill}")

    keys = ("success", "train_excess", "held_out_excess", "train_arm_mae", "held_out_arm_mae",
            "held_out_grip_wrong")
    per = {s: {v: {k: float(np.mean([r[k] for r in rows if r["skill"] == s and r["variant"] == v]))
                   for k in keys} for v in args.variants} for s in args.skills}
    summary = {"skills": args.skills, "seeds": args.seeds, "episodes": args.episodes,
               "lr": t.lr, "epochs": t.epochs, "batch_size": t.batch_size,
               "train_episodes": {s: train_episodes(ocfg, s) for s in args.skills},
               "success_mean": {v: float(np.mean([per[s][v]["success"] for s in args.skills]))
                                for v in args.variants},
               "per_skill": per, "machine": runtime.machine(), "code": runtime.code_version()}
    print(json.dumps(summary))
    if args.out:
        Path(args.out).write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
