"""``fgcloud train``: FG-Net trained on labelled files, a thin command over ``fgcloud.training.trainer.train``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from fgcloud.choices import Device
from fgcloud.cli.errors import cli_errors
from fgcloud.cli.options import Force
from fgcloud.cli.progress import say
from fgcloud.errors import OptionError


@cli_errors
def train_cmd(
    config: Annotated[Path, typer.Option("--config", "-c", help="TOML training config (data, split, classes, model, epochs).")],
    init: Annotated[Optional[str], typer.Option("--init", help="Start from these weights (fine-tuning).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from out_dir/last.pt.")] = False,
    label_fraction: Annotated[Optional[float], typer.Option("--label-fraction", help="Train on this random fraction of the labels.")] = None,
    epochs: Annotated[Optional[int], typer.Option("--epochs", help="Override the config's epochs.")] = None,
    out_dir: Annotated[Optional[str], typer.Option("--out", help="Override the config's out_dir.")] = None,
    device: Annotated[Device, typer.Option("--device", help="auto picks CUDA when available.")] = Device.auto,
    forest: Annotated[Optional[str], typer.Option("--forest", help="Fit only the forest that runs beside the network of "
                                                  "these weights (a file or a shipped name), on the config's training "
                                                  "files, with the config's channel dropout (single_return, "
                                                  "intensity_drop) as the shipped forest; writes the network and "
                                                  "its forest to -o.")] = None,
    output: Annotated[Optional[Path], typer.Option("--output", "-o", help="With --forest: the checkpoint to write.")] = None,
    force: Force = False,
) -> None:
    """Train FG-Net on labelled files; checkpoints (weights + config + class map) in out_dir.

    \b
    fgcloud train --config configs/multi-country.toml            # the default weights' recipe (then -ft.toml)
    fgcloud train --config configs/multi-country.toml --resume   # continue from out_dir/last.pt, exactly
    fgcloud train --config my.toml --init fgnet-v0-ign --epochs 10 --out runs/finetune
    fgcloud train --config configs/multi-country-ft.toml --forest fgnet-v0-multi -o multi-rf.pt   # + its forest
    """
    from fgcloud.inference.predict import resolve_device
    from fgcloud.training.trainer import load_config
    from fgcloud.training.trainer import train as run_train

    if not config.exists():
        raise OptionError(f"--config {config}: no such file")
    cfg = load_config(config, {"label_fraction": label_fraction, "epochs": epochs, "out_dir": out_dir})
    if forest is not None or output is not None:
        if forest is None or output is None:
            raise OptionError("--forest WEIGHTS and -o FILE go together: the forest is fitted for a network and "
                              "written with it")
        if init or resume or label_fraction is not None or epochs is not None:
            raise OptionError("--forest fits only the forest: --init, --resume, --label-fraction and --epochs "
                              "train the network")
        from fgcloud.models.pretrained import resolve_weights
        from fgcloud.training.forest import attach_forest

        # the shipped forest's form since session 22 (docs/model-selection.md, "E′ again")
        attach_forest(cfg, resolve_weights(forest, "--forest"), output, force=force, log=say, channel_dropout=True)
        return
    run_train(cfg, init=init, resume=resume, force=force, device=resolve_device(device.value), log=say)
