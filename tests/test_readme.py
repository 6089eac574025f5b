"""The README's commands are the ones CI runs; its Python examples are doctested by pytest."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _command(marker: str) -> str:
    text = (ROOT / "README.md").read_text()
    match = re.search(rf"<!-- {marker} -->\s*```bash\n(.+?)\n```", text, re.S)
    assert match, f"README.md has no {marker} block"
    return match.group(1).strip()


def test_ci_runs_exactly_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert _command("test-command") in [line.strip() for line in ci]
    assert _command("test-command").startswith("pip install torch==2.13.0 && ")


def test_main_command_installs_cpu_torch_first():
    assert _command("main-command").startswith(
        "pip install torch==2.13.0 && pip install -e . && sdec-trl "
    )
