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

Everything here is static structure: numbers that change compiled code live in
:class:`SceneSpec`, which is hashable.
"""

from __future__ import annotations

import dataclasses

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


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """Static scene parameters (hashable: they change compiled code).

    Attributes:
      num_slots: object bodies in the model (the most objects a task can use).
      timestep: physics timestep in seconds.
      support_geom: "cylinder" or "box" for support surfaces (cost/accuracy knob).
    """

    num_slots: int = 6
    timestep: float = 0.01
    support_geom: str = "box"


def _support(name: str, pos, radius: float, spec: SceneSpec, rgba: str) -> str:
    x, y, z = pos
    if spec.support_geom == "cylinder":
        shape = f'type="cylinder" size="{radius} {SLAB_HALF_THICKNESS}"'
    elif spec.support_geom == "box":
        shape = f'type="box" size="{radius} {radius} {SLAB_HALF_THICKNESS}"'
    else:
        raise ValueError(f"support_geom must be 'cylinder' or 'box', got {spec.support_geom!r}")
    return (
        f'<geom name="{name}" {shape} pos="{x} {y} {z}" contype="0" conaffinity="3" '
        f'rgba="{rgba}" friction="1 0.01 0.001"/>'
    )


def _visual_box(name: str, pos, size, rgba: str) -> str:
    return (
        f'<geom name="{name}" type="box" size="{size[0]} {size[1]} {size[2]}" '
        f'pos="{pos[0]} {pos[1]} {pos[2]}" contype="0" conaffinity="0" rgba="{rgba}"/>'
    )


def _fixture_xml(fid: int, spec: SceneSpec) -> str:
    name = FIXTURES[fid]
    r = SUPPORT_RADIUS
    out = [f'<body name="{name}" pos="{LAYOUT_SLOTS[fid][0]} {LAYOUT_SLOTS[fid][1]} 0">']
    if fid == FRIDGE:
        top = SUPPORT_TOP[FRIDGE]
        out.append(
            _support("fridge_floor", (0, 0, top - SLAB_HALF_THICKNESS), r, spec, ".9 .9 1 1")
        )
        out.append(
            _visual_box(
                "fridge_body", (0, 0, top / 2 - 0.02), (r, r, top / 2 - 0.02), ".8 .8 .9 .4"
            )
        )
        # Lid hinged on its back edge; closed at 0, open at -LID_OPEN_ANGLE (swings up).
        out.append(f'<body name="fridge_lid" pos="0 {r + 0.01} {LID_Z}">')
        out.append(
            '<joint name="fridge_hinge" type="hinge" axis="1 0 0" range="-1.9 0.05" '
            'damping="2" armature="0.01"/>'
        )
        out.append(
            _support("fridge_lid_geom", (0, -(r + 0.01), 0), r + 0.01, spec, ".7 .7 .95 1").replace(
                "/>", ' mass="0.3"/>'
            )
        )
        out.append("</body>")
    elif fid == DRAWER:
        top = SUPPORT_TOP[DRAWER]
        out.append(
            _support("drawer_floor", (0, 0, top - SLAB_HALF_THICKNESS), r, spec, ".6 .4 .2 1")
        )
        out.append('<body name="drawer_cover" pos="0 0 0">')
        out.append(
            f'<joint name="drawer_slide" type="slide" axis="0 1 0" range="-0.01 {COVER_TRAVEL + 0.02}" '
            'damping="5" armature="0.01"/>'
        )
        out.append(
            _support("drawer_cover_geom", (0, 0, COVER_Z), r + 0.01, spec, ".5 .3 .15 1").replace(
                "/>", ' mass="0.3"/>'
            )
        )
        out.append("</body>")
    elif fid == SINK:
        top = SUPPORT_TOP[SINK]
        out.append(_support("sink_basin", (0, 0, top - SLAB_HALF_THICKNESS), r, spec, ".7 .8 .9 1"))
        hx, hy, hz = HANDLE_SITE[SINK]
        out.append(f'<body name="sink_faucet" pos="{hx} {hy} {hz}">')
        out.append(
            '<joint name="sink_faucet_hinge" type="hinge" axis="0 0 1" range="-0.1 1.4" damping="0.4" armature="0.005"/>'
        )
        out.append(
            '<geom type="capsule" size="0.01 0.04" euler="0 1.5708 0" contype="0" conaffinity="0" mass="0.05" rgba=".6 .6 .6 1"/>'
        )
        out.append("</body>")
    elif fid == STOVE:
        top = SUPPORT_TOP[STOVE]
        out.append(
            _support("stove_burner", (0, 0, top - SLAB_HALF_THICKNESS), r, spec, ".2 .2 .2 1")
        )
        hx, hy, hz = HANDLE_SITE[STOVE]
        out.append(f'<body name="stove_knob" pos="{hx} {hy} {hz}">')
        out.append(
            '<joint name="stove_knob_hinge" type="hinge" axis="0 1 0" range="-0.1 1.4" damping="0.4" armature="0.005"/>'
        )
        out.append(
            '<geom type="cylinder" size="0.02 0.01" contype="0" conaffinity="0" mass="0.05" rgba=".9 .1 .1 1"/>'
        )
        out.append("</body>")
    elif fid == TABLE:
        top = SUPPORT_TOP[TABLE]
        out.append(
            _support("table_top", (0, 0, top - SLAB_HALF_THICKNESS), r + 0.03, spec, ".55 .35 .2 1")
        )
        out.append(
            _visual_box(
                "table_leg", (0, 0, (top - 0.04) / 2), (0.02, 0.02, (top - 0.04) / 2), ".4 .25 .1 1"
            )
        )
    elif fid == LAMP:
        out.append(_visual_box("lamp_post", (0, 0.08, 0.25), (0.015, 0.015, 0.25), ".3 .3 .3 1"))
        hx, hy, hz = HANDLE_SITE[LAMP]
        out.append(f'<body name="lamp_switch" pos="{hx} {hy + 0.08} {hz + 0.07}">')
        out.append(
            '<joint name="lamp_switch_hinge" type="hinge" axis="1 0 0" range="-0.1 1.4" damping="0.4" armature="0.005"/>'
        )
        out.append(
            '<geom type="box" size="0.02 0.01 0.02" contype="0" conaffinity="0" mass="0.05" rgba="1 1 .3 1"/>'
        )
        out.append("</body>")
    out.append("</body>")
    return "\n".join(out)


def build_mjcf(spec: SceneSpec) -> str:
    """The scene's MJCF text for ``spec``."""
    if spec.num_slots < 1:
        raise ValueError(f"num_slots must be >= 1, got {spec.num_slots}")
    if spec.timestep <= 0:
        raise ValueError(f"timestep must be > 0, got {spec.timestep}")
    objects = []
    welds = []
    for i in range(spec.num_slots):
        px = -0.9 + 0.3 * i
        objects.append(
            f'<body name="obj{i}" pos="{px} 1.2 {OBJECT_RADIUS}">'
            f'<joint name="obj{i}_x" type="slide" axis="1 0 0" damping="0.3"/>'
            f'<joint name="obj{i}_y" type="slide" axis="0 1 0" damping="0.3"/>'
            f'<joint name="obj{i}_z" type="slide" axis="0 0 1" damping="0.3"/>'
            f'<geom name="obj{i}_geom" type="sphere" size="{OBJECT_RADIUS}" '
            f'mass="0.1" contype="1" conaffinity="0" friction="1 0.01 0.001" rgba=".9 .3 .3 1"/>'
            "</body>"
        )
        # relpose: object centre sits just below the gripper centre.
        drop = GRIPPER_RADIUS + OBJECT_RADIUS + 0.005
        welds.append(
            f'<weld name="grasp{i}" body1="gripper" body2="obj{i}" active="false" '
            f'relpose="0 0 {-drop} 1 0 0 0" solref="0.02 1"/>'
        )
    fixtures = "\n".join(_fixture_xml(f, spec) for f in range(len(FIXTURES)))
    grip = (
        '<body name="gripper" pos="0 0 0">'
        '<joint name="grip_x" type="slide" axis="1 0 0" damping="45"/>'
        '<joint name="grip_y" type="slide" axis="0 1 0" damping="45"/>'
        '<joint name="grip_z" type="slide" axis="0 0 1" damping="45"/>'
        f'<geom name="gripper_geom" type="sphere" size="{GRIPPER_RADIUS}" pos="0 0 0" mass="0.5" '
        'contype="2" conaffinity="0" rgba=".2 .8 .2 1"/>'
        "</body>"
    )
    actuators = [
        '<position name="act_x" joint="grip_x" kp="900" ctrlrange="-1.2 1.2"/>',
        '<position name="act_y" joint="grip_y" kp="900" ctrlrange="-1.0 1.0"/>',
        '<position name="act_z" joint="grip_z" kp="900" ctrlrange="0 1.0"/>',
        '<position name="act_fridge" joint="fridge_hinge" kp="40" ctrlrange="-1.9 0.05"/>',
        f'<position name="act_drawer" joint="drawer_slide" kp="300" ctrlrange="-0.01 {COVER_TRAVEL + 0.02}"/>',
        '<position name="act_sink" joint="sink_faucet_hinge" kp="20" ctrlrange="-0.1 1.4"/>',
        '<position name="act_stove" joint="stove_knob_hinge" kp="20" ctrlrange="-0.1 1.4"/>',
        '<position name="act_lamp" joint="lamp_switch_hinge" kp="20" ctrlrange="-0.1 1.4"/>',
    ]
    return f"""
<mujoco model="recapa_household">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{spec.timestep}" integrator="Euler" iterations="4" ls_iterations="6">
    <flag eulerdamp="enable"/>
  </option>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1" contype="0" conaffinity="3" rgba=".85 .85 .8 1"/>
    {grip}
    {fixtures}
    {"".join(objects)}
  </worldbody>
  <equality>
    {"".join(welds)}
  </equality>
  <actuator>
    {"".join(actuators)}
  </actuator>
</mujoco>
"""
