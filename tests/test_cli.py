"""The tyro command lines' help: every option documented by its own comment.

tyro takes a field's help from the comment beside or above it, and a field with no comment of
its own after one documented by a comment block above it gets that block too: `--lr`,
`--batch-size` and `--rank` of `sc_jax.oracle` once all read "Epochs per UR5 skill …", and
`--skillscrafter.sot-eps` read the SOT mode's text. No two options may share a help text.
"""

import json
import re

import pytest

import train as train_mod
from sc_jax import oracle, pretrain

# An option's first line and its continuation lines, in tyro's box (a terminal) or without it.
OPTION = re.compile(r"^[│|]?\s+(--[a-z][\w.-]*)")
MORE = re.compile(r"^[│|]?\s{4,}\S")
DEFAULT = re.compile(r"\(default:[^)]*\)")


def _help_texts(text: str) -> dict[str, str]:
    """Option → its help text (the default dropped, whitespace collapsed), from `--help`."""
    out, current = {}, None
    for line in text.splitlines():
        m = OPTION.match(line)
        if m:
            current = m.group(1)
            out[current] = line[m.end():]
        elif current and MORE.match(line):
            out[current] += " " + line
        else:
            current = None
    clean = lambda s: " ".join(DEFAULT.sub("", s.replace("│", " ")).split())  # noqa: E731
    return {k: clean(v) for k, v in out.items()}


def test_help_parser_reads_options_and_their_text():
    box = ("╭─ options ─╮\n│ --lr FLOAT   peak lr (default: 0.001) │\n"
           "│ --rank INT                │\n│       LoRA rank r (default: 8) │\n╰───╯")
    plain = (" options\n ----\n  -h, --help  show this help\n  --lr FLOAT  peak\n"
             "              lr (default:\n              0.001)\n  --rank INT\n"
             "              LoRA rank r (default: 8)\n group text\n")
    want = {"--lr": "FLOAT peak lr", "--rank": "INT LoRA rank r"}
    assert _help_texts(box) == want and _help_texts(plain) == want


@pytest.mark.parametrize("cli", ["train", "oracle", "pretrain"])
def test_no_two_options_share_a_help_text(cli, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    main = {"train": lambda: train_mod.main(["demo", "--help"]),
            "oracle": lambda: oracle.main(["--help"]),
            "pretrain": lambda: pretrain.main(["--help"])}[cli]
    with pytest.raises(SystemExit) as exit_:
        main()
    assert exit_.value.code == 0
    texts = _help_texts(capsys.readouterr().out)
    assert len(texts) > 10, texts  # the parser found the options
    by_text: dict[str, list[str]] = {}
    for option, text in texts.items():
        words = text.split(maxsplit=1)  # the metavar (FLOAT, INT …) is not help
        body = words[1] if len(words) > 1 and words[0].isupper() else text
        if len(body) > 15:
            by_text.setdefault(body, []).append(option)
    shared = {t[:60]: opts for t, opts in by_text.items() if len(opts) > 1}
    assert not shared, shared


def test_oracle_benchmarks_take_the_presets_ema_and_epochs_unless_told(capsys):
    """The benchmarks on `train.demo_oracle` train the `demo` preset's oracle (its EMA, its
    epochs); `--ema 0` / `--epochs 10` give the last iterate / the epochs of the reports made
    before them, and a decay outside [0, 1) or a non-positive epoch count is refused by the
    parser, before any work."""
    ap = train_mod.oracle_benchmark_parser("doc", ["S3"])
    args = train_mod.parse_oracle_benchmark(ap, [])
    assert args.ema is None and args.epochs is None and args.shift is None
    assert train_mod.oracle_overrides(args) == {}
    preset = train_mod.presets()["demo"][1]
    cfg = oracle.config_for(preset.data, preset.train, **train_mod.oracle_overrides(args))
    assert (cfg.ema, cfg.epochs) == (preset.train.ema, preset.train.epochs) == (0.99, 20)
    assert cfg.shift == preset.train.shift == 0.0
    args = train_mod.parse_oracle_benchmark(ap, ["--ema", "0", "--epochs", "10",
                                                 "--shift", "0.03"])
    cfg = oracle.config_for(preset.data, preset.train, **train_mod.oracle_overrides(args))
    assert (cfg.ema, cfg.epochs, cfg.shift, cfg.lr) == (0.0, 10, 0.03, preset.train.lr)
    for option, bad, says in (("--ema", "1", "--ema must lie in [0, 1), got 1.0"),
                              ("--ema", "-0.1", "--ema must lie in [0, 1), got -0.1"),
                              ("--epochs", "0", "--epochs must be positive, got 0"),
                              ("--shift", "-0.01", "--shift must lie in [0, 0.2] m, got -0.01"),
                              ("--shift", "0.5", "--shift must lie in [0, 0.2] m, got 0.5")):
        with pytest.raises(SystemExit) as exit_:
            train_mod.parse_oracle_benchmark(ap, [option, bad])
        assert exit_.value.code == 2
        assert says in capsys.readouterr().err


def test_report_summary_prints_and_writes_the_summary_with_machine_and_code(tmp_path, capsys):
    """The benchmarks' common ending: one JSON line of the summary plus the machine and code
    version, and `{"summary", "rows"}` in the file when a path is given (none otherwise)."""
    rows = [{"skill": "S3", "seen": 75.0}]
    out = tmp_path / "b.json"
    got = train_mod.report_summary({"mean": {"seen": 75.0}}, rows, str(out))
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed == got
    assert printed["mean"] == {"seen": 75.0}
    assert set(printed) == {"mean", "machine", "code"}
    assert printed["machine"]["cores"] >= 1 and "commit" in printed["code"]
    assert json.loads(out.read_text()) == {"summary": got, "rows": rows}
    train_mod.report_summary({"mean": 1}, rows, None)
    assert list(tmp_path.iterdir()) == [out]
