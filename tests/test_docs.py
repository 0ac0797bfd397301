"""The repository stands alone: every relative link in its Markdown files, and every
Markdown file that code, YAML or scripts cite by path, exists in the repository."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).parents[1]
LINK = re.compile(r"\]\(([^)\s]+)\)")
CITED = re.compile(r"(?<![\w/.-])((?:[\w.-]+/)+[\w.-]+\.md)\b")
# files our code writes into output directories (not into the repository)
WRITTEN = {"results.md"}


def _tracked(*patterns: str) -> list[Path]:
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", *patterns],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    return [ROOT / p for p in out.stdout.split() if (ROOT / p).is_file()]


def test_every_relative_markdown_link_resolves():
    broken = []
    for md in _tracked("*.md"):
        for target in LINK.findall(md.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue  # a URL or an anchor on the same page
            path = target.split("#", 1)[0]
            if not (md.parent / path).exists():
                broken.append(f"{md.relative_to(ROOT)}: {target}")
    assert not broken, "\n".join(broken)


def test_every_markdown_file_cited_in_code_and_yaml_exists():
    missing = []
    for f in _tracked("*.py", "*.yaml", "*.yml", "*.sh", "Makefile"):
        for cited in CITED.findall(f.read_text()):
            if Path(cited).name in WRITTEN and not cited.startswith("docs/"):
                continue
            if not ((ROOT / cited).exists() or (f.parent / cited).exists()):
                missing.append(f"{f.relative_to(ROOT)}: {cited}")
    assert not missing, "\n".join(missing)


def test_no_file_refers_to_material_outside_the_repository():
    outside = re.compile(
        r"\b(ALGORITHM\.md|BENCHMARKS\.md|ARCHITECTURE\.md|"
        r"cfcql_timing\.py|\.\./shared|shared/)"
    )
    hits = [
        f"{f.relative_to(ROOT)}: {m.group(0)}"
        for f in _tracked("*.md", "*.py", "*.yaml", "*.sh")
        if f.name != "test_docs.py"
        for m in outside.finditer(f.read_text())
    ]
    assert not hits, "\n".join(hits)


def test_the_readme_is_a_guide_without_dates_or_commit_ids():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 420
    assert not re.search(
        r"\b20\d\d-\d\d-\d\d\b|\b(January|February|March|April|May|June|"
        r"July|August|September|October|November|December) 20\d\d\b",
        text,
    )
    assert not re.search(r"\b[0-9a-f]{7,40}\b", text.replace("sha256", ""))
