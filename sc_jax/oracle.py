"""The per-skill oracle (an upper bound, SPEC §8) and its report: `python -m sc_jax.oracle`.

    python -m sc_jax.oracle [--skills S1 S13 ...] [--base runs/base] [--seeds 0 1 2]

For each skill (default: every registered skill that has demonstrations in `demos`, S17 and
S18 included) and each seed: a fresh rank-8 LoRA on the frozen base, trained on that skill's
first `train_episodes` demonstrations (`real_train_episodes` for a UR5 skill) with its identity
known (`bc_loss`, Adam), then closed-loop success over `episodes` vectorised episodes with
held-out instruction phrasings — for the scripted expert, the base zero-shot (zero adapters:
exactly the base, same compiled rollout) and the oracle, on the same episodes. The seed draws
the LoRA's init and minibatch order and the evaluation episodes. Trained adapters
(`<out>/seed<k>/<skill>/adapter`, an Orbax checkpoint) and evaluations
(`<out>/seed<k>/<skill>/eval.json`) are cached and reused while their configuration (base
checkpoint, data, training, evaluation settings) is unchanged, so the command is rerunnable;
the report (`reports/oracle.md`) is rebuilt from the cached evaluations of the current base and
the requested seeds: per skill the mean over seeds, the per-seed oracle successes and a Wilson
interval over the pooled episodes; the S1–S16 means per seed and their spread.
"""

from __future__ import annotations

import dataclasses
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
    train_episodes: int = 200  # demonstrations used per Franka skill (the first ones)
    real_train_episodes: int | None = None  # per UR5 skill; None: `train_episodes`
    epochs: int = 30  # measured: 4 epochs at batch 128 (~100 steps) leave the LoRA far from fit
    # Epochs per UR5 skill; None: `epochs`. With fewer UR5 demonstrations, more epochs give
    # those skills as many optimizer steps as the Franka skills get.
    real_epochs: int | None = None
    lr: float = 1e-3  # Adam, constant (a cosine decay did worse: reports/lr_schedule.json)
    # EMA decay of the LoRA weights, the result instead of the last iterate (`training.with_ema`;
    # 0: the last iterate). A stream run's `train.ema` (`config_for`); `reports/ema_oracle.md`.
    ema: float = 0.0
    batch_size: int = 32  # minibatch rows
    # Half-range (m) of the random scene shift of each training sample (`training.shift_scenes`;
    # 0: none). A stream run's `train.shift` (`config_for`).
    shift: float = 0.0
    # Split each minibatch over the host devices (False: the epoch on one device,
    # `training.placed_epoch`). A stream run's `train.shard` (`config_for`): the `demo` preset
    # trains on one device since 6cfcfef, which sums the gradients in another order.
    shard: bool = True
    rank: int = 8  # LoRA rank r (SPEC §2)
    episodes: int = 200  # evaluation episodes per policy
    replan_every: int = 1  # receding horizon (see reports/oracle.md for the measurement)
    split: str = "test"
    seeds: tuple[int, ...] = (0,)  # one oracle per seed; the report gives mean and spread
    retrain: bool = False
    reevaluate: bool = False
    text_cache: str = "data/text_cache.npz"
    progress: bool = True


def config_for(data, train, **overrides) -> OracleConfig:
    """The oracle at a stream run's data size and optimisation: `data` a `train.DataConfig`
    (demonstration root, Franka / UR5 episodes), `train` a `training.TrainConfig` (epochs, lr,
    batch size); `overrides`: any other `OracleConfig` field (or these, e.g. `demos`)."""
    return OracleConfig(**{"demos": data.root, "train_episodes": data.sim_episodes,
                           "real_train_episodes": data.real_episodes, "epochs": train.epochs,
                           "lr": train.lr, "batch_size": train.batch_size, "ema": train.ema,
                           "shift": train.shift, "shard": train.shard,
                           **overrides})


# Fields of the cached LoRAs' training record written only when set: the oracles cached before
# the field existed keep their key. `read_train_key` fills them back in at their defaults.
OPTIONAL_TRAIN = {"ema": 0.0, "shift": 0.0, "shard": True}


def train_key(cfg: OracleConfig, skill: str, seed: int) -> dict:
    """The training part of the cache key of `skill`'s LoRA for `seed` (its `config.json`'s
    `"train"`): epochs, lr, batch size, rank, seed, and the `OPTIONAL_TRAIN` fields when set."""
    key = {"epochs": train_epochs(cfg, skill), "lr": cfg.lr, "batch_size": cfg.batch_size,
           "rank": cfg.rank, "seed": seed}
    key.update({k: getattr(cfg, k) for k, default in OPTIONAL_TRAIN.items()
                if getattr(cfg, k) != default})
    return key


def read_train_key(stored: dict) -> dict:
    """A stored `train_key` with every `OPTIONAL_TRAIN` field (absent: its default)."""
    return {**OPTIONAL_TRAIN, **stored}


def training_mismatch(cfg: OracleConfig, skill: str, seed: int, stored: dict,
                      keys: tuple[str, ...] | None = None) -> list[tuple[str, object, object]]:
    """Where a cached LoRA of `skill` was trained otherwise than `cfg` trains it for `seed`:
    `(field, stored value, cfg's value)` for each differing field of `keys` (default: all of
    them), in order. The fields are `"episodes"` (the demonstrations it trained on) and those of
    `train_key`. `stored` is the LoRA's `config.json` `"config"`; a field it lacks is None.
    Used by `evaluate.py --compare --oracle` and `sc_jax.joint` to pair an oracle with a run."""
    want = {"episodes": train_episodes(cfg, skill), **read_train_key(train_key(cfg, skill, seed))}
    data, train = stored.get("data"), stored.get("train")
    got = {"episodes": data.get("episodes") if isinstance(data, dict) else None,
           **read_train_key(train if isinstance(train, dict) else {})}
    return [(k, got.get(k), want[k]) for k in (keys or tuple(want)) if got.get(k) != want[k]]


def command(cfg, module: str = "sc_jax.oracle") -> str:
    """The `python -m <module>` command line that runs the config dataclass `cfg` (an
    `OracleConfig`, or `sc_jax.joint.JointConfig` with `module="sc_jax.joint"`): its fields that
    differ from the class's defaults, as the tyro options of the module's `main`."""
    default, words = type(cfg)(), []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if v == getattr(default, f.name):
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(v, bool):
            words.append(flag if v else flag.replace("--", "--no-", 1))
        elif isinstance(v, tuple):
            words += [flag, *map(str, v)]
        else:
            words += [flag, f"{v:g}" if isinstance(v, float) else str(v)]
    return f"python -m {module} " + " ".join(words)


def episode_key(seed: int, skill: str):
    """The PRNG key of the evaluation episodes of `skill` for oracle seed `seed`."""
    import jax

    return jax.random.fold_in(jax.random.key(seed + 1), int(skill[1:]))


def skill_dir(out: str | Path, seed: int, skill: str) -> Path:
    """Where one seed's oracle of one skill is cached."""
    return Path(out) / f"seed{seed}" / skill


def _by_embodiment(skill: str, franka: int, ur5: int | None) -> int:
    """`ur5` for a UR5 skill when it is set, else `franka` (the oracle's per-embodiment knobs)."""
    import tasks

    return ur5 if tasks.info(skill).embodiment == "ur5" and ur5 is not None else franka


def train_episodes(cfg: OracleConfig, skill: str) -> int:
    """Demonstrations the oracle of `skill` trains on (by embodiment)."""
    return _by_embodiment(skill, cfg.train_episodes, cfg.real_train_episodes)


def train_epochs(cfg: OracleConfig, skill: str) -> int:
    """Epochs the oracle of `skill` trains for (by embodiment)."""
    return _by_embodiment(skill, cfg.epochs, cfg.real_epochs)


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

        from sc_jax import knowledge, pretrain, training
        from sc_jax import policy as policy_lib
        from sc_jax import text as text_lib

        self.cfg = cfg
        self.params, self.policy, _ = pretrain.load_base(cfg.base)
        # The base's identity is its weights: its config.json also holds how long pretraining
        # took, so two bit-identical bases made by two runs hashed apart there (2026-12-20: a
        # copied `runs/base_demo` retrained every cached LoRA).
        self.base_id = knowledge.tree_hash(self.params)[:16]
        self.encoder = text_lib.TextEncoder(cache_path=cfg.text_cache)
        self.opt = training.make_optimizer(cfg)  # Adam at cfg.lr, the EMA of cfg.ema
        self.loss = training.shifted_loss(training.bc_loss(self.policy, train="adapters"),
                                          cfg.shift)
        self.epoch = training.placed_epoch(self.loss, self.opt, cfg.batch_size, cfg.shard)
        self.template = jax.eval_shape(
            lambda: policy_lib.init_adapters(jax.random.key(0), self.policy, cfg.rank))
        self.shapes: dict[str, int] | None = None  # sample-set shape shared by skills

    def share_shapes(self, skills: list[str]) -> dict[str, int] | None:
        """Pad every skill's training set to one shape, the largest of `skills`' (those with
        demonstrations; `methods.base.stream_shapes`), so that one compiled epoch serves all
        the skills of an object-slot count. The trained adapters are the same bit for bit
        (`tests/test_training.py`)."""
        from sc_jax.methods import base
        from tasks import dataset

        sets = []
        for s in skills:
            try:
                d = dataset.load(self.cfg.demos, s)
            except dataset.DatasetError:
                continue  # `adapter` says what is missing when it gets there
            sets.append(dataset.first_episodes(d, min(train_episodes(self.cfg, s),
                                                      d.num_episodes)))
        self.shapes = base.stream_shapes(sets) if sets else None
        return self.shapes

    # ----- training -----------------------------------------------------------------------
    def adapter_config(self, demos, seed: int) -> dict:
        c = self.cfg
        n = min(train_episodes(c, demos.skill_id), demos.num_episodes)
        return {"base": self.base_id, "policy": dataclasses.asdict(self.policy),
                "data": {"skill": demos.skill_id, "sha256": demos.meta["sha256"],
                         "episodes": n},
                "train": train_key(c, demos.skill_id, seed)}

    def adapter(self, skill: str, seed: int) -> tuple[object, dict]:
        """The skill's trained adapters (cached) and their training record."""
        from sc_jax import checkpoint
        from tasks import dataset

        c = self.cfg
        try:
            demos = dataset.load(c.demos, skill)
        except dataset.DatasetError as err:
            raise dataset.DatasetError(
                f"{err}\n  generate it with: python -m tasks.generate --skill {skill} "
                f"--episodes {train_episodes(c, skill)} --out {c.demos}") from None
        config = self.adapter_config(demos, seed)
        path = skill_dir(c.out, seed, skill) / "adapter"
        if checkpoint.exists(path) and not c.retrain:
            meta = checkpoint.load_config(path, KIND)
            if not checkpoint.config_mismatch(
                    {k: meta["config"].get(k) for k in config}, config):
                items, meta = checkpoint.restore(path, kind=KIND,
                                                 templates={"adapters": self.template})
                return items["adapters"], meta["config"]["record"]
        adapters, record = self.train_adapter(demos, seed)
        checkpoint.save(path, {"adapters": adapters}, kind=KIND,
                        config={**config, "record": record}, overwrite=True)
        return adapters, record

    def training_set(self, demos, seed: int):
        """`(samples, k_init, k_fit)`: the first `train_episodes` of `demos` on device, and the
        keys of the LoRA's init and of its minibatch order for `seed` (what `train_adapter`
        trains on; `benchmarks/` train other variants on exactly the same)."""
        import jax

        from sc_jax import training
        from tasks import dataset

        n = min(train_episodes(self.cfg, demos.skill_id), demos.num_episodes)
        host = training.host_samples([dataset.first_episodes(demos, n)],
                                     self.encoder, self.policy.chunk)
        key = jax.random.fold_in(jax.random.key(seed), int(demos.skill_id[1:]))
        k_init, k_fit = jax.random.split(key)
        return training.to_device(host, **(self.shapes or {})), k_init, k_fit

    def train_adapter(self, demos, seed: int, optimizer=None) -> tuple[object, dict]:
        """A fresh rank-`cfg.rank` LoRA trained on the first `train_episodes` of `demos` (not
        cached): its adapters and training record. The seed draws the init and the minibatch
        order. `optimizer`: an optax transformation in place of the configured constant-rate
        Adam (e.g. `benchmarks/lr_schedule.py`'s schedules; its epoch is compiled anew)."""

        from sc_jax import policy as policy_lib
        from sc_jax import training

        c, skill = self.cfg, demos.skill_id
        t0 = time.time()
        data, k_init, k_fit = self.training_set(demos, seed)
        adapters = policy_lib.init_adapters(k_init, self.policy, c.rank)
        opt, epoch = self.opt, self.epoch
        if optimizer is not None:
            opt = training.with_ema(optimizer, c.ema)
            epoch = training.placed_epoch(self.loss, opt, c.batch_size, c.shard)
        state = training.init_state(adapters, opt)
        state, hist = training.fit(epoch, state, self.params, data, k_fit,
                                   train_epochs(c, skill),
                                   progress=c.progress, desc=f"{skill} LoRA")
        seconds = time.time() - t0
        record = {"samples": int(data.count), "seconds": round(seconds, 1),
                  "epoch_seconds": [round(h["seconds"], 1) for h in hist],
                  "epoch_nll": [round(h["nll"], 4) for h in hist],  # the training curve
                  "final": {k: round(v, 4) for k, v in hist[-1].items() if k != "seconds"}}
        return training.ema_params(state, c.ema), record

    # ----- evaluation ---------------------------------------------------------------------
    def eval_config(self, seed: int) -> dict:
        c = self.cfg
        return {"base": self.base_id, "episodes": c.episodes, "replan_every": c.replan_every,
                "split": c.split, "seed": seed}

    def context(self, env, episodes):
        """The agent's per-episode context for `episodes` of `env` (instruction embeddings)."""
        from sc_jax import agent

        return agent.instruction_context(self.encoder, env.embodiment.name)(episodes)

    def rollout(self, env, key, episodes, adapters, context=None, *, base=None, policy=None):
        """The base with `adapters` acting in `episodes` of `env` (closed loop, instruction from
        each episode's phrasing): `tasks.runner.RolloutResult`. `context`: `self.context(env,
        episodes)`, if the caller already has it. `base` / `policy`: other base parameters /
        architecture than the oracle's (e.g. a fine-tuned base, or another LoRA rank)."""
        from sc_jax import agent
        from tasks import runner

        if context is None:
            context = self.context(env, episodes)
        base = self.params if base is None else base
        policy = self.policy if policy is None else policy
        return runner.rollout(agent.make_agent(policy, self.cfg.replan_every), env, key,
                              len(episodes.variation), episodes=episodes,
                              params=agent.agent_params(base, adapters), context=context)

    def evaluate(self, skill: str, seed: int) -> dict:
        """Expert, base and oracle success on the same episodes (cached in eval.json)."""
        import jax
        import jax.numpy as jnp

        import tasks
        from tasks import runner

        c = self.cfg
        path = skill_dir(c.out, seed, skill) / "eval.json"
        adapters, record = self.adapter(skill, seed)
        config = {**self.eval_config(seed), "adapter": record}
        if path.exists() and not c.reevaluate:
            cached = json.loads(path.read_text())
            if cached.get("config") == config:
                return cached
        env = tasks.make(skill)
        key = episode_key(seed, skill)
        episodes = runner.sample_episodes(env, key, c.episodes, c.split)
        t0 = time.time()
        ctx = {"variation": jnp.asarray(episodes.variation),
               "mode": jnp.full((c.episodes,), runner.EXPERT, jnp.int32)}
        expert = runner.rollout(runner.scripted_policy(env), env, key, c.episodes,
                                episodes=episodes, context=ctx)
        t_expert = time.time() - t0
        zero = jax.tree.map(jnp.zeros_like, adapters)  # exactly the base, same program
        agent_ctx = self.context(env, episodes)  # the same instructions for both
        results = {}
        for name, ad in (("base", zero), ("oracle", adapters)):
            t0 = time.time()
            res = self.rollout(env, key, episodes, ad, agent_ctx)
            results[name] = rates(res, time.time() - t0)
        out = {"skill": skill, "name": env.name, "embodiment": env.embodiment.name,
               "role": env.role, "config": config, "expert": rates(expert, t_expert),
               **results}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=1))
        return out


def rates(res, seconds: float) -> dict:
    from sc_jax.metrics import wilson_interval

    n, k = len(res.success), int(np.sum(res.success))
    return {"success": k / n, "n": n, "ci95": wilson_interval(k, n),
            "mean_length": float(np.mean(res.length)), "nan": float(np.mean(res.nan)),
            "seconds": round(seconds, 1)}


def collect(cfg: OracleConfig, base_id: str) -> dict[str, list[dict]]:
    """Cached evaluations of the current base per skill, one per requested seed found."""
    import tasks

    rows = {}
    for s in tasks.SKILLS:
        found = []
        for seed in cfg.seeds:
            p = skill_dir(cfg.out, seed, s.skill_id) / "eval.json"
            if p.exists():
                r = json.loads(p.read_text())
                if r["config"]["base"] == base_id:
                    found.append(r)
        if found:
            rows[s.skill_id] = found
    return rows


def summarize(rows: dict[str, list[dict]], seeds: tuple[int, ...]) -> dict:
    """Per-skill means over seeds, pooled Wilson intervals and the S1–S16 means per seed.

    A skill's `oracle` is the mean of its per-seed success rates, its `ci95` the Wilson interval
    of all its oracle episodes pooled. `stream_by_seed[k]` is seed k's mean over the stream
    skills, given only where seed k has every stream skill that any seed has; `stream` holds
    the means over the stream skills of the per-skill means, and `stream_sd` the sample
    standard deviation of the complete per-seed means (None below two).
    """
    from sc_jax.metrics import wilson_interval

    per_skill = {}
    for sid, found in rows.items():
        k = sum(int(round(r["oracle"]["success"] * r["oracle"]["n"])) for r in found)
        n = sum(r["oracle"]["n"] for r in found)
        per_skill[sid] = {
            "role": found[0]["role"],
            "seeds": [r["config"]["seed"] for r in found],
            "oracle_by_seed": [r["oracle"]["success"] for r in found],
            **{m: float(np.mean([r[m]["success"] for r in found]))
               for m in ("expert", "base", "oracle")},
            "ci95": wilson_interval(k, n), "episodes": n,
            "samples": found[0]["config"]["adapter"]["samples"],
            "train_seconds": float(np.median([r["config"]["adapter"]["seconds"]
                                              for r in found])),
        }
    stream = [s for s, r in per_skill.items() if r["role"] == "train"]
    by_seed = {}
    for seed in seeds:
        vals = [dict(zip(per_skill[s]["seeds"], per_skill[s]["oracle_by_seed"],
                         strict=True)).get(seed) for s in stream]
        if stream and all(v is not None for v in vals):
            by_seed[seed] = float(np.mean(vals))
    means = {m: float(np.mean([per_skill[s][m] for s in stream])) if stream else None
             for m in ("expert", "base", "oracle")}
    sd = float(np.std(list(by_seed.values()), ddof=1)) if len(by_seed) > 1 else None
    return {"per_skill": per_skill, "stream_skills": stream, "stream": means,
            "stream_by_seed": by_seed, "stream_sd": sd}


def write_report(cfg: OracleConfig, base_id: str) -> str:
    """`reports/oracle.md` from the cached evaluations of the current base and seeds."""
    import tasks

    rows = collect(cfg, base_id)
    summ = summarize(rows, cfg.seeds)
    pct = lambda x: f"{100 * x:.1f}"  # noqa: E731
    real = cfg.train_episodes if cfg.real_train_episodes is None else cfg.real_train_episodes
    epochs = str(cfg.epochs) if cfg.real_epochs is None else \
        f"{cfg.epochs} (Franka) / {cfg.real_epochs} (UR5)"
    lines = [
        "# Per-skill oracle: expert, base zero-shot and a per-skill LoRA on the frozen base",
        "",
        f"Generated by `python -m sc_jax.oracle` (base `{cfg.base}`, id `{base_id}`; seeds "
        f"{', '.join(map(str, cfg.seeds))}; the first {cfg.train_episodes} demonstrations per "
        f"Franka skill and {real} per UR5 skill from `{cfg.demos}`, {epochs} epochs, "
        f"lr {cfg.lr:g}, batch {cfg.batch_size}, rank {cfg.rank}"
        f"{f', the EMA of the weights at decay {cfg.ema:g}' if cfg.ema else ', the last iterate'}"
        f"{'' if cfg.shard else ', each epoch on one host device'}"
        "). Success rates in % over "
        "vectorised episodes with held-out instruction phrasings (`split=test`), the same "
        "episodes for all three policies within a seed; each seed draws its own LoRA init, "
        "minibatch order and evaluation episodes. Expert, base and oracle: means over the "
        "seeds; per seed: each seed's oracle; 95% CI: Wilson interval over the pooled oracle "
        "episodes. Oracle: a fresh rank-8 LoRA per skill trained on that skill's "
        "demonstrations with its identity known; train s = median LoRA training wall time "
        "(data to device, compile if not cached, epochs). Timings on 2 shared CPU cores are "
        "noisy. S17 and S18 (role `test`) are never trained in the stream; their oracle rows "
        "are for reference and are not in the S1–S16 mean.",
        "",
        "| skill | name | arm | role | episodes | expert | base | oracle | per seed | "
        "oracle 95% CI | oracle/expert | LoRA samples | train s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for sid, r in summ["per_skill"].items():
        info = tasks.info(sid)
        ratio = r["oracle"] / r["expert"] if r["expert"] else 0.0
        lines.append(
            f"| {sid} | {info.name} | {info.embodiment} | {r['role']} | {r['episodes']} | "
            f"{pct(r['expert'])} | {pct(r['base'])} | {pct(r['oracle'])} | "
            f"{' / '.join(pct(v) for v in r['oracle_by_seed'])} | "
            f"{pct(r['ci95'][0])}–{pct(r['ci95'][1])} | {ratio:.2f} | {r['samples']} | "
            f"{r['train_seconds']:.1f} |")
    m, stream = summ["stream"], summ["stream_skills"]
    if stream:
        ratio = m["oracle"] / m["expert"] if m["expert"] else 0.0
        ok = "met" if ratio >= 0.8 else "NOT met"
        lines += ["", f"Mean over the stream skills evaluated ({len(stream)} of S1–S16: "
                  f"{', '.join(stream)}): expert {pct(m['expert'])}, base {pct(m['base'])}, "
                  f"oracle {pct(m['oracle'])}; oracle/expert = {ratio:.2f} "
                  f"(target ≥ 0.80: {ok})."]
        if summ["stream_by_seed"]:
            per = ", ".join(f"seed {k}: {pct(v)}" for k, v in summ["stream_by_seed"].items())
            sd = summ["stream_sd"]
            lines += ["", f"Oracle mean over those skills per seed: {per}"
                      + (f" (sample s.d. {pct(sd)} points)." if sd is not None else ".")]
    missing = [s.skill_id for s in tasks.SKILLS if s.skill_id not in summ["per_skill"]]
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
    if not cfg.seeds:
        print("error: --seeds needs at least one seed", file=sys.stderr)
        return 2
    oracle.share_shapes(skills)  # one compiled epoch per object-slot count (4 or 8)
    legacy = sorted(p.parent.name for p in Path(cfg.out).glob("S*/eval.json"))
    if legacy:
        print(f"[oracle] {cfg.out} holds caches of the earlier single-seed layout "
              f"(<out>/<skill>: {', '.join(legacy)}), which are not read; they are seed 0's "
              f"unless --seed was given: `mkdir -p {cfg.out}/seed0 && mv {cfg.out}/S* "
              f"{cfg.out}/seed0/` keeps them", file=sys.stderr)
    for seed in cfg.seeds:
        for s in skills:
            r = oracle.evaluate(s, seed)
            print(json.dumps({"skill": s, "seed": seed,
                              **{k: r[k]["success"] for k in ("expert", "base", "oracle")},
                              "lora_seconds": r["config"]["adapter"]["seconds"]}), flush=True)
            runtime.relieve_map_pressure(where=f"after {s}, seed {seed}")
    print(write_report(cfg, oracle.base_id))
    return 0


if __name__ == "__main__":
    sys.exit(main())
