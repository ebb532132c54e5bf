"""Batch-evaluate learned streams task-id-free on all 18 skills, and compare runs.

    python evaluate.py runs/demo                   # evaluate the run's final knowledge bases
    python evaluate.py runs/demo --episodes 400    # more episodes per skill
    python evaluate.py --compare runs/a runs/b     # several evaluated runs in one table
    python evaluate.py --compare runs/a runs/b --oracle runs/oracle   # … against the oracle
    python evaluate.py --compare runs/a runs/b --joint runs/joint     # … the multi-task bound
    python evaluate.py runs/demo --routing top --skills S17 S18   # TOP at inference only
    python evaluate.py runs/demo --embed bare     # route without the embodiment mask
    python evaluate.py runs/demo --route "open the drawer" --embodiment franka   # SkSI routing

Every skill runs `--episodes` vmapped episodes (≥ 200 by default; the paper uses 25) with the
held-out instruction phrasings; the agent sees only the instruction and the observation.
Writes `<run>/results.json`, `<run>/results.md` (the paper's Tables 1–2: ASR and FR per skill
S1–S18 and their averages, Wilson 95% intervals, FWT/NBT/AUC when the success matrix was
recorded, routing accuracy) and `<run>/routing_<method>.png` (the SkSA weight matrix).

`--routing top|paper|official` re-evaluates SkillsCrafter's learned knowledge base with another
SkSA rule at inference only (`top`: SPEC §5's TOP, ω one-hot at argmax; `paper`/`official`:
the Eq. 11 variants); the stream is not retrained, so INA's initialisations during training
stay those of the run's own rule. Such results go to `<run>/eval_<routing>/`, never over the
run's own `results.json`. (The paper's TOP row is a separately trained model; this isolates
the inference-time aggregation, which is what S17/S18 depend on.) `--embed
template|bare|bare+embodiment` likewise re-routes with other routing embeddings
(`SkillsCrafterConfig.embed`) at inference only; its results go to `<run>/eval_embed_<embed>/`
(`eval_<routing>_embed_<embed>/` with both).

`--route TEXT … --embodiment franka|ur5` evaluates nothing: it prints how SkillsCrafter's
knowledge base routes those free-text instructions (the similarity to every learned skill,
the weights, the skill whose gates act; `--routing`/`--embed` apply), against what the learned
skills' own held-out phrasings reach, and flags an instruction no learned skill matches.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sc_jax import runtime

# What `--routing` and `--embed` can impose at inference: the TOP ablation or a SkSA weight
# rule (`SkillsCrafterConfig.weights`), and the routing embeddings (`skillscrafter.EMBED_MODES`).
# Spelled out here so that `--help` and `--compare` do not import JAX and MJX;
# tests/test_evaluation_table.py checks that they match the library's.
ROUTINGS = ("top", "paper", "official")
EMBED_MODES = ("template", "bare", "bare+embodiment")


FINAL = "final_eval.json"  # <run>/<method>/: the last final evaluation and what it was of


def with_inference_routing(cfg, routing: str | None, embed: str | None):
    """A run's `RunConfig` with SkillsCrafter's SkSA rule (`--routing`) and routing
    embeddings (`--embed`) replaced for inference; None keeps the run's own."""
    import dataclasses

    sk = cfg.skillscrafter
    if routing is not None:
        if routing not in ROUTINGS:
            raise ValueError(f"routing must be one of {ROUTINGS}, not {routing!r}")
        sk = dataclasses.replace(sk, top=True) if routing == "top" else \
            dataclasses.replace(sk, top=False, weights=routing)
    if embed is not None:
        if embed not in EMBED_MODES:
            raise ValueError(f"embed must be one of {EMBED_MODES}, not {embed!r}")
        sk = dataclasses.replace(sk, embed=embed)
    return dataclasses.replace(cfg, skillscrafter=sk)


def final_record(run: Path, name: str, method, pc, *, episodes: int, seed: int,
                 skills: tuple[str, ...], replan_every: int, progress: bool = True,
                 reuse: bool = False, store: bool = True,
                 entries: dict[str, dict] | None = None) -> dict:
    """`sc_jax.evaluation.evaluate_method` of `method` (loaded from `<run>/<name>/kb`), as
    `{"final": per-skill results, "provenance": machine and code commit it ran on}`.

    `store` keeps the result in `<run>/<name>/final_eval.json` with what it was computed
    from (knowledge-base version, episodes, seed, skills, chunk execution); `reuse` returns
    that stored result instead of evaluating again when all of those match (train.py: a
    method's process evaluates its knowledge base as soon as its stream ends, and the report
    is written once every method is done). `entries`: skills already measured for this
    knowledge base (`evaluation.evaluate_method`'s `reuse`; train.py's last stage).
    """
    from sc_jax import evaluation, knowledge

    kb = run / name / "kb"
    what = {"kb_version": (kb / knowledge.LATEST).read_text().strip(), "episodes": episodes,
            "seed": seed, "skills": list(skills), "replan_every": replan_every}
    path = run / name / FINAL
    if reuse and path.exists():
        try:
            stored = json.loads(path.read_text())
        except (OSError, ValueError):
            stored = {}
        if stored.get("of") == what:
            # (Stored before provenance was recorded: None, not this process's.)
            return {"final": stored["final"], "provenance": stored.get("provenance")}
    final = evaluation.evaluate_method(method, pc, episodes, seed, skills=skills,
                                       replan_every=replan_every, progress=progress,
                                       reuse=entries)
    rec = {"final": final, "provenance": runtime.provenance()}
    if store:
        import train as train_mod

        train_mod.write_json_atomic(path, {"of": what, **rec})
    return rec


def evaluate_run(run: str | Path, *, episodes: int = 200, seed: int | None = None,
                 replan_every: int | None = None, methods: list[str] | None = None,
                 progress: bool = True, skills: tuple[str, ...] | None = None,
                 routing: str | None = None, embed: str | None = None,
                 reuse: bool = False) -> dict:
    """Evaluate the final knowledge base of every method of a run; writes the report.

    `routing` overrides SkillsCrafter's SkSA rule and `embed` its routing embeddings at
    inference (see the module docstring); the report then goes to `<run>/eval_…/` and only
    SkillsCrafter is evaluated. `reuse`: take a method's stored final evaluation of the same
    knowledge base and settings (`final_record`) instead of evaluating it again.
    """
    runtime.configure()

    import numpy as np

    import train as train_mod
    from sc_jax import evaluation, metrics
    from sc_jax.pretrain import load_base
    from sc_jax.text import TextEncoder

    run = Path(run)
    cfg, state_all = train_mod.load_run(run)  # (not `progress`: that is the bar flag)
    out_dir = run
    cfg = with_inference_routing(cfg, routing, embed)
    if routing is not None or embed is not None:
        methods = ["skillscrafter"]
        out_dir = run / "_".join(["eval"] + ([routing] if routing else [])
                                 + ([f"embed_{embed}"] if embed else []))
    seed = cfg.seed if seed is None else seed
    replan_every = cfg.replan_every if replan_every is None else replan_every
    params, pc, _ = load_base(cfg.pretrain.out, cfg.pretrain.policy)
    encoder = TextEncoder(cache_path=cfg.text_cache)
    results = {}
    learned = list(cfg.stream)
    for name, state in state_all["methods"].items():
        if methods and name not in methods:
            continue
        stages = state["stages"]
        if len(stages) < len(cfg.stream):
            print(f"[evaluate] {name}: only {len(stages)}/{len(cfg.stream)} stages done; "
                  "evaluating what was learned", file=sys.stderr)
        method = train_mod.make_method(name, cfg, params, pc, encoder)
        method.load(run / name / "kb")
        own = routing is None and embed is None  # the run's own routing: stored per method
        rec = final_record(run, name, method, pc, episodes=episodes, seed=seed,
                           skills=tuple(skills or evaluation.SKILL_ORDER),
                           replan_every=replan_every, progress=progress,
                           reuse=reuse and own, store=own)
        final = rec["final"]
        sr_gt = {s["skill"]: s["sr_gt"] for s in stages}
        for ow in evaluation.OPEN_WORLD:
            seen = [s["open_world"][ow] for s in stages if "open_world" in s]
            if seen:
                sr_gt[ow] = max(seen)
        done = [s["skill"] for s in stages]
        r = {"final": final, "summary": evaluation.summarize(final, sr_gt, done),
             "stages": stages, "provenance": rec["provenance"]}
        if all(e.get("weights_mean") is not None for e in final.values()):  # routing methods
            w, acc, rows = evaluation.routing_matrix(final, done)
            r["routing"] = {"matrix": w.tolist(), "rows": rows}
            r["routing_accuracy"] = acc
        rows = [s.get("matrix_row") for s in stages]
        if rows and all(rows):
            c = np.array([[row.get(k, 0.0) for k in done] for row in rows])
            r["transfer"] = metrics.libero_transfer(c)
            r["success_matrix"] = c.tolist()
        results[name] = r
    if not results:
        raise ValueError(f"{run} has none of the methods {methods}; it has "
                         f"{sorted(state_all['methods'])}")
    js, md = evaluation.write(results, out_dir, learned)
    print(md.read_text())
    print(f"[evaluate] wrote {js} and {md}", file=sys.stderr)
    return results


def route_run(run: str | Path, texts: list[str], embodiment: str, *,
              routing: str | None = None, embed: str | None = None) -> tuple[dict, str]:
    """SkillsCrafter's routing of free-text instructions on a run's final knowledge base
    (`SkillsCrafter.explain_routing`) and its markdown."""
    runtime.configure()

    import train as train_mod
    from sc_jax.pretrain import load_base
    from sc_jax.text import TextEncoder, check_instruction

    texts = [check_instruction(t) for t in texts]  # before loading anything
    if not texts:
        raise ValueError("give at least one instruction to route")
    run = Path(run)
    cfg, state = train_mod.load_run(run)
    if "skillscrafter" not in state["methods"]:
        raise ValueError(f"{run} has no SkillsCrafter knowledge base to route with; it has "
                         f"{sorted(state['methods'])}")
    cfg = with_inference_routing(cfg, routing, embed)
    params, pc, _ = load_base(cfg.pretrain.out, cfg.pretrain.policy)
    method = train_mod.make_method("skillscrafter", cfg, params, pc,
                                   TextEncoder(cache_path=cfg.text_cache))
    method.load(run / "skillscrafter" / "kb")
    out = method.explain_routing(list(texts), embodiment)
    ref = out["reference"]
    lines = [f"Routing over the {len(out['skills'])} learned skills of "
             f"{run / 'skillscrafter'} (rule `{out['rule']}`, embed `{out['embed']}`), for a "
             f"{embodiment} robot. The learned skills' own held-out phrasings "
             f"({ref['phrasings']}) reach a similarity of at least {ref['lowest']:.3f} to "
             f"their skill (median {ref['median']:.3f})."]
    for r in out["instructions"]:
        order = sorted(range(len(out["skills"])),
                       key=lambda i: (-r["weights"][i], -r["similarity"][i]))[:5]
        top = out["skills"].index(r["top_skill"])
        lines += ["", f"### \"{r['instruction']}\"", "",
                  f"Acts with the weighted adapters of the skills below and the gates of "
                  f"{r['top_skill']} ({out['names'][top]}).", "",
                  "| skill | name | arm | similarity Sm | weight ω |", "|---|---|---|---|---|"]
        lines += [f"| {out['skills'][i]} | {out['names'][i]} | {out['embodiments'][i]} | "
                  f"{r['similarity'][i]:.3f} | {r['weights'][i]:.3f} |" for i in order]
        if r["below_reference"]:
            lines += ["", f"**No skill it can be routed to matches it well:** its best "
                      f"similarity among them, {r['best_similarity']:.3f}, is below that of "
                      "every held-out phrasing of a learned skill. The weights still sum to "
                      "1, and the agent would act with that aggregate."]
        if r["masked_better"]:
            i = out["skills"].index(r["masked_better"])
            lines += ["", f"{r['masked_better']} ({out['names'][i]}, {out['embodiments'][i]}) "
                      f"matches it better ({r['similarity'][i]:.3f}), but the embodiment mask "
                      f"(embed `bare+embodiment`) routes a {embodiment} instruction among the "
                      f"{embodiment} skills only."]
        if r["truncated"]:
            lines += ["", "The text encoder truncated this instruction (too many tokens)."]
    return out, "\n".join(lines)


def compare(runs: list[str]) -> str:
    """One table of every evaluated run and method (`<run>/results.json`)."""
    from sc_jax import evaluation

    merged = {}
    for r in runs:
        path = Path(r) / "results.json"
        if not path.exists():
            raise FileNotFoundError(f"{path} missing: evaluate {r} first")
        for name, res in json.loads(path.read_text()).items():
            merged[f"{Path(r).name}/{name}"] = res
    return evaluation.markdown(merged)


def _kb_base_hash(run: Path, name: str) -> str | None:
    """The frozen base's hash that `name`'s latest knowledge base of `run` was learned on."""
    from sc_jax import knowledge

    try:
        return knowledge.read_manifest(run / name / "kb")[1]["base_hash"]
    except (knowledge.KnowledgeError, OSError, KeyError):
        return None


def _oracle_mismatch(cfg, skill: str, odir: Path) -> str | None:
    """How the oracle of `skill` in `odir` was trained differently from a stage of the run
    `cfg` (a `train.RunConfig`): its demonstrations' count or its epochs, learning rate, batch
    size, weight EMA, scene shift or minibatch sharding (None: as the run). What the run's
    stage trains is the oracle of `oracle.config_for` of the run, the one its missing-oracle
    message gives the command of."""
    from sc_jax import oracle as oracle_lib

    path = odir / skill / "adapter" / "config.json"
    try:
        o = json.loads(path.read_text())["config"]
    except (OSError, ValueError, KeyError):
        return f"{path} is unreadable"
    if not isinstance(o, dict) or not isinstance(o.get("data"), dict) or "train" not in o:
        return f"{path} has no training record"
    oc = oracle_lib.config_for(cfg.data, cfg.train)
    # The seed is the directory's (`seed<N>`), the rank the oracle's own: neither is compared.
    checked = ("episodes", "epochs", "lr", "batch_size", "ema", "shift", "shard")
    bad = oracle_lib.training_mismatch(oc, skill, 0, o, checked)
    return ", ".join(f"{'demonstrations' if k == 'episodes' else k} {got} (run {want})"
                     for k, got, want in bad) or None


def _bound_comparison(runs: list[str], where: str, what: str, reference) -> str:
    """Each evaluated run's methods against an upper bound of the run's seed in `where` (the
    per-skill oracle, or the multi-task joint bound: `what` names it in the table).
    `reference(cfg, r, seed, stream)` gives the bound for run `r` (config `cfg`) as `({skill:
    success}, episodes per skill, {base short hash: the directory trained on it})`, or raises."""
    import numpy as np

    import train as train_mod

    def ratio(a: float, o: float) -> str:
        return f"{a / o:.2f}" if o > 0 else "n/a"

    rows, diffs, by_method, unchecked = [], [], {}, []
    skills_all: list[str] = []
    for r in runs:
        run = Path(r)
        cfg, _ = train_mod.load_run(run)
        seed, stream = cfg.seed, list(cfg.stream)
        path = run / "results.json"
        if not path.exists():
            raise FileNotFoundError(f"{path} missing: evaluate {r} first")
        ref, n, bases = reference(cfg, r, seed, stream)
        for name, res in json.loads(path.read_text()).items():
            base_hash = _kb_base_hash(run, name)
            if base_hash is None:
                unchecked.append(f"{run.name}/{name}")
            for base, d in bases.items():
                if base_hash is not None and not base_hash.startswith(base):
                    raise ValueError(f"{d} was trained on base {base}, "
                                     f"{r}/{name} on {base_hash[:16]}: not comparable")
            ps = res["summary"]["per_skill"]
            missing = [s for s in stream if s not in ps]
            if missing:
                raise ValueError(f"{r}/{name} has no final ASR for {', '.join(missing)}")
            # Means as `sc_jax.evaluation.summarize` takes them, so that the run's own
            # "mean ASR S1–S16" and this one agree to the last digit.
            asr = float(np.mean([ps[s]["asr"] for s in stream]))
            ora = float(np.mean([ref[s] for s in stream]))
            label = f"{run.name}/{name}"
            rows.append(f"| {label} | {seed} | {len(stream)} | {100 * asr:.1f} | {100 * ora:.1f} "
                        f"| {ratio(asr, ora)} | {n} |")
            diffs.append((label, {s: ps[s]["asr"] - ref[s] for s in stream}))
            by_method.setdefault(name, []).append((asr, ora))
            skills_all += [s for s in stream if s not in skills_all]
    short = what.split()[-1]  # "oracle", "joint"
    lines = [f"### Against the {what} (`{where}`, each run's seed)", "",
             f"| Run / method | seed | skills | mean ASR | {short} mean | ratio "
             f"| {short} episodes |",
             "|---|---|---|---|---|---|---|", *rows]
    for name, pairs in by_method.items():
        if len(pairs) > 1:
            a = sum(p[0] for p in pairs) / len(pairs)
            o = sum(p[1] for p in pairs) / len(pairs)
            lines += ["", f"- {name}, mean over the {len(pairs)} runs: {100 * a:.1f}% against the "
                      f"{short}'s {100 * o:.1f}% (ratio {ratio(a, o)})"]
    if unchecked:
        lines += ["", f"- base not checked (no readable knowledge base): {', '.join(unchecked)}"]
    lines += ["", f"ASR − {short}, points per skill:", "",
              "| Run / method | " + " | ".join(skills_all) + " |",
              "|---|" + "---|" * len(skills_all)]
    for label, d in diffs:
        lines.append(f"| {label} | " + " | ".join(f"{100 * d[s]:+.1f}" if s in d else "–"
                                                  for s in skills_all) + " |")
    return "\n".join(lines) + "\n"


def _episodes_label(counts) -> str:
    return "/".join(str(k) for k in sorted(set(counts)))


def oracle_comparison(runs: list[str], oracle: str) -> str:
    """Each evaluated run's methods against the per-skill oracle of the run's seed.

    `oracle` is the `--out` directory of `python -m sc_jax.oracle`: one `seed<N>/<skill>/eval.json`
    per trained oracle. For a run of seed N this takes `seed<N>`, checks that its LoRAs were
    trained on the base the run's knowledge base was learned on, with the run's demonstration
    count, epochs, learning rate, batch size, weight EMA and scene shift, and compares the mean
    ASR over the run's stream skills with the oracle's mean over the same skills (issue 6's
    "SkillsCrafter ≥ 85% of the per-skill oracle"). The two are measured on different episodes
    (`sc_jax.oracle.episode_key`, `sc_jax.evaluation.episode_key`), each over its own count.
    Raises if a stream skill has no oracle, or it was trained otherwise or on another base.
    """
    from sc_jax import oracle as oracle_lib

    def reference(cfg, r, seed, stream):
        odir = Path(oracle) / f"seed{seed}"
        missing = [s for s in stream if not (odir / s / "eval.json").exists()]
        if missing:
            want = oracle_lib.config_for(cfg.data, cfg.train, base=cfg.pretrain.out,
                                         seeds=(seed,), skills=tuple(missing), out=oracle)
            raise FileNotFoundError(
                f"{odir} has no oracle of {', '.join(missing)} ({r} is of seed {seed}); train "
                f"them as the run trains its stages: `{oracle_lib.command(want)}`")
        orc = {s: json.loads((odir / s / "eval.json").read_text()) for s in stream}
        for s in stream:
            why = _oracle_mismatch(cfg, s, odir)
            if why:
                raise ValueError(f"{odir / s} was not trained as {r} trains {s}: {why}")
        # The bases the oracles were trained on (a short hash each), with a skill of each.
        bases = {e["config"]["base"]: odir / s for s, e in orc.items()}
        return ({s: e["oracle"]["success"] for s, e in orc.items()},
                _episodes_label(e["oracle"]["n"] for e in orc.values()), bases)

    return _bound_comparison(runs, oracle, "per-skill oracle", reference)


def joint_comparison(runs: list[str], joint: str) -> str:
    """Each evaluated run's methods against the multi-task joint bound of the run's seed.

    `joint` is the `--out` directory of `python -m sc_jax.joint`: `seed<N>/adapter` (one LoRA
    trained on every stream skill at once) and `seed<N>/<skill>/eval.json`. For a run of seed
    N this checks that the adapter was trained on the run's base, on the run's stream skills
    with its demonstration counts, epochs, learning rate, batch size, weight EMA and scene
    shift (any rank), that each stream skill was evaluated with that adapter, and compares the
    mean ASRs over the stream as `oracle_comparison` does. Raises otherwise, with the command
    that makes the bound the run's way when it is missing.
    """
    from sc_jax import checkpoint
    from sc_jax import joint as joint_lib

    def reference(cfg, r, seed, stream):
        jdir = joint_lib.seed_dir(joint, seed)
        want = joint_lib.config_for(cfg.data, cfg.train, base=cfg.pretrain.out, seeds=(seed,),
                                    skills=tuple(stream), out=joint)
        try:
            stored = checkpoint.load_config(jdir / "adapter", joint_lib.KIND)["config"]
        except (checkpoint.CheckpointError, KeyError) as err:
            raise FileNotFoundError(
                f"{jdir} has no joint adapter ({r} is of seed {seed}: {err}); make it as the "
                f"run trains its stages: `{joint_lib.command(want)}`") from None
        bad = joint_lib.training_mismatch(want, stored)
        if stored.get("record") is None:  # nothing to pair its evaluations with
            bad.append(("training record", None, "(written by sc_jax.joint)"))
        if bad:
            raise ValueError(f"{jdir / 'adapter'} was not trained as {r} trains its stages: "
                             + ", ".join(f"{k} {got} (run {w})" for k, got, w in bad))
        evals = {}
        for s in stream:
            try:
                ev = json.loads((jdir / s / "eval.json").read_text())
            except (OSError, ValueError):
                ev = None
            ev_cfg = ev.get("config") if isinstance(ev, dict) else None
            if not isinstance(ev_cfg, dict) or ev_cfg.get("adapter") != stored["record"]:
                raise FileNotFoundError(
                    f"{jdir / s} has no evaluation of {jdir / 'adapter'}; evaluate it: "
                    f"`{joint_lib.command(want)}`")
            evals[s] = ev
        return ({s: e["joint"]["success"] for s, e in evals.items()},
                _episodes_label(e["joint"]["n"] for e in evals.values()),
                {stored.get("base") or "(none recorded)": jdir / "adapter"})

    return _bound_comparison(runs, joint, "multi-task joint", reference)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", nargs="?", help="a run directory written by train.py")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int)
    p.add_argument("--methods", nargs="+")
    p.add_argument("--skills", nargs="+", help="only these skills (default: all 18)")
    p.add_argument("--compare", nargs="+", metavar="RUN", help="runs to put in one table")
    p.add_argument("--oracle", metavar="DIR",
                   help="with --compare: set each run against the per-skill oracle of its seed "
                        "in DIR (`python -m sc_jax.oracle --out DIR`)")
    p.add_argument("--joint", metavar="DIR",
                   help="with --compare: set each run against the multi-task joint bound of its "
                        "seed in DIR (`python -m sc_jax.joint --out DIR`)")
    p.add_argument("--routing", choices=ROUTINGS,
                   help="re-evaluate SkillsCrafter with this SkSA rule at inference only "
                        "(report in RUN/eval_ROUTING/)")
    p.add_argument("--embed", choices=EMBED_MODES,
                   help="re-evaluate SkillsCrafter with these routing embeddings at inference "
                        "only (report in RUN/eval_embed_EMBED/)")
    p.add_argument("--route", nargs="+", metavar="TEXT",
                   help="print how SkillsCrafter routes these instructions (no evaluation)")
    p.add_argument("--embodiment", choices=("franka", "ur5"),
                   help="the robot the --route instructions are for")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    for flag, given in (("--oracle", a.oracle), ("--joint", a.joint)):
        if given and not a.compare:
            p.error(f"{flag} goes with --compare RUN …")
    if a.compare:
        try:  # both tables are made before either prints
            tables = [compare(a.compare)]
            if a.oracle:
                tables.append(oracle_comparison(a.compare, a.oracle))
            if a.joint:
                tables.append(joint_comparison(a.compare, a.joint))
            print("\n".join(tables))
        except (FileNotFoundError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        return 0
    if not a.run:
        p.error("give a run directory, or --compare RUN …")
    if a.route:
        if a.embodiment is None:
            p.error("--route needs --embodiment franka|ur5 (the template and the embodiment "
                    "mask depend on the robot)")
        try:
            print(route_run(a.run, a.route, a.embodiment, routing=a.routing, embed=a.embed)[1])
        except (FileNotFoundError, ValueError, TypeError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        return 0
    if a.embodiment:
        p.error("--embodiment goes with --route")
    if a.episodes < 1:
        p.error("--episodes must be positive")
    try:
        evaluate_run(a.run, episodes=a.episodes, seed=a.seed, methods=a.methods,
                     progress=not a.quiet, skills=a.skills, routing=a.routing,
                     embed=a.embed)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
