"""The mini-kitchen scene, generated as MJCF from Python (App. C.2; docs/architecture.md, "The mini-world").

Frame: the robot's base frame, +x forward, +y left, +z up; the counter top is z = 0 and the back
wall stands at x = ``WALL_X``. Every object of the catalogue is in every model; objects not used by
a layout are parked off the counter, out of view, so one compiled model serves every task.

- graspable objects: free bodies of simple shapes and colours (carrot, eggplant, banana, ...);
- containers (yellow plate, pan, pot): static mocap bodies, moved per layout;
- picture cards: thin mocap boxes whose top shows a generated picture and a printed word;
- the robot: a floating hand on three slide joints (x, y, z) with two slide fingers, driven by
  position actuators; the grasp point is the site ``grasp`` between the fingertips.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from ..core.errors import UnknownName

WALL_X = 0.62
COUNTER = dict(x=(0.05, 0.62), y=(-0.35, 0.35))
#: Where the end effector may go (grasp point, metres). z = 0.012 puts the fingertips on the counter;
#: the bounds reach a little into the counter and the wall, so the safety filter is what stops a
#: policy from pushing into them (as on the real robot, App. C.2).
WORKSPACE = dict(x=(0.12, 0.64), y=(-0.30, 0.30), z=(0.0, 0.30))
HOME = (0.25, 0.0, 0.15)  # the robot's initial grasp-point position, constant between trials (App. C.1)
FINGER_OPEN = 0.045  # half-opening of the fingers when open (metres)


@dataclass(frozen=True)
class ObjectSpec:
    """A graspable object: MuJoCo geom type, half-sizes (metres) and colour."""

    name: str
    shape: str
    size: tuple
    rgba: tuple
    euler: tuple = (0.0, 0.0, 0.0)  # resting orientation (degrees)

    @property
    def rest_z(self) -> float:
        """Height of the body centre when lying on the counter."""
        if self.shape == "capsule":
            return self.size[0]
        if self.shape == "sphere":
            return self.size[0]
        if self.shape in ("ellipsoid", "box"):
            return self.size[2]
        raise ValueError(self.shape)


# Long objects lie along x; the fingers close along y, so they grip across the object's width.
OBJECTS = {
    "carrot": ObjectSpec("carrot", "capsule", (0.012, 0.035), (0.95, 0.45, 0.08, 1), (0, 90, 0)),
    "eggplant": ObjectSpec("eggplant", "ellipsoid", (0.045, 0.024, 0.018), (0.40, 0.12, 0.50, 1)),
    "banana": ObjectSpec("banana", "capsule", (0.012, 0.04), (0.98, 0.88, 0.20, 1), (0, 90, 0)),
    "fish": ObjectSpec("fish", "ellipsoid", (0.045, 0.018, 0.015), (0.35, 0.55, 0.75, 1)),
    "corn": ObjectSpec("corn", "capsule", (0.014, 0.03), (0.95, 0.80, 0.35, 1), (0, 90, 0)),
    "tomato": ObjectSpec("tomato", "sphere", (0.02,), (0.85, 0.12, 0.10, 1)),
    "spoon": ObjectSpec("spoon", "box", (0.045, 0.01, 0.008), (0.75, 0.75, 0.78, 1)),
    "green pepper": ObjectSpec("green pepper", "sphere", (0.021,), (0.20, 0.65, 0.20, 1)),
}

#: Named colours an object can be painted with (RGBA).
COLOUR_RGBA = {
    "orange": (0.95, 0.45, 0.08, 1),
    "red": (0.85, 0.12, 0.10, 1),
    "yellow": (0.98, 0.88, 0.20, 1),
    "green": (0.30, 0.70, 0.20, 1),
    "white": (0.96, 0.96, 0.93, 1),
    "purple": (0.40, 0.12, 0.50, 1),
    "blue": (0.35, 0.55, 0.75, 1),
    "pink": (0.95, 0.55, 0.72, 1),
    "silver": (0.75, 0.75, 0.78, 1),
    "black": (0.10, 0.10, 0.11, 1),
}
#: The colours each object comes in (the first is its default, used by the robot tasks). Within a
#: shape (capsules: carrot, banana, corn; ellipsoids: eggplant, fish; spheres: tomato, green
#: pepper) the variants keep the objects apart, except banana and corn, which are both yellow by
#: default. A layout's ``colours`` picks a variant per instance (the mini-internet does, so that
#: 'what colour is the X?' needs the image).
OBJECT_COLOURS = {
    "carrot": ("orange", "red"),
    "eggplant": ("purple", "white"),
    "banana": ("yellow", "green"),
    "fish": ("blue", "pink"),
    "corn": ("yellow", "white"),
    "tomato": ("red", "yellow"),
    "spoon": ("silver", "black"),
    "green pepper": ("green",),
}


@dataclass(frozen=True)
class ContainerSpec:
    """A place to put things: a flat disc (plate) or a low cylinder with a rim (pan, pot)."""

    name: str
    radius: float
    height: float
    rgba: tuple
    preposition: str  # 'on' or 'in', as an instruction says it


CONTAINERS = {
    "yellow plate": ContainerSpec("yellow plate", 0.07, 0.006, (0.98, 0.85, 0.25, 1), "on"),
    "pan": ContainerSpec("pan", 0.075, 0.01, (0.18, 0.18, 0.20, 1), "in"),
    "pot": ContainerSpec("pot", 0.065, 0.01, (0.55, 0.55, 0.60, 1), "in"),
}

#: Picture cards: name -> (what is drawn, printed word). 'Ash Ketchum' and 'NASA' are the paper's
#: pictures; ours are drawn here (a character-like figure, a space-agency-like logo), never named
#: in the robot data.
CARDS = {
    "Ash Ketchum": ("figure", "ASH"),
    "NASA": ("logo", "NASA"),
    "star": ("star", "STAR"),
}
CARD_HALF = (0.045, 0.045, 0.002)


def card_texture(kind: str, word: str, size: int = 128) -> bytes:
    """A PNG for a picture card: a generated drawing with a printed word. No downloaded assets."""
    from PIL import Image, ImageDraw

    im = Image.new("RGB", (size, size), (245, 245, 240))
    d = ImageDraw.Draw(im)
    s = size
    if kind == "figure":  # a character-like figure: face, red-and-white cap, blue jacket
        d.rectangle([s * 0.28, s * 0.55, s * 0.72, s * 0.85], fill=(40, 70, 170))
        d.ellipse([s * 0.33, s * 0.22, s * 0.67, s * 0.58], fill=(250, 210, 170))
        d.pieslice([s * 0.30, s * 0.10, s * 0.70, s * 0.45], 180, 360, fill=(220, 30, 30))
        d.rectangle([s * 0.45, s * 0.20, s * 0.55, s * 0.27], fill=(255, 255, 255))
        d.ellipse([s * 0.42, s * 0.36, s * 0.46, s * 0.40], fill=(20, 20, 20))
        d.ellipse([s * 0.54, s * 0.36, s * 0.58, s * 0.40], fill=(20, 20, 20))
    elif kind == "logo":  # a space-agency-like logo: blue disc, white stars, red swoosh
        d.ellipse([s * 0.12, s * 0.08, s * 0.88, s * 0.84], fill=(20, 50, 160))
        for x, y in [(0.3, 0.3), (0.6, 0.22), (0.7, 0.55), (0.35, 0.62)]:
            d.ellipse([s * x, s * y, s * x + 4, s * y + 4], fill=(255, 255, 255))
        d.polygon([(s * 0.15, s * 0.62), (s * 0.85, s * 0.30), (s * 0.60, s * 0.50)], fill=(220, 30, 40))
    elif kind == "star":
        c, r1, r2 = (s * 0.5, s * 0.45), s * 0.36, s * 0.15
        pts = [
            (
                c[0] + (r1 if i % 2 == 0 else r2) * np.sin(i * np.pi / 5),
                c[1] - (r1 if i % 2 == 0 else r2) * np.cos(i * np.pi / 5),
            )
            for i in range(10)
        ]
        d.polygon(pts, fill=(240, 190, 20))
    else:
        raise UnknownName(f"unknown card picture {kind!r}")
    d.text((s * 0.5, s * 0.93), word, fill=(10, 10, 10), anchor="ms", font_size=max(10, s // 8))
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return buf.getvalue()


def parked_position(i: int) -> tuple:
    """Parking spot for unused bodies: on the floor behind the camera, out of its view."""
    return (-2.0 - 0.25 * (i % 6), -2.0 - 0.25 * (i // 6), -0.55)


def _lookat_xyaxes(pos, target, up=(0, 0, 1)):
    f = np.asarray(target, float) - np.asarray(pos, float)
    f /= np.linalg.norm(f)
    right = np.cross(f, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, f)
    return " ".join(f"{v:.4f}" for v in (*right, *cam_up))


#: The third-person camera on the robot's right side (App. C.2): behind and to the right, looking
#: across the counter so that +x (forward) recedes upward in the image and +y (left) goes left.
#: Camera pixels (square) that the policies see: the default image size of the env, the expert's
#: demonstrations, the closed loop and the micro base.
IMAGE_SIZE = 64
CAMERA_POS = (-0.10, -0.30, 0.46)
CAMERA_TARGET = (0.38, 0.0, 0.0)
CAMERA_FOVY = 50.0


@dataclass(frozen=True)
class Rendering:
    """How the camera image is made: the renderer's realism and the camera's framing, which the
    mini-world may change where the image lacks a cue a real camera image has (docs/architecture.md).
    The scene's physics, objects and tasks are the same under every rendering.

    The default is the rendering the shipped base and policies were trained on.
    """

    #: a ceiling light that casts shadows (as a room's does): the gripper's shadow on the counter is
    #: then a cue of its height, which the image lacks without it
    shadows: bool = False
    #: the camera's position and the point it looks at (metres, base frame), and its vertical field of view
    camera_pos: tuple = CAMERA_POS
    camera_target: tuple = CAMERA_TARGET
    fovy: float = CAMERA_FOVY

    def __post_init__(self):
        if not 5.0 <= float(self.fovy) <= 120.0:
            raise ValueError(f"fovy must be in [5, 120] degrees, got {self.fovy!r}")
        if np.allclose(self.camera_pos, self.camera_target):
            raise ValueError("the camera cannot look at its own position")

    @property
    def name(self) -> str:
        """The name in ``RENDERINGS``, or 'custom'."""
        return next((k for k, v in RENDERINGS.items() if v == self), "custom")


#: The renderings of the headroom sweep (``vision_probe.rendering_sweep``). 'counter' keeps the
#: camera on the robot's right side and brings it closer and lower in field of view, so that the
#: counter fills the frame instead of about half of it (the rest: wall, floor, counter edge).
RENDERINGS = {
    "classic": Rendering(),
    "shadows": Rendering(shadows=True),
    "counter": Rendering(camera_pos=(-0.02, -0.24, 0.40), camera_target=(0.36, 0.0, 0.02), fovy=42.0),
    "counter+shadows": Rendering(
        shadows=True, camera_pos=(-0.02, -0.24, 0.40), camera_target=(0.36, 0.0, 0.02), fovy=42.0
    ),
}


def get_rendering(rendering) -> Rendering:
    """A ``Rendering`` from itself, a name in ``RENDERINGS``, a dict of its fields, or None (the default)."""
    if rendering is None:
        return Rendering()
    if isinstance(rendering, Rendering):
        return rendering
    if isinstance(rendering, str):
        if rendering not in RENDERINGS:
            raise UnknownName(f"unknown rendering {rendering!r}; choose from {sorted(RENDERINGS)} or pass a Rendering")
        return RENDERINGS[rendering]
    if isinstance(rendering, dict):
        fields = {k: tuple(v) if isinstance(v, list) else v for k, v in rendering.items()}
        return Rendering(**fields)
    raise TypeError(f"rendering must be a Rendering, a name, a dict or None, got {type(rendering).__name__}")


def project_point(xyz, rendering=None) -> tuple[float, float]:
    """Where a point (metres, base frame) appears in the camera image: (u, v) in [0, 1], u from the
    left edge, v from the top (a pinhole camera at the rendering's pose with its vertical field of
    view; the image is square). Points behind the camera raise ``ValueError``."""
    r = get_rendering(rendering)
    pos = np.asarray(r.camera_pos, float)
    f = np.asarray(r.camera_target, float) - pos
    f /= np.linalg.norm(f)
    right = np.cross(f, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    d = np.asarray(xyz, float) - pos
    depth = float(d @ f)
    if depth <= 0:
        raise ValueError(f"the point {tuple(xyz)} is behind the camera")
    focal = 0.5 / np.tan(np.radians(r.fovy) / 2)  # in image heights
    return 0.5 + focal * float(d @ right) / depth, 0.5 - focal * float(d @ up) / depth


def build_scene_xml(rendering: Rendering | str | None = None) -> tuple[str, dict]:
    """(MJCF text, assets) of the mini-kitchen with every object, container and card, rendered as
    ``rendering`` says (``Rendering``; None: the default)."""
    r = get_rendering(rendering)
    # with shadows, the ceiling light carries more of the light (a headlight casts no visible shadow)
    shadowsize, headlight, light = (
        (1024, ("0.35 0.35 0.35", "0.25 0.25 0.25"), ("true", "0.75 0.75 0.75"))
        if r.shadows
        else (0, ("0.45 0.45 0.45", "0.5 0.5 0.5"), ("false", "0.5 0.5 0.5"))
    )
    assets = {f"card_{i}.png": card_texture(kind, word) for i, (kind, word) in enumerate(CARDS.values())}
    tex = "\n".join(
        f'    <texture name="tex_card{i}" type="2d" file="card_{i}.png"/>\n    <material name="mat_card{i}" texture="tex_card{i}"/>'
        for i in range(len(CARDS))
    )
    bodies = []
    for i, spec in enumerate(OBJECTS.values()):
        size = " ".join(f"{v}" for v in spec.size)
        e = " ".join(str(v) for v in spec.euler)
        p = " ".join(str(v) for v in parked_position(i))
        bodies.append(
            f'    <body name="obj:{spec.name}" pos="{p}">\n      <freejoint name="free:{spec.name}"/>\n'
            f'      <geom name="geom:{spec.name}" type="{spec.shape}" size="{size}" euler="{e}" rgba="{" ".join(map(str, spec.rgba))}" '
            f'mass="0.05" friction="1.2 0.02 0.005" condim="6" priority="1" solref="0.004 1" solimp="0.95 0.99 0.001"/>\n    </body>'
        )
    for i, spec in enumerate(CONTAINERS.values()):
        p = " ".join(str(v) for v in parked_position(10 + i))
        rim = ""
        if spec.preposition == "in":
            rim = f'\n      <geom name="rim:{spec.name}" type="cylinder" size="{spec.radius + 0.004} 0.012" pos="0 0 0.012" rgba="{" ".join(map(str, spec.rgba))}" contype="0" conaffinity="0"/>'
        bodies.append(
            f'    <body name="cont:{spec.name}" mocap="true" pos="{p}">\n'
            f'      <geom name="geom:{spec.name}" type="cylinder" size="{spec.radius} {spec.height / 2}" pos="0 0 {spec.height / 2}" rgba="{" ".join(map(str, spec.rgba))}"/>{rim}\n    </body>'
        )
    for i, name in enumerate(CARDS):
        p = " ".join(str(v) for v in parked_position(14 + i))
        bodies.append(
            f'    <body name="card:{name}" mocap="true" pos="{p}">\n'
            f'      <geom name="geom:card:{name}" type="box" size="{" ".join(map(str, CARD_HALF))}" pos="0 0 {CARD_HALF[2]}" material="mat_card{i}" contype="0" conaffinity="0"/>\n    </body>'
        )
    cx, cy = (COUNTER["x"][0] + COUNTER["x"][1]) / 2, (COUNTER["y"][0] + COUNTER["y"][1]) / 2
    hx, hy = (COUNTER["x"][1] - COUNTER["x"][0]) / 2, (COUNTER["y"][1] - COUNTER["y"][0]) / 2
    xml = f"""<mujoco model="mini_kitchen">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <quality shadowsize="{shadowsize}" offsamples="0"/>
    <global offwidth="512" offheight="512"/>
    <headlight ambient="{headlight[0]}" diffuse="{headlight[1]}"/>
  </visual>
  <asset>
    <texture name="tex_wood" type="2d" builtin="checker" rgb1="0.78 0.66 0.50" rgb2="0.74 0.62 0.46" width="64" height="64"/>
    <material name="mat_counter" texture="tex_wood" texrepeat="6 6"/>
{tex}
  </asset>
  <worldbody>
    <light pos="0.3 0 1.2" dir="0 0 -1" castshadow="{light[0]}" diffuse="{light[1]}"/>
    <geom name="floor" type="plane" size="5 5 0.1" pos="0 0 -0.6" rgba="0.3 0.3 0.3 1"/>
    <geom name="counter" type="box" size="{hx} {hy} 0.02" pos="{cx} {cy} -0.02" material="mat_counter"/>
    <geom name="wall" type="box" size="0.01 {hy} 0.25" pos="{WALL_X + 0.01} {cy} 0.25" rgba="0.86 0.88 0.90 1"/>
    <camera name="robot_right" pos="{" ".join(map(str, r.camera_pos))}" xyaxes="{_lookat_xyaxes(r.camera_pos, r.camera_target)}" fovy="{r.fovy:g}"/>
    <body name="hand" pos="0 0 0" gravcomp="1">
      <joint name="hand_x" type="slide" axis="1 0 0" damping="40"/>
      <joint name="hand_y" type="slide" axis="0 1 0" damping="40"/>
      <joint name="hand_z" type="slide" axis="0 0 1" damping="40"/>
      <geom name="palm" type="box" size="0.015 0.055 0.012" pos="0 0 0.066" rgba="0.2 0.2 0.22 1" mass="0.3"/>
      <geom name="wrist" type="cylinder" size="0.012 0.06" pos="0 0 0.14" rgba="0.25 0.25 0.28 1" contype="0" conaffinity="0" mass="0.01"/>
      <site name="grasp" pos="0 0 0.012" size="0.004" rgba="1 0 0 0"/>
      <body name="finger_left" pos="0 0 0" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}" damping="2" solreflimit="0.004 1"/>
        <geom name="finger_left" type="box" size="0.012 0.004 0.03" pos="0 0.004 0.03" rgba="0.15 0.15 0.15 1" friction="1.5 0.01 0.001" condim="4" mass="0.1" solref="0.004 1" solimp="0.95 0.99 0.001"/>
      </body>
      <body name="finger_right" pos="0 0 0" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN}" damping="2" solreflimit="0.004 1"/>
        <geom name="finger_right" type="box" size="0.012 0.004 0.03" pos="0 -0.004 0.03" rgba="0.15 0.15 0.15 1" friction="1.5 0.01 0.001" condim="4" mass="0.1" solref="0.004 1" solimp="0.95 0.99 0.001"/>
      </body>
    </body>
{chr(10).join(bodies)}
  </worldbody>
  <contact>
    <exclude body1="hand" body2="finger_left"/>
    <exclude body1="hand" body2="finger_right"/>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
  <actuator>
    <position name="act_x" joint="hand_x" kp="3000" kv="0" ctrlrange="-1 1" forcerange="-60 60"/>
    <position name="act_y" joint="hand_y" kp="3000" ctrlrange="-1 1" forcerange="-60 60"/>
    <position name="act_z" joint="hand_z" kp="3000" ctrlrange="-1 1" forcerange="-60 60"/>
    <position name="act_finger_left" joint="finger_left" kp="200" ctrlrange="0 {FINGER_OPEN}" forcerange="-3 3"/>
    <position name="act_finger_right" joint="finger_right" kp="200" ctrlrange="0 {FINGER_OPEN}" forcerange="-3 3"/>
  </actuator>
</mujoco>
"""
    return xml, assets
