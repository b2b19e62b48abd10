"""The household scene as MJCF, built in code.

One gripper on three actuated slide joints, ``num_slots`` movable objects (spheres
on three slide joints each, so contacts stay cheap: object-object contacts are
filtered out by contype/conaffinity), and six fixtures on fixed bases. A reset moves
the fixtures to a random permutation of the six layout slots by giving each
environment its own ``body_pos`` for the fixture bases (MJX takes a per-env model
field under vmap; children of mocap bodies do not follow ``mocap_pos`` in MJX):

- ``fridge``  a chest fridge: a floor and a lid on a hinge joint (actuated);
- ``drawer``  a cabinet whose sliding cover runs on a slide joint (actuated);
- ``sink``    a basin and a faucet handle on a hinge joint (the toggle);
- ``stove``   a burner plate and a knob on a hinge joint (the toggle);
- ``table``   a table top;
- ``lamp``    a desk lamp with a switch on a hinge joint (the toggle).

The grasp is physical: one weld equality per object slot between the gripper and
the object, switched through ``data.eq_active``; it is only switched on when the
gripper has reached the object (see ``skills.py``).

Contact groups (bit masks), chosen so that only the contacts that matter exist:

- objects: contype 1, conaffinity 0 - they hit floor and support surfaces only;
- supports (floor, fridge floor, drawer floor, basin, burner, table top, lid and
  cover tops): contype 0, conaffinity 3 - touched by objects and by the gripper;
- gripper: contype 2, conaffinity 0.

Everything here is static structure; the two numbers that change it (object slots,
timestep) come from :class:`~recapa_jax.envs.config.EnvConfig`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

FIXTURES = ("fridge", "drawer", "sink", "stove", "table", "lamp")
FRIDGE, DRAWER, SINK, STOVE, TABLE, LAMP = range(6)
RECEPTACLES = (FRIDGE, DRAWER, SINK, STOVE, TABLE)  # where an object can be placed
OPENABLE = (FRIDGE, DRAWER)
TOGGLEABLE = (SINK, STOVE, LAMP)

# Layout slots (x, y) for the six fixtures, permuted per reset.
LAYOUT_SLOTS = np.array(
    [[-0.62, -0.36], [0.0, -0.36], [0.62, -0.36], [-0.62, 0.36], [0.0, 0.36], [0.62, 0.36]],
    dtype=np.float32,
)

OBJECT_RADIUS = 0.035
GRIPPER_RADIUS = 0.03
GRASP_DROP = GRIPPER_RADIUS + OBJECT_RADIUS + 0.005  # object centre below the gripper's, held
SAFE_Z = 0.78  # travel height, above every fixture including an open lid

# Per fixture, in the fixture's base frame: height of the support surface top
# (where an object rests), radius of the support, and the interaction site
# (handle / knob / switch) used by open, close and toggle.
SUPPORT_TOP = {FRIDGE: 0.20, DRAWER: 0.14, SINK: 0.24, STOVE: 0.30, TABLE: 0.36}
SUPPORT_RADIUS = 0.15
LID_Z = 0.40  # fridge lid centre height when closed
COVER_Z = 0.30  # drawer cover centre height
COVER_TRAVEL = 0.30  # how far the cover slides when opened
LID_OPEN_ANGLE = 1.75  # rad
TOGGLE_ON_ANGLE = 1.2  # rad, faucet / knob / switch
HANDLE_SITE = {
    FRIDGE: (0.0, -0.24, LID_Z + 0.05),  # in front of the lid, clear of its swing
    DRAWER: (0.0, -0.24, COVER_Z + 0.05),
    SINK: (0.14, 0.12, 0.34),
    STOVE: (0.14, -0.14, 0.36),
    LAMP: (0.0, 0.0, 0.45),
}
SLAB_HALF_THICKNESS = 0.02
IS_RECEPTACLE, IS_OPENABLE, IS_TOGGLEABLE = (
    np.isin(np.arange(len(FIXTURES)), group) for group in (RECEPTACLES, OPENABLE, TOGGLEABLE)
)
SUPPORT_TOP_Z = np.array([SUPPORT_TOP.get(f, 0.0) for f in range(len(FIXTURES))], np.float32)


class Joint(NamedTuple):
    """A fixture's moving part: its body, its joint and the joint's position actuator."""

    body: str
    name: str
    type: str
    axis: str
    range: str  # also the actuator's ctrlrange
    damping: float
    armature: float
    kp: int


def _toggle(body: str, axis: str) -> Joint:  # a faucet / knob / switch hinge
    return Joint(body, f"{body}_hinge", "hinge", axis, "-0.1 1.4", 0.4, 0.005, 20)


_COVER_RANGE = f"-0.01 {COVER_TRAVEL + 0.02}"
JOINTS = {
    FRIDGE: Joint("fridge_lid", "fridge_hinge", "hinge", "1 0 0", "-1.9 0.05", 2, 0.01, 40),
    DRAWER: Joint("drawer_cover", "drawer_slide", "slide", "0 1 0", _COVER_RANGE, 5, 0.01, 300),
    SINK: _toggle("sink_faucet", "0 0 1"),
    STOVE: _toggle("stove_knob", "0 1 0"),
    LAMP: _toggle("lamp_switch", "1 0 0"),
}
# support slab per fixture: geom name, radius beyond SUPPORT_RADIUS, colour
_SLABS = {
    FRIDGE: ("fridge_floor", 0, ".9 .9 1 1"),
    DRAWER: ("drawer_floor", 0, ".6 .4 .2 1"),
    SINK: ("sink_basin", 0, ".7 .8 .9 1"),
    STOVE: ("stove_burner", 0, ".2 .2 .2 1"),
    TABLE: ("table_top", 0.03, ".55 .35 .2 1"),
}
_FRIDGE_H, _LEG_H = SUPPORT_TOP[FRIDGE] / 2 - 0.02, (SUPPORT_TOP[TABLE] - 0.04) / 2
_VISUALS = {  # collision-free boxes: name, centre, half sizes, colour
    FRIDGE: ("fridge_body", (0, 0, _FRIDGE_H), (SUPPORT_RADIUS,) * 2 + (_FRIDGE_H,), ".8 .8 .9 .4"),
    TABLE: ("table_leg", (0, 0, _LEG_H), (0.02, 0.02, _LEG_H), ".4 .25 .1 1"),
    LAMP: ("lamp_post", (0, 0.08, 0.25), (0.015, 0.015, 0.25), ".3 .3 .3 1"),
}
_HANDLE_GEOM = 'contype="0" conaffinity="0" mass="0.05"'


def _support(name: str, pos, radius: float, rgba: str) -> str:
    """A square support slab (box geom) touched by objects and the gripper."""
    x, y, z = pos
    return (
        f'<geom name="{name}" type="box" size="{radius} {radius} {SLAB_HALF_THICKNESS}" '
        f'pos="{x} {y} {z}" contype="0" conaffinity="3" rgba="{rgba}" friction="1 0.01 0.001"/>'
    )


def _visual_box(name: str, pos, size, rgba: str) -> str:
    return (
        f'<geom name="{name}" type="box" size="{size[0]} {size[1]} {size[2]}" '
        f'pos="{pos[0]} {pos[1]} {pos[2]}" contype="0" conaffinity="0" rgba="{rgba}"/>'
    )


def _moving_part(fid: int) -> tuple[str, str]:
    """(body position in the fixture frame, geom) of a fixture's moving part."""
    r = SUPPORT_RADIUS
    hx, hy, hz = HANDLE_SITE.get(fid, (0, 0, 0))
    if fid == FRIDGE:  # lid hinged on its back edge: closed at 0, open at -LID_OPEN_ANGLE (up)
        lid = _support("fridge_lid_geom", (0, -(r + 0.01), 0), r + 0.01, ".7 .7 .95 1")
        return f"0 {r + 0.01} {LID_Z}", lid.replace("/>", ' mass="0.3"/>')
    if fid == DRAWER:
        cover = _support("drawer_cover_geom", (0, 0, COVER_Z), r + 0.01, ".5 .3 .15 1")
        return "0 0 0", cover.replace("/>", ' mass="0.3"/>')
    if fid == SINK:
        shape = 'type="capsule" size="0.01 0.04" euler="0 1.5708 0"'
        return f"{hx} {hy} {hz}", f'<geom {shape} {_HANDLE_GEOM} rgba=".6 .6 .6 1"/>'
    if fid == STOVE:
        shape = 'type="cylinder" size="0.02 0.01"'
        return f"{hx} {hy} {hz}", f'<geom {shape} {_HANDLE_GEOM} rgba=".9 .1 .1 1"/>'
    shape = 'type="box" size="0.02 0.01 0.02"'  # the lamp's switch
    return f"{hx} {hy + 0.08} {hz + 0.07}", f'<geom {shape} {_HANDLE_GEOM} rgba="1 1 .3 1"/>'


def _fixture_xml(fid: int) -> str:
    out = [f'<body name="{FIXTURES[fid]}" pos="{LAYOUT_SLOTS[fid][0]} {LAYOUT_SLOTS[fid][1]} 0">']
    if fid in _SLABS:
        name, grow, rgba = _SLABS[fid]
        z = SUPPORT_TOP[fid] - SLAB_HALF_THICKNESS
        out.append(_support(name, (0, 0, z), SUPPORT_RADIUS + grow, rgba))
    if fid in _VISUALS:
        out.append(_visual_box(*_VISUALS[fid]))
    if fid in JOINTS:
        j = JOINTS[fid]
        pos, geom = _moving_part(fid)
        out += [
            f'<body name="{j.body}" pos="{pos}">',
            f'<joint name="{j.name}" type="{j.type}" axis="{j.axis}" range="{j.range}" '
            f'damping="{j.damping}" armature="{j.armature}"/>',
            geom,
            "</body>",
        ]
    out.append("</body>")
    return "\n".join(out)


def _slides(body: str, damping) -> str:
    """The three slide joints (x, y, z) that move a free body."""
    return "".join(
        f'<joint name="{body}_{a}" type="slide" axis="{ax}" damping="{damping}"/>'
        for a, ax in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1"))
    )


def _object_xml(i: int) -> str:
    return (
        f'<body name="obj{i}" pos="{-0.9 + 0.3 * i} 1.2 {OBJECT_RADIUS}">{_slides(f"obj{i}", 0.3)}'
        f'<geom name="obj{i}_geom" type="sphere" size="{OBJECT_RADIUS}" '
        f'mass="0.1" contype="1" conaffinity="0" friction="1 0.01 0.001" rgba=".9 .3 .3 1"/>'
        "</body>"
    )


_GRIPPER_XML = (
    f'<body name="gripper" pos="0 0 0">{_slides("grip", 45)}'
    f'<geom name="gripper_geom" type="sphere" size="{GRIPPER_RADIUS}" pos="0 0 0" mass="0.5" '
    'contype="2" conaffinity="0" rgba=".2 .8 .2 1"/>'
    "</body>"
)
_ACTUATORS_XML = "".join(
    [
        f'<position name="act_{a}" joint="grip_{a}" kp="900" ctrlrange="{r}"/>'
        for a, r in (("x", "-1.2 1.2"), ("y", "-1.0 1.0"), ("z", "0 1.0"))
    ]
    + [
        f'<position name="act_{FIXTURES[f]}" joint="{j.name}" kp="{j.kp}" ctrlrange="{j.range}"/>'
        for f, j in JOINTS.items()
    ]
)


def build_mjcf(num_slots: int, timestep: float) -> str:
    """The scene's MJCF text: ``num_slots`` object bodies, ``timestep`` seconds (both
    validated by ``EnvConfig``)."""
    objects = "".join(_object_xml(i) for i in range(num_slots))
    welds = "".join(  # the grasp: the object centre sits just below the gripper centre
        f'<weld name="grasp{i}" body1="gripper" body2="obj{i}" active="false" '
        f'relpose="0 0 {-GRASP_DROP} 1 0 0 0" solref="0.02 1"/>'
        for i in range(num_slots)
    )
    fixtures = "\n".join(_fixture_xml(f) for f in range(len(FIXTURES)))
    return f"""
<mujoco model="recapa_household">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="Euler" iterations="4" ls_iterations="6">
    <flag eulerdamp="enable"/>
  </option>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1" contype="0" conaffinity="3" rgba=".85 .85 .8 1"/>
    {_GRIPPER_XML}
    {fixtures}
    {objects}
  </worldbody>
  <equality>
    {welds}
  </equality>
  <actuator>
    {_ACTUATORS_XML}
  </actuator>
</mujoco>
"""
