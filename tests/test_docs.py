"""The docs keep to the code: README.md and docs/*.md name only flags that exist, links and
pictures that resolve, presets that exist, and the set-up commands that CI and the demo
test run.

Each app's flags are what running it as `python -m <app>` defines: its module runs as
__main__ in this process with absl's DEFINE functions recording the names instead of
defining them (and app.run, argparse's parse_args and absl's validators doing nothing), so
no app starts and the apps' flags do not clash in absl's global registry.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import functools
import importlib
import importlib.util
import pathlib
import re
import runpy
import sys
import warnings
from unittest import mock

import pytest
from absl import app as absl_app
from absl import flags as absl_flags

from tests.conftest import REPO_ROOT

DOCS = [REPO_ROOT / "README.md", *sorted((REPO_ROOT / "docs").glob("*.md"))]

# absl's own flags, which every app has.
ABSL_FLAGS = {"flagfile", "undefok", "help", "helpshort", "helpfull", "helpxml"}

# Flags of other programs that the docs name, each with whose it is.
FOREIGN_FLAGS = {
    "logdir": "TensorBoard's (tensorboard --logdir)",
    "no-deps": "pip's (pip install --no-deps)",
    "xla_force_host_platform_device_count": "XLA's, in XLA_FLAGS",
    "testskip": "the NeRF paper code's DeepVoxels option",
    # docs/sweeps.md, "On a cluster": starting Ray by hand and on SLURM.
    **{flag: "Ray's (ray start, ray get-auth-token)" for flag in (
        "address", "block", "generate", "head", "node-ip-address", "num-cpus", "num-gpus",
        "port", "resources", "node-name")},
    **{flag: "SLURM's (srun)" for flag in ("nodes", "ntasks", "exclude")},
}  # fmt: skip

# Pages a doc may link to before they are written: the path and who writes it.
# The sweep writes a `run.flags` into each run folder: a file name, not a preset.
NOT_PRESETS = {"run"}

# Where the demo command is run by a test (README, "Set-up"), and the test's name.
DEMO_TEST = (
    REPO_ROOT / "tests" / "test_evaluation.py",
    "test_the_demo_command_trains_and_evaluates_at_the_end",
)

FLAG = re.compile(r"(?<![\w-])--([A-Za-z][\w-]*)")
INVOCATION = re.compile(r"(?:^|\s)(?:\S*/)?python3?\s+(?:-m\s+([\w.]+)|(\S+\.py))")


class _Stop(Exception):
    """Raised by argparse's parse_args while an app's flags are recorded."""


def _app_modules() -> list[str]:
    """Every module of jaxnerf/ and experiments/ that runs as an app."""
    modules = []
    for folder in ("jaxnerf", "experiments"):
        for path in sorted((REPO_ROOT / folder).glob("*.py")):
            if 'if __name__ == "__main__":' in path.read_text():
                modules.append(f"{folder}.{path.stem}")
        for path in sorted((REPO_ROOT / folder).glob("*/__main__.py")):
            modules.append(f"{folder}.{path.parent.name}")
        # An app package's other commands (python -m jaxnerf.sweep.paper_table).
        for path in sorted((REPO_ROOT / folder).glob("*/*.py")):
            if path.name != "__main__.py" and 'if __name__ == "__main__":' in path.read_text():
                modules.append(f"{folder}.{path.parent.name}.{path.stem}")
    return modules


def _import_what_it_imports(module: str) -> None:
    """Imports, as usual, the modules an app's file imports at its top, so that running
    it under the recording patches imports nothing new (a library importing under them
    would leave its own flags undefined for the rest of the session)."""
    spec = importlib.util.find_spec(module)
    if spec.submodule_search_locations:  # A package: python -m runs its __main__.
        spec = importlib.util.find_spec(f"{module}.__main__")
    tree = ast.parse(pathlib.Path(spec.origin).read_text())
    for node in tree.body:
        if isinstance(node, ast.Import):
            for alias in node.names:
                importlib.import_module(alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = importlib.util.resolve_name("." * node.level + (node.module or ""), module)
            importlib.import_module(base)
            for alias in node.names:
                with contextlib.suppress(ImportError):  # A name, not a module.
                    importlib.import_module(f"{base}.{alias.name}")


def _flags_of(module: str) -> dict[str, str]:
    """The flags `python -m module` defines: name -> 'bool' or 'value'."""
    _import_what_it_imports(module)
    defined: dict[str, str] = {}

    def define(kind: str):
        def record(name, *args, **kwargs):
            caller = sys._getframe(1)
            if caller.f_code.co_name == "<module>" and caller.f_globals["__name__"] != "__main__":
                # A library imported under the patches: its flags would stay undefined.
                raise AssertionError(
                    f"{caller.f_globals['__name__']} defined --{name} while "
                    f"{module}'s flags were recorded; import it first"
                )
            if isinstance(name, str):
                defined[name] = kind
            return mock.MagicMock()

        return record

    def add_argument(parser, *names, **kwargs):
        for name in names:
            if name.startswith("--"):
                defined[name[2:]] = "value"

    def parse_args(parser, *args, **kwargs):
        raise _Stop

    def no_op(*args, **kwargs):
        return lambda function: function  # Also a decorator's stand-in (flags.validator).

    with contextlib.ExitStack() as patches, warnings.catch_warnings():
        # runpy warns that the module is already imported: it runs a fresh copy.
        warnings.simplefilter("ignore", RuntimeWarning)
        for name in dir(absl_flags):
            if name.startswith("DEFINE"):
                kind = "bool" if name in ("DEFINE_bool", "DEFINE_boolean") else "value"
                patches.enter_context(mock.patch.object(absl_flags, name, define(kind)))
            elif name.startswith(("mark_", "register_")) or name.endswith("validator"):
                patches.enter_context(mock.patch.object(absl_flags, name, no_op))
        patches.enter_context(mock.patch.object(absl_app, "run", no_op))
        patches.enter_context(
            mock.patch.object(argparse.ArgumentParser, "add_argument", add_argument)
        )
        patches.enter_context(mock.patch.object(argparse.ArgumentParser, "parse_args", parse_args))
        patches.enter_context(mock.patch.object(sys, "argv", [module]))
        try:
            runpy.run_module(module, run_name="__main__", alter_sys=False)
        except (_Stop, SystemExit):
            pass
    return defined


@functools.lru_cache(maxsize=1)
def app_flags() -> dict[str, set[str]]:
    """For each app module, the flag names its command line accepts (--noNAME too)."""
    result = {}
    for module in _app_modules():
        names = set(ABSL_FLAGS)
        for name, kind in _flags_of(module).items():
            names.add(name)
            if kind == "bool":
                names.add(f"no{name}")
        result[module] = names
    return result


def _fenced_blocks(text: str) -> tuple[list[str], str]:
    """The fenced code blocks of a page (their lines joined where they end in a
    backslash), and the page's text without them."""
    blocks, prose, current = [], [], None
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            if current is None:
                current = []
            else:
                blocks.append("\n".join(current).replace("\\\n", " "))
                current = None
            continue
        (prose if current is None else current).append(line)
    return blocks, "\n".join(prose)


def _inline_code(prose: str) -> list[str]:
    return [span.replace("\n", " ") for span in re.findall(r"`([^`]+)`", prose)]


def _commands(page_text: str) -> list[str]:
    """Shell commands and code spans of a page, one string each, comments removed."""
    blocks, prose = _fenced_blocks(page_text)
    commands = []
    for block in blocks:
        for line in block.splitlines():
            commands.append(re.sub(r"(^|\s)#.*", "", line))
    commands.extend(_inline_code(prose))
    return commands


def _flag_uses(page_text: str) -> list[tuple[str | None, str]]:
    """(app module or None, flag name) for each --flag a page names: the app when the
    flag follows `python -m app` (or `python experiments/x.py`) in one command."""
    uses = []
    blocks, prose = _fenced_blocks(page_text)
    code_free = re.sub(r"`[^`]+`", " ", prose)
    uses += [(None, name) for name in FLAG.findall(code_free)]
    for command in _commands(page_text):
        for segment in re.split(r"&&|\|\||[;|&]", command):
            # A command may hold another (experiments.ray_cluster --command="python -m
            # ..."): the flags after each invocation are that app's.
            found = list(INVOCATION.finditer(segment))
            if not found:
                uses += [(None, name) for name in FLAG.findall(segment)]
            ends = [m.start() for m in found[1:]] + [None]
            for this, end in zip(found, ends[: len(found)], strict=True):
                module = this.group(1) or this.group(2)[: -len(".py")].replace("/", ".")
                if not module.startswith(("jaxnerf.", "experiments.")):
                    module = "foreign"  # pytest, venv, pip, compileall: not ours.
                part = segment[this.end() : end]
                uses += [(module, name) for name in FLAG.findall(part)]
    return uses


def _relative(page) -> str:
    return str(page.relative_to(REPO_ROOT))


@pytest.mark.parametrize("page", DOCS, ids=_relative)
def test_every_flag_a_page_names_exists(page):
    apps = app_flags()
    every_flag = set().union(*apps.values())
    wrong = []
    for module, name in _flag_uses(page.read_text()):
        if module == "foreign":
            continue
        if module is not None:
            if module not in apps:
                wrong.append(f"python -m {module}: no such app (apps: {sorted(apps)})")
            elif name not in apps[module]:
                wrong.append(f"--{name} given to {module}, which has no such flag")
        elif name.endswith("_") and any(f.startswith(name) for f in every_flag):
            continue  # A family, as in `--grid_*`.
        elif name not in every_flag and name not in FOREIGN_FLAGS:
            wrong.append(f"--{name}: no app defines it")
    assert not wrong, f"{_relative(page)}:\n" + "\n".join(sorted(set(wrong)))


def _slug(heading: str) -> str:
    """The anchor a Markdown forge gives a heading."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # Links: their text.
    text = text.replace("`", "").strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(page) -> set[str]:
    _, prose = _fenced_blocks(page.read_text())
    anchors, seen = set(), {}
    for line in prose.splitlines():
        match = re.match(r"#{1,6}\s+(.*)", line)
        if match:
            slug = _slug(match.group(1))
            anchors.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
            seen[slug] = seen.get(slug, 0) + 1
    return anchors


@pytest.mark.parametrize("page", DOCS, ids=_relative)
def test_every_relative_link_and_picture_resolves(page):
    _, prose = _fenced_blocks(page.read_text())
    prose = re.sub(r"`[^`]+`", "code", prose)
    wrong = []
    for target in re.findall(r"\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", prose):
        if re.match(r"[a-z]+:", target):
            continue  # http:, https:, mailto:
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        if not resolved.exists():
            relative = (
                resolved.relative_to(REPO_ROOT) if resolved.is_relative_to(REPO_ROOT) else resolved
            )
            wrong.append(f"{target}: no file {relative}")
            continue
        if anchor and resolved.suffix == ".md" and anchor not in _anchors(resolved):
            wrong.append(f"{target}: no heading #{anchor} in {resolved.name}")
    assert not wrong, f"{_relative(page)}:\n" + "\n".join(wrong)


def _presets() -> set[str]:
    flagfiles = [
        *(REPO_ROOT / "experiments").glob("*.flags"),
        *(REPO_ROOT / "experiments" / "sweeps").glob("*.flags"),
    ]
    return {str(p.relative_to(REPO_ROOT)) for p in flagfiles}


@pytest.mark.parametrize("page", DOCS, ids=_relative)
def test_every_preset_a_page_names_exists(page):
    text = page.read_text()
    presets = _presets()
    names = {pathlib_name.rsplit("/", 1)[-1][: -len(".flags")] for pathlib_name in presets}
    wrong = [
        path
        for path in re.findall(r"experiments/[\w/]+\.flags", text)
        if path not in presets and not path.rsplit("/", 1)[-1][:-6].isupper()  # NAME.flags
    ]
    wrong += [
        f"{name}.flags"
        for name in re.findall(r"(?<![\w$/<>.-])([a-z]\w*)\.flags\b", text)
        if name not in names and name not in NOT_PRESETS
    ]
    assert not wrong, f"{_relative(page)} names presets that do not exist: {sorted(set(wrong))}"


def test_the_readme_lists_every_preset():
    readme = (REPO_ROOT / "README.md").read_text()
    missing = sorted(p for p in _presets() if f"`{p}`" not in readme)
    assert not missing, f"README.md's presets table lacks {missing}"


def _setup_commands() -> list[list[str]]:
    """The README's set-up commands (the code blocks of its "Set-up" section), each
    split at `&&` into its steps."""
    readme = (REPO_ROOT / "README.md").read_text()
    section = re.search(r"^## Set-up.*?(?=^## )", readme, re.S | re.M)
    assert section, "README.md has no '## Set-up' section"
    blocks, _ = _fenced_blocks(section.group(0))
    assert len(blocks) == 2, f"README.md's set-up has {len(blocks)} commands, not 2"
    return [[step.strip() for step in block.strip().split("&&")] for block in blocks]


def _without_quiet(command: str) -> str:
    return re.sub(r"\s-q(?=\s|$)", "", command).strip()


def test_the_readme_test_command_is_the_one_ci_runs():
    _, tests = _setup_commands()
    ci = (REPO_ROOT / ".ci" / "run").read_text().splitlines()
    ci_commands = [
        _without_quiet(line) for line in ci if line.strip() and not line.lstrip().startswith("#")
    ]
    positions = []
    for step in tests:
        assert _without_quiet(step) in ci_commands, f"{step!r} is not a command of .ci/run"
        positions.append(ci_commands.index(_without_quiet(step)))
    assert positions == sorted(positions), ".ci/run runs the README's steps in another order"


def test_the_readme_demo_command_is_the_one_the_demo_test_runs():
    demo, tests = _setup_commands()
    assert demo[0] == tests[0] == "python3 -m venv .venv"
    assert demo[1] == ".venv/bin/pip install -e ."
    assert demo[2] == ".venv/bin/python -m jaxnerf.train"  # No flags: the built-in demo.
    path, name = DEMO_TEST
    tree = ast.parse(path.read_text())
    found = [f for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) and f.name == name]
    assert found, f"{path.name} has no {name}"
    words = []
    for node in ast.walk(found[0]):
        if isinstance(node, ast.List):
            words += [
                e.value
                for e in node.elts
                if isinstance(e, ast.Constant) and isinstance(e.value, str)
            ]
            words += [
                e.values[0].value
                for e in node.elts
                if isinstance(e, ast.JoinedStr)
                and e.values
                and isinstance(e.values[0], ast.Constant)
            ]
    command = " ".join(words)
    assert "-m jaxnerf.train" in command, f"{name} does not run python -m jaxnerf.train"
    assert "--data_dir" not in command, f"{name} gives --data_dir: not the README's demo"


def test_every_picture_and_record_in_docs_is_named_by_a_page():
    # A picture no page shows is an old version's: it goes, or a page says what it is.
    pages = "\n".join(page.read_text() for page in DOCS)
    files = [p for p in sorted((REPO_ROOT / "docs").iterdir()) if p.is_file()]
    unnamed = [p.name for p in files if p.suffix != ".md" and p.name not in pages]
    assert not unnamed, f"docs/ holds files no page names: {unnamed}"


def _strings(value):
    if isinstance(value, str):
        yield value
    elif isinstance(value, dict):
        for item in value.values():
            yield from _strings(item)
    elif isinstance(value, list):
        for item in value:
            yield from _strings(item)


@pytest.mark.parametrize("record", sorted((REPO_ROOT / "docs").rglob("*.json")), ids=_relative)
def test_records_in_docs_hold_no_machines_absolute_paths(record):
    """A record names files relative to the repository (or by a run's name): another
    machine's /work/... means nothing to a reader, and gives away where it was made."""
    import json

    absolute = [s for s in _strings(json.loads(record.read_text())) if s.startswith("/")]
    assert not absolute, f"{_relative(record)}: {absolute[:3]}"
