"""Wall time of one skill's LoRA at the default data size and training settings (issue 5).

    python benchmarks/lora_fit.py --base runs/base --demos data/demos800 --skills S6 S3 S11
    python benchmarks/lora_fit.py --skills all --repeats 3   # every stream skill, 3 fits each

For each skill: the oracle's LoRA fit (`sc_jax.oracle.Oracle.adapter`, retrained into a
temporary directory) on the first 800 demonstrations of a Franka skill / 100 of a UR5 skill
(the `paper` preset's data, `train.DataConfig`) with SPEC §7's optimisation (Adam lr 1e-4,
4 epochs, batch 128; `training.TrainConfig`), timed from the demonstrations on disk to the
trained adapter: building the samples, moving them to the device, compiling (if not cached)
and the epochs. The same-run baseline is the steady-state rate of those epochs: `steady_s` =
samples × epochs ÷ (samples/s of the epochs after the first), so `overhead_s` = total −
steady is what data preparation and the compile add.

The floor beside each fit: XLA's FLOP count of the fit's loss and gradient per sample
(`train_throughput.step_flops`, on a minibatch of the fit's own sample set, so with its object
slots) times samples × epochs, divided by the machine's f32 matmul rate measured in the same
run (2048³ on every host device, `train_throughput.matmul_gflops`): `floor_s` is the fit's
time if every FLOP ran at that rate, and `floor_s / steady_s` the share of that rate the
epochs reach. A target below `floor_s` is out of reach for this model on this machine
whatever the code does short of computing less.

`--xla-option NAME=VALUE` compiles the training epoch with that XLA option (only that
program; e.g. `xla_cpu_use_fusion_emitters=true`): a candidate measured against the default
in another run of this script. Its adapters differ from the default's at rounding level and
beyond (the final NLL shows it), so it is not what the oracle and the methods run.

`--repeats N` fits each skill N times in a row (all in this process): the first fit of a
skill compiles its epoch unless the persistent compilation cache (`sc_jax.runtime`) already
holds it, the later ones find it compiled. `total_s` is then the median wall time of the
later fits (those with the epoch compiled), `first_total_s` the first one's, and the epochs'
rate the median over all of them.
Prints one JSON object; a line per fit goes to stderr as it ends.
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
                   help="default: the smallest, a middle and the largest training skill; "
                        "'all': the 16 stream skills")
    p.add_argument("--repeats", type=int, default=1,
                   help="fits per skill: the median of those after the first is reported "
                        "(the first may compile)")
    p.add_argument("--target", type=float, default=60.0, help="seconds per skill (issue 5)")
    p.add_argument("--xla-option", action="append", default=[], metavar="NAME=VALUE",
                   help="an XLA option for the training epoch only (repeatable), e.g. "
                        "xla_cpu_use_fusion_emitters=true: a candidate, not what the oracle "
                        "and the methods run")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error(f"--repeats must be ≥ 1, got {args.repeats}")
    xla_options = {}
    for opt_arg in args.xla_option:
        name, sep, value = opt_arg.partition("=")
        if not sep or not name.startswith("xla_"):
            p.error(f"--xla-option takes NAME=VALUE with an xla_… name, got {opt_arg!r}")
        xla_options[name] = {"true": True, "false": False}.get(value.lower(), value)

    from sc_jax import runtime

    runtime.configure()
    import jax
    import jax.numpy as jnp
    from train_throughput import matmul_gflops, step_flops  # this script's folder

    import tasks
    import train as train_mod
    from sc_jax import oracle as oracle_lib
    from sc_jax import policy as policy_lib
    from sc_jax import training
    from sc_jax.training import TrainConfig
    from tasks import dataset

    data, opt = train_mod.DataConfig(), TrainConfig()
    if args.skills == ["all"]:
        args.skills = list(train_mod.STREAM)
    for s in args.skills:
        tasks.info(s)  # an unknown skill fails before any work
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = oracle_lib.config_for(data, opt, base=args.base, demos=args.demos, out=tmp,
                                    report=str(Path(tmp) / "r.md"), retrain=True,
                                    progress=False)
        orc = oracle_lib.Oracle(cfg)
        if xla_options:  # the same epoch, compiled with the options
            orc.epoch = training.make_train_epoch(orc.loss, orc.opt, cfg.batch_size,
                                                  mesh=training.host_mesh(),
                                                  compiler_options=xla_options)
        for s in args.skills:
            walls, epochs = [], []
            for i in range(args.repeats):
                t0 = time.perf_counter()
                _, rec = orc.adapter(s, seed=0)
                walls.append(round(time.perf_counter() - t0, 1))
                epochs.append(rec["epoch_seconds"])
                print(json.dumps({"skill": s, "fit": i, "total_s": walls[-1],
                                  "epoch_s": rec["epoch_seconds"],
                                  "final_nll": rec["final"].get("nll")}),
                      file=sys.stderr, flush=True)
            # The epochs after each fit's first: none of them compiles.
            later = [t for e in epochs for t in (e[1:] or e)]
            rate = rec["samples"] / statistics.median(later)
            steady = rec["samples"] * cfg.epochs / rate
            total = statistics.median(walls[1:] or walls)  # the fits with the epoch compiled
            rows[s] = {"samples": rec["samples"], "total_s": round(total, 1),
                       "first_total_s": walls[0], "fits_s": walls,
                       "epoch_s": epochs[0] if args.repeats == 1 else epochs,
                       "steady_samples_per_s": round(rate),
                       "steady_s": round(steady, 1), "overhead_s": round(total - steady, 1),
                       "final_nll": rec["final"].get("nll")}
        # FLOPs per sample of the fit's own step (after the timed fits: its compile is not in
        # their seconds).
        adapters = policy_lib.init_adapters(jax.random.key(0), orc.policy, cfg.rank)
        for s in args.skills:
            fit_set, _, _ = orc.training_set(dataset.load(cfg.demos, s), seed=0)
            rows[s]["slots"] = int(fit_set.objects.shape[1])
            rows[s]["step_flops_per_sample"] = step_flops(
                orc.loss, adapters, orc.params,
                training.gather(fit_set, jnp.arange(cfg.batch_size)), cfg.batch_size)
    rate = matmul_gflops()["all_devices"]
    for r in rows.values():
        r["floor_s"] = round(r["samples"] * cfg.epochs * r["step_flops_per_sample"]
                             / (rate * 1e9), 1)
        r["floor_over_steady"] = round(r["floor_s"] / r["steady_s"], 3)
    totals = [r["total_s"] for r in rows.values()]
    print(json.dumps({
        "machine": runtime.machine(),
        "config": {"sim_episodes": data.sim_episodes, "real_episodes": data.real_episodes,
                   "epochs": opt.epochs, "lr": opt.lr, "batch_size": opt.batch_size},
        "repeats": args.repeats, "xla_options": xla_options,
        "skills": rows, "median_total_s": statistics.median(totals), "max_total_s": max(totals),
        "target_s": args.target, "met": max(totals) <= args.target,
        "over_target": [s for s, r in rows.items() if r["total_s"] > args.target],
        "matmul_gflops": round(rate, 1),
        "target_below_floor": [s for s, r in rows.items() if r["floor_s"] > args.target],
        "note": "2 shared CPU cores: absolute seconds drift with other load; steady_s is the "
                "same run's epoch rate"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
