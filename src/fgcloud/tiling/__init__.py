"""Out-of-core tiling: spatial tiles with halos, and running jobs over them."""

from fgcloud.tiling.tiled import BLOCK_DTYPE, DEFAULT_TILE_POINTS, Tile, TiledCloud, workdir_for

__all__ = ["BLOCK_DTYPE", "DEFAULT_TILE_POINTS", "Tile", "TiledCloud", "workdir_for"]
