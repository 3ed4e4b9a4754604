"""The README's Python example runs as a doctest (every ```python block, in order, one namespace)."""

from __future__ import annotations

import doctest
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"
BLOCK = re.compile(r"^```python\n(.*?)^```", re.MULTILINE | re.DOTALL)


def python_blocks(text: str) -> list[str]:
    return BLOCK.findall(text)


def test_readme_has_a_doctest():
    blocks = python_blocks(README.read_text())
    assert blocks, "README.md has no ```python block"
    examples = doctest.DocTestParser().get_examples("\n".join(blocks))
    assert len(examples) >= 5, "the README's python block should be a doctest (>>> lines)"


def test_readme_example_runs():
    from crowdgp.datapaths import locate_scene
    from crowdgp.errors import DataNotFoundError

    try:
        locate_scene()
    except DataNotFoundError as exc:
        pytest.skip(f"the README example reads the ETH scene: {exc}")
    text = "\n".join(python_blocks(README.read_text()))
    test = doctest.DocTestParser().get_doctest(text, {}, "README.md", str(README), 0)
    out: list[str] = []
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    result = runner.run(test, out=out.append)
    assert result.attempted > 0
    assert result.failed == 0, "".join(out)
