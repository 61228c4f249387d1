"""Point-cloud I/O: readers, writers and CRS facts for LAS, LAZ, COPC and PLY."""

from fgcloud.io.crs import CrsInfo, crs_info
from fgcloud.io.reader import DEFAULT_CHUNK, STDIO, PointCloud, open_cloud, open_clouds
from fgcloud.io.writer import check_target, format_for, output_header, write_cloud

__all__ = [
    "DEFAULT_CHUNK",
    "STDIO",
    "CrsInfo",
    "PointCloud",
    "check_target",
    "crs_info",
    "format_for",
    "open_cloud",
    "open_clouds",
    "output_header",
    "write_cloud",
]
