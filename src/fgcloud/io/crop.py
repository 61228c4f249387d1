"""``--bounds`` and ``--polygon``: keep only the points inside a box or a polygon, before any stage.

This is PDAL's ``filters.crop`` habit: a command's stages see the cropped cloud and nothing else, so
``fgcloud filter city.laz -o part.laz --bounds ...`` gives the same bytes as cropping first and
filtering the crop. Coordinates are in the input's own CRS and units (what ``fgcloud stats`` prints),
never reprojected. Both limits are inclusive: a point on the box's edge or on the polygon's boundary
is kept. With both options a point must be inside both.

The cropped points are streamed into an uncompressed LAS file in a private work folder (removed with
the cloud), in their original order and with every attribute byte as read, and the command runs on
that file as it would on a piped stdin: same header, VLRs and extra bytes, and the outputs keep the
original name, format and identity (so ``-o`` can still not overwrite the input). A COPC input is read
through its octree: only the nodes whose cube meets the crop are decoded, after the octree's index has
been checked against the file (``io/copc_index.py``: a lying index is an error, never a wrong crop).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np

from fgcloud.errors import OptionError

#: points decoded per COPC read (a batch of octree nodes)
COPC_BATCH_POINTS = 1 << 20
#: a point this close to a polygon's boundary (file units) is on it: floating-point rounding, not distance
BOUNDARY_TOLERANCE = 1e-8


@dataclass(frozen=True)
class Crop:
    """A crop region: a box, a polygon (GeoJSON geometry text), or both. Picklable (catalog workers)."""

    bounds: tuple[float, float, float, float] | None = None
    polygon: str | None = None
    polygon_file: str | None = None
    #: the EPSG code the GeoJSON's (old-style) ``crs`` member names, if any: checked against each file's
    polygon_epsg: int | None = None

    def describe(self) -> str:
        parts = []
        if self.bounds is not None:
            parts.append("--bounds " + ",".join(f"{v:.15g}" for v in self.bounds))
        if self.polygon_file is not None:
            parts.append(f"--polygon {self.polygon_file}")
        return " and ".join(parts)

    def key(self) -> str:
        """What makes two crops the same (a catalog's resume key)."""
        return json.dumps({"bounds": self.bounds, "polygon": self.polygon}, sort_keys=True)

    def _geometry(self):
        geom = getattr(self, "_geom_cache", None)
        if geom is None and self.polygon is not None:
            import shapely

            geom = shapely.from_geojson(self.polygon)
            shapely.prepare(geom)
            object.__setattr__(self, "_geom_cache", geom)
        return geom

    def box(self) -> tuple[float, float, float, float]:
        """The xy box holding the region (the polygon's bounds, cut by ``bounds``)."""
        box = [-math.inf, -math.inf, math.inf, math.inf]
        if self.bounds is not None:
            box = list(self.bounds)
        geom = self._geometry()
        if geom is not None:
            g = geom.bounds
            box = [max(box[0], g[0]), max(box[1], g[1]), min(box[2], g[2]), min(box[3], g[3])]
        return tuple(box)

    def mask(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True for the points inside the region (edges included)."""
        x0, y0, x1, y1 = self.box()
        keep = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
        geom = self._geometry()
        if geom is not None and keep.any():
            import shapely

            at = np.flatnonzero(keep)
            inside = shapely.intersects_xy(geom, x[at], y[at])
            # the boundary is included: a point on a slanted edge can miss it by a rounding error (1e-10 m)
            near = at[~inside]
            if len(near):
                inside[~inside] = shapely.dwithin(geom, shapely.points(x[near], y[near]), BOUNDARY_TOLERANCE)
            keep[at] = inside
        return keep

    def __getstate__(self):
        return {"bounds": self.bounds, "polygon": self.polygon, "polygon_file": self.polygon_file,
                "polygon_epsg": self.polygon_epsg}

    def __setstate__(self, state):
        for k, v in state.items():
            object.__setattr__(self, k, v)


def parse_crop(bounds: str | None, polygon: str | None) -> Crop | None:
    """The crop of ``--bounds xmin,ymin,xmax,ymax`` and ``--polygon FILE.geojson``, or None for neither."""
    box = _parse_bounds(bounds) if bounds is not None else None
    text, epsg = _read_polygon(polygon) if polygon is not None else (None, None)
    if box is None and text is None:
        return None
    crop = Crop(box, text, polygon, epsg)
    x0, y0, x1, y1 = crop.box()
    if not (x0 <= x1 and y0 <= y1):
        raise OptionError(f"{crop.describe()}: the box and the polygon do not overlap: no point could be kept")
    return crop


def _parse_bounds(text: str) -> tuple[float, float, float, float]:
    """``xmin,ymin,xmax,ymax``, or PDAL's ``([xmin, xmax], [ymin, ymax])``."""
    pdal = text.count("[") >= 2  # ([xmin, xmax], [ymin, ymax]); one bracket pair would be ambiguous
    if "[" in text and not pdal:
        raise OptionError(f"--bounds {text}: ambiguous: give xmin,ymin,xmax,ymax without brackets, or PDAL's "
                          "([xmin, xmax], [ymin, ymax])")
    raw = text
    for ch in "()[]":
        raw = raw.replace(ch, " ")
    parts = [p for p in raw.split(",") if p.strip()]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if pdal and len(values) == 6:
        raise OptionError(f"--bounds {text}: z limits are not supported; give ([xmin, xmax], [ymin, ymax])")
    if len(values) != 4:
        raise OptionError(f"--bounds must be xmin,ymin,xmax,ymax (four numbers, in the input's CRS units) or PDAL's "
                          f"([xmin, xmax], [ymin, ymax]); got {text!r}")
    if not all(math.isfinite(v) for v in values):
        raise OptionError(f"--bounds {text}: the numbers must be finite")
    x0, y0, x1, y1 = (values[0], values[2], values[1], values[3]) if pdal else values
    if x0 > x1 or y0 > y1:
        raise OptionError(f"--bounds {text}: xmin must be <= xmax and ymin <= ymax (the order is xmin,ymin,xmax,ymax"
                          + (", or ([xmin, xmax], [ymin, ymax])" if pdal else "") + ")")
    return (x0, y0, x1, y1)


def _read_polygon(path: str) -> tuple[str, int | None]:
    """The polygon(s) of a GeoJSON file as one GeoJSON geometry text, and the EPSG code its ``crs`` member
    names (or None); errors name the file."""
    import shapely

    p = Path(path)
    if not p.is_file():
        raise OptionError(f"--polygon {path}: no such file" if not p.exists() else f"--polygon {path}: not a file")
    if p.stat().st_size > 64 << 20:
        raise OptionError(f"--polygon {path}: larger than 64 MB; simplify the polygon first")
    try:
        doc = json.loads(p.read_text(encoding="utf-8-sig"))  # a byte-order mark, as some editors write, is fine
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise OptionError(f"--polygon {path}: not GeoJSON ({type(exc).__name__}: {exc})") from None
    except RecursionError:
        raise OptionError(f"--polygon {path}: nested too deeply to be GeoJSON") from None
    declared = json.dumps(doc.get("crs")) if isinstance(doc, dict) and doc.get("crs") is not None else ""
    if any(tag in declared for tag in ("CRS84", "4326", "4979")):
        raise OptionError(f"--polygon {path}: declares WGS 84 longitude/latitude (its 'crs' member); fgcloud crops "
                          "in the point file's own CRS: reproject the polygon to it (e.g. ogr2ogr -t_srs)")
    import re

    code = re.search(r"EPSG:+(\d+)", declared, re.IGNORECASE)
    epsg = int(code.group(1)) if code else None
    try:
        geometries = _geometries(doc, path)
    except RecursionError:
        raise OptionError(f"--polygon {path}: nested too deeply to be GeoJSON") from None
    shapes = []
    for g in geometries:
        if not isinstance(g, dict) or g.get("type") not in ("Polygon", "MultiPolygon"):
            kind = g.get("type") if isinstance(g, dict) else type(g).__name__
            raise OptionError(f"--polygon {path}: a {kind} geometry; only Polygon and MultiPolygon crop")
        try:
            shape = shapely.from_geojson(json.dumps(g))
        except RecursionError:
            raise OptionError(f"--polygon {path}: nested too deeply to be GeoJSON") from None
        except Exception as exc:  # shapely.errors.GEOSException and friends: any malformed geometry
            raise OptionError(f"--polygon {path}: a malformed {g.get('type')} ({exc})") from None
        coords = shapely.get_coordinates(shape)
        if shape.is_empty or not np.isfinite(coords).all():
            raise OptionError(f"--polygon {path}: an empty polygon or one with non-finite coordinates")
        if not shape.is_valid:
            reason = shapely.is_valid_reason(shape)
            raise OptionError(f"--polygon {path}: an invalid polygon ({reason}); fix it first (e.g. QGIS 'Fix "
                              "geometries')")
        shapes.append(shape)
    if not shapes:
        raise OptionError(f"--polygon {path}: no polygon in the file")
    union = shapely.union_all(shapes)
    return shapely.to_geojson(union), epsg


def _geometries(doc, path: str) -> list:
    if not isinstance(doc, dict):
        raise OptionError(f"--polygon {path}: not a GeoJSON object")
    kind = doc.get("type")
    if kind == "FeatureCollection":
        features = doc.get("features")
        if not isinstance(features, list):
            raise OptionError(f"--polygon {path}: a FeatureCollection without a features list")
        return [g for f in features for g in _geometries(f, path)]
    if kind == "Feature":
        geom = doc.get("geometry")
        return [] if geom is None else [geom]
    if kind == "GeometryCollection":
        return list(doc.get("geometries") or [])
    return [doc]


# -- cropping a cloud ------------------------------------------------------------------------------
def crop_cloud(cloud, crop: Crop, tmp_dir: str | None = None):
    """``cloud`` cropped to ``crop``: a new PointCloud over an uncompressed copy of the points inside,
    named, formatted and identified as ``cloud``. The copy's work folder goes with it (``close``)."""
    from fgcloud.io.laswriter import LasSink
    from fgcloud.io.reader import open_cloud
    from fgcloud.io.writer import convert_records, naming_write_errors, output_header
    from fgcloud.workdir import WorkFolder

    file_epsg = cloud.crs.epsg
    if crop.polygon_epsg is not None and file_epsg is not None and crop.polygon_epsg != file_epsg:
        raise OptionError(f"--polygon {crop.polygon_file}: its 'crs' member says EPSG:{crop.polygon_epsg}, {cloud.name} "
                          f"is in EPSG:{file_epsg}: reproject the polygon to the file's CRS")
    folder = WorkFolder(tmp_dir)
    kept = 0
    try:
        path = folder.__enter__() / "crop.las"
        head = output_header(cloud, [], "")
        with open(path, "w+b") as dest:
            sink = LasSink(dest, head.layout, head.point_format, head.added, compress=False, keep_laszip=True)
            for rec in _candidates(cloud, crop):
                keep = crop.mask(np.asarray(rec.x), np.asarray(rec.y))
                if keep.any():
                    with naming_write_errors(str(path)):
                        sink.write_points(convert_records(rec[keep], head))
                    kept += int(keep.sum())
            with naming_write_errors(str(path)):
                sink.close()
        out = open_cloud(path)
    except BaseException:
        folder.__exit__()
        raise
    out.name, out.output_format, out.identity = cloud.name, cloud.output_format, cloud.identity
    out.warnings = list(cloud.warnings)
    if kept == 0:
        out.warnings.append(f"{cloud.name}: no point lies inside {crop.describe()}{_hint(cloud, crop)}")
    out._temp = folder
    return out


def _hint(cloud, crop: Crop) -> str:
    mins, maxs = cloud.header.mins, cloud.header.maxs
    x0, y0, x1, y1 = crop.box()
    text = f" (the file's header box is {mins[0]:.2f},{mins[1]:.2f},{maxs[0]:.2f},{maxs[1]:.2f})"
    if all(abs(v) <= 180 for v in (x0, x1)) and all(abs(v) <= 90 for v in (y0, y1)) and \
            max(abs(mins[0]), abs(maxs[0]), abs(mins[1]), abs(maxs[1])) > 360:
        text += "; the crop looks like longitude/latitude: give it in the file's CRS"
    return text


def _candidates(cloud, crop: Crop) -> Iterator[laspy.ScaleAwarePointRecord]:
    """Chunks of the cloud that may hold points of the crop: all of them, or for COPC the octree nodes
    whose cube meets the crop's box (in file order)."""
    if cloud.format == "laz" and cloud.is_copc:
        yield from _copc_nodes(cloud, crop)
        return
    yield from cloud.chunks()


def _copc_nodes(cloud, crop: Crop) -> Iterator[laspy.ScaleAwarePointRecord]:
    """The points of the octree nodes whose cube meets the crop's box, ~COPC_BATCH_POINTS at a time: the
    index checked against the file first, every decoded point against its node's cube (``io/copc_index.py``)."""
    from fgcloud.io.copc_index import CopcIndex
    from fgcloud.io.reader import reraise_as_input_error

    with reraise_as_input_error(cloud.name, "cannot read the COPC octree"):
        index = CopcIndex.open(cloud)
    with index:
        nodes = index.nodes_meeting(crop.box())
        batch: list = []
        count = 0
        for node in nodes + [None]:
            if node is not None:
                batch.append(node)
                count += node.count
            if batch and (node is None or count >= COPC_BATCH_POINTS):
                with reraise_as_input_error(cloud.name, "corrupt COPC node"):
                    records = index.decode(batch)
                yield cloud.record(records)
                batch, count = [], 0


def meets(cloud, crop: Crop) -> bool:
    """True if ``cloud``'s header box meets the crop's box (a catalog leaves out the files that do not)."""
    mins, maxs = cloud.header.mins, cloud.header.maxs
    x0, y0, x1, y1 = crop.box()
    return bool(mins[0] <= x1 and maxs[0] >= x0 and mins[1] <= y1 and maxs[1] >= y0)
