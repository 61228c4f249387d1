"""From a command's parsed options to its library configuration, in one place.

Every standalone command (``filter``, ``sample``, ``ground``, ``segment``) and every stage of
``fgcloud run`` goes through the same function here, so a stage of a chain takes exactly the
options (and defaults, and checks) of its command.
"""

from __future__ import annotations

from fgcloud.classes import parse_codes as codes
from fgcloud.errors import OptionError
from fgcloud.limits import check as check_ranges


def _v(value):
    """An Enum option's value, or the value itself (``fgcloud run`` parses options to strings)."""
    return getattr(value, "value", value)


def filter_config(p: dict):
    """(FilterConfig or None, FilterRun, radius_auto, base config) from ``filter``'s options."""
    from fgcloud.filtering import Action, FilterConfig, FilterRun, NoiseConfig, parse_methods

    check_ranges("filter", p)
    base = dict(min_neighbors=p["min_neighbors"], sigma=p["sigma"], k=p["k"], two_sided=not p["upper_only"],
                statistic=_v(p["statistic"]))
    radius = str(p["radius"])
    auto = radius.strip().lower() == "auto"
    cfg = None
    if not auto:
        try:
            r = float(radius)
        except ValueError:
            raise OptionError(f"--radius must be a number of metres or 'auto' (got {radius!r})") from None
        cfg = FilterConfig(radius=r, **base)
    else:
        FilterConfig(**base)  # validate the other options before any reading
    # the defaults (classify, auto) follow the options that only the old ones serve, so that a command line
    # written for them keeps its meaning: --rejected implies remove, --density-dim the paper's neighbour counts
    action = p.get("action") or ("remove" if p.get("rejected") else "classify")
    method = p.get("method")
    if method is None:  # not given ("" is refused by parse_methods, not turned into the default)
        method = "paper" if p.get("density_dim") else "auto"
    run = FilterRun(action=Action(_v(action)), noise_class=p["noise_class"], rejected=p["rejected"],
                    density_dim=p["density_dim"], jobs=p["jobs"], tile_points=p.get("tile_points", 500_000),
                    force=p.get("force", False), tmp_dir=p.get("tmp_dir"),
                    noise=NoiseConfig(methods=parse_methods(method)))
    run.noise_code()
    return cfg, run, auto, base


def sample_config(p: dict):
    from fgcloud.sampling import SampleConfig

    check_ranges("sample", p)
    return SampleConfig(method=_v(p["method"]), count=p["count"], ratio=p["ratio"], voxel_size=p["voxel_size"],
                        radius=p["radius"], k=p["k"], seed=p["seed"], voxel_mode=_v(p["voxel_mode"]),
                        density_dim=p["density_dim"])


def ground_config(p: dict):
    from fgcloud.ground import GroundConfig
    from fgcloud.ground.stage import GroundRun

    check_ranges("ground", p)
    cfg = GroundConfig(cell=p["cell"], slope=p["slope"], window=p["window"], threshold=p["threshold"],
                       scalar=p["scalar"], plateaus=p.get("plateaus", True), method=_v(p.get("method", "smrf")))
    run = GroundRun(hag=p["hag"], classify=p["classify"], keep_classes=codes(p["keep_classes"]),
                    hag_as_z=p.get("hag_as_z", False), force=p.get("force", False), tmp_dir=p.get("tmp_dir"))
    return cfg, run


def segment_config(p: dict):
    from fgcloud.inference.segment import SegmentRun

    check_ranges("segment", p)
    return SegmentRun(weights=p["weights"], device=_v(p["device"]), threads=p["threads"],
                      tile_points=p.get("tile_points", 500_000), halo=p["halo"], write=_v(p["write"]),
                      probabilities=p["probabilities"], min_confidence=p["min_confidence"],
                      forest_weight=p.get("forest_weight"),
                      keep_classes=codes(p["keep_classes"]), split_vegetation=p["split_vegetation"],
                      workers=p["workers"], prefetch=p["prefetch"], batch_points=p["batch_points"],
                      compile=p["compile_"], force=p.get("force", False), tmp_dir=p.get("tmp_dir"),
                      dim_prefix=p["dim_prefix"], backend=_v(p.get("backend", "auto")), strict=p.get("strict", False),
                      bridges=p.get("bridges"), fallback=p.get("fallback", True))


def make_stage(name: str, p: dict):
    """The pipeline stage of command ``name`` with parsed options ``p``."""
    if name == "filter":
        from fgcloud.filtering.stage import FilterStage

        cfg, run, auto, base = filter_config(p)
        return FilterStage(cfg, run, radius_auto=auto, base_cfg=base)
    if name == "sample":
        from fgcloud.sampling.stage import SampleStage

        return SampleStage(sample_config(p), p["jobs"])
    if name == "ground":
        from fgcloud.ground.stage import GroundStage

        return GroundStage(*ground_config(p))
    if name == "segment":
        from fgcloud.inference.segment import SegmentStage

        return SegmentStage(segment_config(p))
    if name == "translate":
        from fgcloud.translate import TranslateStage, translate_config

        check_ranges("translate", p)
        return TranslateStage(translate_config(p))
    raise OptionError(f"unknown stage {name!r}: use {', '.join(STAGES)}")


STAGES = ("filter", "sample", "ground", "segment", "translate")
#: options of a standalone command that a stage of ``fgcloud run`` cannot honour, and what to do instead
COMMAND_ONLY = {("segment", "preview"): "a stage of fgcloud run draws no preview: run fgcloud preview on the "
                                        "output after it",
                ("ground", "dtm"): "a stage of fgcloud run writes no GeoTIFF: run fgcloud raster --kind dtm on the "
                                   "input"}
