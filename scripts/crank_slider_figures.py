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

SYMBOLS = ("$x_2$", "$y_2$", r"$\varphi_2$", "$x_3$", "$y_3$", r"$\varphi_3$")
UNITS = ("m", "m", "rad", "m", "m", "rad")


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
            ax.plot(
                trial.time[:n],
                trial.positions[:n, marker, axis],
                ".",
                ms=2,
                color=colour,
                label=f"M{marker + 1} measured",
            )
            ax.plot(trial.time[:n], truth[:, marker, axis], "-", lw=1, color="k", alpha=0.6)
        ax.set_ylabel(f"{name} [m]")
    axes[0].legend(loc="upper right", fontsize=8, ncols=2)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle("Markers 4 and 5 with 1 cm noise (black: noiseless)")
    _save(fig, path)


def plot_estimate(
    scenario: cs.Scenario,
    estimate: np.ndarray,
    variances: np.ndarray,
    seconds: float,
    title: str,
    path: Path,
) -> None:
    """Fig. 3 / 4: the six planar coordinates, simulated solid and estimated dashed, each above its
    error [mm or mrad] with the ±1σ band of the constrained Cramér–Rao bound (grey)."""
    n = int(seconds * cs.RATE)
    t = scenario.sim.trial.time[:n]
    true = cs.planar_coordinates(scenario.kin, scenario.sim.truth[:n])
    est = cs.planar_coordinates(scenario.kin, estimate[:n])
    errors = 1000 * cs.coordinate_errors(scenario.kin, estimate[:n], scenario.sim.truth[:n])
    band = 1000 * np.sqrt(variances[:n])
    fig, axes = plt.subplots(
        4, 3, sharex=True, figsize=(10, 7.5), gridspec_kw={"height_ratios": [2, 1, 2, 1]}
    )
    for i in range(6):
        values, error = axes[2 * (i // 3), i % 3], axes[2 * (i // 3) + 1, i % 3]
        a, b = true[:, i], est[:, i]
        if i in cs.ANGLE_COLUMNS:
            a, b = _broken_at_wraps(a), _broken_at_wraps(b)
        values.plot(t, a, "-", color="k", lw=1.2)
        values.plot(t, b, "--", color="tab:red", lw=1.0)
        values.set_ylabel(f"{SYMBOLS[i]} [{UNITS[i]}]")
        error.fill_between(t, -band[:, i], band[:, i], color="0.85", lw=0)
        error.plot(t, errors[:, i], "-", color="tab:red", lw=0.6)
        error.set_ylim(-4 * band[:, i].max(), 4 * band[:, i].max())  # the same for both methods
        error.set_ylabel(f"error [m{UNITS[i]}]", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(f"{title}: simulated (solid), estimated (dashed); error and ±1σ CRLB (grey)")
    _save(fig, path)


def _save(fig: plt.Figure, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    print(f"wrote {path} ({path.stat().st_size // 1024} kB)")


def error_table(
    scenario: cs.Scenario, variances: np.ndarray, ukf_errors: np.ndarray, settling_s: float
) -> str:
    """Markdown table: the constrained Cramér–Rao bound, the RMS errors of GN (all frames and after
    the UKF settles) and of the UKF after it settles, in mm and mrad."""
    after = scenario.sim.trial.time >= settling_s
    gn = cs.coordinate_errors(scenario.kin, scenario.gn.q, scenario.sim.truth)
    rows = {
        "constrained CRLB": np.sqrt(np.mean(variances, axis=0)),
        "GN, all frames": cs.rms(gn),
        f"GN, t ≥ {settling_s:.2f} s": cs.rms(gn[after]),
        f"UKF, t ≥ {settling_s:.2f} s": cs.rms(ukf_errors[after]),
    }
    header = "| RMS error (mm, mrad) | " + " | ".join(cs.COORDINATES) + " |"
    lines = [header, "|" + "---|" * (len(cs.COORDINATES) + 1)]
    lines += [
        f"| {name} | " + " | ".join(f"{1000 * v:.2f}" for v in values) + " |"
        for name, values in rows.items()
    ]
    return "\n".join(lines)


def main() -> None:
    """Simulate, reconstruct with both methods, write the figures and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=Path, default=ROOT / "docs")
    parser.add_argument("--plot-seconds", type=float, default=3.0, help="time span plotted [s]")
    args = parser.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    scenario = cs.make_scenario()
    ukf = cs.filter_scenario(scenario)
    variances = cs.constrained_crlb(scenario.kin, scenario.sim.truth, cs.SIGMA)
    ukf_errors = cs.coordinate_errors(scenario.kin, ukf.q, scenario.sim.truth)
    settling_s = cs.settling_time(ukf_errors, variances)
    plot_markers(scenario, args.plot_seconds, args.out_dir / "crank_slider_markers.png")
    plot_estimate(
        scenario,
        scenario.gn.q,
        variances,
        args.plot_seconds,
        "Constrained Gauss–Newton",
        args.out_dir / "crank_slider_gn.png",
    )
    plot_estimate(
        scenario, ukf.q, variances, args.plot_seconds, "UKF", args.out_dir / "crank_slider_ukf.png"
    )
    print(
        f"{len(scenario.gn.q)} frames at {cs.RATE:g} Hz, noise {1000 * cs.SIGMA:g} mm; "
        f"GN {len(scenario.gn.q) / scenario.gn.solve_seconds:.0f} frames/s, "
        f"UKF {len(ukf.q) / ukf.solve_seconds:.0f} frames/s; UKF settling time {settling_s:.2f} s"
    )
    print(error_table(scenario, variances, ukf_errors, settling_s))


if __name__ == "__main__":
    main()
