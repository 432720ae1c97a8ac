"""Generate the configuration reference (``docs/configuration.md``) from the field declarations.

Every configuration key is declared once, with :func:`rtctrl.schema.setting`, next
to the code that uses it: default, unit, doc and range. This module turns those
declarations into one Markdown table per section (key, default, unit, range,
meaning), so the reference can never drift from the code.

    python -m rtctrl.configdoc            # print the reference
    python -m rtctrl.configdoc --write    # rewrite the generated block of docs/configuration.md
    python -m rtctrl.configdoc --check    # exit 1 when docs/configuration.md is out of date

``docs/configuration.md`` holds a hand-written introduction and the generated
block between :data:`BEGIN` and :data:`END`; ``--write`` replaces only that block.
Imports only :mod:`rtctrl.config` (the field declarations), no solver or bus library.
"""
from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from pathlib import Path
from typing import Any, Sequence

from rtctrl import config

#: Marker lines around the generated block in docs/configuration.md.
BEGIN = "<!-- BEGIN GENERATED: python -m rtctrl.configdoc --write -->"
END = "<!-- END GENERATED -->"

#: The page that carries the generated block.
DOC_PATH = Path(__file__).resolve().parent.parent / "docs" / "configuration.md"

_BOUNDS = (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="))


def reference_markdown() -> str:
    """The configuration reference: one Markdown table per section, in the order of :class:`Config`."""
    rows = config.describe_fields()
    sections: dict[str, list[tuple[Any, ...]]] = {}
    for row in rows:
        path = row[0]
        sections.setdefault(path.split(".", 1)[0], []).append(row)
    out: list[str] = []
    for name, section_rows in sections.items():
        cls = _section_class(name)
        out.append(f"### {name}")
        out.append("")
        summary = _summary(cls)
        where = f"`{cls.__module__}.{cls.__qualname__}`"
        out.append(f"{summary} Declared in {where}." if summary else f"Declared in {where}.")
        out.append("")
        out.append("| key | default | unit | range | meaning |")
        out.append("|---|---|---|---|---|")
        for path, default, unit, doc, *_ in section_rows:
            meta = _metadata(path)
            out.append(f"| `{path}` | {_code(_value(default))} | {_text(unit)} | "
                       f"{_text(_range(meta, default))} | {_text(doc)} |")
        out.append("")
    return "\n".join(out).rstrip("\n") + "\n"


# --------------------------------------------------------------------------- lookups
def _section_class(name: str) -> type:
    return type(getattr(config.Config(), name))


def _metadata(path: str) -> Any:
    """The ``setting()`` metadata of the field at dotted ``path``."""
    cls: Any = config.Config
    meta: Any = {}
    for part in path.split("."):
        inst = cls()
        f = next(f for f in dataclasses.fields(cls) if f.name == part)
        meta = f.metadata
        cls = type(getattr(inst, part))
    return meta


def _summary(cls: type) -> str:
    doc = (cls.__doc__ or "").strip()
    if not doc or doc.startswith(cls.__name__ + "("):   # the dataclass's generated signature
        return ""
    first = doc.split("\n\n", 1)[0]
    return _text(" ".join(first.split()))


# --------------------------------------------------------------------------- formatting
def _value(v: Any) -> str:
    """A default as YAML would spell it (1.0 -> 1, None -> null, tuples as lists)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        text = repr(v)
        return text[:-2] if text.endswith(".0") else text
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return str(v)


def _range(meta: Any, default: Any) -> str:
    if not meta:
        return ""
    parts = []
    choices = meta.get("choices")
    if choices is not None:
        parts.append(" / ".join(_value(c) for c in choices))
    for key, word in _BOUNDS:
        b = meta.get(key)
        if b is not None:
            parts.append(f"{word} {_value(b)}")
    text = ", ".join(parts)
    if text and isinstance(default, tuple):
        text += " (each)"
    return text


def _code(text: str) -> str:
    return "`" + text.replace("|", "\\|") + "`" if text else ""


def _text(text: str) -> str:
    """Plain table-cell text: escape what Markdown would read as markup."""
    text = " ".join(str(text).split())
    text = text.replace("\\", "\\\\").replace("|", "\\|").replace("*", "\\*").replace("~", "\\~")
    return re.sub(r"<(?=[A-Za-z/!?])", "&lt;", text)


# --------------------------------------------------------------------------- the page
def splice(page: str, block: str) -> str:
    """``page`` with the text between the marker lines replaced by ``block``."""
    start, end = page.find(BEGIN), page.find(END)
    if start < 0 or end < start:
        raise ValueError(f"markers {BEGIN!r} / {END!r} not found in order")
    head = page[: start + len(BEGIN)]
    return head + "\n\n" + block + "\n" + page[end:]


def generated_block(page: str) -> str:
    """The text between the marker lines of ``page`` (as :func:`splice` writes it)."""
    start, end = page.find(BEGIN), page.find(END)
    if start < 0 or end < start:
        raise ValueError(f"markers {BEGIN!r} / {END!r} not found in order")
    inner = page[start + len(BEGIN): end]
    return inner[2:-1] if inner.startswith("\n\n") and inner.endswith("\n") else inner


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rtctrl.configdoc [--write | --check] [--path FILE]``; returns the exit code."""
    p = argparse.ArgumentParser(prog="python -m rtctrl.configdoc", description=__doc__.split("\n\n")[0])
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="rewrite the generated block of the page")
    mode.add_argument("--check", action="store_true", help="exit 1 when the page's block is out of date")
    p.add_argument("--path", type=Path, default=DOC_PATH, help=f"the page (default: {DOC_PATH})")
    args = p.parse_args(argv)
    block = reference_markdown()
    if not (args.write or args.check):
        sys.stdout.write(block)
        return 0
    page = args.path.read_text(encoding="utf-8")
    if args.check:
        if generated_block(page) == block:
            return 0
        print(f"{args.path}: configuration reference out of date; run: python -m rtctrl.configdoc --write",
              file=sys.stderr)
        return 1
    new = splice(page, block)
    if new != page:
        args.path.write_text(new, encoding="utf-8")
        print(f"rewrote the configuration reference in {args.path}")
    else:
        print(f"{args.path} is up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
