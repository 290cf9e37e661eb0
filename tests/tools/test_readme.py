"""README is a newcomer's five minutes: short, every command in it accepted by the CLI, every link there."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from voronav.tools.cli import build_parser

REPO = Path(__file__).resolve().parents[2]
README = (REPO / "README.md").read_text()


def _commands(text: str) -> list[str]:
    """Every `voronav ...` line of the ```bash blocks, without its comment."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            if line.startswith("voronav "):
                out.append(line)
    return out


def test_readme_is_under_200_lines_with_a_two_line_quickstart():
    assert len(README.splitlines()) < 200
    quick = re.search(r"## Quickstart\n.*?```bash\n(.*?)```", README, flags=re.S).group(1).strip().splitlines()
    assert len(quick) == 2
    assert quick[0].endswith("&& voronav run") and quick[1].endswith("&& python -m pytest -q")


@pytest.mark.parametrize("line", _commands(README) + _commands((REPO / "docs" / "runtime.md").read_text()))
def test_every_command_in_the_docs_is_accepted(line):
    argv = shlex.split(line)[1:]
    argv = [a for a in argv if a != "&"]
    args = build_parser().parse_args(argv)  # SystemExit (a failed test) on any option the CLI does not know
    assert callable(args.func)


def test_every_local_link_exists():
    for path in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#]+)\)|src=\"([^\"]+)\"", path.read_text()):
            target = next(t for t in target if t)
            if "://" in target:
                continue
            assert (path.parent / target).exists(), f"{path.name} links to {target}, which is not there"
