"""`tasks.runner`'s store of exported rollout programs: a later process skips the trace and
gets the numbers of a process that traced (and of one without the store)."""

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
                   context=ctx, record=True)
np.savez(sys.argv[2], success=r.success, length=r.length, action=r.trajectory["action"],
         **{f"obs_{k}": v for k, v in r.trajectory["obs"].items()})
print(json.dumps({"traces": len(traces), "programs": len(runner._programs)}))
"""


def _run(cache, out):
    p = subprocess.run([sys.executable, "-c", _RUN, str(cache), str(out)], capture_output=True,
                       text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_a_later_process_loads_the_exported_rollout_with_the_same_numbers(tmp_path):
    cache = tmp_path / "xla"
    plain = _run("", tmp_path / "plain.npz")  # no cache directory: no store, traced as ever
    first = _run(cache, tmp_path / "first.npz")
    second = _run(cache, tmp_path / "second.npz")
    assert plain == {"traces": 1, "programs": 0}
    assert first == {"traces": 1, "programs": 1}  # traced once, to export it
    assert second == {"traces": 0, "programs": 1}  # loaded: the rollout was not traced
    stored = list((tmp_path / "xla.exports").iterdir())
    assert len(stored) == 1 and stored[0].name.startswith("S13-")
    # A torn store entry is exported again, not trusted.
    stored[0].write_bytes(b"not a program")
    torn = _run(cache, tmp_path / "torn.npz")
    assert torn == {"traces": 1, "programs": 1}
    a = np.load(tmp_path / "plain.npz")
    for name in ("first", "second", "torn"):
        b = np.load(tmp_path / f"{name}.npz")
        assert a.files == b.files
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name} {k}")
