"""Continual-learning methods over the skill stream, behind one interface (`base`).

- `skillscrafter` — the paper's method and its ablations (SPEC §2–5);
- `seqft` — Seq-FT, one adapter fine-tuned through the stream (the forgetting control);
- `lwf` — LwF-LoRA, Seq-FT distilled from its own adapter after the previous skill (SPEC §8);
- `olora` — O-LoRA + SkSA, a fresh adapter per skill with O-LoRA's A-penalty, top-1 SkSA (§8);
- `ewc` — EWC-LoRA, Seq-FT with online EWC's Fisher-weighted pull to the last adapter (§8);
- `sdlora` — SD-LoRA + SkSA, earlier skills' normalised directions with learned magnitudes (§8);
- `dense_mole`, `sparse_mole`, `mola`, `hydralora` (`mole`) — Seq-FT over a mixture of LoRA
  experts routed token by token (§8);
- `branchlora` — BranchLoRA: shared A, branches frozen as skills rely on them, a router per
  skill picked at test by the nearest skill prototype (§8, the project's reading).
Another baseline of SPEC §8 is one more module implementing `base.ContinualMethod`.
"""

from sc_jax.methods.base import ContinualMethod, StageData, evaluate, stage_data
from sc_jax.methods.branchlora import BranchLoRA
from sc_jax.methods.ewc import EWC, EWCConfig
from sc_jax.methods.lwf import LwF
from sc_jax.methods.mole import MoLE
from sc_jax.methods.olora import OLoRA
from sc_jax.methods.sdlora import SDLoRA
from sc_jax.methods.seqft import SeqFT
from sc_jax.methods.skillscrafter import SkillsCrafter, SkillsCrafterConfig

__all__ = ["EWC", "BranchLoRA", "ContinualMethod", "EWCConfig", "LwF", "MoLE", "OLoRA",
           "SDLoRA", "SeqFT", "SkillsCrafter", "SkillsCrafterConfig", "StageData", "evaluate",
           "stage_data"]
