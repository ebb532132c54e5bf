"""The per-skill oracle (an upper bound, SPEC §8) and its report: `python -m sc_jax.oracle`.

    python -m sc_jax.oracle [--skills S1 S13 ...] [--base runs/base] [--episodes 200]

For each skill (default: every registered skill that has demonstrations in `demos`): a fresh
rank-8 LoRA on the frozen base, trained on that skill's demonstrations with its identity
known (`bc_loss`, Adam), then closed-loop success over `episodes` vectorised episodes with
held-out instruction phrasings — for the scripted expert, the base zero-shot (zero adapters:
exactly the base, same compiled rollout) and the oracle, on the same episodes. Trained
adapters (`<out>/<skill>/adapter`, an Orbax checkpoint) and evaluations
(`<out>/<skill>/eval.json`) are cached and reused while their configuration (base checkpoint,
data, training, evaluation settings) is unchanged, so the command is rerunnable per skill; the
report (`reports/oracle.md`) is rebuilt from every cached evaluation of the current base.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

KIND = "oracle-adapter"


@dataclass(frozen=True)
class OracleConfig:
    """Per-skill oracle training and evaluation."""

    skills: tuple[str, ...] = ()  # empty: every skill with demonstrations
    base: str = "runs/base"
    demos: str = "data/demos"
    out: str = "runs/oracle"
    report: str = "reports/oracle.md"
    train_episodes: int = 200  # demonstrations used per skill (the first ones)
    epochs: int = 30  # measured: 4 epochs at batch 128 (~100 steps) leave the LoRA far from fit
    lr: float = 1e-3
    batch_size: int = 32
    rank: int = 8
    episodes: int = 200  # evaluation episodes per policy
    replan_every: int = 1  # receding horizon (see reports/oracle.md for the measurement)
    split: str = "test"
    seed: int = 0
    retrain: bool = False
    reevaluate: bool = False
    text_cache: str = "data/text_cache.npz"
    progress: bool = True


def _fingerprint(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def available_skills(demos: str) -> list[str]:
    """Registered skills whose module imports and whose demonstrations exist."""
    import importlib

    import tasks

    out = []
    for s in tasks.SKILLS:
        if not (Path(demos) / s.skill_id / "meta.json").exists():
            continue
        try:
            importlib.import_module(f"tasks.skills.{s.module}")
        except ImportError:
            continue
        out.append(s.skill_id)
    return out


class Oracle:
    """Holds what every skill shares: the base, the text encoder, one compiled epoch."""

    def __init__(self, cfg: OracleConfig):
        import jax
        import optax

        from sc_jax import policy as policy_lib
        from sc_jax import pretrain, training
        from sc_jax import text as text_lib

        self.cfg = cfg
        self.params, self.policy, _ = pretrain.load_base(cfg.base)
        self.base_id = _fingerprint(Path(cfg.base) / "config.json")
        self.encoder = text_lib.TextEncoder(cache_path=cfg.text_cache)
        self.opt = optax.adam(cfg.lr)
        self.loss = training.bc_loss(self.policy, train="adapters")
        self.epoch = training.make_train_epoch(self.loss, self.opt, cfg.batch_size,
                                               mesh=training.host_mesh())
        self.template = jax.eval_shape(
            lambda: policy_lib.init_adapters(jax.random.key(0), self.policy, cfg.rank))

    # ----- training -----------------------------------------------------------------------
    def adapter_config(self, demos) -> dict:
        c = self.cfg
        return {"base": self.base_id, "policy": dataclasses.asdict(self.policy),
                "data": {"skill": demos.skill_id, "sha256": demos.meta["sha256"],
                         "episodes": min(c.train_episodes, demos.num_episodes)},
                "train": {"epochs": c.epochs, "lr": c.lr, "batch_size": c.batch_size,
                          "rank": c.rank, "seed": c.seed}}

    def adapter(self, skill: str) -> tuple[object, dict]:
        """The skill's trained adapters (cached) and their training record."""
        import jax

        from sc_jax import checkpoint, training
        from sc_jax import policy as policy_lib
        from tasks import dataset

        c = self.cfg
        try:
            demos = dataset.load(c.demos, skill)
        except dataset.DatasetError as err:
            raise dataset.DatasetError(
                f"{err}\n  generate it with: python -m tasks.generate --skill {skill} "
                f"--episodes {c.train_episodes} --out {c.demos}") from None
        config = self.adapter_config(demos)
        path = Path(c.out) / skill / "adapter"
        if checkpoint.exists(path) and not c.retrain:
            meta = checkpoint.load_config(path, KIND)
            if not checkpoint.config_mismatch(
                    {k: meta["config"].get(k) for k in config}, config):
                items, meta = checkpoint.restore(path, kind=KIND,
                                                 templates={"adapters": self.template})
                return items["adapters"], meta["config"]["record"]
        t0 = time.time()
        host = training.host_samples([dataset.first_episodes(demos, c.train_episodes)],
                                     self.encoder, self.policy.chunk)
        data = training.to_device(host)
        key = jax.random.fold_in(jax.random.key(c.seed), int(skill[1:]))
        k_init, k_fit = jax.random.split(key)
        adapters = policy_lib.init_adapters(k_init, self.policy, c.rank)
        state = training.init_state(adapters, self.opt)
        state, hist = training.fit(self.epoch, state, self.params, data, k_fit, c.epochs,
                                   progress=c.progress, desc=f"{skill} LoRA")
        seconds = time.time() - t0
        record = {"samples": int(data.count), "seconds": round(seconds, 1),
                  "epoch_seconds": [round(h["seconds"], 1) for h in hist],
                  "final": {k: round(v, 4) for k, v in hist[-1].items() if k != "seconds"}}
        checkpoint.save(path, {"adapters": state.trainable}, kind=KIND,
                        config={**config, "record": record}, overwrite=True)
        return state.trainable, record

    # ----- evaluation ---------------------------------------------------------------------
    def eval_config(self) -> dict:
        c = self.cfg
        return {"base": self.base_id, "episodes": c.episodes, "replan_every": c.replan_every,
                "split": c.split, "seed": c.seed}

    def evaluate(self, skill: str) -> dict:
        """Expert, base and oracle success on the same episodes (cached in eval.json)."""
        import jax
        import jax.numpy as jnp

        import tasks
        from sc_jax import agent
        from tasks import runner

        c = self.cfg
        path = Path(c.out) / skill / "eval.json"
        adapters, record = self.adapter(skill)
        config = {**self.eval_config(), "adapter": record}
        if path.exists() and not c.reevaluate:
            cached = json.loads(path.read_text())
            if cached.get("config") == config:
                return cached
        env = tasks.make(skill)
        key = jax.random.fold_in(jax.random.key(c.seed + 1), int(skill[1:]))
        episodes = runner.sample_episodes(env, key, c.episodes, c.split)
        t0 = time.time()
        ctx = {"variation": jnp.asarray(episodes.variation),
               "mode": jnp.full((c.episodes,), runner.EXPERT, jnp.int32)}
        expert = runner.rollout(runner.scripted_policy(env), env, key, c.episodes,
                                episodes=episodes, context=ctx)
        t_expert = time.time() - t0
        policy = agent.make_agent(self.policy, c.replan_every)
        context = agent.instruction_context(self.encoder, env.embodiment.name)(episodes)
        zero = jax.tree.map(jnp.zeros_like, adapters)  # exactly the base, same program
        results = {}
        for name, ad in (("base", zero), ("oracle", adapters)):
            t0 = time.time()
            res = runner.rollout(policy, env, key, c.episodes, episodes=episodes,
                                 params=agent.agent_params(self.params, ad), context=context)
            results[name] = _rates(res, time.time() - t0)
        out = {"skill": skill, "name": env.name, "embodiment": env.embodiment.name,
               "role": env.role, "config": config, "expert": _rates(expert, t_expert),
               **results}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=1))
        return out


def _rates(res, seconds: float) -> dict:
    from sc_jax.metrics import wilson_interval

    n, k = len(res.success), int(np.sum(res.success))
    return {"success": k / n, "n": n, "ci95": wilson_interval(k, n),
            "mean_length": float(np.mean(res.length)), "nan": float(np.mean(res.nan)),
            "seconds": round(seconds, 1)}


def write_report(cfg: OracleConfig, base_id: str) -> str:
    """`reports/oracle.md` from every cached evaluation of the current base."""
    import tasks

    rows = []
    for s in tasks.SKILLS:
        p = Path(cfg.out) / s.skill_id / "eval.json"
        if p.exists():
            r = json.loads(p.read_text())
            if r["config"]["base"] == base_id:
                rows.append(r)
    pct = lambda x: f"{100 * x:.1f}"  # noqa: E731
    ci = lambda r: f"{pct(r['ci95'][0])}–{pct(r['ci95'][1])}"  # noqa: E731
    lines = [
        "# Per-skill oracle: expert, base zero-shot and a per-skill LoRA on the frozen base",
        "",
        f"Generated by `python -m sc_jax.oracle` (base `{cfg.base}`, id `{base_id}`). Success "
        "rates in % over vectorised episodes with held-out instruction phrasings "
        "(`split=test`), the same episodes for all three policies; 95% Wilson intervals. "
        "Oracle: a fresh rank-8 LoRA per skill trained on that skill's demonstrations "
        "with its identity known; train s = LoRA training wall time (data to device, compile "
        "if not cached, epochs). Timings on 2 shared CPU cores are noisy.",
        "",
        "| skill | name | arm | episodes | expert | base | oracle | oracle 95% CI | "
        "oracle/expert | LoRA samples | train s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ratio = r["oracle"]["success"] / r["expert"]["success"] if r["expert"]["success"] else 0
        rec = r["config"]["adapter"]
        lines.append(
            f"| {r['skill']} | {r['name']} | {r['embodiment']} | {r['expert']['n']} | "
            f"{pct(r['expert']['success'])} | {pct(r['base']['success'])} | "
            f"{pct(r['oracle']['success'])} | {ci(r['oracle'])} | {ratio:.2f} | "
            f"{rec['samples']} | {rec['seconds']} |")
    stream = [r for r in rows if r["role"] == "train"]
    if stream:
        m = {k: float(np.mean([r[k]["success"] for r in stream]))
             for k in ("expert", "base", "oracle")}
        ratio = m["oracle"] / m["expert"] if m["expert"] else 0.0
        ok = "met" if ratio >= 0.8 else "NOT met"
        ids = ", ".join(r["skill"] for r in stream)
        lines += ["", f"Mean over the stream skills evaluated ({len(stream)} of S1–S16: {ids}): "
                  f"expert {pct(m['expert'])}, base {pct(m['base'])}, oracle {pct(m['oracle'])}"
                  f"; oracle/expert = {ratio:.2f} (target ≥ 0.80: {ok})."]
    missing = [s.skill_id for s in tasks.SKILLS if s.skill_id not in {r["skill"] for r in rows}]
    if missing:
        lines += ["", f"Not evaluated yet (no demonstrations or no environment): "
                  f"{', '.join(missing)}."]
    text = "\n".join(lines) + "\n"
    Path(cfg.report).parent.mkdir(parents=True, exist_ok=True)
    Path(cfg.report).write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    import tyro

    cfg = tyro.cli(OracleConfig, args=sys.argv[1:] if argv is None else argv,
                   description=__doc__)
    from sc_jax import runtime

    runtime.configure()
    import tasks

    oracle = Oracle(cfg)
    try:
        skills = ([tasks.info(s).skill_id for s in cfg.skills] if cfg.skills
                  else available_skills(cfg.demos))
    except KeyError as err:
        print(f"error: {err.args[0]}", file=sys.stderr)
        return 2
    for s in skills:
        r = oracle.evaluate(s)
        print(json.dumps({"skill": s, **{k: r[k]["success"] for k in ("expert", "base",
                                                                       "oracle")},
                          "lora_seconds": r["config"]["adapter"]["seconds"]}), flush=True)
        runtime.relieve_map_pressure(where=f"after {s}")
    print(write_report(cfg, oracle.base_id))
    return 0


if __name__ == "__main__":
    sys.exit(main())
