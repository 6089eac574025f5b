"""The documentation site builds with ``mkdocs build --strict`` (a broken reference fails)."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "mkdocs.yml"


def _missing(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is None
    except ModuleNotFoundError:  # its parent package is missing
        return True


_MISSING = [
    m for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python") if _missing(m)
]
if _MISSING and os.environ.get("CI"):  # CI installs the test extra, which brings the toolchain
    raise ImportError(f"CI without the docs toolchain: {_MISSING} missing")
pytestmark = pytest.mark.skipif(
    bool(_MISSING),
    reason=f"the docs toolchain is not installed ({', '.join(_MISSING)} missing): "
    'pip install -e ".[docs]"',
)


def _read_config() -> dict:
    """mkdocs.yml as plain data, MkDocs' own tags (``!relative``, ``!ENV``) read as None."""
    import yaml  # a dependency of mkdocs

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_multi_constructor("!", lambda loader, suffix, node: None)
    return yaml.load(CONFIG.read_text(), Loader=Loader)


def _nav_pages(entries) -> list[str]:
    pages = []
    for entry in entries:
        value = next(iter(entry.values())) if isinstance(entry, dict) else entry
        if isinstance(value, list):
            pages += _nav_pages(value)
        elif "://" not in value:
            pages.append(value)
    return pages


def test_every_page_is_in_the_nav_and_exists():
    config = _read_config()
    docs = ROOT / config["docs_dir"]
    pages = _nav_pages(config["nav"])
    assert pages, "mkdocs.yml has no nav"
    missing = [page for page in pages if not (docs / page).is_file()]
    assert not missing, f"nav pages missing from {docs}: {missing}"
    on_disk = sorted(str(p.relative_to(docs)) for p in docs.rglob("*.md"))
    assert sorted(pages) == on_disk, "every page under docs/ must be in the nav, once"


def test_mkdocs_build_strict(tmp_path):
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    # from another folder: every path in mkdocs.yml must be relative to the config file
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(CONFIG), "-d", str(site)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    assert (site / "index.html").is_file()
    assert (site / "reference" / "transforms" / "index.html").is_file()
