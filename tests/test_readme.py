"""The documented commands parse: every `.venv/bin/python …` line of the README's code blocks,
and every `python …` usage line of the entry points' module docstrings (those without
`[optional]` or `…` placeholders), names a script or module that exists and options that its
command line accepts.

The commands are not run (most are minutes to hours of work). A driver process imports each
script or module as `__main__` with the README's arguments, with the argument parsers patched
to stop right after a successful parse (`argparse.ArgumentParser.parse_args`, `tyro.cli`,
`tyro.extras.overridable_config_cli`); an unknown option ends in the parser's own exit code 2.
A command that got past its parser without one of them being called would start real work:
the driver's alarm ends it, and the test fails with its name.
"""

from __future__ import annotations

import ast
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARSED = 0  # exit code of a command whose arguments parsed
LIMIT_S = 120  # per command: importing it and parsing takes seconds


def readme_commands(text: str) -> list[list[str]]:
    """argv (after the interpreter) of every `.venv/bin/python` line in the README's fenced
    code blocks, with `\\` continuations joined and `#` comments dropped."""
    blocks = re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S)
    out = []
    for block in blocks:
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words and words[0].endswith("bin/python"):
                out.append(words[1:])
    return out


def docstring_commands(path: Path) -> list[list[str]]:
    """argv of the `python …` usage lines of a module's docstring (continuations joined), except
    those with placeholders (`[…]`, `…`, `/path/`)."""
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    out = []
    for line in doc.replace("\\\n", " ").splitlines():
        line = line.strip()
        if not line.startswith("python ") or any(p in line for p in ("[", "…", "/path/")):
            continue
        out.append(shlex.split(line, comments=True)[1:])
    return out


def documented_commands() -> list[list[str]]:
    cmds = readme_commands((ROOT / "README.md").read_text())
    for path in sorted([ROOT / "train.py", ROOT / "evaluate.py", *ROOT.glob("benchmarks/*.py"),
                        *ROOT.glob("sc_jax/*.py"), *ROOT.glob("tasks/*.py")]):
        cmds += [c for c in docstring_commands(path) if c not in cmds]
    return cmds


def test_readme_commands_are_found():
    cmds = readme_commands("x\n```bash\nmake demo\n.venv/bin/python a.py --x 1 \\\n"
                           "    --y \"two words\"   # note\n.venv/bin/python -m m.n\n```\n")
    assert cmds == [["a.py", "--x", "1", "--y", "two words"], ["-m", "m.n"]]
    assert len(readme_commands((ROOT / "README.md").read_text())) >= 20


def test_docstring_commands_are_found(tmp_path):
    f = tmp_path / "m.py"
    f.write_text('"""Tool.\n\n    python m.py --a 1 \\\n        --b 2   # two\n'
                 '    python m.py [--c 3]\n    python -m x.y …\n"""\n')
    assert docstring_commands(f) == [["m.py", "--a", "1", "--b", "2"]]


def test_every_documented_command_parses():
    # The last command is a deliberate error: the driver must report its parser's exit code 2.
    cmds = documented_commands() + [["evaluate.py", "runs/demo", "--no-such-option"]]
    proc = subprocess.run([sys.executable, __file__, json.dumps(cmds)], cwd=ROOT,
                          capture_output=True, text=True, timeout=LIMIT_S * len(cmds))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    assert results[-1]["code"] == 2, results[-1]
    bad = {" ".join(c): r for c, r in zip(cmds[:-1], results, strict=False)
           if r["code"] != PARSED}
    assert not bad, json.dumps(bad, indent=1)


# ----- the driver (run as a script by the test above) ------------------------------------------
class _Parsed(BaseException):
    """Raised by the patched parsers: the arguments parsed (BaseException: no `except
    Exception` in a command catches it)."""


def _drive(cmds: list[list[str]]) -> list[dict]:
    import argparse
    import contextlib
    import io
    import runpy
    import signal

    import tyro
    import tyro.extras

    inside_tyro = []

    def stop_after(fn, is_tyro=False):
        def wrapped(*a, **k):
            if is_tyro:
                inside_tyro.append(1)
            try:
                result = fn(*a, **k)
            finally:
                if is_tyro:
                    inside_tyro.pop()
            if not inside_tyro:
                raise _Parsed(result)
            return result
        return wrapped

    argparse.ArgumentParser.parse_args = stop_after(argparse.ArgumentParser.parse_args)
    tyro.cli = stop_after(tyro.cli, True)
    tyro.extras.overridable_config_cli = stop_after(tyro.extras.overridable_config_cli, True)

    def alarm(signum, frame):
        raise TimeoutError(f"no argument parser was called within {LIMIT_S} s")

    signal.signal(signal.SIGALRM, alarm)
    results = []
    for argv in cmds:
        err = io.StringIO()
        code, note = None, ""
        signal.alarm(LIMIT_S)
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                if argv[0] == "-m":
                    sys.argv = [argv[1], *argv[2:]]
                    runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
                else:
                    path = ROOT / argv[0]
                    sys.argv = [str(path), *argv[1:]]
                    sys.path.insert(0, str(path.parent))
                    runpy.run_path(str(path), run_name="__main__")
            note = "returned without parsing its arguments"
        except _Parsed:
            code = PARSED
        except SystemExit as e:  # a parser's error (2), or --help (0)
            code, note = (e.code if isinstance(e.code, int) else 1), err.getvalue()[-600:]
        except BaseException as e:  # noqa: BLE001 — reported with the command's name
            code, note = 1, f"{type(e).__name__}: {e}"[-600:]
        finally:
            signal.alarm(0)
        results.append({"code": 1 if code is None else code, "note": note})
    return results


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    print(json.dumps(_drive(json.loads(sys.argv[1]))))
