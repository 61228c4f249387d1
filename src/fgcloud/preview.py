"""``fgcloud preview``: a top-down PNG of one file or a catalog, streamed chunk by chunk.

Each pixel shows the highest point that falls in it (what a plane sees): its class (ASPRS colours,
with a legend of the classes present and their share of the points), its height (a colour ramp over
the 2nd-98th percentile of the pixels' top heights), or the mean intensity of all its points (grey
ramp, same percentiles). North is up; x and y are the files' own coordinates (a catalog must share
one CRS). Memory is the raster, never the points: a few bytes per pixel (32 MB at 2048 x 2048).
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fgcloud.classes import class_name
from fgcloud.errors import InputError, OptionError

BY = ("class", "height", "intensity")
#: the usual ASPRS colours (PDAL/QGIS/CloudCompare palettes agree on the common ones)
CLASS_COLOURS = {
    0: (190, 190, 190), 1: (170, 170, 170), 2: (166, 112, 60), 3: (170, 220, 110), 4: (80, 180, 60),
    5: (20, 110, 30), 6: (220, 50, 40), 7: (255, 0, 255), 8: (255, 200, 0), 9: (40, 110, 230),
    10: (100, 70, 40), 11: (70, 70, 70), 12: (200, 200, 0), 13: (255, 160, 0), 14: (255, 230, 0),
    15: (150, 40, 150), 16: (255, 120, 200), 17: (250, 210, 40), 18: (255, 120, 255),
    64: (120, 60, 20), 65: (255, 80, 160), 66: (0, 200, 200), 67: (240, 120, 60),
}
#: a perceptual ramp (viridis at five stops), interpolated
RAMP = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], dtype=np.float64)
BACKGROUND = (255, 255, 255)
LEGEND_WIDTH = 300


@dataclass
class Raster:
    """The accumulated top-down view: per pixel the top height and the value there, or sums."""

    x0: float
    y1: float
    pixel: float
    width: int
    height: int
    by: str

    def __post_init__(self) -> None:
        n = self.width * self.height
        self.top = np.full(n, -np.inf)
        self.value = np.zeros(n, dtype=np.int32)  # class code at the top (class)
        self.total = np.zeros(n) if self.by == "intensity" else None
        self.count = np.zeros(n, dtype=np.int64) if self.by == "intensity" else None
        self.classes: dict[int, int] = {}
        self.points = 0

    def add(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, values: np.ndarray | None) -> None:
        ix = np.clip(((x - self.x0) / self.pixel).astype(np.int64), 0, self.width - 1)
        iy = np.clip(((self.y1 - y) / self.pixel).astype(np.int64), 0, self.height - 1)
        lin = iy * self.width + ix
        self.points += len(lin)
        if self.by == "intensity":
            self.total += np.bincount(lin, weights=values, minlength=len(self.total))
            self.count += np.bincount(lin, minlength=len(self.count))
            self._top(lin, z, None)
            return
        if self.by == "class":
            codes, counts = np.unique(values, return_counts=True)
            for c, n in zip(codes.tolist(), counts.tolist(), strict=True):
                self.classes[c] = self.classes.get(c, 0) + n
        self._top(lin, z, values)

    def _top(self, lin: np.ndarray, z: np.ndarray, values: np.ndarray | None) -> None:
        order = np.lexsort((z, lin))  # by pixel, then height: the last of a pixel is its top
        lin_s = lin[order]
        last = np.r_[lin_s[1:] != lin_s[:-1], True]
        pixels, tops = lin_s[last], z[order][last]
        better = tops >= self.top[pixels]  # ties: the later point, as within a chunk (chunk-size invariant)
        self.top[pixels[better]] = tops[better]
        if values is not None:
            self.value[pixels[better]] = values[order][last][better]

    def rgb(self) -> tuple[np.ndarray, dict]:
        """(height, width, 3) uint8 image and what the legend needs."""
        filled = np.isfinite(self.top)
        image = np.empty((len(self.top), 3), dtype=np.uint8)
        image[:] = BACKGROUND
        info: dict = {}
        if self.by == "class":
            codes = self.value[filled]
            lut = np.zeros((256, 3), dtype=np.uint8)
            for c in range(256):
                lut[c] = CLASS_COLOURS.get(c, _hashed_colour(c))
            image[filled] = lut[np.clip(codes, 0, 255)]
            info["classes"] = dict(sorted(self.classes.items()))
        else:
            data = self.top if self.by == "height" else np.divide(
                self.total, self.count, out=np.zeros_like(self.total), where=self.count > 0)
            values = data[filled]
            lo, hi = (np.percentile(values, [2, 98]) if len(values) else (0.0, 1.0))
            hi = hi if hi > lo else lo + 1.0
            t = np.clip((values - lo) / (hi - lo), 0.0, 1.0)
            image[filled] = _ramp(t) if self.by == "height" else np.repeat((t * 255).astype(np.uint8)[:, None], 3, 1)
            info["range"] = (float(lo), float(hi))
        return image.reshape(self.height, self.width, 3), info


def _hashed_colour(code: int) -> tuple[int, int, int]:
    rng = np.random.default_rng(code)
    return tuple(int(v) for v in rng.integers(40, 230, 3))


def _ramp(t: np.ndarray) -> np.ndarray:
    pos = t * (len(RAMP) - 1)
    i = np.minimum(pos.astype(np.int64), len(RAMP) - 2)
    f = (pos - i)[:, None]
    return (RAMP[i] * (1 - f) + RAMP[i + 1] * f).round().astype(np.uint8)


def extent(clouds: Sequence) -> tuple[float, float, float, float]:
    """The xy box of the clouds' headers (their own coordinates)."""
    mins = np.min([c.header.mins[:2] for c in clouds], axis=0)
    maxs = np.max([c.header.maxs[:2] for c in clouds], axis=0)
    return float(mins[0]), float(mins[1]), float(maxs[0]), float(maxs[1])


def render(clouds: Sequence, by: str = "class", size: int = 2048, progress=None, class_dim: str = "classification") -> bytes:
    """The PNG bytes of the top-down view of ``clouds`` (streamed), legend included. ``class_dim``: the
    dimension holding the class codes (``segment --write extra-dim`` draws its ``pred_class``)."""
    if by not in BY:
        raise OptionError(f"--by must be one of {', '.join(BY)} (got {by!r})")
    if not 16 <= size <= 16384:
        raise OptionError(f"--size must be 16-16384 pixels (got {size})")
    live = [c for c in clouds if c.point_count]
    if not live:
        raise InputError(f"{clouds[0].name}: no points to draw" if len(clouds) == 1 else
                         f"the {len(clouds)} inputs have no points to draw")
    crss = {c.crs.key: c.crs.name for c in live if c.crs.name}  # one EPSG code under two names is one CRS
    units = set(crss.values())
    if len(crss) > 1:
        raise InputError(f"the inputs are in {len(crss)} different CRSs ({', '.join(sorted(units)[:3])}): a preview "
                         "draws one CRS; preview them one by one")
    x0, y0, x1, y1 = extent(live)
    span = max(x1 - x0, y1 - y0)
    if not math.isfinite(span):
        raise InputError(f"{live[0].name}: the header's bounds are not finite")
    # pixels no smaller than 1.5 mean point spacings (else a sparse file is a scatter of dots); the raster
    # is then enlarged by a whole factor towards ``size``
    points = sum(c.point_count for c in live)
    spacing = math.sqrt(max(x1 - x0, 1e-9) * max(y1 - y0, 1e-9) / points)
    pixel = max(span / size, 1.5 * spacing) if span > 0 else 1.0
    raster = Raster(x0, y1, pixel, max(1, math.ceil((x1 - x0) / pixel)), max(1, math.ceil((y1 - y0) / pixel)), by)
    for cloud in live:
        dims = set(cloud.header.point_format.dimension_names)  # a generator: read once, tested per chunk
        if by == "intensity" and "intensity" not in dims:
            raise InputError(f"{cloud.name}: has no intensity to draw (--by intensity)")
        for rec in cloud.chunks():
            x, y, z = np.asarray(rec.x), np.asarray(rec.y), np.asarray(rec.z)
            values = None
            if by == "class":
                # a dimension of a later Extra Bytes VLR (segment's pred_class beside IGN's two): from the bytes
                found = rec[class_dim] if class_dim in dims else cloud.layout.extra_values(rec, class_dim)
                if found is None:
                    raise InputError(f"{cloud.name}: has no {class_dim} dimension to draw")
                values = np.asarray(found).astype(np.int32)
            elif by == "intensity":
                values = np.asarray(rec.intensity).astype(np.float64)
            raster.add(x, y, z, values)
            if progress:
                progress("preview", len(rec))
    image, info = raster.rgb()
    names = [Path(c.name).name for c in live]
    title = names[0] if len(names) == 1 else f"{len(names)} files"
    # enlarged (nearest) so that the longer side is ``size`` pixels
    factor = size / max(raster.width, raster.height)
    if factor != 1:
        from PIL import Image

        shape = (max(1, round(raster.width * factor)), max(1, round(raster.height * factor)))
        image = np.asarray(Image.fromarray(image, "RGB").resize(shape, Image.Resampling.NEAREST))
    per_unit = {c.crs.metres_per_unit for c in live}
    unit = {1.0: "m", 0.3048: "ft", 1200 / 3937: "US ft"}.get(next(iter(per_unit)), "file units") \
        if len(per_unit) == 1 and None not in per_unit else "file units"
    return _png(image, info, raster, title, units, by, factor, unit)


def _png(image: np.ndarray, info: dict, raster: Raster, title: str, crs_names: set, by: str, factor: float,
         unit: str) -> bytes:
    from PIL import Image, ImageDraw, ImageFont

    h, w = image.shape[:2]
    panel_h = max(h, 360)
    canvas = Image.new("RGB", (w + LEGEND_WIDTH, panel_h), BACKGROUND)
    canvas.paste(Image.fromarray(image, "RGB"), (0, 0))
    draw = ImageDraw.Draw(canvas)
    try:
        font = ImageFont.load_default(size=14)
    except TypeError:  # Pillow < 10.1: a fixed bitmap font
        font = ImageFont.load_default()
    left, y = w + 12, 10

    def line(text: str, colour=(0, 0, 0)) -> None:
        nonlocal y
        draw.text((left, y), text[:36], fill=colour, font=font)
        y += 18

    line(title if len(title) <= 36 else "..." + title[-33:])
    line(f"{raster.points:,} points, north up")
    line(f"pixel {raster.pixel:.3g} {unit}" + (f" (drawn x{factor:.3g})" if factor > 1 else ""))
    name = next(iter(crs_names)) if crs_names else "no CRS (coordinates as stored)"
    for start in range(0, min(len(name), 68), 34):  # at most two lines of the panel's width
        line(name[start:start + 34])
    y += 8
    if by == "class":
        total = sum(info["classes"].values()) or 1
        for code, n in info["classes"].items():
            colour = CLASS_COLOURS.get(code, _hashed_colour(code))
            draw.rectangle((left, y + 2, left + 14, y + 14), fill=colour, outline=(0, 0, 0))
            # the share first: a long class name is what gets cut at the panel's edge
            draw.text((left + 20, y), f"{code} {100 * n / total:.1f}% {class_name(code)}"[:34], fill=(0, 0, 0),
                      font=font)
            y += 18
            if y > panel_h - 60:
                line("...")
                break
    else:
        lo, hi = info["range"]
        line("top height" if by == "height" else "mean intensity")
        ramp = np.linspace(1.0, 0.0, 160)
        colours = _ramp(ramp) if by == "height" else np.repeat((ramp * 255).astype(np.uint8)[:, None], 3, 1)
        for i, c in enumerate(colours):
            draw.line((left, y + i, left + 24, y + i), fill=tuple(int(v) for v in c))
        draw.text((left + 32, y), f"{hi:.2f}", fill=(0, 0, 0), font=font)
        draw.text((left + 32, y + 146), f"{lo:.2f}", fill=(0, 0, 0), font=font)
        y += 170
    # a scale bar: a round length near a fifth of the raster's width
    drawn = raster.pixel / factor  # ground size of one pixel of the image
    length = max(drawn * w / 5, 1e-9)
    decade = 10 ** math.floor(math.log10(length))
    nice = max(m * decade for m in (1, 2, 5) if m * decade <= length)
    bar = max(1, round(nice / drawn))
    yb = panel_h - 30
    draw.rectangle((left, yb, left + min(bar, LEGEND_WIDTH - 24), yb + 6), fill=(0, 0, 0))
    draw.text((left, yb + 8), f"{nice:g} {unit}" + ("" if bar <= LEGEND_WIDTH - 24 else " (clipped)"),
              fill=(0, 0, 0), font=font)
    out = io.BytesIO()
    canvas.save(out, format="PNG", optimize=False)
    return out.getvalue()


def check_png_target(target: str, stdout: bool = True) -> None:
    if (target == "-" and not stdout) or (target != "-" and not target.lower().endswith(".png")):
        raise OptionError(f"{target}: a preview is a PNG image: give a .png file name"
                          + (" (or '-' for stdout)" if stdout else ""))
