"""Closed-loop evaluation speed of the trained methods: this checkout against another one.

    python benchmarks/agent_step.py --run runs/demo --baseline /path/to/other/checkout \
        [--skills S6 S13] [--methods seqft skillscrafter] [--episodes 200] [--rounds 3]

Evaluates each method of a finished run (its final knowledge base, `sc_jax.methods.base.
evaluate`: the episodes and routing of the final evaluation) on each skill, in fresh
processes that import `sc_jax` and `tasks` from this checkout ("current") or from
`--baseline` ("baseline", e.g. `git worktree add /tmp/base <commit>`), alternated
current, baseline, current, … for `--rounds` rounds: the machine is shared and noisy, so the
ratios come from the same run. Each process evaluates once to compile (one compilation cache
for the whole run, in a temporary directory), then times one more evaluation per (method,
skill), per program (`act`: the policy; `step`: the physics): the median ms per call, and the
rollout's wall time.

Prints one JSON object per process and a summary: the median over rounds of each time and
its ratio current / baseline, and whether success and episode lengths were equal.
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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _child(code: str, run: str, skills: list[str], methods: list[str], episodes: int) -> None:
    sys.path.insert(0, code)
    from sc_jax import runtime

    runtime.configure(cache_dir=os.environ["SC_BENCH_CACHE"])
    import jax

    import tasks
    import train
    from sc_jax.evaluation import episode_key
    from sc_jax.methods import base
    from sc_jax.pretrain import load_base
    from sc_jax.text import TextEncoder
    from tasks import runner

    if not Path(runner.__file__).is_relative_to(code):
        raise RuntimeError(f"imported {runner.__file__}, not from {code}")
    times: dict[str, list[float]] = {}
    jitted = runner._jitted  # noqa: SLF001 - timing each program of the step-wise engine

    def timed(fn, options, donate=()):
        prog, name = jitted(fn, options, donate), getattr(fn, "__name__", "?")

        def call(*a):
            t0 = time.perf_counter()
            out = jax.block_until_ready(prog(*a))
            times.setdefault(name, []).append(time.perf_counter() - t0)
            return out
        return call

    runner._jitted = timed  # noqa: SLF001
    runner._exported = lambda *a, **k: None  # noqa: SLF001 - plain jit, its own cache only
    run_dir = Path(run).resolve()
    cfg, _ = train.load_run(run_dir)
    # The run's base and text cache are relative to the directory it was trained from.
    os.chdir(run_dir.parents[len(Path(cfg.run).parts) - 1])
    params, pc, _ = load_base(cfg.pretrain.out, cfg.pretrain.policy)  # as evaluate.py loads
    encoder = TextEncoder(cache_path=cfg.text_cache)
    for name in methods:
        method = train.make_method(name, cfg, params, pc, encoder)
        method.load(run_dir / name / "kb")
        for sid in skills:
            env = tasks.make(sid)
            base.evaluate(env, method, episode_key(cfg.seed, sid), episodes, config=pc)
            times.clear()
            t0 = time.perf_counter()
            res, _ = base.evaluate(env, method, episode_key(cfg.seed, sid), episodes, config=pc)
            wall = time.perf_counter() - t0
            print(json.dumps({
                "method": name, "skill": sid, "wall_s": round(wall, 3),
                "ms_per_call": {k: round(1e3 * float(np.median(v)), 2) for k, v in times.items()},
                "calls": {k: len(v) for k, v in times.items()},
                "success": int(res.success.sum()), "lengths": res.length.tolist()}), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", default="runs/demo", help="a finished train.py run directory")
    ap.add_argument("--baseline", required=True, help="another checkout of this repository")
    ap.add_argument("--skills", nargs="+", default=["S6", "S13"])
    ap.add_argument("--methods", nargs="+", default=["seqft", "skillscrafter"])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out-json", help="also write the summary here")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    run = Path(a.run).resolve()
    if a.child:
        _child(a.child, str(run), a.skills, a.methods, a.episodes)
        return 0
    if not (run / "progress.json").exists():
        print(f"error: {run} is not a train.py run (no progress.json)", file=sys.stderr)
        return 2
    codes = {"current": str(ROOT), "baseline": str(Path(a.baseline).resolve())}
    if not (Path(codes["baseline"]) / "tasks" / "runner.py").exists():
        print(f"error: {a.baseline} is not a checkout of this repository", file=sys.stderr)
        return 2
    rows: dict[tuple, dict[str, list]] = {}
    with tempfile.TemporaryDirectory(prefix="agent_step_cache") as cache:  # compiles: untimed
        for r in range(a.rounds):
            for which, code in codes.items():
                cmd = [sys.executable, __file__, "--run", str(run), "--baseline", a.baseline,
                       "--skills", *a.skills, "--methods", *a.methods,
                       "--episodes", str(a.episodes), "--child", code]
                out = subprocess.run(cmd, capture_output=True, text=True,
                                     env={**os.environ, "SC_BENCH_CACHE": cache})
                if out.returncode:
                    print(out.stderr[-3000:], file=sys.stderr)
                    return 1
                for line in out.stdout.splitlines():
                    rec = json.loads(line)
                    print(json.dumps({"round": r, "code": which,
                                      **{k: v for k, v in rec.items() if k != "lengths"}}),
                          flush=True)
                    rows.setdefault((rec["method"], rec["skill"]), {}).setdefault(
                        which, []).append(rec)
    summary = []
    for (name, sid), by in rows.items():
        cur, bas = by["current"], by["baseline"]
        med = lambda recs, f: float(np.median([f(x) for x in recs]))  # noqa: E731
        item = {"method": name, "skill": sid, "rounds": len(cur)}
        for label, f in (("wall_s", lambda x: x["wall_s"]),
                         ("act_ms", lambda x: x["ms_per_call"]["act"]),
                         ("step_ms", lambda x: x["ms_per_call"]["step"])):
            c, b = med(cur, f), med(bas, f)
            item[label] = {"current": round(c, 3), "baseline": round(b, 3),
                           "ratio": round(c / b, 3)}
        item["same_success"] = all(x["success"] == cur[0]["success"] for x in cur + bas)
        item["same_lengths"] = all(x["lengths"] == cur[0]["lengths"] for x in cur + bas)
        item["success"] = {"current": cur[0]["success"], "baseline": bas[0]["success"]}
        summary.append(item)
    print(json.dumps({"summary": summary}, indent=1))
    if a.out_json:
        Path(a.out_json).write_text(json.dumps({"argv": sys.argv[1:], "summary": summary},
                                               indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
