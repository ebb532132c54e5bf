"""How far EWC's quadratic estimate is from what happens to the first skill: along a `demo`
run's knowledge base (any method with one adapter per stage: `ewc`, `seqft`), S1's NLL on its
own demonstrations at the snapshots after later stages, against (1/2) Σ F_1 (θ_t − θ_1)², F_1
S1's empirical Fisher at θ_1 (`sc_jax.methods.ewc.fisher_diagonal`). One JSON line per snapshot.

    python reports/scripts/ewc_drift.py runs/ewc_l1/ewc/kb      # in a clone holding the demo data
"""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from sc_jax import runtime  # noqa: E402

runtime.configure()

import jax  # noqa: E402

import tasks  # noqa: E402
import train as T  # noqa: E402
from sc_jax import knowledge, pretrain, training  # noqa: E402
from sc_jax import policy as policy_lib  # noqa: E402
from sc_jax.methods import base  # noqa: E402
from sc_jax.methods.ewc import ewc_penalty, fisher_diagonal  # noqa: E402
from sc_jax.text import TextEncoder  # noqa: E402
from tasks import dataset  # noqa: E402


def main(kb_dir: str) -> None:
    cfg = T.presets()["demo"][1]
    pc = cfg.pretrain.policy
    params, _, _ = pretrain.load_base(cfg.pretrain.out, pc)
    tmpl = policy_lib.init_adapters(jax.random.key(0), pc)
    kb = knowledge.KnowledgeBase.load(kb_dir, tmpl, base.constant_gates(pc),
                                      base_hash=knowledge.tree_hash(params))
    first = kb.entries[0].skill_id
    env = tasks.make(first)
    count = cfg.data.real_episodes if env.embodiment.name == "ur5" else cfg.data.sim_episodes
    demos = dataset.first_episodes(dataset.load(cfg.data.root, first), count)
    data = base.stage_data(env, demos, TextEncoder(cache_path=cfg.text_cache), pc)
    key = jax.random.key(0)
    theta_1 = kb.entries[0].adapters
    fisher = fisher_diagonal(training.bc_loss(pc))(theta_1, params, data.samples, key)
    nll = training.make_evaluate(training.bc_loss(pc))
    at_1 = float(nll(theta_1, params, data.samples, key)["nll"])
    for e in kb.entries[1:]:
        pen = float(ewc_penalty(e.adapters, theta_1, fisher))
        rise = float(nll(e.adapters, params, data.samples, key)["nll"]) - at_1
        print(json.dumps({"kb": kb_dir, "after": e.skill_id, "skill": first,
                          "nll_at_own_stage": round(at_1, 3), "nll_rise": round(rise, 3),
                          "quadratic_rise": round(pen / 2, 5)}))


if __name__ == "__main__":
    main(sys.argv[1])
