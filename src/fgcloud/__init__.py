"""fgcloud: FG-Net noise filtering, sampling and semantic segmentation for huge LiDAR files."""

__version__ = "0.1.0"
