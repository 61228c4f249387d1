"""One inference path for ``segment``, ``evaluate`` and training-time validation.

``Predictor`` wraps a model and its metadata (class map, tile and prepare settings). For one
tile it prepares the network input from core + halo points (halo points are context only), runs
the network under ``torch.inference_mode()`` (autocast on CUDA), and returns class
probabilities for the core points alone. ``predict_tiles`` streams a ``TiledCloud`` through it
with a bounded prefetch queue: worker threads prepare tile k+1.. while the network runs tile k.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from fgcloud.classes import DEFAULT_CLASS_MAP, ClassMap  # noqa: F401 - re-exported
from fgcloud.errors import InputError, OptionError
from fgcloud.models.inputs import Prepared, intensity_scale, prepare
from fgcloud.tiling.tiled import Tile


def resolve_device(name: str) -> str:
    """``auto`` -> cuda when available, else cpu; ``cuda`` without a GPU is an error."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise OptionError("--device cuda: no CUDA device is available (use --device cpu or auto)")
    if name not in ("cpu", "cuda"):
        raise OptionError(f"--device must be auto, cpu or cuda (got {name!r})")
    return name


@dataclass
class Predictor:
    model: object  # FGNet
    class_map: ClassMap
    device: str = "cpu"
    seed: int = 0
    timings: dict = field(default_factory=lambda: {"prepare": 0.0, "network": 0.0})
    #: the file's intensity scale (``models.inputs.intensity_scale`` of its histogram) for feature set v2
    intensity_scale: float | None = None
    #: run consecutive tiles as one batch up to this many points (0: one tile at a time); what a
    #: GPU wants (``default_batch_points``), and the same probabilities as tile by tile
    batch_points: int = 0
    #: (device type, dtype name) for torch.autocast, None for float32, "auto": float16 on CUDA only
    autocast: tuple[str, str] | None | str = "auto"
    #: the cloud's DTM (``fgcloud.ground.Dtm``), for feature sets that use the height above it
    dtm: object | None = None
    #: the SMRF parameters the model was trained with (``GroundConfig.to_dict()``; {} = defaults)
    ground: dict = field(default_factory=dict)
    #: the input file(s) the tiles come from, for error messages (set by ``attach``)
    source: str = "the input"
    #: the checkpoint's forest (``models.forest.Forest``): each point's probabilities are then the mean of the
    #: network's and the forest's (the forest's share ``forest.weight``), None for the network alone
    forest: object | None = None
    #: (points, the forest's share) of each tile the agreement gate weighed (``forest.gate``), for the report
    gate_weights: list = field(default_factory=list)
    #: when set (``inference.plausibility.Tally``), every tile's labels and evidence are counted as it runs, for
    #: the collapse guard's fallback (``inference.fallback``)
    tally: object | None = None
    #: the checkpoint's training ranges (``inputs.domain``: density, intensity, returns), for ``sparse_forest``
    domain: dict = field(default_factory=dict)
    #: rule R (docs/model-selection.md): a cloud sparser than half the lowest density the network trained on is
    #: labelled by the forest alone (segment and evaluate set it when --forest-weight is not given)
    sparse_forest: bool = False
    #: what ``attach`` found for rule R on the attached cloud: None, or {"density", "trained_from"} when the forest
    #: alone labels it
    sparse: dict | None = None

    def __post_init__(self) -> None:
        self.forest_as_given = self.forest  # rule R changes ``forest`` per cloud and starts from this each time

    def attach(self, tiled, progress=None) -> float:
        """Take a decoded cloud's per-cloud inputs: its intensity scale, its DTM when the model's features use
        one, and (``sparse_forest``) the forest alone for a cloud sparser than the network has seen. Returns
        the seconds the DTM took."""
        self.intensity_scale = intensity_scale(histogram=tiled.intensity_histogram)  # of every decoded point
        self.source = ", ".join(c.name for c in tiled.clouds)
        if self.sparse_forest:
            self.forest, self.sparse = self.forest_as_given, None
            lowest = (self.domain.get("density") or [0.0])[0]
            if self.forest is not None and 0.0 < self.forest.weight < 1.0 and tiled.n_points:
                density = tiled.surface_density()
                if density < lowest / 2:  # the domain check's own bound: "outside the model's training data"
                    from dataclasses import replace

                    self.forest = replace(self.forest, weight=1.0)
                    self.sparse = {"density": density, "trained_from": lowest}
        self.dtm = None
        if not self.needs_dtm:
            return 0.0
        from fgcloud.ground.dtm import GroundConfig
        from fgcloud.ground.stage import cloud_dtm

        t = time.perf_counter()
        self.dtm = cloud_dtm(tiled, GroundConfig(**self.ground), progress)
        return time.perf_counter() - t

    def cloud_dtm(self, tiled):
        """The attached cloud's DTM: the model's own, or (a model without a DTM input) one made with the model's
        ground parameters, for what reads heights after the network (the collapse guard, the deck rule)."""
        if self.dtm is not None:
            return self.dtm
        from fgcloud.ground.dtm import GroundConfig
        from fgcloud.ground.stage import cloud_dtm

        return cloud_dtm(tiled, GroundConfig(**self.ground))

    @property
    def backend(self) -> str:
        """``torch`` (an FGNet) or ``onnx`` (an ``inference.backends.OnnxNetwork``)."""
        return getattr(self.model, "backend", "torch")

    @property
    def needs_dtm(self) -> bool:
        from fgcloud.models.inputs import DTM_FEATURE_SETS

        return self.model.cfg.feature_set in DTM_FEATURE_SETS

    def prepare_tile(self, core: np.ndarray, halo: np.ndarray) -> tuple[Prepared, int]:
        cfg = self.model.cfg
        block = np.concatenate([core, halo])
        t = time.perf_counter()
        hag = None
        if self.needs_dtm:
            if self.dtm is None:
                raise OptionError("internal error: the model needs the cloud's DTM and none was given")
            hag = self.dtm.height(block["x"], block["y"], block["z"])
        prepared = prepare(block, cfg.stages, cfg.k, cfg.ratio, seed=self.seed, feature_set=cfg.feature_set,
                           scale=self.intensity_scale, hag=hag)
        if self.tally is not None and hag is not None:
            from fgcloud.ground.stage import last_return

            prepared.core_evidence = (hag[: len(core)], last_return(core))
        self.timings["prepare"] += time.perf_counter() - t
        if self.forest is not None:  # here, in the preparing thread: beside the network's run of the tile before
            t = time.perf_counter()
            features = prepared.features[: len(core)]
            if "intensity" in self.forest.forest_without:  # the ladder's last rung (inference.fallback)
                from fgcloud.models.inputs import INTENSITY_COLUMN

                features = features.copy()
                features[:, INTENSITY_COLUMN] = 0.0
            prepared.forest_probs = self.forest.predict_proba(features)
            self.timings["forest"] = self.timings.get("forest", 0.0) + time.perf_counter() - t
            if "intensity" in self.forest.network_without:  # as training's intensity dropout gives it the tile
                from fgcloud.models.inputs import INTENSITY_COLUMN

                prepared.features[:, INTENSITY_COLUMN] = 0.0
        return prepared, len(core)

    def gate_report(self) -> dict:
        """What the agreement gate did over the tiles run so far: the tiles it weighed, those where the forest's
        share rose above its weight (the two models disagreed), and the mean share over the points."""
        if self.forest is None or not (self.forest.gate and 0.0 < self.forest.weight < 1.0):
            return {"gate": False}  # as _blend: at a share of 0 or 1 the gate has nothing to weigh
        points = sum(n for n, _ in self.gate_weights)
        raised = [(n, w) for n, w in self.gate_weights if w > self.forest.weight]
        return {"gate": True, "tiles": len(self.gate_weights), "tiles_raised": len(raised),
                "points_raised": sum(n for n, _ in raised),
                "mean_weight": (sum(n * w for n, w in self.gate_weights) / points) if points else self.forest.weight}

    @property
    def forest_alone(self) -> bool:
        """The forest's weight is 1: the network's probabilities would count for nothing, so it is not run."""
        return self.forest is not None and self.forest.weight >= 1.0

    def _blend(self, probs: np.ndarray, prepared: Prepared) -> np.ndarray:
        """The network's probabilities, averaged with the forest's when there is one (and counted by ``tally``)."""
        out = self._mix(probs, prepared)
        evidence = getattr(prepared, "core_evidence", None)
        if self.tally is not None and evidence is not None:
            self.tally.add(out.argmax(axis=1), evidence[0][: len(out)], evidence[1][: len(out)])
        return out

    def _mix(self, probs: np.ndarray, prepared: Prepared) -> np.ndarray:
        fp = getattr(prepared, "forest_probs", None)
        if fp is None or self.forest is None:
            return probs
        fp = fp[: len(probs)]
        w = self.forest.weight
        if self.forest.gate and 0.0 < w < 1.0:
            from fgcloud.models.forest import gated_weight

            w = gated_weight(probs, fp, w)
            self.gate_weights.append((len(probs), w))
        w = np.float32(w)
        return (np.float32(1.0) - w) * probs + w * fp

    def run(self, prepared: Prepared, n_core: int) -> np.ndarray:
        """Class probabilities of the first ``n_core`` points. (n_core, C) float32."""
        import torch

        from fgcloud.models.inputs import to_tensors

        if prepared.n_points == 0:
            return np.zeros((0, self.model.cfg.num_classes), dtype=np.float32)
        if self.forest_alone:
            return self._blend(np.zeros((n_core, self.model.cfg.num_classes), np.float32), prepared)
        t = time.perf_counter()
        if self.backend == "onnx":
            probs = _softmax(self.model.logits(prepared)[:n_core])
            self.timings["network"] += time.perf_counter() - t
            return self._blend(probs, prepared)
        batch = to_tensors(prepared, self.device)
        with torch.inference_mode():
            probs = torch.softmax(self._checked(self._logits(batch))[:n_core].float(), dim=1).cpu().numpy()
        self.timings["network"] += time.perf_counter() - t
        return self._blend(probs, prepared)

    def _logits(self, batch: dict):
        """The fused logits of a forward pass, under ``autocast`` when set (float16 on CUDA).

        If reduced precision overflows (a non-finite logit), the pass is run again in float32 and
        counted in ``timings["autocast_fallbacks"]``: a tile is never labelled from NaNs.
        """
        import torch

        mode = self.autocast if self.autocast != "auto" else default_autocast(self.device)
        if mode is not None:
            with torch.autocast(mode[0], dtype=getattr(torch, mode[1])):
                logits = self.model(batch)["logits"]
            if bool(torch.isfinite(logits).all()):
                return logits
            self.timings["autocast_fallbacks"] = self.timings.get("autocast_fallbacks", 0) + 1
        return self.model(batch)["logits"]

    def _checked(self, logits):
        """``logits``, or a one-line error when any is not finite: a point is never labelled from NaN or inf
        (activations that overflow float32 on an input far outside the training data, e.g. a large flat roof
        scanned at hundreds of points per m2; the onnx backend checks the same)."""
        import torch

        bad = ~torch.isfinite(logits).all(dim=1)
        if bool(bad.any()):
            raise InputError(f"{self.source}: the network's output is not finite on {int(bad.sum()):,} of "
                             f"{len(logits):,} points of a tile (activations overflow on this input: it is far "
                             "outside what the model was trained on); nothing was written")
        return logits

    def run_many(self, items: list[tuple[Prepared, int]]) -> list[np.ndarray]:
        """``run`` for several prepared tiles in one forward pass (``merge_tiles``)."""
        import torch

        from fgcloud.models.inputs import merge_tiles, to_tensors

        live = [i for i, (p, _) in enumerate(items) if p.n_points > 0]
        out = [np.zeros((0, self.model.cfg.num_classes), dtype=np.float32) for _ in items]
        if len(live) <= 1 or self.backend != "torch" or self.forest_alone:  # an exported graph takes one tile
            return [self.run(p, n) for p, n in items]
        t = time.perf_counter()
        merged = merge_tiles([items[i][0] for i in live])
        batch = to_tensors(merged, self.device)
        with torch.inference_mode():
            logits = self._checked(self._logits(batch))
            starts = merged.tile_offsets[0]
            for j, i in enumerate(live):
                rows = logits[int(starts[j]) : int(starts[j]) + items[i][1]]
                out[i] = self._blend(torch.softmax(rows.float(), dim=1).cpu().numpy(), items[i][0])
        self.timings["network"] += time.perf_counter() - t
        return out


def _softmax(logits: np.ndarray) -> np.ndarray:
    """Row softmax in float32 (what ``torch.softmax`` gives the torch backend). (N, C)."""
    z = np.exp(logits - logits.max(axis=1, keepdims=True))
    return (z / z.sum(axis=1, keepdims=True)).astype(np.float32, copy=False)


#: ``--compile auto`` compiles on the CPU from this many points on (compiling costs 10-40 s once)
COMPILE_AUTO_POINTS = 2_000_000


#: rows per FG-Conv block once compiled: inductor fuses the element-wise chains, so the eager reason for
#: 2^14 rows (temporaries under glibc's mmap threshold) does not hold. segment --compile auto on 10^7 points
#: (benchmarks/memory.py, one run each): 2^16 rows 98.0 s / 2,227 MB peak RSS, 2^14 rows 115.9 s / 2,414 MB
COMPILED_ROWS = 1 << 16


def compile_first_levels(model, levels: int = 2) -> None:
    """``torch.compile`` the FG-Conv of the first ``levels`` encoder stages in place.

    They hold most of the CPU forward time (level 0 has every point, level 1 a quarter); inductor
    fuses their chains of (N, K, Ns) and (N, K, p) element-wise operations. On a 5.3e5-point tile
    here: forward 4.58 s eager, 3.09 s with level 0 compiled, 2.57 s with levels 0-1; outputs equal
    up to float rounding (|diff| ~ 6e-6). Dynamic shapes: tiles of every size share the kernels.
    What is compiled is one block of rows (``FGConv._rows``): the loop over blocks stays in Python, so the
    number of blocks (which depends on the tile) is never traced.
    """
    import torch

    for block in list(model.encoder)[:levels]:
        conv = block.conv
        if not getattr(conv, "compiled_rows", False):
            conv._rows = torch.compile(conv._rows, dynamic=True)
            conv.compiled_rows = True
            conv.fused = False  # what is compiled is the torch layer
            conv.inference_rows = COMPILED_ROWS


def default_autocast(device: str) -> tuple[str, str] | None:
    """float16 autocast on CUDA; float32 on the CPU (bfloat16 is slower than float32 on most CPUs)."""
    return ("cuda", "float16") if device == "cuda" else None


def default_batch_points(device: str) -> int:
    """Points per forward pass: several default tiles on a GPU, one tile at a time on a CPU."""
    return 2_000_000 if device == "cuda" else 0


def predict_tiles(predictor: Predictor, tiles: Sequence[Tile], workers: int = 1, prefetch: int = 2,
                  on_tile: Callable[[Tile], None] | None = None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yield (global index of core points, probabilities) per tile, in tile order.

    ``workers`` threads load and prepare upcoming tiles into a queue of at most ``prefetch``
    prepared tiles while the network runs; with ``workers=0`` everything runs in this thread.
    """
    if workers <= 0:
        for tile in tiles:
            core, halo = tile.load()
            prepared, n = predictor.prepare_tile(core, halo)
            yield core["index"], predictor.run(prepared, n)
            if on_tile:
                on_tile(tile)
        return
    slots: list[queue.Queue] = [queue.Queue(maxsize=1) for _ in tiles]
    budget = threading.Semaphore(max(prefetch, 1))
    next_tile = iter(range(len(tiles)))
    lock = threading.Lock()
    stop = threading.Event()

    def worker() -> None:
        while not stop.is_set():
            with lock:
                i = next(next_tile, None)
            if i is None:
                return
            budget.acquire()
            try:
                core, halo = tiles[i].load()
                slots[i].put((core["index"], predictor.prepare_tile(core, halo), None))
            except BaseException as exc:  # handed to the consumer, which re-raises it
                slots[i].put((None, None, exc))

    threads = [threading.Thread(target=worker, daemon=True) for _ in range(workers)]
    for th in threads:
        th.start()
    try:
        pending: list = []  # (tile, index, (prepared, n_core)) waiting to be batched
        for i, tile in enumerate(tiles):
            index, item, exc = slots[i].get()
            budget.release()
            if exc is not None:
                raise exc
            if predictor.batch_points <= 0:
                yield index, predictor.run(*item)
                if on_tile:
                    on_tile(tile)
                continue
            pending.append((tile, index, item))
            size = sum(p.n_points for _, _, (p, _) in pending)
            upcoming = tiles[i + 1].n_core + tiles[i + 1].n_halo + tiles[i + 1].n_context if i + 1 < len(tiles) else 0
            if i + 1 == len(tiles) or size + upcoming > predictor.batch_points:
                yield from _flush(predictor, pending, on_tile)
                pending = []
    finally:
        stop.set()
        for _ in threads:
            budget.release()
        # a worker in native work (stopped between blocks on a signal) must leave it before the process exits
        for th in threads:
            th.join(timeout=5.0)


def _flush(predictor: Predictor, pending: list, on_tile: Callable[[Tile], None] | None):
    probs = predictor.run_many([item for _, _, item in pending])
    for (tile, index, _), p in zip(pending, probs, strict=True):
        yield index, p
        if on_tile:
            on_tile(tile)


def sparse_warning(predictor: Predictor) -> str | None:
    """One line when rule R gave the attached cloud to the forest alone."""
    if predictor.sparse is None:
        return None
    return (f"{predictor.source}: {predictor.sparse['density']:.2g} pt/m2, under half the lowest density the network "
            f"was trained on ({predictor.sparse['trained_from']:.2g}): labelled by the forest alone; --forest-weight "
            f"{predictor.forest_as_given.weight:g} mixes the network in")


def domain_check(tiled, domain: dict) -> tuple[dict, list[str]]:
    """What the cloud looks like to the model (density, intensity, returns) and, when it is outside
    what the model was trained on (``domain``, stored in the checkpoint), why."""
    n = max(tiled.n_points, 1)
    measured = {"density": tiled.surface_density(),
                "intensity_present": bool(tiled.intensity_histogram[1:].sum() > 0),
                "multi_return": tiled.multi_return_points / n}
    reasons = []
    if domain and tiled.n_points:
        lo, hi = domain.get("density", [0, float("inf")])
        if measured["density"] < lo / 2 or measured["density"] > hi * 2:
            reasons.append(f"density {measured['density']:.2g} pt/m2 (trained on {lo:.2g}-{hi:.2g})")
        if domain.get("intensity_present") and not measured["intensity_present"]:
            reasons.append("no intensity")
        mlo, mhi = domain.get("multi_return", [0.0, 1.0])
        if measured["multi_return"] > max(2 * mhi, mhi + 0.1):
            reasons.append(f"{measured['multi_return']:.0%} of points in multi-return pulses (trained on "
                           f"{mlo:.0%}-{mhi:.0%})")
    return measured, reasons
