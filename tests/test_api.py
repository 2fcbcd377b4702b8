"""The Python interface: loading from names, paths, in-memory models and dicts; fitting arrays;
the Fit's arrays, status, standard deviations, report and writers; typed errors; a light import."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest
import yaml

import recon3d
from recon3d.io import read_c3d, read_result_csv
from recon3d.model import ROOT_JOINT, models_dir
from recon3d.synthetic import simulate, walking_motion
from recon3d.uncertainty import gn_std


@pytest.fixture(scope="module")
def leg_model() -> recon3d.Model:
    return recon3d.load_model("leg")


@pytest.fixture(scope="module")
def walk(leg_model):
    truth = walking_motion(leg_model.skeleton, 1.5, 100.0, seed=3)
    return truth, simulate(leg_model.kinematics, truth, 100.0, noise_m=0.002, seed=3).trial


def test_public_names_are_listed_and_resolve():
    assert "load_model" in recon3d.__all__ and "OnlineFilter" in recon3d.__all__
    for name in recon3d.__all__:
        assert getattr(recon3d, name) is not None
    with pytest.raises(AttributeError):
        recon3d.no_such_name  # noqa: B018
    for name in ("UnknownFrame", "MapError", "TrialError", "NoSolution", "UnitError"):
        assert issubclass(getattr(recon3d, name), recon3d.Recon3dError)


def test_import_is_light():
    code = ("import sys, recon3d; heavy = [m for m in ('scipy', 'pinocchio', 'rerun', 'dask', "
            "'yourdfpy', 'trimesh', 'numpy') if m in sys.modules]; print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
    code = ("import sys; from recon3d.cli import build_parser; build_parser(); "
            "print(','.join(m for m in ('scipy', 'pinocchio', 'rerun', 'dask') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_in_memory_model_and_dict_map_equal_the_files(leg_model):
    doc = yaml.safe_load((models_dir() / "leg.yaml").read_text())
    model = pin.buildModelFromUrdf(str(models_dir() / "leg.urdf"), pin.JointModelFreeFlyer(),
                                   ROOT_JOINT)
    memory = recon3d.load_model(model, map=doc)
    assert memory.skeleton.root == "free" and memory.skeleton.urdf is None
    assert memory.marker_names == leg_model.marker_names
    q = pin.integrate(model, pin.neutral(model), np.random.default_rng(2).standard_normal(model.nv))
    np.testing.assert_allclose(memory.kinematics.marker_positions(q),
                               leg_model.kinematics.marker_positions(q), atol=1e-12)
    again = recon3d.load_model("leg", map=leg_model.marker_map)
    assert again.marker_map is leg_model.marker_map
    with pytest.raises(recon3d.ModelError):
        recon3d.load_model(model)


def test_dict_map_is_validated_like_yaml(tmp_path, leg_model):
    doc = yaml.safe_load((models_dir() / "leg.yaml").read_text())
    name = next(iter(doc["markers"]))
    doc["markers"][name]["frame"] = "thigh_rr"
    with pytest.raises(recon3d.UnknownFrame) as from_dict:
        recon3d.load_model("leg", map=doc)
    assert from_dict.value.names == (name, "thigh_rr")
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(recon3d.UnknownFrame) as from_file:
        recon3d.load_model("leg", map=path)
    assert str(from_file.value).split(": ", 1)[1] == str(from_dict.value).split(": ", 1)[1]
    doc["markers"][name] = {"frame": "pelvis", "position": [0, 0]}
    with pytest.raises(recon3d.MapError, match="three numbers"):
        recon3d.load_model("leg", map=doc)
    with pytest.raises(recon3d.UnknownJoint) as joint:
        recon3d.load_model("leg", map={"markers": {"A": {"frame": "pelvis", "position": [0, 0, 0]}},
                                       "coordinates": {"knee": {"value": 0, "weight": 1}}})
    assert joint.value.names == ("knee",)


def test_fit_array_equals_fit_trial(leg_model, walk):
    truth, trial = walk
    positions = trial.select(leg_model.marker_names)
    from_array = recon3d.fit(leg_model, positions, rate=100.0)
    from_trial = recon3d.fit(leg_model, trial)
    np.testing.assert_allclose(from_array.q, from_trial.q, atol=1e-12)
    assert from_array.columns == leg_model.columns and from_array.q.shape == truth.shape
    np.testing.assert_allclose(from_array.time, np.arange(len(truth)) / 100.0)
    assert all(s is recon3d.FrameStatus.CONVERGED for s in from_array.status)
    # gn's std is the per-frame covariance of uncertainty.gn_std; a few mrad / mm here
    gn = from_array.result.gn
    np.testing.assert_array_equal(
        from_array.std, gn_std(leg_model.kinematics, gn.q, gn.residuals, leg_model.marker_map.weights))
    assert 1e-4 < np.median(from_array.std) < 2e-2
    # the error to the truth is of the order of the reported std
    err = np.array([pin.difference(leg_model.skeleton.model, a, b)
                    for a, b in zip(truth, from_array.q, strict=True)])
    assert 0.5 < np.sqrt(np.mean(err**2)) / np.sqrt(np.mean(from_array.std**2)) < 2.0
    assert from_array.report["frames"] == len(truth) and from_array.report["method"] == "gn"


def test_fit_smooth_std_and_status(leg_model, walk):
    truth, trial = walk
    positions = trial.select(leg_model.marker_names)
    positions[:, 0] = np.nan  # a marker never seen: still solvable
    result = recon3d.fit(leg_model, positions, rate=100.0, method="smooth")
    assert result.std.shape == (len(truth), leg_model.kinematics.nv)
    assert np.isfinite(result.std).all()
    assert result.report["noise_estimated"] is True
    assert set(result.status) == {recon3d.FrameStatus.CONVERGED}


def test_fit_array_errors(leg_model):
    n = len(leg_model.marker_names)
    with pytest.raises(recon3d.TrialError, match="rate"):
        recon3d.fit(leg_model, np.zeros((5, n, 3)))
    with pytest.raises(recon3d.TrialError, match="labels"):
        recon3d.fit(leg_model, np.zeros((5, n + 1, 3)), rate=100.0)
    with pytest.raises(recon3d.TrialError, match="frames, markers, 3"):
        recon3d.fit(leg_model, np.zeros((5, n)), rate=100.0)
    with pytest.raises(recon3d.InputError, match="unknown method") as err:
        recon3d.fit(leg_model, np.zeros((5, n, 3)), rate=100.0, method="ekf")
    assert err.value.names == ("ekf",)
    with pytest.raises(recon3d.TrialError, match="no visible marker"):
        recon3d.fit(leg_model, np.full((5, n, 3), np.nan), rate=100.0)
    # arguments of the wrong type: typed errors naming the argument, not errors from deep inside
    zeros = np.zeros((5, n, 3))
    for kwargs, name in (({"rate": "100"}, "rate"), ({"rate": 100.0, "marker_noise": "0.002"},
                         "marker_noise"), ({"rate": 100.0, "jobs": 0}, "jobs"),
                         ({"rate": 100.0, "jobs": 2.5}, "jobs"), ({"rate": 100.0, "settings": {}},
                         "settings"), ({"rate": 100.0, "robust": False}, "robust")):
        with pytest.raises(recon3d.InputError) as err:
            recon3d.fit(leg_model, zeros, **kwargs)
        assert err.value.names == (name,), kwargs
    with pytest.raises(recon3d.InputError, match="marker_noise 5: σ is in metres"):
        recon3d.fit(leg_model, zeros, rate=100.0, marker_noise=5)
    with pytest.raises(recon3d.InputError, match="expected a recon3d.Model"):
        recon3d.fit("leg", zeros, rate=100.0)
    with pytest.raises(recon3d.TrialError, match="must be numbers"):
        recon3d.fit(leg_model, np.full((5, n, 3), "x"), rate=100.0)


def test_trial_arguments_are_not_ignored(leg_model, walk):
    """A Trial has its own rate and labels: giving others is an error, not silently dropped."""
    trial = walk[1]
    assert recon3d.fit(leg_model, trial, rate=trial.rate).report["frames"] == trial.n_frames
    with pytest.raises(recon3d.TrialError, match="sampled at 100 Hz") as err:
        recon3d.fit(leg_model, trial, rate=50.0)
    assert err.value.names == ("rate",)
    with pytest.raises(recon3d.TrialError, match="a Trial has its own labels"):
        recon3d.fit(leg_model, trial, labels=list(trial.labels))


def test_load_model_errors_name_what_they_complain_about(leg_model):
    with pytest.raises(recon3d.ModelError, match="bundled models: crank_slider, human, leg "
                                                 r"\(did you mean leg\?\)") as err:
        recon3d.load_model("legg")
    assert err.value.names == ("legg",)
    with pytest.raises(recon3d.ModelError, match="in-memory model keeps the root"):
        recon3d.load_model(leg_model.skeleton.model, map=leg_model.marker_map, root="fixed")
    with pytest.raises(recon3d.ModelError, match="no degree of freedom"):
        recon3d.load_model(pin.Model(), map={"markers": {"P": {"frame": "universe",
                                                                "position": [0, 0, 0]}}})
    # a joint that moves nothing, as a URDF's zero <axis> is refused
    still = pin.Model()
    hinge = still.addJoint(0, pin.JointModelRevoluteUnaligned(np.zeros(3)), pin.SE3.Identity(), "hinge")
    still.addJointFrame(hinge)
    still.addBodyFrame("link", hinge, pin.SE3.Identity(), -1)
    with pytest.raises(recon3d.ModelError, match="joint hinge moves nothing") as err:
        recon3d.load_model(still, map={"markers": {"P": {"frame": "link", "position": [0.1, 0, 0]}}})
    assert err.value.names == ("hinge",)
    with pytest.raises(recon3d.ModelError, match="got int"):
        recon3d.load_model(5)
    with pytest.raises(recon3d.MapError, match="got list"):
        recon3d.load_model("leg", map=[1, 2])


def test_no_frame_solved_is_no_solution(leg_model, walk):
    positions = walk[1].select(leg_model.marker_names)
    positions[:, 2:] = np.nan  # two markers cannot place the leg
    with pytest.raises(recon3d.NoSolution) as caught:
        recon3d.fit(leg_model, positions, rate=100.0)
    assert caught.value.reasons == ("too few visible markers",)


def test_writers_round_trip(tmp_path, leg_model, walk):
    _, trial = walk
    result = recon3d.fit(leg_model, trial, method="ukf")
    result.write_csv(tmp_path / "r.csv")
    time, columns, q = read_result_csv(tmp_path / "r.csv")
    assert columns == result.columns
    np.testing.assert_allclose(q, result.q, equal_nan=True)
    np.testing.assert_allclose(time, result.time)
    result.write_std_csv(tmp_path / "s.csv")
    _, std_columns, std = read_result_csv(tmp_path / "s.csv")
    assert std_columns == result.tangent_columns
    np.testing.assert_allclose(std, result.std, equal_nan=True)
    result.write_report(tmp_path / "r.json")
    assert json.loads((tmp_path / "r.json").read_text())["method"] == "ukf"
    result.write_c3d(tmp_path / "m.c3d")
    back = read_c3d(tmp_path / "m.c3d")
    expected = leg_model.kinematics.marker_trajectory(result.q)
    np.testing.assert_allclose(back.positions, expected, atol=1e-6, equal_nan=True)
    result.write_mot(tmp_path / "r.mot")
    assert "endheader" in (tmp_path / "r.mot").read_text()


def test_to_dataframe(leg_model, walk):
    result = recon3d.fit(leg_model, walk[1])
    try:
        import pandas  # noqa: F401
    except ImportError:
        with pytest.raises(recon3d.Recon3dError, match="pandas"):
            result.to_dataframe()
        return
    frame = result.to_dataframe()
    assert list(frame.columns) == result.columns
    np.testing.assert_array_equal(frame.to_numpy(), result.q)


def test_checks_run_once_and_the_model_kinematics_is_reused(leg_model, walk):
    """``prepare_trial`` masks implausible samples, matches on the cleaned trial and returns a
    prepared trial unchanged; the fit uses the model's own kinematics, and kinematics of another
    map are refused."""
    from dataclasses import replace

    from recon3d.pipeline import prepare_trial, run_fit

    truth, trial = walk
    positions = trial.positions.copy()
    positions[:, 0] = 1e6  # one marker beyond any laboratory in every frame
    prepared, match = prepare_trial(leg_model.kinematics, replace(trial, positions=positions))
    assert prepared.meta["implausible"] == trial.n_frames
    assert match.visible_counts[0] == 0 and match.visible_counts[1] == trial.n_frames
    again, same = prepare_trial(leg_model.kinematics, prepared, match)
    assert again is prepared and same is match
    fit = recon3d.fit(leg_model, prepared, match=match)
    assert fit.result.kin is leg_model.kinematics and fit.result.match is match
    other = recon3d.load_model("leg")
    with pytest.raises(recon3d.Recon3dError, match="kinematics of another"):
        run_fit(leg_model.skeleton, other.marker_map, trial, kinematics=leg_model.kinematics)


def test_a_model_of_one_coordinate_fits_with_every_method():
    """A pendulum (one revolute joint, three markers): one coordinate must not break the solver's
    linear algebra (a 1 × 1 normal matrix). Each method's error is of the order of the Cramér–Rao
    bound σ(JᵀJ)^-½ at the truth, and the filters beat it (they average over frames)."""
    from recon3d.uncertainty import configuration_std

    model = pin.Model()
    joint = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "swing")
    model.lowerPositionLimit[:], model.upperPositionLimit[:] = -3.0, 3.0
    model.appendBodyToJoint(joint, pin.Inertia.Random(), pin.SE3.Identity())
    model.addBodyFrame("arm", joint, pin.SE3.Identity(), 0)
    pendulum = recon3d.load_model(model, map={"markers": {
        "A": {"frame": "arm", "position": [0.2, 0.0, 0.0]},
        "B": {"frame": "arm", "position": [0.4, 0.05, 0.0]},
        "C": {"frame": "arm", "position": [0.3, -0.05, 0.05]}}})
    assert pendulum.kinematics.nv == 1
    truth = 0.8 * np.sin(np.linspace(0.0, 6.0, 400))[:, None]
    sigma = 0.001
    rng = np.random.default_rng(4)
    positions = pendulum.kinematics.marker_trajectory(truth) + sigma * rng.standard_normal((400, 3, 3))
    visible = np.ones((400, 3), dtype=bool)
    bound = np.sqrt(np.mean(configuration_std(pendulum.kinematics, truth, visible, np.ones(3), sigma)**2))
    for method, low, high in (("gn", 0.8, 1.2), ("ukf", 0.2, 0.8), ("smooth", 0.1, 0.6)):
        fit = recon3d.fit(pendulum, positions, rate=100.0, method=method)
        assert np.sum(fit.status == recon3d.FrameStatus.CONVERGED) >= 397, method
        error = np.sqrt(np.nanmean((fit.q - truth) ** 2))
        assert low < error / bound < high, (method, error / bound)
    online = recon3d.OnlineFilter(pendulum, 100.0, marker_noise=sigma, process_noise=10.0)
    assert all(np.isfinite(online.step(z).q).all() for z in positions[:5])


def test_map_errors_name_the_marker():
    for entry, message in (({"frame": "pelvis", "position": [0, 0, 0], "weight": -1}, "negative weight"),
                           ({"frame": "pelvis", "position": [0, 0]}, "three numbers"),
                           ({"frame": "pelvis", "position": [0, 0, 0], "wieght": 1}, "did you mean weight"),
                           ({"position": [0, 0, 0]}, "missing 'frame'")):
        with pytest.raises(recon3d.MapError, match=message) as err:
            recon3d.load_model("leg", map={"markers": {"RKNE": entry}})
        assert err.value.names == ("RKNE",)


def test_settings_are_checked_when_made():
    for kwargs, name in (({"max_iterations": -3}, "max_iterations"), ({"max_iterations": 2.5},
                         "max_iterations"), ({"relative_tolerance": 0.0}, "GNSettings.relative_tolerance"),
                         ({"damping": -1.0}, "damping"), ({"hard_limits": "yes"}, "hard_limits")):
        with pytest.raises(recon3d.InputError) as err:
            recon3d.GNSettings(**kwargs)
        assert err.value.names == (name,)
    with pytest.raises(recon3d.InputError, match="outlier_sigma must be a positive number"):
        recon3d.RobustSettings(outlier_sigma=-1.0)
    with pytest.raises(recon3d.InputError, match="enabled must be True or False"):
        recon3d.RobustSettings(enabled="off")
