"""Every command's `--help` ends with an example of the command (`hdmap.cli.options.example`)."""

from __future__ import annotations

import click
import pytest
from click.testing import CliRunner

from hdmap.cli.main import cli


def _commands(command: click.Command, path: tuple[str, ...] = ()):
    yield path, command
    if isinstance(command, click.Group):
        for name, sub in sorted(command.commands.items()):
            yield from _commands(sub, (*path, name))


@pytest.mark.parametrize("path", [p for p, _ in _commands(cli)], ids=lambda p: " ".join(("hdmap", *p)))
def test_help_ends_with_an_example(path):
    result = CliRunner().invoke(cli, [*path, "--help"])
    assert result.exit_code == 0, result.output
    lines = [line.strip() for line in result.output.splitlines() if line.strip()]
    assert "Example:" in lines, result.output
    examples = lines[len(lines) - lines[::-1].index("Example:"):]
    assert examples and all(e.startswith(" ".join(("hdmap", *path)) + " ") for e in examples), examples
