"""Provenance: every point file fgcloud writes says that fgcloud wrote it, with what.

Two marks, both set where an output is opened (``OutputSet.open``, so intermediate files of a
pipeline carry none):

- the LAS header's ``generating_software`` becomes ``fgcloud X.Y.Z`` (the input's value is the
  one header string replaced; the system identifier stays);
- one VLR, user id ``fgcloud``, record id 1, holding UTF-8 JSON::

      {"software": "fgcloud", "version": "0.1.0", "command": "fgcloud segment a.laz -o b.laz",
       "model": "fgnet-v0-multi-rf", "weights_sha256": "…",  # only when segment ran
       "forest_weight": 0.5,  # when the checkpoint's forest ran (0: --forest-weight 0 dropped it)
       "forest_gate": true,   # when its agreement gate weighed each tile (models.forest.gated_weight)
       "history": [ … the same keys for each earlier fgcloud step … ]}

  An input written by fgcloud has its fgcloud VLR replaced by the new one, the old steps kept in
  ``history`` (at most ``MAX_HISTORY``), so ``segment`` then ``filter`` still names the model.

Every other VLR and EVLR stays byte for byte, in order (``tests/io/test_integrity.py``).
"""

from __future__ import annotations

import contextlib
import contextvars
import copy
import dataclasses
import hashlib
import json
import os
import shlex
import struct
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import laspy
from laspy.vlrs.vlrlist import VLRList

from fgcloud import __version__
from fgcloud.io.layout import RawVlr

USER_ID = "fgcloud"
RECORD_ID = 1
MAX_HISTORY = 16
SOFTWARE = f"fgcloud {__version__}"
#: the stages of the run whose outputs are being opened (a segment stage names its model)
_STAGES: contextvars.ContextVar[tuple] = contextvars.ContextVar("fgcloud_stages", default=())
_COMMAND: contextvars.ContextVar[str | None] = contextvars.ContextVar("fgcloud_command", default=None)
_SHA_CACHE: dict[tuple[str, int, int], str] = {}


def set_command(argv: Sequence[str]) -> None:
    """The command line recorded in outputs (the CLI's argv); without it, ``sys.argv`` when fgcloud is
    the running program."""
    _COMMAND.set(shlex.join(["fgcloud", *argv]))


def use_command(line: str | None) -> None:
    """Record ``line`` as the command (a catalog's file job on a Dask worker: the client's command line)."""
    _COMMAND.set(line)


def command_line() -> str | None:
    if _COMMAND.get() is not None:
        return _COMMAND.get()
    if Path(sys.argv[0]).name == "fgcloud":
        return shlex.join(["fgcloud", *sys.argv[1:]])
    return None


@contextlib.contextmanager
def stages(running: Sequence[object]) -> Iterator[None]:
    """Within the block, outputs record the models of ``running`` (the pipeline's stages)."""
    token = _STAGES.set(tuple(running))
    try:
        yield
    finally:
        _STAGES.reset(token)


def sha256_of(path: str | os.PathLike) -> str:
    st = os.stat(path)
    key = (os.path.realpath(path), st.st_size, st.st_mtime_ns)
    if key not in _SHA_CACHE:
        digest = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
        _SHA_CACHE[key] = digest.hexdigest()
    return _SHA_CACHE[key]


def _models() -> dict:
    """The model and the weights' digest of the run's segment stage, if one ran."""
    for stage in _STAGES.get():
        if getattr(stage, "name", "") != "segment" or not getattr(stage, "weights", ""):
            continue
        # the name the user gave, or the shipped weights' name (their file is NAME.pt in the package)
        out = {"model": stage.run_opts.weights or Path(stage.weights).stem}
        with contextlib.suppress(OSError):
            out["weights_sha256"] = sha256_of(stage.weights)
        # the checkpoint forest's share as run (models.forest): 0 when --forest-weight 0 dropped it
        forest = getattr(getattr(stage, "_predictor", None), "forest", None)
        asked = getattr(stage.run_opts, "forest_weight", None)
        if forest is not None or asked == 0:
            out["forest_weight"] = float(forest.weight) if forest is not None else 0.0
        if forest is not None and getattr(forest, "gate", False) and 0 < forest.weight < 1:
            out["forest_gate"] = True  # the share rose on tiles where the two models disagreed (models.forest)
        return out
    return {}


def record(previous: dict | None = None) -> dict:
    """This run's provenance record (the JSON of the VLR), after the steps of ``previous``."""
    step = {"software": "fgcloud", "version": __version__, "command": command_line(), **_models()}
    step = {k: v for k, v in step.items() if v is not None}
    history = []
    if previous:
        history = list(previous.get("history") or [])[-(MAX_HISTORY - 1):]
        earlier = {k: v for k, v in previous.items() if k != "history"}
        if earlier != step:  # the same step twice (a pipeline's own intermediate) is one step
            history.append(earlier)
        history = history[-MAX_HISTORY:]
    return {**step, "history": history} if history else step


def parse(data: bytes) -> dict | None:
    """The record of an fgcloud VLR's payload; None if it is not JSON."""
    try:
        value = json.loads(data.rstrip(b"\0").decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def find(vlrs) -> dict | None:
    """The fgcloud record among laspy VLRs or raw VLRs (the last one), or None."""
    found = None
    for v in vlrs:
        if getattr(v, "user_id", "") == USER_ID and getattr(v, "record_id", None) == RECORD_ID:
            data = getattr(v, "data", None)
            if data is None:
                data = getattr(v, "record_data", b"")
            found = parse(bytes(data)) or found
    return found


def stamp(out):
    """``out`` (an ``OutputHeader``) with fgcloud's provenance: the generating software in its
    header bytes and laspy header, and its fgcloud VLR (replacing the input's)."""
    layout = out.layout
    mine = [i for i, v in enumerate(layout.vlrs) if v.user_id == USER_ID and v.record_id == RECORD_ID]
    previous = None
    for i in mine:
        previous = parse(layout.vlrs[i].data) or previous
    data = json.dumps(record(previous), sort_keys=True, separators=(",", ":")).encode()
    if len(data) > 0xFFFF:  # a VLR holds 65,535 bytes: drop the history rather than the step
        data = json.dumps({k: v for k, v in record(None).items()}, sort_keys=True, separators=(",", ":")).encode()
    kept = [v for i, v in enumerate(layout.vlrs) if i not in mine]
    vlrs = (*kept, RawVlr.new(USER_ID, RECORD_ID, "fgcloud provenance (JSON)", data))
    extra_vlr = layout.extra_vlr
    if extra_vlr is not None:  # its index among the VLRs that stay
        extra_vlr -= sum(1 for i in mine if i < extra_vlr)
    head = bytearray(layout.header)
    head[58:90] = SOFTWARE.encode("ascii")[:32].ljust(32, b"\0")
    struct.pack_into("<I", head, 100, len(vlrs))
    layout = dataclasses.replace(layout, header=bytes(head), vlrs=vlrs, extra_vlr=extra_vlr)
    header = copy.copy(out.header)
    header.generating_software = SOFTWARE
    # laspy's list too (a copy: the input's header is not touched): what a PLY output reads it from
    header._vlrs = VLRList([v for v in out.header.vlrs if not (v.user_id == USER_ID and v.record_id == RECORD_ID)]
                           + [laspy.VLR(USER_ID, RECORD_ID, "fgcloud provenance (JSON)", data)])
    return type(out)(layout, header, out.added)
