"""Can the producers' noise labels in ../shared/data be learned? (issue #29, item 3: a learned noise class.)

Leave one file out: a random forest (100 trees, balanced classes) fitted on the labelled-noise files but one,
scored on that one, per point: noise (the file's noise codes: ASPRS 7/18, IGN 65) against the rest. Features,
all per point and sensor-free where they can be: the intensity's rank in its file, the return ratio, the number
of returns, the height above the SMRF DTM (``ground.dtm.dtm_of_points``), the height above / below the lowest /
highest / median of the 16 nearest points in xy, the distance to the 16th neighbour in xy and the 8th in 3D.
Printed per held-out file: precision and recall at probability 0.5, and the best F1 over every threshold (an
optimistic figure: the threshold is chosen on the held-out file itself).

    nice -n 5 python benchmarks/noise_learned.py
"""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
from scipy.spatial import cKDTree
from sklearn.ensemble import RandomForestClassifier

from fgcloud.ground.dtm import GroundConfig, dtm_of_points

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
FILES = [("als/ign/St_Barth_RGAF09_UTM20N_IGN_1988_SB_subset_100m.laz", (7,)),
         ("als/dk/1km_6171_727_decimated.las", (7, 18)),
         ("als/ign/test_semis_2021_0382_6565_LA93_IGN69_cropped.laz", (65,)), ("io/crop_duplicate.laz", (65,)),
         ("als/ign/las_with_several_extra_byte_bloc.laz", (65,)),
         ("als/ign/lidar-prod/prio4_two_bridges_with_probas.las", (65,)),
         ("als/de/nrw/3dm_32_291_5744_1_nw_potree-merged_sw400m.laz", (18,))]


def features(rel: str, codes: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(n, 9) features and (n,) noise truth of one file."""
    las = laspy.read(SHARED / rel)
    truth = np.isin(np.asarray(las.classification), codes)
    x, y, z = (np.asarray(v, np.float64) for v in (las.x, las.y, las.z))
    inten = np.asarray(las.intensity, np.float64)
    rank = np.argsort(np.argsort(inten, kind="stable"), kind="stable") / max(len(inten) - 1, 1)
    rn, nr = np.asarray(las.return_number, float), np.asarray(las.number_of_returns, float)
    area = max(np.ptp(x) * np.ptp(y), 1.0)
    dtm = dtm_of_points(x - x.min(), y - y.min(), z, GroundConfig(), density=len(z) / area)
    hag = dtm.height(x - x.min(), y - y.min(), z)
    d2, idx = cKDTree(np.c_[x, y]).query(np.c_[x, y], k=min(17, len(z)))
    zn = z[idx[:, 1:]]
    d3, _ = cKDTree(np.c_[x, y, z]).query(np.c_[x, y, z], k=min(9, len(z)))
    return np.c_[rank, rn / np.maximum(nr, 1), nr, hag, z - zn.min(1), zn.max(1) - z, z - np.median(zn, 1),
                 d2[:, -1], d3[:, -1]], truth


def main() -> None:
    data = {rel: features(rel, codes) for rel, codes in FILES}
    for rel, (x, truth) in data.items():
        xs = np.concatenate([d[0] for r, d in data.items() if r != rel])
        ys = np.concatenate([d[1] for r, d in data.items() if r != rel])
        rf = RandomForestClassifier(n_estimators=100, min_samples_leaf=5, class_weight="balanced_subsample",
                                    n_jobs=1, random_state=0).fit(xs, ys)
        p = rf.predict_proba(x)[:, 1]
        best = (0.0, 0.0, 0.0)
        for t in np.unique(np.round(p, 3))[::-1]:
            flagged = p >= t
            tp = int((flagged & truth).sum())
            prec, rec = tp / max(flagged.sum(), 1), tp / max(truth.sum(), 1)
            f1 = 2 * prec * rec / max(prec + rec, 1e-9)
            best = max(best, (f1, prec, rec))
        flagged = p >= 0.5
        tp = int((flagged & truth).sum())
        print(f"{Path(rel).name[:40]:40s} noise {int(truth.sum()):4d}  at 0.5: P {tp / max(flagged.sum(), 1):.3f} "
              f"R {tp / max(truth.sum(), 1):.3f}  best F1 {best[0]:.3f} (P {best[1]:.3f} R {best[2]:.3f})", flush=True)


if __name__ == "__main__":
    main()
