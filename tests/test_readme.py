"""The README's commands run as written: every fenced shell command names modules,
subcommands, flags, make targets and extras that exist (checked with the entry points'
own parsers, nothing run), and every repository path it names exists; its Python example
runs on a 2-CPU machine."""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
README = (ROOT / "README.md").read_text()
# the folders of the repository a command may name (outputs such as results/ are not)
REPO_DIRS = ("experiments/", "tune_configs/", "docs/", "cluster/", "plcql_ray/", "tests/")


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, re.S)


def _split(line: str) -> list[str]:
    """The shell's words of ``line``: an unquoted ``|``, ``;`` or ``&`` is a word of its
    own (the shell would end the command there), a quoted one stays in its word."""
    lex = shlex.shlex(line, posix=True, punctuation_chars="|;&")
    lex.whitespace_split = True
    lex.commenters = "#"
    return list(lex)


def _commands() -> list[tuple[str, list[str]]]:
    """(line, words) of every command in the README's bash blocks, continuations joined,
    comments and leading VAR=value assignments dropped."""
    out = []
    for block in _blocks("bash"):
        for line in block.replace("\\\n", " ").splitlines():
            words = _split(line)
            while words and re.match(r"^[A-Z_][A-Z0-9_]*=", words[0]):
                words = words[1:]
            if words:
                out.append((line.strip(), words))
    return out


def _console_scripts() -> dict[str, str]:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return {
        name: target.split(":")[0] for name, target in meta["project"].get("scripts", {}).items()
    }


def _parser_of(module: str):
    mod = importlib.import_module(module)
    if not hasattr(mod, "build_parser"):  # a package's entry point is its __main__
        mod = importlib.import_module(f"{module}.__main__")
    return mod.build_parser()


def _parse(module: str, args: list[str]) -> str | None:
    """None when the entry point's parser takes ``args``, else what it said."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            _parser_of(module).parse_args(args)
    except SystemExit as e:
        if e.code:
            return err.getvalue().strip().splitlines()[-1] if err.getvalue() else str(e)
    return None


def _make_targets() -> set[str]:
    text = (ROOT / "Makefile").read_text()
    return set(re.findall(r"^([A-Za-z][\w.-]*)\s*:(?!=)", text, re.M))


def _extras() -> set[str]:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return set(meta["project"].get("optional-dependencies", {}))


def check_command(words: list[str]) -> list[str]:
    """What is wrong with one README command (empty when nothing is)."""
    problems = []
    for op in ("|", "||", ";", "&", "&&"):
        if op in words:  # the README's commands are single commands
            after = words[words.index(op) + 1 :]
            problems.append(
                f"an unquoted {op!r}: the shell ends the command there"
                + (f" (and runs {after[0]!r})" if after else "")
            )
    words = words[
        : min(
            (words.index(op) for op in ("|", "||", ";", "&", "&&") if op in words),
            default=len(words),
        )
    ]
    if words[:2] == ["ray", "job"] and "--" in words:  # the job's own command
        words = words[words.index("--") + 1 :]
    scripts = _console_scripts()
    module, args = None, []
    if words[0] in ("python", "python3") and words[1:2] == ["-m"]:
        module, args = words[2], words[3:]
    elif words[0] in scripts:
        module, args = scripts[words[0]], words[1:]
    elif words[0] == "make":
        targets = [w for w in words[1:] if "=" not in w]
        problems += [
            f"make target {t!r} not in the Makefile" for t in targets if t not in _make_targets()
        ]
    elif words[0] == "pip":
        for w in words:
            if m := re.fullmatch(r"\.\[([\w,-]+)\]", w):
                problems += [
                    f"extra {x!r} not in pyproject.toml"
                    for x in m.group(1).split(",")
                    if x not in _extras()
                ]
    if module is not None:
        if not module.startswith("plcql_ray"):
            return [f"{module}: not one of the package's entry points"]
        try:
            why = _parse(module, args)
        except ImportError as e:
            return [f"{module}: {e}"]
        if why:
            problems.append(f"{module}: {why}")
    for w in words:
        for part in w.split("="):
            if part.startswith(REPO_DIRS) and not (ROOT / part).exists():
                problems.append(f"{part}: no such path in the repository")
    return problems


def test_every_readme_command_names_what_exists():
    cmds = _commands()
    assert len(cmds) >= 30  # the blocks were found
    bad = [f"{line}\n    {p}" for line, words in cmds for p in check_command(words)]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(
    "words,expected",
    [
        (["python", "-m", "plcql_ray.train", "--no-such-flag"], "unrecognized arguments"),
        (["python", "-m", "plcql_ray.experiments", "rerun", "x.yaml"], "invalid choice"),
        (
            ["python", "-m", "plcql_ray.experiments", "run", "experiments/nope.yaml"],
            "experiments/nope.yaml: no such path",
        ),
        (["make", "trian"], "make target 'trian' not in the Makefile"),
        (["pip", "install", "-e", ".[smaxx]"], "extra 'smaxx' not in pyproject.toml"),
        (["python", "-m", "plcql_ray.nothing"], "No module named"),
    ],
)
def test_the_check_finds_what_does_not_exist(words, expected):
    assert any(expected in p for p in check_command(words)), check_command(words)


def test_an_unquoted_alternative_is_caught():
    """``--only variant=plcql|cfcql`` unquoted pipes into a command named ``cfcql``."""
    words = _split(
        "python -m plcql_ray.experiments run experiments/smoke.yaml --only variant=plcql|cfcql"
    )
    assert "an unquoted '|': the shell ends the command there (and runs 'cfcql')" in check_command(
        words
    )
    quoted = _split(
        "python -m plcql_ray.experiments run experiments/smoke.yaml --only 'variant=plcql|cfcql'"
    )
    assert check_command(quoted) == []


@pytest.mark.ray
def test_the_python_example_runs_on_two_cpus(spread_dataset, tmp_path):
    """The README's Python example as written (the dataset line pointed at a small
    dataset): two learners on a 2-CPU machine, no Ray running; it used to wait for good
    for a CPU the learners held."""
    (code,) = [b for b in _blocks("python") if "build_algo()" in b]
    lines = code.splitlines()
    at = [i for i, ln in enumerate(lines) if ln.startswith("path = ")]
    assert len(at) == 1
    lines[at[0]] = f"path = {str(spread_dataset)!r}"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    p = subprocess.run(
        [sys.executable, "-c", "\n".join(lines)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=800,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    assert "return_mean" in p.stdout, p.stdout[-2000:]


@pytest.mark.ray
def test_the_python_path_on_a_running_ray_refuses_what_does_not_fit(ray_2cpu, synthetic_dataset):
    """Two learners on a running 2-CPU Ray leave no CPU for Ray Data's tasks: a clear
    error naming what is short, before any learner starts (not a wait for good)."""
    from plcql_ray.algorithm import PLCQLConfig
    from plcql_ray.core.config import ConfigError

    config = PLCQLConfig().dataset(str(synthetic_dataset[0])).learners(num_learners=2)
    with pytest.raises(
        ConfigError,
        match=r"resources: 2 learners x 1 CPU \+ 1 for the data "
        r"tasks = 3 CPUs asked, the cluster has 2",
    ):
        config.build_algo()
