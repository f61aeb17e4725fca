"""Rollout-ready arrays of a dataset's split for a model variant (numpy only): what training, evaluation and the
tools that forecast read from a dataset."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.core.dataset import VELOCITY_PROFILES, Dataset


class TrainingDataError(ValueError):
    """A dataset cannot train or evaluate this model: wrong profile for the variant, non-finite values, too short."""


@dataclass(frozen=True)
class Trajectories:
    """Rollout-ready arrays of one split, for one model variant.

    Attributes:
        x: (n, T, n_state) recorded rollout states ([η, ν] or [φ, θ, ψ, p, q, r]).
        a: (n, T, 3) action held over [t_k, t_k+1).
        a_prev: (n, T, 3) the action held over the previous step (the dataset's action_prev; without it the
            previous sample's action, and a_prev[:, 0] = a[:, 0]).
        nu_dot: (n, T, n_nu) derivative labels (true ν̇, or the rates' derivative from the measured gyro).
        angle_index: indices of x that are angles (wrapped differences).
        x_true: the truth where the dataset carries it as diagnostics, else None: for scoring, never for training
            (field profile: x with the measured rates replaced by the true ones; dvl: the true state).
    """

    x: np.ndarray
    a: np.ndarray
    a_prev: np.ndarray
    nu_dot: np.ndarray
    angle_index: tuple[int, ...]
    x_true: np.ndarray | None = None


def trajectories(ds: Dataset, split: str, variant: str) -> Trajectories:
    """The `split` of ds as rollout arrays for `variant`; TrainingDataError for the wrong profile or bad values."""
    if variant == "6dof" and ds.profile not in VELOCITY_PROFILES:
        raise TrainingDataError(
            f"a '6dof' model needs a 'simulation'- or 'dvl'-profile dataset (u, v, w measured); this one is "
            f"{ds.profile!r}: train the attitude variant on it (auv-train --variant attitude)"
        )
    d = ds.split(split)
    if ds.profile in VELOCITY_PROFILES:
        if variant == "6dof":
            x, nu_dot, angles = np.concatenate([d["eta"], d["nu"]], -1), d["nu_dot"], (3, 4, 5)
        else:
            x, nu_dot, angles = np.concatenate([d["eta"][..., 3:6], d["nu"][..., 3:6]], -1), d["nu_dot"][..., 3:6], (
                0, 1, 2)  # fmt: skip
    else:
        x, nu_dot, angles = np.concatenate([d["att"], d["rates"]], -1), d["rates_dot"], (0, 1, 2)
    if x.shape[0] == 0:
        sizes = ", ".join(f"{k} {len(v)}" for k, v in ds.header["split"].items())
        raise TrainingDataError(f"the dataset has no {split} trajectories ({sizes})")
    x_true = None
    if "rates_true" in d:
        x_true = np.concatenate([d["att"], d["rates_true"]], -1)
    elif "eta_true" in d and "nu_true" in d:  # the dvl profile: against the true state
        x_true = np.concatenate([d["eta_true"], d["nu_true"]], -1)
        if variant == "attitude":
            x_true = np.concatenate([d["eta_true"][..., 3:6], d["nu_true"][..., 3:6]], -1)
    a = d["action"]
    for name, arr in (("state", x), ("action", a), ("derivative label", nu_dot)):
        if not np.isfinite(arr).all():
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
            raise TrainingDataError(f"{split} split: {name} holds a non-finite value at index {bad}")
    if x.shape[1] < 2:
        raise TrainingDataError(f"{split} split: {x.shape[1]} samples per trajectory, need at least 2")
    # the command held before each sample: recorded where the dataset has it, else the previous sample's (and the
    # current one at the first sample, where nothing earlier is known)
    a_prev = d["action_prev"] if "action_prev" in d else np.concatenate([a[:, :1], a[:, :-1]], 1)
    return Trajectories(x=x, a=a, a_prev=a_prev, nu_dot=nu_dot, angle_index=angles, x_true=x_true)
