"""`sc_jax.runtime`: the memory-map guard that keeps long runs under `vm.max_map_count`, the
compile clock, and the machine record."""

import json
import mmap
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sc_jax import runtime

linux = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="needs /proc")


@linux
def test_map_count_sees_a_new_mapping():
    before = runtime.map_count()
    # Two guard-separated anonymous maps of different protection cannot be merged by the
    # kernel with their neighbours, so the count must grow.
    m = mmap.mmap(-1, 64 * mmap.PAGESIZE)
    keep = mmap.mmap(-1, 64 * mmap.PAGESIZE, prot=mmap.PROT_READ)
    try:
        assert runtime.map_count() >= before + 1
    finally:
        m.close()
        keep.close()
    cap = runtime.max_map_count()
    with open("/proc/sys/vm/max_map_count") as f:
        assert cap == int(f.read())


def _traced_function():
    traces = []

    @jax.jit
    def f(x):
        traces.append(1)
        return x * 2.0

    return f, traces


@linux
def test_relieve_map_pressure_drops_compiled_programs_only_above_threshold(monkeypatch, capsys):
    f, traces = _traced_function()
    x = jnp.ones(3)
    f(x)
    f(x)
    assert len(traces) == 1
    monkeypatch.setattr(runtime, "max_map_count", lambda: 10**12)  # far below the cap
    assert runtime.relieve_map_pressure(0.5) is None
    f(x)
    assert len(traces) == 1  # still compiled
    monkeypatch.setattr(runtime, "max_map_count", lambda: 2)  # far above the cap
    rel = runtime.relieve_map_pressure(0.5, where="in the test")
    assert rel is not None and rel["max_map_count"] == 2 and rel["maps_before"] > 2
    assert "vm.max_map_count" in capsys.readouterr().err
    assert float(f(x)[0]) == 2.0  # still usable, and traced again
    assert len(traces) == 2


def test_relieve_map_pressure_is_a_no_op_when_counts_are_unknown(monkeypatch):
    f, traces = _traced_function()
    f(jnp.ones(2))
    monkeypatch.setattr(runtime, "map_count", lambda: None)
    assert runtime.relieve_map_pressure(0.0) is None
    f(jnp.ones(2))
    assert len(traces) == 1


def test_compile_clock_counts_each_new_program_once():
    f = jax.jit(lambda x: jnp.tanh(x) * 3.0 + x.sum())
    x = np.arange(7.0, dtype=np.float32)  # a host array: making it compiles nothing
    before = runtime.compile_clock()
    f(x).block_until_ready()
    again = runtime.compile_clock()  # raw seconds (compile_delta rounds them to 0.1)
    assert again["programs"] - before["programs"] == 1
    assert again["trace_s"] > before["trace_s"] and again["backend_s"] > before["backend_s"]
    f(x).block_until_ready()  # the same shapes: no trace, no compile
    assert runtime.compile_clock() == again
    f(np.arange(5.0, dtype=np.float32)).block_until_ready()  # a new shape: one more program
    assert runtime.compile_delta(again)["programs"] == 1


def test_compile_sum_adds_accounts_key_by_key():
    a = {"trace_s": 1.25, "lower_s": 0.5, "backend_s": 3.0, "cache_load_s": 0.0, "programs": 2,
         "cache_hits": 1, "lock_wait_s": 0.0}
    b = {**a, "trace_s": 0.3, "programs": 5, "lock_wait_s": 2.0}
    total = runtime.compile_sum([a, b])
    assert total == {"trace_s": 1.6, "lower_s": 1.0, "backend_s": 6.0, "cache_load_s": 0.0,
                     "programs": 7, "cache_hits": 2, "lock_wait_s": 2.0}
    assert runtime.compile_sum([]) == {k: 0 for k in a}  # nothing generated: all zero

_CACHED_CALL = """
import sys, json
from sc_jax import runtime
runtime.configure(host_devices=1, cache_dir=sys.argv[1])
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
before = runtime.compile_clock()
jax.jit(lambda x: jnp.cos(x) @ x.T)(np.ones((8, 8), np.float32)).block_until_ready()
print(json.dumps(runtime.compile_delta(before)))
"""


def test_compile_clock_sees_persistent_cache_loads(tmp_path):
    import json
    import subprocess

    def call():
        out = subprocess.run([sys.executable, "-c", _CACHED_CALL, str(tmp_path / "cache")],
                             capture_output=True, text=True, check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])

    cold, warm = call(), call()  # two fresh processes sharing one cache directory
    assert cold["programs"] == warm["programs"] == 1
    assert cold["cache_hits"] == 0 and warm["cache_hits"] == 1


def test_machine_reads_model_and_vector_units(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\n"
                    "flags\t\t: fpu sse4_2 avx avx2 fma\n\n"
                    "processor\t: 1\nmodel name\t: Test CPU 9000\nflags\t\t: fpu avx512f\n")
    m = runtime.machine(info)
    # The first processor's entries; the extensions in a fixed order, unknown flags dropped.
    assert m["cpu"] == "Test CPU 9000" and m["simd"] == ["sse4_2", "avx", "avx2", "fma"]
    assert m["cores"] == os.cpu_count() and m["jax"] == jax.__version__
    gone = runtime.machine(tmp_path / "missing")  # no /proc: the platform's name, no flags
    assert gone["simd"] == [] and isinstance(gone["cpu"], str)
    json.dumps(m)


def test_code_version_is_the_checkouts_commit_and_sees_tracked_edits(tmp_path):
    import shutil
    import subprocess

    if shutil.which("git") is None:
        pytest.skip("needs git")
    repo = tmp_path / "repo"
    repo.mkdir()

    def git(*args):
        return subprocess.run(("git", "-C", str(repo), "-c", "user.name=t", "-c",
                               "user.email=t@t", *args), check=True, capture_output=True,
                              text=True).stdout.strip()

    git("init", "-q")
    (repo / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("commit", "-q", "-m", "one")
    head = git("rev-parse", "HEAD")
    assert len(head) == 40
    assert runtime.code_version(repo) == {"commit": head, "dirty": False}
    (repo / "run.log").write_text("output\n")  # untracked outputs are not code changes
    assert runtime.code_version(repo) == {"commit": head, "dirty": False}
    (repo / "a.py").write_text("x = 2\n")
    assert runtime.code_version(repo) == {"commit": head, "dirty": True}
    git("commit", "-q", "-am", "two")
    assert runtime.code_version(repo)["commit"] not in (head, None)
    assert runtime.code_version(tmp_path / "not_a_repo") is None
    (repo / "site").mkdir()  # a folder inside a checkout is not that checkout's code
    assert runtime.code_version(repo / "site") is None
    root = Path(runtime.__file__).resolve().parents[1]
    if (root / ".git").exists():  # this suite run from a clone (as `.ci/run` does)
        assert runtime.code_version()["commit"] == subprocess.run(
            ("git", "-C", str(root), "rev-parse", "HEAD"), check=True, capture_output=True,
            text=True).stdout.strip()
    p = runtime.provenance()
    assert p["machine"] == runtime.machine() and set(p) == {"machine", "code"}
