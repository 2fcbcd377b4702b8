"""Matching the markers of a map with the labels of a trial."""

from __future__ import annotations

import numpy as np
import pytest

from recon3d.exceptions import Recon3dError
from recon3d.preflight import match_markers, require_markers
from recon3d.trial import Trial


def trial(labels: list[str], meta: dict | None = None, visible: bool = True) -> Trial:
    """A 4-frame trial; marker k is missing in the first k frames (all missing if not visible)."""
    positions = np.ones((4, len(labels), 3))
    for k in range(len(labels)):
        positions[: min(k, 4), k] = np.nan
    if not visible:
        positions[:] = np.nan
    return Trial(tuple(labels), np.arange(4) / 100, positions, source="t.c3d", meta=meta or {})


def test_exact_then_case_insensitive() -> None:
    match = match_markers(
        ["RASI", "lasi", "RKNE", "LKNE"], trial(["RASI", "LASI", "rkne", "LKNEE"])
    )
    assert match.columns == (0, 1, 2, None)
    assert match.matched == ("RASI", "lasi", "RKNE")
    assert match.missing == ("LKNE",)
    assert match.unused == ("LKNEE",)
    assert match.suggestions == {"LKNE": " (did you mean LKNEE?)"}
    assert match.visible_counts == (4, 3, 2, 0)
    assert match.duplicates == {}


def test_exact_match_wins_over_case() -> None:
    match = match_markers(["rasi", "RASI"], trial(["RASI", "rasi"]))
    assert match.columns == (1, 0)


def test_ambiguous_labels_are_not_guessed() -> None:
    match = match_markers(["Rasi"], trial(["RASI", "rasi", "LASI"]))
    assert match.columns == (None,)
    assert match.duplicates == {"Rasi": ("RASI", "rasi")}
    renamed = trial(["RASI_1", "RASI_2"], meta={"duplicates": {"RASI": ["RASI_1", "RASI_2"]}})
    match = match_markers(["RASI"], renamed)
    assert match.missing == ("RASI",) and match.duplicates == {"RASI": ("RASI_1", "RASI_2")}


def test_format_is_a_short_report() -> None:
    labels = ["A", "B", "C", "D", "E", "F"]
    match = match_markers(["A", "D", "E", "X"], trial(labels))
    text = match.format()
    assert text.splitlines()[0] == "markers: 3 of 4 map markers in the trial"
    assert "missing (treated as always missing): X" in text
    assert "never visible: E" in text  # E is missing in all 4 frames
    assert "visible in under half of the frames: D (25 %)" in text
    assert "unused trial markers (ignored): B, C, F" in text


def test_no_marker_in_common() -> None:
    match = match_markers(["RASI", "LASI"], trial(["RAS", "XYZ"]))
    with pytest.raises(
        Recon3dError, match="no marker in common between map leg.yaml and trial t.c3d"
    ):
        require_markers(match, "leg.yaml")


def test_no_visible_marker() -> None:
    match = match_markers(["A"], trial(["A", "B"], visible=False))
    with pytest.raises(Recon3dError, match="t.c3d: contains no visible marker of map leg.yaml"):
        require_markers(match, "leg.yaml")
    ok = match_markers(["A", "B"], trial(["A", "B"]))
    assert require_markers(ok, "leg.yaml") is ok
