"""Compile and run time of a skill's two rollouts, the step-wise engine against the fused one.

    python benchmarks/rollout_engine.py [--skills S6 S11 S13] [--episodes 200] [--repeats 3]

`tasks.runner.rollout` drives a rollout step by step from Python through four programs — the
skill's `reset` and `step` (MJX: nearly all of the compile), the policy's `init` and `act` — so
that a skill's scripted-expert rollout (demonstrations) and every agent rollout (evaluation)
share the MJX programs (`engine="steps"`, the default). `engine="fused"` is the earlier
engine, the whole rollout as one `while_loop` program per skill and policy: the baseline,
measured in the same run.

Per engine, a fresh process with its own empty compilation cache runs, per skill, in the
order of `make demo`: the scripted expert recording demonstrations, then a randomly
initialised agent (the default architecture; its rollouts run to the horizon, as most
evaluation episodes do). For each it times the first call (trace + compile + run) and the
median of `--repeats` further calls (run only). The parent checks that both engines give the
same success, lengths and recorded trajectories, and prints one JSON object per (engine,
skill) and a summary whose ratios are against the fused engine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import rollout_timing

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
ENGINES = ("fused", "steps")


def _child(skills: list[str], episodes: int, repeats: int, engine: str, out_dir: str) -> None:
    from sc_jax import runtime

    runtime.configure(cache_dir=os.environ["SC_BENCH_CACHE"])
    import jax

    import tasks

    pc, params = rollout_timing.random_agent()
    for sid in skills:
        env = tasks.make(sid)
        out = {"skill": sid}
        calls = rollout_timing.skill_calls(env, pc, params, episodes, engine)
        arrays = {}
        for name, call in calls.items():
            out[name], res = rollout_timing.time_call(call, repeats)
            arrays[f"{name}/success"] = res.success
            arrays[f"{name}/length"] = res.length
            for k, v in jax.tree_util.tree_leaves_with_path(res.trajectory or {}):
                arrays[f"{name}/traj{jax.tree_util.keystr(k)}"] = v
        np.savez(Path(out_dir) / f"{engine}-{sid}.npz", **arrays)
        print(json.dumps(out), flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--skills", nargs="+", default=["S6", "S11", "S13"])
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out-json", default=None, help="also write the summary here")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--arrays", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        _child(args.skills, args.episodes, args.repeats, args.child, args.arrays)
        return 0
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as arrays:
        for engine in ENGINES:
            with tempfile.TemporaryDirectory() as cache:
                env = {**os.environ, "SC_BENCH_CACHE": cache}
                proc = subprocess.run(
                    [sys.executable, __file__, "--child", engine, "--arrays", arrays,
                     "--skills", *args.skills, "--episodes", str(args.episodes),
                     "--repeats", str(args.repeats)],
                    env=env, capture_output=True, text=True)
            if proc.returncode:
                print(json.dumps({"engine": engine, "error": proc.stderr[-2000:]}), flush=True)
                return 1
            for line in proc.stdout.strip().splitlines():
                row = {"engine": engine, **json.loads(line)}
                print(json.dumps(row), flush=True)
                rows.setdefault(engine, {})[row["skill"]] = row
        same = {}
        for sid in args.skills:
            a = np.load(Path(arrays) / f"fused-{sid}.npz")
            b = np.load(Path(arrays) / f"steps-{sid}.npz")
            same[sid] = a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)
    from sc_jax import runtime

    def total(engine, prog, key):
        return sum(rows[engine][s][prog][key] for s in args.skills)

    summary = {"skills": args.skills, "episodes": args.episodes, "identical_results": same}
    for engine in ENGINES:
        summary[engine] = {f"{prog}_{key}": round(total(engine, prog, key), 2)
                           for prog in ("expert_record", "agent")
                           for key in ("compile_s", "run_s")}
    for key in ("compile_s", "run_s"):
        for prog in ("expert_record", "agent"):
            summary[f"ratio_{prog}_{key}"] = round(
                total("steps", prog, key) / total("fused", prog, key), 3)
    summary["machine"] = runtime.machine()
    print(json.dumps({"summary": summary}), flush=True)
    if args.out_json:
        Path(args.out_json).write_text(json.dumps({"rows": rows, "summary": summary}, indent=1)
                                       + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
