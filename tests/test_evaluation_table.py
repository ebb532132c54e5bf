"""The markdown table of `sc_jax.evaluation.markdown` (what evaluate.py prints and writes)."""

import math

from sc_jax import evaluation


def _result(per_skill, routing):
    return {"summary": {"per_skill": per_skill, "asr_mean": 0.25, "fr_mean": math.nan,
                        "asr_mean_stream": math.nan, "fr_mean_stream": math.nan},
            "routing_accuracy": routing}


def test_markdown_rows_and_missing_values():
    ps = {"S1": {"asr": 0.5, "ci95": (0.43, 0.57), "sr_gt": 0.6, "fr": (0.6 - 0.5) / 0.6},
          "S17": {"asr": 0.0, "ci95": (0.0, 0.019), "sr_gt": 0.0, "fr": math.nan}}
    md = evaluation.markdown({"m": _result(ps, 1.0)})
    assert "| m | 50.0 | 0.0 | 25.0 |" in md  # ASR row: S1, S17, mean
    assert "| S1 | 50.0 | 43.0–57.0 | 60.0 | 16.7 |" in md
    assert "| S17 | 0.0 | 0.0–1.9 | 0.0 | n/a |" in md
    assert "held-out phrasings): 100.0%" in md
    # An evaluation of S17/S18 only has no S1–S16 means and no routing accuracy: "n/a", no "%".
    md = evaluation.markdown({"m": _result(ps, math.nan)})
    assert "held-out phrasings): n/a\n" in md
    assert "mean ASR S1–S16 n/a, mean FR S1–S16 n/a" in md and "n/a%" not in md
