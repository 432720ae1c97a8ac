"""The documentation, checked: generated configuration reference, links, README size.

* ``docs/configuration.md`` carries the block that :func:`rtctrl.configdoc.reference_markdown`
  generates from the field declarations; regenerate it with
  ``python -m rtctrl.configdoc --write``;
* every relative link and image in ``README.md`` and ``docs/*.md`` points to an existing
  file (and, for a link to a Markdown heading, to an existing heading);
* ``README.md`` stays a front page (at most 16 000 bytes) and keeps CI's test command.
"""
from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import pytest

from rtctrl import configdoc

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = REPO / "docs"
PAGES = [README, *sorted(DOCS.glob("*.md"))]
README_MAX_BYTES = 16_000
REGENERATE = "python -m rtctrl.configdoc --write"

_FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.M | re.S)
_CODE_SPAN = re.compile(r"(`+)(?!`).*?(?<!`)\1(?!`)", re.S)
_LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+[\"'(][^)]*)?\)")
_REF_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$", re.M)
_HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$", re.M)
_EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")      # http:, https:, mailto:, ...


def _rel(page: Path) -> str:
    try:
        return str(page.relative_to(REPO))
    except ValueError:
        return str(page)


def _without_code(text: str) -> str:
    return _CODE_SPAN.sub("", _FENCE.sub("", text))


def _targets(page: Path) -> list[str]:
    text = _without_code(page.read_text(encoding="utf-8"))
    return _LINK.findall(text) + _REF_DEF.findall(text)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, markup and punctuation dropped, spaces -> '-'."""
    text = re.sub(r"`([^`]*)`", r"\1", heading)
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", text)
    text = text.strip().lower()
    kept = "".join(ch for ch in text
                   if ch in " -_" or unicodedata.category(ch)[0] in "LNM")
    return kept.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    text = _FENCE.sub("", page.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    out = set()
    for _, title in _HEADING.findall(text):
        slug = _slug(title)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


# --------------------------------------------------------------------------- the generated reference
def test_configuration_reference_is_up_to_date():
    page = (DOCS / "configuration.md").read_text(encoding="utf-8")
    assert configdoc.BEGIN in page and configdoc.END in page, (
        f"docs/configuration.md lacks the markers {configdoc.BEGIN!r} / {configdoc.END!r}")
    assert configdoc.generated_block(page) == configdoc.reference_markdown(), (
        "docs/configuration.md is out of date with the configuration's field declarations; "
        f"regenerate it with: {REGENERATE}")


def test_configuration_reference_lists_every_key_once():
    from rtctrl import config

    block = configdoc.reference_markdown()
    for path, *_ in config.describe_fields():
        assert block.count(f"| `{path}` |") == 1, path


def test_configdoc_write_and_check_round_trip(tmp_path):
    page = tmp_path / "configuration.md"
    page.write_text(f"# Intro\n\nhand-written\n\n{configdoc.BEGIN}\nstale\n{configdoc.END}\n\ntail\n")
    assert configdoc.main(["--check", "--path", str(page)]) == 1
    assert configdoc.main(["--write", "--path", str(page)]) == 0
    text = page.read_text()
    assert text.startswith("# Intro\n\nhand-written\n\n") and text.endswith(f"{configdoc.END}\n\ntail\n")
    assert configdoc.main(["--check", "--path", str(page)]) == 0
    assert configdoc.main(["--write", "--path", str(page)]) == 0 and page.read_text() == text   # idempotent


# --------------------------------------------------------------------------- links
@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_relative_links_point_to_existing_files(page):
    broken = []
    for target in _targets(page):
        if _EXTERNAL.match(target):
            continue
        path, _, anchor = target.partition("#")
        dest = page if not path else (page.parent / path).resolve()
        if not dest.exists():
            broken.append(f"{target}: no such file {dest}")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target}: no heading #{anchor} in {dest.name}")
    assert not broken, f"{_rel(page)}: broken links:\n  " + "\n  ".join(broken)


def test_every_docs_page_is_linked_from_the_readme():
    linked = {(README.parent / t.partition("#")[0]).resolve() for t in _targets(README)}
    missing = [p.name for p in DOCS.glob("*.md") if p.resolve() not in linked]
    assert not missing, f"docs pages not linked from README.md: {missing}"


# --------------------------------------------------------------------------- the README
def test_readme_is_a_front_page():
    size = len(README.read_bytes())
    assert size <= README_MAX_BYTES, (
        f"README.md is {size} bytes, more than {README_MAX_BYTES}: move reference material to docs/")


def test_readme_keeps_the_quick_start_commands():
    text = README.read_text(encoding="utf-8")
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8")
    tests = 'python -m pytest -q -n 2 --dist loadfile -m "not serial" && python -m pytest -q -m serial'
    assert tests in ci
    for line in (f'pip install -e ".[dev]" && {tests}',
                 "pip install -e . && rtctrl run --config config/default.yaml --duration 7 "
                 "--set loop.realtime.sched_fifo=true"):
        assert f"\n{line}\n" in text, f"README.md lost the quick-start command: {line}"


def test_readme_names_every_command():
    from rtctrl.cli import COMMANDS

    text = README.read_text(encoding="utf-8")
    missing = [name for name in COMMANDS if f"`rtctrl {name}" not in text]
    assert not missing, f"README.md does not describe: {missing}"
