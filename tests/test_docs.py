"""The documentation runs: every ```python block of the README and docs/ pages, in order.

Also: the product points to nothing outside itself (no internal tracker words).
"""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = ["README.md", "docs/api.md", "docs/formats.md"]


def _blocks(path: Path) -> str:
    return "\n".join(re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S))


@pytest.mark.parametrize("page", PAGES)
def test_python_examples_run(page, tmp_path, monkeypatch, capsys):
    code = _blocks(ROOT / page)
    assert code.strip(), f"{page} has no python example"
    monkeypatch.chdir(tmp_path)
    exec(compile(code, page, "exec"), {"__name__": "__docs__"})


def test_docs_pages_exist_and_readme_links_them():
    readme = (ROOT / "README.md").read_text()
    for page in ("docs/formats.md", "docs/api.md", "docs/architecture.md", "docs/cli.md",
                 "docs/your-data.md", "docs/choices.md", "docs/performance.md"):
        assert (ROOT / page).is_file(), page
        assert page in readme, f"README does not link {page}"


def test_the_product_mentions_no_outside_document_or_tracker_issue():
    pattern = re.compile(r"DESIGN\.md|\.\./shared|\bissue \d+|\(issue")
    files = [*(ROOT / "src").rglob("*.py"), ROOT / "README.md", *(ROOT / "docs").glob("*.md")]
    hits = [f"{p.relative_to(ROOT)}:{i + 1}" for p in files
            for i, line in enumerate(p.read_text().splitlines()) if pattern.search(line)]
    assert not hits, hits
