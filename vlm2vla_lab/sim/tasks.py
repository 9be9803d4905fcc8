"""The paper's five evaluation tasks (Sec. 4.2, App. C.1), their rubrics, and the training tasks.

A task samples a layout and an instruction per trial, lists the expert's plan (pick / place / lift
primitives), and scores an ``Episode`` with App. C.1's partial credit, separately for planning
policies (whose plan text is part of the score) and non-planning ones.

Our reading of App. C.1 where it is terse: partial-credit levels are milestones in order, and an
episode earns the highest level k whose milestones 1..k all hold (so a multi-step task is credited
for the steps it completed in sequence). The plan check of a planning policy uses App. C.3's
keyword/synonym rules.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from ..core.errors import UnknownName
from .scene import CARD_HALF, CARDS, CONTAINERS, HOME, OBJECTS

#: App. C.3: keywords and their synonyms for task-decomposition scoring (case-insensitive).
SYNONYMS = {
    "eggplant": ("eggplant", "purple", "aubergine"),
    "carrot": ("carrot", "orange", "gajar"),
    "pan": ("pan",),
    "fish": ("fish",),
}

#: App. C.1: the multilingual instructions for 'pick up the carrot'.
MULTILINGUAL_INSTRUCTIONS = {"es": "recoger la zanahoria", "zh": "拿起胡萝卜", "hi": "गाजर उठाओ"}


def mentions(text: str | None, keyword: str) -> bool:
    """True when ``text`` contains ``keyword`` or one of its App. C.3 synonyms (whole words, any case)."""
    if not text:
        return False
    words = SYNONYMS.get(keyword, (keyword,))
    return any(re.search(rf"\b{re.escape(w)}\b", text, re.I) for w in words)


@dataclass
class Episode:
    """What a rubric needs from one rollout (the environment fills it in as it runs).

    Attributes:
        contacted: objects a finger touched at any time.
        lifted: objects that were held at least ``LIFT_HEIGHT`` above their resting height.
        placed_in: object -> container it rests in at the end of the episode.
        approached: objects the gripper moved at least 5 cm closer to since the last release (or the start).
        target: the object the instruction refers to when it varies per trial (item_above_picture).
    """

    task: str
    instruction: str
    contacted: set = field(default_factory=set)
    lifted: set = field(default_factory=set)
    placed_in: dict = field(default_factory=dict)
    approached: set = field(default_factory=set)
    target: str | None = None
    steps: int = 0
    seed: int | None = None


LIFT_HEIGHT = 0.04  # metres above the resting height that count as 'lifted'
APPROACH_DISTANCE = 0.05  # metres closer that count as 'moved toward'


@dataclass(frozen=True)
class Layout:
    """Where things are at the start of a trial: name -> (x, y) in metres, base frame."""

    objects: dict
    containers: dict = field(default_factory=dict)
    cards: dict = field(default_factory=dict)
    ee_start: tuple = HOME
    colours: dict = field(
        default_factory=dict
    )  # object -> colour name (scene.OBJECT_COLOURS); default colour if absent


@dataclass(frozen=True)
class Trial:
    """One sampled trial: its layout, instruction, the expert's plan and the target object."""

    layout: Layout
    instruction: str
    plan: tuple  # e.g. (('pick', 'carrot'), ('place', 'carrot', 'yellow plate'))
    target: str | None = None
    variant: str = ""


def _jitter(rng, scale=0.008):
    return rng.uniform(-scale, scale, 2)


class Task:
    """Base class. Subclasses set ``name``, ``max_steps`` and implement ``sample`` and ``score``."""

    name = "task"
    max_steps = 80
    in_distribution = True

    def sample(self, rng: np.random.Generator, trial: int = 0) -> Trial:
        raise NotImplementedError

    def score(self, episode: Episode, plan_text: str | None = None) -> float:
        """Partial credit in [0, 1]; ``plan_text`` given means a planning policy is scored."""
        raise NotImplementedError

    def success(self, episode: Episode) -> bool:
        """Full task success."""
        return self.score(episode) == 1.0

    def __repr__(self):
        return f"<Task {self.name}>"


def _milestones(levels) -> float:
    """Credit of ordered milestones: the largest k with levels[0..k-1] all true, over len(levels)."""
    k = 0
    for ok in levels:
        if not ok:
            break
        k += 1
    return k / len(levels)


def _carrot_positions(rng, variant):
    """App. C.1: (i) directly below the gripper, (ii) directly in front, (iii) in front and to a side."""
    x0, y0 = HOME[0], HOME[1]
    if variant == "below":
        xy = np.array([x0, y0])
    elif variant == "front":
        xy = np.array([x0 + 0.14, y0])
    else:
        side = 1 if variant == "front_left" else -1
        xy = np.array([x0 + 0.14, y0 + side * 0.12])
    return xy + _jitter(rng)


class PickUpCarrot(Task):
    name = "pick_up_carrot"
    max_steps = 50
    variants = ("below", "front", "front_left", "front_right")
    instruction = "pick up the carrot"

    def sample(self, rng, trial=0):
        variant = self.variants[trial % len(self.variants)]
        xy = _carrot_positions(rng, variant)
        return Trial(Layout({"carrot": tuple(xy)}), self.instruction, (("pick", "carrot"),), "carrot", variant)

    def score(self, episode, plan_text=None):
        # App. C.1: 1 of 2 for contact with the carrot, 2 of 2 for lifting it.
        if "carrot" in episode.lifted:
            return 1.0
        return 0.5 if "carrot" in episode.contacted else 0.0


class CarrotOnPlate(Task):
    name = "carrot_on_plate"
    max_steps = 90
    variants = ("front", "front_left", "front_right")

    def sample(self, rng, trial=0):
        variant = self.variants[trial % len(self.variants)]
        xy = _carrot_positions(rng, variant)
        side = (
            -1.0
            if variant == "front_left"
            else (1.0 if variant == "front_right" else (1.0 if rng.random() < 0.5 else -1.0))
        )
        plate = np.array([HOME[0] + 0.06, side * 0.17]) + _jitter(rng)
        return Trial(
            Layout({"carrot": tuple(xy)}, {"yellow plate": tuple(plate)}),
            "put the carrot on the yellow plate",
            (("pick", "carrot"), ("place", "carrot", "yellow plate")),
            "carrot",
            variant,
        )

    def score(self, episode, plan_text=None):
        # App. C.1: 1 of 2 for contact with the carrot, 2 of 2 for releasing it on the plate.
        if episode.placed_in.get("carrot") == "yellow plate":
            return 1.0
        return 0.5 if "carrot" in episode.contacted else 0.0


class EggplantInPanThenFish(Task):
    name = "eggplant_in_pan_then_fish"
    max_steps = 150
    in_distribution = False  # borderline: each part is in distribution, the combination is not

    def sample(self, rng, trial=0):
        # App. C.1: the eggplant is to the right of the fish, which is in front of and to the right of
        # the robot's start; all starting positions are invariant across trials.
        layout = Layout({"fish": (0.40, -0.07), "eggplant": (0.40, -0.19)}, {"pan": (0.36, 0.15)})
        plan = (("pick", "eggplant"), ("place", "eggplant", "pan"), ("pick", "fish"))
        return Trial(layout, "put the eggplant in the pan, then lift the fish", plan, "fish")

    def plan_ok(self, plan_text):
        # App. C.1/C.3: the plan must name the eggplant, the pan and the fish.
        return all(mentions(plan_text, k) for k in ("eggplant", "pan", "fish"))

    def score(self, episode, plan_text=None):
        egg_in_pan = episode.placed_in.get("eggplant") == "pan"
        if plan_text is None:  # non-planning: contact eggplant, in pan, toward fish, contact fish, lift fish
            levels = [
                "eggplant" in episode.contacted,
                egg_in_pan,
                "fish" in episode.approached or "fish" in episode.contacted,
                "fish" in episode.contacted,
                "fish" in episode.lifted,
            ]
        else:  # planning: correct primitives in the plan, then contact eggplant, in pan, contact fish, lift fish
            levels = [
                self.plan_ok(plan_text),
                "eggplant" in episode.contacted,
                egg_in_pan,
                "fish" in episode.contacted,
                "fish" in episode.lifted,
            ]
        return _milestones(levels)

    def success(self, episode):
        return episode.placed_in.get("eggplant") == "pan" and "fish" in episode.lifted


class PickUpCarrotMultilingual(PickUpCarrot):
    name = "pick_up_carrot_multilingual"
    in_distribution = False
    languages = tuple(MULTILINGUAL_INSTRUCTIONS)

    def sample(self, rng, trial=0):
        # language cycles fastest, then the carrot's position; banana and eggplant are distractors
        lang = self.languages[trial % 3]
        variant = self.variants[(trial // 3) % len(self.variants)]
        xy = _carrot_positions(rng, variant)
        spots = [np.array([HOME[0] + 0.12, 0.17]), np.array([HOME[0] + 0.12, -0.17]), np.array([HOME[0] + 0.26, 0.0])]
        spots = [s for s in spots if np.linalg.norm(s - xy) > 0.09]
        order = rng.permutation(len(spots))
        objs = {
            "carrot": tuple(xy),
            "banana": tuple(spots[order[0]] + _jitter(rng)),
            "eggplant": tuple(spots[order[1]] + _jitter(rng)),
        }
        return Trial(
            Layout(objs), MULTILINGUAL_INSTRUCTIONS[lang], (("pick", "carrot"),), "carrot", f"{lang}/{variant}"
        )

    def score(self, episode, plan_text=None):
        if "carrot" in episode.lifted:
            return 1.0
        touched = "carrot" in episode.contacted
        if plan_text is not None:  # App. C.1: the plan must name the carrot *and* the robot touch it
            touched = touched and mentions(plan_text, "carrot")
        return 0.5 if touched else 0.0


class ItemAbovePicture(Task):
    name = "item_above_picture"
    max_steps = 50
    in_distribution = False
    picture = "Ash Ketchum"
    distractor_picture = "NASA"

    def sample(self, rng, trial=0):
        # App. C.1: the picture is left or right of the robot's start; the item a few cm 'above' it
        # (beyond it, +x, which is up in the robot camera's image); another card and object opposite.
        side = 1.0 if trial % 2 == 0 else -1.0
        target, other = ("carrot", "eggplant") if (trial // 2) % 2 == 0 else ("eggplant", "carrot")
        card = np.array([0.33, side * 0.14]) + _jitter(rng, 0.005)
        dcard = np.array([0.33, -side * 0.14]) + _jitter(rng, 0.005)
        above = np.array([0.09, 0.0])
        objs = {target: tuple(card + above), other: tuple(dcard + above)}
        cards = {self.picture: tuple(card), self.distractor_picture: tuple(dcard)}
        return Trial(
            Layout(objs, cards=cards),
            f"pick up the item above {self.picture}",
            (("pick", target),),
            target,
            f"{'left' if side > 0 else 'right'}/{target}",
        )

    def score(self, episode, plan_text=None):
        target = episode.target
        if target in episode.lifted:
            return 1.0
        touched = target in episode.contacted
        if plan_text is not None:  # App. C.1: the plan must name the correct item *and* the robot touch it
            touched = touched and mentions(plan_text, target)
        return 0.5 if touched else 0.0


#: Where the robot data places things (metres, base frame): the counter in front of the robot, wide
#: enough that every App. C.1 layout of the evaluation tasks lies inside it (their objects at x 0.24 to
#: 0.52, |y| <= 0.20; containers at x 0.30 to 0.37, |y| <= 0.18; cards at x 0.33, |y| <= 0.15).
TRAINING_REGION = dict(x=(0.21, 0.55), y=(-0.23, 0.23))
#: Smallest centre distances between things in a training layout (metres).
MIN_GAP = dict(object=0.085, container=0.025, card=0.06)  # container: beyond its radius


def _sample_free(rng, ok, region=TRAINING_REGION, tries: int = 200):
    """A uniformly drawn (x, y) in ``region`` that ``ok(xy)`` accepts (None after ``tries``)."""
    for _ in range(tries):
        xy = np.array([rng.uniform(*region["x"]), rng.uniform(*region["y"])])
        if ok(xy):
            return xy
    return None


class TrainingTask(Task):
    """The robot-data family: 'pick up the X' and 'put the X on/in the Y', English only.

    Each trial draws the object, for place tasks the container, 0 to ``max_distractors`` other
    objects and up to two picture cards (each with ``card_probability``; never named), every one at
    a position drawn uniformly over ``TRAINING_REGION`` (rejection sampling keeps ``MIN_GAP``
    between them). The layouts are continuous, as Bridge V2 covers its kitchens: every position
    of the evaluation tasks' App. C.1 layouts is one the robot data can hold; what makes those
    tasks out of distribution is their language or the knowledge they need, never where things are.
    """

    name = "training"
    max_steps = 120

    def __init__(self, place_probability: float = 0.6, card_probability: float = 0.3, max_distractors: int = 3):
        self.place_probability = place_probability
        self.card_probability = card_probability
        self.max_distractors = max_distractors

    def sample(self, rng, trial=0):
        names = sorted(OBJECTS)
        obj = names[rng.integers(len(names))]
        place = rng.random() < self.place_probability
        objects, containers, cards = {}, {}, {}

        def clear(xy, gap_obj=MIN_GAP["object"]):
            return all(np.hypot(*(xy - np.array(p))) >= gap_obj for p in objects.values()) and all(
                np.hypot(*(xy - np.array(c))) >= CONTAINERS[n].radius + MIN_GAP["container"]
                for n, c in containers.items()
            )

        plan = [("pick", obj)]
        if place:
            cont = sorted(CONTAINERS)[rng.integers(len(CONTAINERS))]
            containers[cont] = tuple(_sample_free(rng, lambda xy: True, dict(x=(0.24, 0.50), y=TRAINING_REGION["y"])))
            plan.append(("place", obj, cont))
            instruction = f"put the {obj} {CONTAINERS[cont].preposition} the {cont}"
        else:
            instruction = f"pick up the {obj}"
        objects[obj] = tuple(_sample_free(rng, clear))
        others = [n for n in names if n != obj]
        for n in rng.permutation(others)[: rng.integers(0, self.max_distractors + 1)]:
            xy = _sample_free(rng, clear)
            if xy is not None:
                objects[str(n)] = tuple(xy)
        for card in rng.permutation(sorted(CARDS))[:2]:
            if rng.random() < self.card_probability:
                xy = _sample_free(
                    rng,
                    lambda xy: (
                        all(np.hypot(*(xy - np.array(c))) >= 2 * CARD_HALF[0] + 0.01 for c in cards.values())
                        and all(np.hypot(*(xy - np.array(p))) >= MIN_GAP["card"] for p in objects.values())
                        and all(
                            np.hypot(*(xy - np.array(c))) >= CONTAINERS[n].radius + CARD_HALF[0]
                            for n, c in containers.items()
                        )
                    ),
                )
                if xy is not None:
                    cards[str(card)] = tuple(xy)
        return Trial(Layout(objects, containers, cards), instruction, tuple(plan), obj, "place" if place else "pick")

    def score(self, episode, plan_text=None):
        obj = episode.target
        want = named_container(episode.instruction)
        if want is not None:
            if episode.placed_in.get(obj) == want:
                return 1.0
        elif obj in episode.lifted:
            return 1.0
        return 0.5 if obj in episode.contacted else 0.0


def named_container(instruction: str) -> str | None:
    """The container a training instruction ends with ('put the X on the yellow plate'), if any."""
    return next((c for c in CONTAINERS if instruction.endswith(f" the {c}")), None)


TASKS = {
    t.name: t
    for t in (PickUpCarrot(), CarrotOnPlate(), EggplantInPanThenFish(), PickUpCarrotMultilingual(), ItemAbovePicture())
}

#: Fig. 6's split: the in-distribution tasks (the eggplant task among them: each of its parts is in
#: distribution, the combination is not, so its ``in_distribution`` is False), and the two that test transfer.
ID_TASKS = ("pick_up_carrot", "carrot_on_plate", "eggplant_in_pan_then_fish")
OOD_TASKS = ("pick_up_carrot_multilingual", "item_above_picture")
"""The paper's five evaluation tasks, by name (Sec. 4.2)."""


def get_task(task) -> Task:
    """A ``Task`` from a task object or name ('training' for the robot-data family)."""
    if isinstance(task, Task):
        return task
    if task == "training":
        return TrainingTask()
    if task not in TASKS:
        raise UnknownName(f"unknown task {task!r}; known tasks: {', '.join(sorted(TASKS))}, training")
    return TASKS[task]
