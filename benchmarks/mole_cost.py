"""What a stage epoch of each mixture-of-LoRA-experts baseline costs against Seq-FT's LoRA.

    python benchmarks/mole_cost.py [--rows 4096] [--slots 4] [--repeats 5]

The four layouts of `sc_jax.methods.mole` (Dense MoLE, Sparse MoLE, MoLA, HydraLoRA),
BranchLoRA's first stage (`sc_jax.methods.branchlora`: its own loss, training the shared A, the
branches and router 1) and the plain rank-8 LoRA of Seq-FT (the baseline, measured in the same
run), each trained on the same
synthetic samples (`train_throughput.synthetic_samples`, 4 objects per sample) with the
`demo` preset's optimisation (Adam 1e-3, batch 32, weight EMA 0.99) and the methods' compiled
stage epochs (`training.stage_epoch`). Each epoch is compiled and run once,
then timed `--repeats` times interleaved (LoRA, Dense, Sparse, MoLA, Hydra, Branch, LoRA, …).

Prints one JSON object: per variant the median seconds per epoch, its ratio to the LoRA's
median, the trainable parameter count and the ratio of XLA's FLOPs per epoch to the LoRA's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from sc_jax import runtime  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=4096, help="samples per epoch (default 4096)")
    ap.add_argument("--slots", type=int, default=4, help="object slots (default 4)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    runtime.configure()
    import jax
    import numpy as np
    from train_throughput import demo_stage_problem

    from sc_jax import policy as policy_lib
    from sc_jax import training
    from sc_jax.methods import branchlora as bl
    from sc_jax.methods import mole

    pc, data, params, tc = demo_stage_problem(args.rows, args.slots)
    epoch = training.stage_epoch(training.bc_loss(pc), tc)
    layouts = mole.variants(pc.num_layers)
    trees = {"lora": policy_lib.init_adapters(jax.random.key(1), pc)}
    trees.update({n: mole.init_routed_adapters(jax.random.key(1), pc, layouts[n])
                  for n in mole.VARIANTS})
    # BranchLoRA's stage 1: its own loss over the branches, the shared A and router 1
    branch = bl.init_branch_adapters(jax.random.key(1), pc)

    def part(f):
        return jax.tree.map(lambda l: getattr(l, f), branch, is_leaf=bl._is_routed)

    trees["branchlora"] = {"B": part("B"), "router": bl.fresh_router(jax.random.key(2), branch),
                           "A": part("A")}
    masks = jax.tree.map(lambda l: np.zeros((bl.BRANCHES,), np.float32), branch,
                         is_leaf=bl._is_routed)
    epochs = {n: epoch for n in trees}
    epochs["branchlora"] = bl._epoch_fn(pc, tc)
    frozen = {n: params for n in trees}
    frozen["branchlora"] = {"base": params, "mask": masks}
    states, times, flops = {}, {n: [] for n in trees}, {}
    for name, tree in trees.items():
        state = training.init_state(tree, training.make_optimizer(tc))
        ep, fz = epochs[name], frozen[name]
        cost = ep.lower(state, fz, data, jax.random.key(2)).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        flops[name] = float(cost.get("flops", float("nan")))
        state, _ = ep(state, fz, data, jax.random.key(2))
        states[name] = jax.block_until_ready(state)
    for i in range(args.repeats):
        for name in trees:
            t = time.perf_counter()
            states[name], _ = epochs[name](states[name], frozen[name], data,
                                           jax.random.key(3 + i))
            jax.block_until_ready(states[name])
            times[name].append(time.perf_counter() - t)
    base = float(np.median(times["lora"]))
    out = {"rows": args.rows, "slots": args.slots, "batch": 32, "repeats": args.repeats,
           "machine": runtime.machine(), "variants": {}}
    for name, tree in trees.items():
        med = float(np.median(times[name]))
        out["variants"][name] = {
            "median_s": round(med, 4), "ratio_to_lora": round(med / base, 3),
            "seconds": [round(t, 4) for t in times[name]],
            "parameters": int(sum(np.size(x) for x in jax.tree.leaves(tree))),
            "flops_ratio_to_lora": round(flops[name] / flops["lora"], 3)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
