"""A random forest on the network's own inputs, shipped inside a checkpoint beside the network.

``segment`` labels each point from the mean of the network's softmax and the forest's class
probabilities (``Forest.weight`` the forest's share), when the checkpoint holds a forest
(docs/model-selection.md: the leave-one-country-out folds where the forest alone beat the network).
The forest reads the features ``models.inputs.prepare`` computes for the network (feature set v3), so a
tile costs it no neighbour search: only the traversal below.

Stored as plain arrays in the checkpoint's ``"forest"`` table (``torch.load(weights_only=True)``: no
pickle, no scikit-learn at run time), nodes in depth-first order so that a split's left child is the
next node:

- ``feature`` (nodes,) int8: the feature a node splits on, -1 at a leaf;
- ``threshold`` (nodes,) float32: go left when ``x <= threshold`` (scikit-learn's float64 threshold
  rounded down to float32: the same decision for every float32 input);
- ``right`` (nodes,) int32: a split's right child; at a leaf, its row of ``leaf_value``;
- ``leaf_value`` (leaves, classes) uint8: each leaf's class probabilities x 255;
- ``roots`` (trees,) int64: each tree's first node.

A file is checked before use (``Forest.from_state``): every child lies after its parent inside its own
tree, every feature and leaf row in range, so a hostile file cannot index out of bounds or loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit, prange

from fgcloud.errors import InputError

FORMAT = "fgcloud-forest-1"
#: what a forest may be (a hostile file must not make segment run for hours): trees, depth, nodes
MAX_TREES, MAX_DEPTH, MAX_NODES = 1024, 48, 1 << 24
ARRAYS = (("feature", np.int8), ("threshold", np.float32), ("right", np.int32), ("leaf_value", np.uint8),
          ("roots", np.int64))


#: channels ``Forest.network_without`` may hide from the network (docs/model-selection.md, "The network without
#: intensity") and ``Forest.forest_without`` from the forest ("L3"): each is a feature column the network's
#: training drops on some crops, and the forest's channel dropout with it
NETWORK_WITHOUT = ("intensity",)


@dataclass(frozen=True)
class Forest:
    feature: np.ndarray
    threshold: np.ndarray
    right: np.ndarray
    leaf_value: np.ndarray
    roots: np.ndarray
    classes: tuple[str, ...]
    feature_set: str
    n_features: int
    #: the forest's share of each point's probabilities (the network's is 1 - weight)
    weight: float = 0.5
    #: what it was fitted on and with (plain data, for the card and the report)
    meta: dict | None = None
    #: the agreement gate (``gated_weight``): on a tile where the two models disagree, the forest's share grows
    gate: bool = False
    #: input channels the network beside it reads as absent (``NETWORK_WITHOUT``); the forest reads them all
    network_without: tuple[str, ...] = ()
    #: input channels the forest itself reads as absent (the collapse guard's last rung: ``inference.fallback``)
    forest_without: tuple[str, ...] = ()

    @property
    def n_trees(self) -> int:
        return len(self.roots)

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        """(n, classes) float32 class probabilities of (n, n_features) float32 features."""
        x = np.ascontiguousarray(features, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"the forest takes {self.n_features} features a point, got an array of shape {x.shape}")
        if len(x) == 0:
            return np.zeros((0, len(self.classes)), np.float32)
        nodes, depth = self._lockstep
        return _predict(x, nodes, self.right, depth, self.leaf_value, self.roots)

    @cached_property
    def _lockstep(self):
        """The nodes as one packed record each (``NODE``: a step reads one 16-byte record, not four arrays; 1.26x
        faster) and each tree's depth."""
        left, rgt, feat, thr, depth = _lockstep_arrays(self.feature, self.threshold, self.right, self.roots)
        nodes = np.empty(len(left), NODE)
        nodes["left"], nodes["right"], nodes["feat"], nodes["thr"] = left, rgt, feat, thr
        return nodes, depth

    def first_trees(self, k: int) -> Forest:
        """The forest of its first ``k`` trees (scikit-learn grows tree i from the i-th draw of the forest's seed:
        the same as fitting ``n_estimators=k``)."""
        from dataclasses import replace

        if not 1 <= k <= self.n_trees:
            raise ValueError(f"{k} trees of a forest of {self.n_trees}")
        meta = dict(self.meta or {})
        if isinstance(meta.get("params"), dict):
            meta["params"] = {**meta["params"], "n_estimators": k}  # what it equals
        meta["trees_kept"] = k
        end = int(self.roots[k]) if k < self.n_trees else len(self.feature)
        feature, right = self.feature[:end].copy(), self.right[:end].copy()
        leaf = feature < 0
        # the kept leaves' rows, numbered anew (a checked forest may order its leaf rows any way)
        rows, right[leaf] = np.unique(right[leaf], return_inverse=True)
        out = replace(self, feature=feature, threshold=self.threshold[:end].copy(), right=right,
                      leaf_value=self.leaf_value[rows].copy(), roots=self.roots[:k].copy(), meta=meta)
        why = out.problem()
        if why:
            raise ValueError(f"internal error: the first {k} trees are not a valid forest ({why})")
        return out

    def to_state(self) -> dict:
        """The checkpoint's ``"forest"`` table: tensors and plain data only."""
        import torch

        return {"format": FORMAT, "feature": torch.from_numpy(self.feature), "threshold": torch.from_numpy(self.threshold),
                "right": torch.from_numpy(self.right), "leaf_value": torch.from_numpy(self.leaf_value),
                "roots": torch.from_numpy(self.roots), "classes": list(self.classes), "feature_set": self.feature_set,
                "n_features": int(self.n_features), "weight": float(self.weight), "gate": bool(self.gate),
                "meta": dict(self.meta or {}),
                **({"network_without": list(self.network_without)} if self.network_without else {}),
                **({"forest_without": list(self.forest_without)} if self.forest_without else {})}

    @classmethod
    def from_state(cls, table, source: str = "the weights file") -> Forest:
        """The forest of a checkpoint's ``"forest"`` table, checked; a one-line ``InputError`` otherwise."""

        def bad(why: str) -> InputError:
            return InputError(f"{source}: the checkpoint's forest is not valid ({why})")

        if not isinstance(table, dict) or table.get("format") != FORMAT:
            raise bad(f"format {table.get('format') if isinstance(table, dict) else type(table).__name__!r}, "
                      f"expected {FORMAT!r}")
        arrays = {}
        for key, dtype in ARRAYS:
            value = table.get(key)
            if isinstance(value, np.ndarray):  # an ONNX export's metadata (models.export)
                arrays[key] = np.ascontiguousarray(value)
            elif hasattr(value, "numpy") and hasattr(value, "dtype"):
                try:
                    arrays[key] = np.ascontiguousarray((value.detach() if hasattr(value, "detach") else value).numpy())
                except (TypeError, RuntimeError):  # a tensor type numpy has not (bfloat16, ...)
                    raise bad(f"{key!r} is {value.dtype}, expected {np.dtype(dtype)}") from None
            else:
                raise bad(f"no {key!r} tensor")
            if arrays[key].dtype != dtype:
                raise bad(f"{key!r} is {arrays[key].dtype}, expected {np.dtype(dtype)}")
        try:
            classes = tuple(str(c) for c in table["classes"])
            n_features = int(table["n_features"])
            weight = float(table.get("weight", 0.5))
            feature_set = str(table["feature_set"])
        except (KeyError, TypeError, ValueError) as exc:
            raise bad(f"{type(exc).__name__}: {exc}") from None
        gate = table.get("gate", False)  # absent: a forest saved before the gate (session 15) blends at its weight
        if not isinstance(gate, (bool, np.bool_)):
            raise bad(f"its gate is of type {type(gate).__name__}, not true or false")
        gate = bool(gate)
        if not 0.0 <= weight <= 1.0:
            raise bad(f"weight {weight} outside 0..1")
        meta = table.get("meta") or {}
        if not isinstance(meta, dict):
            raise bad(f"its meta is a {type(meta).__name__}, not a table")
        withouts = []
        for key in ("network_without", "forest_without"):
            without = table.get(key, [])
            if not isinstance(without, (list, tuple)) or not all(isinstance(c, str) for c in without) \
                    or not set(without) <= set(NETWORK_WITHOUT):
                raise bad(f"{key} {without!r}: a list of {', '.join(NETWORK_WITHOUT)}")
            withouts.append(tuple(without))
        forest = cls(arrays["feature"], arrays["threshold"], arrays["right"], arrays["leaf_value"], arrays["roots"],
                     classes, feature_set, n_features, weight, dict(meta), gate, *withouts)
        why = forest.problem()
        if why:
            raise bad(why)
        return forest

    def problem(self) -> str | None:
        """Why these arrays cannot be traversed safely, or None."""
        f, r, roots = self.feature, self.right, self.roots
        n = len(f)
        if f.ndim != 1 or self.threshold.shape != (n,) or r.shape != (n,):
            return "node arrays of different lengths"
        if self.leaf_value.ndim != 2 or self.leaf_value.shape[1] != len(self.classes) or not self.classes:
            return "leaf values do not match the classes"
        if n == 0 or roots.ndim != 1 or len(roots) == 0 or roots[0] != 0 or (np.diff(roots) <= 0).any() or roots[-1] >= n:
            return "tree roots out of order"
        if len(roots) > MAX_TREES or n > MAX_NODES or len(self.leaf_value) > n:
            return f"{len(roots):,} trees, {n:,} nodes, {len(self.leaf_value):,} leaf rows: at most {MAX_TREES:,} trees " \
                   f"and {MAX_NODES:,} nodes, a leaf row a node at most"
        if self.n_features < 1 or (f >= self.n_features).any() or (f < -1).any():
            return "a split on a feature out of range"
        tree_end = np.append(roots[1:], n)[np.searchsorted(roots, np.arange(n), side="right") - 1]
        split = f >= 0
        node = np.flatnonzero(split)
        # children come after their parent and inside its tree: every path ends at a leaf
        if (node + 1 >= tree_end[node]).any() or (r[node] <= node).any() or (r[node] >= tree_end[node]).any():
            return "a child outside its tree or before its parent"
        # a tree: every node but a root has exactly one parent (a node reached twice would make the depth, and
        # so the lock-step traversal's stop, wrong)
        parents = np.bincount(np.concatenate([node + 1, r[node]]), minlength=n)
        is_root = np.zeros(n, bool)
        is_root[roots] = True
        if (parents[~is_root] != 1).any() or (parents[is_root] != 0).any():
            return "a node with no parent or with two"
        leaf = ~split
        if (r[leaf] < 0).any() or (r[leaf] >= len(self.leaf_value)).any():
            return "a leaf row out of range"
        if not np.isfinite(self.threshold[split]).all():
            return "a threshold that is not finite"
        sums = self.leaf_value.astype(np.int64).sum(axis=1)
        if (np.abs(sums - 255) > (len(self.classes) + 1) // 2).any():
            return "a leaf whose class probabilities do not sum to 1"
        depth = int(self._lockstep[1].max())
        if depth > MAX_DEPTH:
            return f"a tree {depth} levels deep: at most {MAX_DEPTH}"
        return None


#: points traversed together, tree by tree: one tree's nodes stay in cache while a block goes through it
BLOCK = 256
#: a node as the traversal reads it: children (a leaf is its own), split feature and threshold (+inf at a leaf)
NODE = np.dtype([("left", np.int32), ("right", np.int32), ("feat", np.int32), ("thr", np.float32)], align=True)


@njit(cache=True)
def _lockstep_arrays(feature, threshold, right, roots):  # pragma: no cover - compiled
    """Each node's children, split feature and threshold with leaves made fixed points (both children the leaf
    itself), and each tree's depth: a traversal is then ``depth`` steps without a branch, and the points of a
    block step together."""
    n = feature.shape[0]
    left = np.empty(n, np.int32)
    rgt = np.empty(n, np.int32)
    feat = np.empty(n, np.int32)
    thr = np.empty(n, np.float32)
    depth = np.zeros(n, np.int32)
    tree_depth = np.zeros(roots.shape[0], np.int32)
    t = 0
    for i in range(n):
        while t + 1 < roots.shape[0] and i >= roots[t + 1]:
            t += 1
        if feature[i] >= 0:
            left[i] = i + 1
            rgt[i] = right[i]
            feat[i] = feature[i]
            thr[i] = threshold[i]
            depth[i + 1] = depth[i] + 1
            depth[right[i]] = depth[i] + 1
        else:
            left[i] = i
            rgt[i] = i
            feat[i] = 0
            thr[i] = np.inf
            tree_depth[t] = max(tree_depth[t], depth[i])
    return left, rgt, feat, thr, tree_depth


@njit(parallel=True, cache=True, nogil=True)
def _predict(x, nodes, leaf_row, tree_depth, leaf_value, roots):  # pragma: no cover - compiled
    n = x.shape[0]
    c = leaf_value.shape[1]
    trees = roots.shape[0]
    out = np.empty((n, c), np.float32)
    scale = np.float32(1.0 / (255.0 * trees))
    blocks = (n + BLOCK - 1) // BLOCK
    for b in prange(blocks):
        lo = b * BLOCK
        m = min(n, lo + BLOCK) - lo
        acc = np.zeros((m, c), np.int32)
        cur = np.empty(m, np.int32)
        for t in range(trees):
            cur[:] = roots[t]
            for _ in range(tree_depth[t]):
                moved = 0
                for k in range(m):  # independent points: their loads overlap
                    node = cur[k]
                    nd = nodes[node]
                    nxt = nd.left if x[lo + k, nd.feat] <= nd.thr else nd.right
                    moved |= nxt ^ node
                    cur[k] = nxt
                if moved == 0:  # every point of the block is at its leaf
                    break
            for k in range(m):
                row = leaf_row[cur[k]]
                for j in range(c):
                    acc[k, j] += leaf_value[row, j]
        for k in range(m):
            for j in range(c):
                out[lo + k, j] = acc[k, j] * scale
    return out


def from_sklearn(rf, classes: tuple[str, ...], feature_set: str, weight: float = 0.5, meta: dict | None = None,
                 gate: bool = False) -> Forest:
    """The arrays of a fitted ``sklearn.ensemble.RandomForestClassifier`` (its classes are model class
    indices 0..C-1; a class no training point had gets probability 0)."""
    feats, thrs, rights, leaves, roots = [], [], [], [], []
    offset = leaf_offset = 0
    n_classes = len(classes)
    for est in rf.estimators_:
        t = est.tree_
        left, right = t.children_left, t.children_right
        split = left >= 0
        if (left[split] != np.flatnonzero(split) + 1).any():
            raise ValueError("a tree whose left children do not follow their parent (not depth-first)")
        value = t.value[:, 0, :]
        value = value / np.maximum(value.sum(axis=1, keepdims=True), 1e-12)
        probs = np.zeros((t.node_count, n_classes))
        probs[:, np.asarray(rf.classes_, dtype=np.int64)] = value
        leaf_rows = np.cumsum(~split) - 1 + leaf_offset
        feats.append(np.where(split, t.feature, -1).astype(np.int8))
        # the largest float32 <= the float64 threshold: x32 <= it exactly when x32 <= the threshold
        thr = t.threshold.astype(np.float32)
        thr = np.where(thr.astype(np.float64) > t.threshold, np.nextafter(thr, np.float32(-np.inf)), thr)
        thrs.append(np.where(split, thr, 0).astype(np.float32))
        rights.append(np.where(split, right + offset, leaf_rows).astype(np.int32))
        leaves.append(np.round(probs[~split] * 255).astype(np.uint8))
        roots.append(offset)
        offset += t.node_count
        leaf_offset += int((~split).sum())
    forest = Forest(np.concatenate(feats), np.concatenate(thrs), np.concatenate(rights), np.concatenate(leaves),
                    np.asarray(roots, np.int64), tuple(classes), feature_set, int(rf.n_features_in_), weight, meta, gate)
    why = forest.problem()
    if why:
        raise ValueError(f"internal error: the converted forest is not valid ({why})")
    return forest


#: the agreement gate (docs/model-selection.md, "The agreement gate"): at or above GATE_HIGH agreement the forest
#: keeps its weight, at or below GATE_LOW it labels the tile alone, linear between
GATE_HIGH, GATE_LOW = 0.85, 0.65


def gated_weight(network: np.ndarray, forest: np.ndarray, weight: float) -> float:
    """The forest's share for one tile under the agreement gate: ``weight`` while the network's and the forest's
    most probable classes agree on at least ``GATE_HIGH`` of the tile's points, 1 (the forest alone) at
    ``GATE_LOW`` or less, linear between. ``network``, ``forest``: (n, classes) probabilities of the tile's points.
    A network that is confidently wrong on a survey unlike its training data outvotes a mean; when the two models
    disagree that much, the simpler one labels the tile."""
    if len(network) == 0:
        return weight
    agree = float(np.mean(network.argmax(1) == forest.argmax(1)))
    if agree >= GATE_HIGH:
        return weight
    if agree <= GATE_LOW:
        return 1.0
    return weight + (1.0 - weight) * (GATE_HIGH - agree) / (GATE_HIGH - GATE_LOW)


def with_weight(forest: Forest | None, weight: float | None, source: str) -> Forest | None:
    """``forest`` at the share ``--forest-weight`` asks for: None keeps the checkpoint's, 0 drops the forest (the
    network alone); a share above 0 for weights without a forest is an ``OptionError``."""
    from dataclasses import replace

    from fgcloud.errors import OptionError

    if weight is None:
        return forest
    if not 0.0 <= weight <= 1.0:  # NaN too
        raise OptionError(f"--forest-weight must be in [0, 1] (got {weight})")
    if forest is None:
        if weight > 0:
            raise OptionError(f"--forest-weight {weight:.10g}: {source} holds no forest (the shipped default and its "
                              "ONNX export do; fgcloud train --forest fits one)")
        return None
    return None if weight == 0 else replace(forest, weight=float(weight))


def table_to_json(table: dict) -> dict:
    """A checkpoint's forest table as plain JSON (arrays as base64 of their little-endian bytes), for an ONNX
    export's metadata: the export then labels as its checkpoint does."""
    import base64

    out = {k: v for k, v in table.items() if k not in dict(ARRAYS)}
    for key, dtype in ARRAYS:
        a = np.ascontiguousarray(table[key].numpy() if hasattr(table[key], "numpy") else table[key], dtype=dtype)
        out[key] = {"shape": list(a.shape), "base64": base64.b64encode(a.astype(a.dtype.newbyteorder("<")).tobytes())
                    .decode("ascii")}
    return out


def table_from_json(doc, source: str) -> dict:
    """``table_to_json``'s inverse: each array decoded as its fixed dtype (never one the file names), its
    shape checked against its bytes; ``Forest.from_state`` then checks the forest."""
    import base64
    import binascii

    if not isinstance(doc, dict):
        raise InputError(f"{source}: the export's forest is not a table")
    table = dict(doc)
    for key, dtype in ARRAYS:
        entry = doc.get(key)
        try:
            raw = base64.b64decode(entry["base64"], validate=True)
            shape = tuple(int(s) for s in entry["shape"])
            a = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype)
            table[key] = a.reshape(shape)
        except (TypeError, KeyError, ValueError, binascii.Error) as exc:
            raise InputError(f"{source}: the export's forest array {key!r} is not readable ({type(exc).__name__})") \
                from None
    return table


def forest_of(state: dict, source: str, classes: tuple[str, ...] | None = None,
              feature_set: str | None = None) -> Forest | None:
    """The checked forest of a checkpoint's state (None when it has none): its classes and feature set must be
    the network's (``classes``, ``feature_set``) and its features as many as the feature set has."""
    from fgcloud.models.inputs import FEATURE_SETS

    table = state.get("forest")
    if table is None:
        return None
    forest = Forest.from_state(table, source)
    if classes is not None and tuple(classes) != forest.classes:
        raise InputError(f"{source}: the checkpoint's forest has classes {', '.join(forest.classes)}, its network "
                         f"{', '.join(classes)}")
    if feature_set is not None and forest.feature_set != feature_set:
        raise InputError(f"{source}: the checkpoint's forest reads feature set {forest.feature_set}, its network "
                         f"{feature_set}")
    if forest.n_features != len(FEATURE_SETS.get(forest.feature_set, ())):
        raise InputError(f"{source}: the checkpoint's forest takes {forest.n_features} features, feature set "
                         f"{forest.feature_set} has {len(FEATURE_SETS.get(forest.feature_set, ()))}")
    return forest
