"""OpenSim import: frame placements against an independent evaluation of the OpenSim transforms,
exact couplings through Gauss–Newton, coordinate tasks, results back in OpenSim units, bad input."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import osim_models as om
import pinocchio as pin
import pytest
import trimesh

from recon3d.cli import main
from recon3d.io import write_trc
from recon3d.kinematics import Kinematics
from recon3d.markers import CoordinateTask, load_marker_map
from recon3d.model import load_skeleton
from recon3d.osim import functions as fn
from recon3d.osim import import_osim
from recon3d.osim.motion import configuration, opensim_coordinates
from recon3d.solvers.gauss_newton import CONVERGED, FrameSolver, fit_trajectory

XS = [-2.0, -1.2, -0.5, 0.1, 0.7, 1.5]
YS = [0.01, -0.02, 0.03, 0.0, 0.05, -0.01]
AT = [-2.5, -1.7, -0.45, 0.3, 1.1, 1.9]
# OpenSim 4.6's SimmSpline, PiecewiseLinearFunction and PolynomialFunction([0.5, -1, 2, 0.25])
# through (XS, YS) evaluated at AT (values and first derivatives, computed once with OpenSim).
OPENSIM_SIMM = [
    0.11407332630211914,
    -0.029688555055602382,
    None,
    0.00958479274738111,
    0.05974776863520747,
    -0.1338447436196213,
]
OPENSIM_SIMM_D = [
    -0.20814665260423829,
    -0.06355909904849547,
    None,
    0.08182250201010398,
    -0.05706349206349208,
    -0.30961185904905325,
]
OPENSIM_PWL = [
    0.028749999999999998,
    -0.0012500000000000011,
    None,
    0.016666666666666666,
    0.019999999999999993,
    -0.039999999999999994,
]
OPENSIM_POLY = [-18.8125, -8.4965, None, 0.7735, 1.9055, 3.8694999999999995]


def _simm(x, y, at):
    return fn.make_spline("spline", x, y, "test").value(at)


@pytest.fixture(scope="module")
def leg_import(tmp_path_factory):
    folder = tmp_path_factory.mktemp("osim")
    (folder / "leg.osim").write_text(om.leg_model())
    result = import_osim(folder / "leg.osim", folder / "out")
    skeleton = load_skeleton(folder / "out" / "leg.urdf")
    marker_map = load_marker_map(folder / "out" / "leg.yaml")
    return result, skeleton, marker_map, Kinematics(skeleton, marker_map)


def _random_coordinates(rng, info) -> tuple[list[str], np.ndarray]:
    names = [c["name"] for c in info["coordinates"] if not c["locked"] and c["name"] != "patella_angle_r"]
    values = rng.uniform(-0.6, 0.15, (5, len(names)))
    values[:, names.index("knee_angle_r")] = rng.uniform(-2.0, 0.1, 5)
    return names, values


def test_opensim_functions_match_opensim_numbers() -> None:
    """SimmSpline, piecewise linear and polynomial equal OpenSim 4.6's values (1e-15)."""
    simm = fn.make_spline("spline", XS, YS, "t")
    pwl = fn.make_spline("piecewise_linear", XS, YS, "t")
    poly = fn.Polynomial((0.5, -1.0, 2.0, 0.25))
    for k, x in enumerate(AT):
        if OPENSIM_SIMM[k] is None:
            continue
        assert simm.value(x) == pytest.approx(OPENSIM_SIMM[k], abs=1e-15)
        assert simm.derivative(x) == pytest.approx(OPENSIM_SIMM_D[k], abs=1e-14)
        assert pwl.value(x) == pytest.approx(OPENSIM_PWL[k], abs=1e-15)
        assert poly.value(x) == pytest.approx(OPENSIM_POLY[k], abs=1e-12)


@pytest.mark.parametrize(
    "data",
    [
        {"constant": 0.2},
        {"linear": [0.5, 0.1]},
        {"polynomial": [0.3, -0.2, 0.1, 0.05]},
        {"spline": {"x": XS, "y": YS}},
        {"natural_cubic_spline": {"x": XS, "y": YS}},
        {"piecewise_linear": {"x": XS, "y": YS}},
        {"sine": {"amplitude": 0.2, "omega": 3.0, "phase": 0.1, "offset": 0.01}},
        {
            "multiplier": {
                "scale": 1.2,
                "function": {"multiplier": {"scale": 0.5, "function": {"spline": {"x": XS, "y": YS}}}},
            }
        },
    ],
)
def test_function_derivatives_and_round_trip(data) -> None:
    """Each function's derivative equals central differences; its data form reads back equal."""
    f = fn.from_data(data, "t")
    g = fn.from_data(f.data(), "t")
    for x in (-2.4, -1.0, -0.2, 0.4, 1.3, 1.8):
        h = 1e-6
        assert f.derivative(x) == pytest.approx((f.value(x + h) - f.value(x - h)) / (2 * h), abs=1e-7)
        assert g.value(x) == f.value(x)
    if "natural_cubic_spline" in data:  # second derivative zero at both ends
        h = 1e-6
        assert abs(f.derivative(XS[0] + h) - f.derivative(XS[0])) / h < 1e-4
        assert abs(f.derivative(XS[-1]) - f.derivative(XS[-1] - h)) / h < 1e-4


def test_frame_placements_and_markers_equal_the_opensim_transforms(leg_import) -> None:
    """Every body frame and marker equals the independent evaluation of the OpenSim transforms to
    1e-9 m at random coordinates (free root with rotated offsets, oblique hip with a linear
    coupling, walker knee, pin ankle, locked toe, coupled patella)."""
    result, skeleton, marker_map, kin = leg_import
    info = result.info
    assert info["root"] == "free" and info["joints"]["mtp_r"]["locked"] == ["mtp_angle_r"]
    names, values = _random_coordinates(np.random.default_rng(1), info)
    Q = configuration(info, skeleton.q_names, names, values, marker_map.couplings)
    data = skeleton.model.createData()
    om_markers = {m.name: m for m in marker_map.markers}
    for q, row in zip(Q, values, strict=True):
        coords = dict(zip(names, row, strict=True))
        expected = om.leg_poses(coords, _simm)
        pin.framesForwardKinematics(skeleton.model, data, q)
        for body, T in expected.items():
            if body == "ground":
                continue
            M = data.oMf[skeleton.model.getFrameId(body)]
            assert np.abs(M.homogeneous - T).max() < 1e-9, body
        markers = kin.marker_positions(q)
        for j, name in enumerate(marker_map.names):
            spec = om_markers[name]
            T = expected[spec.frame]
            assert np.linalg.norm(markers[j] - (T[:3, :3] @ spec.position + T[:3, 3])) < 1e-9


def test_coupling_jacobian_matches_finite_differences(leg_import) -> None:
    _, skeleton, marker_map, kin = leg_import
    rng = np.random.default_rng(2)
    q = pin.integrate(skeleton.model, pin.neutral(skeleton.model), rng.uniform(-0.4, 0.1, kin.nv))
    ev = kin.evaluate(q)
    assert ev.phi.shape == (kin.n_phi,) == (len(marker_map.couplings),)
    h = 1e-7
    fd = np.column_stack(
        [
            (
                kin.constraint_residual(pin.integrate(skeleton.model, q, h * e))
                - kin.constraint_residual(pin.integrate(skeleton.model, q, -h * e))
            )
            / (2 * h)
            for e in np.eye(kin.nv)
        ]
    )
    assert np.abs(fd - ev.phi_jacobian).max() < 1e-7
    assert np.allclose(kin.constraint_residual(q), ev.phi)


def test_gauss_newton_keeps_couplings_exact_and_recovers_the_truth(leg_import) -> None:
    """Noiseless markers from random coordinates: every GN solution follows the coupling functions
    to 1e-9 and recovers the OpenSim coordinates."""
    result, skeleton, marker_map, kin = leg_import
    names, values = _random_coordinates(np.random.default_rng(4), result.info)
    values = np.linspace(values[0], values[1], 12)  # a smooth motion
    truth = configuration(result.info, skeleton.q_names, names, values, marker_map.couplings)
    fit = fit_trajectory(kin, kin.marker_trajectory(truth), marker_map.weights)
    assert set(fit.status) == {CONVERGED}
    column = {n: i for i, n in enumerate(skeleton.q_names)}
    for q in fit.q:
        for c in marker_map.couplings:
            assert abs(q[column[c.joint]] - c.function.value(q[column[c.of]])) < 1e-9
    got_names, got, _ = opensim_coordinates(result.info, skeleton.q_names, fit.q)
    index = [got_names.index(n) for n in names]
    assert np.abs(got[:, index] - values).max() < 1e-6


def test_coordinate_task_holds_a_coordinate_and_leaves_the_rest(leg_import) -> None:
    """Weight 1e6 holds ankle_angle_r within 1e-6 rad of its value; the other coordinates are those
    of the fit without the task (the data agree with the value) to 1e-7."""
    result, skeleton, marker_map, kin = leg_import
    names, values = _random_coordinates(np.random.default_rng(5), result.info)
    truth = configuration(result.info, skeleton.q_names, names, values, marker_map.couplings)
    rng = np.random.default_rng(6)
    z = kin.marker_trajectory(truth) + rng.normal(0, 0.002, (len(truth), kin.n_markers, 3))
    ankle = skeleton.q_names.index("ankle_angle_r")
    held = float(truth[0, ankle] + 0.3)
    tasked = Kinematics(
        skeleton, dataclasses.replace(marker_map, coordinates=(CoordinateTask("ankle_angle_r", held, 1e6),))
    )
    visible = np.ones(kin.n_markers, dtype=bool)
    solution = FrameSolver(tasked, marker_map.weights).solve(truth[0], z[0], visible)
    assert solution.status == CONVERGED and abs(solution.q[ankle] - held) < 1e-6
    # Markers that agree with the held value: the task changes nothing else.
    agreed = truth[1].copy()
    agreed[ankle] = held
    z1 = kin.marker_positions(agreed)
    free = FrameSolver(kin, marker_map.weights).solve(truth[1], z1, visible)
    with_task = FrameSolver(tasked, marker_map.weights).solve(truth[1], z1, visible)
    diff = pin.difference(skeleton.model, free.q, with_task.q)
    assert np.abs(diff).max() < 1e-7 and abs(with_task.q[ankle] - held) < 1e-9


def test_cli_import_fit_and_mot_in_opensim_units(tmp_path: Path, capsys) -> None:
    """import-osim with an IK setup (weights, apply=false, a coordinate task), then fit a TRC and
    write the .mot: OpenSim's coordinate names and order, degrees for rotations, metres for
    translations, the pelvis coordinates from the free flyer, the locked toe at its default."""
    (tmp_path / "leg.osim").write_text(om.leg_model())
    tasks = "".join(
        f'<IKMarkerTask name="{b}_{k}"><apply>{"false" if (b, k) == ("toes_r", 2) else "true"}</apply>'
        f"<weight>{2.0 if b == 'pelvis' else 1.0}</weight></IKMarkerTask>"
        for b in ("pelvis", "femur_r", "tibia_r", "foot_r", "toes_r", "patella_r")
        for k in range(3)
    ) + (
        '<IKCoordinateTask name="hip_rotation_r"><apply>true</apply><weight>5</weight>'
        "<value_type>manual_value</value_type><value>0.1</value></IKCoordinateTask>"
    )
    (tmp_path / "setup.xml").write_text(
        f'<OpenSimDocument Version="30000"><InverseKinematicsTool><IKTaskSet><objects>{tasks}'
        "</objects></IKTaskSet></InverseKinematicsTool></OpenSimDocument>"
    )
    out = tmp_path / "out"
    assert (
        main(
            [
                "import-osim",
                str(tmp_path / "leg.osim"),
                "--out-dir",
                str(out),
                "--ik-setup",
                str(tmp_path / "setup.xml"),
                "--name",
                "leg",
            ]
        )
        == 0
    )
    assert "couplings (exact): 6" in capsys.readouterr().out
    marker_map = load_marker_map(out / "leg.yaml")
    weights = dict(zip(marker_map.names, marker_map.weights, strict=True))
    assert weights["pelvis_0"] == 2.0 and weights["toes_r_2"] == 0.0 and weights["femur_r_1"] == 1.0
    assert marker_map.coordinates == (CoordinateTask("hip_rotation_r", 0.1, 5.0),)
    skeleton = load_skeleton(out / "leg.urdf")
    kin = Kinematics(skeleton, marker_map)
    result = import_osim(tmp_path / "leg.osim", tmp_path / "again")
    names, values = _random_coordinates(np.random.default_rng(8), result.info)
    values = np.linspace(values[0], values[1], 10)
    values[:, names.index("hip_rotation_r")] = 0.1  # the data agree with the task
    values[:, names.index("pelvis_rotation")] = np.linspace(2.9, 3.4, 10)  # through ±180°
    truth = configuration(result.info, skeleton.q_names, names, values, marker_map.couplings)
    time = np.arange(10) / 100.0
    write_trc(tmp_path / "walk.trc", marker_map.names, time, kin.marker_trajectory(truth))
    mot = tmp_path / "walk.mot"
    assert (
        main(
            [
                "fit",
                "--urdf",
                str(out / "leg.urdf"),
                "--markers",
                str(tmp_path / "walk.trc"),
                "--out",
                str(tmp_path / "walk.csv"),
                "--mot",
                str(mot),
                "--quiet",
            ]
        )
        == 0
    )
    lines = mot.read_text().splitlines()
    assert "inDegrees=yes" in lines
    header = lines[lines.index("endheader") + 1].split("\t")
    assert header == ["time", *[c["name"] for c in result.info["coordinates"]]]
    table = np.array([[float(v) for v in line.split("\t")] for line in lines[lines.index("endheader") + 2 :]])
    rotational = {c["name"]: c["motion"] == "rotational" for c in result.info["coordinates"]}
    for i, name in enumerate(names):
        expected = np.degrees(values[:, i]) if rotational[name] else values[:, i]
        assert np.abs(table[:, header.index(name)] - expected).max() < 1e-5, name
    assert np.allclose(table[:, header.index("mtp_angle_r")], np.degrees(om.MTP_LOCKED))
    patella = table[:, header.index("patella_angle_r")]
    knee = np.radians(table[:, header.index("knee_angle_r")])
    assert np.abs(np.radians(patella) - [_simm(om.KNOTS_X, om.PATELLA_Y, k) for k in knee]).max() < 1e-7


def test_opensim_3_format_gives_the_same_frames(tmp_path: Path) -> None:
    """A 3.x model (joints inside the bodies, markers on <body>) converts like its 4.x twin."""
    axes = (
        '<SpatialTransform><TransformAxis name="rotation1"><coordinates>q1</coordinates>'
        "<axis>0 0 1</axis><function><LinearFunction><coefficients>1 0</coefficients>"
        '</LinearFunction></function></TransformAxis><TransformAxis name="translation2">'
        "<coordinates>q1</coordinates><axis>0 1 0</axis><function><MultiplierFunction><function>"
        f"<SimmSpline><x>{om.vec(XS)}</x><y>{om.vec(YS)}</y></SimmSpline></function><scale>2</scale>"
        "</MultiplierFunction></function></TransformAxis></SpatialTransform>"
    )
    v3 = (
        '<OpenSimDocument Version="20303"><Model name="m"><BodySet><objects>'
        '<Body name="ground"><mass>0</mass><Joint /></Body>'
        '<Body name="a"><mass>1</mass><mass_center>0 0 0</mass_center><inertia_xx>0.1</inertia_xx>'
        '<inertia_yy>0.1</inertia_yy><inertia_zz>0.1</inertia_zz><Joint><WeldJoint name="w">'
        "<parent_body>ground</parent_body><location_in_parent>0 1 0</location_in_parent>"
        "<orientation_in_parent>0.1 0 0</orientation_in_parent><location>0 0 0</location>"
        "<orientation>0 0 0</orientation></WeldJoint></Joint></Body>"
        '<Body name="b"><mass>1</mass><mass_center>0 0 0</mass_center><Joint><CustomJoint name="j">'
        f"{axes}<parent_body>a</parent_body><location_in_parent>0.1 0.2 0.3</location_in_parent>"
        "<orientation_in_parent>0.2 -0.3 0.4</orientation_in_parent><location>0 0.1 0</location>"
        '<orientation>0.1 0.2 0</orientation><CoordinateSet><objects><Coordinate name="q1">'
        "<range>-2 2</range></Coordinate></objects></CoordinateSet></CustomJoint></Joint></Body>"
        '</objects></BodySet><MarkerSet><objects><Marker name="m1"><body>b</body>'
        "<location>0.1 0 0</location></Marker></objects></MarkerSet></Model></OpenSimDocument>"
    )
    (tmp_path / "v3.osim").write_text(v3)
    result = import_osim(tmp_path / "v3.osim", tmp_path / "out")
    assert result.info["root"] == "fixed"
    skeleton = load_skeleton(tmp_path / "out" / "v3.urdf", root="fixed")
    data = skeleton.model.createData()
    for x in (-1.5, 0.2, 1.7):
        q_model = np.zeros(skeleton.model.nq)
        q_model[skeleton.q_names.index("q1")] = x
        q_model[skeleton.q_names.index("j_translation2")] = 2.0 * _simm(XS, YS, x)
        pin.framesForwardKinematics(skeleton.model, data, q_model)
        T = (
            om.offset_pose([0, 1, 0], [0.1, 0, 0])
            @ om.offset_pose([0.1, 0.2, 0.3], [0.2, -0.3, 0.4])
            @ om.joint_pose([([0, 1, 0], 2.0 * _simm(XS, YS, x))], [([0, 0, 1], x)])
            @ np.linalg.inv(om.offset_pose([0, 0.1, 0], [0.1, 0.2, 0]))
        )
        assert np.abs(data.oMf[skeleton.model.getFrameId("b")].homogeneous - T).max() < 1e-9


def test_standard_joint_types(tmp_path: Path) -> None:
    """Weld, Slider, Universal, Ball, Gimbal, Planar and Free joints as OpenSim defines them."""
    chain = [
        ("WeldJoint", "ground", "base", []),
        ("SliderJoint", "base", "a", ["s"]),
        ("UniversalJoint", "a", "b", ["u1", "u2"]),
        ("BallJoint", "b", "c", ["b1", "b2", "b3"]),
        ("GimbalJoint", "c", "d", ["g1", "g2", "g3"]),
        ("PlanarJoint", "d", "e", ["pz", "px", "py"]),
        ("FreeJoint", "e", "f", ["f1", "f2", "f3", "f4", "f5", "f6"]),
    ]
    rng = np.random.default_rng(9)
    offsets = {
        child: (
            rng.uniform(-0.2, 0.2, 3),
            rng.uniform(-0.5, 0.5, 3),
            rng.uniform(-0.2, 0.2, 3),
            rng.uniform(-0.5, 0.5, 3),
        )
        for _, _, child, _ in chain
    }
    joints = [
        om.joint(kind, f"j_{child}", parent, child, offsets[child], [om.coordinate(c) for c in coords])
        for kind, parent, child, coords in chain
    ]
    doc = om.document(
        [om.body(c) for _, _, c, _ in chain],
        joints,
        [om.marker(f"m_{c}", c, [0.1, 0, 0]) for _, _, c, _ in chain],
    )
    (tmp_path / "joints.osim").write_text(doc)
    import_osim(tmp_path / "joints.osim", tmp_path / "out")
    skeleton = load_skeleton(tmp_path / "out" / "joints.urdf", root="fixed")
    data = skeleton.model.createData()
    values = {c: rng.uniform(-0.8, 0.8) for _, _, _, cs in chain for c in cs}
    q = np.zeros(skeleton.model.nq)
    for name, v in values.items():
        q[skeleton.q_names.index(name)] = v
    pin.framesForwardKinematics(skeleton.model, data, q)
    X, Y, Z = [1, 0, 0], [0, 1, 0], [0, 0, 1]
    v = values
    motion = {
        "base": om.joint_pose([], []),
        "a": om.joint_pose([(X, v["s"])], []),
        "b": om.joint_pose([], [(X, v["u1"]), (Y, v["u2"])]),
        "c": om.joint_pose([], [(X, v["b1"]), (Y, v["b2"]), (Z, v["b3"])]),
        "d": om.joint_pose([], [(X, v["g1"]), (Y, v["g2"]), (Z, v["g3"])]),
        "e": om.joint_pose([(X, v["px"]), (Y, v["py"])], [(Z, v["pz"])]),
        "f": om.joint_pose(
            [(X, v["f4"]), (Y, v["f5"]), (Z, v["f6"])], [(X, v["f1"]), (Y, v["f2"]), (Z, v["f3"])]
        ),
    }
    T = np.eye(4)
    for _, _, child, _ in chain:
        pt, po, ct, co = offsets[child]
        T = T @ om.offset_pose(pt, po) @ motion[child] @ np.linalg.inv(om.offset_pose(ct, co))
        assert np.abs(data.oMf[skeleton.model.getFrameId(child)].homogeneous - T).max() < 1e-9, child


def test_vtp_geometry_is_converted_and_missing_files_listed(tmp_path: Path) -> None:
    vtp = (
        '<VTKFile type="PolyData"><PolyData><Piece NumberOfPoints="4" NumberOfPolys="2"><Points>'
        '<DataArray type="Float32" NumberOfComponents="3" format="ascii">0 0 0 1 0 0 1 1 0 0 1 0'
        '</DataArray></Points><Polys><DataArray type="Int32" Name="connectivity" format="ascii">'
        '0 1 2 3</DataArray><DataArray type="Int32" Name="offsets" format="ascii">4</DataArray>'
        "</Polys></Piece></PolyData></VTKFile>"
    )
    (tmp_path / "Geometry").mkdir()
    (tmp_path / "Geometry" / "quad.vtp").write_text(vtp)
    body = (
        '<Body name="a"><mass>1</mass><attached_geometry><Mesh name="g1"><mesh_file>quad.vtp'
        '</mesh_file><scale_factors>1 2 1</scale_factors></Mesh><Mesh name="g2"><mesh_file>gone.vtp'
        "</mesh_file></Mesh></attached_geometry></Body>"
    )
    doc = om.document(
        [body],
        [om.joint("PinJoint", "p", "ground", "a", ([0] * 3,) * 4, [om.coordinate("r")])],
        [om.marker("m", "a", [0, 0, 0])],
    )
    (tmp_path / "g.osim").write_text(doc)
    result = import_osim(tmp_path / "g.osim", tmp_path / "out")
    assert result.info["geometry"] == {"converted": ["quad.vtp"], "missing": ["gone.vtp"]}
    assert "gone.vtp" in result.summary()
    mesh = trimesh.load(tmp_path / "out" / "g_meshes" / "quad.stl")
    assert len(mesh.faces) == 2 and np.isclose(mesh.area, 1.0)
    assert 'scale="1.0 2.0 1.0"' in (tmp_path / "out" / "g.urdf").read_text()


@pytest.mark.parametrize(
    "text, message",
    [
        ("this is not xml <", "not valid XML"),
        (
            '<OpenSimDocument Version="40000"><Model name="m"><BodySet><objects/></BodySet></Model>'
            "</OpenSimDocument>",
            "has no bodies",
        ),
        (
            om.document(
                [om.body("a")],
                [om.joint("PinJoint", "p", "ground", "nobody", ([0] * 3,) * 4, [om.coordinate("r")])],
                [],
            ),
            "unknown body 'nobody'",
        ),
        (
            om.document(
                [om.body("a")],
                [
                    om.custom_joint(
                        "p",
                        "ground",
                        "a",
                        ([0] * 3,) * 4,
                        [om.coordinate("r")],
                        {"rotation1": (["r"], [0, 0, 1], '<StepFunction name="function"/>')},
                    )
                ],
                [],
            ),
            "unsupported function type StepFunction",
        ),
        (
            om.document([om.body("a", mass=float("inf"))],
                        [om.joint("PinJoint", "p", "ground", "a", ([0] * 3,) * 4, [om.coordinate("r")])],
                        []),
            "body a mass: expected finite numbers, got 'inf'",
        ),
        (
            om.document([om.body("a")],
                        [om.joint("PinJoint", "p", "ground", "a", ([float("nan"), 0, 0],) + ([0] * 3,) * 3,
                                  [om.coordinate("r")])],
                        []),
            "translation: expected finite numbers, got 'nan 0.0 0.0'",
        ),
        (
            om.document([om.body("a")],
                        [om.joint("PinJoint", "p", "ground", "a", ([0] * 3,) * 4,
                                  [om.coordinate("r", default=float("nan"))])],
                        []),
            "r default: expected finite numbers, got 'nan'",
        ),
    ],
)
def test_bad_input_exits_2_with_one_line_and_no_file(tmp_path: Path, capsys, text, message) -> None:
    (tmp_path / "bad.osim").write_text(text)
    out = tmp_path / "out"
    assert main(["import-osim", str(tmp_path / "bad.osim"), "--out-dir", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and message in err, err
    assert not out.exists()


def test_bad_coupling_and_coordinate_entries_in_a_map(leg_import, tmp_path: Path) -> None:
    _, skeleton, marker_map, _ = leg_import
    text = Path(marker_map.source).read_text()
    for extra, message in [
        ("coordinates:\n  nope: {value: 0, weight: 1}\n", "unknown joint 'nope'"),
        ("coordinates:\n  knee_angle_r: {value: 0, weight: -1}\n", "negative weight"),
    ]:
        path = tmp_path / "m.yaml"
        path.write_text(text + extra)
        with pytest.raises(Exception, match=message):
            load_marker_map(path).validate(skeleton.model)
    path = tmp_path / "c.yaml"
    path.write_text(
        "markers:\n  a: {frame: pelvis, position: [0, 0, 0]}\nconstraints:\n"
        "  - {type: coupling, joint: knee_r_translation1, of: knee_angle_r,"
        " function: {cubic: [1]}}\n"
    )
    with pytest.raises(Exception, match="unknown or malformed function 'cubic'"):
        load_marker_map(path)


def test_filter_keeps_couplings_and_coordinate_tasks(leg_import) -> None:
    """The smoother on the imported leg: couplings hold on its manifold (1e-9) and a coordinate task
    of weight 1e6 holds ankle_angle_r at its value (markers 1 mm noise elsewhere)."""
    from recon3d.pipeline import run_fit
    from recon3d.trial import Trial

    result, skeleton, marker_map, kin = leg_import
    names, values = _random_coordinates(np.random.default_rng(11), result.info)
    values = np.linspace(values[0], values[1], 30)
    ankle = names.index("ankle_angle_r")
    values[:, ankle] = 0.2
    truth = configuration(result.info, skeleton.q_names, names, values, marker_map.couplings)
    rng = np.random.default_rng(12)
    z = kin.marker_trajectory(truth) + rng.normal(0, 0.001, (30, kin.n_markers, 3))
    tasked = dataclasses.replace(marker_map, coordinates=(CoordinateTask("ankle_angle_r", 0.2, 1e6),))
    trial = Trial(tuple(marker_map.names), np.arange(30) / 100.0, z, "synthetic")
    fit = run_fit(skeleton, tasked, trial, method="smooth", marker_noise=0.001, process_noise=10.0)
    solved = np.isfinite(fit.q).all(axis=1)
    assert solved.sum() >= 25
    column = {n: i for i, n in enumerate(skeleton.q_names)}
    for q in fit.q[solved]:
        for c in marker_map.couplings:
            assert abs(q[column[c.joint]] - c.function.value(q[column[c.of]])) < 1e-9
    assert np.abs(fit.q[solved, column["ankle_angle_r"]] - 0.2).max() < 1e-5
