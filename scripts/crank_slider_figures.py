"""Reproduce the crank-slider results of the paper's Section VI: Fig. 2 (markers 4 and 5, measured
with 1 cm noise), Fig. 3 (constrained Gauss–Newton estimate of x₂, y₂, φ₂, x₃, y₃, φ₃) and Fig. 4
(UKF estimate), simulated solid and estimated dashed, plus a table of RMS errors against the
constrained Cramér–Rao bound.

The scenario (model, motion, noise, seed) and the error helpers are those of
``tests/test_crank_slider.py``, so the figures show exactly what the test asserts.

    python scripts/crank_slider_figures.py [--out-dir docs] [--plot-seconds 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
import test_crank_slider as cs  # noqa: E402

from recon3d.solvers.ukf import run_filter  # noqa: E402

LABELS = ("$x_2$ [m]", "$y_2$ [m]", r"$\varphi_2$ [rad]", "$x_3$ [m]", "$y_3$ [m]",
          r"$\varphi_3$ [rad]")


def _broken_at_wraps(values: np.ndarray) -> np.ndarray:
    """A copy of an angle series [rad] with NaN where it wraps by 2π (no vertical lines)."""
    out = values.copy()
    out[1:][np.abs(np.diff(values)) > np.pi] = np.nan
    return out


def plot_markers(scenario: cs.Scenario, seconds: float, path: Path) -> None:
    """Fig. 2: x and y of markers 4 and 5, measured (noisy) and simulated [m]."""
    trial, n = scenario.sim.trial, int(seconds * cs.RATE)
    truth = scenario.kin.marker_trajectory(scenario.sim.truth[:n])
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(7, 4.5))
    for ax, axis, name in zip(axes, (0, 1), ("x", "y"), strict=True):
        for marker, colour in ((3, "tab:blue"), (4, "tab:orange")):
            ax.plot(trial.time[:n], trial.positions[:n, marker, axis], ".", ms=2, color=colour,
                    label=f"M{marker + 1} measured")
            ax.plot(trial.time[:n], truth[:, marker, axis], "-", lw=1, color="k", alpha=0.6)
        ax.set_ylabel(f"{name} [m]")
    axes[0].legend(loc="upper right", fontsize=8, ncols=2)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle("Markers 4 and 5 with 1 cm noise (black: noiseless)")
    _save(fig, path)


def plot_estimate(scenario: cs.Scenario, estimate: np.ndarray, seconds: float, title: str,
                  path: Path) -> None:
    """Fig. 3 / 4: the six planar coordinates, simulated solid, estimated dashed."""
    n = int(seconds * cs.RATE)
    t = scenario.sim.trial.time[:n]
    true = cs.planar_coordinates(scenario.kin, scenario.sim.truth[:n])
    est = cs.planar_coordinates(scenario.kin, estimate[:n])
    fig, axes = plt.subplots(3, 2, sharex=True, figsize=(8, 6))
    for i, ax in enumerate(axes.T.ravel()):
        a, b = true[:, i], est[:, i]
        if i in cs.ANGLE_COLUMNS:
            a, b = _broken_at_wraps(a), _broken_at_wraps(b)
        ax.plot(t, a, "-", color="k", lw=1.2)
        ax.plot(t, b, "--", color="tab:red", lw=1.0)
        ax.set_ylabel(LABELS[i])
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(f"{title}: simulated (solid) and estimated (dashed)")
    _save(fig, path)


def _save(fig: plt.Figure, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    print(f"wrote {path} ({path.stat().st_size // 1024} kB)")


def error_table(scenario: cs.Scenario, ukf_q: np.ndarray, settling_s: float) -> str:
    """Markdown table: RMS errors of GN (all frames and after the UKF settles), the UKF after it
    settles, and the constrained Cramér–Rao bound, in mm and mrad."""
    kin, truth = scenario.kin, scenario.sim.truth
    after = scenario.sim.trial.time >= settling_s
    bound = np.sqrt(np.mean(cs.constrained_crlb(kin, truth, cs.SIGMA), axis=0))
    gn = cs.coordinate_errors(kin, scenario.gn.q, truth)
    ukf = cs.coordinate_errors(kin, ukf_q, truth)
    rows = {"constrained CRLB": bound, "GN, all frames": cs.rms(gn),
            f"GN, t ≥ {settling_s:.2f} s": cs.rms(gn[after]),
            f"UKF, t ≥ {settling_s:.2f} s": cs.rms(ukf[after])}
    header = "| RMS error (mm, mrad) | " + " | ".join(cs.COORDINATES) + " |"
    lines = [header, "|" + "---|" * (len(cs.COORDINATES) + 1)]
    lines += [f"| {name} | " + " | ".join(f"{1000 * v:.2f}" for v in values) + " |"
              for name, values in rows.items()]
    return "\n".join(lines)


def main() -> None:
    """Simulate, reconstruct with both methods, write the figures and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=Path, default=ROOT / "docs")
    parser.add_argument("--plot-seconds", type=float, default=3.0, help="time span plotted [s]")
    args = parser.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    scenario = cs.make_scenario()
    kin = scenario.kin
    ukf = run_filter(kin, scenario.sim.trial.positions, kin.marker_map.weights, cs.RATE,
                     scenario.gn)
    settling_s = cs.settling_time(scenario, ukf.q)
    plot_markers(scenario, args.plot_seconds, args.out_dir / "crank_slider_markers.png")
    plot_estimate(scenario, scenario.gn.q, args.plot_seconds, "Constrained Gauss–Newton",
                  args.out_dir / "crank_slider_gn.png")
    plot_estimate(scenario, ukf.q, args.plot_seconds, "UKF", args.out_dir / "crank_slider_ukf.png")
    print(f"{len(scenario.gn.q)} frames at {cs.RATE:g} Hz, noise {1000 * cs.SIGMA:g} mm; "
          f"GN {len(scenario.gn.q) / scenario.gn.solve_seconds:.0f} frames/s, "
          f"UKF {len(ukf.q) / ukf.solve_seconds:.0f} frames/s; UKF settling time {settling_s:.2f} s")
    print(error_table(scenario, ukf.q, settling_s))


if __name__ == "__main__":
    main()
