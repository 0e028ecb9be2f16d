"""The documentation stays true: every relative link and image in README.md
and docs/*.md resolves (anchors included), every command line they show
runs ``--help`` and knows the options it is shown with, and the parameter
reference is what its generator writes today.  Pages are collected from the
tree, so a new page is covered without touching this file."""

from __future__ import annotations

import configparser
import contextlib
import importlib
import io
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

_LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.S | re.M)
#: Fenced blocks that hold shell commands (the others hold output).
_SHELL = re.compile(r"^```(?:sh|bash|shell|console)\n(.*?)^```", re.S | re.M)
_SPAN = re.compile(r"(?<!`)`([^`]+)`(?!`)")


def _prose(text: str) -> str:
    """The page without its fenced code blocks (links there are code)."""
    return _FENCE.sub("", text)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading."""
    h = heading.strip().lower().replace("`", "")
    h = re.sub(r"[^\w\- ]", "", h)
    return h.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    out, seen = set(), {}
    for line in _prose(path.read_text()).splitlines():
        m = re.match(r"^#{1,6} (.*)$", line)
        if not m:
            continue
        s = slug(m.group(1))
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


def links(path: Path):
    for m in _LINK.finditer(_prose(path.read_text())):
        target = m.group(1)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, mailto:, ...
            continue
        yield target


def test_pages_are_found():
    names = {p.name for p in PAGES}
    assert {"README.md", "parameters.md", "paper.md", "faults.md"} <= names


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_every_relative_link_and_image_resolves(page):
    bad = []
    for target in links(page):
        file_part, _, anchor = target.partition("#")
        dest = (page.parent / file_part).resolve() if file_part else page
        if not dest.exists():
            bad.append(f"{target}: {dest} does not exist")
            continue
        if anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            bad.append(f"{target}: no heading '#{anchor}' in {dest.name}")
    assert not bad, f"{page.name}: " + "; ".join(bad)


def test_the_link_checker_sees_links_images_and_anchors():
    """The checker itself: it finds links, images and anchors, and skips
    code blocks and web addresses."""
    text = ("# A title: with `code`, commas\n\n[x](a.md#b) ![i](p.png) "
            "[w](https://example.org)\n\n```sh\n[not](a link)\n```\n")
    assert slug("A title: with `code`, commas") == "a-title-with-code-commas"
    assert slug("Real time: start-up, DDS and latency") == \
        "real-time-start-up-dds-and-latency"
    found = [m.group(1) for m in _LINK.finditer(_prose(text))]
    assert found == ["a.md#b", "p.png", "https://example.org"]


def test_readme_is_a_front_door():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 300, len(lines)
    # The two commands come first, before any prose.
    first_block = _FENCE.search("\n".join(lines)).group(1)
    assert first_block.splitlines()[0].startswith("make demo")
    assert first_block.splitlines()[1].startswith("make test")
    # One click to every page of docs/.
    linked = {Path(t.partition("#")[0]).name
              for t in links(ROOT / "README.md") if t.startswith("docs/")}
    pages = {p.name for p in (ROOT / "docs").glob("*.md")}
    assert pages <= linked, sorted(pages - linked)


# -- the command lines ----------------------------------------------------------

def _console_scripts() -> dict[str, str]:
    """``{script: 'module:function'}`` from setup.py's entry points."""
    text = (ROOT / "setup.py").read_text()
    return dict(re.findall(r'"(\w+) = ([\w.]+:\w+)"', text))


SCRIPTS = _console_scripts()
#: Programs of this package a page may show, other than its scripts.
MODULE_PREFIX = "carry_follower"
#: Programs of others a page may show: not checked here.
FOREIGN = {"cd", "colcon", "git", "export", "ros2", ".", "source",
           "teleop_twist_keyboard"}


def _logical_lines(block: str):
    """Lines of a shell block, continuations joined, comments cut."""
    joined = block.replace("\\\n", " ")
    for line in joined.splitlines():
        line = line.split(" #")[0].strip()
        if line and not line.startswith("#"):
            yield line.rstrip("&").strip()


def command_lines(path: Path):
    """Every command line of this package a page shows: the lines of its
    shell blocks and its inline code that start with one of its programs."""
    text = path.read_text()
    candidates = []
    for m in _SHELL.finditer(text):
        candidates += list(_logical_lines(m.group(1)))
    candidates += [" ".join(m.group(1).split())
                   for m in _SPAN.finditer(_prose(text))
                   if "\n\n" not in m.group(1)]
    for line in candidates:
        try:
            words = shlex.split(line)
        except ValueError:
            continue
        prog = _program(words) if words else None
        if prog is not None and not prog[1].startswith("<"):  # <tool>
            yield line


def _program(words):
    """``(kind, target, option words)`` of a command line, or None when it
    is not one of this package's programs."""
    w = list(words)
    if w and w[0] in ("python", "python3", ".venv/bin/python"):
        if len(w) >= 3 and w[1] == "-m" and w[2].startswith(MODULE_PREFIX):
            return "module", w[2], w[3:]
        if len(w) >= 2 and w[1].endswith(".py") and (ROOT / w[1]).is_file():
            return "script", w[1], w[2:]
        return None
    if w[:3] == ["ros2", "run", "carry_follower"] and len(w) >= 4:
        return "ros2run", w[3], w[4:]
    if w[0] == "make" and len(w) >= 2:
        return "make", w[1], w[2:]
    if w[0] in SCRIPTS:
        if SCRIPTS[w[0]].startswith(MODULE_PREFIX + ".nodes."):
            return "ros2run", w[0], w[1:]  # a node: started, not asked
        return "entry", w[0], w[1:]
    return None


ALL_LINES = sorted({(p.name, line) for p in PAGES
                    for line in command_lines(p)})


def _options(rest):
    opts = []
    for w in rest:
        if w == "--ros-args":
            break
        if w.startswith("--") and len(w) > 2:
            opts.append(w.split("=")[0])
    return opts


def _help_text(kind, target) -> str:
    """What ``--help`` prints, run in-process through the program's own
    ``main`` (the module's, or the console script's entry point); the
    imports are shared across the cases, so this is cheap."""
    if kind == "module":
        module, func = target, "main"
    else:
        module, _, func = SCRIPTS[target].partition(":")
    main = getattr(importlib.import_module(module), func, None)
    assert callable(main), f"{module} has no {func}()"
    out = io.StringIO()
    argv_saved = sys.argv
    sys.argv = [target, "--help"]
    try:
        with contextlib.redirect_stdout(out):
            try:
                code = main(["--help"])
            except SystemExit as exc:
                code = exc.code
    finally:
        sys.argv = argv_saved
    assert code in (0, None), (target, code)
    return out.getvalue()


def test_command_lines_are_found():
    shown = {line.split()[0] for _, line in ALL_LINES}
    assert {"run_scenario", "make", "python"} <= shown, shown
    assert len(ALL_LINES) >= 30


@pytest.mark.parametrize("page, line", ALL_LINES,
                         ids=[f"{p}:{l[:60]}" for p, l in ALL_LINES])
def test_every_command_line_shown_runs_help(page, line):
    kind, target, rest = _program(shlex.split(line))
    if kind == "make":
        res = subprocess.run(["make", "-n", "-C", str(ROOT), target],
                             capture_output=True, text=True)
        assert res.returncode == 0, f"{page}: {line}: {res.stderr}"
        return
    if kind == "ros2run":
        # A node (it would start, not print help): what ros2 run resolves
        # is an executable the package installs.
        assert target in SCRIPTS, f"{page}: {line}: no executable {target}"
        return
    if kind == "script":
        res = subprocess.run([sys.executable, str(ROOT / target), "--help"],
                             capture_output=True, text=True, timeout=120,
                             cwd=ROOT)
        assert res.returncode == 0, f"{page}: {line}: {res.stderr[-2000:]}"
        text = res.stdout
    else:
        text = _help_text(kind, target)
    assert text.strip(), f"{page}: {line}: --help printed nothing"
    missing = [o for o in _options(rest) if o not in text]
    assert not missing, f"{page}: {line}: options not in --help: {missing}"


# -- the parameter reference ----------------------------------------------------

@pytest.mark.ros
def test_parameter_reference_is_current(domain_id):
    from carry_follower.tools import param_reference
    text = param_reference.render()
    current = (ROOT / "docs" / "parameters.md").read_text()
    assert current == text, (
        "docs/parameters.md is stale: run python -m "
        "carry_follower.tools.param_reference")


def test_parameter_reference_lists_every_field_of_every_group():
    from dataclasses import fields
    from carry_follower.tools import param_reference
    text = (ROOT / "docs" / "parameters.md").read_text()
    groups = param_reference.parameter_groups()
    assert {g.GROUP for g in groups} >= {"robot", "controller", "leader",
                                         "sim", "inputs"}
    for g in groups:
        for f in fields(g):
            assert f"| `{g.GROUP}.{f.name}` |" in text, (g.GROUP, f.name)
            assert f.metadata.get("description"), (g.GROUP, f.name)


def test_a_new_group_is_picked_up_without_registration():
    """A group defined anywhere (here: in this test) appears in the
    reference with its description, unit and range."""
    from dataclasses import dataclass, field
    from carry_follower import params
    from carry_follower.tools import param_reference

    @dataclass(frozen=True)
    class ExampleParams(params._Group):
        """An example group."""
        GROUP = "zz_example"
        gain: float = field(default=0.5, metadata=params._p(
            "an example gain", "1/s", 0.0, 2.0, lo_open=True))

    assert ExampleParams in param_reference.parameter_groups()
    text = param_reference.render(groups=[ExampleParams], nodes={})
    assert ("| `zz_example.gain` | 0.5 | 1/s | (0, 2] |  | an example gain |"
            in text)


def test_param_reference_check_fails_on_a_stale_file(tmp_path, monkeypatch):
    from carry_follower.tools import param_reference
    monkeypatch.setattr(param_reference, "render", lambda: "new\n")
    stale = tmp_path / "parameters.md"
    stale.write_text("old\n")
    assert param_reference.main(["--check", "--output", str(stale)]) == 1
    assert param_reference.main(["--output", str(stale)]) == 0
    assert stale.read_text() == "new\n"
    assert param_reference.main(["--check", "--output", str(stale)]) == 0
