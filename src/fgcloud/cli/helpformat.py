"""How ``fgcloud CMD --help`` reads on a terminal of 80 columns (click's plain layout, set up by ``install``)."""

from __future__ import annotations

import typer
import typer.core


def _no_mid_word_breaks() -> None:
    """Help text wraps at spaces only: click's wrapper breaks at hyphens by default, which cuts model names
    (``fgnet-v0-ign-|dtm``) and options (``--min-|confidence``) across lines."""
    from typer._click import _textwrap

    class Wrapper(_textwrap.TextWrapper):
        def __init__(self, *args, **kwargs) -> None:
            kwargs.update(break_on_hyphens=False, break_long_words=False)
            super().__init__(*args, **kwargs)

    _textwrap.TextWrapper = Wrapper


#: the width of an example line in help (click indents it by 2, in at most 78 columns)
EXAMPLE_WIDTH = 76


def fit_examples(text: str, width: int = EXAMPLE_WIDTH) -> str:
    """The examples of a help text (its ``\\b`` blocks, which click never rewraps) fitted to ``width``: a line too
    wide gets its ``# comment`` on a line of its own above it, and its command cut at spaces with shell
    continuations (`` \\``), so that a comment is never pushed past the edge or wrapped under the command."""
    paragraphs = []
    for para in text.split("\n\n"):
        lines = para.split("\n")
        if lines[0].strip() != "\b":
            paragraphs.append(para)
            continue
        fitted = lines[:1]
        # one style per block: when a comment has to move above its command, all of them do
        above = any(len(line) > width and " # " in line for line in lines[1:])
        for line in lines[1:]:
            command, sep, comment = line.partition(" # ")
            if len(line) <= width and not (above and sep):
                fitted.append(line)
                continue
            indent = line[: len(line) - len(line.lstrip())]
            if sep:
                fitted.append(f"{indent}# {comment.strip()}")
            fitted += _continued(command.strip(), width, indent)
        paragraphs.append("\n".join(fitted))
    return "\n\n".join(paragraphs)


def _continued(command: str, width: int, indent: str) -> list[str]:
    """A shell command cut at spaces into lines of at most ``width``, each but the last ending in `` \\``;
    a line breaks before an option or a pipe where it can, so that an option stays beside its value."""
    lines: list[str] = []
    words: list[str] = []
    lead = indent
    for word in command.split(" "):
        if words and len(lead + " ".join([*words, word])) + 2 > width:
            cut = max((k for k, w in enumerate(words) if k and (w.startswith("-") or w == "|")), default=len(words))
            lines.append(lead + " ".join(words[:cut]) + " \\")
            words, lead = words[cut:], indent + "    "
        words.append(word)
    return lines + [lead + " ".join(words)]


def _fitted_examples(format_help):
    def wrapper(self, ctx, formatter):
        if self.help:
            self.help = fit_examples(self.help)
        return format_help(self, ctx, formatter)

    wrapper.fits_examples = True
    return wrapper


def install() -> None:
    """Help wraps at spaces only, and examples fit, for every command of the process (once)."""
    if getattr(typer.core.TyperCommand.format_help, "fits_examples", False):
        return
    _no_mid_word_breaks()
    typer.core.TyperCommand.format_help = _fitted_examples(typer.core.TyperCommand.format_help)
