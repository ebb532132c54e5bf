"""Where a LoRA training epoch spends its time, by XLA operation kind (the profiler's view).

    python benchmarks/train_profile.py [--preset default] [--batch 128] [--top 12]

Runs the oracle's / SkillsCrafter's LoRA epoch (`training.bc_loss`, rank 8, Adam, the minibatch
sharded over the host devices) on the synthetic samples of `train_throughput.py`, once to
compile and warm up and once under `jax.profiler.trace`, then reads the trace and prints one
JSON object:
- `epoch_s`: wall seconds of the profiled epoch;
- `device_ms`: the summed duration of the leaf XLA operations over all devices (2 devices
  side by side: about twice `epoch_s` when both are busy);
- `kinds`: per operation kind (an HLO name without its numeric suffix: `dot`, `ynn_fusion`,
  `all-reduce`, …), its milliseconds, share of `device_ms` and count, the `top` largest;
- `all_reduces`: the collectives of the compiled epoch (`all-reduce` instructions and the
  number of arrays each reduces).

Control-flow and executor wrappers (`while`, `conditional`, `ThunkExecutor::…`, Python frames)
are left out: they contain the leaves. What it showed (`reports/train_profile.json`): the
per-step gradient all-reduce is one instruction over a tuple of 53 arrays, which XLA:CPU
reduces one array at a time (a `Rendezvous` each): with those rendezvous 17% of the device
time on an idle machine (`all-reduce` 11%, `Rendezvous` 6%; 9% with another job running).
Differentiating a raveled adapter vector
(`jax.flatten_util.ravel_pytree`) or `optax.flatten` left that instruction as it was (the
partitioner reduces each gradient where its dot makes it) and ran 0.92–0.94× as fast.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import re
import tempfile
import time

import jax

from sc_jax import runtime, training

WRAPPERS = ("ThunkExecutor", "ThreadpoolListener", "Wait", "$", "conditional", "while", "call",
            "PjitFunction", "end: ")


def op_kinds(trace: dict) -> tuple[collections.Counter, collections.Counter]:
    """Summed duration (µs) and count per operation kind of a Chrome-format trace."""
    dur, count = collections.Counter(), collections.Counter()
    for e in trace["traceEvents"]:
        name = e.get("name", "")
        if e.get("ph") != "X" or name.startswith(WRAPPERS):
            continue
        kind = re.sub(r"\.\d+$", "", name)
        dur[kind] += e.get("dur", 0.0)
        count[kind] += 1
    return dur, count


def main() -> None:
    runtime.configure()
    from train_throughput import lora_problem, problem_parser  # this script's folder

    ap = problem_parser(__doc__)
    ap.add_argument("--top", type=int, default=12)
    args = ap.parse_args()
    cfg, data, params, adapters, opt = lora_problem(args.preset, nonzero=False)
    epoch = training.make_train_epoch(training.bc_loss(cfg), opt, args.batch,
                                      mesh=training.host_mesh(), donate=False)
    state = training.init_state(adapters, opt)
    exe = epoch.lower(state, params, data, jax.random.key(0)).compile()
    jax.block_until_ready(exe(state, params, data, jax.random.key(0)))
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            t0 = time.perf_counter()
            jax.block_until_ready(exe(state, params, data, jax.random.key(1)))
            epoch_s = time.perf_counter() - t0
        files = glob.glob(f"{tmp}/**/*.trace.json.gz", recursive=True)
        if not files:
            raise SystemExit("the profiler wrote no trace.json.gz")
        with gzip.open(files[-1]) as f:
            trace = json.load(f)
    dur, count = op_kinds(trace)
    total = sum(dur.values())
    reduces = re.findall(r"all-reduce(?:\.\d+)? = (\([^)]*\)|\S+) all-reduce", exe.as_text())
    print(json.dumps({
        "machine": runtime.machine(),
        "preset": args.preset, "batch": args.batch, "devices": len(jax.local_devices()),
        "samples": int(data.capacity), "epoch_s": round(epoch_s, 3),
        "device_ms": round(total / 1e3, 1),
        "kinds": {k: {"ms": round(v / 1e3, 1), "share": round(v / total, 4), "count": count[k]}
                  for k, v in dur.most_common(args.top)},
        "all_reduces": [{"arrays": r.count("f32[") + r.count("s32[")} for r in reduces],
        "note": "2 shared CPU cores: shares within this run are meaningful, absolute times "
                "drift with the other processes' load",
    }, indent=1))


if __name__ == "__main__":
    main()
