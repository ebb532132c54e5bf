"""A stage epoch with the minibatch sharded over the host devices, on one device, and
unsharded on inputs replicated over every device (what `train.shard = False` ran until
`training.on_one_device`).

    python benchmarks/shard_epoch.py [--rows 4096] [--slots 4] [--batch 32] [--repeats 5]

Seq-FT's epoch (`training.stage_epoch` of `training.bc_loss`, Adam 1e-3, weight EMA 0.99, the
`demo` preset's batch 32) on synthetic samples (`train_throughput.synthetic_samples`), the same
state and keys for the three; each compiled and run once, then timed `--repeats` times
interleaved. Prints one JSON object: per variant the median seconds per epoch and its ratio to
the sharded epoch's (the default, measured in the same run).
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
    ap.add_argument("--rows", type=int, default=4096)
    ap.add_argument("--slots", type=int, default=4)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    runtime.configure()
    import dataclasses

    import jax
    import numpy as np
    from train_throughput import demo_stage_problem

    from sc_jax import policy as policy_lib
    from sc_jax import training

    pc, data, params, sharded = demo_stage_problem(args.rows, args.slots, args.batch)
    unsharded = dataclasses.replace(sharded, shard=False)
    loss = training.bc_loss(pc)
    epochs = {
        "sharded": training.stage_epoch(loss, sharded),
        "one_device": training.stage_epoch(loss, unsharded),
        "replicated": training.make_train_epoch(loss, training.make_optimizer(unsharded),
                                                args.batch),
    }
    states, times = {}, {n: [] for n in epochs}
    for name, epoch in epochs.items():
        state = training.init_state(policy_lib.init_adapters(jax.random.key(1), pc),
                                    training.make_optimizer(sharded))
        state, _ = epoch(state, params, data, jax.random.key(2))
        states[name] = jax.block_until_ready(state)
    for i in range(args.repeats):
        for name, epoch in epochs.items():
            t = time.perf_counter()
            states[name], _ = epoch(states[name], params, data, jax.random.key(3 + i))
            jax.block_until_ready(states[name])
            times[name].append(time.perf_counter() - t)
    base = float(np.median(times["sharded"]))
    print(json.dumps({
        "rows": args.rows, "slots": args.slots, "batch": args.batch, "repeats": args.repeats,
        "devices": len(jax.local_devices()), "machine": runtime.machine(),
        "variants": {n: {"median_s": round(float(np.median(t)), 4),
                         "ratio_to_sharded": round(float(np.median(t)) / base, 3),
                         "seconds": [round(x, 4) for x in t]} for n, t in times.items()}},
        indent=1))


if __name__ == "__main__":
    main()
