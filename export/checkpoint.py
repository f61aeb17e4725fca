"""PINN checkpoints: the configuration, the fitted scaling, the weights, and what training needs to resume.

A checkpoint is one `torch.save` file of plain types and tensors (loaded with `weights_only=True`):
    format "auv-pinn-checkpoint", version (VERSION), model_config (PinnConfig.as_dict), state_dict (weights and scaling
    buffers), vehicle (the vehicle file's content, Vehicle.as_dict), dataset {sha256, profile, dt_s, seed,
    generator, vehicle}, train_config, epoch,
    optimizer_state, rng_state, history (loss per epoch), wall_s, selection (which epoch's weights these are, when
    chosen on the validation split; empty: the last epoch's), members (0: one Pinn; N: a PinnEnsemble of N, its
    state_dict keyed members.<i>.…). The dataset record holds no path: a checkpoint does not say where its data is.
"""

from __future__ import annotations

import logging
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from export.model import ConfigError, Pinn, PinnConfig, PinnEnsemble
from runtime.core.cli import atomic_output
from runtime.core.vehicle import Vehicle

log = logging.getLogger(__name__)

FORMAT = "auv-pinn-checkpoint"
VERSION = 4  # 2: the whole vehicle file (Vehicle.as_dict) instead of its rigid-body constants; 3: the fossen
# model's control force of the fin lift's law (`export.fossen`: its networks' shapes and `speed_unit` changed); 4:
# the 6dof fossen damping network reads no command (the same weights of a version 3 file would be another model)


class CheckpointError(ValueError):
    """A checkpoint file is missing, corrupt, of another format or version, or of another model variant."""


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: the model (eval mode) and the training state stored with it."""

    model: Pinn | PinnEnsemble
    dataset: dict[str, Any]
    train_config: dict[str, Any]
    epoch: int
    optimizer_state: dict[str, Any] | None
    rng_state: torch.Tensor | None
    history: list[dict[str, float]] = field(default_factory=list)
    wall_s: float = 0.0
    selection: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(
    path: str | Path,
    model: Pinn | PinnEnsemble,
    *,
    dataset: dict[str, Any],
    train_config: dict[str, Any],
    epoch: int,
    optimizer_state: dict[str, Any] | None = None,
    history: list[dict[str, float]] | None = None,
    wall_s: float = 0.0,
    selection: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically (a temporary file beside it, renamed into place when complete, removed on any
    failure); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "version": VERSION,
        "model_config": model.config.as_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "vehicle": model.vehicle.as_dict(),
        "dataset": dataset,
        "train_config": train_config,
        "epoch": int(epoch),
        "optimizer_state": optimizer_state,
        "rng_state": torch.get_rng_state(),
        "history": history or [],
        "wall_s": float(wall_s),
        "selection": selection or {},
        "members": len(model.members) if isinstance(model, PinnEnsemble) else 0,
    }
    with atomic_output(path) as tmp:
        torch.save(blob, tmp)
    return path


def load_checkpoint(path: str | Path, variant: str | None = None) -> Checkpoint:
    """Read a checkpoint; raise CheckpointError (one line) if it is unreadable or not of `variant` when given."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: {'a folder, not' if path.is_dir() else 'no such'} checkpoint file")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; torch.load on text raises e.g. KeyError: 101
        raise CheckpointError(f"{path}: not a checkpoint written by auv-train (not a torch.save archive: another "
                              "kind of file, or truncated)")  # fmt: skip
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch.load raises many types on a damaged archive; re-raised with the file named
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if path.suffix == ".npz" or "archive/data.pkl" in first or "inline_container" in first:
            raise CheckpointError(f"{path}: not a checkpoint written by auv-train (a zip archive of another kind: "
                                  f"a dataset .npz? checkpoints are auv-train's .pt)") from exc  # fmt: skip
        raise CheckpointError(f"{path}: not a checkpoint written by auv-train (corrupt: {first})") from exc
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a checkpoint written by auv-train (no format {FORMAT!r} entry)")
    if blob.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {blob.get('version')!r}, this reader reads {VERSION}")
    try:
        config = PinnConfig.from_dict(blob["model_config"])
        vehicle = Vehicle.from_dict(blob["vehicle"])
        n_members = int(blob.get("members", 0))
        model: Pinn | PinnEnsemble = (
            PinnEnsemble([Pinn(config, vehicle=vehicle) for _ in range(n_members)]) if n_members
            else Pinn(config, vehicle=vehicle)
        )  # fmt: skip
        model.load_state_dict(blob["state_dict"])
    except (KeyError, TypeError, ConfigError, RuntimeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise CheckpointError(f"{path}: malformed checkpoint: {first}") from exc
    if variant is not None and config.variant != variant:
        raise CheckpointError(f"{path}: a {config.variant!r} model, expected variant {variant!r}")
    model.eval()
    return Checkpoint(
        model=model,
        dataset=dict(blob.get("dataset") or {}),
        train_config=dict(blob.get("train_config") or {}),
        epoch=int(blob.get("epoch", 0)),
        optimizer_state=blob.get("optimizer_state"),
        rng_state=blob.get("rng_state"),
        history=list(blob.get("history") or []),
        wall_s=float(blob.get("wall_s", 0.0)),
        selection=dict(blob.get("selection") or {}),
    )
