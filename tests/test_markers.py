"""Marker-map YAML parsing and validation: every mistake is one clear error naming the problem."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from recon3d.exceptions import Recon3dError
from recon3d.markers import load_marker_map


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "map.yaml"
    path.write_text(text)
    return path


def test_bundled_leg_map_loads_and_validates(leg) -> None:
    """The bundled map has 15 markers, metres, weight 1 by default, all frames in the model."""
    skeleton, marker_map, _ = leg
    assert len(marker_map.names) == 15 and marker_map.names[0] == "RASI"
    np.testing.assert_allclose(marker_map.markers[0].position, [0.05, -0.12, 0.0])
    assert np.all(marker_map.weights == 1.0)
    marker_map.validate(skeleton.model)


def test_weights_and_constraints_are_read(tmp_path: Path) -> None:
    """Optional weight and point constraints are parsed with their numbers."""
    m = load_marker_map(
        _write(
            tmp_path,
            """
markers:
  A: {frame: pelvis, position: [0.1, 0.2, 0.3], weight: 2.5}
constraints:
  - {type: point, frame_a: femur_r, point_a: [0, 0, -0.42], frame_b: tibia_r, point_b: [0, 0, 0]}
""",
        )
    )
    assert m.weights.tolist() == [2.5]
    assert m.constraints[0].frame_b == "tibia_r"
    np.testing.assert_allclose(m.constraints[0].point_a, [0, 0, -0.42])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "markers: {A: {frame: pelvis, position: [1, 2]}}",
            "marker A: position must be three numbers",
        ),
        (
            "markers: {A: {frame: pelvis, position: [1, 2, 3], weight: -1}}",
            "marker A: negative weight",
        ),
        (
            "markers: {A: {frame: pelvis, position: [1, 2, x]}}",
            "marker A: position must be three numbers",
        ),
        ("markers: {A: {frame: pelvis}}", "marker A: missing 'position'"),
        ("markers: {A: {frame: pelvis, positon: [1, 2, 3]}}", "did you mean position"),
        (
            "markers: {A: {frame: pelvis, position: [1, 2, 3]}}\nconstraint: []",
            "did you mean constraints",
        ),
        ("markers: [A, B]", "'markers' must be a non-empty mapping"),
        ("markers:\n  A: {frame: pelvis, position: [1, 2, 3]\n", "malformed YAML"),
        ("", "expected a top-level 'markers:' mapping"),
        (
            "markers: {A: {frame: pelvis, position: [1, 2, 3]}}\nconstraints:\n  - {type: hinge}",
            "constraint 1: unknown constraint type 'hinge'",
        ),
        (
            "markers: {A: {frame: pelvis, position: [1, 2, 3]}}\nconstraints:\n"
            "  - {type: point, frame_a: a, point_a: [0, 0], frame_b: b, point_b: [0, 0, 0]}",
            "constraint 1: point_a must be three numbers",
        ),
    ],
)
def test_malformed_maps_raise_one_line_errors(tmp_path: Path, text: str, message: str) -> None:
    """Each YAML mistake gives a single-line Recon3dError containing the expected words."""
    with pytest.raises(Recon3dError) as info:
        load_marker_map(_write(tmp_path, text))
    assert message in str(info.value) and "\n" not in str(info.value)


def test_unknown_frame_names_marker_and_close_frames(leg, tmp_path: Path) -> None:
    """An unknown frame names the marker and suggests close frame names of the model."""
    skeleton, _, _ = leg
    m = load_marker_map(_write(tmp_path, "markers: {RKNE: {frame: femurr, position: [0, 0, 0]}}"))
    with pytest.raises(
        Recon3dError, match=r"marker RKNE: unknown frame 'femurr' \(did you mean femur_r"
    ):
        m.validate(skeleton.model)


def test_unknown_constraint_frame(leg, tmp_path: Path) -> None:
    """A constraint naming an unknown frame is reported with its number."""
    skeleton, _, _ = leg
    m = load_marker_map(
        _write(
            tmp_path,
            """
markers: {A: {frame: pelvis, position: [0, 0, 0]}}
constraints:
  - {type: point, frame_a: tibia, point_a: [0, 0, 0], frame_b: pelvis, point_b: [0, 0, 0]}
""",
        )
    )
    with pytest.raises(Recon3dError, match="constraint 1: unknown frame 'tibia'"):
        m.validate(skeleton.model)


def test_missing_map_file(tmp_path: Path) -> None:
    with pytest.raises(Recon3dError, match="not found"):
        load_marker_map(tmp_path / "nope.yaml")
