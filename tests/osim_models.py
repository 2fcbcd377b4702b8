"""Small OpenSim models written as .osim text for the import tests, and an independent evaluation of
their body poses from the same numbers (OpenSim's CustomJoint: X_FM = translations along their axes
in F, then body-fixed rotations about rotation1, 2, 3; offset frames with body-fixed XYZ angles)."""

from __future__ import annotations

import numpy as np

ZERO = '<Constant name="function"><value>0</value></Constant>'
LIN = '<LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction>'
KNOTS_X = [-2.0944, -1.5, -1.0, -0.5, 0.0, 0.3, 1.0]
KNOTS_Y = [0.02, 0.015, 0.004, -0.003, -0.006, -0.004, 0.001]
PATELLA_Y = [0.3, 0.25, 0.15, 0.05, -0.02, -0.05, -0.1]
POLY = [0.01, -0.03, 0.05, 0.002]  # highest power first
POLY_Y = [0.004, 0.01, -0.02, -0.41]


def vec(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def spline(x, y, name="function") -> str:
    return f'<SimmSpline name="{name}"><x>{vec(x)}</x><y>{vec(y)}</y></SimmSpline>'


def poly(c, name="function") -> str:
    return f'<PolynomialFunction name="{name}"><coefficients>{vec(c)}</coefficients></PolynomialFunction>'


def multiplier(scale, inner) -> str:
    return (
        f'<MultiplierFunction name="function"><function>{inner}</function>'
        f"<scale>{scale!r}</scale></MultiplierFunction>"
    )


def coordinate(name, default=0.0, rng=(-3.0, 3.0), locked=False) -> str:
    return (
        f'<Coordinate name="{name}"><default_value>{default!r}</default_value>'
        f"<range>{vec(rng)}</range><locked>{str(locked).lower()}</locked></Coordinate>"
    )


def frames(joint, parent, child, pt, po, ct, co) -> str:
    ppath = "/ground" if parent == "ground" else f"/bodyset/{parent}"
    return (
        f"<socket_parent_frame>{parent}_offset_{joint}</socket_parent_frame>"
        f"<socket_child_frame>{child}_offset_{joint}</socket_child_frame>"
        f'<frames><PhysicalOffsetFrame name="{parent}_offset_{joint}"><socket_parent>{ppath}'
        f"</socket_parent><translation>{vec(pt)}</translation><orientation>{vec(po)}</orientation>"
        f'</PhysicalOffsetFrame><PhysicalOffsetFrame name="{child}_offset_{joint}"><socket_parent>'
        f"/bodyset/{child}</socket_parent><translation>{vec(ct)}</translation><orientation>{vec(co)}"
        f"</orientation></PhysicalOffsetFrame></frames>"
    )


def custom_joint(name, parent, child, offsets, coords, axes) -> str:
    """``axes``: {axis name: (coordinate names, axis vector, function xml)}."""
    body = "".join(
        f'<TransformAxis name="{a}"><coordinates>{" ".join(c)}</coordinates><axis>{vec(v)}</axis>{f}'
        f"</TransformAxis>"
        for a, (c, v, f) in axes.items()
    )
    return (
        f'<CustomJoint name="{name}">{frames(name, parent, child, *offsets)}<coordinates>'
        f"{''.join(coords)}</coordinates><SpatialTransform>{body}</SpatialTransform></CustomJoint>"
    )


def joint(kind, name, parent, child, offsets, coords) -> str:
    return (
        f'<{kind} name="{name}">{frames(name, parent, child, *offsets)}<coordinates>'
        f"{''.join(coords)}</coordinates></{kind}>"
    )


def body(name, mass=1.0) -> str:
    return (
        f'<Body name="{name}"><mass>{mass!r}</mass><mass_center>0.01 -0.1 0.02</mass_center>'
        f"<inertia>0.1 0.2 0.3 0.01 0.02 0.03</inertia></Body>"
    )


def marker(name, body_name, loc) -> str:
    return (
        f'<Marker name="{name}"><socket_parent_frame>/bodyset/{body_name}</socket_parent_frame>'
        f"<location>{vec(loc)}</location><fixed>false</fixed></Marker>"
    )


def document(bodies, joints, markers, constraints="") -> str:
    return (
        '<?xml version="1.0" encoding="UTF-8" ?><OpenSimDocument Version="40000"><Model name="m">'
        f"<BodySet><objects>{''.join(bodies)}</objects></BodySet>"
        f"<JointSet><objects>{''.join(joints)}</objects></JointSet>"
        f"<ConstraintSet><objects>{constraints}</objects></ConstraintSet>"
        f"<MarkerSet><objects>{''.join(markers)}</objects></MarkerSet></Model></OpenSimDocument>"
    )


# ---- the leg model: free root with offsets, oblique hip with a linear coupling, a walker-like knee
# (one coordinate drives three rotations and two translations), a pin ankle, a locked toe, a patella
# held by a CoordinateCouplerConstraint.
def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


HIP_AXES = [_unit([0.1, 0.2, 1.0]), _unit([1.0, -0.1, 0.05]), _unit([0.0, 1.0, 0.1])]
OFFSETS = {
    "ground_pelvis": ([0.1, 0.0, 0.2], [0.1, -0.2, 0.3], [0.05, -0.02, 0.01], [0.05, 0.02, -0.1]),
    "hip_r": ([-0.07, -0.06, 0.08], [0.02, 0.1, -0.05], [0.01, 0.02, 0.0], [0.0, -0.1, 0.2]),
    "knee_r": ([0.0, -0.4, 0.0], [0.0, 0.0, 0.05], [0.0, 0.0, 0.01], [0.03, 0.0, 0.0]),
    "ankle_r": ([0.0, -0.43, 0.0], [0.175, -0.1, 0.4], [0.0, 0.0, 0.0], [-0.2, 0.1, 0.0]),
    "mtp_r": ([0.18, -0.002, 0.001], [-0.5, 0.3, 0.1], [0.0, 0.0, 0.0], [0.1, 0.0, 0.0]),
    "patellofemoral_r": ([0.05, -0.02, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.1, 0.0]),
}
MTP_LOCKED = 0.3


def leg_model() -> str:
    bodies = [
        body("pelvis", 10.0),
        body("femur_r", 8.0),
        body("tibia_r", 3.5),
        body("foot_r", 1.2),
        body("toes_r", 0.2),
        body("patella_r", 0.1),
    ]
    joints = [
        custom_joint(
            "ground_pelvis",
            "ground",
            "pelvis",
            OFFSETS["ground_pelvis"],
            [
                coordinate(n)
                for n in (
                    "pelvis_tilt",
                    "pelvis_list",
                    "pelvis_rotation",
                    "pelvis_tx",
                    "pelvis_ty",
                    "pelvis_tz",
                )
            ],
            {
                "rotation1": (["pelvis_tilt"], [0, 0, 1], LIN),
                "rotation2": (["pelvis_list"], [1, 0, 0], LIN),
                "rotation3": (["pelvis_rotation"], [0, 1, 0], LIN),
                "translation1": (["pelvis_tx"], [1, 0, 0], LIN),
                "translation2": (["pelvis_ty"], [0, 1, 0], LIN),
                "translation3": (["pelvis_tz"], [0, 0, 1], LIN),
            },
        ),
        custom_joint(
            "hip_r",
            "pelvis",
            "femur_r",
            OFFSETS["hip_r"],
            [coordinate(n, rng=(-2, 2)) for n in ("hip_flexion_r", "hip_adduction_r", "hip_rotation_r")],
            {
                "rotation1": (["hip_flexion_r"], HIP_AXES[0], LIN),
                "rotation2": (["hip_adduction_r"], HIP_AXES[1], LIN),
                "rotation3": (["hip_rotation_r"], HIP_AXES[2], LIN),
                "translation1": (
                    ["hip_flexion_r"],
                    [1, 0, 0],
                    '<LinearFunction name="function"><coefficients>0.01 0.002'
                    "</coefficients></LinearFunction>",
                ),
                "translation2": ([], [0, 1, 0], '<Constant name="function"><value>0</value></Constant>'),
                "translation3": ([], [0, 0, 1], '<Constant name="function"><value>0.004</value></Constant>'),
            },
        ),
        custom_joint(
            "knee_r",
            "femur_r",
            "tibia_r",
            OFFSETS["knee_r"],
            [coordinate("knee_angle_r", rng=(-2.0944, 0.17))],
            {
                "rotation1": (["knee_angle_r"], [0, 0, 1], LIN),
                "rotation2": (["knee_angle_r"], [1, 0, 0], spline(KNOTS_X, KNOTS_Y)),
                "rotation3": (["knee_angle_r"], [0, 1, 0], poly(POLY)),
                "translation1": (["knee_angle_r"], [1, 0, 0], multiplier(1.1, spline(KNOTS_X, KNOTS_Y, "f"))),
                "translation2": (
                    ["knee_angle_r"],
                    [0, 1, 0],
                    multiplier(1.05, multiplier(0.9, poly(POLY_Y, "f"))),
                ),
                "translation3": ([], [0, 0, 1], '<Constant name="function"><value>0.003</value></Constant>'),
            },
        ),
        joint(
            "PinJoint",
            "ankle_r",
            "tibia_r",
            "foot_r",
            OFFSETS["ankle_r"],
            [coordinate("ankle_angle_r", rng=(-1, 1))],
        ),
        joint(
            "PinJoint",
            "mtp_r",
            "foot_r",
            "toes_r",
            OFFSETS["mtp_r"],
            [coordinate("mtp_angle_r", default=MTP_LOCKED, rng=(-1, 1), locked=True)],
        ),
        custom_joint(
            "patellofemoral_r",
            "femur_r",
            "patella_r",
            OFFSETS["patellofemoral_r"],
            [coordinate("patella_angle_r")],
            {
                "rotation1": (["patella_angle_r"], [0, 0, 1], LIN),
                "rotation2": ([], [1, 0, 0], ZERO),
                "rotation3": ([], [0, 1, 0], ZERO),
            },
        ),
    ]
    rng = np.random.default_rng(3)
    markers = [
        marker(f"{b}_{k}", b, rng.uniform(-0.1, 0.1, 3))
        for b in ("pelvis", "femur_r", "tibia_r", "foot_r", "toes_r", "patella_r")
        for k in range(3)
    ]
    coupler = (
        '<CoordinateCouplerConstraint name="patella_coupler"><coupled_coordinates_function>'
        f"{spline(KNOTS_X, PATELLA_Y, 'f')}</coupled_coordinates_function>"
        "<independent_coordinate_names>knee_angle_r</independent_coordinate_names>"
        "<dependent_coordinate_name>patella_angle_r</dependent_coordinate_name>"
        "</CoordinateCouplerConstraint>"
    )
    return document(bodies, joints, markers, coupler)


def rotation(axis, angle) -> np.ndarray:
    """Rodrigues' rotation about a unit ``axis`` by ``angle`` [rad]."""
    a = _unit(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def pose(R=None, p=None) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.eye(3) if R is None else R
    T[:3, 3] = np.zeros(3) if p is None else p
    return T


def offset_pose(t, o) -> np.ndarray:
    R = rotation([1, 0, 0], o[0]) @ rotation([0, 1, 0], o[1]) @ rotation([0, 0, 1], o[2])
    return pose(R, t)


def joint_pose(translations, rotations) -> np.ndarray:
    """X_FM from [(axis, value)] translations (in F) and [(axis, angle)] body-fixed rotations."""
    T = pose(p=sum(np.asarray(v, float) * x for v, x in translations) if translations else None)
    for axis, angle in rotations:
        T = T @ pose(rotation(axis, angle))
    return T


def leg_poses(c: dict[str, float], simm) -> dict[str, np.ndarray]:
    """World poses (4×4) of the leg model's bodies at coordinates ``c``; ``simm(x, y, at)`` is the
    SimmSpline (checked against OpenSim's numbers elsewhere)."""
    k = c["knee_angle_r"]
    X = {
        "ground_pelvis": joint_pose(
            [([1, 0, 0], c["pelvis_tx"]), ([0, 1, 0], c["pelvis_ty"]), ([0, 0, 1], c["pelvis_tz"])],
            [([0, 0, 1], c["pelvis_tilt"]), ([1, 0, 0], c["pelvis_list"]), ([0, 1, 0], c["pelvis_rotation"])],
        ),
        "hip_r": joint_pose(
            [([1, 0, 0], 0.01 * c["hip_flexion_r"] + 0.002), ([0, 0, 1], 0.004)],
            list(zip(HIP_AXES, [c["hip_flexion_r"], c["hip_adduction_r"], c["hip_rotation_r"]], strict=True)),
        ),
        "knee_r": joint_pose(
            [
                ([1, 0, 0], 1.1 * simm(KNOTS_X, KNOTS_Y, k)),
                ([0, 1, 0], 1.05 * 0.9 * np.polyval(POLY_Y, k)),
                ([0, 0, 1], 0.003),
            ],
            [([0, 0, 1], k), ([1, 0, 0], simm(KNOTS_X, KNOTS_Y, k)), ([0, 1, 0], np.polyval(POLY, k))],
        ),
        "ankle_r": joint_pose([], [([0, 0, 1], c["ankle_angle_r"])]),
        "mtp_r": joint_pose([], [([0, 0, 1], MTP_LOCKED)]),
        "patellofemoral_r": joint_pose([], [([0, 0, 1], simm(KNOTS_X, PATELLA_Y, k))]),
    }
    tree = [
        ("ground_pelvis", "ground", "pelvis"),
        ("hip_r", "pelvis", "femur_r"),
        ("knee_r", "femur_r", "tibia_r"),
        ("ankle_r", "tibia_r", "foot_r"),
        ("mtp_r", "foot_r", "toes_r"),
        ("patellofemoral_r", "femur_r", "patella_r"),
    ]
    poses = {"ground": np.eye(4)}
    for name, parent, child in tree:
        pt, po, ct, co = OFFSETS[name]
        poses[child] = poses[parent] @ offset_pose(pt, po) @ X[name] @ np.linalg.inv(offset_pose(ct, co))
    return poses
