"""The mini-kitchen as a ``gymnasium.Env`` (App. C.1-C.2).

Actions are deltas ``[dx, dy, dz, gripper]`` of the grasp point in metres (base frame: +x forward,
+y left, +z up) and the gripper command (1 open, 0 closed). Rules, in order:

1. a non-finite action, or one not of shape (4,), raises ``ValueError``;
2. dx, dy, dz are clipped to +-``max_delta`` (3 cm) and the gripper to [0, 1] (>= 0.5 means open);
3. the safety filter (App. C.2, on by default) zeroes the downward component while a finger
   touches the counter and the forward component while the hand touches the wall (and pulls the
   position target back to where the hand is, so it stops pressing);
4. the target position is clipped to the workspace; position actuators track it for one control
   period (0.05 s, 25 physics steps).

Grasping is *contact-gated*: while the gripper is commanded closed and both fingers touch the same
object, which holds them apart (it is between the fingers, not under them), that object is attached to the hand (it follows the grasp point rigidly) until the gripper
opens, when it drops under physics. Fingers really close on the object and an object that is not
between both fingers is not picked up, so a bad approach fails; friction alone was not relied on
because a 4-DoF floating hand on position actuators makes friction grasps jittery and seed-sensitive.
"""

from __future__ import annotations

import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
except ImportError as exc:  # pragma: no cover
    raise ImportError("the simulator needs gymnasium and mujoco: pip install 'vlm2vla-lab[sim]'") from exc

from ..core.errors import UserInputError
from .scene import (
    CARDS,
    COLOUR_RGBA,
    CONTAINERS,
    FINGER_OPEN,
    IMAGE_SIZE,
    OBJECT_COLOURS,
    OBJECTS,
    WORKSPACE,
    Rendering,
    build_scene_xml,
    get_rendering,
    parked_position,
)
from .tasks import APPROACH_DISTANCE, LIFT_HEIGHT, Episode, Trial, get_task

#: Classes of ``KitchenEnv.render_labels``: background (counter, wall, floor), the hand, then every object, card and container.
SEGMENT_CLASSES = ("background", "gripper", *OBJECTS, *CARDS, *CONTAINERS)

MAX_DELTA = 0.03  # metres per step and axis
MIN_GRASP_GAP = 0.004  # finger half-opening (metres) below which closed fingers hold nothing
CONTROL_SUBSTEPS = 25  # physics steps per env step (0.002 s each)

_MODEL_CACHE = {}


def _model(rendering: Rendering):
    import mujoco

    if rendering not in _MODEL_CACHE:
        xml, assets = build_scene_xml(rendering)
        _MODEL_CACHE[rendering] = mujoco.MjModel.from_xml_string(xml, assets)
    return _MODEL_CACHE[rendering]


class KitchenEnv(gym.Env):
    """One task of the mini-kitchen. Build with ``make_env``.

    Observation: dict ``image`` (H, W, 3) uint8 from the robot-right camera, ``ee_pos`` (3,) metres,
    ``gripper`` (1,) finger opening in [0, 1] (1 open). The reward of a step is the change of the
    task's (non-planning) partial-credit rubric score (App. C.1) that the step made, so the rewards of
    an episode sum to its final score; ``info['score']`` is the score so far and ``terminated`` is
    full success. ``render_mode`` is ``'rgb_array'`` (``render()`` returns the camera image) or None;
    ``rendering`` (a ``scene.Rendering`` or a name in ``scene.RENDERINGS``) sets the lighting and the
    camera's framing (the physics is the same under every rendering). ``info``: ``instruction``,
    ``objects`` (name -> position), ``object_poses`` (name -> [x, y, z, qw, qx, qy, qz]),
    ``containers``, ``cards``, ``contacts`` (objects a finger touches now),
    ``grasped`` (name or None), ``touching_counter``, ``touching_wall``, ``episode`` (the
    ``Episode`` record so far), ``trial`` (layout and plan), ``score`` and ``success`` (full task
    success so far, what ``terminated`` reports).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task="pick_up_carrot",
        image_size: int = IMAGE_SIZE,
        safety_filter: bool = True,
        max_steps: int | None = None,
        render: bool = True,
        render_mode: str | None = "rgb_array",
        rendering: Rendering | str | None = None,
    ):
        import mujoco

        if render_mode not in (None, *self.metadata["render_modes"]):
            raise UserInputError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        self.render_mode = render_mode

        self.mj = mujoco
        self.task = get_task(task)
        if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)) or not 8 <= image_size <= 512:
            raise UserInputError(
                f"image_size must be an integer in [8, 512] pixels (the offscreen buffer is 512 x 512), got {image_size!r}"
            )
        self.image_size = int(image_size)
        self.safety_filter = safety_filter
        self.max_steps = max_steps or self.task.max_steps
        self.render_images = render
        try:
            self.rendering = get_rendering(rendering)
        except (TypeError, ValueError) as exc:
            raise UserInputError(str(exc)) from exc
        self.model = _model(self.rendering)
        self.data = mujoco.MjData(self.model)
        self._renderer = None
        m = self.model
        self._ids = {
            "grasp": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "grasp"),
            "counter": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "counter"),
            "wall": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "wall"),
            "finger_left": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "finger_left"),
            "finger_right": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "finger_right"),
            "palm": mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "palm"),
        }
        self._obj_geom = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"geom:{n}"): n for n in OBJECTS}
        self._geom_class = np.zeros(m.ngeom, np.int64)  # geom id -> index into SEGMENT_CLASSES
        for g in range(m.ngeom):
            gname = m.geom(g).name
            if gname in ("palm", "wrist", "finger_left", "finger_right"):
                self._geom_class[g] = SEGMENT_CLASSES.index("gripper")
            elif gname.startswith(("geom:", "rim:")):
                self._geom_class[g] = SEGMENT_CLASSES.index(gname.split(":", 1)[1].removeprefix("card:"))
        self._obj_qadr = {
            n: m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"free:{n}")] for n in OBJECTS
        }
        self._obj_vadr = {
            n: m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"free:{n}")] for n in OBJECTS
        }
        self._mocap = {}
        for n in CONTAINERS:
            self._mocap[n] = m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"cont:{n}")]
        for n in CARDS:
            self._mocap[n] = m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"card:{n}")]
        self._hand_q = [
            m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in ("hand_x", "hand_y", "hand_z")
        ]
        self._finger_q = [
            m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in ("finger_left", "finger_right")
        ]
        self._grasp_offset_z = float(m.site_pos[self._ids["grasp"]][2])
        self.action_space = spaces.Box(
            np.array([-MAX_DELTA] * 3 + [0.0], np.float32), np.array([MAX_DELTA] * 3 + [1.0], np.float32)
        )
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8),
                # the grasp point tracks a target clipped to the workspace; 10 cm of slack for tracking
                "ee_pos": spaces.Box(
                    np.array([WORKSPACE[k][0] - 0.1 for k in "xyz"]),
                    np.array([WORKSPACE[k][1] + 0.1 for k in "xyz"]),
                    (3,),
                    np.float64,
                ),
                "gripper": spaces.Box(0.0, 1.0, (1,), np.float64),
            }
        )
        self.trial: Trial | None = None
        self.trial_index: int | None = None

    # --- state ----------------------------------------------------------------------------
    def _ee(self) -> np.ndarray:
        return self.data.site_xpos[self._ids["grasp"]].copy()

    def _obj_pos(self, name) -> np.ndarray:
        a = self._obj_qadr[name]
        return self.data.qpos[a : a + 3].copy()

    def _contacts(self):
        """(objects touching the left finger, the right finger, any hand geom); counter/wall flags."""
        left, right, hand = set(), set(), set()
        counter = wall = False
        fl, fr, palm = self._ids["finger_left"], self._ids["finger_right"], self._ids["palm"]
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            for g, other in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if g in (fl, fr, palm):
                    if other == self._ids["counter"]:
                        counter = True
                    elif other == self._ids["wall"]:
                        wall = True
                    elif other in self._obj_geom:
                        name = self._obj_geom[other]
                        hand.add(name)
                        if g == fl:
                            left.add(name)
                        elif g == fr:
                            right.add(name)
        return left, right, hand, counter, wall

    # --- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Sample a trial (layout and instruction) and place everything. ``options['trial']`` picks
        the variant index (App. C.1's initial conditions cycle with it); by default it is the seed."""
        check_seed(seed)
        super().reset(seed=seed)
        mj, m, d = self.mj, self.model, self.data
        trial_index = (options or {}).get("trial", seed if seed is not None else 0)
        self.trial_index = int(trial_index)
        self.trial = self.task.sample(self.np_random, self.trial_index)
        lay = self.trial.layout
        mj.mj_resetData(m, d)
        for g, name in self._obj_geom.items():
            m.geom_rgba[g] = COLOUR_RGBA[lay.colours.get(name, OBJECT_COLOURS[name][0])]
        for i, name in enumerate(OBJECTS):
            a = self._obj_qadr[name]
            if name in lay.objects:
                x, y = lay.objects[name]
                d.qpos[a : a + 3] = (x, y, OBJECTS[name].rest_z + 0.001)
            else:
                d.qpos[a : a + 3] = parked_position(i)
            d.qpos[a + 3 : a + 7] = (1, 0, 0, 0)
        for i, name in enumerate(CONTAINERS):
            d.mocap_pos[self._mocap[name]] = (
                (*lay.containers[name], 0.0) if name in lay.containers else parked_position(10 + i)
            )
        for i, name in enumerate(CARDS):
            d.mocap_pos[self._mocap[name]] = (*lay.cards[name], 0.0) if name in lay.cards else parked_position(14 + i)
        start = np.asarray(lay.ee_start, float)
        for k in range(3):
            d.qpos[self._hand_q[k]] = start[k] - (self._grasp_offset_z if k == 2 else 0.0)
        for q in self._finger_q:
            d.qpos[q] = FINGER_OPEN
        self._target = start.copy()
        self._grip_cmd = 1.0
        self._grasped = None
        self._apply_ctrl()
        mj.mj_forward(m, d)
        for _ in range(50):  # let objects settle on the counter
            mj.mj_step(m, d)
        self._grasp_offset = None
        self._t = 0
        self.episode = Episode(self.task.name, self.trial.instruction, target=self.trial.target, seed=seed)
        self._rest_z = {n: self._obj_pos(n)[2] for n in lay.objects}
        self._approach_ref = {n: np.linalg.norm(self._ee() - self._obj_pos(n)) for n in lay.objects}
        self._score = float(self.task.score(self.episode))
        obs, info = self._observe()
        return obs, info

    def _apply_ctrl(self):
        d = self.data
        d.ctrl[0:3] = self._target - np.array([0.0, 0.0, self._grasp_offset_z])
        width = FINGER_OPEN if self._grip_cmd >= 0.5 else 0.0
        if self._grasped is not None and self._grip_cmd < 0.5:
            width = self._hold_width  # hold, don't squeeze: the carried object is placed kinematically
        d.ctrl[3] = d.ctrl[4] = width

    def step(self, action):
        if self.trial is None:
            raise RuntimeError("call reset() before step() (make_env() returns an env that is already reset)")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (4,):
            raise ValueError(f"an action is [dx, dy, dz, gripper] of shape (4,), got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action {a.tolist()} is not finite")
        delta = np.clip(a[:3], -MAX_DELTA, MAX_DELTA)
        grip = float(np.clip(a[3], 0.0, 1.0))
        _, _, _, counter, wall = self._contacts()
        if self.safety_filter:  # App. C.2: never drive further into the counter or the wall
            ee = self._ee()
            if counter and delta[2] < 0:
                delta[2] = 0.0
                self._target[2] = max(self._target[2], ee[2])  # and stop pressing where it touched
            if wall and delta[0] > 0:
                delta[0] = 0.0
                self._target[0] = min(self._target[0], ee[0])
        lo = np.array([WORKSPACE[k][0] for k in "xyz"])
        hi = np.array([WORKSPACE[k][1] for k in "xyz"])
        self._target = np.clip(self._target + delta, lo, hi)
        self._grip_cmd = grip
        releasing = grip >= 0.5 and self._grasped is not None
        self._apply_ctrl()
        for k in range(CONTROL_SUBSTEPS):
            self.mj.mj_step(self.model, self.data)
            if releasing and k == CONTROL_SUBSTEPS // 2:
                # the fingers open while the object is still held, then it is let go: releasing a
                # squeezed object at once would fling it out of the fingers
                self._release()
                releasing = False
            if self._grasped is not None:
                self._carry()
        left, right, hand, _, _ = self._contacts()
        if self._grasped is None and grip < 0.5:
            gap = float(np.mean([self.data.qpos[q] for q in self._finger_q]))
            for name in sorted(left & right):
                # both fingers touch it *and* it keeps them apart: the object is between the fingers,
                # not under fingers that closed on air
                if gap >= MIN_GRASP_GAP and abs(self._obj_pos(name)[1] - self._ee()[1]) < gap + 0.004:
                    self._attach(name)
                    break
        self._t += 1
        self._update_episode(hand)
        obs, info = self._observe()
        terminated = bool(self.task.success(self.episode))
        truncated = self._t >= self.max_steps
        score = float(self.task.score(self.episode))
        reward, self._score = score - self._score, score
        info["score"] = score
        return obs, reward, terminated, truncated, info

    # --- grasping -------------------------------------------------------------------------
    def _attach(self, name):
        self._grasped = name
        self._grasp_offset = self._obj_pos(name) - self._ee()
        self._hold_width = max(0.0, float(np.mean([self.data.qpos[q] for q in self._finger_q])))
        self._apply_ctrl()

    def _carry(self):
        a, v = self._obj_qadr[self._grasped], self._obj_vadr[self._grasped]
        self.data.qpos[a : a + 3] = self._ee() + self._grasp_offset
        self.data.qvel[v : v + 6] = 0.0

    def _release(self):
        name = self._grasped
        self._grasped = None
        self._grasp_offset = None
        for n in self._approach_ref:  # 'moved toward X' is measured from the last release
            self._approach_ref[n] = np.linalg.norm(self._ee() - self._obj_pos(n))
        self.episode.approached.clear()
        self.episode.placed_in.pop(name, None)

    def _update_episode(self, hand_contacts):
        ep = self.episode
        ep.steps = self._t
        ep.contacted |= hand_contacts
        ee = self._ee()
        for n in self._rest_z:
            p = self._obj_pos(n)
            if self._grasped == n and p[2] - self._rest_z[n] >= LIFT_HEIGHT:
                ep.lifted.add(n)
            if self._approach_ref[n] - np.linalg.norm(ee - p) >= APPROACH_DISTANCE:
                ep.approached.add(n)
            if self._grasped != n:
                inside = None
                for c, (cx, cy) in self.trial.layout.containers.items():
                    spec = CONTAINERS[c]
                    if np.hypot(p[0] - cx, p[1] - cy) <= spec.radius and p[2] <= spec.height + OBJECTS[n].rest_z + 0.02:
                        inside = c
                if inside:
                    ep.placed_in[n] = inside
                else:
                    ep.placed_in.pop(n, None)

    # --- observation --------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """The robot-right camera image, (image_size, image_size, 3) uint8 (None when ``render_mode`` is None)."""
        if self.render_mode is None:
            return None
        return self._camera()

    def _camera(self) -> np.ndarray:
        if self._renderer is None:
            self._renderer = self.mj.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(self.data, camera="robot_right")
        return self._renderer.render().copy()

    def render_labels(self) -> np.ndarray:
        """What each pixel of the camera image shows: (image_size, image_size) indices into
        ``SEGMENT_CLASSES`` (MuJoCo's segmentation rendering; 0 is the background)."""
        if self._renderer is None:
            self._renderer = self.mj.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.enable_segmentation_rendering()
        try:
            self._renderer.update_scene(self.data, camera="robot_right")
            seg = self._renderer.render()[..., 0].copy()
        finally:
            self._renderer.disable_segmentation_rendering()
        return np.where(seg >= 0, self._geom_class[np.clip(seg, 0, None)], 0)

    def _observe(self):
        left, right, hand, counter, wall = self._contacts()
        fingers = np.mean([self.data.qpos[q] for q in self._finger_q]) / FINGER_OPEN
        obs = {
            "image": self._camera()
            if self.render_images
            else np.zeros((self.image_size, self.image_size, 3), np.uint8),
            "ee_pos": self._ee(),
            "gripper": np.array([float(np.clip(fingers, 0, 1))]),
        }
        info = {
            "instruction": self.trial.instruction,
            "objects": {n: self._obj_pos(n) for n in self.trial.layout.objects},
            "object_poses": {
                n: self.data.qpos[self._obj_qadr[n] : self._obj_qadr[n] + 7].copy() for n in self.trial.layout.objects
            },
            "containers": dict(self.trial.layout.containers),
            "cards": dict(self.trial.layout.cards),
            "contacts": sorted(hand),
            "grasped": self._grasped,
            "touching_counter": counter,
            "touching_wall": wall,
            "episode": self.episode,
            "trial": self.trial,
            "target_pos": self._target.copy(),
            "score": self._score,
            "success": bool(self.task.success(self.episode)),
        }
        return obs, info

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def check_seed(seed) -> None:
    """A reset seed must be None or a non-negative integer (what numpy's generators take)."""
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise UserInputError(f"seed must be a non-negative integer (or None), got {seed!r}")


def make_env(
    task="pick_up_carrot", seed: int = 0, image_size: int = IMAGE_SIZE, safety_filter: bool = True, **kwargs
) -> KitchenEnv:
    """A mini-kitchen env for one of ``TASKS`` (or 'training'), reset with ``seed``.

    Raises ``KeyError`` listing the known tasks for an unknown name.
    """
    env = KitchenEnv(task, image_size=image_size, safety_filter=safety_filter, **kwargs)
    env.reset(seed=seed)
    return env
