"""Text-encoder throughput: 1,000 distinct instructions, cold (with compile) and warm.

Prints one JSON object. Baselines, measured in the same run:
- `plain`: the un-bucketed path — chunks of 32 in input order, each padded to its own longest
  text, one `jax.jit(sentence_embedding)` per shape on the default device (what a direct port
  of sentence-transformers' `encode` does).
- `roofline`: FLOPs of the real (unpadded) tokens at the GFLOP/s of a NumPy matmul of the
  model's largest shape, i.e. the time a perfect implementation would need on this CPU.

    python -m benchmarks.text_encode [--repeats 3] [--persistent-cache]   # from the repo root
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import time

from sc_jax import runtime


def instructions(n: int) -> list[str]:
    """`n` distinct manipulation instructions (combinatorial, deterministic)."""
    verbs = ["pick up", "push", "slide", "put away", "stack", "grab", "lift", "rotate"]
    colours = ["red", "blue", "green", "yellow", "maroon", "azure", "gray", "violet"]
    objects = ["block", "cup", "jar", "button", "drawer handle", "bottle", "doll", "bulb"]
    places = ["", " onto the shelf", " into the box", " to the left of the rack"]
    texts = [
        f"{v} the {c} {o}{p}" for v, c, o, p in itertools.product(verbs, colours, objects, places)
    ]
    if n > len(texts):
        raise ValueError(f"at most {len(texts)} distinct instructions")
    return texts[:n]


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _median(fn, repeats: int) -> float:
    return statistics.median(_timed(fn) for _ in range(repeats))


def plain_encode(encoder, texts: list[str], batch_size: int = 32):
    """The un-bucketed baseline: input-order chunks, each padded to its longest text."""
    import jax
    import numpy as np

    from sc_jax.text import sentence_embedding

    embed = jax.jit(sentence_embedding, static_argnames="config")
    out = [
        embed(encoder.params, *encoder.tokenize(texts[i : i + batch_size]), encoder.config)
        for i in range(0, len(texts), batch_size)
    ]
    return np.concatenate([np.asarray(o) for o in out])


def roofline_seconds(encoder, texts: list[str]) -> tuple[float, float]:
    """(seconds, GFLOP/s): the encoder's FLOPs on the unpadded tokens at NumPy matmul speed."""
    import numpy as np

    c = encoder.config
    lengths = encoder.tokenize(texts)[1].sum(1).astype(np.float64)
    d, f = c.hidden_size, c.intermediate_size
    per_token = 2 * (4 * d * d + 2 * d * f)  # q, k, v, out + the two MLP maps
    attention = 2 * 2 * d * lengths**2  # scores and context
    flops = c.num_layers * (per_token * lengths.sum() + attention.sum())
    rng = np.random.default_rng(0)
    a = rng.standard_normal((2048, d), np.float32)
    b = rng.standard_normal((d, f), np.float32)
    a @ b  # first call pays for thread start-up
    seconds = _median(lambda: a @ b, 20)
    gflops = 2 * a.shape[0] * d * f / seconds / 1e9
    return flops / (gflops * 1e9), gflops


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--persistent-cache",
        action="store_true",
        help="keep the on-disk compilation cache on (cold then measures cache loads)",
    )
    args = parser.parse_args()
    runtime.configure(**({} if args.persistent_cache else {"cache_dir": None}))

    import jax
    import numpy as np

    from sc_jax.text import TextEncoder, prompt

    bare = instructions(args.n)
    prompted = [prompt("franka" if i % 2 else "ur5", t) for i, t in enumerate(bare)]
    start = time.perf_counter()
    encoder = TextEncoder()
    load_s = time.perf_counter() - start

    def ours_cold(texts):
        jax.clear_caches()
        encoder.clear_cache()
        encoder.encode(texts)

    def ours_warm(texts):
        encoder.clear_cache()
        encoder.encode(texts)

    def plain_cold(texts):
        jax.clear_caches()
        plain_encode(encoder, texts)

    result = {
        "machine": runtime.machine(),
        "n_texts": args.n,
        "repeats": args.repeats,
        "devices": len(encoder.devices),
        "persistent_compile_cache": args.persistent_cache,
        "load_s": round(load_s, 3),
    }
    for name, texts in (("bare", bare), ("prompted", prompted)):
        cold = _median(lambda t=texts: ours_cold(t), args.repeats)
        warm = _median(lambda t=texts: ours_warm(t), args.repeats)
        cached = _median(lambda t=texts: encoder.encode(t), args.repeats)
        base_cold = _median(lambda t=texts: plain_cold(t), args.repeats)
        base_warm = _median(lambda t=texts: plain_encode(encoder, t), args.repeats)
        roof, gflops = roofline_seconds(encoder, texts)
        diff = np.abs(plain_encode(encoder, texts) - encoder.encode(texts)).max()
        result[name] = {
            "mean_tokens": round(float(encoder.tokenize(texts)[1].sum(1).mean()), 1),
            "cold_s": round(cold, 3),
            "warm_s": round(warm, 3),
            "cached_s": round(cached, 4),
            "warm_sentences_per_s": round(args.n / warm, 1),
            "cold_sentences_per_s": round(args.n / cold, 1),
            "plain_cold_s": round(base_cold, 3),
            "plain_warm_s": round(base_warm, 3),
            "speedup_vs_plain_cold": round(base_cold / cold, 2),
            "speedup_vs_plain_warm": round(base_warm / warm, 2),
            "roofline_s": round(roof, 3),
            "numpy_matmul_gflops": round(gflops, 1),
            "warm_over_roofline": round(warm / roof, 2),
            "max_abs_diff_vs_plain": float(diff),
        }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
