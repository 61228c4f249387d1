"""``fgcloud segment``: stream files through FG-Net in tiles and write labels back.

Reader -> tiler (tiles of ``tile_points`` core points + a halo of context) -> CPU preparation
(sampling chain, neighbour and up-sampling indices) in worker threads, ``prefetch`` tiles ahead
-> network -> per-point results in disk-backed columns -> writer, same points, same order, every
attribute kept, ``classification`` (or a ``pred_class`` extra dimension) set from the model.

Halo points are context only: each point's label comes from the one tile whose core holds it,
so there are no seams and no duplicates.

Vegetation is written back as ASPRS 3/4/5 by height above the nearest predicted ground point
(< 0.5 m low, 0.5-1.5 m medium, above high: IGN LiDAR HD's definitions), unless
``split_vegetation`` is off (then the class map's code, 5).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from fgcloud.choices import WriteMode, values
from fgcloud.classes import USER_CODES
from fgcloud.errors import ImplausibleLabels, OptionError, OutputError
from fgcloud.ground.stage import last_return
from fgcloud.inference.backends import BACKENDS
from fgcloud.inference.predict import (
    COMPILE_AUTO_POINTS,
    Predictor,
    compile_first_levels,
    default_batch_points,
    domain_check,
    predict_tiles,
    resolve_device,
    sparse_warning,
)
from fgcloud.io import PointCloud
from fgcloud.io.laswriter import AddedDimension
from fgcloud.models.pretrained import DEFAULT, PRETRAINED, resolve_weights
from fgcloud.runner.pipeline import PipelineOptions, Stage, StageContext, StageReport, run_stage
from fgcloud.tiling.engine import convert_records, gather, release_pages, scatter
from fgcloud.tiling.tiled import DEFAULT_TILE_POINTS, Progress, TiledCloud

DEFAULT_WEIGHTS = PRETRAINED[DEFAULT].path()  # package data: found after a wheel install too


def remedy(tiled, domain: dict) -> str:
    """What to try when ``tiled`` is outside ``domain`` (the running model's training ranges): the shipped
    multi-country model when the input lies inside its ranges and it is not the model running."""
    tune = "labels may be poor: fine-tune on a few labelled tiles (fgcloud train --init)"
    multi = PRETRAINED["fgnet-v0-multi"]
    if not multi.path().exists():
        return tune
    from fgcloud.models.weights import read_checkpoint

    theirs = (read_checkpoint(multi.path()).get("inputs") or {}).get("domain") or {}
    if not theirs or theirs == domain or domain_check(tiled, theirs)[1]:
        return tune
    lo, hi = theirs["density"]
    return f"labels may be poor: try --weights fgnet-v0-multi (eight countries, {lo:.2g}-{hi:.2g} pt/m2)"


VEGETATION_BREAKS = (0.5, 1.5)  # metres: low (3) / medium (4) / high (5) vegetation


@dataclass(frozen=True)
class SegmentRun:
    weights: str | None = None
    device: str = "auto"
    threads: int = 0
    tile_points: int = DEFAULT_TILE_POINTS
    halo: float = 10.0
    write: str = "classification"  # or "extra-dim"
    probabilities: bool = False
    min_confidence: float = 0.0
    #: the checkpoint forest's share of the probabilities (None: the checkpoint's; 0: network alone; 1: forest alone)
    forest_weight: float | None = None
    #: noise keeps its class (the network has none), and so do a producer's own codes 64-255 (IGN's artefacts 65,
    #: virtual points 66): a model cannot know what they mean
    keep_classes: tuple[int, ...] = (7, 18, *USER_CODES)
    split_vegetation: bool = True
    workers: int = 1
    prefetch: int = 2
    batch_points: int = -1  # -1: default_batch_points(device)
    compile: str = "auto"  # auto | on | off: torch.compile the first FG-Convs (predict.compile_first_levels)
    backend: str = "auto"  # auto | torch | onnx (inference.backends)
    force: bool = False
    tmp_dir: str | None = None
    seed: int = 0
    #: prefix of the added dimension names (pred_class, confidence, prob_<class>)
    dim_prefix: str = ""
    #: implausible labels (``inference.plausibility``) are an error (exit 3, nothing written), not a warning
    strict: bool = False
    #: bridge decks among the points called building (``inference.bridges``); None: on with the shipped default's
    #: weights only (``models.pretrained.is_default``), the weights it was measured with
    bridges: bool | None = None
    #: labels the collapse guard finds implausible are made again down ``inference.fallback.LADDER``
    fallback: bool = True

    def __post_init__(self) -> None:
        if self.write not in values(WriteMode):
            raise OptionError(f"--write must be classification or extra-dim (got {self.write!r})")
        if self.compile not in ("auto", "on", "off"):
            raise OptionError(f"--compile must be auto, on or off (got {self.compile!r})")
        if self.forest_weight is not None and not 0 <= self.forest_weight <= 1:
            raise OptionError(f"--forest-weight must be in [0, 1] (got {self.forest_weight})")
        if not 0 <= self.min_confidence <= 1:
            raise OptionError(f"--min-confidence must be in [0, 1] (got {self.min_confidence})")
        if self.halo < 0:
            raise OptionError(f"--halo must be >= 0 metres (got {self.halo})")
        if self.backend not in BACKENDS:
            raise OptionError(f"--backend must be {', '.join(BACKENDS)} (got {self.backend!r})")


@dataclass
class SegmentReport(StageReport):
    points: int = 0
    tiles: int = 0
    device: str = "cpu"
    backend: str = "torch"
    threads: int = 0
    weights: str = ""
    class_counts: dict = field(default_factory=dict)
    autocast_fallbacks: int = 0  # tiles re-run in float32 after a reduced-precision overflow
    tile_points: int = DEFAULT_TILE_POINTS
    halo: float = 10.0
    added_dims: list = field(default_factory=list)
    domain: dict = field(default_factory=dict)  # what the input looks like to the model (domain_check)
    plausibility: dict = field(default_factory=dict)  # the collapse guard's figures (inference.plausibility)
    fallback: dict | None = None  # what inference.fallback did when the first labels failed the guard
    forest: dict | None = None  # the checkpoint's forest as run: trees and its share (None: the network alone)
    bridges: dict | None = None  # the deck rule's figures (None: not asked for)

    def stage_dict(self) -> dict:
        return {"points": self.points, "tiles": self.tiles, "device": self.device, "backend": self.backend,
                "threads": self.threads,
                "weights": weights_record(self.weights), "tile_points": self.tile_points, "halo": self.halo,
                "class_counts": self.class_counts, "autocast_fallbacks": self.autocast_fallbacks,
                "added_dims": self.added_dims, "domain": self.domain, "plausibility": self.plausibility,
                "fallback": self.fallback,
                "forest": self.forest, "bridges": self.bridges,
                "timings_s": self.timings, "seconds_per_1e5": per_1e5(self.timings, self.points)}


#: one-off costs of a run, whatever its size: reported in seconds, never scaled per point
FIXED_COSTS = ("load_model", "compile")


def per_1e5(timings: dict, points: int) -> dict:
    """Seconds per 10^5 points of each timed step but the fixed costs; None for all when there are no points."""
    return {k: (v / points * 1e5 if points else None) for k, v in timings.items() if k not in FIXED_COSTS}


def weights_record(path: str) -> dict:
    """The report's ``weights``: the model's name, the file's sha256, and its path (relative to the installed
    package for shipped weights, so that two installs report the same)."""
    if not path:
        return {"name": None, "sha256": None, "path": None}
    from pathlib import Path

    import fgcloud
    from fgcloud.io.provenance import sha256_of

    file = Path(path)
    package = Path(fgcloud.__file__).resolve().parent
    try:
        shown = str(Path("fgcloud") / file.resolve().relative_to(package))
    except ValueError:
        shown = str(path)
    shipped = next((name for name, m in PRETRAINED.items() if m.path().resolve() == file.resolve()), None)
    try:
        digest = sha256_of(file)
    except OSError:
        digest = None
    return {"name": shipped or file.stem, "sha256": digest, "path": shown}


def wants_compile(run: SegmentRun, device: str, n_points: int, backend: str = "torch", model=None) -> bool:
    """``on``; or ``auto`` on the CPU for files of at least COMPILE_AUTO_POINTS points, when the model's first
    FG-Convs cannot take the compiled CPU kernel (``nn.fused``: faster than torch.compile here, with no compile
    wait); torch backend only."""
    if backend != "torch":
        return False
    if run.compile == "on":
        return True
    return (run.compile == "auto" and device == "cpu" and n_points >= COMPILE_AUTO_POINTS
            and not (model is not None and all_fused(model)))


def all_fused(model) -> bool:
    """Whether every FG-Conv of ``model`` runs as ``nn.fused``'s kernel at inference on the CPU."""
    from fgcloud.nn import fused

    return all(block.conv.fused and fused.supported(block.conv) for block in model.encoder)


def load_predictor(run: SegmentRun):
    import torch

    from fgcloud.inference.backends import load_network

    device = resolve_device(run.device)
    if run.threads:
        import numba

        torch.set_num_threads(run.threads)
        # the CPU FG-Conv (nn.fused) is numba code run from this thread: its thread count is this thread's setting
        numba.set_num_threads(min(run.threads, numba.config.NUMBA_NUM_THREADS))
    weights = resolve_weights(run.weights)
    model, class_map, state = load_network(weights, device, run.backend, run.threads)
    if run.compile == "on" and getattr(model, "backend", "torch") != "torch":
        raise OptionError("--compile on applies to the torch backend; onnxruntime optimises its graph itself")
    batch = run.batch_points if run.batch_points >= 0 else default_batch_points(device)
    inputs = state.get("inputs") or {}
    from fgcloud.models.forest import forest_of, with_weight

    forest = with_weight(forest_of(state, weights, tuple(class_map.names), model.cfg.feature_set), run.forest_weight,
                         weights)
    predictor = Predictor(model, class_map, device, seed=run.seed, batch_points=batch, ground=inputs.get("ground") or {},
                          forest=forest, domain=inputs.get("domain") or {}, sparse_forest=run.forest_weight is None)
    return predictor, weights, device, inputs.get("domain") or {}


def bridges_on(run: SegmentRun, weights: str) -> bool:
    """Whether the deck rule runs: as asked, else (``--bridges`` and ``--no-bridges`` both absent) with the shipped
    default's weights only."""
    from fgcloud.models.pretrained import is_default

    return run.bridges if run.bridges is not None else is_default(weights)


def added_dimensions(run: SegmentRun, names: tuple[str, ...]) -> list[AddedDimension]:
    """The extra dimensions ``segment`` adds with these options."""
    p = run.dim_prefix
    dims = []
    if run.write == "extra-dim":
        dims.append(AddedDimension(f"{p}pred_class", "u1", "FG-Net class (ASPRS code)"))
    if run.probabilities:
        dims.append(AddedDimension(f"{p}confidence", "f4", "FG-Net top class probability"))
        dims += [AddedDimension(f"{p}prob_{name}", "f4", f"FG-Net probability of {name}"[:32]) for name in names]
    return dims


class SegmentStage(Stage):
    """FG-Net as a pipeline stage: per-cloud inputs (intensity scale, DTM) in ``setup``, tiles of
    ``tile_points`` core points + a halo of context through the network in ``run``, labels and
    probabilities written back in ``apply``. The model is loaded on first use."""

    name = "segment"

    def __init__(self, run: SegmentRun, predictor: Predictor | None = None) -> None:
        self.run_opts = run
        self._predictor = predictor
        self.weights = ""
        self.domain: dict = {}
        self.writes = frozenset({"classification"}) if run.write == "classification" else frozenset()
        self.rep = SegmentReport(tile_points=run.tile_points, halo=run.halo)
        self.timings: dict = {}

    @property
    def predictor(self) -> Predictor:
        if self._predictor is None:
            t = time.perf_counter()
            self._predictor, self.weights, _, self.domain = load_predictor(self.run_opts)
            self.timings["load_model"] = time.perf_counter() - t
        return self._predictor

    def added_dims(self) -> list[AddedDimension]:
        return added_dimensions(self.run_opts, self.predictor.class_map.names)

    def name_hint(self) -> str:
        return "; use --dim-prefix to add fgcloud's dimensions under other names" if self.added_dims() else ""

    def setup(self, ctx: StageContext) -> None:
        import torch

        predictor, tiled = self.predictor, ctx.tiled
        self._own_dtm = None  # a stage runs once per file of a catalog: never another file's DTM
        self._check_codes(tiled.clouds, predictor.class_map)
        self.rep.device, self.rep.threads, self.rep.weights = predictor.device, torch.get_num_threads(), self.weights
        self.rep.backend = predictor.backend
        self.timings["ground"] = predictor.attach(tiled, ctx.progress)
        forest = predictor.forest  # after attach: rule R may give a sparse cloud to the forest alone
        self.rep.forest = None if forest is None else {"trees": forest.n_trees, "weight": forest.weight,
                                                       "network_run": not predictor.forest_alone,
                                                       "sparse": predictor.sparse}
        if sparse_warning(predictor):
            tiled.clouds[0].warnings.append(sparse_warning(predictor))
        self.rep.domain, reasons = domain_check(tiled, self.domain)
        if reasons:
            names = ", ".join(c.name for c in tiled.clouds)
            # short enough for one terminal line with one reason and the remedy (asides go first when shortened)
            tiled.clouds[0].warnings.append(f"{names}: outside the model's training data: {'; '.join(reasons)}; "
                                            f"{remedy(tiled, self.domain)}")
        if wants_compile(self.run_opts, predictor.device, tiled.n_points, predictor.backend, predictor.model):
            t = time.perf_counter()
            compile_first_levels(predictor.model)
            self.timings["compile"] = time.perf_counter() - t  # lazy: the first tile pays the rest

    def _check_codes(self, clouds, class_map) -> None:
        """Before any inference: the classification field of point formats 0-5 holds 5 bits (0-31), so a
        model writing IGN's 64/67 there would fail at the first write, after the whole network pass."""
        wide = sorted({c for c in class_map.write_codes if c > 31})
        if not wide or self.run_opts.write != "classification":
            return
        narrow = [c for c in clouds if c.header.point_format.id <= 5]
        if narrow:
            fmt = narrow[0].header.point_format.id
            raise OptionError(f"{', '.join(c.name for c in narrow)}: point format {fmt} holds class codes 0-31 and "
                              f"the model writes {', '.join(map(str, wide))} ({self.weights or 'its class map'}): "
                              "use --write extra-dim (pred_class holds 0-255), or a point format 6-10 input")

    def halo(self) -> float | None:
        return self.run_opts.halo

    def max_halo(self, density: float) -> float | None:
        return self.run_opts.halo

    def run(self, ctx: StageContext) -> None:
        predictor, tiled, run = self.predictor, ctx.tiled, self.run_opts
        cmap = predictor.class_map
        n = tiled.n_points
        self.rep.points, self.rep.tiles = n, len(tiled.tiles)
        cols = ctx.columns
        t = time.perf_counter()
        predictor.timings.update(prepare=0.0, network=0.0, forest=0.0, autocast_fallbacks=0)
        predictor.gate_weights.clear()  # a predictor run again (benchmarks) reports this run's tiles only
        progress = ctx.progress

        def label(suffix: str):
            """One pass over the tiles into columns named with ``suffix`` (the fallback's passes: not in the
            progress bar)."""
            pred = cols.add(f"segment_pred{suffix}", np.uint8)
            conf = cols.add(f"segment_conf{suffix}", np.float32)
            prob_cols = [cols.add(f"segment_p{i}{suffix}", np.float16) for i in range(len(cmap.names))] \
                if run.probabilities else []
            code = cols.add(f"segment_code{suffix}", np.uint8)
            on_tile = (lambda tile: progress("network", tile.n_core)) if progress and not suffix else None
            for index, probs in predict_tiles(predictor, tiled.tiles, workers=run.workers, prefetch=run.prefetch,
                                              on_tile=on_tile):
                cls = probs.argmax(axis=1)
                scatter(index, (pred, cls), (conf, probs.max(axis=1)), (code, cmap.to_asprs(cls)),
                        *((c, probs[:, i]) for i, c in enumerate(prob_cols)))
                cols.release()
            return pred, conf, prob_cols, code

        from fgcloud.inference.fallback import label_with_fallback, warning_of

        (self.pred, self.conf, self.prob_cols, self.code), self.rep.fallback = label_with_fallback(
            predictor, label, run.fallback)
        if warning_of(self.rep.fallback):
            tiled.clouds[0].warnings.append(f"{', '.join(c.name for c in tiled.clouds)}: {warning_of(self.rep.fallback)}")
        self.timings["segment"] = time.perf_counter() - t
        self.timings["prepare"] = predictor.timings["prepare"]
        self.timings["network"] = predictor.timings["network"]
        if predictor.forest is not None:
            self.timings["forest"] = predictor.timings.get("forest", 0.0)
            if self.rep.forest is not None and not predictor.forest_alone:
                self.rep.forest.update(predictor.gate_report())
        self.rep.autocast_fallbacks = predictor.timings["autocast_fallbacks"]
        if bridges_on(run, self.weights or resolve_weights(run.weights)):  # "": a predictor given by the caller
            from fgcloud.inference.bridges import mark_bridges

            t = time.perf_counter()
            code = [(self.code, int(cmap.to_asprs(np.array([cmap.names.index("bridge")]))[0]))] \
                if "bridge" in cmap.names else []
            self.rep.bridges = mark_bridges(tiled, self.pred, tuple(cmap.names), self._dtm(tiled), also=tuple(code))
            self.timings["bridges"] = time.perf_counter() - t
        from fgcloud.inference.plausibility import Tally

        tally = Tally(cmap.names)
        split = run.split_vegetation and "vegetation" in cmap.names and "ground" in cmap.names
        if split:
            t = time.perf_counter()
            # with the model's DTM, the same pass over the tiles tallies the collapse guard's evidence
            _split_vegetation(tiled, self.pred, self.code, cmap.names.index("vegetation"), cmap.names.index("ground"),
                              predictor.dtm, tally if predictor.dtm is not None else None)
            self.timings["vegetation_split"] = time.perf_counter() - t
        t = time.perf_counter()
        self._guard(tiled, tally if split and predictor.dtm is not None else None)
        self.timings["plausibility"] = time.perf_counter() - t
        self.counts = np.zeros(256, dtype=np.int64)
        self.keep = np.zeros(256, dtype=bool)
        self.keep[list(run.keep_classes)] = True
        ctx.timings.update({f"segment_{k}" if k in ("ground", "compile") else k: v for k, v in self.timings.items()})

    def _dtm(self, tiled: TiledCloud):
        """The cloud's DTM for the guard and the deck rule (made once a file when the model has none)."""
        if self._own_dtm is None:
            self._own_dtm = self.predictor.cloud_dtm(tiled)
        return self._own_dtm

    def _guard(self, tiled: TiledCloud, tally=None) -> None:
        """The collapse guard (``inference.plausibility``): the labels against the cloud's DTM and returns.
        ``tally``: the evidence already counted (by ``_split_vegetation``), else counted here."""
        from fgcloud.inference.plausibility import Tally, judge

        if tally is None:
            dtm = self._dtm(tiled)
            tally = Tally(self.predictor.class_map.names)
            for tile in tiled.tiles:
                release_pages(self.pred)
                core, _ = tile.load()
                tally.add(gather(self.pred, core["index"]), dtm.height(core["x"], core["y"], core["z"]),
                          last_return(core))
        verdict = judge(tally)
        self.rep.plausibility = verdict
        if verdict["warning"] is None:
            return
        names = ", ".join(c.name for c in tiled.clouds)
        verdict["remedy"] = remedy(tiled, self.domain)
        warning = f"{names}: {verdict['warning']}"
        if self.run_opts.strict:
            exc = ImplausibleLabels(f"{warning}; nothing written (--strict)")
            exc.detail = warning
            exc.verdict = verdict
            exc.report = self.refused_report(tiled, warning)
            raise exc
        tiled.clouds[0].warnings.append(warning)

    def refused_report(self, tiled: TiledCloud, warning: str) -> dict:
        """The ``--report`` of a run the collapse guard stopped (``--strict``): no output was written, but
        what the cloud looked like, the guard's figures and the remedy are what the user needs to act."""
        self.rep.timings = dict(self.timings)
        self.rep.added_dims = [d.name for d in self.added_dims()]
        return {**self.rep.stage_dict(), "written": False, "remedy": self.rep.plausibility.get("remedy"),
                "warnings": [w for c in tiled.clouds for w in c.warnings] + [warning],
                "inputs": [c.name for c in tiled.clouds], "outputs": []}

    def apply(self, start: int, records, header):
        run, p = self.run_opts, self.run_opts.dim_prefix
        out = convert_records(records, header)
        sl = slice(start, start + len(records))
        new = np.asarray(self.code[sl])
        original = np.asarray(out.classification)
        apply = (np.asarray(self.conf[sl]) >= run.min_confidence) & ~self.keep[original]
        if run.write == "classification":
            out.classification = np.where(apply, new, original).astype(np.uint8)
        else:
            out[f"{p}pred_class"] = new
        if run.probabilities:
            out[f"{p}confidence"] = np.asarray(self.conf[sl])
            for name, c in zip(self.predictor.class_map.names, self.prob_cols, strict=True):
                out[f"{p}prob_{name}"] = np.asarray(c[sl], dtype=np.float32)
        self.counts[:] += np.bincount(np.where(apply, new, original) if run.write == "classification" else new,
                                      minlength=256)[:256]
        return out

    def report(self) -> dict:
        self.rep.class_counts = {str(c): int(v) for c, v in enumerate(getattr(self, "counts", ())) if v}
        self.rep.added_dims = [d.name for d in self.added_dims()]
        self.rep.timings = dict(self.timings)
        return {"stage": self.name, **self.rep.stage_dict()}


def run_segment(clouds: list[PointCloud], output: str, run: SegmentRun, progress: Progress | None = None,
                predictor: Predictor | None = None, report_path: str | None = None, merge: bool = False) -> SegmentReport:
    """Segment ``clouds`` (one cloud; one output per input) into ``output``."""
    stage = SegmentStage(run, predictor)
    pipe = run_stage(stage, clouds, output, PipelineOptions(tile_points=run.tile_points, force=run.force,
                                                            tmp_dir=run.tmp_dir, report=report_path, merge=merge),
                     progress)
    if pipe.points_out != stage.rep.points:
        raise OutputError(f"internal error: wrote {pipe.points_out} of {stage.rep.points} points")
    return stage.rep


def _split_vegetation(tiled: TiledCloud, pred: np.ndarray, code: np.ndarray, veg: int, ground: int,
                      dtm=None, tally=None) -> None:
    """ASPRS 3/4/5 for vegetation by height: above the cloud's DTM when the model has one (feature
    set v3), else above the nearest predicted ground point (per tile). With a DTM, ``tally``
    (``plausibility.Tally``) counts every core point's class, height and return on the way."""
    from fgcloud.spatial.knn import knn

    for tile in tiled.tiles:
        release_pages(pred)
        release_pages(code)
        if dtm is not None:
            core, _ = tile.load()
            classes = gather(pred, core["index"])
            hag_all = dtm.height(core["x"], core["y"], core["z"])
            if tally is not None:
                tally.add(classes, hag_all, last_return(core))
            is_veg = np.flatnonzero(classes == veg)
            hag = hag_all[is_veg]
            scatter(core["index"][is_veg], (code, np.where(hag < VEGETATION_BREAKS[0], 3,
                                                           np.where(hag < VEGETATION_BREAKS[1], 4, 5)).astype(np.uint8)))
            continue
        core, halo = tile.load()
        pts = np.concatenate([core, halo])
        own = pts["index"] < len(pred)  # a catalog's context points (neighbouring files) have no prediction
        p = np.full(len(pts), -1, dtype=np.int64)
        p[own] = gather(pred, pts["index"][own])
        g = p == ground
        is_veg = np.flatnonzero(p[: len(core)] == veg)
        if not g.any() or not len(is_veg):
            continue
        gxy = np.ascontiguousarray(np.c_[pts["x"][g], pts["y"][g]])
        _, nearest = knn(gxy, np.c_[core["x"][is_veg], core["y"][is_veg]], 1)
        hag = core["z"][is_veg] - pts["z"][g][np.asarray(nearest).reshape(-1)]
        classes = np.where(hag < VEGETATION_BREAKS[0], 3, np.where(hag < VEGETATION_BREAKS[1], 4, 5)).astype(np.uint8)
        scatter(core["index"][is_veg], (code, classes))
