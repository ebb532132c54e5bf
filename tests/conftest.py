"""Shared test set-up: XLA flags and the compilation cache before JAX starts; hypothesis profile."""

from sc_jax import runtime

runtime.configure()

import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

# jit compiles make the first example slow; the examples themselves are cheap.
settings.register_profile(
    "sc_jax", deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("sc_jax")


# Files whose groups take the most worker time (`--durations`, 2026-12-18; test_rollout_engine,
# 3.3 min, added 2026-12-22), in that order: run first, so that the many short tests fill the
# end and no worker waits on a long group at the end.
LONGEST_FIRST = ("test_stream", "test_oracle", "test_tasks_api", "test_exported",
                 "test_rollout_engine", "test_pretrain_data", "test_training", "test_policy",
                 "test_skills_group_a", "test_tasks")


def pytest_collection_modifyitems(items):
    """`make test` runs the suite on two pytest-xdist workers (`-n 2 --dist loadgroup`). A test's
    group is its file, so a module-scoped fixture (test_stream.py's toy run) and a file's
    in-process compiles are made on one worker only; a test of a parametrized module-scoped
    fixture is grouped by its parameter too (test_tasks.py: one group per skill, so its 18
    scripted-rollout compiles spread over both). An explicit `xdist_group` mark is kept. The
    files of `LONGEST_FIRST` are moved to the front, in its order (each file's own order is
    kept): xdist hands out groups in collection order."""
    for item in items:
        if item.get_closest_marker("xdist_group") is not None:
            continue
        params = getattr(getattr(item, "callspec", None), "params", {})
        defs = item._fixtureinfo.name2fixturedefs
        split = sorted(f"{name}={params[name]}" for name in params
                       if name in defs and defs[name][-1].scope == "module")
        item.add_marker(pytest.mark.xdist_group("::".join([item.module.__name__, *split])))
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__, len(rank)))


@pytest.fixture(scope="session")
def tiny_base():
    """A factory: `tiny_base(out)` saves a tiny random base (key 7) at `out` and returns the
    demo pretraining config that points at it (the stream and oracle tests' frozen base)."""
    import dataclasses

    import jax

    from sc_jax import checkpoint, pretrain
    from sc_jax import policy as policy_lib

    def make(out) -> pretrain.PretrainConfig:
        pc = policy_lib.PRESETS["tiny"]
        pre = dataclasses.replace(pretrain.PRESETS["demo"], policy=pc, out=str(out))
        params = policy_lib.init_params(jax.random.key(7), pc)
        checkpoint.save(pre.out, {"params": params}, kind=pretrain.KIND,
                        config={"policy": dataclasses.asdict(pc),
                                "pretrain": dataclasses.asdict(pre)})
        return pre

    return make
