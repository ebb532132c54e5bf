"""`tasks.runner`'s store of exported rollout programs: a later process skips the trace and
gets the numbers of a process that traced (and of one without the store).

The processes compile at XLA backend optimisation level 0 (`runner.FAST_COMPILE`, less compile
time): the store keeps the program without options, which apply to the compile of what is
loaded; an unknown option is refused by XLA on both paths, so options reach the compile."""

import json
import subprocess
import sys

import numpy as np

_RUN = r"""
import json, sys
from sc_jax import runtime
runtime.configure(cache_dir=sys.argv[1] or None)
import jax, jax.numpy as jnp, numpy as np
import tasks
from tasks import runner
env = tasks.make("S13")
traces = []
step = env._step
env._step = lambda *a: (traces.append(1), step(*a))[1]  # counts traces, not steps
n = 16
ep = runner.sample_episodes(env, jax.random.key(0), n, split="train")
ctx = {"variation": jnp.asarray(ep.variation), "mode": jnp.zeros(n, jnp.int32)}
r = runner.rollout(runner.scripted_policy(env), env, jax.random.key(0), n, 150, episodes=ep,
                   context=ctx, record=True, compiler_options=runner.FAST_COMPILE)
np.savez(sys.argv[2], success=r.success, length=r.length, action=r.trajectory["action"],
         **{f"obs_{k}": v for k, v in r.trajectory["obs"].items()})
out = {"traces": len(traces), "programs": len(runner._programs)}
if len(sys.argv) > 3:  # the options reach XLA's compile: an unknown one is refused by name
    try:
        runner.rollout(runner.scripted_policy(env), env, jax.random.key(0), n, 150,
                       episodes=ep, context=ctx, record=True,
                       compiler_options={"xla_no_such_option_sc_jax": 1})
        out["unknown_option"] = "accepted"
    except Exception as err:
        out["unknown_option"] = ("refused" if "No such compile option" in str(err)
                                 else f"{type(err).__name__}: {err}")
print(json.dumps(out))
"""


def _run(cache, out, *extra):
    p = subprocess.run([sys.executable, "-c", _RUN, str(cache), str(out), *extra],
                       capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_a_later_process_loads_the_exported_rollout_with_the_same_numbers(tmp_path):
    cache = tmp_path / "xla"
    # "check": then a rollout with an unknown XLA option, which XLA must refuse (options that
    # never reached the compile would pass silently): traced (plain) and loaded (second).
    plain = _run("", tmp_path / "plain.npz", "check")  # no cache directory: no store
    first = _run(cache, tmp_path / "first.npz")
    second = _run(cache, tmp_path / "second.npz", "check")
    assert plain == {"traces": 1, "programs": 0, "unknown_option": "refused"}
    # Traced once, to export it. Four programs: the skill's reset and step, the policy's init
    # and act (`tasks.runner.rollout`).
    assert first == {"traces": 1, "programs": 4}
    # Loaded: the rollout was not traced.
    assert second == {"traces": 0, "programs": 4, "unknown_option": "refused"}
    stored = list((tmp_path / "xla.exports").iterdir())
    assert len(stored) == 4 and all(f.name.startswith("S13-") for f in stored)
    # Torn store entries are exported again, not trusted.
    for f in stored:
        f.write_bytes(b"not a program")
    torn = _run(cache, tmp_path / "torn.npz")
    assert torn == {"traces": 1, "programs": 4}
    a = np.load(tmp_path / "plain.npz")
    for name in ("first", "second", "torn"):
        b = np.load(tmp_path / f"{name}.npz")
        assert a.files == b.files
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name} {k}")


def test_prune_exports_removes_the_least_recently_used(tmp_path):
    import os

    from tasks import runner

    sizes = {"a": 400, "b": 300, "c": 200, "d": 100}  # a used longest ago, d most recently
    for i, (name, size) in enumerate(sizes.items()):
        f = tmp_path / f"S1-{name}.jaxexport"
        f.write_bytes(b"x" * size)
        os.utime(f, (1000 + i, 1000 + i))
    (tmp_path / "notes.txt").write_bytes(b"y" * 5000)  # not a stored program: left alone
    removed = runner.prune_exports(tmp_path, max_bytes=350)
    assert [f.name for f in removed] == ["S1-a.jaxexport", "S1-b.jaxexport"]  # 1000 → 300
    assert sorted(f.name for f in tmp_path.iterdir()) == [
        "S1-c.jaxexport", "S1-d.jaxexport", "notes.txt"]
    # The file just stored stays even if it is the oldest; an empty budget removes the rest.
    keep = tmp_path / "S1-c.jaxexport"
    assert [f.name for f in runner.prune_exports(tmp_path, 0, keep=keep)] == ["S1-d.jaxexport"]
    assert runner.prune_exports(tmp_path, 10**6) == []
    assert keep.exists()


def test_exports_budget_from_the_environment(monkeypatch):
    import pytest

    from tasks import runner

    monkeypatch.delenv("SC_JAX_EXPORTS_MAX_MB", raising=False)
    assert runner.exports_budget() == 512 * 2**20
    monkeypatch.setenv("SC_JAX_EXPORTS_MAX_MB", "1.5")
    assert runner.exports_budget() == 3 * 2**19
    for bad in ("lots", "-1", "nan"):
        monkeypatch.setenv("SC_JAX_EXPORTS_MAX_MB", bad)
        with pytest.raises(ValueError, match="SC_JAX_EXPORTS_MAX_MB"):
            runner.exports_budget()
