"""The documentation's result tables agree with the committed result files they come from.

Every results table of ``README.md`` and ``docs/*.md`` is a marked block rendered from a file
under ``reports/`` (:mod:`crowdgp.analysis.docs_tables`); a page whose block differs from what its
source renders fails here. Refresh: ``python -m crowdgp.analysis.docs_tables --write``.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from crowdgp.analysis import docs_tables as dt

REPO = Path(__file__).resolve().parent.parent
HAND_WRITTEN = ["README.md", "docs/*.md", "reports/beyond/README.md"]
#: words about how the work was organised, and machine paths: not in the documentation
FORBIDDEN = re.compile(r"session|issue \d|first attempt|second attempt|added in|since the last run"
                       r"|/work/|/tmp/", re.IGNORECASE)


def test_pages_match_their_sources():
    stale = dt.stale_blocks(REPO)
    assert not stale, ("tables that differ from their source file (run `python -m "
                       "crowdgp.analysis.docs_tables --write`):\n" + "\n".join(stale))


def test_every_page_has_its_tables():
    assert (REPO / "docs").is_dir()
    sources = {b.source for page in dt.pages(REPO) for b in dt.find_blocks(page)}
    assert "reports/reproduction/table.md" in sources
    assert len(sources) >= 5


def test_sources_are_committed_result_files():
    blocks = [b for page in dt.pages(REPO) for b in dt.find_blocks(page)]
    for b in blocks:
        assert b.source.startswith("reports/"), f"{b.page.name}:{b.line}: {b.source} is not a result file"
    try:
        tracked = set(subprocess.run(["git", "ls-files", "reports"], cwd=REPO, capture_output=True,
                                     text=True, check=True).stdout.split())
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    missing = sorted({b.source for b in blocks} - tracked)
    assert not missing, f"table sources not committed: {missing}"


def _numeric(cell: str) -> bool:
    return re.fullmatch(r"[-+]?\d+\.\d+(\s.*)?", cell) is not None


def test_no_hand_copied_results_table():
    """A table with numeric cells outside a marked block would be a copy that can go stale."""
    for page in [REPO / "README.md", *sorted(REPO.glob("docs/*.md"))]:
        text = dt._BLOCK.sub("", page.read_text())
        for header, rows in dt.markdown_tables(text.splitlines()):
            numbers = [c for r in rows for c in r if _numeric(c)]
            assert not numbers, f"{page.name}: a results table outside a table block: {header}"


@pytest.mark.parametrize("pattern", HAND_WRITTEN)
def test_no_work_history_or_machine_paths(pattern):
    for path in sorted(REPO.glob(pattern)):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            m = FORBIDDEN.search(line)
            assert not m, f"{path.relative_to(REPO)}:{n}: {m.group(0)!r} in {line.strip()!r}"


# --- the renderer ------------------------------------------------------------------------------------
SOURCE_MD = """# Title

## Part `a`, px

| metric | H | x | diff | diff |
|---|---:|---|---|---|
| ADE | 1 | 1.5 | -0.1 | -0.2 |
| FDE | 1 | 2.5 | -0.3 | -0.4 |
| ADE | 5 | 3.5 | -0.5 | -0.6 |

## Other

| a |
|---|
| 9 |
"""
SOURCE_CSV = "variant,H,ade,lo,hi\nv1,1,1.234,-1,0.5\nv1,20,2.345,-2,-0.25\nv2,1,3.5,0,1\n"


@pytest.fixture
def root(tmp_path):
    (tmp_path / "reports").mkdir()
    (tmp_path / "reports" / "s.md").write_text(SOURCE_MD)
    (tmp_path / "reports" / "s.csv").write_text(SOURCE_CSV)
    (tmp_path / "docs").mkdir()
    return tmp_path


def test_render_markdown_section_where_columns(root):
    got = dt.render(root, "reports/s.md", {"section": "Part `a`, px", "where": "metric=ADE & H=1|5",
                                           "columns": "H;x;diff#2"})
    assert got == "| H | x | diff |\n|---|---|---|\n| 1 | 1.5 | -0.2 |\n| 5 | 3.5 | -0.6 |\n"
    assert dt.render(root, "reports/s.md", {"section": "Other"}) == "| a |\n|---|\n| 9 |\n"
    assert dt.render(root, "reports/s.md", {"table": "2"}) == "| a |\n|---|\n| 9 |\n"


def test_render_csv_templates_and_groups(root):
    got = dt.render(root, "reports/s.csv", {"where": "H=20",
                                            "columns": "variant;ADE [lo, hi]={ade:.2f} [{lo:+.1f}, {hi:+.2f}]"})
    assert got == "| variant | ADE [lo, hi] |\n|---|---|\n| v1 | 2.35 [-2.0, -0.25] |\n"
    got = dt.render(root, "reports/s.csv", {"group": "variant", "digits": "1",
                                            "columns": "variant;ADE H = 1/20={ade}"})
    assert got == "| variant | ADE H = 1/20 |\n|---|---|\n| v1 | 1.2/2.3 |\n| v2 | 3.5 |\n"


@pytest.mark.parametrize("options, message", [
    ({"section": "Missing"}, "no heading"),
    ({"section": "Part `a`, px", "columns": "diff"}, "2 columns"),
    ({"section": "Part `a`, px", "columns": "nope"}, "no column"),
    ({"section": "Part `a`, px", "where": "H=7"}, "no row left"),
    ({"table": "3"}, "table 3 asked for"),
])
def test_render_errors_name_the_problem(root, options, message):
    with pytest.raises(dt.DocsTableError, match=message):
        dt.render(root, "reports/s.md", options)


def test_check_and_write_round_trip(root):
    page = root / "docs" / "p.md"
    page.write_text('Intro.\n\n<!-- table: reports/s.md section="Other" -->\n| old |\n<!-- /table -->\n'
                    "\nEnd.\n")
    assert dt.stale_blocks(root) == ["docs/p.md:3 (reports/s.md)"]
    assert dt.main(["--root", str(root)]) == 1
    assert dt.main(["--root", str(root), "--write"]) == 0
    assert page.read_text() == ('Intro.\n\n<!-- table: reports/s.md section="Other" -->\n| a |\n|---|\n'
                                "| 9 |\n<!-- /table -->\n\nEnd.\n")
    assert dt.stale_blocks(root) == [] and dt.main(["--root", str(root)]) == 0


def test_unclosed_block_is_an_error(root):
    (root / "docs" / "p.md").write_text('<!-- table: reports/s.md section="Other" -->\n| a |\n')
    with pytest.raises(dt.DocsTableError, match="end marker"):
        dt.stale_blocks(root)
