"""The table of reports/ewc_lambda.md: one EWC-LoRA `demo` run per λ, from each run's
`results.json` (final ASR / SR_gt / FR per skill) and `log.jsonl` (each stage's training NLL
and EWC penalty).

    python reports/scripts/ewc_lambda_table.py runs/ewc_l1 runs/ewc_l10 … [--seqft runs/demo]

`--seqft`: a run whose `seqft` method is shown as the λ = 0 reference (same preset, other
training keys: Seq-FT's place in `train.METHODS`)."""

import argparse
import json
from pathlib import Path


def row(run: Path, method: str, label: str) -> str:
    res = json.loads((run / "results.json").read_text())[method]
    ps, s = res["summary"]["per_skill"], res["summary"]
    stream = [f"S{i}" for i in range(1, 17)]
    sr = sum(ps[k]["sr_gt"] for k in stream) / len(stream)
    stages = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    stages = [d for d in stages if d["event"] == "stage" and d.get("method") == method]
    nll = sum(d["train"]["nll"] for d in stages[1:]) / max(len(stages) - 1, 1)
    pen = [d["train"].get("ewc") for d in stages[1:]]
    pen = "—" if None in pen else f"{sum(pen) / len(pen):.4f}"
    return (f"| {label} | {100 * sr:.1f} | {100 * s['asr_mean_stream']:.1f} | "
            f"{100 * s['fr_mean_stream']:.1f} | {100 * ps['S1']['sr_gt']:.1f} → "
            f"{100 * ps['S1']['asr']:.1f} | {100 * ps['S12']['sr_gt']:.1f} | {nll:.3f} | {pen} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--seqft", default=None)
    a = ap.parse_args()
    print("| λ | mean SR_gt S1–S16 % | mean ASR S1–S16 % | mean FR S1–S16 % | S1 SR_gt → ASR % "
          "| S12 SR_gt % | training NLL, stages 2–16 (mean) | Σ F (θ − θ*)², stages 2–16 (mean) |")
    print("|---|---|---|---|---|---|---|---|")
    if a.seqft:
        print(row(Path(a.seqft), "seqft", "Seq-FT (0)"))
    runs = []
    for r in a.runs:
        cfg = json.loads((Path(r) / "progress.json").read_text())["config"]
        runs.append((cfg["ewc"]["lam"], Path(r)))
    for lam, r in sorted(runs):
        print(row(r, "ewc", f"{lam:g}"))


if __name__ == "__main__":
    main()
