"""GeoTIFF bytes through rasterio (GDAL): a cloud-optimised GeoTIFF with the CRS and the nodata value.

Why rasterio and not tifffile + pyproj: GDAL's COG driver lays the file out (tiles, overviews, the
IFDs first) in one call, and GDAL turns any pyproj CRS (compound Lambert-93 + NGF-IGN69, US feet)
into the GeoTIFF keys every GIS reads; with tifffile the GeoKey directory would be written by hand
for each kind of CRS. rasterio is an optional dependency (``pip install 'fgcloud[raster]'``): its
wheel carries GDAL (~110 MB installed), which ``filter``, ``sample`` and ``segment`` do not need.
"""

from __future__ import annotations

import numpy as np

from fgcloud.errors import OptionError
from fgcloud.raster.grid import Grid


def require_rasterio():
    try:
        import rasterio
    except ImportError:
        raise OptionError("fgcloud raster writes GeoTIFF through rasterio: pip install 'fgcloud[raster]'") from None
    return rasterio


def geotiff_bytes(data: np.ndarray, grid: Grid, crs_wkt: str | None, nodata: float | int,
                  description: str) -> bytes:
    """One band ``data`` ((nrows, ncols), north first) on ``grid`` as COG bytes (DEFLATE, 512-pixel tiles)."""
    rasterio = require_rasterio()
    from affine import Affine
    from rasterio.io import MemoryFile

    profile = {"driver": "COG", "width": grid.ncols, "height": grid.nrows, "count": 1, "dtype": data.dtype.name,
               "nodata": nodata, "transform": Affine(*grid.affine()), "compress": "DEFLATE", "blocksize": 512}
    if crs_wkt:
        profile["crs"] = rasterio.crs.CRS.from_wkt(crs_wkt)
    with rasterio.Env(GDAL_NUM_THREADS="2"), MemoryFile() as memory:
        with memory.open(**profile) as dst:
            dst.write(data, 1)
            dst.set_band_description(1, description)
            dst.update_tags(SOFTWARE_NAME="fgcloud")
        return bytes(memory.read())
