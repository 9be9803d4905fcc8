"""The pointing family of the mini-internet: points where the camera shows things, scored by distance,
added without changing any other item, a MiniBench category of its own; and the renderings it follows."""

import numpy as np
import pytest

from vlm2vla_lab.models import world
from vlm2vla_lab.sim.env import SEGMENT_CLASSES, KitchenEnv
from vlm2vla_lab.sim.scene import RENDERINGS, Rendering, get_rendering, project_point


def test_points_are_parsed_formatted_and_scored_by_distance():
    assert world.format_point(0.414, 0.6251) == "(0.41, 0.63)"
    assert world.parse_point("(0.41, 0.62)") == (0.41, 0.62)
    assert world.parse_point(" 0.41 , 0.62. ") == (0.41, 0.62)
    assert world.parse_point("the carrot") is None and world.parse_point("(0.41)") is None
    truth = "(0.40, 0.60)"
    assert world.answer_correct("(0.43, 0.64)", truth, "pointing")  # 0.05 away: on the tolerance
    assert not world.answer_correct("(0.44, 0.64)", truth, "pointing")  # 0.057 away
    assert not world.answer_correct("carrot", truth, "pointing")
    # a pointing answer in another category, and a pointing question answered by a name, are exact match
    assert not world.answer_correct("(0.41, 0.60)", truth, "spatial")
    assert world.answer_correct("The carrot.", "carrot", "pointing")
    assert not world.answer_correct("plate", "carrot", "pointing")


def test_the_lmms_eval_scorer_scores_points_by_distance_too():
    from vlm2vla_lab.evaluation.lmms_tasks.minibench_utils import process_results

    doc = {"answer": "(0.40, 0.60)", "category": "pointing"}
    assert process_results(doc, ["(0.42, 0.61)"]) == {"exact_match": 1.0}
    assert process_results(doc, ["(0.50, 0.61)"]) == {"exact_match": 0.0}
    assert process_results({"answer": "3", "category": "counting"}, ["3."]) == {"exact_match": 1.0}


@pytest.mark.parametrize("rendering", ["classic", "counter"])
def test_a_point_is_where_the_camera_shows_the_thing(rendering):
    """The projected centre of each object and the gripper's grasp point against the centroid of their
    pixels in MuJoCo's segmentation (the grasp point sits between the fingers, below the hand's centroid)."""
    scenes = world.render_scenes(range(6), 96, labels=True, rendering=rendering)
    errs = []
    for sc in scenes:
        for name, (x, y) in sc.layout.objects.items():
            vs, us = np.nonzero(sc.labels == SEGMENT_CLASSES.index(name))
            if len(us) < 4:  # hidden behind the gripper
                continue
            u, v = project_point((x, y, world.OBJECTS[name].rest_z), sc.rendering)
            errs.append(np.hypot(u - (us.mean() + 0.5) / 96, v - (vs.mean() + 0.5) / 96))
    assert len(errs) >= 12
    # about a pixel at 96 px; a few objects are partly hidden by the gripper or cut by the frame's edge,
    # which moves their visible centroid
    assert np.median(errs) < 0.008 and np.quantile(errs, 0.9) < 0.02
    # the grasp point is between the fingertips: in the hand's horizontal span, below its centroid
    for sc in scenes:
        vs, us = np.nonzero(sc.labels == SEGMENT_CLASSES.index("gripper"))
        u, v = project_point(sc.layout.ee_start, sc.rendering)
        if not (0 <= u <= 1 and 0 <= v <= 1):  # out of the frame (the 'counter' framing cuts the home pose)
            assert not any(q["family"] == "point_gripper" for q in world.pointing_questions(sc))
            continue
        assert us.min() / 96 <= u <= (us.max() + 1) / 96 and v > vs.mean() / 96


def test_pointing_questions_answer_from_the_layout():
    scenes = world.render_scenes(range(20), 16)
    families = {}
    for sc in scenes:
        qs = world.pointing_questions(sc)
        assert qs == world.pointing_questions(sc)  # its own stream: the same questions each time
        for q in qs:
            assert q["category"] == "pointing"
            families.setdefault(q["family"], []).append((sc, q))
    assert set(families) == {"point", "point_gripper", "closer"}
    for sc, q in families["point"]:
        name = q["question"].removeprefix("Point to the ").removesuffix(".")
        x, y = sc.layout.objects[name]
        u, v = project_point((x, y, world.OBJECTS[name].rest_z))
        assert world.parse_point(q["answer"]) == (round(u, 2), round(v, 2))
    for sc, q in families["closer"]:
        a, b = q["question"].removeprefix("Which is closer to the gripper, the ").removesuffix("?").split(" or the ")
        where = {**sc.layout.objects, **sc.layout.containers}
        d = {k: np.hypot(*(np.array(where[k]) - sc.layout.ee_start[:2])) for k in (a, b)}
        assert q["answer"] == min(d, key=d.get) and abs(d[a] - d[b]) > 0.04


def test_pointing_items_leave_every_other_item_as_it_was():
    scenes = world.render_scenes(range(30), 16)
    without = world.build_items(None, scenes=scenes)
    with_points = world.build_items(None, scenes=scenes, pointing=True)
    for a, b in zip(with_points, without):
        assert {k: v for k, v in a.items() if k != "image"} == {k: v for k, v in b.items() if k != "image"}
        assert np.array_equal(a["image"], b["image"])
    extra = with_points[len(without) :]
    assert extra and {it["category"] for it in extra} == {"pointing"}
    assert not any(it["category"] == "pointing" for it in without)


def test_minibench_gains_a_pointing_category_after_its_other_items(tmp_path):
    import pandas as pd

    from vlm2vla_lab.pretraining.minibench import build_minibench

    old = pd.read_parquet(build_minibench(tmp_path / "old.parquet", n_scenes=8, progress=False, pointing=False))
    new = pd.read_parquet(build_minibench(tmp_path / "new.parquet", n_scenes=8, progress=False))
    assert set(new["category"]) == set(world.CATEGORIES)
    head = new.iloc[: len(old)]
    assert head["question"].tolist() == old["question"].tolist() and head["answer"].tolist() == old["answer"].tolist()
    assert [i["bytes"] for i in head["image"]] == [i["bytes"] for i in old["image"]]
    assert (new.iloc[len(old) :]["category"] == "pointing").all()
    # the shipped MiniBench is the one without pointing (the shipped base and policies were scored on it)
    shipped = pd.read_parquet("data_samples/minibench/test.parquet")
    assert "pointing" not in set(shipped["category"])


def test_renderings_are_named_validated_and_change_only_the_image():
    assert get_rendering(None) == Rendering() == RENDERINGS["classic"]
    assert get_rendering("shadows").shadows and get_rendering({"shadows": True}) == RENDERINGS["shadows"]
    assert RENDERINGS["counter+shadows"].name == "counter+shadows" and Rendering(fovy=33).name == "custom"
    with pytest.raises(ValueError, match="unknown rendering"):
        get_rendering("sepia")
    with pytest.raises(ValueError, match="fovy"):
        Rendering(fovy=200)
    frames, states = {}, {}
    for name in ("classic", "shadows", "counter"):
        env = KitchenEnv("pick_up_carrot", image_size=48, rendering=name)
        obs, _ = env.reset(seed=4)
        for _ in range(3):
            obs, *_ = env.step(np.array([0.02, -0.01, -0.02, 1.0]))
        frames[name], states[name] = obs["image"], obs["ee_pos"]
        env.close()
    assert all(np.array_equal(states[n], states["classic"]) for n in states)  # the same physics
    assert not np.array_equal(frames["shadows"], frames["classic"])
    assert not np.array_equal(frames["counter"], frames["classic"])
