"""Where the network runs: ``torch`` (the model code, eager or ``torch.compile``d) or ``onnx``
(an exported graph on onnxruntime: the CPU execution provider, or CUDA when onnxruntime has it
and a GPU is visible).

``load_network`` reads ``--weights`` (a checkpoint, a shipped model's name, or an ``.onnx`` file
written by ``fgcloud export``) and returns what ``Predictor`` runs: an ``FGNet`` or an
``OnnxNetwork``, with the class map and the stored inputs (SMRF parameters, training domain).
A checkpoint ``NAME.pt`` on ``--backend onnx`` runs ``NAME.onnx`` beside it when that was exported from
the checkpoint's exact bytes (the shipped model has one in the package); otherwise it is exported in
memory first (about 20 s here, said on stderr).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from fgcloud.classes import ClassMap
from fgcloud.errors import InputError, OptionError, OutputError

BACKENDS = ("auto", "torch", "onnx")
#: ONNX files are parsed before onnxruntime sees them: more than this is not an fgcloud export
MAX_ONNX_BYTES = 512 << 20


def onnxruntime():
    """The onnxruntime module, or a one-line error naming the extra that installs it.

    Importing it writes its telemetry's session file ``.ses`` into the temporary folder, and leaves it there
    (onnxruntime 1.32; no session option turns it off): the import runs with ``TMPDIR`` on a folder of its
    own, removed after it.
    """
    if sys.modules.get("onnxruntime") is not None:
        return sys.modules["onnxruntime"]
    import os
    import shutil
    import tempfile

    scratch = tempfile.mkdtemp(prefix="fgcloud-ort-")
    saved = os.environ.get("TMPDIR")
    os.environ["TMPDIR"] = scratch
    try:
        import onnxruntime as ort
    except ImportError:
        raise OptionError("--backend onnx needs onnxruntime: pip install 'fgcloud[onnx]'") from None
    finally:
        if saved is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = saved
        shutil.rmtree(scratch, ignore_errors=True)
    return ort


def is_onnx(weights: str) -> bool:
    return str(weights).lower().endswith(".onnx")


class OnnxNetwork:
    """An exported FG-Net on an onnxruntime session: ``logits(prepared)`` -> (N0, C) float32.

    ``cfg`` is the stored model config (what ``Predictor`` reads: stages, k, ratio, feature set, classes).
    """

    backend = "onnx"

    def __init__(self, session, meta: dict, source: str) -> None:
        from fgcloud.models.fgnet import FGNetConfig

        self.session = session
        self.meta = meta
        self.source = source
        try:
            self.cfg = FGNetConfig.from_dict(meta["config"])
        except Exception as exc:
            raise InputError(f"{source}: the stored model config is not valid ({str(exc)[:200]})") from None
        self.providers = session.get_providers()
        from fgcloud.models.export import input_names

        inputs, outputs = [i.name for i in session.get_inputs()], [o.name for o in session.get_outputs()]
        if inputs != input_names(self.cfg.stages) or outputs != ["logits"]:
            raise InputError(f"{source}: its graph's inputs and outputs are not those of an fgcloud export of a "
                             f"{self.cfg.stages}-stage model (inputs {', '.join(inputs)[:120]}; outputs {', '.join(outputs)})")

    def logits(self, prepared) -> np.ndarray:
        """(N0, C) float32 logits of a prepared tile; a graph that fails or returns anything else is an error."""
        from fgcloud.models.export import flat_inputs
        from fgcloud.signals import interruptible

        options = onnxruntime().RunOptions()
        try:
            # on its own thread, so that a stop signal is handled during a long run (a crafted Loop of 10^15
            # iterations) and ends it through the terminate flag
            out = interruptible(self.session.run, ["logits"], flat_inputs(prepared, self.cfg.stages), options,
                                stop=lambda: setattr(options, "terminate", True))[0]
        except Exception as exc:
            message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(f"{self.source}: the graph failed on a tile of {prepared.n_points} points "
                             f"({message[:200]})") from None
        want = (prepared.n_points, self.cfg.num_classes)
        if not isinstance(out, np.ndarray) or out.dtype != np.float32 or out.shape != want:
            got = f"{out.dtype} {out.shape}" if isinstance(out, np.ndarray) else type(out).__name__
            raise InputError(f"{self.source}: the graph returned {got} logits for a tile of {want[0]} points "
                             f"(expected float32 {want})")
        if not np.isfinite(out).all():
            raise InputError(f"{self.source}: the graph returned non-finite logits on a tile of {want[0]} points")
        return out

    def eval(self) -> OnnxNetwork:
        return self


def read_onnx(path: str | Path) -> tuple[bytes, dict]:
    """An fgcloud ONNX export's bytes and stored metadata; one-line errors for anything else.

    Refused: a file that is not ONNX, one without fgcloud's metadata, and one whose tensors live in
    external files (an exported model holds its weights inside; external data could point anywhere).
    """
    import onnx

    from fgcloud.models.export import EXPORT_FORMAT, META_KEY

    p = Path(path)
    if not p.exists():
        raise InputError(f"{path}: no such weights file")
    if not p.is_file():
        raise InputError(f"{path}: not a regular file")
    if p.stat().st_size > MAX_ONNX_BYTES:
        raise InputError(f"{path}: {p.stat().st_size} bytes: too large for an fgcloud ONNX export")
    data = p.read_bytes()
    if not data:
        raise InputError(f"{path}: empty file")
    try:
        proto = onnx.load_model_from_string(data)
    except Exception as exc:
        raise InputError(f"{path}: not a readable ONNX file ({type(exc).__name__})") from None
    if any(_external(t) for t in _tensors(proto)):
        raise InputError(f"{path}: refused: some of its tensors are stored in external files (fgcloud exports hold "
                         "their weights inside the .onnx; an external path can point at any file)")
    props = {m.key: m.value for m in proto.metadata_props}
    try:
        meta = json.loads(props[META_KEY])
    except (KeyError, ValueError, RecursionError):
        raise InputError(f"{path}: not an fgcloud export (no readable {META_KEY!r} metadata; write one with "
                         "fgcloud export)") from None
    if not isinstance(meta, dict) or meta.get("format") != EXPORT_FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise InputError(f"{path}: not an fgcloud export (format {found!r}, expected {EXPORT_FORMAT!r})")
    for key, kind in (("config", dict), ("class_map", dict), ("inputs", dict)):
        if not isinstance(meta.get(key), kind):
            raise InputError(f"{path}: not an fgcloud export (no {key!r} table in its metadata)")
    return data, meta


def _tensors(proto):
    """Every tensor of an ONNX model: initializers, sparse initializers, node attributes, in every
    subgraph (If / Loop / Scan bodies) and every local function."""
    def graph(g):
        yield from g.initializer
        for sparse in g.sparse_initializer:
            yield sparse.values
            yield sparse.indices
        yield from nodes(g.node)

    def nodes(items):
        for node in items:
            for attr in node.attribute:
                if attr.HasField("t"):
                    yield attr.t
                yield from attr.tensors
                for sparse in [attr.sparse_tensor, *attr.sparse_tensors]:
                    yield sparse.values
                    yield sparse.indices
                if attr.HasField("g"):
                    yield from graph(attr.g)
                for sub in attr.graphs:
                    yield from graph(sub)

    yield from graph(proto.graph)
    for function in proto.functions:
        yield from nodes(function.node)


def _external(tensor) -> bool:
    import onnx

    return tensor.data_location == onnx.TensorProto.EXTERNAL or len(tensor.external_data) > 0


def onnx_session(model: bytes, device: str, threads: int = 0, source: str = "model"):
    """An onnxruntime session on ``device`` (cuda: the CUDA execution provider, which must be installed)."""
    ort = onnxruntime()
    options = ort.SessionOptions()
    options.log_severity_level = 4  # onnxruntime's own log lines are not the user's business: errors come as one line
    if threads:
        options.intra_op_num_threads = threads
    providers = ["CPUExecutionProvider"]
    if device == "cuda":
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            raise OptionError("--backend onnx --device cuda: this onnxruntime has no CUDA execution provider "
                              "(pip install onnxruntime-gpu, or use --device cpu)")
        providers.insert(0, "CUDAExecutionProvider")
    try:
        return ort.InferenceSession(model, options, providers=providers)
    except Exception as exc:
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{source}: onnxruntime cannot load it ({message[:200]})") from None


def resolve_backend(backend: str, weights: str) -> str:
    """``auto``: onnx for an .onnx file, torch for a checkpoint (measured faster on the CPU: docs/export.md)."""
    if backend not in BACKENDS:
        raise OptionError(f"--backend must be {', '.join(BACKENDS)} (got {backend!r})")
    if is_onnx(weights):
        if backend == "torch":
            raise OptionError(f"--weights {weights}: an ONNX file runs on --backend onnx (or auto), not torch")
        return "onnx"
    return "torch" if backend == "auto" else backend


def sha256(path: str | Path) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _export_beside(weights: str) -> str | None:
    """``NAME.onnx`` beside the checkpoint ``NAME.pt`` when it was exported from these exact bytes (its
    metadata's ``weights_sha256``), else None: ``--backend onnx`` then skips the export (the shipped model
    has one in the package)."""
    import onnx

    from fgcloud.models.export import META_KEY

    candidate = Path(weights).with_suffix(".onnx")
    if not candidate.is_file() or not Path(weights).is_file():
        return None
    try:
        props = {m.key: m.value for m in onnx.load(str(candidate), load_external_data=False).metadata_props}
        meta = json.loads(props[META_KEY])
    except Exception:  # not one of ours: the checkpoint is exported as it would be without it
        return None
    return str(candidate) if isinstance(meta, dict) and meta.get("weights_sha256") == sha256(weights) else None


def load_network(weights: str, device: str, backend: str = "auto", threads: int = 0):
    """(network, class map, stored state) for ``Predictor``: an ``FGNet`` (torch) or an ``OnnxNetwork``."""
    from fgcloud.models.weights import load_model

    backend = resolve_backend(backend, weights)
    if backend == "torch":
        return load_model(weights, device)
    beside = _export_beside(weights) if not is_onnx(weights) else None
    if is_onnx(weights) or beside is not None:
        data, meta = read_onnx(beside or weights)
    else:
        onnxruntime()  # before a 20 s export
        from fgcloud.models.export import export_onnx_bytes, metadata

        model, _, state = load_model(weights, "cpu")
        t = time.perf_counter()
        print(f"fgcloud: exporting {Path(weights).name} to ONNX for --backend onnx (about 20 s; fgcloud export "
              "once and pass the .onnx with --weights to skip this)", file=sys.stderr)
        meta = metadata(model, state, Path(weights).name, sha256(weights))
        data = export_onnx_bytes(model, meta)
        meta["export_s"] = time.perf_counter() - t
    if meta.get("forest") is not None:  # the checkpoint's forest, carried in the export (models.export.metadata)
        from fgcloud.models.forest import table_from_json

        meta = {**meta, "forest": table_from_json(meta["forest"], str(weights))}
    network = OnnxNetwork(onnx_session(data, device, threads, str(weights)), meta, str(weights))
    try:
        class_map = ClassMap.from_dict(meta["class_map"])
    except Exception as exc:
        raise InputError(f"{weights}: the stored class map is not valid ({str(exc)[:200]})") from None
    if len(class_map.names) != network.cfg.num_classes:
        raise InputError(f"{weights}: the class map has {len(class_map.names)} classes, the model "
                         f"{network.cfg.num_classes}")
    return network, class_map, meta


#: ``fgcloud export`` output suffixes per format
EXPORT_SUFFIXES = {"onnx": (".onnx",), "torchscript": (".pt", ".ts", ".torchscript")}


def export_model(weights: str, fmt: str, dest: str, force: bool = False) -> dict:
    """Write the checkpoint ``weights`` as ``fmt`` (onnx | torchscript) to ``dest``, atomically.

    Returns what was written (format, file, bytes, seconds, metadata). The graph is
    ``fgcloud.models.export.TileNetwork``: one prepared tile of any size -> per-point logits.
    """
    import os

    from fgcloud.io.writer import _umask, check_target
    from fgcloud.models.export import export_onnx_bytes, export_torchscript_bytes, metadata
    from fgcloud.models.weights import load_model
    from fgcloud.signals import temp_file

    if fmt not in EXPORT_SUFFIXES:
        raise OptionError(f"--format must be {' or '.join(EXPORT_SUFFIXES)} (got {fmt!r})")
    if dest == "-":
        raise OptionError("-o -: an export is a binary model file; give a file name")
    if not str(dest).lower().endswith(EXPORT_SUFFIXES[fmt]):
        raise OptionError(f"-o {dest}: an export to {fmt} is named *{' or *'.join(EXPORT_SUFFIXES[fmt])}")
    if is_onnx(weights):
        raise OptionError(f"--weights {weights}: already an ONNX export; export reads a checkpoint (.pt)")
    target = Path(dest)
    if target.exists() and Path(weights).exists() and os.path.samefile(target, weights):
        raise OutputError(f"-o {dest}: refusing to overwrite the weights it is exported from")
    check_target(dest, [], force, what="-o")
    if fmt == "onnx":
        onnxruntime()  # the extra that brings onnx and onnxscript too
    model, _, state = load_model(weights, "cpu")
    meta = metadata(model, state, Path(weights).name, sha256(weights))
    t = time.perf_counter()
    data = export_onnx_bytes(model, meta) if fmt == "onnx" else export_torchscript_bytes(model, meta)
    seconds = time.perf_counter() - t
    with temp_file(target.parent, f".{target.name}.") as (fd, tmp):  # removed if the export fails or is stopped
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_umask())  # as any new file, not mkstemp's 0600
        os.replace(tmp, target)
    return {"format": fmt, "file": str(target), "bytes": len(data), "seconds": seconds, "metadata": meta}
