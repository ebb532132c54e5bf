"""Process-level JAX set-up shared by every entry point: XLA flags and the compilation cache.

XLA reads `XLA_FLAGS` once, when the backend starts, so `configure()` must run before the
first JAX computation. Entry points (`train.py`, `evaluate.py`, `python -m tasks.*`,
benchmarks, tests' `conftest.py`) call it first thing.

Flags, with the measurements behind them (`../shared/MJX_NOTES.md`):
- `--xla_cpu_use_fusion_emitters=false`: without it, MJX forward kinematics of hinge chains
  compiles to exponentially slow code (a 7-hinge chain: 510 ms vs 1.6 ms per step).
- `--xla_force_host_platform_device_count=2`: one XLA CPU device keeps ~1.4 of the 2 cores
  busy; sharding the env batch over two host devices doubled MJX throughput.

Memory maps: every compiled XLA CPU program keeps its machine code in its own memory
mappings, ~1000 of them for one MJX policy rollout (measured: +1084 maps for the S6 rollout;
`--xla_cpu_parallel_codegen_split_count=1` only brought it to 953). Linux caps a process at
`vm.max_map_count` (65530 by default), and past it LLVM fails with "Cannot allocate memory"
while RAM is free: `make demo` died so at stage 14 of the stream, with 7.7 GB resident on a
24 GB machine. `relieve_map_pressure()` drops every compiled program when the process nears
the cap (they come back from the persistent cache, ~11 s for that rollout instead of 35 s),
and the long entry points call it between stages and skills.
Measured in the `demo` stream (`make demo`): a skill's policy rollout adds 1150–1600 maps when
it compiles and none when it is reused (Seq-FT and the final evaluation run the programs
SkillsCrafter compiled); the training epoch adds ~600–1500 per new data-size bucket (S1–S4
of both methods, `log.jsonl` records `maps` per stage). At threshold 0.5 the guard dropped
every program after SkillsCrafter's last stage (33.8k maps) and each of the 18 rollouts was
traced and loaded again for Seq-FT; the default is 0.75 × the cap (49k of 65530).
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

DEFAULT_CACHE = Path(os.environ.get("SC_JAX_CACHE", Path.home() / ".cache" / "sc_jax" / "xla"))
_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
_configured = False


def configure(host_devices: int = 2, cache_dir: str | Path | None = DEFAULT_CACHE) -> None:
    """Set XLA flags (if JAX has not started yet) and turn on the persistent compilation cache.

    Args:
      host_devices: number of forced XLA CPU devices (1 disables the split).
      cache_dir: persistent compilation cache directory, or None to leave it off.
    """
    global _configured
    if _configured:
        return
    flags = os.environ.get("XLA_FLAGS", "").split()
    wanted = list(_FLAGS)
    if host_devices > 1:
        wanted.append(f"--xla_force_host_platform_device_count={host_devices}")
    for flag in wanted:
        key = flag.split("=")[0]
        if not any(f.split("=")[0] == key for f in flags):
            flags.append(flag)
    backend_started = "jax" in sys.modules and _backend_initialised()
    if backend_started:
        warnings.warn(
            "sc_jax.runtime.configure() called after JAX started its backend; XLA flags "
            "(fusion emitters off, host device count) are not applied.",
            stacklevel=2,
        )
    else:
        os.environ["XLA_FLAGS"] = " ".join(flags)
    import jax

    if cache_dir is not None:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(cache_dir))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _configured = True


def machine(cpuinfo: str | Path = "/proc/cpuinfo") -> dict:
    """What the numbers were measured on: CPU model and its vector extensions, cores, versions.

    float32 results move at rounding size between CPUs (XLA picks kernels by the vector units:
    an AMD EPYC with AVX2 only gave a batched and a per-sample forward 1.6e-5 apart where earlier
    machines agreed to 1e-5), so benchmarks and run logs record it beside their numbers.
    """
    import platform

    import jax

    first = {}  # the first processor's entries
    try:
        for line in Path(cpuinfo).read_text().splitlines():
            key, _, value = line.partition(":")
            first.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    model = first.get("model name") or platform.processor() or platform.machine()
    flags = set(first.get("flags", "").split())
    simd = [f for f in ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_bf16", "amx_tile")
            if f in flags]
    return {"cpu": model, "simd": simd, "cores": os.cpu_count(),
            "python": platform.python_version(), "jax": jax.__version__}


def code_version(root: str | Path | None = None) -> dict | None:
    """The git commit of the code that ran, and whether the work tree had uncommitted changes
    (None outside a git checkout, or without `git`): results record it beside the machine so
    that a table can be traced to the code that made it.

    `dirty` counts tracked files only: run outputs (`runs/`, `data/`) are not code.
    """
    import subprocess

    root = Path(__file__).resolve().parents[1] if root is None else Path(root)

    def git(*args: str) -> str:
        return subprocess.run(("git", "-C", str(root), *args), capture_output=True, text=True,
                              check=True, timeout=30).stdout.strip()

    try:
        # Only the checkout the code is: not a repository that merely contains it (a `.venv`
        # inside a clone holding a non-editable install).
        if Path(git("rev-parse", "--show-toplevel")).resolve() != root.resolve():
            return None
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def provenance() -> dict:
    """What a result was computed with: the machine (`machine`) and the code (`code_version`)."""
    return {"machine": machine(), "code": code_version()}


def map_count() -> int | None:
    """Memory mappings of this process (None where `/proc` does not exist)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def max_map_count() -> int | None:
    """The kernel's per-process mapping cap `vm.max_map_count` (None if unknown)."""
    try:
        return int(Path("/proc/sys/vm/max_map_count").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def release_compiled() -> None:
    """Drop every compiled program and trace of this process (`jax.clear_caches`).

    Jitted functions stay usable: their next call traces again and loads the executable from
    the persistent compilation cache (or compiles it), which costs time, not correctness.
    """
    import gc

    import jax

    jax.clear_caches()
    gc.collect()


def relieve_map_pressure(threshold: float = 0.75, where: str = "") -> dict | None:
    """`release_compiled()` if the mappings exceed `threshold` × `vm.max_map_count`.

    Returns None if nothing was released (also where the counts are unknown: not Linux), else
    `{"maps_before", "maps_after", "max_map_count"}` for the caller's log.
    """
    n, cap = map_count(), max_map_count()
    if n is None or cap is None or n <= threshold * cap:
        return None
    release_compiled()
    after = map_count()
    print(f"[runtime] {n} memory maps of the {cap} the kernel allows (vm.max_map_count)"
          f"{' ' + where if where else ''}: dropped the compiled programs ({after} left); "
          "they reload from the compilation cache", file=sys.stderr, flush=True)
    return {"maps_before": n, "maps_after": after, "max_map_count": cap}


def _backend_initialised() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge._backends)  # noqa: SLF001 - no public query exists
    except Exception:  # pragma: no cover - internal layout changed
        return True


# ----- where compile time goes ------------------------------------------------------------------
# JAX reports, through `jax.monitoring`, the seconds it spends turning a jitted call into a
# program: tracing to a jaxpr, lowering to StableHLO, and the backend step (an XLA compile, or
# a load from the persistent cache: a hit still traces and lowers first, to form the key).
_COMPILE_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "backend_s",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load_s",
}
# `lock_wait_s`: seconds spent waiting for another process to finish compiling a rollout both
# need (`tasks.runner`'s first-call lock, `add_lock_wait`); not compile time of this process.
_compile_totals = {"trace_s": 0.0, "lower_s": 0.0, "backend_s": 0.0, "cache_load_s": 0.0,
                   "programs": 0, "cache_hits": 0, "lock_wait_s": 0.0}
_clock_on = False


def _on_duration(event: str, duration: float, **_) -> None:
    key = _COMPILE_EVENTS.get(event)
    if key is not None:
        _compile_totals[key] += duration
        if key == "backend_s":
            _compile_totals["programs"] += 1


def _on_event(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _compile_totals["cache_hits"] += 1


def add_lock_wait(seconds: float) -> None:
    """Count `seconds` spent blocked on another process's compile (`compile_clock`'s
    `lock_wait_s`)."""
    _compile_totals["lock_wait_s"] += seconds


def compile_clock() -> dict:
    """This process's compile accounting so far: seconds spent tracing (`trace_s`), lowering
    (`lower_s`) and in the backend (`backend_s`: XLA compiles plus persistent-cache loads, of
    which `cache_load_s` reading the cache), the number of backend programs (`programs`) and of
    those loaded from the persistent cache (`cache_hits`), and the seconds spent waiting for
    another process to compile a program this one then loads (`lock_wait_s`). The first call
    starts the clock; `compile_delta(before)` is the account of what ran since `before`."""
    global _clock_on
    if not _clock_on:
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        jax.monitoring.register_event_listener(_on_event)
        _clock_on = True
    return dict(_compile_totals)


def compile_delta(before: dict, after: dict | None = None) -> dict:
    """The compile account between two `compile_clock()` readings (`after` defaults to now;
    seconds rounded to 0.1)."""
    now = compile_clock() if after is None else after
    return {k: (round(now[k] - before.get(k, 0.0), 1) if k.endswith("_s")
                else now[k] - before.get(k, 0)) for k in now}


def compile_sum(accounts) -> dict:
    """The sum of several `compile_delta` accounts (e.g. of processes that ran side by side:
    process-seconds, not wall time); seconds rounded to 0.1."""
    total = {k: (0.0 if k.endswith("_s") else 0) for k in _compile_totals}
    for a in accounts:
        for k, v in a.items():
            total[k] = total.get(k, 0) + v
    return {k: round(v, 1) if k.endswith("_s") else v for k, v in total.items()}
