"""Wall time of one skill's LoRA at the default data size and training settings (issue 5).

    python benchmarks/lora_fit.py --base runs/base --demos data/demos800 --skills S6 S3 S11

For each skill: the oracle's LoRA fit (`sc_jax.oracle.Oracle.adapter`, retrained into a
temporary directory) on the first 800 demonstrations of a Franka skill / 100 of a UR5 skill
(the `paper` preset's data, `train.DataConfig`) with SPEC §7's optimisation (Adam lr 1e-4,
4 epochs, batch 128; `training.TrainConfig`), timed from the demonstrations on disk to the
trained adapter: building the samples, moving them to the device, compiling (if not cached)
and the epochs. The same-run baseline is the steady-state rate of those epochs: `steady_s` =
samples × epochs ÷ (samples/s of the epochs after the first), so `overhead_s` = total −
steady is what data preparation and the compile add. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--base", default="runs/base", help="pretrained base (sc_jax.pretrain)")
    p.add_argument("--demos", default="data/demos800", help="dataset root (tasks.dataset)")
    p.add_argument("--skills", nargs="+", default=["S6", "S3", "S11"],
                   help="default: the smallest, a middle and the largest training skill")
    p.add_argument("--target", type=float, default=60.0, help="seconds per skill (issue 5)")
    args = p.parse_args(argv)

    from sc_jax import runtime

    runtime.configure()
    import tasks
    import train as train_mod
    from sc_jax import oracle as oracle_lib
    from sc_jax.training import TrainConfig

    data, opt = train_mod.DataConfig(), TrainConfig()
    for s in args.skills:
        tasks.info(s)  # an unknown skill fails before any work
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = oracle_lib.config_for(data, opt, base=args.base, demos=args.demos, out=tmp,
                                    report=str(Path(tmp) / "r.md"), retrain=True,
                                    progress=False)
        orc = oracle_lib.Oracle(cfg)
        for s in args.skills:
            t0 = time.perf_counter()
            _, rec = orc.adapter(s, seed=0)
            total = time.perf_counter() - t0
            later = rec["epoch_seconds"][1:] or rec["epoch_seconds"]
            rate = rec["samples"] / statistics.median(later)
            steady = rec["samples"] * cfg.epochs / rate
            rows[s] = {"samples": rec["samples"], "total_s": round(total, 1),
                       "epoch_s": rec["epoch_seconds"], "steady_samples_per_s": round(rate),
                       "steady_s": round(steady, 1), "overhead_s": round(total - steady, 1),
                       "final_nll": rec["final"].get("nll")}
            print(json.dumps({"skill": s, **rows[s]}), file=sys.stderr, flush=True)
    totals = [r["total_s"] for r in rows.values()]
    print(json.dumps({
        "machine": runtime.machine(),
        "config": {"sim_episodes": data.sim_episodes, "real_episodes": data.real_episodes,
                   "epochs": opt.epochs, "lr": opt.lr, "batch_size": opt.batch_size},
        "skills": rows, "median_total_s": statistics.median(totals), "max_total_s": max(totals),
        "target_s": args.target, "met": max(totals) <= args.target,
        "note": "2 shared CPU cores: absolute seconds drift with other load; steady_s is the "
                "same run's epoch rate"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
