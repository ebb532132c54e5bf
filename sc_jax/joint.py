"""The multi-task joint upper bound (SPEC §8, not in the paper): `python -m sc_jax.joint`.

    python -m sc_jax.joint [--seeds 0 1] [--oracle runs/oracle] [--skills S1 … S16]

One rank-8 LoRA on the frozen base, trained once on the demonstrations of all the stream's
skills together (their samples shuffled into one set; each sample conditioned on its own
templated instruction, as in the stream), then evaluated task-id-free — the one adapter for
every instruction, every layer injecting, as Seq-FT's agent acts — on every skill, S17 and
S18 included, over the per-skill oracle's episodes (`sc_jax.oracle.episode_key`: the same
scenes and phrasings). It is what continual learning would reach without a stream: no
forgetting, only the one adapter's sharing of its capacity among the skills. Beside the
per-skill oracle (`--oracle DIR`, the cache of `python -m sc_jax.oracle`) it says how much of
the oracle's success one shared adapter keeps.

The defaults are the `demo` preset's (`train.py demo`): its base and demonstrations, the first
100 Franka / 50 UR5 demonstrations of each skill, 20 epochs over the joint set (each sample as
often as in its stage), Adam 1e-3, batch 32, the EMA of the weights at 0.99. One epoch count
serves both embodiments (the oracle's `--real-epochs` has no counterpart here). The trained
adapter (`<out>/seed<k>/adapter`) and the evaluations (`<out>/seed<k>/<skill>/eval.json`) are
cached while their configuration is unchanged; the report (`reports/joint.md`) is rebuilt from
the cached evaluations of the current base and the requested seeds.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sc_jax import oracle as oracle_lib

KIND = "joint-adapter"
STREAM = tuple(f"S{i}" for i in range(1, 17))


@dataclass(frozen=True)
class JointConfig:
    """Multi-task joint training of one adapter and its task-id-free evaluation."""

    skills: tuple[str, ...] = STREAM  # trained together
    eval_skills: tuple[str, ...] = ()  # evaluated; empty: every registered skill
    base: str = "runs/base_demo"
    demos: str = "data/demos"
    out: str = "runs/joint"
    report: str = "reports/joint.md"
    oracle: str = ""  # the per-skill oracle's cache (`sc_jax.oracle --out`) to set beside
    train_episodes: int = 100  # first demonstrations per Franka skill
    real_train_episodes: int = 50  # per UR5 skill
    epochs: int = 20  # passes over the joint set
    lr: float = 1e-3
    ema: float = 0.99  # EMA decay of the weights (0: the last iterate)
    batch_size: int = 32
    shift: float = 0.0  # `training.shift_scenes` half-range (m)
    # Each minibatch split over the host devices; False (the `demo` preset's since 6cfcfef):
    # the epoch on one device (`training.placed_epoch`).
    shard: bool = False
    # LoRA rank of the one adapter; the scale s = α / r stays the base policy's (α = s·r).
    # 8: one skill's adapter; 128: the parameters of SkillsCrafter's 16 rank-8 adapters.
    rank: int = 8
    episodes: int = 200  # evaluation episodes per skill
    replan_every: int = 1
    split: str = "test"
    seeds: tuple[int, ...] = (0,)
    retrain: bool = False
    reevaluate: bool = False
    text_cache: str = "data/text_cache.npz"
    progress: bool = True


def oracle_config(cfg: JointConfig) -> oracle_lib.OracleConfig:
    """The per-skill oracle (rank 8) of the same data size, optimisation and evaluation: the
    oracle that `cfg`'s joint adapter is set against, and whose machinery (base, text encoder,
    compiled epoch, rollouts) it uses."""
    return oracle_lib.OracleConfig(
        skills=cfg.skills, base=cfg.base, demos=cfg.demos, out=cfg.oracle or "runs/oracle",
        train_episodes=cfg.train_episodes, real_train_episodes=cfg.real_train_episodes,
        epochs=cfg.epochs, lr=cfg.lr, ema=cfg.ema, batch_size=cfg.batch_size, shift=cfg.shift,
        shard=cfg.shard, episodes=cfg.episodes, replan_every=cfg.replan_every, split=cfg.split,
        seeds=cfg.seeds, text_cache=cfg.text_cache, progress=cfg.progress)


def config_for(data, train, **overrides) -> JointConfig:
    """The joint bound of a stream run (as `oracle.config_for` is its oracle): `data` a
    `train.DataConfig`, `train` a `training.TrainConfig`; `overrides`: any other field."""
    return JointConfig(**{"demos": data.root, "train_episodes": data.sim_episodes,
                          "real_train_episodes": data.real_episodes, "epochs": train.epochs,
                          "lr": train.lr, "batch_size": train.batch_size, "ema": train.ema,
                          "shift": train.shift, "shard": train.shard, **overrides})


def command(cfg: JointConfig) -> str:
    """The `python -m sc_jax.joint` command line that trains and evaluates `cfg`."""
    return oracle_lib.command(cfg, module="sc_jax.joint")


def training_mismatch(cfg: JointConfig, stored: dict) -> list[tuple[str, object, object]]:
    """Where a cached joint adapter (its `config.json` `"config"`, `stored`) was trained
    otherwise than `cfg` trains it: `(field, stored, cfg's)` for the skills, each skill's
    demonstrations (`episodes S13`) and the optimisation (epochs, lr, batch size, EMA, shift,
    sharding; a record without `shard` was trained sharded).
    The rank and the seed are not compared (the seed is the directory's)."""
    oc = oracle_config(cfg)
    data = stored.get("data") if isinstance(stored.get("data"), list) else []
    got = {d.get("skill"): d.get("episodes") for d in data if isinstance(d, dict)}
    bad = []
    if sorted(got) != sorted(cfg.skills):
        bad.append(("skills", " ".join(sorted(got, key=str)), " ".join(sorted(cfg.skills))))
    bad += [(f"episodes {s}", got[s], oracle_lib.train_episodes(oc, s))
            for s in cfg.skills if s in got and got[s] != oracle_lib.train_episodes(oc, s)]
    train = stored.get("train")
    train = oracle_lib.read_train_key(train if isinstance(train, dict) else {})
    optimisation = ("epochs", "lr", "batch_size", "ema", "shift", "shard")
    bad += [(k, train.get(k), getattr(cfg, k)) for k in optimisation
            if train.get(k) != getattr(cfg, k)]
    return bad


def seed_dir(out: str | Path, seed: int) -> Path:
    return Path(out) / f"seed{seed}"


def training_key(seed: int):
    """`(k_init, k_fit)`: the keys of the joint LoRA's init and minibatch order for `seed`.
    Folded with 0, a number no skill has, so they differ from every oracle's keys."""
    import jax

    return jax.random.split(jax.random.fold_in(jax.random.key(seed), 0))


class Joint:
    """The joint adapter of each seed (cached) and its evaluation on each skill (cached)."""

    def __init__(self, cfg: JointConfig):
        import jax

        from sc_jax import policy as policy_lib
        from sc_jax import training

        if not cfg.skills:
            raise ValueError("joint training needs at least one skill (--skills)")
        if cfg.rank < 1:
            raise ValueError(f"rank must be ≥ 1, got {cfg.rank}")
        self.cfg = cfg
        self.oracle = o = oracle_lib.Oracle(oracle_config(cfg))
        self.base_id = o.base_id
        self.policy, self.epoch, self.template = o.policy, o.epoch, o.template
        if cfg.rank != o.policy.lora_rank:
            self.policy = dataclasses.replace(o.policy, lora_rank=cfg.rank,
                                              lora_alpha=o.policy.lora_scale * cfg.rank)
            loss = training.shifted_loss(training.bc_loss(self.policy, train="adapters"),
                                         cfg.shift)
            self.epoch = training.placed_epoch(loss, o.opt, cfg.batch_size, cfg.shard)
            self.template = jax.eval_shape(
                lambda: policy_lib.init_adapters(jax.random.key(0), self.policy))
        self._adapters: dict[int, tuple[object, dict]] = {}  # per seed, once loaded

    def demos(self) -> list:
        """The first `train_episodes` (`real_train_episodes` for UR5) demonstrations of each
        trained skill, in `cfg.skills` order."""
        from tasks import dataset

        oc, out = self.oracle.cfg, []
        for s in self.cfg.skills:
            n = oracle_lib.train_episodes(oc, s)
            try:
                d = dataset.load(self.cfg.demos, s)
            except dataset.DatasetError as err:
                raise dataset.DatasetError(
                    f"{err}\n  generate it with: python -m tasks.generate --skill {s} "
                    f"--episodes {n} --out {self.cfg.demos}") from None
            out.append(dataset.first_episodes(d, n))
        return out

    def training_set(self, demos: list):
        """The joint sample set on device (`training.Samples`): every skill's rows, one
        instruction table."""
        from sc_jax import training

        host = training.host_samples(demos, self.oracle.encoder, self.oracle.policy.chunk)
        return training.to_device(host)

    def adapter_config(self, demos: list, seed: int) -> dict:
        c = self.cfg
        return {"base": self.base_id, "policy": dataclasses.asdict(self.policy),
                "data": [{"skill": d.skill_id, "sha256": d.meta["sha256"],
                          "episodes": d.num_episodes} for d in demos],
                "train": {"epochs": c.epochs, "lr": c.lr, "batch_size": c.batch_size,
                          "rank": c.rank, "ema": c.ema, "shift": c.shift, "seed": seed,
                          **({} if c.shard else {"shard": False})}}

    def adapter(self, seed: int) -> tuple[object, dict]:
        """The joint adapters of `seed` (trained, or served from their checkpoint) and their
        training record."""
        from sc_jax import checkpoint

        if seed in self._adapters:
            return self._adapters[seed]
        demos = self.demos()
        config = self.adapter_config(demos, seed)
        path = seed_dir(self.cfg.out, seed) / "adapter"
        if checkpoint.exists(path) and not self.cfg.retrain:
            meta = checkpoint.load_config(path, KIND)
            if not checkpoint.config_mismatch(
                    {k: meta["config"].get(k) for k in config}, config):
                items, meta = checkpoint.restore(
                    path, kind=KIND, templates={"adapters": self.template})
                self._adapters[seed] = items["adapters"], meta["config"]["record"]
                return self._adapters[seed]
        adapters, record = self.train_adapter(demos, seed)
        checkpoint.save(path, {"adapters": adapters}, kind=KIND,
                        config={**config, "record": record}, overwrite=True)
        self._adapters[seed] = adapters, record
        return adapters, record

    def train_adapter(self, demos: list, seed: int) -> tuple[object, dict]:
        """A fresh LoRA trained on the joint set of `demos` (not cached)."""
        from sc_jax import policy as policy_lib
        from sc_jax import training

        c, o = self.cfg, self.oracle
        t0 = time.time()
        data = self.training_set(demos)
        k_init, k_fit = training_key(seed)
        state = training.init_state(policy_lib.init_adapters(k_init, self.policy), o.opt)
        state, hist = training.fit(self.epoch, state, o.params, data, k_fit, c.epochs,
                                   progress=c.progress, desc="joint LoRA")
        record = {"samples": int(data.count),
                  "samples_by_skill": {d.skill_id: int(d.num_steps) for d in demos},
                  "seconds": round(time.time() - t0, 1),
                  "epoch_nll": [round(h["nll"], 4) for h in hist],
                  "final": {k: round(v, 4) for k, v in hist[-1].items() if k != "seconds"}}
        return training.ema_params(state, c.ema), record

    def evaluate(self, skill: str, seed: int) -> dict:
        """The joint adapter's success on `skill` over the oracle's episodes of `seed` (cached
        in eval.json)."""
        import tasks
        from tasks import runner

        c = self.cfg
        path = seed_dir(c.out, seed) / skill / "eval.json"
        adapters, record = self.adapter(seed)
        config = {**self.oracle.eval_config(seed), "adapter": record}
        if path.exists() and not c.reevaluate:
            cached = json.loads(path.read_text())
            if cached.get("config") == json.loads(json.dumps(config)):
                return cached
        env = tasks.make(skill)
        key = oracle_lib.episode_key(seed, skill)
        episodes = runner.sample_episodes(env, key, c.episodes, c.split)
        t0 = time.time()
        res = self.oracle.rollout(env, key, episodes, adapters, policy=self.policy)
        out = {"skill": skill, "name": env.name, "embodiment": env.embodiment.name,
               "role": env.role, "config": config,
               "joint": oracle_lib.rates(res, time.time() - t0)}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=1))
        return out


# ----- the report ------------------------------------------------------------------------------
def oracle_row(cfg: JointConfig, base_id: str, skill: str, seed: int) -> tuple[dict | None, str]:
    """The per-skill oracle's evaluation of `skill` for `seed` in `cfg.oracle` when it was made
    on the joint's base and episodes, with the joint's data size and optimisation: `(eval,
    "")`, else `(None, why not)`."""
    odir = oracle_lib.skill_dir(cfg.oracle, seed, skill)
    try:
        ev = json.loads((odir / "eval.json").read_text())
        trained = json.loads((odir / "adapter" / "config.json").read_text())["config"]
    except (OSError, ValueError, KeyError):
        return None, "no oracle"
    oc = oracle_config(cfg)
    want_eval = {"base": base_id, "episodes": cfg.episodes, "replan_every": cfg.replan_every,
                 "split": cfg.split, "seed": seed}
    got_eval = {k: ev.get("config", {}).get(k) for k in want_eval}
    if got_eval != want_eval:
        bad = [k for k in want_eval if got_eval[k] != want_eval[k]]
        return None, "oracle evaluated otherwise (" + ", ".join(bad) + ")"
    bad = oracle_lib.training_mismatch(oc, skill, seed, trained)
    if bad:
        return None, "oracle trained otherwise (" + ", ".join(k for k, _, _ in bad) + ")"
    return ev, ""


def summarize(cfg: JointConfig, base_id: str) -> dict:
    """Per evaluated skill: the joint's mean success over the seeds found, per seed, a Wilson
    interval over the pooled episodes and, where the oracle of every such seed matches
    (`oracle_row`), the oracle's and the expert's means over the same seeds; and the means over
    the trained skills (all of them; and those with an oracle, joint beside oracle)."""
    import tasks
    from sc_jax.metrics import wilson_interval

    per_skill, notes = {}, {}
    for s in tasks.SKILLS:
        found = []
        for seed in cfg.seeds:
            p = seed_dir(cfg.out, seed) / s.skill_id / "eval.json"
            if p.exists():
                r = json.loads(p.read_text())
                if r["config"]["base"] == base_id:
                    found.append(r)
        if not found:
            continue
        k = sum(int(round(r["joint"]["success"] * r["joint"]["n"])) for r in found)
        n = sum(r["joint"]["n"] for r in found)
        row = {"role": s.role, "trained": s.skill_id in cfg.skills,
               "seeds": [r["config"]["seed"] for r in found],
               "joint_by_seed": [r["joint"]["success"] for r in found],
               "joint": float(np.mean([r["joint"]["success"] for r in found])),
               "ci95": wilson_interval(k, n), "episodes": n, "oracle": None, "expert": None}
        if cfg.oracle:
            orc = [oracle_row(cfg, base_id, s.skill_id, seed) for seed in row["seeds"]]
            if all(ev is not None for ev, _ in orc):
                row["oracle"] = float(np.mean([ev["oracle"]["success"] for ev, _ in orc]))
                row["expert"] = float(np.mean([ev["expert"]["success"] for ev, _ in orc]))
            elif row["trained"]:  # S17 / S18 have an oracle only when demonstrations exist
                notes[s.skill_id] = next(why for ev, why in orc if ev is None)
        per_skill[s.skill_id] = row
    trained = [s for s, r in per_skill.items() if r["trained"]]
    paired = [s for s in trained if per_skill[s]["oracle"] is not None]
    by_seed = {}  # a seed's mean over the trained skills, where it has every one of them
    for seed in cfg.seeds:
        vals = [dict(zip(per_skill[s]["seeds"], per_skill[s]["joint_by_seed"],
                         strict=True)).get(seed) for s in trained]
        if trained and all(v is not None for v in vals):
            by_seed[seed] = float(np.mean(vals))
    mean = lambda key, skills: (float(np.mean([per_skill[s][key] for s in skills]))  # noqa: E731
                                if skills else None)
    return {"per_skill": per_skill, "notes": notes, "trained": trained, "paired": paired,
            "joint_by_seed": by_seed,
            "joint_mean": mean("joint", trained), "paired_joint": mean("joint", paired),
            "paired_oracle": mean("oracle", paired)}


def write_report(cfg: JointConfig, base_id: str, record: dict | None = None) -> str:
    """`cfg.report` from the cached evaluations; `record`: a seed's training record, for its
    data size and final NLL."""
    import tasks

    summ = summarize(cfg, base_id)
    pct = lambda x: "—" if x is None else f"{100 * x:.1f}"  # noqa: E731
    lines = [
        "# Multi-task joint training: one adapter for every skill, task-id-free",
        "",
        f"Generated by `python -m sc_jax.joint` (base `{cfg.base}`, id `{base_id}`; seeds "
        f"{', '.join(map(str, cfg.seeds))}; one rank-{cfg.rank} LoRA trained on "
        f"{', '.join(cfg.skills)} together: the first {cfg.train_episodes} demonstrations per "
        f"Franka skill and {cfg.real_train_episodes} per UR5 skill from `{cfg.demos}`, "
        f"{cfg.epochs} epochs over the joint set, lr {cfg.lr:g}, batch {cfg.batch_size}"
        f"{f', the EMA of the weights at decay {cfg.ema:g}' if cfg.ema else ', the last iterate'}"
        "). Success in % over vectorised episodes with held-out instruction phrasings "
        f"(`split={cfg.split}`), the per-skill oracle's episodes of each seed; the one adapter "
        "acts on every instruction (no skill identity, no routing). Joint: mean over the seeds; "
        "95% CI: Wilson interval over the pooled episodes."
        + (f" Oracle and expert: `{cfg.oracle}`, the same episodes, where its LoRAs were "
           "trained with this data size and optimisation." if cfg.oracle else ""),
        "",
        "| skill | name | arm | trained | episodes | joint | per seed | joint 95% CI | "
        "oracle | joint − oracle | expert |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for sid, r in summ["per_skill"].items():
        info = tasks.info(sid)
        diff = None if r["oracle"] is None else r["joint"] - r["oracle"]
        lines.append(
            f"| {sid} | {info.name} | {info.embodiment} | {'yes' if r['trained'] else 'no'} | "
            f"{r['episodes']} | {pct(r['joint'])} | "
            f"{' / '.join(pct(v) for v in r['joint_by_seed'])} | "
            f"{pct(r['ci95'][0])}–{pct(r['ci95'][1])} | {pct(r['oracle'])} | "
            f"{'—' if diff is None else f'{100 * diff:+.1f}'} | {pct(r['expert'])} |")
    if summ["trained"]:
        per = ", ".join(f"seed {k}: {pct(v)}" for k, v in summ["joint_by_seed"].items())
        lines += ["", f"Mean over the trained skills evaluated ({len(summ['trained'])}): joint "
                  f"{pct(summ['joint_mean'])}" + (f" (per seed: {per})." if per else ".")]
    if summ["paired"]:
        j, o = summ["paired_joint"], summ["paired_oracle"]
        ratio = f"{j / o:.2f}" if o else "—"
        lines += ["", f"Over the {len(summ['paired'])} trained skills with a matching oracle: "
                  f"joint {pct(j)}, oracle {pct(o)}, joint/oracle = {ratio}."]
    if summ["notes"]:
        lines += ["", "No oracle beside: " + "; ".join(
            f"{s}: {why}" for s, why in summ["notes"].items()) + "."]
    if record is not None:
        lines += ["", f"Training (the last seed's): {record['samples']} samples, final NLL "
                  f"{record['final'].get('nll')}, {record['seconds']} s."]
    text = "\n".join(lines) + "\n"
    Path(cfg.report).parent.mkdir(parents=True, exist_ok=True)
    Path(cfg.report).write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    import tyro

    cfg = tyro.cli(JointConfig, args=sys.argv[1:] if argv is None else argv,
                   description=__doc__)
    from sc_jax import runtime

    runtime.configure()
    import tasks
    from sc_jax import checkpoint
    from tasks import dataset

    try:
        cfg = dataclasses.replace(
            cfg, skills=tuple(tasks.info(s).skill_id for s in cfg.skills),
            eval_skills=tuple(tasks.info(s).skill_id for s in cfg.eval_skills))
    except KeyError as err:
        print(f"error: {err.args[0]}", file=sys.stderr)
        return 2
    if not cfg.seeds or not cfg.skills:
        print("error: --seeds and --skills need at least one value each", file=sys.stderr)
        return 2
    evaluated = cfg.eval_skills or tuple(s.skill_id for s in tasks.SKILLS)
    try:
        joint = Joint(cfg)
        record = None
        for seed in cfg.seeds:
            _, record = joint.adapter(seed)
            for s in evaluated:
                r = joint.evaluate(s, seed)
                print(json.dumps({"skill": s, "seed": seed,
                                  "joint": r["joint"]["success"]}), flush=True)
                runtime.relieve_map_pressure(where=f"after {s}, seed {seed}")
    except (dataset.DatasetError, checkpoint.CheckpointError) as err:  # no demos, no base
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(write_report(cfg, joint.base_id, record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
