"""CI runs what the README tells a user to run: `.ci/run` holds the README's test
command verbatim, that command selects the default and slow groups but not the
`manual` one, and the testing page shows the same command."""

import re
import shlex

from tests.conftest import ROOT


def _readme_test_command() -> str:
    """The single command of the README's fenced block under "## Running the tests"."""
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Running the tests\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```(?:bash|sh)\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, blocks
    lines = [ln for ln in blocks[0].splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return lines[0].strip()


def _marker_expression(command: str) -> str:
    """The `-m` expression of the pytest call at the end of `command`."""
    words = shlex.split(command.split("&&")[-1])
    assert words[:3] == [".venv/bin/python", "-m", "pytest"], words
    marks = [words[i + 1] for i, w in enumerate(words[:-1]) if w == "-m" and i > 1]
    assert len(marks) == 1, words
    return marks[0]


def test_ci_script_runs_exactly_the_readme_test_command():
    command = _readme_test_command()
    script = (ROOT / ".ci" / "run").read_text().splitlines()
    assert command in [ln.strip() for ln in script], (command, script)


def test_readme_test_command_runs_the_slow_group_but_not_the_manual_one():
    """pytest keeps the last `-m` given, so the command's own expression replaces the
    default `-m 'not slow'` of pyproject's addopts; it must keep `slow` tests and drop
    `manual` ones (which conftest also marks slow)."""
    assert _marker_expression(_readme_test_command()) == "not manual"


def test_ci_script_fails_when_no_test_is_collected():
    """pytest's exit code 5 (nothing collected) must not pass CI as success."""
    script = (ROOT / ".ci" / "run").read_text()
    assert re.search(r'if \[ "\$rc" -eq 5 \]; then\n(.*\n)*?\s*exit 1\n', script), script


def test_testing_page_shows_the_ci_command():
    page = (ROOT / "docs" / "development" / "testing.md").read_text()
    assert _readme_test_command() in page
