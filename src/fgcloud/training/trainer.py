"""``fgcloud train``: crops of labelled files, augmentation, Adam, per-epoch validation, checkpoints.

A step takes one crop (the ``crop_points`` points nearest in xy to a random centre of a random
training file, as RandLA-Net/KPConv do), augments it (rotation about z, or all axes; scaling in
[0.85, 1.15]; jitter), prepares the network input on the CPU and takes one Adam step. The
Gumbel temperature anneals from tau_start to tau_end over the run. Validation runs every
epoch through the same tiled inference path as ``segment`` and ``evaluate``.

Checkpoints (``last.pt``, ``best.pt``) hold the weights, the model config, the class map, the
resolved training config, the optimiser state and the metrics: training resumes from
``last.pt`` and a checkpoint is a complete, self-describing model file.

The parts: ``config`` (the settings and their checks), ``data`` (labelled files, crops, augmentation),
``loop`` (``train``, validation, checkpoints). Their names are importable from here too.
"""

from __future__ import annotations

from fgcloud.training.config import (  # noqa: F401
    _NOT_TRAIN,
    CHOICES,
    CLASSES_KEYS,
    DATA_KEYS,
    ENTRY_KEYS,
    TABLES,
    TrainConfig,
    _check_keys,
    _check_model,
    _check_numbers,
    _kind,
    _unknown,
    checked_class_map,
    load_config,
)
from fgcloud.training.data import (  # noqa: F401
    LOW_VEGETATION,
    CropSampler,
    LabelledCloud,
    augment,
    crop_indices,
    crop_keep,
    domain_stats,
    drop_channels,
    load_labelled,
    random_crop,
)
from fgcloud.training.loop import (  # noqa: F401
    ProgressLog,
    _accumulate,
    _minutes,
    _rng_state,
    _save_average,
    _set_rng_state,
    _val_metrics,
    domain_summary,
    train,
    validate,
)
