"""Rasters of point clouds (DTM, DSM, CHM, density, class) as GeoTIFF, streamed over the records.

``fgcloud.raster.rasterize`` holds the library function (``run_raster``, ``raster_band``); this package
imports nothing heavy, so that the CLI starts without numba or GDAL.
"""

from fgcloud.raster.kinds import Kind

__all__ = ["Kind"]
