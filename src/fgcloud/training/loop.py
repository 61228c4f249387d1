"""The training loop: Adam over augmented crops, per-epoch validation through the inference path, the
Gumbel temperature, checkpoints (``last.pt``, ``best.pt``, ``final.pt``) and their averaging."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fgcloud.classes import ClassMap
from fgcloud.errors import InputError, OptionError
from fgcloud.io import open_cloud
from fgcloud.training.config import TrainConfig, checked_class_map
from fgcloud.training.data import CropSampler, augment, crop_indices, crop_keep, drop_channels, load_labelled
from fgcloud.training.paste import find_patches, paste


class ProgressLog:
    """A progress line at least every ``every`` seconds (epoch, step, loss, points/s, ETA), whether or
    not stderr is a terminal: long CPU runs are watched through log files."""

    def __init__(self, log: Callable[[str], None], every: float, total_steps: int, done_steps: int) -> None:
        self.log, self.every = log, every
        self.total, self.start_done = total_steps, done_steps
        self.t0 = self.last = time.perf_counter()
        self.points = 0

    def step(self, epoch: int, epochs: int, step: int, steps: int, loss: float, points: int, done: int) -> None:
        self.points += points
        now = time.perf_counter()
        if now - self.last < self.every:
            return
        self.last = now
        rate = (done - self.start_done) / max(now - self.t0, 1e-9)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        self.log(f"epoch {epoch + 1}/{epochs} step {step + 1}/{steps} loss {loss:.4f} "
                 f"{self.points / (now - self.t0):,.0f} points/s elapsed {_minutes(now - self.t0)} ETA {_minutes(eta)}")



def _minutes(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    return f"{seconds / 60:.0f} min" if seconds >= 90 else f"{seconds:.0f} s"



def _rng_state(rng: np.random.Generator, gen) -> dict:
    import torch

    return {"numpy": rng.bit_generator.state, "torch_generator": gen.get_state(), "torch_global": torch.get_rng_state()}



def _set_rng_state(rng: np.random.Generator, gen, state: dict) -> None:
    import torch

    rng.bit_generator.state = state["numpy"]
    gen.set_state(state["torch_generator"])
    torch.set_rng_state(state["torch_global"])



def validate(model, class_map: ClassMap, cfg: TrainConfig, device: str = "cpu") -> dict:
    """Scores on the validation files, each through its own class source, per file and pooled."""
    from fgcloud.evaluation.metrics import evaluate_clouds

    clouds = [open_cloud(p) for p in cfg.val]
    try:
        return evaluate_clouds(model, class_map, clouds, sources=[cfg.source(p) for p in cfg.val], ground=cfg.ground,
                               device=device)
    finally:
        for c in clouds:
            c.close()



def _val_metrics(res: dict) -> dict:
    per_file = {f["file"]: round(f["miou"], 4) if f["miou"] == f["miou"] else None for f in res.get("files", [])}
    miou = [f["miou"] for f in res.get("files", []) if f["miou"] == f["miou"]]
    return {"val_miou": res["miou"], "val_oa": res["oa"], "val_per_class": res["per_class"],
            "val_file_miou": per_file, "val_mean_file_miou": float(np.mean(miou)) if miou else float("nan")}



def domain_summary(stats: list[dict]) -> dict:
    """The range of what the training files looked like (``segment`` warns outside it)."""
    if not stats:
        return {}
    return {"density": [min(s["density"] for s in stats), max(s["density"] for s in stats)],
            "intensity_present": any(s["intensity_present"] for s in stats),
            "multi_return": [min(s["multi_return"] for s in stats), max(s["multi_return"] for s in stats)]}



def train(cfg: TrainConfig, *, init: str | None = None, resume: bool = False, force: bool = False,
          device: str = "cpu", log: Callable[[str], None] = print) -> dict:
    """Run a training; returns the final metrics. Writes checkpoints to ``cfg.out_dir``.

    ``last.pt`` is written after every epoch with the optimiser, the random generators' states
    and the SWA sums, so ``resume`` continues exactly where the run stopped.
    """
    import torch

    from fgcloud.models.fgnet import create_model
    from fgcloud.models.inputs import merge, prepare, to_tensors
    from fgcloud.models.losses import fgnet_loss
    from fgcloud.models.weights import load_checkpoint, save_checkpoint

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    class_map = checked_class_map(cfg)
    out_dir = Path(cfg.out_dir)
    if not resume and not force and any((out_dir / n).exists() for n in ("last.pt", "final.pt")):
        raise OptionError(f"{out_dir}: holds a training run already; use --resume to continue it or --force to start "
                          "again over it")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model = create_model(cfg.model, num_classes=len(class_map.names), **cfg.model_overrides)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start_epoch, best, history, swa = 0, -1.0, [], None
    if resume and (out_dir / "last.pt").exists():
        from fgcloud.models.weights import read_checkpoint

        state = read_checkpoint(out_dir / "last.pt")
        if "optimizer" not in state or "epoch" not in state:
            raise InputError(f"{out_dir / 'last.pt'}: not a training checkpoint (no optimiser state); cannot resume")
        load_checkpoint(out_dir / "last.pt", model)
        try:
            opt.load_state_dict(state["optimizer"])
        except (ValueError, KeyError, TypeError, RuntimeError) as exc:
            raise InputError(f"{out_dir / 'last.pt'}: its optimiser state does not fit this model ({exc})") from None
        start_epoch, best, history = state["epoch"] + 1, state.get("best", -1.0), state.get("history", [])
        if "rng" in state:
            _set_rng_state(rng, gen, state["rng"])
        else:  # checkpoints from before the generators' states were kept
            rng = np.random.default_rng(cfg.seed + start_epoch)
        swa = state.get("swa_sum")
        log(f"resumed from {out_dir / 'last.pt'} at epoch {start_epoch}")
    elif init is not None:  # `--init ""` is an error, not a run from scratch
        from fgcloud.models.pretrained import resolve_weights
        from fgcloud.models.weights import read_checkpoint

        init = resolve_weights(init, "--init")
        theirs = (read_checkpoint(init).get("config") or {}).get("feature_set", "v1")
        if theirs != model.cfg.feature_set:  # same shapes, another meaning of the inputs: refuse
            raise OptionError(f"--init {init}: its weights read feature set {theirs}, the config's model "
                              f"{model.cfg.feature_set}; set [model] feature_set = \"{theirs}\" in the config")
        load_checkpoint(init, model, strict_head=False)
        log(f"initialised from {init}")
    out_dir.mkdir(parents=True, exist_ok=True)  # only once the weights it starts from are known to fit
    model.to(device)
    if resume and (out_dir / "last.pt").exists():  # the optimiser's moments follow the weights
        for st in opt.state.values():
            for k, v in st.items():
                if isinstance(v, torch.Tensor):
                    st[k] = v.to(device)
    t_load = time.perf_counter()
    clouds = [load_labelled(p, class_map, cfg.label_fraction, cfg.seed, source=cfg.source(p),
                            feature_set=model.cfg.feature_set, ground=cfg.ground,
                            ambiguous_ground_hag=cfg.ambiguous_ground_hag,
                            unlabelled_vegetation_hag=cfg.unlabelled_vegetation_hag) for p in cfg.train]
    log(f"loaded {len(clouds)} training files ({sum(len(c.block) for c in clouds):,} points) in "
        f"{time.perf_counter() - t_load:.0f} s")
    if cfg.ambiguous_ground_hag > 0:
        files = [c for c in clouds if c.ignored_ground]
        log(f"ambiguous_ground_hag {cfg.ambiguous_ground_hag:g} m: {sum(c.ignored_ground for c in files):,} ground "
            f"labels ignored in {len(files)} files without low vegetation labels")
    if cfg.unlabelled_vegetation_hag > 0:
        files = [c for c in clouds if c.read_vegetation]
        log(f"unlabelled_vegetation_hag {cfg.unlabelled_vegetation_hag:g} m: {sum(c.read_vegetation for c in files):,} "
            f"unclassified points read as vegetation in {len(files)} files")
    sampler = CropSampler(clouds, cfg, len(class_map.names), [cfg.weights.get(p, 1.0) for p in cfg.train])
    # the classes each source labels at all (the scene loss must not learn "absent" from silence)
    source_known = {c.source: np.isin(np.arange(len(class_map.names)),
                                      list(class_map.for_source(c.source).codes.values())) for c in clouds}
    bridge = class_map.names.index("bridge") if "bridge" in class_map.names else -1
    patches = find_patches(clouds, bridge) if cfg.bridge_paste > 0 and bridge >= 0 else []
    if cfg.bridge_paste > 0:
        log(f"bridge_paste {cfg.bridge_paste:g}: {len(patches)} decks ({sum(p.deck_points for p in patches):,} bridge "
            f"points) in {len({p.file for p in patches})} files")
    class_w = None
    if cfg.class_weights == "sqrt_inv":
        freq = np.bincount(np.concatenate([c.labels[c.labels >= 0] for c in clouds]),
                           minlength=len(class_map.names)).astype(np.float64)
        # 1/sqrt(share), softened (+1%) and capped at 3x the smallest: rare classes (bridge: 0.03% of
        # the points) must not dominate the loss
        share = freq / max(freq.sum(), 1)
        w = 1.0 / np.sqrt(share + 0.01)
        w = np.where(freq > 0, np.minimum(w, 3 * w[freq > 0].min()), 0.0)
        class_w = torch.tensor(w / (w[freq > 0].mean()), dtype=torch.float32, device=device)
        log("class weights: " + ", ".join(f"{n} {v:.2f}" for n, v in zip(class_map.names, class_w.tolist(), strict=True)))
    training_data = [{"file": c.name, "source": c.source, **c.stats} for c in clouds]
    inputs = {"feature_set": model.cfg.feature_set, "ground": cfg.ground, "domain": domain_summary(
        [c.stats for c in clouds])}
    total_steps = cfg.epochs * cfg.steps_per_epoch
    progress = ProgressLog(log, cfg.progress_s, total_steps, start_epoch * cfg.steps_per_epoch)
    t0 = time.perf_counter()
    lr = tau = float("nan")
    for epoch in range(start_epoch, cfg.epochs):
        model.train()
        losses, skipped = [], 0
        for step in range(cfg.steps_per_epoch):
            g = epoch * cfg.steps_per_epoch + step
            frac = g / max(total_steps - 1, 1)
            lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * frac))  # cosine
            for group in opt.param_groups:
                group["lr"] = lr
            tau = model.cfg.tau_start * (model.cfg.tau_end / model.cfg.tau_start) ** frac  # 1.0 -> 0.05
            crops, points = [], 0
            known = np.ones(len(class_map.names), dtype=bool)
            for _ in range(cfg.batch_crops):
                f, centre = sampler.draw(rng)
                cloud = clouds[f]
                keep = crop_keep(cfg, rng, cloud.stats.get("density"))
                sel = crop_indices(cloud, cfg.crop_points, rng, keep, centre, whole=cfg.decimate_density_min > 0)
                labels = cloud.labels[sel]
                if (labels >= 0).sum() == 0:
                    continue
                block, hag = cloud.block[sel].copy(), cloud.hag[sel] if cloud.hag is not None else None
                if patches and hag is not None and source_known[cloud.source][bridge] \
                        and rng.random() < cfg.bridge_paste:
                    others = [p for p in patches if p.file != f] or patches
                    block, labels, hag = paste(block, labels, hag, others[int(rng.integers(len(others)))], rng,
                                               keep * float(cloud.stats.get("density") or 0.0), cloud.intensity_scale)
                block = drop_channels(block, cfg, rng)
                block, hag = augment(block, cfg, rng, hag)
                crops.append(prepare(block, model.cfg.stages, model.cfg.k, model.cfg.ratio, labels,
                                     seed=int(rng.integers(1 << 31)), feature_set=model.cfg.feature_set,
                                     scale=cloud.intensity_scale, hag=hag))
                points += len(block)
                known &= source_known[cloud.source]
            if not crops:
                continue
            batch = to_tensors(merge(crops), device)
            out = model(batch, tau=tau, generator=gen)
            loss, parts = fgnet_loss(out, batch["labels"], model.cfg, class_w, torch.from_numpy(known).to(device))
            if not torch.isfinite(loss):  # never let one bad crop poison the weights
                skipped += 1
                continue
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            losses.append(parts["total"])
            progress.step(epoch, cfg.epochs, step, cfg.steps_per_epoch, float(np.mean(losses[-10:])), points, g + 1)
        metrics = {"epoch": epoch, "loss": float(np.mean(losses)) if losses else float("nan"),
                   "lr": lr, "tau": tau, "seconds": time.perf_counter() - t0, "skipped_steps": skipped}
        if cfg.val and ((epoch + 1) % max(cfg.val_every, 1) == 0 or epoch == cfg.epochs - 1):
            model.eval()
            metrics.update(_val_metrics(validate(model, class_map, cfg, device)))
        if cfg.swa_epochs and epoch >= cfg.epochs - cfg.swa_epochs:
            swa = _accumulate(swa if epoch > cfg.epochs - cfg.swa_epochs else None, model)
        history.append(metrics)
        # best.pt: the best validated epoch (for inspection; the shipped rule uses final.pt), or the
        # lowest loss when there are no validation files
        score = metrics.get("val_miou", -metrics["loss"] if not cfg.val else None)
        improved = score is not None and score == score and score > best
        meta = {"train_config": cfg.to_dict(), "history": history, "epoch": epoch,
                "best": max(best, score) if improved else best, "inputs": inputs, "training_data": training_data}
        save_checkpoint(out_dir / "last.pt", model, class_map, meta, optimizer=opt,
                        extra={"rng": _rng_state(rng, gen), "swa_sum": swa})
        if improved:
            best = score
            save_checkpoint(out_dir / "best.pt", model, class_map, meta)
        log(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in metrics.items()
                        if k not in ("val_per_class", "val_file_miou")}))
        if "val_file_miou" in metrics:
            log("val mIoU per file: " + ", ".join(f"{Path(k).name} {v}" for k, v in metrics["val_file_miou"].items()))
    meta = {"train_config": cfg.to_dict(), "history": history, "epoch": cfg.epochs - 1, "best": best,
            "inputs": inputs, "training_data": training_data}
    save_checkpoint(out_dir / "final.pt", model, class_map, meta)
    if cfg.swa_epochs and swa is not None:
        _save_average(model, swa, cfg, class_map, history, out_dir / "swa.pt", log, meta)
    (out_dir / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    return {"history": history, "best": best}



def _accumulate(acc: dict | None, model) -> dict:
    """Running sums of the model's floating-point state (weights and BatchNorm statistics)."""
    state = model.state_dict()
    if acc is None:
        return {"n": 1, "sum": {k: v.detach().clone().double() for k, v in state.items() if v.is_floating_point()}}
    for k, v in acc["sum"].items():
        v += state[k].detach().double()
    acc["n"] += 1
    return acc



def _save_average(model, swa: dict, cfg: TrainConfig, class_map: ClassMap, history: list, path: Path,
                  log: Callable[[str], None], meta: dict) -> None:
    """Write the average of the accumulated epochs to ``path`` (the model itself is restored)."""
    import copy

    from fgcloud.models.weights import save_checkpoint

    avg = copy.deepcopy(model)
    state = avg.state_dict()
    for k, v in swa["sum"].items():
        state[k].copy_((v / swa["n"]).to(state[k].dtype))
    avg.eval()
    info = {"epochs_averaged": swa["n"]}
    if cfg.val:
        info.update(_val_metrics(validate(avg, class_map, cfg)))
    save_checkpoint(path, avg, class_map, {**meta, "swa": info})
    log(json.dumps({"swa": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in info.items()
                            if k not in ("val_per_class", "val_file_miou")}}))
