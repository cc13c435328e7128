"""The manual: the README's set-up commands are CI's, it stays short, and the configs a user
does not pick live in configs/training/, each described in docs/training.md."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_starts_with_the_commands_ci_runs_and_the_main_job():
    readme = (ROOT / "README.md").read_text()
    first_block = re.search(r"```bash\n(.*?)```", readme, re.S).group(1)
    commands = [line.split("#")[0].strip() for line in first_block.splitlines()]
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip().startswith("python -m")]
    assert commands[:2] == ci == ['python -m pip install -e ".[test]"', "python -m pytest"]
    assert commands[2] == "hdmap build sequence examples/sim-0042 --origin 40.44,-79.99"
    assert len(readme.splitlines()) <= 400


def test_the_readme_pictures_exist():
    readme = (ROOT / "README.md").read_text()
    pictures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", readme)
    assert pictures and all((ROOT / p).is_file() for p in pictures), pictures


def test_configs_at_the_top_are_what_a_user_picks_and_each_training_config_is_described():
    top = sorted(p.name for p in (ROOT / "configs").glob("*.toml"))
    assert len(top) <= 8 and {"cpu_default.toml", "cpu_hdmap.toml", "fusion.toml", "simulation.toml"} <= set(top)
    training_doc = (ROOT / "docs" / "training.md").read_text()
    staged = sorted(p.name for p in (ROOT / "configs" / "training").glob("*.toml"))
    assert staged and [name for name in staged if f"| `{name}` |" not in training_doc] == []
