"""Plot a dataset: trajectories in 3-D and the time series of states and actions of each trajectory (PNG)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from runtime.core.cli import OneLineParser, StagedDir, check_output_dir, first_paragraph, run_main
from runtime.core.dataset import Dataset, load_dataset


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_3d(ds: Dataset, path: Path) -> Path:
    """Simulation profile: NED paths (depth down); field profile has no position, so heading vs pitch vs time."""
    plt = _pyplot()
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_subplot(projection="3d")
    test = set(ds.header["split"]["test"])
    colours = plt.cm.turbo(np.linspace(0.0, 1.0, ds.n_trajectories))  # one each: the legend names every line
    for i in range(ds.n_trajectories):
        style = "--" if i in test else "-"
        label = f"{i} {ds.header['families'][i]}{' (test)' if i in test else ''}"
        if ds.profile != "field":
            eta = ds["eta"][i]
            ax.plot(eta[:, 1], eta[:, 0], eta[:, 2], style, color=colours[i], lw=1, label=label)
        else:
            att = np.unwrap(ds["att"][i], axis=0)
            ax.plot(ds["t"][i], np.degrees(att[:, 2]), np.degrees(att[:, 1]), style, color=colours[i], lw=1,
                    label=label)  # fmt: skip
    if ds.profile != "field":
        ax.set_xlabel("east y (m)")
        ax.set_ylabel("north x (m)")
        ax.set_zlabel("depth z (m)")
        ax.invert_zaxis()
        ax.set_title(f"{ds.profile}: {ds.n_trajectories} trajectories (dashed: test)")
    else:
        ax.set_xlabel("t (s)")
        ax.set_ylabel("heading ψ (deg, unwrapped)")
        ax.set_zlabel("pitch θ (deg)")
        ax.set_title(f"{ds.profile}: attitude of {ds.n_trajectories} runs (dashed: test)")
    ax.legend(fontsize=6, loc="upper left", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_trajectory(ds: Dataset, i: int, path: Path) -> Path:
    """Time series of one trajectory: heading, roll and pitch (each with its reference), velocities or angular
    accelerations, rates, depth (down, as NED), fins and thrust."""
    plt = _pyplot()
    t = ds["t"][i]
    ref = ds["reference"][i]
    fig, axes = plt.subplots(6, 1, figsize=(10, 14), sharex=True)
    if ds.profile != "field":
        att, rates, depth = ds["eta"][i, :, 3:6], ds["nu"][i, :, 3:6], ds["eta"][i, :, 2]
    else:
        att, rates, depth = ds["att"][i], ds["rates"][i], ds["depth"][i]
    att_deg = np.degrees(np.unwrap(att, axis=0))
    psi_ref = np.degrees(np.unwrap(ref[:, 0]))
    psi_ref += 360.0 * np.round((att_deg[0, 2] - psi_ref[0]) / 360.0)
    # Heading spans hundreds of degrees, roll and pitch a few: each on its own axis.
    ax = axes[0]
    ax.plot(t, att_deg[:, 2], color="tab:green", label="ψ heading")
    ax.plot(t, psi_ref, "k--", lw=0.8, label="ψ ref")
    ax.set_ylabel("heading (deg, unwrapped)")
    ax.legend(fontsize=7, ncol=2)
    ax = axes[1]
    ax.plot(t, att_deg[:, 0], color="tab:blue", label="φ roll")
    ax.plot(t, att_deg[:, 1], color="tab:orange", label="θ pitch")
    if ds.profile == "field":
        ax.plot(t, np.degrees(ref[:, 1]), "k--", lw=0.8, label="θ ref")
    ax.set_ylabel("roll, pitch (deg)")
    ax.legend(fontsize=7, ncol=3)
    ax = axes[2]
    if ds.profile != "field":
        for j, name in enumerate(("u", "v", "w")):
            ax.plot(t, ds["nu"][i, :, j], label=name)
        ax.set_ylabel("velocity (m/s)")
    else:
        for j, name in enumerate(("ṗ", "q̇", "ṙ")):
            ax.plot(t, ds["rates_dot"][i, :, j], lw=0.8, label=name)
        ax.set_ylabel("from gyro (rad/s²)")
    ax.legend(fontsize=7, ncol=3)
    ax = axes[3]
    for j, name in enumerate(("p", "q", "r")):
        ax.plot(t, np.degrees(rates[:, j]), label=name)
    ax.set_ylabel("rate (deg/s)")
    ax.legend(fontsize=7, ncol=3)
    ax = axes[4]
    ax.plot(t, depth, label="depth" if ds.profile == "simulation" else "depth (gauge)")
    if ds.profile != "field":
        ax.plot(t, ref[:, 1], "k--", lw=0.8, label="depth ref")
    ax.invert_yaxis()  # depth down, as NED
    ax.set_ylabel("depth (m, down)")
    ax.legend(fontsize=7, ncol=2)
    ax = axes[5]
    action, fins = ds["action"][i], ds["fins"][i]
    ax.step(t, np.degrees(action[:, 1]), where="post", label="elevator cmd")
    ax.step(t, np.degrees(action[:, 2]), where="post", label="rudder cmd")
    ax.plot(t, np.degrees(fins[:, 0]), ".", ms=3, label="elevator applied")
    ax.plot(t, np.degrees(fins[:, 1]), ".", ms=3, label="rudder applied")
    ax.set_ylabel("fins (deg)")
    ax2 = ax.twinx()
    ax2.step(t, action[:, 0], "k", where="post", lw=0.8, label="thrust cmd (right axis)")
    ax2.set_ylim(bottom=0.0)
    ax2.set_ylabel("thrust (N)")
    handles = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    ax2.legend(handles, [h.get_label() for h in handles], fontsize=7, ncol=3, loc="best")
    ax.set_xlabel("t (s)")
    split = next((name for name, idx in ds.header["split"].items() if i in idx), "no split")
    fig.suptitle(f"{ds.profile} trajectory {i}: {ds.header['families'][i]} reference ({split})")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_dataset(ds: Dataset, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [plot_3d(ds, out_dir / "trajectories_3d.png")]
    paths += [plot_trajectory(ds, i, out_dir / f"trajectory_{i:02d}.png") for i in range(ds.n_trajectories)]
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(prog="auv-plot-dataset", description=first_paragraph(__doc__),
                           epilog="Example: auv-plot-dataset out/data/field.npz --out-dir out/plots/field")  # fmt: skip
    parser.add_argument("dataset", help="dataset .npz written by auv-datagen")
    parser.add_argument("--out-dir", required=True, help="folder for the PNG files")
    args = parser.parse_args(argv)
    return run_main(parser.prog, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    ds = load_dataset(args.dataset)
    out = check_output_dir(args.out_dir)
    with StagedDir(out) as stage:
        plot_dataset(ds, stage.path)
        paths = stage.commit()
    print(f"wrote {len(paths)} plots to {out} (3-D: {out / 'trajectories_3d.png'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
