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


def short_line(prefix: str, text: str, report=None, *, tail: str = "", whole: str | None = None) -> str:
    """``prefix + text + tail`` on one line of at most LINE_WIDTH characters. A longer text loses, in turn:
    its file's folders, its asides (`` (...)``: a remedy, the training ranges; the last first), its last
    clauses (``; ...``), the end of its first; what was left out is marked `` …`` and the line says where
    the whole text is (``report``, else ``whole``), when there is room for it."""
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
    while not fits(text, " …") and (shorter := _without_last_aside(text)) != text:
        text = shorter
    while not fits(text, " …") and text.rfind("; ") > text.find(": "):  # never into the file's name
        text = text[: text.rfind("; ")]
    if not fits(text, " …"):  # one clause too long: cut at a word, leaving room to say where the rest is
        budget = LINE_WIDTH - len(prefix + tail + hint) - 2
        text = text[: text.rfind(" ", 0, budget) if " " in text[:budget] else budget].rstrip(" ;,:(")
    text += " …"
    return prefix + text + tail + (hint if fits(text, hint) else "")
