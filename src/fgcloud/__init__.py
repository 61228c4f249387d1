"""fgcloud: FG-Net noise filtering, sampling and semantic segmentation for huge LiDAR files."""

__version__ = "0.1.0"

# numba kernels are cached on first use: where the installed package is read-only, elsewhere (see the module)
from fgcloud._numba_cache import configure as _configure_numba_cache  # noqa: E402

_configure_numba_cache()
