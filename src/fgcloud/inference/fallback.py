"""When the collapse guard finds a file's labels implausible, label it again (docs/model-selection.md, "P").

The guard (``inference.plausibility``) compares the labels with the cloud's own evidence (its DTM, its returns).
With a checkpoint that holds a forest and reads the DTM (the shipped default), the first pass over the tiles
tallies that evidence as it goes (``Predictor.tally``: no extra pass). When the labels fail, the file is labelled
again down a fixed ladder, and the first labels the guard passes are kept:

1. the network reading no intensity, the forest as before (``Forest.network_without``): a sensor whose
   intensities are unlike any in training (IGN's dense tiles: vegetation as bright as ground; a network that
   never saw France called it roof, and read without intensity scored 0.82 where it scored 0.48);
2. the forest alone (its weight 1: the network is not run);
3. the forest alone reading no intensity (``Forest.forest_without``; docs/model-selection.md, "L3"): a network
   that misreads a sensor's vegetation with or without intensity, beside a forest that reads the same bright
   vegetation (both were trained with intensity dropped on some crops).

When none passes, the first labels stay and the guard warns as before; a rung that fails with an input error
(a network whose output is not finite) counts as failed. Only a file that fails pays for the extra passes. The
ladder reads no label and no file name, only the guard's verdicts. The verdict is taken before ``--bridges``'
deck rule (which only turns building into bridge); the report's ``plausibility`` is the guard's on what is
written.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TypeVar

T = TypeVar("T")

#: each rung: its name, what it changes in the checkpoint's forest (``models.forest.Forest``), and whether it
#: would change anything (a forest whose network already reads no intensity skips the first rung)
LADDER: tuple[tuple[str, Callable, Callable], ...] = (
    ("the network without intensity", lambda f: replace(f, network_without=("intensity",)),
     lambda f: "intensity" not in f.network_without),
    ("the forest alone", lambda f: replace(f, weight=1.0), lambda f: True),
    ("the forest alone reading no intensity", lambda f: replace(f, weight=1.0, forest_without=("intensity",)),
     lambda f: "intensity" not in f.forest_without),
)


def can_fall_back(predictor) -> bool:
    """The ladder needs a forest beside a network that runs (``--forest-weight 1`` is the ladder's last rung
    already) and the model's DTM (the guard's evidence, tallied as the tiles run)."""
    return predictor.forest is not None and not predictor.forest_alone and predictor.dtm is not None


def label_with_fallback(predictor, label: Callable[[str], T], enabled: bool = True) -> tuple[T, dict | None]:
    """``label(suffix)`` runs the tiles through ``predictor`` and returns what it wrote (columns named with
    ``suffix``: "" the first time). Returns what to keep and, when the first labels failed the guard, what the
    ladder did: ``{"failed": [...], "tried": [{"labels", "plausible", "failed"}, ...], "kept": name or None}``
    (None: the first labels stay)."""
    from fgcloud.errors import InputError
    from fgcloud.inference.plausibility import Tally, judge

    if not (enabled and can_fall_back(predictor)):
        return label(""), None
    names = tuple(predictor.class_map.names)
    predictor.tally = tally = Tally(names)
    try:
        first = label("")
    finally:
        predictor.tally = None
    verdict = judge(tally)
    if verdict["plausible"]:
        return first, None
    report: dict = {"failed": verdict["failed"], "tried": [], "kept": None}
    original, first_gate = predictor.forest, list(predictor.gate_weights)
    try:
        for i, (name, change, applies) in enumerate(LADDER):
            if not applies(original):
                continue
            predictor.forest = change(original)
            predictor.tally = tally = Tally(names)
            predictor.gate_weights.clear()  # the report's gate figures are those of the labels kept
            try:
                out = label(f"_fallback{i + 1}")
            except InputError as exc:  # e.g. a network whose output is not finite on this rung: the next one
                report["tried"].append({"labels": name, "plausible": False, "failed": [str(exc)]})
                continue
            v = judge(tally)
            report["tried"].append({"labels": name, "plausible": v["plausible"], "failed": v["failed"]})
            if v["plausible"]:
                report["kept"] = name
                return out, report
    finally:
        predictor.forest = original
        predictor.tally = None
    predictor.gate_weights[:] = first_gate
    return first, report


def warning_of(report: dict | None) -> str | None:
    """One line for stderr when the ladder kept other labels than the first."""
    if not report or report["kept"] is None:
        return None
    return (f"labelled again with {report['kept']} (the collapse guard failed the first labels: "
            f"{report['failed'][0]}); --no-fallback keeps the first labels")
