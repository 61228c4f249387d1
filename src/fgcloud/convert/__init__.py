"""Public datasets (SemanticKITTI, S3DIS, Semantic3D, NPM3D, Toronto-3D, DALES) to LAS/LAZ 1.4.

``convert(dataset, inputs, output)`` (``batch.py``) writes one LAS/LAZ per scan, room or file, with
``classification`` through the dataset's class table (``tables.py``) and the original ids as extra
dimensions. One reader per dataset layout (``kitti``, ``s3dis``, ``semantic3d``, ``plyclouds``) behind
the ``Source`` interface (``source.py``); one writer for all (``points.py``). Layouts and sources:
docs/datasets.md.
"""

from fgcloud.datasets import TABLES, Dataset, DatasetTable, table

__all__ = ["TABLES", "ConvertReport", "Dataset", "DatasetTable", "convert", "plan", "table"]


def __getattr__(name: str):
    # the readers and writer (laspy, 0.2 s) load on first use: the CLI imports the class tables at start-up
    if name in ("ConvertReport", "convert", "plan"):
        from fgcloud.convert import batch

        return getattr(batch, name)
    raise AttributeError(f"module 'fgcloud.convert' has no attribute {name!r}")
