"""Where do the per-skill oracle's episodes fail? The expert's phase reached on the oracle's states.

    python benchmarks/failure_phases.py --skills S2 S3 S8 S13 --out runs/oracle_demo
    python benchmarks/failure_phases.py --out runs/oracle_demo --out-json r.json --report r.md

The oracle of `sc_jax.oracle` at the `demo` preset's data size (its cached LoRA in `--out`, or
trained there if missing) acts in `--episodes` held-out-phrasing episodes of each skill (the
oracle's own episodes of that seed), while the skill's scripted expert watches
(`tasks.runner.phase_observer`): its phase machine advances on the oracle's states as it would
on its own. Each episode's last phase says how far through the expert's plan (its waypoints)
the oracle got. The same episodes under the expert itself are the reference: the phase its
successes end in (`n`), and the step at which it enters each phase.

Prints one JSON line per skill and seed:
- `success`, `expert_success`;
- `timeouts`: each phase's timeout, measured on an arm that never moves (`ZERO_POLICY`, the
  first 16 of the episodes, 600 steps; None where it did not time out of that phase alike in
  every episode);
- `reached`: per phase `k < n`, the share of episodes (oracle / expert) that left phase k in
  fewer steps than its timeout — that reached waypoint k — and `timed_out` the share that
  left it at the timeout (where the timeout is unknown, every exit counts as reached);
- `closest_cm_median`: per phase, the median over the episodes that acted in it of the
  closest the TCP came to the phase's waypoint (cm; exact below 6 cm per axis, a lower bound
  beyond: `phase_observer`'s `reach`), oracle / expert;
- `closed`: share of the oracle's episodes whose gripper closed at some step
  (`closed_from_start`: closed at the first step, a push skill); `first_close_on_experts_object`:
  among the episodes where both the oracle and the expert closed during the episode, the
  share where the object nearest the TCP at the oracle's first close is the one nearest at
  the expert's (the same reset state and slot order: a wrong object, or a grasp in the air);
- `failed_end_phase`: share of the oracle's failed episodes ending in each phase `0 … n`;
- `expert_end_phase`: the same for the expert's successful episodes;
- `entry_step_median`: per phase, the median step at which the oracle / the expert entered it
  (over the episodes that did), and the share of episodes that did.
Then a summary JSON object, and with `--report` a markdown table.

Phases are waypoint indices of the skill's expert (`tasks/skills/…`, its `expert` method). The
machine also advances when a waypoint's timeout runs out (every waypoint has one, 60 steps by
default), so an episode can pass a phase by waiting there: `reached` separates the two. The
expert itself leaves some phases at their timeout by design (e.g. a descent whose 3 mm
tolerance need not be met); its own `timed_out` shows which.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STILL_STEPS = 600  # the still arm's episode: long enough to time out of most phases
GRIP_INDEX = 6  # proprio: the last gripper command, -1 open / +1 close (`tasks.core._observe`)


def end_phases(phase, length):
    """`phase [N, T]` recorded, `length [N]`: each episode's phase at its last active step."""
    import numpy as np

    idx = np.clip(np.asarray(length) - 1, 0, phase.shape[1] - 1)
    return phase[np.arange(phase.shape[0]), idx].astype(int)


def entry_steps(phase, length, n: int):
    """Per phase `k ≤ n`: the first step at which each episode's phase was ≥ k (-1 if never)."""
    import numpy as np

    t = np.arange(phase.shape[1])[None, :]
    active = t < np.asarray(length)[:, None]
    out = np.full((phase.shape[0], n + 1), -1)
    for k in range(n + 1):
        hit = (phase >= k) & active
        out[:, k] = np.where(hit.any(1), hit.argmax(1), -1)
    out[:, 0] = 0  # every episode starts in phase 0
    return out


def durations(phase, length, n: int):
    """Per episode and phase `k < n`: the steps spent in phase k if the episode left it, else
    -1. The phase recorded at step i is the one after step i: phase 0 holds from the reset, so
    it lasted `entry[1] + 1` steps; phase k ≥ 1, entered during step `entry[k]`, lasted
    `entry[k+1] − entry[k]` (0: skipped within one step)."""
    import numpy as np

    e = entry_steps(phase, length, n)
    out = np.full((phase.shape[0], n), -1)
    for k in range(n):
        left = (e[:, k] >= 0) & (e[:, k + 1] >= 0)
        out[:, k] = np.where(left, e[:, k + 1] - e[:, k] + (k == 0), -1)
    return out


def timeouts(still_durations):
    """Each phase's timeout, from a learner that never moves (`[E, n]` durations): the phase's
    duration where every episode that left it spent the same number of steps, else None."""
    import numpy as np

    out = []
    for k in range(still_durations.shape[1]):
        d = still_durations[:, k]
        d = d[d >= 0]
        out.append(int(d[0]) if len(d) and np.all(d == d[0]) else None)
    return out


def first_close_object(obs, length):
    """Per episode: the object slot nearest the TCP at the first step whose gripper command is
    CLOSE (proprio index 6, `tasks.core`), among the real slots; -1 if the gripper never
    closed, -2 if it was closed from the first step (a skill that pushes with closed fingers)."""
    import numpy as np

    from tasks import obs as obs_lib

    grip = obs["proprio"][..., GRIP_INDEX]
    t = np.arange(grip.shape[1])[None, :]
    closed = (grip > 0) & (t < np.asarray(length)[:, None])
    first = np.where(closed.any(1), closed.argmax(1), -1)
    out = np.full(grip.shape[0], -1)
    for i, f in enumerate(first):
        if f == 0:
            out[i] = -2
        elif f > 0:
            rel = obs["objects"][i, f, :, obs_lib.F_REL]
            dist = np.where(obs["mask"][i, f] > 0, np.linalg.norm(rel, axis=-1), np.inf)
            out[i] = int(np.argmin(dist))
    return out


def median_entry(entry, n: int) -> list:
    """Per phase `k ≤ n`: the median step of entering it over the episodes that did."""
    import numpy as np

    return [None if not (entry[:, k] >= 0).any() else float(np.median(entry[entry[:, k] >= 0, k]))
            for k in range(n + 1)]


def reached(phase, length, n: int, limit: list) -> tuple[list[float], list[float]]:
    """Per phase `k < n`: the share of episodes that left it in fewer steps than its timeout
    `limit[k]` (by reaching its waypoint; every exit where the timeout is None), and the share
    that left it at the timeout."""
    import numpy as np

    d = durations(phase, length, n)
    by_reach = [(d[:, k] >= 0) & (d[:, k] != (-2 if limit[k] is None else limit[k]))
                for k in range(n)]
    return ([round(float(np.mean(r)), 4) for r in by_reach],
            [round(float(np.mean((d[:, k] >= 0) & ~by_reach[k])), 4) for k in range(n)])


def closest_per_phase(phase, reach, length, n: int):
    """`[N, n + 1]`: per episode and phase, the smallest `reach` (the distance to the phase's
    waypoint, `tasks.runner.phase_observer`) over the steps acting in that phase (NaN if none).
    Step i acts in the phase before it (the recorded phase is the one after the step)."""
    import numpy as np

    before = np.concatenate([np.zeros_like(phase[:, :1]), phase[:, :-1]], axis=1)
    active = np.arange(phase.shape[1])[None, :] < np.asarray(length)[:, None]
    out = np.full((phase.shape[0], n + 1), np.nan)
    for k in range(n + 1):
        sel = active & (before == k)
        vals = np.where(sel, reach, np.inf).min(1)
        out[:, k] = np.where(sel.any(1), vals, np.nan)
    return out


def shares(values, n: int) -> list[float]:
    import numpy as np

    values = np.asarray(values, int)
    if not len(values):
        return [0.0] * (n + 1)
    return [round(float(np.mean(values == k)), 4) for k in range(n + 1)]


def main() -> None:
    import train

    ap = train.oracle_benchmark_parser(__doc__, [f"S{i}" for i in range(1, 17)])
    ap.add_argument("--report", default=None, help="also write a markdown table here")
    args = train.parse_oracle_benchmark(ap)

    from sc_jax import runtime

    runtime.configure()
    import jax.numpy as jnp
    import numpy as np

    import tasks
    from sc_jax import agent
    from sc_jax.oracle import episode_key
    from tasks import runner

    o, _, _ = train.demo_oracle(args.skills, out=args.out, episodes=args.episodes,
                                 **train.oracle_overrides(args))
    rows = []
    for skill in args.skills:
        env = tasks.make(skill)
        observer = runner.phase_observer(env)
        for seed in args.seeds:
            t0 = time.time()
            adapters, _ = o.adapter(skill, seed)
            key = episode_key(seed, skill)
            eps = runner.sample_episodes(env, key, args.episodes, "test")
            ctx = {**o.context(env, eps), "variation": jnp.asarray(eps.variation)}
            learner = runner.relabelled(agent.make_agent(o.policy, 1), observer)
            res = runner.rollout(learner, env, key, args.episodes, episodes=eps, context=ctx,
                                 params=agent.agent_params(o.params, adapters), record=True)
            ref = runner.rollout(runner.relabelled(runner.expert_policy(env), observer), env,
                                 key, args.episodes, episodes=eps, context=ctx, record=True)
            # Each phase's timeout, from an arm that never moves over the first episodes.
            m = min(16, args.episodes)
            still = runner.rollout(
                runner.relabelled(runner.ZERO_POLICY, observer), env, key, m, STILL_STEPS,
                episodes=runner.Episodes(eps.keys[:m], eps.variation[:m], eps.instruction[:m]),
                context={"variation": jnp.asarray(eps.variation[:m])}, record=True,
                compiler_options=runner.FAST_COMPILE)
            phase = res.trajectory["action"][..., 0]
            ref_phase = ref.trajectory["action"][..., 0]
            ok, ref_ok = np.asarray(res.success), np.asarray(ref.success)
            end, ref_end = end_phases(phase, res.length), end_phases(ref_phase, ref.length)
            n = int(max(ref_end.max(), end.max()))
            entry = entry_steps(phase, res.length, n)
            ref_entry = entry_steps(ref_phase, ref.length, n)
            limit = timeouts(durations(still.trajectory["action"][..., 0], still.length, n))

            # Which object the gripper first closed on, against the expert on the same episode
            # (the same reset state and slot order: the expert's choice is the target).
            o_obj = first_close_object(res.trajectory["obs"], res.length)
            e_obj = first_close_object(ref.trajectory["obs"], ref.length)
            both = (o_obj >= 0) & (e_obj >= 0)
            o_reach, o_time = reached(phase, res.length, n, limit)
            o_close = closest_per_phase(phase, res.trajectory["action"][..., 1], res.length, n)
            e_close = closest_per_phase(ref_phase, ref.trajectory["action"][..., 1], ref.length,
                                        n)
            e_reach, e_time = reached(ref_phase, ref.length, n, limit)
            row = {
                "skill": skill, "seed": seed, "episodes": args.episodes,
                "success": float(ok.mean()), "expert_success": float(ref_ok.mean()),
                "phases": n, "timeouts": limit,
                "reached": {"oracle": o_reach, "expert": e_reach},
                "timed_out": {"oracle": o_time, "expert": e_time},
                "closest_cm_median": {"oracle": _medians(o_close), "expert": _medians(e_close)},
                "closed": float(np.mean(o_obj != -1)),
                "closed_from_start": float(np.mean(o_obj == -2)),
                "first_close_on_experts_object": (float(np.mean(o_obj[both] == e_obj[both]))
                                                  if both.any() else None),
                "failed_end_phase": shares(end[~ok], n),
                "expert_end_phase": shares(ref_end[ref_ok], n),
                "success_end_phase": shares(end[ok], n),
                "entry_step_median": {"oracle": median_entry(entry, n),
                                      "expert": median_entry(ref_entry, n)},
                "entered": {"oracle": [round(float((entry[:, k] >= 0).mean()), 4)
                                       for k in range(n + 1)],
                            "expert": [round(float((ref_entry[:, k] >= 0).mean()), 4)
                                       for k in range(n + 1)]},
                "seconds": round(time.time() - t0, 1),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
        runtime.relieve_map_pressure(where=f"after {skill}")

    summary = {"skills": args.skills, "seeds": args.seeds, "episodes": args.episodes,
               "oracle_dir": args.out,
               "mean_success": float(np.mean([r["success"] for r in rows]))}
    summary = train.report_summary(summary, rows, args.out_json)
    if args.report:
        Path(args.report).write_text(markdown(rows, summary))


def _medians(closest) -> list:
    """Per phase: the median over the episodes that acted in it, in cm (None if none did)."""
    import numpy as np

    return [None if np.all(np.isnan(c)) else round(100 * float(np.nanmedian(c)), 2)
            for c in closest.T]


def _code(c) -> str:
    if isinstance(c, dict) and c.get("commit"):
        return c["commit"][:7] + (" + local changes" if c.get("dirty") else "")
    return str(c)


def _cm(v) -> str:
    return "—" if v is None else f"{v:.1f}"


def _pct(v) -> str:
    return "—" if v is None else f"{100 * v:.0f}"


def markdown(rows: list[dict], summary: dict) -> str:
    """The table: per skill and seed, the share of episodes that reached each waypoint of the
    expert's plan (left its phase before the timeout), oracle against expert."""
    lines = [
        "| skill | seed | oracle % | expert % | waypoints reached, oracle / expert % (k: …) "
        "| closest to each waypoint, oracle / expert cm (median) | timed out, oracle % "
        "| failed episodes' last phase % | first close on the expert's object % |",
        "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        reach = " · ".join(f"{k}: {100 * o:.0f}/{100 * e:.0f}" for k, (o, e) in enumerate(
            zip(r["reached"]["oracle"], r["reached"]["expert"], strict=True)))
        close = " · ".join(f"{k}: {_cm(o)}/{_cm(e)}" for k, (o, e) in enumerate(
            zip(r["closest_cm_median"]["oracle"][:-1], r["closest_cm_median"]["expert"][:-1],
                strict=True)))
        timed = " · ".join(f"{k}: {100 * v:.0f}" for k, v in enumerate(r["timed_out"]["oracle"])
                           if v)
        fail = " · ".join(f"{k}: {100 * v:.0f}" for k, v in enumerate(r["failed_end_phase"]) if v)
        lines.append(f"| {r['skill']} | {r['seed']} | {100 * r['success']:.1f} | "
                     f"{100 * r['expert_success']:.1f} | {reach} | {close} | {timed or '—'} | "
                     f"{fail or '—'} | {_pct(r['first_close_on_experts_object'])} |")
    return (f"Generated by `python benchmarks/failure_phases.py` (oracle cache "
            f"`{summary['oracle_dir']}`, {summary['episodes']} held-out-phrasing episodes per "
            f"skill and seed; code {_code(summary['code'])}).\n\n" + "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
