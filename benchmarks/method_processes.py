"""Stage epochs of two method processes side by side, as `make demo` runs them: the minibatch
sharded over the two host devices against the whole minibatch on one device.

    python benchmarks/method_processes.py [--rows 4096] [--slots 4] [--epochs 6] [--rounds 2]

`train.py demo` learns the stream of SkillsCrafter in its own process and Seq-FT's in a second
one (`--method-processes 2`), each process with the two XLA host devices of `sc_jax.runtime`.
Here two child processes start together, one training SkillsCrafter's stage epoch (Eq. 3:
GGM gates, SOT against 8 earlier skills, `methods.skillscrafter._epoch_fn`) and one Seq-FT's
(`training.bc_loss`), both with the `demo` preset's optimisation (Adam 1e-3, batch 32, weight
EMA 0.99) on the same synthetic samples (`train_throughput.synthetic_samples`); each compiles
and runs one epoch, waits for the other (a file barrier, so that compiles do not overlap the
timed epochs), then times `--epochs` epochs. A round runs the pair once with
`train.shard = True` (the default until 2026-12-25) and once with `False` (`on_one_device`);
`--rounds` rounds alternate the order. A last pass times SkillsCrafter's epoch alone in both
modes (the end of the stream, after Seq-FT's process has finished).

Prints one JSON object: per mode and method the median seconds per epoch over all rounds,
and the one-device / sharded ratios, measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

METHODS = ("skillscrafter", "seqft")
MODES = ("sharded", "one_device")


def _child(method: str, mode: str, rows: int, slots: int, epochs: int, barrier: str,
           peers: int) -> None:
    from sc_jax import runtime

    runtime.configure()
    import jax
    from train_throughput import demo_stage_problem

    from sc_jax import policy as policy_lib
    from sc_jax import training
    from sc_jax.methods import base
    from sc_jax.methods import skillscrafter as sc

    pc, data, params, tc = demo_stage_problem(rows, slots, shard=mode == "sharded")
    if method == "skillscrafter":
        cfg = sc.SkillsCrafterConfig()
        prev = [policy_lib.init_adapters(jax.random.key(10 + i), pc) for i in range(8)]
        frozen = {"base": params,
                  "prev": base.pad_stack(prev, cfg.t_max, base.zero_adapters(pc))}
        trainable = {"adapters": policy_lib.init_adapters(jax.random.key(1), pc),
                     "gates": policy_lib.init_gate_nets(jax.random.key(2), pc,
                                                        cfg.inject_bias)}
        epoch = sc._epoch_fn(pc, cfg, tc)
    else:
        frozen, trainable = params, policy_lib.init_adapters(jax.random.key(1), pc)
        epoch = training.stage_epoch(training.bc_loss(pc), tc)
    state = training.init_state(trainable, training.make_optimizer(tc))
    state, _ = epoch(state, frozen, data, jax.random.key(3))
    jax.block_until_ready(state)
    Path(barrier, f"{method}.ready").touch()
    while len(list(Path(barrier).glob("*.ready"))) < peers:
        time.sleep(0.05)
    times = []
    for i in range(epochs):
        t = time.perf_counter()
        state, _ = epoch(state, frozen, data, jax.random.key(4 + i))
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t)
    print(json.dumps({"method": method, "mode": mode, "seconds": times}))


def _pair(methods: tuple[str, ...], mode: str, args) -> dict[str, list[float]]:
    with tempfile.TemporaryDirectory() as barrier:
        procs = [subprocess.Popen(
            [sys.executable, __file__, "--child", m, mode, str(args.rows), str(args.slots),
             str(args.epochs), barrier, str(len(methods))],
            stdout=subprocess.PIPE, text=True) for m in methods]
        out = {}
        for p in procs:
            stdout, _ = p.communicate()
            if p.returncode:
                raise SystemExit(f"a child failed (exit {p.returncode})")
            r = json.loads(stdout.strip().splitlines()[-1])
            out[r["method"]] = r["seconds"]
    return out


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        m, mode, rows, slots, epochs, barrier, peers = sys.argv[2:9]
        _child(m, mode, int(rows), int(slots), int(epochs), barrier, int(peers))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=4096, help="samples per epoch (default 4096)")
    ap.add_argument("--slots", type=int, default=4, help="object slots (default 4)")
    ap.add_argument("--epochs", type=int, default=6, help="timed epochs per child")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    import numpy as np

    side = {mode: {m: [] for m in METHODS} for mode in MODES}
    alone = {mode: [] for mode in MODES}
    for r in range(args.rounds):
        for mode in (MODES if r % 2 == 0 else MODES[::-1]):
            for m, t in _pair(METHODS, mode, args).items():
                side[mode][m] += t
    for mode in MODES:
        alone[mode] += _pair(("skillscrafter",), mode, args)["skillscrafter"]
    med = {mode: {m: float(np.median(t)) for m, t in side[mode].items()} for mode in MODES}
    alone_med = {mode: float(np.median(t)) for mode, t in alone.items()}
    from sc_jax import runtime

    print(json.dumps({
        "rows": args.rows, "slots": args.slots, "batch": 32, "epochs": args.epochs,
        "rounds": args.rounds, "machine": runtime.machine(),
        "side_by_side": {mode: {m: {"median_s": round(v, 4),
                                    "seconds": [round(x, 4) for x in side[mode][m]]}
                                for m, v in med[mode].items()} for mode in MODES},
        "side_by_side_ratio_one_device_to_sharded": {
            m: round(med["one_device"][m] / med["sharded"][m], 3) for m in METHODS},
        "skillscrafter_alone": {mode: {"median_s": round(v, 4),
                                       "seconds": [round(x, 4) for x in alone[mode]]}
                                for mode, v in alone_med.items()},
        "alone_ratio_one_device_to_sharded": round(
            alone_med["one_device"] / alone_med["sharded"], 3),
        "cpu_count": os.cpu_count()}, indent=1))


if __name__ == "__main__":
    main()
