"""The JSON report of a fit and the closing summary printed on a terminal."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .io.atomic import atomic_path
from .pipeline import FitResult


def _mm(values: np.ndarray) -> float | None:
    """RMS of finite values, in mm (None when there is none)."""
    finite = values[np.isfinite(values)]
    return float(1000 * np.sqrt(np.mean(finite**2))) if finite.size else None


def _max_mm(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(1000 * finite.max()) if finite.size else None


def _clean(value: object) -> object:
    """Replace non-finite floats by None so the report is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def _outliers(result: FitResult) -> list[dict]:
    """The left-out samples: frame, time [s], marker, residual [mm] and [σ], the stage, and (only
    when the fit used one in the sample's place) the unlabelled point's label."""
    names, time = result.kin.marker_map.names, result.trial.time
    points = result.trial.meta.get("unlabelled_labels", ())
    return [
        {
            "frame": o.frame,
            "time": float(time[o.frame]),
            "marker": names[o.marker],
            "residual_mm": 1000 * o.residual_m,
            "residual_sigma": o.residual_sigma,
            "stage": o.stage,
            **({} if o.point is None else {"unlabelled": _point_label(points, o.point)}),
        }
        for o in result.outliers
    ]


def _point_label(labels: tuple[str, ...], point: int) -> str:
    """The label of unlabelled point ``point`` (``#k``, k counted from 1, when it has none)."""
    return labels[point] if point < len(labels) and labels[point] else f"#{point + 1}"


def _swaps(result: FitResult) -> list[dict]:
    """The label exchanges undone: the two markers, first and last frame and their times [s]."""
    names, time = result.kin.marker_map.names, result.trial.time
    return [
        {
            "markers": [names[s.markers[0]], names[s.markers[1]]],
            "first": s.first,
            "last": s.last,
            "first_time": float(time[s.first]),
            "last_time": float(time[s.last]),
        }
        for s in result.swaps
    ]


def build_report(result: FitResult) -> dict:
    """The report's content (see DESIGN.md): per-marker and per-frame residuals, status, timing."""
    res = result.residuals
    names = result.kin.marker_map.names
    n = result.trial.n_frames
    time = result.trial.time
    v_names = result.skeleton.v_names
    failures = [
        {"frame": int(k), "time": float(time[k]), "reason": str(result.status[k])} for k in result.failed
    ]
    report = {
        "method": result.method,
        "trial": result.trial.source,
        "model": str(result.skeleton.urdf),
        "map": result.kin.marker_map.source,
        "frames": n,
        "failed_frames": len(failures),
        "failures": failures,
        "predicted_frames": result.predicted,
        "marker_rms_mm": _mm(res),
        "markers": {
            name: {
                "rms_mm": _mm(res[:, j]),
                "max_mm": _max_mm(res[:, j]),
                "missing_frames": int(np.sum(~np.isfinite(result.measured[:, j]).any(axis=1))),
            }
            for j, name in enumerate(names)
        },
        "preflight": {
            "matched": list(result.match.matched),
            "missing": list(result.match.missing),
            "unused": list(result.match.unused),
        },
        "iterations_per_frame": float(np.mean(result.gn.iterations[result.gn.iterations > 0]))
        if np.any(result.gn.iterations > 0)
        else 0.0,
        "solve_seconds": result.solve_seconds,
        "frames_per_second": n / result.solve_seconds if result.solve_seconds > 0 else None,
        "jumps": [dict(j, coordinate=v_names[j["coordinate"]]) for j in result.gn.jumps],
        "outliers": _outliers(result),
        "swaps": _swaps(result),
        "per_frame": {
            "time": time.tolist(),
            "marker_rms_mm": [_mm(row) for row in res],
            "status": result.status,
            "iterations": result.gn.iterations.tolist(),
            "at_limit": result.gn.at_limit,
        },
    }
    report["per_frame"].update(opensim_marker_errors(result))
    fr = result.filter
    if fr is not None:
        nis = np.asarray(fr.nis)
        dof = np.asarray(fr.nis_dof)
        ok = np.isfinite(nis)
        report.update(
            {
                "marker_noise_m": float(fr.marker_noise_m),
                "process_noise": float(fr.process_noise),
                "noise_estimated": fr.noise_estimated,
                "nis_mean": float(np.mean(nis[ok])) if ok.any() else None,
                "nis_expected": float(np.mean(dof[ok])) if ok.any() else None,
            }
        )
        report["per_frame"]["nis"] = nis.tolist()
    return _clean(report)


def opensim_marker_errors(result: FitResult) -> dict[str, list]:
    """OpenSim IK's per-frame marker errors over the weighted markers seen in the frame:
    ``total_squared_error_m2`` (unweighted sum of squared distances), ``marker_error_rms_m`` and
    ``marker_error_max_m`` (None for a frame without a solution)."""
    res = result.residuals[:, result.kin.marker_map.weights > 0]
    seen = np.isfinite(res)
    count = seen.sum(axis=1)
    total = np.where(seen, res, 0.0) ** 2
    total = total.sum(axis=1)
    worst = np.max(np.where(seen, res, -np.inf), axis=1, initial=-np.inf)
    ok = count > 0
    return {
        "total_squared_error_m2": np.where(ok, total, np.nan).tolist(),
        "marker_error_rms_m": np.where(ok, np.sqrt(total / np.maximum(count, 1)), np.nan).tolist(),
        "marker_error_max_m": np.where(ok, worst, np.nan).tolist(),
    }


def write_report(path: str | Path, report: dict) -> None:
    """Write the report as JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")


def summary(result: FitResult) -> str:
    """A short closing table: frames, failed frames, marker RMS [mm], the three worst markers."""
    res = result.residuals
    names = result.kin.marker_map.names
    per_marker = [(_mm(res[:, j]), name) for j, name in enumerate(names)]
    worst = sorted((v, nm) for v, nm in per_marker if v is not None)[::-1][:3]
    rms = _mm(res)
    fps = result.trial.n_frames / result.solve_seconds if result.solve_seconds > 0 else float("inf")
    rows = [
        ("method", result.method),
        ("frames", f"{result.trial.n_frames}"),
        ("failed frames", f"{len(result.failed)}"),
        *_predicted_rows(result),
        ("marker RMS", "n/a" if rms is None else f"{rms:.2f} mm"),
        ("worst markers", ", ".join(f"{nm} {v:.1f} mm" for v, nm in worst) or "n/a"),
        ("solve", f"{result.solve_seconds:.2f} s ({fps:,.0f} frames/s)"),
    ]
    if result.gn.jumps:
        fixed = sum(j["resolved"] for j in result.gn.jumps)
        rows.insert(
            3, ("jumps", f"{len(result.gn.jumps)} detected, {fixed} re-solved (see report)")
        )
    rows[3:3] = _robust_rows(result)
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def _predicted_rows(result: FitResult) -> list[tuple[str, str]]:
    """A summary line for the filters' frames without any marker (``FrameStatus.PREDICTED``)."""
    predicted = result.predicted
    if not predicted:
        return []
    return [("predicted frames", f"{len(predicted)} without any marker (the motion model's estimate, "
                                 f"frames {predicted[0]}-{predicted[-1]}; see the std columns)")]


def _robust_rows(result: FitResult) -> list[tuple[str, str]]:
    """Summary lines of the left-out samples (count, share, the three worst) and of the swaps."""
    names = result.kin.marker_map.names
    rows = []
    if result.outliers:
        samples = int(np.isfinite(result.measured).all(axis=2).sum())
        worst = sorted(result.outliers, key=lambda o: -o.residual_m)[:3]
        text = ", ".join(f"{names[o.marker]} {1000 * o.residual_m:.0f} mm at frame {o.frame}" for o in worst)
        rows.append(("outliers", f"{len(result.outliers)} samples left out "
                                 f"({100 * len(result.outliers) / max(samples, 1):.2f} %); worst {text}"))
        replaced = sum(o.point is not None for o in result.outliers)
        if replaced:
            rows.append(("relabelled", f"{replaced} of them measured by a nearby unlabelled point"))
    if result.swaps:
        text = ", ".join(f"{names[s.markers[0]]}<->{names[s.markers[1]]} frames {s.first}-{s.last}"
                         for s in sorted(result.swaps, key=lambda s: s.first - s.last)[:3])
        rows.append(("swaps", f"{len(result.swaps)} undone: {text}"))
    return rows
