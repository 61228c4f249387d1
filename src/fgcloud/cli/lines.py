"""One-line messages: an OSError as ``path: cause``, a long warning shortened to one line a terminal shows whole."""

from __future__ import annotations

import os
import re
from pathlib import Path

#: the temporary files an output is written to before it is moved onto its name (io/writer.py, the catalog
#: manifest, export): an error there is an error writing the output
_PART_FILE = re.compile(r"^\..+\.part$")


def os_error_line(exc: OSError, targets: tuple[str, ...] = ()) -> str:
    """``path: cause`` for an OSError (disk full, read-only folder, permission), on one line. A temporary
    file's name is replaced by the output it stands for (one of ``targets`` in its folder)."""
    import errno as errno_names

    cause = exc.strerror or str(exc) or type(exc).__name__
    code = errno_names.errorcode.get(exc.errno or 0)
    cause = f"{cause} ({code})" if code else cause
    if not exc.filename:
        return cause
    name = Path(os.fsdecode(exc.filename))
    if _PART_FILE.match(name.name):
        folder = name.absolute().parent
        target = next((t for t in targets if t != "-" and Path(t).absolute().parent == folder), None)
        return (f"{target}: cannot write it: {cause}" if target else
                f"{folder}: cannot write an output in this folder: {cause}")
    return f"{exc.filename}: {cause}"


#: the longest warning or error line: what a terminal shows whole (the details go to --report)
LINE_WIDTH = 160


def _without_last_aside(text: str) -> str:
    """``text`` less its last top-level `` (...)``, or ``text`` when it has none."""
    depth, start, last = 0, None, None
    for i, ch in enumerate(text):
        if ch == "(":
            if depth == 0:
                start = i
            depth += 1
        elif ch == ")" and depth:
            depth -= 1
            if depth == 0 and start:
                last = (start, i + 1)
    if last is None:
        return text
    a, b = last
    return (text[:a].rstrip() + text[b:]).strip()


def _without_asides(text: str) -> str:
    while (shorter := _without_last_aside(text)) != text:
        text = shorter
    return text


def short_line(prefix: str, text: str, report=None, *, tail: str = "", whole: str | None = None) -> str:
    """``prefix + text + tail`` on one line of at most LINE_WIDTH characters. A longer text loses its file's
    folders; then, when its leading clauses (the figures) and the last (what to do) fit without what is between
    them (the asides `` (...)`` of the first, the lead-in of the last, if need be), that; else, in turn, its
    asides (the last first), its last clauses (``; ...``), the end of its first (at a comma). What was left out is marked `` …`` and the line says where the whole text is (``report``, else
    ``whole``), when there is room for it."""
    text = " ".join(text.split())  # one line, whatever the message held

    def fits(body: str, extra: str = "") -> bool:
        return len(prefix + body + tail + extra) <= LINE_WIDTH

    if fits(text):
        return prefix + text + tail
    head, sep, rest = text.partition(": ")
    if sep and "/" in head and " " not in head:  # "/long/path/file.laz: ..." -> "file.laz: ..."
        text = f"{Path(head).name}: {rest}"
        if fits(text):
            return prefix + text + tail
    hint = f" (whole in {Path(report).name})" if report is not None else f" (whole: {whole or '--report FILE'})"
    clauses = text.split("; ")
    if len(clauses) >= 2 and clauses[0].find(": ") < len(clauses[0]):
        # what is wrong and what to do: the first clause and the last (the remedy), less their asides if need be
        last = clauses[-1]
        remedy = last.split(": ", 1)[-1]  # "labels may be poor: try --weights X" -> "try --weights X"
        ends = (last, _without_asides(last), remedy, _without_asides(remedy))
        # every figure (the leading clauses) and the remedy, when they fit; else the figures come first, below
        heads = ("; ".join(clauses[:-1]), "; ".join(_without_asides(c) for c in clauses[:-1]))
        for a, b in [(a, b) for a in heads for b in ends]:
            body = f"{a} … {b}"
            if fits(body):
                return prefix + body + tail + (hint if fits(body, hint) else "")
    while not fits(text, " …") and (shorter := _without_last_aside(text)) != text:
        text = shorter
    while not fits(text, " …") and text.rfind("; ") > text.find(": "):  # never into the file's name
        text = text[: text.rfind("; ")]
    if not fits(text, " …"):  # one clause too long: cut at a comma (else a word), leaving room for the hint
        budget = LINE_WIDTH - len(prefix + tail + hint) - 2
        comma = text.rfind(", ", 0, budget)
        cut = comma if comma > budget // 2 else (text.rfind(" ", 0, budget) if " " in text[:budget] else budget)
        text = text[:cut].rstrip(" ;,:(")
    text += " …"
    return prefix + text + tail + (hint if fits(text, hint) else "")
