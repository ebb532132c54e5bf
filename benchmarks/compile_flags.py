"""Cold compile time vs run time of the two rollout programs a skill costs, per XLA flag set
and per Cholesky of `tasks.mjx_patch`.

    python benchmarks/compile_flags.py [--skills S6 S11] [--episodes 200] [--flags "" "--xla_…"]
    python benchmarks/compile_flags.py --flags "" --cholesky unrolled loop

`--cholesky unrolled` is the factor and solves `tasks.mjx_patch` used before 2026-12-18,
written out over the matrix size in Python (kept here as a baseline); `loop` is the library's.

A clean `make demo` compiled every program once (empty persistent cache): per skill the
scripted-expert rollout that records demonstrations and the agent's rollout (SR_gt, final
evaluation). Both run on the fused engine (`rollout(engine="fused")`, one program per rollout,
the engine of `reports/compile_flags.jsonl`); since 2026-12-19 the default step-wise engine
shares a skill's MJX programs between the two (`benchmarks/rollout_engine.py`).
Each flag set runs in a fresh process with its own empty compilation cache; for
each program it times the first call (trace + compile + run) and the median of `--repeats`
further calls (run only). Prints one JSON object per (flag set, skill) and a summary whose
ratios are against the first flag set (the project's default flags), measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import rollout_timing

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _install_unrolled() -> None:
    """The earlier `tasks.mjx_patch` factor and solves: Python loops over the matrix size."""
    import jax.numpy as jnp

    from tasks import mjx_patch

    def cholesky_lower(a):
        n = a.shape[-1]
        tiny = jnp.finfo(a.dtype).tiny
        lower = jnp.zeros_like(a)
        for j in range(n):
            v = a[j:, j] - lower[j:, :j] @ lower[j, :j]
            d = jnp.sqrt(jnp.maximum(v[0], tiny))
            lower = lower.at[j:, j].set(v / d)
        return lower

    def solve_lower(lower, b):
        rows = []
        for i in range(lower.shape[-1]):
            acc = b[i]
            if i:
                acc = acc - jnp.tensordot(lower[i, :i], jnp.stack(rows), axes=1)
            rows.append(acc / lower[i, i])
        return jnp.stack(rows)

    def solve_upper(upper, b):
        n = upper.shape[-1]
        rows = [None] * n
        for i in reversed(range(n)):
            acc = b[i]
            if i < n - 1:
                acc = acc - jnp.tensordot(upper[i, i + 1:], jnp.stack(rows[i + 1:]), axes=1)
            rows[i] = acc / upper[i, i]
        return jnp.stack(rows)

    mjx_patch.cholesky_lower = cholesky_lower
    mjx_patch._solve_lower = solve_lower
    mjx_patch._solve_upper = solve_upper


def _child(skills: list[str], episodes: int, repeats: int, cholesky: str) -> None:
    from sc_jax import runtime

    runtime.configure(cache_dir=os.environ["SC_BENCH_CACHE"])

    if cholesky == "unrolled":
        _install_unrolled()

    import tasks

    pc, params = rollout_timing.random_agent()
    for sid in skills:
        env = tasks.make(sid)
        out = {"skill": sid}
        # The fused engine, which this benchmark was built for (module docstring).
        calls = rollout_timing.skill_calls(env, pc, params, episodes, "fused")
        for name, call in calls.items():
            out[name], _ = rollout_timing.time_call(call, repeats)
        print(json.dumps(out), flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--skills", nargs="+", default=["S6", "S11"])
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--flags", nargs="+",
                   default=["", "--xla_backend_optimization_level=0",
                            "--xla_llvm_disable_expensive_passes=true"],
                   help="extra XLA_FLAGS per flag set; the first is the baseline")
    p.add_argument("--cholesky", nargs="+", default=["loop"], choices=["loop", "unrolled"],
                   help="tasks.mjx_patch factor per run (crossed with --flags); the first "
                        "(cholesky, flags) pair is the baseline")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        _child(args.skills, args.episodes, args.repeats, args.cholesky[0])
        return 0
    rows: dict[str, dict] = {}
    variants = [(c, f) for c in args.cholesky for f in args.flags]
    for cholesky, flags in variants:
        name = f"{cholesky} {flags}".strip()
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "SC_BENCH_CACHE": cache,
                   "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()}
            proc = subprocess.run(
                [sys.executable, __file__, "--child", "--skills", *args.skills,
                 "--episodes", str(args.episodes), "--repeats", str(args.repeats),
                 "--cholesky", cholesky],
                env=env, capture_output=True, text=True)
            if proc.returncode:
                print(json.dumps({"cholesky": cholesky, "flags": flags,
                                  "error": proc.stderr[-2000:]}), flush=True)
                continue
            for line in proc.stdout.strip().splitlines():
                row = {"cholesky": cholesky, "flags": flags, **json.loads(line)}
                print(json.dumps(row), flush=True)
                rows.setdefault(name, {})[row["skill"]] = row
    base = rows.get(f"{variants[0][0]} {variants[0][1]}".strip())
    if base:
        summary = {}
        for name, per in rows.items():
            tot = {k: sum(per[s][prog][k] for s in per for prog in ("expert_record", "agent"))
                   for k in ("compile_s", "run_s")}
            ref = {k: sum(base[s][prog][k] for s in base for prog in ("expert_record", "agent"))
                   for k in ("compile_s", "run_s")}
            summary[name] = {
                "compile_s": round(tot["compile_s"], 1), "run_s": round(tot["run_s"], 2),
                "compile_ratio": round(tot["compile_s"] / ref["compile_s"], 3),
                "run_ratio": round(tot["run_s"] / ref["run_s"], 3)}
        from sc_jax import runtime

        print(json.dumps({"summary": summary, "machine": runtime.machine()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
