"""SkillsCrafter (SPEC §2–5): MSkA (INA, SOT, GGM), SkSA and SkSI on the numeric core.

Per stage t (skill S_t of the stream):
1. SkSA subspace (Eq. 7–8): `V_t = skill_subspace(X_t)` of the embeddings of the skill's
   distinct training phrasings (`avg`: the mean direction; `vm`: embeddings of the
   demonstrations' initial observations instead of the instructions).
2. INA (Eq. 1): for t > 1, `Ω_t` = the SkSA weights of the skill's training phrasings over the
   skills 1…t−1, averaged over the phrasings (the paper routes "the instruction set I_t"; the
   mean of the per-phrasing weights is this project's reading); `A_t = Σ_g ω_g A_g` in every
   adapted map, `B_t = 0`. Skill 1 and the `no_ina` ablation: Kaiming-uniform A, zero B.
3. Train A_t, B_t and the gate networks H_t (GGM, Eq. 5–6, Gumbel noise, straight-through) on
   `L = NLL (Eq. 4) + λ R_t (Eq. 2, against every earlier B) + λ_s L_s` (Eq. 3); the backbone
   and every earlier skill are frozen (they are not in the trainable pytree).
4. Store (A_t, B_t, H_t, V_t, phrasings, metadata) in the knowledge base.

SkSI (SPEC §4): an instruction's weights Ω over the learned skills (Eq. 9–11) → the Eq. 12
aggregate as a `lora.Mixture` → the gates of the top-1 skill's H, without noise → act.

Routing embeddings (SPEC §3 leaves the template to measurement; `benchmarks/routing.py`):
`embed="template"` embeds the SPEC §1 prompt, `"bare"` the bare instruction, and
`"bare+embodiment"` the bare instruction, routed (Eq. 9–11) among the learned skills of the
query's embodiment only — the others get weight 0 (all skills if none of that embodiment is
learned yet). The agent knows which robot it is; the SPEC §1 template says as much.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import tasks
from sc_jax import knowledge, orthogonal, subspace, training
from sc_jax import lora as lora_lib
from sc_jax import policy as policy_lib
from sc_jax.methods import base
from sc_jax.text import TextEncoder, check_instruction, prompt
from tasks import runner
from tasks.core import SkillEnv

EMBED_MODES = ("template", "bare", "bare+embodiment")
WEIGHTS = ("paper", "official")  # SkSA weight rules (`SkillsCrafterConfig.weights`)


@dataclass(frozen=True)
class SkillsCrafterConfig:
    """SkillsCrafter's hyper-parameters (SPEC §2–3, §7) and ablation flags (SPEC §5)."""

    lam_sot: float = 0.1  # λ of Eq. 3
    lam_sparse: float = 0.01  # λ_s
    # SPEC §2: abs | square | signed, SPEC's default `abs`. Departure: the default is `square`.
    # B_t starts at 0, where |tr(B̃_iᵀ B̃_t)| with B̃ = B/(‖B‖+ε) has a gradient of size ~1/ε
    # per earlier skill whatever the alignment; the square's vanishes there, so it penalises
    # alignment without pinning B_t near 0. Measured (`benchmarks/stage_variants.py runs/demo
    # --skill Sk --after k-1`: skill k learned on the `abs` knowledge base of stages 1…k-1,
    # SR_gt on the run's 200 episodes), `abs` vs `square`: S3 40.5% vs 47.5%, S5 23% vs
    # 36.5%, S7 9.5% vs 10%, S12 19% vs 78.5% (S12 with λ = 0 78.5%, with λ = 0.01 72%; the
    # per-skill oracle over 3 seeds: 44, 35.7, 10, 67.2%). Whole `demo` streams: see
    # reports/demo_results.md (SkillsCrafter, mean over S1–S16, `abs` vs `square`: SR_gt
    # 14.1% vs 22.7% (seed 0) and 11.2% vs 15.8% (seed 1); final ASR 14.1% vs 24.3% and
    # 11.0% vs 15.4%, against the per-skill oracle's 20.1%; routing 100% in all four).
    sot_mode: str = "square"
    sot_eps: float = 0.01  # ε of B̃ = B / (‖B‖_F + ε) in the SOT penalty (SPEC §2)
    gamma: float = 5.0  # Eq. 11
    r_s: int = 20
    rtol: float = 1e-6
    subspace_mode: str = "rank"  # rank | energy (the authors' released code)
    energy: float = 0.9
    # SkSA variant: "paper" (Eq. 11, Sm^γ normalised) | "official" (the authors' released code:
    # softmax((Sm + 1)^γ), with the top floor when routing over all skills). Departure: the
    # default is "official". Measured on the demo run (seed 0, one knowledge base learned
    # with "paper", re-evaluated at inference with `evaluate.py --routing`, 200 held-out
    # episodes per skill): mean ASR S1–S16 7.9% with "paper" (weight on the true skill
    # 0.73–0.95; the rest mixes other skills' adapters in), 14.6% with "official" and 14.7%
    # with TOP; S18 2.0% / 0% / 0%. Eq. 11 with MiniLM's similarities spreads the weights
    # over the learned skills of a robot, and that mixture is what forgot.
    weights: str = "official"
    top_floor: float = 0.85  # official variant, when routing over all skills
    # Routing embeddings, see the module docstring. Measured (benchmarks/routing.py, 96
    # held-out phrasings of S1–S16, paper weights): all three route 100% correctly, but the
    # template spreads the weights (mean weight on the true skill 0.23) where the bare
    # instruction with the embodiment mask concentrates them (0.84). The mask costs the open
    # world: re-routing the `make demo` knowledge base (seed 0) with "bare" at inference only
    # (`evaluate.py --embed bare`, 200 episodes per skill) left S1–S16 as they were (15 of 16
    # ASRs identical, S15 1.5% vs 1.0%; argmax ω right for all 16, S14 0.978 with 0.019 on
    # S5) and raised S18 from 1.0% to 17.0%: S18 (UR5, open/close drawers) then routes to
    # S1 (Franka, open-drawer) with weight 1.0 instead of among the UR5 skills. TOP with
    # "bare" gives S18 the same 17.0%. Not the default yet: INA also routes with this mode
    # during training, and a stream trained with "bare" has not been measured.
    embed: str = "bare+embodiment"
    tau: float = 1.0  # τ_g
    # Initial gate bias towards inject (SPEC is silent on H's init): an untrained gate skips a
    # layer with probability σ(−inject_bias) under the Gumbel noise, so training starts with
    # layers randomly switched off. Measured on the demo base (stage 1 alone, 100/50 demos,
    # 10 epochs, the same 200 held-out episodes; `benchmarks/stage_variants.py`):
    # success S1 / S6 / S13 = 26.5 / 52.5 / 18.5% at bias 1, 51 / 54.5 / 20.5% at 3,
    # – / 58 / 24% at 5, and 62 / 59.5 / 17.5% without GGM. The gates still learn to skip
    # at 5 (training inject rate 0.81 on S6, 0.78 on S13).
    inject_bias: float = 5.0
    t_max: int = 16  # size of the padded skill stacks (the stream length)
    # ablations (SPEC §5)
    no_ggm: bool = False  # g ≡ 1
    no_ina: bool = False  # every A_t Kaiming-initialised
    no_sot: bool = False  # λ = 0
    top: bool = False  # Ω one-hot at argmax
    avg: bool = False  # subspace of the mean embedding only
    vm: bool = False  # route on initial-observation embeddings

    def __post_init__(self):
        if self.embed not in EMBED_MODES:
            raise ValueError(f"embed must be one of {EMBED_MODES}, not {self.embed!r}")
        if self.weights not in WEIGHTS:
            raise ValueError(f"weights must be one of {WEIGHTS}, not {self.weights!r}")
        if self.sot_mode not in ("abs", "square", "signed"):
            raise ValueError(f"sot_mode must be abs|square|signed, not {self.sot_mode!r}")
        if self.subspace_mode not in ("rank", "energy"):
            raise ValueError(f"subspace_mode must be rank|energy, not {self.subspace_mode!r}")
        if self.t_max < 1 or self.r_s < 1 or self.gamma <= 0:
            raise ValueError("t_max and r_s must be ≥ 1 and gamma > 0")

    @property
    def lam(self) -> float:
        return 0.0 if self.no_sot else self.lam_sot


def observation_embedding(obs: dict[str, Any]) -> jax.Array:
    """VM ablation: an initial observation `[..., ...]` as a unit vector (proprio ⊕ objects)."""
    flat = jnp.concatenate([jnp.reshape(obs["proprio"], obs["proprio"].shape[:1] + (-1,)),
                            jnp.reshape(obs["objects"], obs["objects"].shape[:1] + (-1,))], -1)
    n = jnp.linalg.norm(flat, axis=-1, keepdims=True)
    return flat / jnp.maximum(n, 1e-12)


def skillscrafter_loss(pc: policy_lib.PolicyConfig, cfg: SkillsCrafterConfig,
                       trace_weight: float = 0.0):
    """Eq. 3 as a `training` loss: `trainable = {"adapters", "gates"?}`,
    `frozen = {"base", "prev"}` (`prev`: the earlier skills' adapters, zero-padded to T_max)."""
    fixed_gates = jnp.ones((pc.num_layers,))

    def loss_fn(trainable, frozen, batch, key):
        adapters = trainable["adapters"]
        ggm = "gates" in trainable
        logits, aux = policy_lib.apply(
            frozen["base"], adapters, trainable["gates"] if ggm else fixed_gates, batch.obs,
            batch.instruction, config=pc, gate_noise=ggm, gate_key=key if ggm else None)
        loss, m = training.bc_terms(logits, aux, batch, pc, trace_weight)
        if cfg.lam > 0:
            m["sot"] = orthogonal.orthogonal_penalty_tree(frozen["prev"], adapters,
                                                          cfg.sot_eps, cfg.sot_mode)
            loss = loss + cfg.lam * m["sot"]
        if ggm:
            # L_s = Σ_l g, averaged over the (real) samples of the batch.
            per_sample = jnp.sum(aux["gates"], axis=-1)
            m["sparsity"] = training.weighted_mean(per_sample, batch.weight)
            m["inject_rate"] = m["sparsity"] / pc.num_layers
            loss = loss + cfg.lam_sparse * m["sparsity"]
        return loss, m

    return loss_fn


class SkillsCrafter:
    """The method; `tasks`-independent apart from `episode_context`'s environment argument."""

    name = "skillscrafter"

    def __init__(self, cfg: SkillsCrafterConfig, pc: policy_lib.PolicyConfig, base_params: Any,
                 train: training.TrainConfig, encoder: TextEncoder, *, progress: bool = True):
        self.cfg, self.pc, self.train_cfg, self.encoder = cfg, pc, train, encoder
        self.progress = progress  # per-epoch progress bars while learning
        self.base = base_params
        self.kb = knowledge.KnowledgeBase(knowledge.tree_hash(base_params), self.describe())
        # (knowledge-base size, agent params, …): subclasses may keep more beside them
        # (SD-LoRA its raw stack's per-map norms).
        self._params_cache: tuple | None = None

    def describe(self) -> dict:
        return {"method": self.name, "skillscrafter": dataclasses.asdict(self.cfg),
                "policy": dataclasses.asdict(self.pc),
                "train": dataclasses.asdict(self.train_cfg)}

    # ----- SkSA ---------------------------------------------------------------------------
    def route_embeddings(self, embodiment: str, texts: list[str]) -> np.ndarray:
        """Embeddings that subspaces and queries are built from (`cfg.embed`)."""
        if self.cfg.embed == "template":
            return self.encoder.encode([prompt(embodiment, t) for t in texts])
        return self.encoder.encode(list(texts))

    def subspace_of(self, x: np.ndarray) -> np.ndarray:
        x = jnp.asarray(x)
        if self.cfg.avg:
            return np.asarray(subspace.mean_subspace(x, self.cfg.r_s))
        return np.asarray(subspace.skill_subspace(x, self.cfg.r_s, self.cfg.rtol,
                                                  self.cfg.subspace_mode, self.cfg.energy))

    def weights(self, queries: np.ndarray, embodiment: str, upto: int | None = None,
                over_all: bool = True) -> np.ndarray:
        """SkSA weights `[N, T]` of query embeddings over the learned skills `[0, upto)`.

        `over_all`: routing over every learned skill (SkSI), where the `official` variant's
        top floor applies; INA routes over the earlier skills and does not use it.
        """
        sims = np.asarray(_similarities(jnp.asarray(queries), self.kb.subspaces(upto)))
        return self._weights_of(sims, embodiment, upto, over_all)

    def _weights_of(self, sims: np.ndarray, embodiment: str, upto: int | None,
                    over_all: bool) -> np.ndarray:
        """`weights` from the similarities `[N, T]` it computes."""
        cfg = self.cfg
        mode = "top" if cfg.top else cfg.weights
        floor = cfg.top_floor if (mode == "official" and over_all) else None
        keep = self.candidates(embodiment, upto)
        w = np.zeros(sims.shape, np.float32)
        w[:, keep] = np.asarray(_weights(jnp.asarray(sims[:, keep]), cfg.gamma, mode, floor))
        return w

    def candidates(self, embodiment: str, upto: int | None = None) -> np.ndarray:
        """Which learned skills `[0, upto)` a query of `embodiment` is routed among `[T]`
        (bool): all of them, or with `embed="bare+embodiment"` those of the same robot
        (all of them while it has none)."""
        same = np.array([e.embodiment == embodiment
                         for e in self.kb.entries[: upto or len(self.kb)]])
        if self.cfg.embed == "bare+embodiment" and same.any():
            return same  # route among the skills of this robot only (Eq. 11 over them)
        return np.ones(same.shape, bool)

    def explain_routing(self, texts: list[str], embodiment: str) -> dict:
        """How SkSI routes free-text instructions for a robot: per instruction the similarity
        Sm to every learned skill (Eq. 9–10), the weights ω (Eq. 11 or the configured rule,
        over every learned skill as at inference) and the top-1 skill whose gates act.

        `reference`: the same similarity for the registered held-out phrasings of every
        learned skill against that skill's own subspace (their lowest and median), so that a
        query's best similarity can be read against what known skills' unseen wordings reach.
        An instruction no learned skill matches still gets weights that sum to 1 (the agent
        acts with that aggregate); `below_reference` flags it. Long instructions are truncated
        by the text encoder (`truncated`).
        """
        if self.cfg.vm:
            raise ValueError("this knowledge base routes on the initial observation (`vm`), "
                             "not on the instruction")
        if len(self.kb) == 0:
            raise ValueError("no skill learned yet: nothing to route to")
        texts = [check_instruction(t) for t in texts]
        if not texts:
            raise ValueError("give at least one instruction")
        prompt(embodiment, texts[0])  # an unknown embodiment → a clear error
        q = self.route_embeddings(embodiment, texts)
        sims = np.asarray(_similarities(jnp.asarray(q), self.kb.subspaces()))
        w = self._weights_of(sims, embodiment, None, over_all=True)
        # Every learned skill's held-out phrasings, embedded as its own queries would be.
        own, x = [], []
        for i, e in enumerate(self.kb.entries):
            held_out = [p for v in tasks.make(e.skill_id).variations for p in v.test]
            own += [i] * len(held_out)
            x.append(self.route_embeddings(e.embodiment, held_out))
        ref_sims = np.asarray(_similarities(jnp.asarray(np.concatenate(x)), self.kb.subspaces()))
        ref = ref_sims[np.arange(len(own)), own]
        lowest = float(np.min(ref))
        limit = self.encoder.max_seq_length - 2  # [CLS] and [SEP]
        keep = self.candidates(embodiment)
        rows = []
        for i, t in enumerate(texts):
            shown = prompt(embodiment, t) if self.cfg.embed == "template" else t
            tokens = len(self.encoder.tokenizer.encode(shown, add_special_tokens=False).ids)
            best = float(sims[i][keep].max())
            # A skill the routing may not use (the embodiment mask) that matches better.
            other = np.where(keep, -np.inf, sims[i])
            rows.append({"instruction": t, "similarity": sims[i].tolist(),
                         "weights": w[i].tolist(), "top_skill": self.kb.entries[
                             int(np.argmax(w[i]))].skill_id,
                         "best_similarity": best, "below_reference": best < lowest,
                         "masked_better": (self.kb.entries[int(np.argmax(other))].skill_id
                                           if other.max() > best else None),
                         "truncated": tokens > limit})
        return {"embodiment": embodiment, "skills": self.kb.skill_ids,
                "names": [e.name for e in self.kb.entries],
                "embodiments": [e.embodiment for e in self.kb.entries],
                "rule": "top" if self.cfg.top else self.cfg.weights, "embed": self.cfg.embed,
                "reference": {"lowest": lowest, "median": float(np.median(ref)),
                              "phrasings": int(len(ref))},
                "instructions": rows}

    # ----- MSkA ---------------------------------------------------------------------------
    def initialise(self, data: base.StageData, key: jax.Array) -> tuple[dict, Any, np.ndarray]:
        """The next stage's starting point: `(trainable, Ω_INA or None, V_t)` (steps 1–2).

        `trainable["adapters"]`: INA's `A_t = Σ_g ω_g A_g`, `B_t = 0` (skill 1 and `no_ina`:
        the random init of `key`); `trainable["gates"]`: fresh gate networks (absent with
        `no_ggm`). The keys are split exactly as `learn` splits them.
        """
        cfg, pc = self.cfg, self.pc
        t = len(self.kb)
        k_a, k_h, _ = jax.random.split(key, 3)
        if cfg.vm:
            x = np.asarray(observation_embedding(data.initial_obs))
        else:
            x = self.route_embeddings(data.embodiment, data.phrasings)
        v = self.subspace_of(x)
        adapters = policy_lib.init_adapters(k_a, pc)
        ina = None
        if t > 0 and not cfg.no_ina:
            ina = self.weights(x, data.embodiment, upto=t, over_all=False).mean(0)
            adapters = lora_lib.inherit_tree(self.kb.stacked_adapters(), jnp.asarray(ina))
        trainable = {"adapters": adapters}
        if not cfg.no_ggm:
            trainable["gates"] = policy_lib.init_gate_nets(k_h, pc, cfg.inject_bias)
        return trainable, ina, v

    def learn(self, stage: int, data: base.StageData, key: jax.Array) -> dict:
        cfg, pc = self.cfg, self.pc
        t = len(self.kb)
        if stage != t:
            raise ValueError(f"stage {stage} but {t} skills are learned: stages go in order")
        k_train = jax.random.split(key, 3)[2]
        trainable, ina, v = self.initialise(data, key)
        zero = base.zero_adapters(pc)
        frozen = {"base": self.base,
                  "prev": base.pad_stack([e.adapters for e in self.kb.entries],
                                         cfg.t_max, zero)}
        opt = training.make_optimizer(self.train_cfg)
        state = training.init_state(trainable, opt)
        epoch = self.epoch_fn()
        state, history = training.fit(epoch, state, frozen, data.samples, k_train,
                                      self.train_cfg.epochs, progress=self.progress,
                                      desc=f"{data.skill_id} train")
        learned = base.host_copy(training.ema_params(state, self.train_cfg.ema))
        gates = learned.get("gates", base.constant_gates(pc))
        final = history[-1] if history else {}
        meta = {"stage": stage, "demos": data.num_demos, "samples": int(data.samples.count),
                "ina_weights": None if ina is None else [float(w) for w in ina],
                "train": final, "seconds": float(sum(h["seconds"] for h in history))}
        self.kb.add(knowledge.SkillEntry(data.skill_id, data.name, data.embodiment,
                                         learned["adapters"], gates, v, list(data.phrasings),
                                         meta))
        self._params_cache = None
        return meta

    def epoch_fn(self):
        """The compiled epoch of every stage (Eq. 3's loss; `methods.olora` swaps it)."""
        return _epoch_fn(self.pc, self.cfg, self.train_cfg)

    # ----- SkSI ---------------------------------------------------------------------------
    def agent_params(self) -> dict:
        if self._params_cache is not None and self._params_cache[0] == len(self.kb):
            return self._params_cache[1]
        pc, cfg = self.pc, self.cfg
        ad = base.pad_stack([e.adapters for e in self.kb.entries], cfg.t_max,
                            base.zero_adapters(pc))
        const = base.constant_gates(pc)
        gates = [const if cfg.no_ggm else e.gates for e in self.kb.entries]
        g = base.pad_stack(gates, cfg.t_max, const)
        params = {"base": self.base, "adapters": ad, "gates": g}
        self._params_cache = (len(self.kb), params)
        return params

    def episode_context(self, env: SkillEnv, episodes: runner.Episodes,
                        upto: int | None = None) -> dict:
        if len(self.kb) == 0:
            raise ValueError("no skill learned yet: nothing to route to")
        instr = base.instruction_embeddings(self.encoder, env.embodiment.name,
                                            episodes.instruction)
        if self.cfg.vm:
            q = np.asarray(observation_embedding(initial_observations(env, episodes)))
        else:
            q = self.route_embeddings(env.embodiment.name, episodes.instruction)
        # Routing over every skill learned so far is SkSI whether `upto` says so or not: SR_gt
        # right after stage t (upto = t + 1 = all learned) uses the same rule, top floor
        # included, as the final evaluation, so FR does not mix in a change of routing rule.
        over_all = upto is None or upto >= len(self.kb)
        w = self.weights(q, env.embodiment.name, upto, over_all=over_all)
        padded = np.zeros((w.shape[0], self.cfg.t_max), np.float32)
        padded[:, : w.shape[1]] = w
        return {"instruction": jnp.asarray(instr), "weights": jnp.asarray(padded),
                "skill": jnp.asarray(np.argmax(w, axis=1).astype(np.int32))}

    # ----- persistence --------------------------------------------------------------------
    def save(self, directory: str | Path) -> Path:
        return self.kb.save(directory)

    def load(self, directory: str | Path, version: str | None = None) -> None:
        """Load the knowledge base at `directory`: its newest version, or `version`."""
        pc = self.pc
        self.kb = knowledge.KnowledgeBase.load(
            directory, policy_lib.init_adapters(jax.random.key(0), pc),
            base.constant_gates(pc), base_hash=knowledge.tree_hash(self.base), version=version,
            method=self.name)
        self._params_cache = None


def initial_observations(env: SkillEnv, episodes: runner.Episodes) -> dict[str, np.ndarray]:
    """The first observation of each episode, exactly as `tasks.runner.rollout` resets it."""
    k_reset = jax.vmap(lambda k: jax.random.split(k)[0])(episodes.keys)
    states = _batched_reset(env)(k_reset, jnp.asarray(episodes.variation))
    return jax.device_get(states.obs)


@functools.lru_cache(maxsize=32)
def _batched_reset(env: SkillEnv):
    return jax.jit(jax.vmap(env.reset))


@jax.jit
def _similarities(q: jax.Array, v: jax.Array) -> jax.Array:
    return jax.vmap(subspace.projection_similarity, in_axes=(0, None))(q, v)


@functools.partial(jax.jit, static_argnames=("gamma", "mode", "floor"))
def _weights(sims: jax.Array, gamma: float, mode: str, floor: float | None) -> jax.Array:
    return jax.vmap(lambda s: subspace.aggregation_weights(s, gamma, mode, floor))(sims)


@functools.lru_cache(maxsize=8)
def _epoch_fn(pc: policy_lib.PolicyConfig, cfg: SkillsCrafterConfig,
              train: training.TrainConfig):
    return training.stage_epoch(skillscrafter_loss(pc, cfg, train.trace_weight), train)

