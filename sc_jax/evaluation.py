"""Task-id-free batch evaluation of learned streams and the paper-style report (SPEC §6).

`evaluate_method` runs every skill S1–S18 with held-out phrasings through the method's
closed-loop agent; `report` turns results into `results.json`, a markdown table laid out as
the paper's Tables 1–2 (ASR and FR per skill and their averages) with Wilson 95% intervals,
FWT/NBT/AUC when a success matrix exists, routing accuracy and the SkSA weight heatmap.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from sc_jax import metrics as M
from sc_jax import policy as policy_lib
from sc_jax import runtime
from sc_jax.methods import base

SKILL_ORDER = tuple(f"S{i}" for i in range(1, 19))
OPEN_WORLD = ("S17", "S18")


def episode_key(seed: int, skill: str) -> jax.Array:
    """The key of `skill`'s evaluation episodes for a run's `seed`: the same for SR_gt after its
    stage, the open-world checks during the stream and the final ASR, so that FR compares one
    policy's success before and after the rest of the stream on the same episodes."""
    return jax.random.fold_in(jax.random.key(seed), int(skill[1:]))


def skill_record(res, ctx: dict, seconds: float, compile_clock: dict) -> dict:
    """One skill's entry of `evaluate_method` from its rollout (`base.evaluate`'s result and
    context), the seconds it took and its `runtime.compile_delta`."""
    episodes = len(res.success)
    k = int(res.success.sum())
    lo, hi = M.wilson_interval(k, episodes)
    return {"success": k / episodes, "successes": k, "episodes": episodes,
            "ci95": [lo, hi], "nan": float(res.nan.mean()),
            "mean_length": float(res.length.mean()),
            # Routing methods only (Seq-FT's one adapter has no weights); "routing_weights": a
            # method's routing that the agent does not read as a mixture (BranchLoRA's).
            "weights_mean": next((np.asarray(ctx[k]).mean(0).tolist()
                                  for k in ("weights", "routing_weights") if k in ctx), None),
            "top_skill": np.asarray(ctx["skill"]).tolist() if "skill" in ctx else None,
            "seconds": round(seconds, 2), "compile": compile_clock}


def evaluate_method(method, config: policy_lib.PolicyConfig, episodes: int, seed: int, *,
                    skills: tuple[str, ...] = SKILL_ORDER, replan_every: int = 1,
                    progress: bool = True,
                    reuse: dict[str, dict] | None = None) -> dict[str, dict]:
    """Success of every skill (held-out phrasings), routing weights and timing per skill.

    `reuse`: entries (`skill_record`) already measured for this policy, these episodes and
    these settings, taken as they are instead of evaluated again. train.py passes the last
    stage's SR_gt and open-world entries, which are the same measurement
    (`tests/test_stream.py`); they carry `"from_stage"`, and their time counts as the
    stage's, not the final evaluation's.
    """
    from tqdm import tqdm

    import tasks

    out = {}
    reuse = reuse or {}
    bar = tqdm(skills, desc=f"evaluate {method.name}", unit="skill", disable=not progress,
               leave=False)
    for sid in bar:
        if sid in reuse:
            out[sid] = reuse[sid]
            continue
        env = tasks.make(sid)
        t0, c0 = time.perf_counter(), runtime.compile_clock()
        key = episode_key(seed, sid)
        res, ctx = base.evaluate(env, method, key, episodes, config=config,
                                 replan_every=replan_every, split="test")
        out[sid] = skill_record(res, ctx, time.perf_counter() - t0, runtime.compile_delta(c0))
        bar.set_postfix(skill=sid, success=f"{out[sid]['success']:.2f}")
        released = runtime.relieve_map_pressure(where=f"after evaluating {sid}")
        if released:
            out[sid]["released_compiled"] = released
    return out


def summarize(final: dict[str, dict], sr_gt: dict[str, float], learned: list[str]) -> dict:
    """ASR, SR_gt and FR per skill and their averages (SPEC §6).

    `sr_gt[s]`: success right after learning s (routing over skills 1…t); for the open-world
    skills, the best success reached at any stage. FR is n/a (None) where SR_gt = 0.
    """
    rows = {}
    for sid, r in final.items():
        gt = sr_gt.get(sid)
        fr = None if gt is None else M.forgetting_rate(gt, r["success"])
        rows[sid] = {"asr": r["success"], "ci95": r["ci95"], "sr_gt": gt,
                     "fr": None if fr is None or math.isnan(fr) else fr}
    asr = [rows[s]["asr"] for s in rows]
    frs = [rows[s]["fr"] for s in rows if rows[s]["fr"] is not None]
    stream = [s for s in rows if s in learned]
    return {
        "per_skill": rows,
        "asr_mean": float(np.mean(asr)) if asr else None,
        "asr_mean_stream": float(np.mean([rows[s]["asr"] for s in stream])) if stream else None,
        "fr_mean": float(np.mean(frs)) if frs else None,
        "fr_mean_stream": float(np.mean([rows[s]["fr"] for s in stream
                                         if rows[s]["fr"] is not None]))
        if any(rows[s]["fr"] is not None for s in stream) else None,
    }


def routing_matrix(final: dict[str, dict], learned: list[str]) -> tuple[np.ndarray, float, list]:
    """Mean SkSA weights `[queried skill, learned skill]` and routing accuracy on the stream."""
    rows = [s for s in SKILL_ORDER if s in final]
    w = np.array([final[s]["weights_mean"][: len(learned)] for s in rows])
    hits = []
    for s in rows:
        if s in learned:
            top = np.asarray(final[s]["top_skill"])
            hits.extend(top == learned.index(s))
    return w, (float(np.mean(hits)) if hits else float("nan")), rows


def _fmt(x: float | None, pct: bool = True) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return f"{100 * x:.1f}" if pct else f"{x:.3f}"


def _pct(x: float | None) -> str:
    """`_fmt` with a percent sign, which "n/a" does not take."""
    f = _fmt(x)
    return f if f == "n/a" else f + "%"


def _compile_s(c: dict) -> float:
    return c["trace_s"] + c["lower_s"] + c["backend_s"]


def _minutes(seconds: float | None) -> str:
    return "n/a" if seconds is None else f"{seconds / 60:.1f}"


def provenance_line(p: dict) -> str:
    """`runtime.provenance()` in one line of the report."""
    m, c = p.get("machine") or {}, p.get("code")
    where = (f"{m.get('cpu', '?')} ({', '.join(m.get('simd', [])) or 'no SIMD flags'}), "
             f"{m.get('cores', '?')} cores, Python {m.get('python', '?')}, "
             f"JAX {m.get('jax', '?')}")
    what = ("code outside a git checkout" if c is None else f"commit {c['commit'][:12]}"
            + (" with uncommitted changes" if c["dirty"] else ""))
    return f"final evaluation computed on {where}; {what}"


def time_account(r: dict) -> dict | None:
    """Where one method's time went, from its stage records and final evaluation entries:
    seconds of training, of the stage evaluations (SR_gt, open world, success matrix) and of
    the final evaluation, each with the part JAX spent compiling (tracing, lowering, XLA
    compile or persistent-cache load; `sc_jax.runtime.compile_clock`) and the part spent
    waiting for another process to compile a rollout both need (None for runs made before
    that was clocked), and how many XLA programs JAX built (small ones included) and how
    many of them came from the persistent cache. None for runs made before the clock."""
    stages = r.get("stages", [])
    final = list(r.get("final", {}).values())
    if not stages or not all("compile" in s for s in stages):
        return None
    acc = {"train": [0.0, 0.0, 0.0], "stage_eval": [0.0, 0.0, 0.0],
           "final_eval": [0.0, 0.0, 0.0]}
    programs = hits = 0

    def add(phase: str, seconds: float, clock: dict) -> None:
        acc[phase][0] += seconds
        acc[phase][1] += _compile_s(clock)
        # Runs made before the wait was clocked have no `lock_wait_s`: unknown, not 0.
        wait = clock.get("lock_wait_s")
        acc[phase][2] = None if wait is None or acc[phase][2] is None else acc[phase][2] + wait

    for s in stages:
        add("train", s["train_seconds"], s["compile"]["train"])
        add("stage_eval", s["seconds"] - s["train_seconds"], s["compile"]["eval"])
        for part in s["compile"].values():
            programs += part["programs"]
            hits += part["cache_hits"]
    for f in final:
        if "compile" in f and "from_stage" not in f:  # a reused stage entry: counted there
            add("final_eval", f["seconds"], f["compile"])
            programs += f["compile"]["programs"]
            hits += f["compile"]["cache_hits"]
    out = {k: {"seconds": round(v[0], 1), "compile_seconds": round(v[1], 1),
               "lock_wait_seconds": None if v[2] is None else round(v[2], 1)}
           for k, v in acc.items()}
    out["programs"] = {"built": programs, "cache_loaded": hits}
    return out


def markdown(results: dict[str, dict]) -> str:
    """Tables 1–2 of the paper (ASR, FR) over methods, then per-method detail."""
    skills = [s for s in SKILL_ORDER if any(s in r["summary"]["per_skill"] for r in
                                            results.values())]
    head = "| Method | " + " | ".join(skills) + " | Avg. |\n|---|" + "---|" * (len(skills) + 1)
    lines = ["### ASR (%) — success after the whole stream, task-id-free", "", head]
    for name, r in results.items():
        ps = r["summary"]["per_skill"]
        lines.append(f"| {name} | " + " | ".join(_fmt(ps[s]["asr"]) if s in ps else "–"
                                                  for s in skills)
                     + f" | {_fmt(r['summary']['asr_mean'])} |")
    lines += ["", "### FR (%) — forgetting rate (SR_gt − ASR) / SR_gt", "", head]
    for name, r in results.items():
        ps = r["summary"]["per_skill"]
        lines.append(f"| {name} | " + " | ".join(_fmt(ps[s]["fr"]) if s in ps else "–"
                                                  for s in skills)
                     + f" | {_fmt(r['summary']['fr_mean'])} |")
    for name, r in results.items():
        ps = r["summary"]["per_skill"]
        lines += ["", f"### {name}: per skill", "",
                  "| Skill | ASR | 95% CI | SR_gt | FR |", "|---|---|---|---|---|"]
        for s in skills:
            if s in ps:
                p = ps[s]
                lines.append(f"| {s} | {_fmt(p['asr'])} | {_fmt(p['ci95'][0])}–"
                             f"{_fmt(p['ci95'][1])} | {_fmt(p['sr_gt'])} | {_fmt(p['fr'])} |")
        extra = []
        if r.get("routing_accuracy") is not None:
            extra.append(f"routing accuracy (argmax ω = true skill, held-out phrasings): "
                         f"{_pct(r['routing_accuracy'])}")
        if r.get("transfer"):
            t = r["transfer"]
            extra.append(f"success-matrix transfer: FWT {_pct(t['FWT'])}, "
                         f"NBT {_pct(t['NBT'])}, AUC {_pct(t['AUC'])}")
        m = r["summary"]
        extra.append(f"mean ASR S1–S16 {_pct(m['asr_mean_stream'])}, "
                     f"mean FR S1–S16 {_pct(m['fr_mean_stream'])}")
        if r.get("provenance"):
            extra.append(provenance_line(r["provenance"]))
        lines += [""] + [f"- {e}" for e in extra]
    accounts = {name: time_account(r) for name, r in results.items()}
    if any(accounts.values()):
        lines += ["", "### Where the time went (minutes; compiling = tracing, lowering, XLA "
                  "compile or cache load)", "",
                  "| Method | training | of it compiling | stage evaluations | of it compiling "
                  "| of it waiting | final evaluation | of it compiling | of it waiting "
                  "| XLA programs (from the cache) |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, a in accounts.items():
            if a is None:
                continue
            cells = [f"{a[k]['seconds'] / 60:.1f} | {a[k]['compile_seconds'] / 60:.1f}"
                     + (f" | {_minutes(a[k]['lock_wait_seconds'])}" if k != "train" else "")
                     for k in ("train", "stage_eval", "final_eval")]
            lines.append(f"| {name} | " + " | ".join(cells)
                         + f" | {a['programs']['built']} ({a['programs']['cache_loaded']}) |")
    return "\n".join(lines) + "\n"


def heatmap(w: np.ndarray, rows: list[str], cols: list[str], path: Path, title: str) -> None:
    """The SkSA weight matrix (queried skill × learned skill) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(0.45 * len(cols) + 2, 0.4 * len(rows) + 1.5))
    im = ax.imshow(w, vmin=0, vmax=1, cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(cols)), cols, rotation=90)
    ax.set_yticks(range(len(rows)), rows)
    ax.set_xlabel("learned skill (aggregation weight ω)")
    ax.set_ylabel("instructed skill (held-out phrasings)")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, fraction=0.04)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(results: dict[str, Any], out_dir: Path, learned: list[str]) -> tuple[Path, Path]:
    """`results.json`, `results.md` and one `routing_<method>.png` per routing method."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, r in results.items():
        if r.get("routing") is not None:
            heatmap(np.asarray(r["routing"]["matrix"]), r["routing"]["rows"], learned,
                    out_dir / f"routing_{name}.png", f"{name}: SkSA weights")
    js = out_dir / "results.json"
    js.write_text(json.dumps(results, indent=1))
    md = out_dir / "results.md"
    md.write_text(markdown(results))
    return js, md
