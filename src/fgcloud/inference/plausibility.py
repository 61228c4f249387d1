"""The collapse guard: do a file's predicted classes agree with what the cloud itself says?

A model that meets data unlike its training data can write a whole file as one class (issue #28: two
unseen surveys came out 99.99% building, without a word). The cloud carries its own evidence, independent
of the network: the DTM (SMRF, ``fgcloud.ground``) says which points lie on the terrain and which stand
more than 2 m above it, and the return numbers say which points are last returns. ``segment`` tallies, on
every run, each predicted class against those height bands (``Tally``), and ``judge`` compares:

* **one class**: a class takes >= ``one_class`` of the file, and the DTM disagrees: it is ground on a file with
  >= ``min_band`` of its points 2 m above the DTM, or another class on a file with >= ``min_band`` on the terrain
  (a flat field may well be 95% ground, a rooftop scan 98% building);
* **no ground**: the DTM finds >= ``terrain_band`` of the points on the terrain, but fewer than
  ``ground_kept`` of those are labelled ground or water (a file written all vegetation or all building; a
  shrubland labelled low vegetation keeps a quarter of its terrain points ground: Hawaii, 0.24);
* **elevated ground**: >= ``min_band`` of the points stand more than 2 m above the DTM, and more than
  ``elevated_ground`` of them are labelled ground (roofs and canopy as terrain);
* **canopy as building**: >= ``min_band`` of the points are first or intermediate returns of multi-return
  pulses more than 2 m above the DTM (what a laser sees of a penetrable surface: trees), and more than
  ``canopy_building`` of them are labelled building (a roof returns one echo; its edges are a minority).

Any of them makes the labels implausible: one warning line naming the shares, ``"plausibility"`` in the
report, and exit 3 under ``--strict`` (nothing written).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: height bands above the DTM, metres: below -0.5, on the terrain (|h| <= 0.5), 0.5-2, above 2
BAND_EDGES = (-0.5, 0.5, 2.0)
BANDS = ("below", "terrain", "low", "elevated")


@dataclass(frozen=True)
class GuardBounds:
    """Where the predicted shares and the cloud's own evidence are said to disagree (module docstring)."""

    one_class: float = 0.95
    min_band: float = 0.05
    terrain_band: float = 0.2
    ground_kept: float = 0.2
    elevated_ground: float = 0.5
    canopy_building: float = 0.8


class Tally:
    """Counts of points per (height band, last return or not, predicted class)."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = tuple(names)
        self.counts = np.zeros((len(BANDS), 2, len(names)), dtype=np.int64)

    def add(self, pred: np.ndarray, hag: np.ndarray, last: np.ndarray) -> None:
        """``pred`` (n,) class indices, ``hag`` (n,) metres above the DTM, ``last`` (n,) bool."""
        band = np.searchsorted(np.asarray(BAND_EDGES, np.float32), np.asarray(hag, np.float32), side="left")
        flat = (band * 2 + np.asarray(last, np.int64)) * len(self.names) + np.asarray(pred, np.int64)
        self.counts += np.bincount(flat, minlength=self.counts.size).reshape(self.counts.shape)


def judge(tally: Tally, bounds: GuardBounds = GuardBounds()) -> dict:
    """The plausibility of a tally: shares, evidence, the checks that failed and one warning text (or None)."""
    c = tally.counts
    names = tally.names
    total = int(c.sum())
    out: dict = {"points": total, "bounds": asdict(bounds), "failed": [], "plausible": True, "warning": None}
    if total == 0:
        return out
    per_class = c.sum(axis=(0, 1))
    shares = {n: float(v) / total for n, v in zip(names, per_class, strict=True)}
    band_share = {b: float(c[i].sum()) / total for i, b in enumerate(BANDS)}
    terrain = c[BANDS.index("terrain")].sum(axis=0)
    elevated = c[BANDS.index("elevated")].sum(axis=0)
    canopy = c[BANDS.index("elevated"), 0]  # not last returns
    gi = names.index("ground") if "ground" in names else None
    bi = names.index("building") if "building" in names else None
    wi = names.index("water") if "water" in names else None
    evidence = {"dtm_bands": band_share, "elevated_early_returns": float(canopy.sum()) / total}
    if bi is not None:
        evidence["elevated_early_returns_labelled_building"] = float(canopy[bi]) / max(int(canopy.sum()), 1)
    if gi is not None:
        ground_like = terrain[gi] + (terrain[wi] if wi is not None else 0)
        evidence["terrain_labelled_ground_or_water"] = float(ground_like) / max(int(terrain.sum()), 1)
        evidence["elevated_labelled_ground"] = float(elevated[gi]) / max(int(elevated.sum()), 1)
    out.update(shares=shares, evidence=evidence)
    failed = []
    top = max(shares, key=shares.get)
    # a file that is nearly all ground is a flat field; one that is nearly all roof or canopy, with no terrain
    # the DTM can find, is a rooftop or canopy scan: one class is implausible only against the DTM's evidence
    agrees = band_share["elevated"] < bounds.min_band if top == "ground" else band_share["terrain"] < bounds.min_band
    if shares[top] >= bounds.one_class and not agrees:
        failed.append(f"{shares[top]:.1%} of the points labelled {top}, where the DTM puts "
                      f"{band_share['terrain']:.0%} on the terrain and {band_share['elevated']:.0%} more than 2 m above it")
    if gi is not None:
        if (band_share["terrain"] >= bounds.terrain_band
                and evidence["terrain_labelled_ground_or_water"] < bounds.ground_kept):
            failed.append(f"{band_share['terrain']:.0%} of the points lie on the DTM but only "
                          f"{evidence['terrain_labelled_ground_or_water']:.0%} of them are labelled ground or water")
        if band_share["elevated"] >= bounds.min_band and evidence["elevated_labelled_ground"] > bounds.elevated_ground:
            failed.append(f"{evidence['elevated_labelled_ground']:.0%} of the points more than 2 m above the DTM "
                          f"({band_share['elevated']:.0%} of the file) are labelled ground")
    if bi is not None and (evidence["elevated_early_returns"] >= bounds.min_band
                           and evidence["elevated_early_returns_labelled_building"] > bounds.canopy_building):
        failed.append(f"{evidence['elevated_early_returns_labelled_building']:.0%} of the early returns of multi-return "
                      f"pulses more than 2 m above the DTM ({evidence['elevated_early_returns']:.0%} of the file: canopy, "
                      "as a laser sees it) are labelled building")
    if failed:
        listed = ", ".join(f"{n} {s:.1%}" for n, s in sorted(shares.items(), key=lambda kv: -kv[1]) if s > 0)
        out.update(failed=failed, plausible=False,
                   warning=f"implausible labels: {'; '.join(failed)} (labels: {listed}); the model may not suit this "
                           "survey: try another --weights, or check the file's units and noise")
    return out
