"""Result tables of the documentation, rendered from the committed result files.

A page (``README.md``, ``docs/*.md``, :data:`PAGES`) never holds a hand-copied results table. It
holds a marked block, and the block's body is rendered from a file under ``reports/``::

    <!-- table: reports/reproduction/table.md section="Protocol `paper`, px" where="metric=ADE" -->
    | metric | H | ... |
    |---|---|---|
    ...
    <!-- /table -->

The source is a path relative to the repository root, then ``key="value"`` options (values
without double quotes):

``section``
    markdown sources: the heading whose text (without the ``#`` marks) is this; the table is
    looked for between it and the next heading. Without it: the whole file.
``table``
    the n-th table (1-based) of the section or file; default 1.
``columns``
    ``;``-separated. An entry is a column name of the source (``name#2``: the second column of
    that name), or ``Header={template}`` (the header ends at the first ``={``) where the
    template names columns in braces with an optional format spec:
    ``ADE diff={d_ade:+.2f} [{ci_ade_low:.2f}, {ci_ade_high:.2f}]``. Default: every column.
``where``
    ``&``-separated conditions ``column=v1|v2``: keep the rows whose cell is one of the values
    (compared as text).
``digits``
    decimals of a numeric cell without a format spec that is not an integer (default: the cell
    as written; CSV sources usually want it).
``group``
    a column: one output row per value of it (in order of first appearance); a plain column
    shows the group's first row, a template column the group's rows joined by ``/``
    (``cov50 H = 1/2/5/10/20={kde50:.2f}``).

``python -m crowdgp.analysis.docs_tables`` checks every page and names the stale blocks (exit 1);
``--write`` renders them again. ``tests/test_docs.py`` runs the check.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import NamedTuple

#: the pages that may hold table blocks, relative to the repository root
PAGES = ("README.md", "docs/*.md", "reports/beyond/README.md")

_BLOCK = re.compile(
    r"^(?P<open><!-- table: (?P<spec>.*?) -->)\n(?P<body>.*?)^(?P<close><!-- /table -->)$",
    re.MULTILINE | re.DOTALL,
)
_OPTION = re.compile(r'(\w+)="([^"]*)"')
_FIELD = re.compile(r"\{([^{}:]+)(?::([^{}]*))?\}")
_OPTIONS = {"section", "table", "columns", "where", "digits", "group"}


class Block(NamedTuple):
    """One marked table of a page."""

    page: Path
    line: int
    source: str
    options: dict[str, str]
    body: str


class DocsTableError(ValueError):
    """A block whose source, section, column or option does not exist."""


def parse_spec(spec: str) -> tuple[str, dict[str, str]]:
    """``'reports/x.md section="A" where="H=1"'`` -> ``('reports/x.md', {'section': 'A', ...})``."""
    source, _, rest = spec.strip().partition(" ")
    options = dict(_OPTION.findall(rest))
    leftover = _OPTION.sub("", rest).strip()
    if not source or leftover:
        raise DocsTableError(f"cannot read the table marker {spec!r} (options are key=\"value\")")
    unknown = set(options) - _OPTIONS
    if unknown:
        raise DocsTableError(f"{spec!r}: unknown option(s) {sorted(unknown)}; "
                             f"known: {sorted(_OPTIONS)}")
    return source, options


def find_blocks(page: Path) -> list[Block]:
    """Every marked block of a page, in order."""
    text = page.read_text()
    blocks = []
    for m in _BLOCK.finditer(text):
        source, options = parse_spec(m.group("spec"))
        line = text.count("\n", 0, m.start()) + 1
        blocks.append(Block(page, line, source, options, m.group("body")))
    opened, closed = text.count("<!-- table:"), text.count("<!-- /table -->")
    if opened != len(blocks) or closed != len(blocks):
        raise DocsTableError(f"{page}: {opened} table marker(s), {closed} end marker(s), "
                             f"{len(blocks)} complete block(s): every '<!-- table: ... -->' line "
                             "needs its own '<!-- /table -->' line")
    return blocks


# --- reading sources ----------------------------------------------------------------------------
def _split_row(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def markdown_tables(lines: list[str]) -> list[tuple[list[str], list[list[str]]]]:
    """The pipe tables of some markdown lines: ``[(header, rows), ...]``."""
    tables, i = [], 0
    while i < len(lines):
        if lines[i].lstrip().startswith("|") and i + 1 < len(lines) and re.fullmatch(
                r"\s*\|?\s*:?-{3,}:?\s*(\|\s*:?-{3,}:?\s*)*\|?\s*", lines[i + 1]):
            header, rows, i = _split_row(lines[i]), [], i + 2
            while i < len(lines) and lines[i].lstrip().startswith("|"):
                rows.append(_split_row(lines[i]))
                i += 1
            tables.append((header, rows))
        else:
            i += 1
    return tables


def _markdown_source(path: Path, options: dict[str, str]) -> tuple[list[str], list[list[str]]]:
    lines = path.read_text().splitlines()
    if "section" in options:
        want = options["section"].strip()
        starts = [i for i, ln in enumerate(lines)
                  if ln.startswith("#") and ln.lstrip("#").strip() == want]
        if not starts:
            raise DocsTableError(f"{path}: no heading {want!r}")
        start = starts[0] + 1
        end = next((i for i in range(start, len(lines)) if lines[i].startswith("#")), len(lines))
        lines = lines[start:end]
    tables = markdown_tables(lines)
    n = int(options.get("table", "1"))
    if not 1 <= n <= len(tables):
        where = f" section {options['section']!r}" if "section" in options else ""
        raise DocsTableError(f"{path}{where}: table {n} asked for, {len(tables)} there")
    return tables[n - 1]


def _csv_source(path: Path, options: dict[str, str]) -> tuple[list[str], list[list[str]]]:
    if "section" in options or "table" in options:
        raise DocsTableError(f"{path}: 'section' and 'table' are for markdown sources")
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise DocsTableError(f"{path}: empty")
    return rows[0], rows[1:]


def read_source(root: Path, source: str,
                options: dict[str, str]) -> tuple[list[str], list[list[str]]]:
    """The header and rows of the source table of a block."""
    path = root / source
    if not path.is_file():
        raise DocsTableError(f"{source}: no such file")
    if path.suffix == ".md":
        return _markdown_source(path, options)
    if path.suffix == ".csv":
        return _csv_source(path, options)
    raise DocsTableError(f"{source}: a table comes from a .md or .csv file")


# --- rendering ------------------------------------------------------------------------------------
def _format(value: str, spec: str | None, digits: int | None) -> str:
    try:
        number = float(value)
    except ValueError:
        return value
    if spec:
        return format(number, spec)
    if digits is not None and not re.fullmatch(r"[+-]?\d+", value.strip()):
        return f"{number:.{digits}f}"
    return value


def render(root: Path, source: str, options: dict[str, str]) -> str:
    """The markdown table a block holds (lines ending in a newline)."""
    header, rows = read_source(root, source, options)
    rows = [r + [""] * (len(header) - len(r)) for r in rows]
    index: dict[str, list[int]] = {}
    for i, name in enumerate(header):
        index.setdefault(name, []).append(i)

    def column(name: str) -> int:
        """The index of a column; ``name#2`` is the second of two columns with one name."""
        base, _, nth = name.rpartition("#") if re.search(r"#\d+$", name) else (name, "", "")
        found = index.get(base, [])
        if not found:
            raise DocsTableError(f"{source}: no column {base!r}; columns: {header}")
        if not nth and len(found) > 1:
            raise DocsTableError(f"{source}: {len(found)} columns {base!r}: "
                                 f"name one as {base}#1, {base}#2, ...")
        k = int(nth or 1)
        if not 1 <= k <= len(found):
            raise DocsTableError(f"{source}: no column {name!r} ({len(found)} named {base!r})")
        return found[k - 1]

    for cond in filter(None, (c.strip() for c in options.get("where", "").split("&"))):
        name, eq, values = cond.partition("=")
        if not eq:
            raise DocsTableError(f"{source}: where condition {cond!r} is not column=value|value")
        k, wanted = column(name.strip()), {v.strip() for v in values.split("|")}
        rows = [r for r in rows if k < len(r) and r[k] in wanted]
    if not rows:
        raise DocsTableError(f"{source} {options}: no row left")
    digits = int(options["digits"]) if "digits" in options else None

    if "columns" not in options:
        heads, cells = list(header), list(range(len(header)))
    else:
        heads, cells = [], []  # cells: a column index, or a template
    for entry in (e.strip() for e in options.get("columns", "").split(";") if e.strip()):
        split = entry.find("={")
        if split > 0:
            template = entry[split + 1:]
            for name, _ in _FIELD.findall(template):
                column(name.strip())
            heads.append(entry[:split].strip())
            cells.append(template)
        else:
            heads.append(re.sub(r"#\d+$", "", entry))
            cells.append(column(entry))

    def fill(cell: int | str, row: list[str]) -> str:
        if isinstance(cell, int):
            return _format(row[cell], None, digits)
        return _FIELD.sub(
            lambda m: _format(row[column(m.group(1).strip())], m.group(2), digits), cell)

    if "group" in options:
        k = column(options["group"])
        groups: dict[str, list[list[str]]] = {}
        for r in rows:
            groups.setdefault(r[k], []).append(r)
        body = [[fill(c, g[0]) if isinstance(c, int) else "/".join(fill(c, r) for r in g)
                 for c in cells] for g in groups.values()]
    else:
        body = [[fill(c, r) for c in cells] for r in rows]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    lines += ["| " + " | ".join(cells_) + " |" for cells_ in body]
    return "\n".join(lines) + "\n"


# --- pages ----------------------------------------------------------------------------------------
def pages(root: Path) -> list[Path]:
    """The pages that are checked, in a stable order."""
    found: list[Path] = []
    for pattern in PAGES:
        found += sorted(root.glob(pattern))
    return found


def refreshed(page: Path, root: Path) -> str:
    """The page's text with every block rendered again from its source."""
    text = page.read_text()

    def body(m: re.Match) -> str:
        source, options = parse_spec(m.group("spec"))
        return f"{m.group('open')}\n{render(root, source, options)}{m.group('close')}"

    find_blocks(page)  # the marker checks
    return _BLOCK.sub(body, text)


def stale_blocks(root: Path) -> list[str]:
    """``'page:line (source)'`` for every block whose body differs from its source."""
    stale = []
    for page in pages(root):
        for block in find_blocks(page):
            if block.body != render(root, block.source, block.options):
                stale.append(f"{page.relative_to(root)}:{block.line} ({block.source})")
    return stale


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m crowdgp.analysis.docs_tables",
        description="check (default) or rewrite (--write) the result tables of README.md and "
                    "docs/*.md from their source files")
    ap.add_argument("--root", default=".", help="repository root (default: the current folder)")
    ap.add_argument("--write", action="store_true", help="render every block again from its source")
    args = ap.parse_args(argv)
    root = Path(args.root).resolve()
    if args.write:
        for page in pages(root):
            new = refreshed(page, root)
            if new != page.read_text():
                page.write_text(new)
                print(f"updated {page.relative_to(root)}")
        return 0
    stale = stale_blocks(root)
    for s in stale:
        print(f"stale: {s}")
    if stale:
        print("run `python -m crowdgp.analysis.docs_tables --write` to render them again")
    return 1 if stale else 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
