"""The mini-internet: the base VLM's 'internet-scale' pretraining world, and MiniBench.

Scenes are random layouts of the mini-kitchen (objects, picture cards, a container, the gripper
somewhere above the counter) rendered by the simulator; each scene yields questions in families
that mirror what the paper's VQA suite probes, in miniature:

==============  ==========================================================================
perception      which object / what colour / is there an X
counting        how many objects / how many picture cards
spatial         left or right of (robot frame: +y is left), farthest forward, nearest the gripper
pictures        which picture is on the counter; which object is above (beyond, +x) a named card
reading         the word printed on a card
multilingual    the same about objects in Spanish, Mandarin and Hindi; instruction translation
text            numbers and directions in text ('which is larger, 0.045 or 0.023?', '+dy is left')
pointing        where things are in the image ('Point to the carrot.' -> '(0.41, 0.62)', image
                coordinates in [0, 1] from the top left), which of two is closer to the gripper
==============  ==========================================================================

Pointing answers are scored by distance (``POINT_TOLERANCE`` of the image's side), every other answer by
exact match (``answer_correct``); pointing is the grounding data real VLMs are pretrained on
(PaliGemma's location tokens, Molmo's PixMo-Points, Qwen2.5-VL's coordinates).

Robot actions, subtask lists and motion plans are never in this corpus. MiniBench is a held-out
split: its scene seeds come from a range the training corpus never uses.
"""

from __future__ import annotations

import re
import unicodedata
from dataclasses import dataclass, replace

import numpy as np

from ..sim.scene import CARDS, CONTAINERS, OBJECT_COLOURS, OBJECTS
from ..sim.tasks import Layout, Task, Trial

CATEGORIES = ("perception", "counting", "spatial", "pictures", "reading", "multilingual", "text", "pointing")
#: A pointing answer is right when it lies this close to the true point (image coordinates, [0, 1]).
POINT_TOLERANCE = 0.05
#: Pointing questions of a scene draw from their own stream, seeded from the scene's seed and this, so
#: that adding them leaves every other question of a corpus or of MiniBench as it was.
POINTING_STREAM = 7
#: Each object's default colour (the robot tasks use it); mini-internet scenes paint each instance
#: with one of ``OBJECT_COLOURS[name]`` at random, so that a colour question needs the image.
COLOURS = {name: colours[0] for name, colours in OBJECT_COLOURS.items()}
NAMES = {  # object -> (Spanish, Mandarin, Hindi)
    "carrot": ("zanahoria", "胡萝卜", "गाजर"),
    "eggplant": ("berenjena", "茄子", "बैंगन"),
    "banana": ("plátano", "香蕉", "केला"),
    "fish": ("pez", "鱼", "मछली"),
    "corn": ("maíz", "玉米", "मक्का"),
    "tomato": ("tomate", "番茄", "टमाटर"),
    "spoon": ("cuchara", "勺子", "चम्मच"),
    "green pepper": ("pimiento verde", "青椒", "हरी मिर्च"),
}
COLOURS_ES = {
    "orange": "naranja",
    "purple": "morado",
    "yellow": "amarillo",
    "blue": "azul",
    "red": "rojo",
    "silver": "plateado",
    "green": "verde",
    "white": "blanco",
    "pink": "rosa",
    "black": "negro",
}
_MASCULINE_ES = {"banana", "fish", "corn", "tomato", "green pepper"}  # el plátano, el pez, ...
YES_NO = {"en": ("yes", "no"), "es": ("sí", "no"), "zh": ("有", "没有"), "hi": ("हाँ", "नहीं")}
CARD_WORDS = {name: word for name, (_, word) in CARDS.items()}
#: MiniBench scenes use seeds from here on; the pretraining corpus uses seeds below it.
BENCH_SEED_OFFSET = 1_000_000
#: First seed of vision pretraining's own scenes (``PretrainConfig.vision_scenes``): disjoint from the
#: question scenes (0, 1, ...) and MiniBench's.
VISION_SEED_OFFSET = 3_000_000

# --- scenes ----------------------------------------------------------------------------------


class RandomScene(Task):
    """A random layout for the mini-internet: 2-4 objects, each in one of its colours
    (``OBJECT_COLOURS``), 0-2 cards (an object may lie above one), sometimes a container, the
    gripper anywhere above the counter."""

    name = "world_scene"
    max_steps = 1

    #: where the gripper may start (m, per axis): above the middle of the counter, as in the question scenes
    EE_BOX = ((0.2, 0.45), (-0.2, 0.2), (0.08, 0.2))
    #: the whole reach of the robot's tasks, down to the counter (stage 1's position targets use it)
    WORKSPACE_BOX = ((0.14, 0.6), (-0.28, 0.28), (0.012, 0.25))
    #: where a scene drawn 'near an object' (``near``) puts the gripper: within this distance (m) of one
    #: of its objects across the counter, between these heights (m) above it: a hand about to take it
    NEAR_RADIUS = 0.08
    NEAR_HEIGHT = (0.012, 0.12)

    def __init__(self, jitter: float = 0.012, ee_box=EE_BOX, near: float = 0.0):
        #: how far (m) each object, card or container may lie from its cell's centre (the cells are
        #: 10 cm apart): 0.012 for the question scenes, 0.05 covers the counter continuously
        self.jitter = float(jitter)
        self.ee_box = tuple(tuple(map(float, b)) for b in ee_box)
        if not 0.0 <= float(near) <= 1.0:
            raise ValueError(f"near is a share of scenes in [0, 1], got {near!r}")
        #: the share of scenes whose gripper is placed near one of the objects (NEAR_RADIUS, NEAR_HEIGHT)
        #: instead of anywhere in ``ee_box``; 0 draws every scene exactly as before
        self.near = float(near)

    def sample(self, rng, trial=0):
        names = sorted(OBJECTS)
        k = int(rng.integers(2, 5))
        chosen = [names[i] for i in rng.permutation(len(names))[:k]]
        cells = [(x, y) for x in (0.27, 0.37, 0.47) for y in (-0.2, -0.1, 0.0, 0.1, 0.2)]
        free = [np.array(cells[i]) + rng.uniform(-self.jitter, self.jitter, 2) for i in rng.permutation(len(cells))]
        objects, cards, containers = {}, {}, {}
        n_cards = int(rng.choice([0, 1, 1, 2]))
        for card in [sorted(CARDS)[i] for i in rng.permutation(len(CARDS))[:n_cards]]:
            spot = next((c for c in free if c[0] < 0.42), None)
            if spot is None:
                break
            free = [c for c in free if np.linalg.norm(c - spot) > 0.11]
            cards[card] = tuple(np.round(spot, 4))
        for obj in chosen:
            card_spots = [
                np.array(c) + [0.09, 0.0]
                for c in cards.values()
                if not any(np.linalg.norm(np.array(o) - (np.array(c) + [0.09, 0])) < 0.05 for o in objects.values())
            ]
            if card_spots and rng.random() < 0.5:
                spot = card_spots[0]
            elif free:
                spot = free.pop()
            else:
                break
            free = [c for c in free if np.linalg.norm(c - spot) > 0.08]
            objects[obj] = tuple(np.round(spot, 4))
        if rng.random() < 0.3 and free:
            cont = sorted(CONTAINERS)[int(rng.integers(len(CONTAINERS)))]
            spot = free.pop()
            if all(np.linalg.norm(np.array(o) - spot) > 0.1 for o in objects.values()):
                containers[cont] = tuple(np.round(spot, 4))
        ee = tuple(float(rng.uniform(lo, hi)) for lo, hi in self.ee_box)
        colours = {o: OBJECT_COLOURS[o][int(rng.integers(len(OBJECT_COLOURS[o])))] for o in objects}
        if self.near and objects and rng.random() < self.near:  # drawn after the rest: near=0 is unchanged
            ee = self.near_gripper(objects, rng)
        return Trial(Layout(objects, containers, cards, ee, colours), "", (), None, "world")

    def near_gripper(self, objects: dict, rng) -> tuple:
        """A gripper position within ``NEAR_RADIUS`` of one of ``objects`` (uniform over the disc) and
        between ``NEAR_HEIGHT``, kept inside ``WORKSPACE_BOX``."""
        names = sorted(objects)
        x, y = objects[names[int(rng.integers(len(names)))]]
        r, a = self.NEAR_RADIUS * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        ee = np.array([x + r * np.cos(a), y + r * np.sin(a), rng.uniform(*self.NEAR_HEIGHT)])
        lo, hi = np.array(self.WORKSPACE_BOX).T
        return tuple(float(v) for v in np.clip(ee, lo, hi))

    def score(self, episode, plan_text=None):
        return 0.0


@dataclass
class Scene:
    """A rendered scene and what is true in it."""

    seed: int
    image: np.ndarray
    layout: Layout
    labels: np.ndarray | None = None  # per-pixel indices into sim.env.SEGMENT_CLASSES, when rendered
    rendering: object = None  # the sim.scene.Rendering it was rendered with (None: the default)


def render_scenes(
    seeds,
    image_size: int = 96,
    progress: bool = False,
    labels: bool = False,
    jitter: float = 0.012,
    rendering=None,
    ee_box=RandomScene.EE_BOX,
    near: float = 0.0,
) -> list[Scene]:
    """Render one random scene per seed with the mini-kitchen's robot camera (and, with
    ``labels=True``, what each pixel shows: the dense targets of vision pretraining); ``jitter``,
    ``ee_box`` and ``near`` are ``RandomScene``'s, ``rendering`` a ``sim.scene.Rendering`` or its name."""
    from tqdm.auto import tqdm

    from ..sim.env import KitchenEnv

    env = KitchenEnv(RandomScene(jitter, ee_box, near), image_size=image_size, rendering=rendering)
    out = []
    for s in tqdm(list(seeds), desc="rendering scenes", disable=not progress):
        obs, info = env.reset(seed=int(s))
        layout = env.trial.layout
        if near:  # a gripper placed among the objects may nudge one as they settle: record where they are
            layout = replace(
                layout,
                objects={n: tuple(np.round(info["objects"][n][:2], 4)) for n in layout.objects},
                ee_start=tuple(float(v) for v in np.round(obs["ee_pos"], 4)),
            )
        out.append(Scene(int(s), obs["image"], layout, env.render_labels() if labels else None, env.rendering))
    env.close()
    return out


def cell_counts(labels: np.ndarray, side: int, n_classes: int) -> np.ndarray:
    """(side * side, n_classes) pixel counts of each class in the ``side`` x ``side`` cells of a
    segmentation (row major, as the projector pools the patches)."""
    k = labels.shape[0] // side
    cells = labels[: side * k, : side * k].reshape(side, k, side, k).transpose(0, 2, 1, 3).reshape(side * side, k * k)
    return np.stack([np.bincount(c, minlength=n_classes) for c in cells])


#: What vision pretraining predicts for each image token: which classes (``SEGMENT_CLASSES`` minus
#: the background) and which object colours show in the token's cell.
def token_targets(scene: Scene, side: int) -> np.ndarray:
    """(side * side, n_classes - 1 + n_colours) multi-hot targets of ``scene``'s image tokens (row
    major, as the projector pools the patches): a class or colour is on in a cell where at least 2
    of its pixels are."""
    from ..sim.env import SEGMENT_CLASSES
    from ..sim.scene import COLOUR_RGBA

    if scene.labels is None:
        raise ValueError("render the scene with labels=True for vision targets")
    colours = list(COLOUR_RGBA)
    n_cls = len(SEGMENT_CLASSES) - 1
    paint = np.full(len(SEGMENT_CLASSES), -1)
    for obj in scene.layout.objects:
        paint[SEGMENT_CLASSES.index(obj)] = colours.index(scene.layout.colours.get(obj, COLOURS[obj]))
    counts = cell_counts(scene.labels, side, len(SEGMENT_CLASSES))
    out = np.zeros((side * side, n_cls + len(colours)), np.float32)
    for cell, c in zip(*np.nonzero(counts[:, 1:] >= 2)):
        out[cell, c] = 1
        if paint[c + 1] >= 0:
            out[cell, n_cls + paint[c + 1]] = 1
    return out


#: The things whose positions stage 1 can regress (``position_targets``): every object, then the gripper.
POSITION_TARGETS = (*sorted(OBJECTS), "gripper")


def position_targets(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Where each of ``POSITION_TARGETS`` is in ``scene``: ((K, 3) positions in cm in the robot's base
    frame, the objects at their resting centre and the gripper at its grasp point; (K,) bool, present)."""
    pos = np.zeros((len(POSITION_TARGETS), 3), np.float32)
    present = np.zeros(len(POSITION_TARGETS), bool)
    for k, name in enumerate(POSITION_TARGETS[:-1]):
        if name in scene.layout.objects:
            x, y = scene.layout.objects[name]
            pos[k], present[k] = (x * 100, y * 100, OBJECTS[name].rest_z * 100), True
    pos[-1], present[-1] = np.asarray(scene.layout.ee_start, np.float32) * 100, True
    return pos, present


def fine_token_targets(scene: Scene, side: int, sub: int) -> np.ndarray:
    """(side * side, sub * sub * (n_classes - 1)) multi-hot targets that say *where* in each image
    token's cell each class is: the cell is split into ``sub`` x ``sub`` sub-cells (row major), and a
    class is on in a sub-cell where at least 2 of its pixels are. With 64 px images, 16 tokens and
    ``sub=4`` a sub-cell is 4 px, about 2 cm of the counter."""
    from ..sim.env import SEGMENT_CLASSES

    if scene.labels is None:
        raise ValueError("render the scene with labels=True for vision targets")
    n_cls = len(SEGMENT_CLASSES) - 1
    on = cell_counts(scene.labels, side * sub, len(SEGMENT_CLASSES))[:, 1:] >= 2
    return (
        on.reshape(side, sub, side, sub, n_cls)
        .transpose(0, 2, 1, 3, 4)
        .reshape(side * side, sub * sub * n_cls)
        .astype(np.float32)
    )


# --- questions -------------------------------------------------------------------------------


def article(word: str) -> str:
    """The English indefinite article before ``word``."""
    return "an" if word[0] in "aeiou" else "a"


def asked_object(objs: list[str], absent: list[str], rng: np.random.Generator) -> str:
    """The object a presence question asks about: one on the counter or one absent, half each."""
    return (
        objs[int(rng.integers(len(objs)))]
        if rng.random() < 0.5 or not absent
        else absent[int(rng.integers(len(absent)))]
    )


def presence_question(objs: list[str], absent: list[str], rng: np.random.Generator) -> tuple[str, str]:
    """'Is there a X on the counter?' and its answer, balanced yes / no."""
    ask = asked_object(objs, absent, rng)
    return f"Is there {article(ask)} {ask} on the counter?", "yes" if ask in objs else "no"


def left_of_question(objs: list[str], pos: dict, rng: np.random.Generator) -> tuple[str, str] | None:
    """'Is the X to the left of the Y?' (robot frame: +y is the robot's left) for two objects more
    than 5 cm apart sideways, and its answer; None when no pair is."""
    pairs = [(a, b) for a in objs for b in objs if a != b and abs(pos[a][1] - pos[b][1]) > 0.05]
    if not pairs:
        return None
    a, b = pairs[int(rng.integers(len(pairs)))]
    return f"Is the {a} to the left of the {b}?", "yes" if pos[a][1] > pos[b][1] else "no"


def _q(category, question, answer, lang="en", family=""):
    return {"category": category, "question": question, "answer": answer, "language": lang, "family": family}


def scene_questions(scene: Scene, rng: np.random.Generator) -> list[dict]:
    """Every question family that applies to ``scene`` (answers from the layout, never guessed)."""
    lay = scene.layout
    objs = list(lay.objects)
    pos = {o: np.array(p) for o, p in lay.objects.items()}
    qs = []
    absent = [o for o in OBJECTS if o not in lay.objects]
    # perception
    colour = {x: lay.colours.get(x, COLOURS[x]) for x in objs}
    varied = [x for x in objs if len(OBJECT_COLOURS[x]) > 1]  # the green pepper is always green: not asked
    if varied:
        o = varied[int(rng.integers(len(varied)))]
        qs.append(_q("perception", f"What colour is the {o}?", colour[o], family="colour"))
    by_colour = {}
    for x in objs:
        by_colour.setdefault(colour[x], []).append(x)
    unique = [c for c, xs in by_colour.items() if len(xs) == 1]
    if unique:
        c = unique[int(rng.integers(len(unique)))]
        qs.append(_q("perception", f"Which object is {c}?", by_colour[c][0], family="which_colour"))
    qs.append(_q("perception", *presence_question(objs, absent, rng), family="presence"))
    # counting
    qs.append(_q("counting", "How many objects are on the counter?", str(len(objs)), family="objects"))
    qs.append(_q("counting", "How many picture cards are on the counter?", str(len(lay.cards)), family="cards"))
    # spatial (robot frame: +y is the robot's left, +x is forward)
    left_of = left_of_question(objs, pos, rng)
    if left_of:
        qs.append(_q("spatial", *left_of, family="left_of"))
    xs = sorted(objs, key=lambda x: -pos[x][0])
    if len(xs) > 1 and pos[xs[0]][0] - pos[xs[1]][0] > 0.04:
        qs.append(_q("spatial", "Which object is farthest forward?", xs[0], family="forward"))
    ee = np.array(lay.ee_start[:2])
    ds = sorted(objs, key=lambda x: np.linalg.norm(pos[x] - ee))
    if len(ds) > 1 and np.linalg.norm(pos[ds[1]] - ee) - np.linalg.norm(pos[ds[0]] - ee) > 0.04:
        qs.append(_q("spatial", "Which object is nearest to the gripper?", ds[0], family="nearest"))
    # pictures and reading
    if len(lay.cards) == 1:
        qs.append(_q("pictures", "Which picture is on the counter?", next(iter(lay.cards)), family="which_picture"))
    for card, cxy in lay.cards.items():
        above = [x for x in objs if np.linalg.norm(pos[x] - (np.array(cxy) + [0.09, 0.0])) < 0.03]
        if above:
            qs.append(_q("pictures", f"Which object is above {card}?", above[0], family="above"))
        if len(lay.cards) == 1:
            qs.append(_q("reading", "What word is printed on the card?", CARD_WORDS[card], family="word"))
        else:
            side = "left" if cxy[1] == max(c[1] for c in lay.cards.values()) else "right"
            qs.append(
                _q("reading", f"What word is printed on the card on the {side}?", CARD_WORDS[card], family="word_side")
            )
    # multilingual
    lang = ("es", "zh", "hi")[int(rng.integers(3))]
    li = ("es", "zh", "hi").index(lang)
    ask = asked_object(objs, absent, rng)
    name = NAMES[ask][li]
    yes, no = YES_NO[lang]
    article = "un" if ask in _MASCULINE_ES else "una"
    question = {"es": f"¿Hay {article} {name} en la mesa?", "zh": f"桌子上有{name}吗？", "hi": f"क्या मेज़ पर {name} है?"}[
        lang
    ]
    qs.append(_q("multilingual", question, yes if ask in lay.objects else no, lang, family="presence"))
    if unique:
        c = unique[int(rng.integers(len(unique)))]
        qs.append(
            _q(
                "multilingual",
                f"¿Qué objeto es {COLOURS_ES[c]}?",
                NAMES[by_colour[c][0]][0],
                "es",
                family="which_colour",
            )
        )
    return qs


TRANSLATIONS = {  # instruction translation pairs (the paper's multilingual task, App. C.1)
    "es": ("recoger la {es}", "pick up the {en}"),
    "zh": ("拿起{zh}", "pick up the {en}"),
    "hi": ("{hi} उठाओ", "pick up the {en}"),
}


def text_questions(rng: np.random.Generator, n: int) -> list[dict]:
    """Image-independent questions: numbers and directions in text, names and instructions in translation."""
    out = []
    words = {"x": ("forward", "backward"), "y": ("left", "right"), "z": ("up", "down")}
    for _ in range(n):
        kind = int(rng.integers(5))
        if kind == 0:
            a, b = np.round(rng.uniform(0.001, 0.06, 2), 3)
            if a == b:
                continue
            out.append(_q("text", f"Which is larger, {a} or {b}?", repr(float(max(a, b))), family="larger"))
        elif kind == 1:
            a, b = np.round(rng.uniform(-0.05, 0.05, 2), 3)
            if a == b or a == 0 or b == 0:
                continue
            out.append(
                _q(
                    "text",
                    f"Which has the larger magnitude, {a} or {b}?",
                    repr(float(a if abs(a) > abs(b) else b)),
                    family="magnitude",
                )
            )
        elif kind == 2:
            axis = "xyz"[int(rng.integers(3))]
            sign = "+-"[int(rng.integers(2))]
            out.append(
                _q(
                    "text",
                    f"For the robot, which direction is {sign}d{axis}?",
                    words[axis][0 if sign == "+" else 1],
                    family="direction",
                )
            )
        elif kind == 3:
            obj = sorted(NAMES)[int(rng.integers(len(NAMES)))]
            li = int(rng.integers(3))
            lang = ("es", "zh", "hi")[li]
            out.append(_q("multilingual", f"What is '{NAMES[obj][li]}' in English?", obj, lang, family="name"))
        else:
            obj = sorted(NAMES)[int(rng.integers(len(NAMES)))]
            lang = ("es", "zh", "hi")[int(rng.integers(3))]
            src, tgt = TRANSLATIONS[lang]
            es, zh, hi = NAMES[obj]
            out.append(
                _q(
                    "multilingual",
                    f"Translate to English: {src.format(es=es, zh=zh, hi=hi)}",
                    tgt.format(en=obj),
                    lang,
                    family="instruction",
                )
            )
    return out


def normalize_answer(text: str) -> str:
    """MiniBench's exact-match normalisation: Unicode NFKC, lower case, surrounding whitespace,
    quotes and final punctuation removed, a leading 'the'/'a'/'an' dropped, inner spaces collapsed."""
    s = unicodedata.normalize("NFKC", str(text)).strip().lower()
    s = s.strip("'\"`“”‘’ ")
    s = re.sub(r"[.!?。！？]+$", "", s).strip()
    s = re.sub(r"^(the|a|an)\s+", "", s)
    return re.sub(r"\s+", " ", s)


def exact_match(prediction: str, answer: str) -> bool:
    return normalize_answer(prediction) == normalize_answer(answer)


_POINT = re.compile(r"^\s*\(?\s*(-?\d+(?:\.\d+)?)\s*,\s*(-?\d+(?:\.\d+)?)\s*\)?\s*\.?\s*$")


def format_point(u: float, v: float) -> str:
    """A pointing answer: '(0.41, 0.62)', image coordinates rounded to 2 decimals."""
    return f"({round(float(u), 2)}, {round(float(v), 2)})"


def parse_point(text: str) -> tuple[float, float] | None:
    """(u, v) from a pointing answer ('(0.41, 0.62)', '0.41, 0.62'), or None when it is not one."""
    m = _POINT.match(str(text))
    return (float(m.group(1)), float(m.group(2))) if m else None


def answer_correct(prediction: str, answer: str, category: str | None = None) -> bool:
    """MiniBench's scorer: a pointing answer (``category == 'pointing'`` and the answer a point) is
    right within ``POINT_TOLERANCE`` of the true point; any other by ``exact_match``."""
    if category == "pointing":
        truth = parse_point(answer)
        if truth is not None:
            got = parse_point(prediction)
            return got is not None and float(np.hypot(got[0] - truth[0], got[1] - truth[1])) <= POINT_TOLERANCE + 1e-9
    return exact_match(prediction, answer)


def pointing_questions(scene: Scene, rng: np.random.Generator | None = None) -> list[dict]:
    """The pointing family of a scene (its own stream by default, ``POINTING_STREAM``): 'Point to the
    <object>.' for one object, 'Point to the gripper.', and 'Which is closer to the gripper, the <a> or
    the <b>?' when the two differ by more than 4 cm. Points are where the camera shows them
    (``sim.scene.project_point``): objects at their centre, the gripper at its grasp point."""
    from ..sim.scene import project_point

    lay, rendering = scene.layout, scene.rendering
    rng = rng if rng is not None else np.random.default_rng([scene.seed, POINTING_STREAM])
    objs = sorted(lay.objects)
    qs = []

    def point(xyz):  # None when the camera does not show it
        u, v = project_point(xyz, rendering)
        return format_point(u, v) if 0.0 <= u <= 1.0 and 0.0 <= v <= 1.0 else None

    if objs:
        o = objs[int(rng.integers(len(objs)))]
        x, y = lay.objects[o]
        if (p := point((x, y, OBJECTS[o].rest_z))) is not None:
            qs.append(_q("pointing", f"Point to the {o}.", p, family="point"))
    if (p := point(lay.ee_start)) is not None:
        qs.append(_q("pointing", "Point to the gripper.", p, family="point_gripper"))
    things = {**{o: np.array(p) for o, p in lay.objects.items()}, **{c: np.array(p) for c, p in lay.containers.items()}}
    if len(things) > 1:
        a, b = (sorted(things)[i] for i in rng.permutation(len(things))[:2])
        ee = np.array(lay.ee_start[:2])
        da, db = np.linalg.norm(things[a] - ee), np.linalg.norm(things[b] - ee)
        if abs(da - db) > 0.04:
            qs.append(
                _q(
                    "pointing",
                    f"Which is closer to the gripper, the {a} or the {b}?",
                    a if da < db else b,
                    family="closer",
                )
            )
    return qs


def build_items(
    seeds,
    image_size: int = 96,
    text_per_scene: float = 0.5,
    seed: int = 0,
    progress: bool = False,
    scenes=None,
    pointing: bool = False,
) -> list[dict]:
    """Question-answer items for the given scene seeds (or already rendered ``scenes``): rows with
    ``image`` (uint8 array), ``question``, ``answer``, ``category``, ``family``, ``language``, ``scene_seed``.
    ``pointing`` appends every scene's ``pointing_questions`` after all the other items (which stay
    exactly as without them)."""
    scenes = scenes if scenes is not None else render_scenes(seeds, image_size, progress)
    rng = np.random.default_rng(seed)
    items = []
    for sc in scenes:
        for q in scene_questions(sc, rng):
            items.append({**q, "image": sc.image, "scene_seed": sc.seed})
        for q in text_questions(rng, int(rng.random() < text_per_scene)):
            items.append({**q, "image": sc.image, "scene_seed": sc.seed})
    if pointing:
        items += [{**q, "image": sc.image, "scene_seed": sc.seed} for sc in scenes for q in pointing_questions(sc)]
    return items


def minibench_items(
    n_scenes: int = 180, image_size: int = 96, progress: bool = False, pointing: bool = True
) -> list[dict]:
    """The held-out MiniBench items: scene seeds from ``BENCH_SEED_OFFSET``, never used for pretraining.
    With ``pointing`` the pointing items come last, so the items before them are exactly those of the
    benchmark without them (the MiniBench that the shipped policies were scored on)."""
    return build_items(
        range(BENCH_SEED_OFFSET, BENCH_SEED_OFFSET + n_scenes),
        image_size,
        seed=BENCH_SEED_OFFSET,
        progress=progress,
        pointing=pointing,
    )


def corpus_items(
    n_scenes: int, seed: int = 0, image_size: int = 96, progress: bool = False, scenes=None, pointing: bool = False
) -> list[dict]:
    """Pretraining items from scene seeds ``seed .. seed + n_scenes`` (must stay below ``BENCH_SEED_OFFSET``);
    pass ``scenes`` (rendered from exactly those seeds) to reuse a rendering; ``pointing`` adds the pointing family."""
    if seed + n_scenes > BENCH_SEED_OFFSET:
        raise ValueError(f"pretraining scene seeds must stay below {BENCH_SEED_OFFSET} (MiniBench's range)")
    if scenes is not None and [sc.seed for sc in scenes] != list(range(seed, seed + n_scenes)):
        raise ValueError("scenes must be rendered from the seeds seed .. seed + n_scenes")
    return build_items(
        range(seed, seed + n_scenes), image_size, seed=seed, progress=progress, scenes=scenes, pointing=pointing
    )


#: Text families whose question alone fixes the answer and which test a skill (comparing numbers),
#: not a fact: pretraining drops the MiniBench questions of these families (decontamination).
SKILL_FAMILIES = ("larger", "magnitude")


def text_items(n: int, scenes, seed: int = 0, exclude=()) -> list[dict]:
    """``n`` extra image-independent questions (``text_questions``) for pretraining, the mini-internet's
    plain-text share: each is attached to a scene image in turn (the image does not matter for them).
    Questions in ``exclude`` (e.g. MiniBench's number comparisons) are skipped, so that a held-out
    question is never trained on."""
    if n and not len(scenes):
        raise ValueError("text_items needs at least one scene to attach its items to")
    exclude, rng, out = set(exclude), np.random.default_rng(seed), []
    while len(out) < n:
        for q in text_questions(rng, 256):
            if q["question"] not in exclude and len(out) < n:
                sc = scenes[len(out) % len(scenes)]
                out.append({**q, "image": sc.image, "scene_seed": sc.seed})
    return out


def continuation_items(texts, n: int, scenes, seed: int = 0, min_words: int = 8, max_words: int = 32) -> list[dict]:
    """``n`` language-modelling items from ``texts``: a window of up to ``max_words`` words of a text
    (in a text longer than ``min_words`` words it starts at least ``min_words + 1`` words before the
    text's end), cut at a
    random word, asked as 'Continue the text: <first part>' with the rest as the answer (category
    ``web``, family ``continue``), each attached to a scene image in turn. This is how plain prose
    joins a question-answer corpus; which texts it may hold is the caller's rule (the mini-internet:
    never trajectories, subtask lists or motion plans). Words are split at single spaces."""
    texts = [str(t).split(" ") for t in texts]
    if n and not texts:
        raise ValueError("continuation_items needs at least one text")
    if n and not len(scenes):
        raise ValueError("continuation_items needs at least one scene to attach its items to")
    if not 1 <= min_words <= max_words:
        raise ValueError(f"need 1 <= min_words <= max_words, got {min_words} and {max_words}")
    rng, out = np.random.default_rng(seed), []
    for k in range(n):
        words = texts[int(rng.integers(len(texts)))]
        start = int(rng.integers(max(1, len(words) - min_words))) if len(words) > min_words else 0
        window = words[start : start + int(rng.integers(min_words, max_words + 1))]
        cut = int(rng.integers(1, max(2, len(window))))
        sc = scenes[k % len(scenes)]
        out.append(
            {
                "question": "Continue the text: " + " ".join(window[:cut]),
                "answer": " ".join(window[cut:]) or window[-1],
                "category": "web",
                "family": "continue",
                "language": "en",
                "image": sc.image,
                "scene_seed": sc.seed,
            }
        )
    return out


def mini_internet_text(n_scenes: int = 2000, n_text: int = 4000, seed: int = 0) -> list[str]:
    """The text of the mini-internet, as pretraining shows it (questions with their answers about the
    layouts of scene seeds ``seed .. seed + n_scenes``, plain-text questions, ``text_corpus``), from
    layouts alone (nothing is rendered): what the base model's vocabulary has seen."""
    rng, task, texts = np.random.default_rng(seed), RandomScene(), list(text_corpus())
    for s in range(seed, seed + n_scenes):
        scene = Scene(s, None, task.sample(np.random.default_rng(s)).layout)
        texts += [f"{q['question']} {q['answer']}" for q in scene_questions(scene, rng)]
    texts += [f"{q['question']} {q['answer']}" for q in text_questions(rng, n_text)]
    return texts


def text_corpus() -> list[str]:
    """Plain-text facts of the mini-internet: object names in four languages, colours, directions,
    instruction translations. (No robot actions, subtask lists or motion plans.)"""
    lines = []
    for obj, (es, zh, hi) in NAMES.items():
        lines += [
            f"A {obj} can be {' or '.join(OBJECT_COLOURS[obj])}."
            if len(OBJECT_COLOURS[obj]) > 1
            else f"A {obj} is {COLOURS[obj]}.",
            f"'{es}' is Spanish for {obj}.",
            f"'{zh}' is Mandarin for {obj}.",
            f"'{hi}' is Hindi for {obj}.",
        ]
        for lang, (src, tgt) in TRANSLATIONS.items():
            lines.append(f"'{src.format(es=es, zh=zh, hi=hi)}' means '{tgt.format(en=obj)}'.")
    lines += [
        "For the robot, +dx is forward and -dx is backward.",
        "For the robot, +dy is left and -dy is right.",
        "For the robot, +dz is up and -dz is down.",
        "A gripper value of 1 is open and 0 is closed.",
    ]
    for card, word in CARD_WORDS.items():
        lines.append(f"The card with {card} has the word {word} printed on it.")
    return lines


# -- the web family: plain prose in the words a web-scale corpus holds -------------------------------
# Measured (docs/history.md, 'Is it the language?'): the scene questions and facts above use
# 232 token types; D_lan's prompts and targets use 272, and 37% of their occurrences are of types the
# mini-internet never shows (title case, nested Python lists, 'primarily', 'downward', 'concise', ...).
# A real VLM has read all of them in unrelated text. The family below writes such text: programming
# notes with Python lists, headlines in title case, physics prose with the axis notation, writing
# advice. It never holds a robot's trajectory (no row of four numbers), a list of steps, or a plan for
# a gripper: ``tests/test_vqa.py`` asserts it.

_WEB_OBJECTS = sorted(NAMES) + ["pot", "pan", "plate", "sink", "bowl", "cup", "towel", "cloth", "lid", "kettle"]
_WEB_MOVERS = (
    "ball",
    "drone",
    "kite",
    "toy car",
    "boat",
    "cart",
    "bird",
    "puck",
    "sled",
    "elevator",
    "balloon",
    "train",
)
_WEB_AXES = {"x": ("forward", "backward"), "y": ("left", "right"), "z": ("upward", "downward")}
_WEB_TITLE = {  # headline templates; {O} an object in title case, {P} a plural noun in title case
    "Lift": (
        "Lift Your Mood With {O} Soup",
        "Lift the Lid Slowly: Why Steam Burns",
        "How to Lift Heavy Boxes Without Back Pain",
    ),
    "Lower": (
        "Lower the Heat Before the {O} Burns",
        "Lower Prices on {P} This Week",
        "Lower Your Voice in the Library",
    ),
    "Grasp": (
        "Grasp the Basics of Python Lists",
        "Grasp the Handle, Not the {O}",
        "Students Grasp New Ideas Faster With Pictures",
    ),
    "Release": (
        "Release Notes for Version {n}.{m}",
        "Release the Brake Before You Drive",
        "Catch and Release: A Fishing Guide",
    ),
    "Retract": (
        "How to Retract a Comment Online",
        "Cats Retract Their Claws When They Relax",
        "Retract the Antenna Before Storage",
    ),
    "Move": ("Move Fast, Cook Slow", "Move the Meeting to Friday", "Why {P} Move Left in the Wind"),
    "Above": ("Above the Clouds: A Pilot's Diary", "The Shelf Above the {O}", "Rise Above the Noise"),
    "Down": ("Slow Down and Taste the {O}", "Count Down to the New Year", "Down by the River"),
    "High": ("High Tide, Low Tide", "The High Shelf in the Kitchen", "A High {O} Harvest"),
    "Left": ("Turn Left at the {O} Stand", "Left Behind: A Short Story", "Who Is Left in the Race?"),
    "Pot": ("One Pot Pasta for Busy Nights", "The Pot and the Sink: Kitchen Hygiene", "A Pot of Green Pepper Stew"),
    "Sink": ("Sink or Swim: Learning to Code", "Fix a Slow Kitchen Sink", "Why Some {P} Sink and Others Float"),
}
_WEB_ADVICE = (
    "Be concise and do not skip steps when you describe a recipe.",
    "Give your output as a list, and be specific about each item.",
    "Provide accurate, specific reasoning before you give the answer.",
    "Based on the current state of the project, describe the remaining work.",
    "Here is an example of a good summary: it is short, specific and accurate.",
    "Start with the overall task, then break it into sub-tasks that are each easy to check.",
    "A high-level plan says what to do; a low-level plan says exactly how.",
    "You must read the question twice. Do not guess what is required.",
    "Describe the image in one sentence, then give your reasoning.",
    "When you are programming, take the time to name each variable well.",
    "PROVIDE ONLY THE ANSWER. Example format: a single word.",
    "Given the data, what is the overall trend? Be concise.",
    "This sequence of numbers is sorted; that one is not.",
    "Your code should print the list and nothing else.",
)
_WEB_FACTS = (
    "A 4-DoF arm has four degrees of freedom; a human arm has seven DoF.",
    "In Python, a list of lists is a simple way to store a table of numbers.",
    "The python programming language uses square brackets for lists.",
    "A translation moves every point of a shape by the same amount; a rotation turns it.",
    "The state of a system is what you need to know to predict what it does next.",
    "A sink drains through a trap that stays full of water.",
    "A pot is deeper than a pan, and a plate is flatter than a bowl.",
    "On a map, the top is usually north, so moving up the page is moving north.",
    "Primarily a fishing town, the village (population about 900) also grows carrots.",
    "Read the PYTHON LIST TUTORIAL: how to make, sort and print a list, starting from an empty one.",
    "The verb 'put' is short; so is 'set'. The matrix [[1, 0], [0, 1]] is the identity.",
    'Good spatial sense helps: bring the map, carry a torch, close the gate (and lock it), and say "thanks".',
    "Spatial reasoning is the skill of thinking about where things are (and where they will be).",
    'The word "grip" means a firm hold; "gripper" is a tool that grips.',
    "The Gripper Glove: a review of gloves for gardening (and for climbing).",
    "Most actions needed to complete a form are simple: read it, fill it in, sign it.",
    "Starting from the station, walk north for ten minutes.",
    "The recipe's key': use fresh tomatoes.",
    "A Yellow Banana Cake (with lemon) is easy to bake.",
)
_WEB_EVERYDAY = (  # people, birds and machines doing things: the verbs and prepositions of everyday prose
    "Hold the cup with both hands until the tea cools.",
    "Close the lid while the water boils, then open it and let the steam out.",
    "A crane can raise a load and lower it onto a truck.",
    "The bird will descend directly onto the branch between two leaves.",
    "A climber's fingers surround each hold almost without thinking.",
    "The bridge clears the river by ten metres.",
    "A good grip needs dry fingers; a wet grip changes with every move.",
    "Move the chair away from the fire to a safe position.",
    "Put the book onto the shelf below the window.",
    "Carry the bowl to the table and set it down gently.",
    "The cat sits on the mat while the dog sleeps.",
    "Bring a coat: it will be cold, and the rain has already started.",
    "A significant change needs a reason; a small one needs only a note.",
    "Close the door. Open the window. Let the air in.",
    "If you grasp the idea, you will succeed at the exercise.",
)


def _num(rng) -> str:
    places = int(rng.integers(1, 4))
    scale = (0.02, 0.5, 3.0)[int(rng.integers(3))] if places == 3 else (0.5, 3.0)[int(rng.integers(2))]
    return repr(round(float(rng.normal(0, scale)), places)).replace("-0.0", "0.0")


def _web_text(kind: int, rng) -> str:
    pick = lambda seq: seq[int(rng.integers(len(seq)))]  # noqa: E731
    obj = pick(_WEB_OBJECTS)
    if kind == 0:  # a programming note with a nested list of numbers (rows of 2, 3, 5 or 6: never an action's 4)
        width, rows = pick((2, 3, 5, 6)), int(rng.integers(1, 5))
        table = "[" + ", ".join("[" + ", ".join(_num(rng) for _ in range(width)) + "]" for _ in range(rows)) + "]"
        name = pick(("readings", "scores", "prices", "weights", "samples", "points"))
        return pick(
            (
                f"In Python, the {name} can be stored as a list of lists: {table}. Each inner list is one row.",
                f"Example format: {table}. This is a list of {rows} rows of {width} numbers each.",
                f"The script prints {table}, the {name} of the {obj} shop, one list per day.",
            )
        )
    if kind == 1:  # a list of names, titles or words in Python notation
        names = [" ".join(w.capitalize() for w in pick(_WEB_OBJECTS).split()) for _ in range(int(rng.integers(2, 6)))]
        listed = "[" + ", ".join(f"'{n}'" for n in names) + "]"
        return pick(
            (
                f"The shopping list is {listed}.",
                f"In Python: items = {listed}. The list has {len(names)} items.",
                f"She typed {listed} and the program sorted it.",
                f"The menu lists: {listed}.",
            )
        )
    if kind == 2:  # a headline in title case, with a sentence of the article
        word = pick(sorted(_WEB_TITLE))
        title = pick(_WEB_TITLE[word]).format(
            O=" ".join(w.capitalize() for w in obj.split()),
            P=pick(("Carrots", "Boats", "Leaves", "Stones", "Prices", "Birds")),
            n=int(rng.integers(1, 9)),
            m=int(rng.integers(0, 20)),
        )
        return pick(
            (
                f"Headline: {title}.",
                f"The article '{title}' was read by many people.",
                f"{title}. A short guide for the home.",
                f"Chapter {int(rng.integers(1, 20))}: {title}",
            )
        )
    if kind == 3:  # physics prose in the axis notation
        mover = pick(_WEB_MOVERS)
        axes = [a for a in "xyz" if rng.random() < 0.6] or [pick("xyz")]
        parts = []
        for a in axes:
            i = int(rng.integers(2))
            parts.append(f"{_WEB_AXES[a][i]} ({'+-'[i]}d{a})")
        main, rest = parts[0], parts[1:]
        text = (
            f"A {mover} that moves primarily {main}"
            + (f" and slightly {' and '.join(rest)}" if rest else "")
            + " has a simple path."
        )
        steady = [a for a in "xyz" if a not in axes]
        if steady:
            text += f" Its movement stays level in d{steady[0]}, and its speed remains about the same."
        return text + pick(
            (" This translation requires no rotation.", " Friction slows it down.", " The wind pushes it.", "")
        )
    if kind == 4:
        return pick(_WEB_ADVICE) + " " + pick(_WEB_ADVICE)
    if kind == 5:
        return pick(_WEB_FACTS) + " " + pick(_WEB_ADVICE)
    return pick(_WEB_EVERYDAY) + " " + pick(_WEB_EVERYDAY)


WEB_KINDS = 7


def web_texts(n: int, seed: int = 0) -> list[str]:
    """``n`` short web texts (seeded): programming notes with Python lists, lists of names, headlines in
    title case, physics prose in the axis notation, writing advice and facts. Plain English prose of the
    kinds a web corpus holds, written so that the words of the paper's prompts are not new to the base;
    never a robot trajectory, subtask list or motion plan. Pretraining reads them as
    ``continuation_items`` (``PretrainConfig.web_items``)."""
    rng = np.random.default_rng(seed)
    return [_web_text(k % WEB_KINDS, rng) for k in range(n)]
