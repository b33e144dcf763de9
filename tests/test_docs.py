"""Every command in the docs runs (``README.md`` and the pages of ``mkdocs.yml``).

The fenced ``bash``, ``sh`` and ``console`` blocks hold the commands (one a line, ``&&``
chains them, a trailing ``\\`` continues a line, ``# ...`` after a command is a comment;
in ``console`` blocks only ``$ `` lines are commands).  What runs where, said by comment
lines right above a command (``docs/development.md`` documents it for writers):

* no comment: run for real by the default suite, in document order, in one scratch
  folder per test module (``controllers/``, ``examples/`` and ``scenarios/`` linked in,
  an empty ``docs/``; the checkout on ``PYTHONPATH``), exit status 0 within
  :data:`DEFAULT_TIMEOUT` seconds.  A command that repeats an earlier one (the Quick
  start is on two pages) runs once.
* ``# slow: <how long>``: run the same way under ``pytest -m slow`` (a slow command may
  depend on an earlier slow one, never the other way round).
* ``# long: <why>`` or ``# manual: <why>``: never run (hour-long reproductions, a
  server, the test suite, lint from the checkout's root); parsed and checked only.
* ``# needs: a, b`` beside either: skipped when a module or a program is missing.

Every command, whatever its comment, is checked first (:func:`check`): a ``bullet-cbf``
command parses with the real parser (:func:`bullet_cbf.cli.build_parser`), and the
scenarios, spaces, controller files and scripts it names exist (a shipped name, a path
in the checkout, a file a ``# file: NAME`` python block writes, or an output under
``runs/`` of an earlier command); ``pip install`` names extras that ``pyproject.toml``
has; ``python FILE`` names a file that exists.  ``pip``, ``pytest`` and ``mkdocs`` are
never run from the docs: the suite runs in the environment they installed, and
``mkdocs build --strict`` is :func:`test_the_site_builds_strictly`.

The fenced ``python`` blocks run as scripts in the same folder (a ``# file: NAME`` first
line also writes the block to ``NAME`` there before anything runs; ``# slow:`` or
``# long:`` as first line as above), and the ``toml`` blocks parse.  The default part
costs about two minutes on two cores.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TIMEOUT = 180.0
"""Seconds one default-suite command may take (an unmarked long command fails here)."""
SLOW_TIMEOUT = 3600.0
SHELL_LANGS = {"bash", "sh", "console"}
TAGS = {"slow", "long", "manual", "needs", "file"}
NEVER_RUN = {"pip", "pytest", "mkdocs"}
"""Programs the docs name that the tests check but never run (see the module docstring)."""


def pages() -> list[Path]:
    """README.md, then the pages in the order of mkdocs.yml's nav."""
    nav = re.findall(r"^\s*-\s*[^:\n]+:\s*(\S+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), re.M)
    return [ROOT / "README.md", *(ROOT / "docs" / name for name in nav)]


@dataclass(frozen=True)
class Block:
    page: str
    line: int  # the line of the block's first content line
    lang: str
    text: str


@dataclass(frozen=True)
class Command:
    page: str
    line: int
    text: str
    kind: str  # "default" | "slow" | "never"
    needs: tuple[str, ...]

    @property
    def where(self) -> str:
        return f"{self.page}:{self.line}"


def blocks() -> list[Block]:
    out = []
    for path in pages():
        rel = path.relative_to(ROOT).as_posix()
        lines = path.read_text().splitlines()
        i = 0
        while i < len(lines):
            m = re.match(r"^```(\w*)\s*$", lines[i])
            if not m:
                i += 1
                continue
            end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
            out.append(Block(rel, i + 2, m.group(1), "\n".join(lines[i + 1 : end]) + "\n"))
            i = end + 1
    return out


def _tag(line: str) -> tuple[str, str] | None:
    m = re.match(r"^#\s*([a-z]+):\s*(.*)$", line.strip())
    return (m.group(1), m.group(2)) if m and m.group(1) in TAGS else None


def _kind(tags: dict[str, str]) -> str:
    if "long" in tags or "manual" in tags:
        return "never"
    return "slow" if "slow" in tags else "default"


def _needs(tags: dict[str, str]) -> tuple[str, ...]:
    return tuple(n.strip() for n in tags.get("needs", "").split(",") if n.strip())


def commands() -> list[Command]:
    out = []
    for b in blocks():
        if b.lang not in SHELL_LANGS:
            continue
        tags: dict[str, str] = {}
        lines = b.text.splitlines()
        k = 0
        while k < len(lines):
            start, line = k, lines[k]
            while line.endswith("\\") and k + 1 < len(lines):
                k += 1
                line = line[:-1] + " " + lines[k].strip()
            k += 1
            stripped = line.strip()
            if b.lang == "console":
                if not stripped.startswith("$ "):
                    continue
                stripped = stripped[2:]
            if not stripped:
                continue
            if stripped.startswith("#"):
                tag = _tag(stripped)
                if tag:
                    tags[tag[0]] = tag[1]
                continue
            out.append(Command(b.page, b.line + start, stripped, _kind(tags), _needs(tags)))
            tags = {}
    return out


def segments(text: str) -> list[list[str]]:
    """The argv of each command of a line, split at ``&&``; other shell syntax is refused."""
    lex = shlex.shlex(text, posix=True, punctuation_chars=True)
    lex.whitespace_split = True
    lex.commenters = "#"
    out: list[list[str]] = [[]]
    for token in lex:
        if token == "&&":
            out.append([])
        elif token and set(token) <= set("();<>|&"):
            raise AssertionError(f"{text!r}: only '&&' is supported between commands")
        else:
            out[-1].append(token)
    assert all(out), f"{text!r}: an empty command"
    return out


# -- the checks every command passes -------------------------------------------------------------
def _shipped(folder: Path) -> set[str]:
    return {p.stem for p in folder.glob("*.toml")}


def written_files() -> set[str]:
    """The files ``# file: NAME`` python blocks write into the scratch folder."""
    return {
        tag[1]
        for b in blocks()
        if b.lang == "python" and (tag := _tag(b.text.splitlines()[0])) and tag[0] == "file"
    }


def _exists(path: str) -> bool:
    return path.startswith("runs/") or (ROOT / path).exists() or path in written_files()


def _check_scenario(name: str, folder: Path) -> None:
    if name.endswith(".toml"):
        assert _exists(name), f"no file {name}"
    else:
        assert name in _shipped(folder), f"no file {name}, nor a shipped one in {folder.name}/"


def _check_controller(spec: str) -> None:
    from bullet_cbf.control import BUILTIN

    _, sep, what = spec.partition("=")
    assert sep, f"--controller {spec}: expected VEHICLE=SPEC"
    if what in BUILTIN:
        return
    target, sep, _ = what.rpartition(":")
    assert sep, f"--controller {spec}: not a registered name ({', '.join(BUILTIN)})"
    if target.endswith(".py"):
        assert _exists(target), f"--controller {spec}: no file {target}"
    else:
        assert importlib.util.find_spec(target.split(".")[0]), f"no module {target}"


def _check_cli(argv: list[str]) -> None:
    from bullet_cbf import cli
    from bullet_cbf.paths import SCENARIOS_DIR

    try:
        args = cli.build_parser().parse_args(argv)
    except SystemExit as exc:
        assert exc.code == 0, f"bullet-cbf {shlex.join(argv)}: the parser refuses it"
        return
    if args.command in ("run", "batch"):
        _check_scenario(args.scenario, SCENARIOS_DIR)
    if args.command == "falsify":
        _check_scenario(args.space, SCENARIOS_DIR / "falsify")
    if args.command == "reproduce":
        if args.scenario:
            _check_scenario(args.scenario, SCENARIOS_DIR)
        if args.space:
            _check_scenario(args.space, SCENARIOS_DIR / "falsify")
    for spec in getattr(args, "controller", None) or []:
        _check_controller(spec)


def _check_pip(argv: list[str]) -> None:
    assert argv[:1] == ["install"], f"pip {shlex.join(argv)}: only 'pip install' is documented"
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    for arg in argv[1:]:
        m = re.fullmatch(r"\.(?:\[([\w,-]+)\])?", arg)
        if arg.startswith("-"):
            assert arg in ("-e", "--editable"), f"pip install {arg}: an unexpected option"
            continue
        assert m, f"pip install {arg}: the docs install the checkout ('.' or '.[extra]')"
        for extra in filter(None, (m.group(1) or "").split(",")):
            assert extra in extras, f"pip install {arg}: pyproject.toml has no extra '{extra}'"


def _check_python(argv: list[str]) -> None:
    if argv[:1] == ["-c"]:
        return
    if argv[:1] == ["-m"]:
        assert importlib.util.find_spec(argv[1].split(".")[0]), f"no module {argv[1]}"
        return
    assert argv and _exists(argv[0]), f"python {shlex.join(argv)}: no file {argv[:1]}"


def check(argv: list[str]) -> None:
    prog, rest = argv[0], argv[1:]
    if prog == "xvfb-run":
        inner = next(i for i, a in enumerate(rest) if not a.startswith("-"))
        check(rest[inner:])
    elif prog == "bullet-cbf":
        _check_cli(rest)
    elif prog == "pip":
        _check_pip(rest)
    elif prog in ("python", "python3"):
        _check_python(rest)


@pytest.mark.parametrize("page", [p.relative_to(ROOT).as_posix() for p in pages()])
def test_every_command_of_the_page_parses_and_names_what_exists(page: str) -> None:
    failures = []
    for cmd in (c for c in commands() if c.page == page):
        try:
            for argv in segments(cmd.text):
                check(argv)
        except AssertionError as exc:
            failures.append(f"{cmd.where}: {cmd.text}\n    {exc}")
    assert not failures, "\n".join(failures)


def test_every_toml_block_parses() -> None:
    for b in (b for b in blocks() if b.lang == "toml"):
        try:
            tomllib.loads(b.text)
        except tomllib.TOMLDecodeError as exc:
            pytest.fail(f"{b.page}:{b.line}: {exc}")


# -- running them ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Runnable:
    where: str
    kind: str
    needs: tuple[str, ...]
    argvs: tuple[tuple[str, ...], ...] = ()
    script: str | None = None


def runnables() -> list[Runnable]:
    """The commands and python blocks that run, in document order, each once."""
    out, seen = [], set()
    items: list[tuple[str, int, object]] = [(c.page, c.line, c) for c in commands()]
    items += [(b.page, b.line, b) for b in blocks() if b.lang == "python"]
    order = {p.relative_to(ROOT).as_posix(): k for k, p in enumerate(pages())}
    for _, _, item in sorted(items, key=lambda x: (order[x[0]], x[1])):
        if isinstance(item, Command):
            argvs = tuple(tuple(a) for a in segments(item.text) if a[0] not in NEVER_RUN)
            if item.kind == "never" or not argvs or argvs in seen:
                continue
            seen.add(argvs)
            out.append(Runnable(item.where, item.kind, item.needs, argvs=argvs))
        else:
            assert isinstance(item, Block)
            first = item.text.splitlines()[0]
            tags = dict(filter(None, [_tag(first)]))
            if _kind(tags) != "never":
                where = f"{item.page}:{item.line}"
                out.append(Runnable(where, _kind(tags), _needs(tags), script=item.text))
    return out


def _params() -> list:
    return [
        pytest.param(r, id=r.where, marks=[pytest.mark.slow] if r.kind == "slow" else [])
        for r in runnables()
    ]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The scratch folder the docs' commands run in (see the module docstring)."""
    ws = tmp_path_factory.mktemp("docs-commands")
    for name in ("controllers", "examples", "scenarios"):
        (ws / name).symlink_to(ROOT / name, target_is_directory=True)
    (ws / "docs").mkdir()
    for b in blocks():
        tag = _tag(b.text.splitlines()[0]) if b.lang == "python" else None
        if tag and tag[0] == "file":
            (ws / tag[1]).write_text(b.text)
    return ws


def _env() -> dict[str, str]:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return env


def _argv(argv: tuple[str, ...]) -> list[str]:
    """The argv to execute: the docs' ``bullet-cbf`` and ``python`` are this interpreter's."""
    prog, rest = argv[0], list(argv[1:])
    if prog == "bullet-cbf":
        return [sys.executable, "-m", "bullet_cbf.cli", *rest]
    if prog in ("python", "python3"):
        return [sys.executable, *rest]
    if prog == "xvfb-run":
        inner = next(i for i, a in enumerate(rest) if not a.startswith("-"))
        return [prog, *rest[:inner], *_argv(tuple(rest[inner:]))]
    return [prog, *rest]


def _missing(needs: tuple[str, ...]) -> list[str]:
    return [n for n in needs if shutil.which(n) is None and importlib.util.find_spec(n) is None]


@pytest.mark.parametrize("item", _params())
def test_the_command_runs(item: Runnable, workspace: Path) -> None:
    if missing := _missing(item.needs):
        pytest.skip(f"needs {', '.join(missing)}")
    timeout = SLOW_TIMEOUT if item.kind == "slow" else DEFAULT_TIMEOUT
    if item.script is not None:
        script = workspace / f"block_{item.where.replace('/', '_').replace(':', '_')}.py"
        script.write_text(item.script)
        todo = [[sys.executable, script.name]]
    else:
        todo = [_argv(a) for a in item.argvs]
    for argv in todo:
        try:
            res = subprocess.run(
                argv, cwd=workspace, env=_env(), capture_output=True, text=True, timeout=timeout
            )
        except subprocess.TimeoutExpired:
            pytest.fail(f"{item.where}: {shlex.join(argv)} took over {timeout:.0f} s; mark it")
        assert res.returncode == 0, (
            f"{item.where}: {shlex.join(argv)} exited {res.returncode} (a command may need an "
            f"earlier one's output: run the whole file)\n{res.stderr[-3000:]}"
        )


# -- the site and the front page ----------------------------------------------------------------
def test_the_site_builds_strictly(tmp_path: Path) -> None:
    """``mkdocs build --strict``: every page in the nav, every link and anchor resolves."""
    assert importlib.util.find_spec("mkdocs"), "mkdocs is missing: pip install -e '.[test]'"
    res = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    built = {p.parent.name for p in (tmp_path / "site").glob("*/index.html")}
    assert built >= {p.stem for p in pages()[1:] if p.stem != "index"}


def test_every_page_is_in_the_nav_and_the_readme_links_resolve() -> None:
    in_nav = {p.name for p in pages()[1:]}
    assert {p.name for p in (ROOT / "docs").glob("*.md")} == in_nav
    readme = (ROOT / "README.md").read_text()
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", readme):
        if not re.match(r"[a-z]+://", target):
            assert (ROOT / target).exists(), f"README.md links to {target}, which is missing"
    assert len(readme.splitlines()) < 250, "the README is a front page: under 250 lines"
