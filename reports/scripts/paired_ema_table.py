import json, re, sys
SK = [f"S{i}" for i in range(1, 17)]
def asr_from_results_md(path, method="skillscrafter"):
    for line in open(path):
        if line.startswith(f"| {method} |"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            return {s: float(v) for s, v in zip(SK, cells[1:17])}
    raise SystemExit(f"no {method} row in {path}")
def oracle_from_md(path):
    out = {}
    for line in open(path):
        m = re.match(r"\| (S\d+) \| [^|]+ \| [^|]+ \| train \| \d+ \| [\d.]+ \| [\d.]+ \| ([\d.]+) \|", line)
        if m: out[m.group(1)] = float(m.group(2))
    return out
seed, sc, sc_e, orc, orc_e = sys.argv[1:6]
rows = {"SkillsCrafter": asr_from_results_md(sc), "SkillsCrafter, EMA 0.99": asr_from_results_md(sc_e),
        "oracle": oracle_from_md(orc), "oracle, EMA 0.99": oracle_from_md(orc_e)}
print("| seed " + seed + " | " + " | ".join(SK) + " | S1–S16 |")
print("|---|" + "---|" * 17)
for k, v in rows.items():
    print(f"| {k} | " + " | ".join(f"{v[s]:.1f}" for s in SK) + f" | **{sum(v[s] for s in SK)/16:.1f}** |")
m = {k: sum(v[s] for s in SK) / 16 for k, v in rows.items()}
print(f"\nratio SC/oracle: {m['SkillsCrafter']/m['oracle']:.3f}; with EMA: {m['SkillsCrafter, EMA 0.99']/m['oracle, EMA 0.99']:.3f}; SC EMA / oracle no-EMA {m['SkillsCrafter, EMA 0.99']/m['oracle']:.3f}")
print(json.dumps(m))
