"""The README and the documentation pages: the README stays a pitch whose example runs, its links
point at pages that exist, and no page cites a document that is not in the repository."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_is_a_pitch_with_links_to_pages_that_exist():
    text = README.read_text()
    assert len(text.splitlines()) <= 100
    links = re.findall(r"\]\((docs/[^)#]+)", text)
    for page in ("cli", "library", "results", "method", "reliability", "scale", "new_system"):
        assert f"docs/{page}.md" in links, f"the README links no docs/{page}.md"
    missing = [link for link in links if not (ROOT / link).exists()]
    assert not missing, f"README links to missing files: {missing}"


def test_no_page_cites_the_spec():
    pages = [README, *sorted(DOCS.rglob("*.md"))]
    offenders = [f"{p.relative_to(ROOT)}:{i}" for p in pages
                 for i, line in enumerate(p.read_text().splitlines(), 1) if re.search(r"\bSPEC\b", line)]
    assert not offenders, f"references to a document not in the repository: {offenders}"


def test_every_page_is_in_the_site_navigation():
    nav = (ROOT / "mkdocs.yml").read_text()
    pages = sorted(str(p.relative_to(DOCS)) for p in DOCS.rglob("*.md"))
    assert pages and not [p for p in pages if f": {p}" not in nav]


@pytest.mark.slow
def test_readme_example_runs(tmp_path):
    (block,) = _python_blocks(README.read_text())
    script = tmp_path / "readme_example.py"
    script.write_text(block)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path, timeout=600,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    assert out.returncode == 0, out.stderr[-2000:]
    line = re.search(r"learned set ([0-9.]+) of the box; \w+ certified ([0-9.]+) .* k = (\d+) of n = (\d+)",
                     out.stdout)
    assert line, out.stdout
    learned, certified, k, n = float(line[1]), float(line[2]), int(line[3]), int(line[4])
    assert 0.78 < learned < 0.83 and 0 < certified <= learned + 1e-12 and 0 <= k < n <= 500
    assert "0.000265221986" in out.stdout


_TEST_REF = re.compile(r"(?:tests/)?((?:[a-z_]+/)*test_[a-z0-9_]+\.py)(?:::(test_[a-z0-9_]+))?"
                       r"|(?<![\w.])::(test_[a-z0-9_]+)")


def _missing_test_references(text: str, tests: Path) -> list[str]:
    """``file.py::test_name`` (relative to ``tests``, ``tests/`` optional) and ``::test_name``
    (in the file cited last) that name no file or no test function there."""
    missing, last = [], None
    for m in _TEST_REF.finditer(text):
        file, name = (m[1], m[2]) if m[1] else (last, m[3])
        last = file
        path = tests / file if file else None
        if path is None or not path.is_file():
            missing.append(f"{file}::{name}" if name else str(file))
        elif name and not re.search(rf"^(async )?def {name}\(", path.read_text(), flags=re.M):
            missing.append(f"{file}::{name}")
    return missing


def test_every_cited_test_file_and_test_exists():
    tests = ROOT / "tests"
    missing = {str(p.relative_to(ROOT)): found for p in [README, *sorted(DOCS.rglob("*.md"))]
               if (found := _missing_test_references(p.read_text(), tests))}
    assert not missing, f"pages cite tests that do not exist: {missing}"
    assert _missing_test_references("`test_docs.py::test_nothing`, `cli/test_nope.py`, ::test_docs", tests) == [
        "test_docs.py::test_nothing", "cli/test_nope.py", "cli/test_nope.py::test_docs"]
