"""The README works as written (issue 13 §3): every `flask --app wsgi …` it shows is a command
of ours, spelled so that it runs from a fresh clone (the venv's flask, not one on PATH), and
every `make …` it shows is a Makefile target."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
MAKEFILE = (ROOT / "Makefile").read_text()

# `flask --app wsgi scada simulate [options]` → ("scada", "simulate"): the words up to the first
# option, placeholder (DIR, ID) or the end of the code span.
COMMANDS = sorted(
    {
        tuple(re.findall(r"[a-z][a-z-]*", m.group(1).split(" -")[0].split(" [")[0]))
        for m in re.finditer(r"flask --app wsgi ((?:[a-z][a-z-]* ?)+)", README)
    }
)


def test_the_readme_names_commands():
    assert ("scada", "simulate") in COMMANDS and ("worker",) in COMMANDS
    assert len(COMMANDS) >= 8


@pytest.mark.parametrize("words", COMMANDS, ids=" ".join)
def test_every_flask_command_in_the_readme_exists(app, words):
    result = app.test_cli_runner().invoke(args=[*words, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage:" in result.output


def test_no_bare_flask_that_fails_outside_the_venv():
    # A `flask` on PATH is not ours ("No such command 'scada'"); only the venv's, or after
    # activating the venv (said once, in the quick start).
    bare = [
        line
        for line in README.splitlines()
        if re.search(r"(?<!\.venv/bin/)flask --app wsgi", line) and "activate" not in line
    ]
    assert bare == []
    assert not re.search(r"`flask (?!--app)", README)  # `flask scada poll`: no --app, no venv


def test_every_make_target_in_the_readme_exists():
    targets = set(re.findall(r"^([a-z][a-z-]*):", MAKEFILE, flags=re.M))
    named = set(re.findall(r"`(?:[A-Z_]+=\S+ )*make ([a-z-]+)", README))
    assert {"demo", "test", "simulate", "serve"} <= named
    assert named <= targets, named - targets


def test_the_quick_start_says_how_to_choose_the_port():
    quick = README.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    assert "AVREG_BIND" in quick
    assert "${AVREG_BIND:-127.0.0.1:8000}" in quick  # the curl examples follow it
    assert "make demo\nmake test\n" in quick  # the two commands, unchanged


def test_no_merge_conflict_markers_in_tracked_text():
    # A merge once committed README.md with its <<<<<<< / ======= / >>>>>>> lines (found by
    # the next session); git ls-files is the set CI checks out.
    import subprocess

    files = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True
    ).stdout.split(b"\0")
    marker = re.compile(rb"^(<{7} |>{7} |={7}$)", re.M)
    suffixes = {".py", ".md", ".js", ".css", ".html", ".txt", ".toml", ".conf", ".cfg", ".lua"}
    found = [
        name.decode()
        for name in files
        if name
        and Path(name.decode()).suffix in suffixes
        and marker.search((ROOT / name.decode()).read_bytes())
    ]
    assert found == []
