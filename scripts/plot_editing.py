"""Figure for docs/editing.md: a base trajectory, a human correction and the edited transition.

    PYTHONPATH=src python scripts/plot_editing.py [--out docs/figures/editing.png]

The base policy descends towards a socket but drifts 12 mm off in x; the human correction starts
3 mm beside base step k* and moves onto the right line. The edited transition is shown for the paper's
weights (lambda_s = 1) and, dashed, for a stiffer lambda_s = 25. Left: 3-D. Right: x, y, z [mm] and the
rotation angle away from the first base orientation [deg] against the step index of ``X_correct``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from terdagger.editing import correct_trajectory  # noqa: E402
from terdagger.geometry import orientation_error, quat_exp, quat_mul  # noqa: E402

DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # gripper pointing down: 180° about x


def scenario(n_b: int = 80, n_h: int = 30):
    """Base: descent from z = 0.30 m with x drifting to +12 mm and a slow 6° yaw; human: corrects at step 45."""
    t = np.arange(n_b) / (n_b - 1)
    p_b = np.stack([0.012 * t**2, 0.002 * np.sin(3 * t), 0.30 - 0.12 * t], axis=-1)
    q_b = quat_mul(quat_exp(np.outer(t, [0.0, 0.0, np.deg2rad(6.0)])), DOWN)
    base = np.concatenate([p_b, q_b], axis=-1)
    k = 45
    s = np.arange(n_h) / (n_h - 1)
    x_h = np.interp(s, [0.0, 0.3, 1.0], [p_b[k, 0] - 0.003, 0.001, 0.001])  # starts 3 mm to the side
    p_h = np.stack([x_h, np.full(n_h, p_b[k, 1] - 0.001), p_b[k, 2] - 0.06 * s], axis=-1)
    q_h = quat_mul(quat_exp(np.outer(1 - s, [0.0, np.deg2rad(4.0), np.deg2rad(3.0)])), DOWN)
    human = np.concatenate([p_h, q_h], axis=-1)
    return base, human


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/figures/editing.png"))
    ap.add_argument("--n-points", type=int, default=20)
    args = ap.parse_args()

    base, human = scenario()
    out = correct_trajectory(base, human, n_points=args.n_points)
    k, s, seg = out.k_star, out.start, out.segment
    seg_stiff = correct_trajectory(base, human, n_points=args.n_points, lambda_s=25.0).segment
    idx_b = np.arange(len(base))
    idx_h = k + np.arange(len(human))  # human row i sits at X_correct index k* + i
    idx_seg = np.arange(s, k + 1)

    fig = plt.figure(figsize=(11, 5.2))
    grid = fig.add_gridspec(4, 2, width_ratios=[1.25, 1.0], hspace=0.15, wspace=0.12)
    ax3 = fig.add_subplot(grid[:, 0], projection="3d")
    mm = 1e3
    ax3.plot(*(mm * base[:, :3].T), color="0.6", lw=1.5, label="base $X_b$")
    ax3.plot(*(mm * human[:, :3].T), color="tab:orange", lw=2, label="human $X_h$")
    ax3.plot(*(mm * seg[:, :3].T), color="tab:blue", lw=2, marker="o", ms=3, label=r"edited $\tilde X$ ($\lambda_s$=1)")
    ax3.plot(*(mm * seg_stiff[:, :3].T), color="tab:purple", lw=1.5, ls="--", label=r"edited, $\lambda_s$=25")
    ax3.plot(*(mm * out.poses[:, :3].T), color="k", lw=0.8, ls=":", label=r"$X_{correct}$")
    ax3.scatter(*(mm * base[k, :3]), color="tab:red", s=30, zorder=5, label=f"$x^b_{{k^*}}$, k*={k}")
    ax3.scatter(*(mm * base[s, :3]), color="tab:green", s=30, zorder=5, label=f"$x^b_s$, s={s}")
    ax3.set_xlabel("x [mm]")
    ax3.set_ylabel("y [mm]")
    ax3.set_zlabel("z [mm]")
    ax3.view_init(elev=18, azim=-70)
    ax3.legend(loc="upper left", fontsize=8)
    ax3.set_title(f"corrected trajectory, N = {args.n_points}", fontsize=10)

    def angle_deg(poses):  # rotation angle from the first base orientation
        return np.rad2deg(np.linalg.norm(orientation_error(poses[:, 3:], base[0, 3:]), axis=-1))

    rows = [("x [mm]", lambda x: mm * x[:, 0]), ("y [mm]", lambda x: mm * x[:, 1]),
            ("z [mm]", lambda x: mm * x[:, 2]), ("angle [deg]", angle_deg)]
    for r, (label, f) in enumerate(rows):
        ax = fig.add_subplot(grid[r, 1])
        ax.plot(idx_b, f(base), color="0.6", lw=1.5)
        ax.plot(idx_h, f(human), color="tab:orange", lw=2)
        ax.plot(idx_seg, f(seg), color="tab:blue", lw=2, marker="o", ms=2.5)
        ax.plot(idx_seg, f(seg_stiff), color="tab:purple", lw=1.5, ls="--")
        ax.axvspan(s, k, color="tab:blue", alpha=0.08)
        ax.set_ylabel(label, fontsize=9)
        ax.tick_params(labelsize=8)
        ax.yaxis.set_label_position("right")
        if r < len(rows) - 1:
            ax.set_xticklabels([])
        else:
            ax.set_xlabel("step index", fontsize=9)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=90, bbox_inches="tight")
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KB), k*={k}, s={s}")


if __name__ == "__main__":
    main()
