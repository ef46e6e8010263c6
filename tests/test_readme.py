"""The README's quickstart is what CI runs: two commands, the second one identical to `.ci/run`'s."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def quickstart_commands() -> list[str]:
    readme = (REPO / "README.md").read_text()
    section = readme.split("## Quickstart", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S)
    assert block, "README has no bash block under Quickstart"
    return [line for line in block.group(1).splitlines() if line.strip()]


def test_quickstart_has_exactly_two_commands():
    assert len(quickstart_commands()) == 2


def test_ci_runs_the_readme_test_command():
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    assert quickstart_commands()[1] in ci


MAX_README_LINES = 250
"""The README is read in five minutes (and is the PyPI page); the detail lives in docs/."""

LINK = re.compile(r"\]\(([^)\s]+)\)|src=\"([^\"]+)\"")


def slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def broken_links(page: Path, root: Path = REPO) -> list[str]:
    """Relative links and images of a markdown page that point at no file (or at no heading of that file)."""
    broken = []
    for match in LINK.finditer(page.read_text()):
        target = match.group(1) or match.group(2)
        if re.match(r"^[a-z]+:", target):  # http(s), mailto: not checked offline
            continue
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        if not resolved.exists():
            broken.append(f"{page.relative_to(root)}: {target}")
        elif anchor and resolved.suffix == ".md":
            headings = {slug(h) for h in re.findall(r"^#+ (.*)$", resolved.read_text(), re.M)}
            if anchor not in headings:
                broken.append(f"{page.relative_to(root)}: {target} (no such heading)")
    return broken


def test_readme_is_short_and_every_link_in_the_docs_resolves():
    assert len((REPO / "README.md").read_text().splitlines()) <= MAX_README_LINES
    pages = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]
    assert not [b for page in pages for b in broken_links(page)]


def test_the_link_check_finds_a_missing_file_and_a_missing_heading(tmp_path):
    page = tmp_path / "page.md"
    (tmp_path / "other.md").write_text("# Other page\n\n## Its part\n")
    page.write_text("[a](other.md) [b](other.md#its-part) [c](missing.md) [d](other.md#nowhere) [e](https://x.org)\n")
    assert broken_links(page, tmp_path) == ["page.md: missing.md", "page.md: other.md#nowhere (no such heading)"]


def test_the_benchmarks_readme_lists_every_benchmark():
    listed = (REPO / "benchmarks" / "README.md").read_text()
    missing = [p.name for p in sorted((REPO / "benchmarks").glob("*.py")) if f"`{p.name}`" not in listed]
    assert not missing, f"benchmarks/README.md does not list {missing}"
