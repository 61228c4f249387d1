"""What training reads: labelled files as ``LabelledCloud`` (blocks, labels, heights above the DTM, their
domain), crops of them, and the augmentation a crop gets."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fgcloud.classes import ClassMap
from fgcloud.io import open_cloud
from fgcloud.models.inputs import intensity_scale
from fgcloud.tiling.tiled import BLOCK_DTYPE, metric_factors, to_block
from fgcloud.training.config import TrainConfig


@dataclass
class LabelledCloud:
    """A whole labelled file in memory (training files are small), as BLOCK_DTYPE + model labels."""

    name: str
    block: np.ndarray
    labels: np.ndarray
    intensity_scale: float = 1.0  # the file's, as segment computes it (feature set v2)
    hag: np.ndarray | None = None  # height above the file's DTM, metres (feature set v3)
    source: str = "asprs"
    stats: dict = field(default_factory=dict)  # what the file looks like to the model (``domain_stats``)
    ignored_ground: int = 0  # ground labels ignored by ``ambiguous_ground_hag``
    read_vegetation: int = 0  # unclassified points read as vegetation by ``unlabelled_vegetation_hag``



def domain_stats(block: np.ndarray, density: float, intensity_scale: float) -> dict:
    """What a file looks like to the model: density, intensity, returns (stored per training file in
    checkpoints; ``segment`` compares every input with them)."""
    nr = block["number_of_returns"]
    return {"points": int(len(block)), "density": float(density), "intensity_scale": float(intensity_scale),
            "intensity_present": bool((block["intensity"] > 0).any()),
            "multi_return": float((nr > 1).mean()) if len(block) else 0.0}



#: ASPRS low vegetation (IGN too): a file holding it tells low plants from ground
LOW_VEGETATION = 3

#: sources whose unclassified code (1) holds the vegetation they do not label (AHN: trees are in 1 with
#: street furniture and the rest), read as vegetation by ``unlabelled_vegetation_hag``
VEGETATION_IN_UNCLASSIFIED = frozenset({"ahn"})
UNCLASSIFIED = 1



def load_labelled(path: str, class_map: ClassMap, label_fraction: float = 1.0, seed: int = 0, *,
                  source: str = "asprs", feature_set: str = "v2", ground: dict | None = None,
                  ambiguous_ground_hag: float = 0.0, unlabelled_vegetation_hag: float = 0.0) -> LabelledCloud:
    """A labelled file as training reads it. With ``ambiguous_ground_hag`` > 0, a file without low
    vegetation labels (``LOW_VEGETATION``, or a source whose codes have none: ahn, ground) keeps
    its ground labels only up to that height above its DTM; the ones above are ignored. With
    ``unlabelled_vegetation_hag`` > 0, a source of ``VEGETATION_IN_UNCLASSIFIED`` has its unclassified
    points that stand at least that high above its DTM, in pulses of several returns, read as vegetation
    (a tree's returns; a lamp post's or a wall's are single)."""
    from fgcloud.ground.dtm import GroundConfig, dtm_of_points, occupied_density
    from fgcloud.models.inputs import DTM_FEATURE_SETS

    cloud = open_cloud(path)
    factors = metric_factors(cloud)
    parts, labels, unclassified = [], [], []
    low_vegetation = False
    origin = np.floor(np.asarray(cloud.header.mins) * np.array([factors[0], factors[0], factors[1]]))
    start = 0
    cmap = class_map.for_source(source)
    for rec in cloud.chunks():
        parts.append(to_block(rec, factors, origin, start))
        codes = np.asarray(rec.classification)
        labels.append(cmap.to_model(codes))
        unclassified.append(codes == UNCLASSIFIED)
        low_vegetation |= bool((codes == LOW_VEGETATION).any())
        start += len(rec)
    block = np.concatenate(parts) if parts else np.empty(0, BLOCK_DTYPE)
    lab = np.concatenate(labels) if labels else np.empty(0, np.int64)
    density = occupied_density(block["x"], block["y"]) if len(block) else 0.0
    hag, ignored, vegetation = None, 0, 0
    ambiguous = (ambiguous_ground_hag > 0 and "ground" in class_map.names
                 and (source in ("ahn", "ground") or not low_vegetation))
    trees = (unlabelled_vegetation_hag > 0 and "vegetation" in class_map.names
             and source in VEGETATION_IN_UNCLASSIFIED)
    if (feature_set in DTM_FEATURE_SETS or ambiguous or trees) and len(block):
        dtm = dtm_of_points(block["x"], block["y"], block["z"], GroundConfig(**(ground or {})), density=density)
        hag = dtm.height(block["x"], block["y"], block["z"])
        if ambiguous:
            above = (lab == class_map.names.index("ground")) & (hag > ambiguous_ground_hag)
            ignored = int(above.sum())
            lab = np.where(above, -1, lab)
        if trees:
            tree = (np.concatenate(unclassified) & (lab < 0) & (hag >= unlabelled_vegetation_hag)
                    & (block["number_of_returns"] > 1))
            vegetation = int(tree.sum())
            lab = np.where(tree, class_map.names.index("vegetation"), lab)
        if feature_set not in DTM_FEATURE_SETS:
            hag = None
    if label_fraction < 1.0:  # weak supervision: only a random fraction of the labels is seen
        rng = np.random.default_rng(seed)
        hidden = rng.random(len(lab)) >= label_fraction
        lab = np.where(hidden, -1, lab)
    scale = intensity_scale(block["intensity"])
    return LabelledCloud(cloud.name, block, lab, scale, hag, source, domain_stats(block, density, scale), ignored,
                         vegetation)



#: the fewest points a crop thinned whole keeps (``crop_indices(..., whole=True)``)
THIN_FLOOR = 512


def crop_indices(cloud: LabelledCloud, n: int, rng: np.random.Generator, keep: float = 1.0,
                 centre: int | None = None, whole: bool = False) -> np.ndarray:
    """Indices of the ``n / keep`` points nearest in xy to a centre point (``centre``, else a random
    labelled point; all points if fewer), of which a random ``n`` are kept when ``keep < 1`` (the same
    place at a lower density). A file with fewer than ``n / keep`` points keeps ``n`` of them, a higher
    density than ``keep`` asks for; with ``whole`` it keeps the fraction ``keep`` of them (at least
    ``THIN_FLOOR``). Sorted."""
    m = min(len(cloud.block), math.ceil(n / keep))
    if len(cloud.block) <= m:
        sel = np.arange(len(cloud.block))
        if whole and keep < 1.0:
            n = min(n, max(THIN_FLOOR, round(keep * len(sel))))
    else:
        if centre is None:
            valid = np.flatnonzero(cloud.labels >= 0)
            centre = int(rng.choice(valid)) if len(valid) else int(rng.integers(len(cloud.block)))
        c = cloud.block[centre]
        d2 = (cloud.block["x"] - c["x"]) ** 2 + (cloud.block["y"] - c["y"]) ** 2
        sel = np.argpartition(d2, m)[:m]
    if keep < 1.0 and len(sel) > n:
        sel = rng.choice(sel, n, replace=False)
    return np.sort(sel)



def random_crop(cloud: LabelledCloud, n: int, rng: np.random.Generator,
                keep: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A crop's points and labels (``crop_indices``)."""
    sel = crop_indices(cloud, n, rng, keep)
    return cloud.block[sel].copy(), cloud.labels[sel].copy()



class CropSampler:
    """Where the next training crop comes from: a file (uniform or by size) and a centre point, or
    with ``centres = "class"`` a class first (uniform over the classes present in training), then
    a file holding it (by its count there) and one of its points."""

    def __init__(self, clouds: list[LabelledCloud], cfg: TrainConfig, n_classes: int,
                 factors: list[float] | None = None) -> None:
        self.clouds = clouds
        self.cfg = cfg
        self.factors = np.asarray(factors if factors is not None else [1.0] * len(clouds), np.float64)
        weights = np.array([len(c.block) if cfg.file_sampling == "size" else 1.0 for c in clouds], np.float64)
        weights = weights * self.factors
        self.file_weights = weights / weights.sum()
        self.by_class = [[np.flatnonzero(c.labels == k) for c in clouds] for k in range(n_classes)]
        self.present = [k for k in range(n_classes) if any(len(ix) for ix in self.by_class[k])]
        counts = np.array([sum(len(ix) for ix in self.by_class[k]) for k in self.present], np.float64)
        weights = counts ** cfg.centres_power
        self.class_p = weights / weights.sum() if len(weights) else weights

    def draw(self, rng: np.random.Generator) -> tuple[int, int | None]:
        """(file index, centre point index or None for a random labelled point)."""
        if self.cfg.centres == "class" and self.present:
            k = self.present[int(rng.choice(len(self.present), p=self.class_p))]
            counts = np.array([len(ix) for ix in self.by_class[k]], np.float64) * self.factors
            f = int(rng.choice(len(self.clouds), p=counts / counts.sum()))
            ix = self.by_class[k][f]
            return f, int(ix[int(rng.integers(len(ix)))])
        return int(rng.choice(len(self.clouds), p=self.file_weights)), None



def drop_channels(block: np.ndarray, cfg: TrainConfig, rng: np.random.Generator) -> np.ndarray:
    """Input-channel dropout (in place on a crop's copy): what other sensors do not give."""
    if cfg.single_return and rng.random() < cfg.single_return:
        block["return_number"] = 1
        block["number_of_returns"] = 1
    if cfg.intensity_drop and rng.random() < cfg.intensity_drop:
        block["intensity"] = 0
    elif cfg.intensity_jitter and rng.random() < cfg.intensity_jitter:
        factor = math.exp(rng.uniform(math.log(0.5), math.log(2.0)))
        block["intensity"] = np.clip(np.round(block["intensity"] * factor), 0, 65535).astype(np.uint16)
    return block



def crop_keep(cfg: TrainConfig, rng: np.random.Generator, density: float | None = None) -> float:
    """The kept fraction of the next training crop: 1, or with probability ``cfg.decimate`` a
    log-uniform draw in [decimate_min, 1]; with ``decimate_density_min`` > 0, a density drawn log-uniform
    in [decimate_density_min, decimate_density_max] over the file's ``density`` (points per m2), at most 1."""
    if cfg.decimate <= 0 or rng.random() >= cfg.decimate:
        return 1.0
    if cfg.decimate_density_min > 0:
        target = math.exp(rng.uniform(math.log(cfg.decimate_density_min), math.log(cfg.decimate_density_max)))
        return float(min(1.0, target / density)) if density and density > 0 else 1.0
    return float(math.exp(rng.uniform(math.log(cfg.decimate_min), 0.0)))



def augment(block: np.ndarray, cfg: TrainConfig, rng: np.random.Generator,
            hag: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Rotation, scaling and jitter of a crop; heights above ground scale with z."""
    xyz = np.stack([block["x"], block["y"], block["z"]], axis=1)
    xyz -= xyz.mean(axis=0)
    if cfg.rotation == "all":
        q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        rot = q * np.sign(np.linalg.det(q))
    else:
        a = rng.uniform(0, 2 * math.pi)
        rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    scale = rng.uniform(*cfg.scale)
    xyz = xyz @ rot.T * scale + rng.normal(0, cfg.jitter, size=xyz.shape)
    out = block.copy()
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return out, (hag * scale if hag is not None else None)
