"""Point sampling: inverse-density (IDS), random, voxel, FPS; and the network's sampling chain."""

from fgcloud.sampling.stage import METHODS, SampleConfig, SampleReport, run_sample
from fgcloud.spatial.sampling import (
    fps_indices,
    hash_uniform,
    ids_keys,
    random_keys,
    select_top,
    top_m_threshold,
    voxel_winners,
)

__all__ = [
    "METHODS",
    "SampleConfig",
    "SampleReport",
    "fps_indices",
    "hash_uniform",
    "ids_keys",
    "random_keys",
    "run_sample",
    "select_top",
    "top_m_threshold",
    "voxel_winners",
]
