"""The cross-process lock around a rollout program's first call (`tasks.runner`)."""

import multiprocessing
import time
import uuid

import jax
import numpy as np
import pytest

from tasks import runner


def _first_call(cache: str, skill: str, queue) -> None:
    jax.config.update("jax_compilation_cache_dir", cache)
    with runner._first_call_lock(skill, _first_call, (np.zeros(3),)):
        t0 = time.monotonic()
        time.sleep(0.5)  # stands for a compile
        queue.put((t0, time.monotonic()))


def test_two_processes_take_turns_at_a_first_call(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    skill = f"lock-{uuid.uuid4().hex[:8]}"
    procs = [ctx.Process(target=_first_call, args=(str(tmp_path), skill, queue))
             for _ in range(2)]
    for p in procs:
        p.start()
    spans = sorted(queue.get(timeout=60) for _ in procs)
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    (a0, a1), (b0, b1) = spans
    assert b0 >= a1  # the second began after the first had finished
    assert (runner.lock_dir(tmp_path) / f"rollout-{skill}.lock").exists()


def test_later_calls_do_not_lock(monkeypatch):
    # The test session's cache directory (tests/conftest.py: sc_jax.runtime.configure()).
    assert jax.config.jax_compilation_cache_dir
    args = (np.zeros(4),)
    skill = f"lock-{uuid.uuid4().hex[:8]}"
    with runner._first_call_lock(skill, test_later_calls_do_not_lock, args):
        pass
    import fcntl

    def refuse(*a):
        raise AssertionError("locked again")

    monkeypatch.setattr(fcntl, "flock", refuse)
    with runner._first_call_lock(skill, test_later_calls_do_not_lock, args):
        pass  # the same program and shapes: no lock
    with pytest.raises(AssertionError, match="locked again"):
        with runner._first_call_lock(skill, test_later_calls_do_not_lock,
                                     (np.zeros(5),)):  # new shapes: a first call again
            pass
