"""Wall time of generating demonstrations in one process vs `--workers` processes, cold cache.

    python benchmarks/parallel_generation.py [--what primitives|skills] [--skills S1 S13 …]
                                             [--episodes N] [--workers 1 2]

For each worker count, a fresh process with its own empty compilation cache generates the
same demonstrations into its own temporary directory (`primitives`: the 6 pretraining
primitives as `sc_jax.pretrain.ensure_primitive_data` does; `skills`: stream skills as
`train.ensure_demos` does). Prints one JSON object per worker count and a summary with the
speed-up over the first count, measured in the same run, and whether the datasets agree.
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


def _child(what: str, skills: list[str], episodes: int, workers: int, out: str) -> None:
    from sc_jax import runtime

    runtime.configure(cache_dir=os.environ["SC_BENCH_CACHE"])
    import dataclasses

    t0 = time.perf_counter()
    if what == "primitives":
        from sc_jax import pretrain

        cfg = dataclasses.replace(pretrain.PRESETS["demo"], data_dir=out,
                                  **({"episodes": episodes} if episodes else {}))
        pretrain.ensure_primitive_data(cfg, progress=False, workers=workers)
    else:
        import train as train_mod

        cfg = train_mod.presets()["demo"][1]
        data = cfg.data if not episodes else dataclasses.replace(
            cfg.data, sim_episodes=episodes, real_episodes=episodes)
        cfg = dataclasses.replace(cfg, stream=tuple(skills), workers=workers, progress=False,
                                  data=dataclasses.replace(data, root=out))
        train_mod.ensure_demos(cfg, lambda *a, **k: None)
    print(json.dumps({"seconds": round(time.perf_counter() - t0, 1)}))


def _digest(root: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    for f in sorted(root.rglob("*")):
        if f.is_file() and f.suffix == ".safetensors":  # meta.json holds wall times
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--what", choices=["primitives", "skills"], default="primitives")
    p.add_argument("--skills", nargs="+", default=["S1", "S5", "S13", "S14"])
    p.add_argument("--episodes", type=int, default=0, help="0: the demo preset's")
    p.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    p.add_argument("--child", type=int, help=argparse.SUPPRESS)
    p.add_argument("--out", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child is not None:
        _child(args.what, args.skills, args.episodes, args.child, args.out)
        return 0
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for w in args.workers:
            out, cache = Path(tmp) / f"data_w{w}", Path(tmp) / f"cache_w{w}"
            proc = subprocess.run(
                [sys.executable, __file__, "--what", args.what, "--skills", *args.skills,
                 "--episodes", str(args.episodes), "--child", str(w), "--out", str(out)],
                env={**os.environ, "SC_BENCH_CACHE": str(cache)}, capture_output=True,
                text=True, cwd=ROOT)
            if proc.returncode:
                print(json.dumps({"workers": w, "error": proc.stderr[-2000:]}), flush=True)
                return 1
            row = {"what": args.what, "workers": w, **json.loads(
                proc.stdout.strip().splitlines()[-1]), "data_sha256": _digest(out)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    base = rows[0]
    print(json.dumps({"summary": {
        str(r["workers"]): {"seconds": r["seconds"],
                            "speedup": round(base["seconds"] / r["seconds"], 3),
                            "same_data": r["data_sha256"] == base["data_sha256"]}
        for r in rows}}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
