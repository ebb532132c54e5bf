"""The magnitudes of an SD-LoRA + SkSA run (`--methods sdlora`): per skill k, the α^{(k)} its
stage ended with over skills 1…k (α_k the newest, unnormalised term's), from the newest version
of the run's knowledge base, as a markdown table.

    python reports/scripts/sdlora_alphas.py runs/sdlora
"""

import argparse
from pathlib import Path

from sc_jax import knowledge


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("run", type=Path)
    a = ap.parse_args()
    _, manifest = knowledge.read_manifest(a.run / "sdlora" / "kb")
    entries = manifest["entries"] if "entries" in manifest else manifest["skills"]
    ids = [e["skill_id"] for e in entries]
    print("| skill's model | " + " | ".join(f"α {s}" for s in ids) + " |")
    print("|---|" + "---|" * len(ids))
    for k, e in enumerate(entries):
        alpha = e["meta"]["alpha"]
        cells = [f"{x:.3f}" if i < k else f"**{x:.3f}**" for i, x in enumerate(alpha)]
        print(f"| {ids[k]} | " + " | ".join(cells + [""] * (len(ids) - len(cells))) + " |")


if __name__ == "__main__":
    main()
