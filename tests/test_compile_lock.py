"""The cross-process lock around a rollout program's first call (`tasks.runner`)."""

import multiprocessing
import time
import uuid

import jax
import numpy as np
import pytest

from tasks import runner


def _first_call(cache: str, skill: str, queue) -> None:
    from sc_jax import runtime

    jax.config.update("jax_compilation_cache_dir", cache)
    asked = time.monotonic()
    with runner._first_call_lock(skill, _first_call, (np.zeros(3),)):
        t0 = time.monotonic()
        time.sleep(0.5)  # stands for a compile
        t1 = time.monotonic()
    queue.put((t0, t1, asked, runtime.compile_clock()["lock_wait_s"]))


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
    (a0, a1, _, a_wait), (b0, b1, b_asked, b_wait) = spans
    assert b0 >= a1  # the second began after the first had finished
    # The compile clock counts the wait: none for the first; for the second, the time from
    # asking to getting the lock if it asked while the first held it (else none).
    assert a_wait == 0.0
    assert b_wait == pytest.approx(max(0.0, b0 - b_asked), abs=0.05)
    if b_asked < a1 - 0.1:
        assert b_wait > 0.05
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
