"""The mini-kitchen: determinism, rubrics, bad input, safety filter, grasping, the expert."""

import numpy as np
import pytest

from vlm2vla_lab.core.errors import SettingsMismatch
from vlm2vla_lab.data.annotators import RuleAnnotator, boundary_f1, name_accuracy
from vlm2vla_lab.sim import (
    TASKS,
    Episode,
    KitchenEnv,
    generate_demonstrations,
    get_task,
    make_env,
    mentions,
    run_expert,
)


@pytest.fixture(scope="module")
def carrot_env():
    env = KitchenEnv("pick_up_carrot", image_size=64)
    yield env
    env.close()


# --- environment API ---------------------------------------------------------------------------


def test_observation_and_info(carrot_env):
    obs, info = carrot_env.reset(seed=0)
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8 and obs["image"].std() > 10
    np.testing.assert_allclose(obs["ee_pos"], [0.25, 0.0, 0.15], atol=2e-3)  # App. C.1: a constant start
    assert obs["gripper"][0] == pytest.approx(1.0, abs=0.05)
    assert info["instruction"] == "pick up the carrot" and set(info["objects"]) == {"carrot"}
    assert info["grasped"] is None and info["contacts"] == [] and isinstance(info["episode"], Episode)
    assert carrot_env.observation_space["image"].shape == (64, 64, 3)


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(KeyError) as err:
        make_env("pick_up_the_moon")
    for name in TASKS:
        assert name in str(err.value)


def test_same_seed_same_state_actions_and_images():
    a = run_expert(KitchenEnv("carrot_on_plate", image_size=48), seed=7)
    b = run_expert(KitchenEnv("carrot_on_plate", image_size=48), seed=7)
    c = run_expert(KitchenEnv("carrot_on_plate", image_size=48), seed=8)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.images, b.images)
    assert a.metadata["layout"] == b.metadata["layout"] and a.metadata["segments"] == b.metadata["segments"]
    assert a.metadata["layout"] != c.metadata["layout"]


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros(3), "shape"),
        (np.zeros((1, 4)), "shape"),
        ([0.0, np.nan, 0.0, 1.0], "not finite"),
        ([np.inf, 0, 0, 1], "not finite"),
    ],
)
def test_malformed_actions_raise(carrot_env, bad, message):
    carrot_env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        carrot_env.step(bad)


def test_step_before_reset_says_what_to_do():
    with pytest.raises(RuntimeError, match="reset"):
        KitchenEnv("pick_up_carrot", image_size=16, render=False).step([0, 0, 0, 1])


def test_out_of_range_actions_are_clipped(carrot_env):
    obs, info = carrot_env.reset(seed=0)
    start = info["target_pos"]
    obs, *_, info = carrot_env.step([1.0, -1.0, 0.0, 7.0])  # clipped to +-3 cm, gripper to 1
    np.testing.assert_allclose(info["target_pos"] - start, [0.03, -0.03, 0.0], atol=1e-9)
    for _ in range(30):  # the workspace bounds the target
        obs, *_, info = carrot_env.step([0.0, -0.03, 0.03, 1.0])
    assert info["target_pos"][1] == pytest.approx(-0.30) and info["target_pos"][2] == pytest.approx(0.30)


@pytest.mark.parametrize("flag", [True, False])
def test_safety_filter_stops_pushing_into_the_counter_and_the_wall(flag):
    env = KitchenEnv("pick_up_carrot", image_size=32, safety_filter=flag)
    obs, info = env.reset(seed=1)  # 'front': nothing below the gripper
    for _ in range(10):
        obs, *_, info = env.step([0.0, 0.0, -0.03, 1.0])
    if flag:  # App. C.2: downward commands are zeroed once a finger touches the counter
        assert info["touching_counter"] and info["target_pos"][2] > 0.008
    else:  # without the filter the target sinks to the workspace floor, 1.2 cm below the counter
        assert info["target_pos"][2] == pytest.approx(0.0)
    for _ in range(20):  # up, then forward into the back wall
        obs, *_, info = env.step([0.0, 0.0, 0.03, 1.0])
    for _ in range(20):
        obs, *_, info = env.step([0.03, 0.0, 0.0, 1.0])
    if flag:
        assert info["touching_wall"] and info["target_pos"][0] < 0.63
    else:
        assert info["target_pos"][0] == pytest.approx(0.64)
    assert obs["ee_pos"][0] < 0.62  # the wall itself is solid either way


def test_grasp_needs_the_object_between_the_fingers(carrot_env):
    obs, info = carrot_env.reset(seed=1)  # carrot in front
    carrot = info["objects"]["carrot"]
    # close the gripper 4 cm beside the carrot, at grasp height: nothing is picked up
    for _ in range(20):
        ee = obs["ee_pos"]
        goal = np.array([carrot[0], carrot[1] + 0.05, 0.015])
        obs, *_, info = carrot_env.step([*np.clip(goal - ee, -0.02, 0.02), 1.0])
    for _ in range(3):
        obs, *_, info = carrot_env.step([0, 0, 0, 0.0])
    for _ in range(5):
        obs, *_, info = carrot_env.step([0, 0, 0.03, 0.0])
    assert info["grasped"] is None and "carrot" not in carrot_env.episode.lifted
    assert get_task("pick_up_carrot").score(carrot_env.episode) < 1.0


# --- gymnasium conventions ---------------------------------------------------------------------


@pytest.mark.parametrize("task", [*TASKS, "training"])
def test_every_task_is_registered_and_passes_gymnasiums_check_env(task):
    import warnings

    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    from vlm2vla_lab.sim import ENV_IDS

    env = gym.make(ENV_IDS[task], image_size=32)
    assert env.unwrapped.task.name == task and env.unwrapped.render_mode == "rgb_array"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught if "gymnasium" in w.filename] == []
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (32, 32, 3) and env.render().shape == (32, 32, 3)
    env.close()


def test_gym_make_builds_the_same_episode_as_make_env():
    import gymnasium as gym

    a = gym.make("vlm2vla_lab/PickUpCarrot-v0", image_size=32)
    obs_a, info_a = a.reset(seed=5)
    b = make_env("pick_up_carrot", seed=5, image_size=32)
    obs_b, _, _, _, info_b = b.step([0, 0, 0, 1.0])
    obs_a, _, _, _, info_a = a.step([0, 0, 0, 1.0])
    np.testing.assert_array_equal(obs_a["image"], obs_b["image"])
    assert info_a["trial"].variant == info_b["trial"].variant


def test_the_reward_is_the_change_of_the_rubric_score():
    """Per step, the reward is what the step added to the score; an episode's rewards sum to it."""
    env = KitchenEnv("pick_up_carrot", image_size=32, render=False)
    rewards, scores = [], []
    original = env.step

    def recording(action):
        out = original(action)
        rewards.append(out[1])
        scores.append(out[4]["score"])
        return out

    env.step = recording
    traj = run_expert(env, seed=0)
    assert traj.metadata["success"] and scores[-1] == traj.metadata["score"] == 1.0
    assert sum(rewards) == pytest.approx(scores[-1])
    np.testing.assert_allclose(np.cumsum(rewards), scores)
    assert (
        sum(r > 0 for r in rewards) >= 2 and rewards.count(0.0) > len(rewards) // 2
    )  # partial credit, not the score repeated


def test_render_mode_none_renders_nothing_and_a_bad_mode_is_refused():
    from vlm2vla_lab.core.errors import UserInputError

    env = KitchenEnv("pick_up_carrot", image_size=32, render_mode=None)
    env.reset(seed=0)
    assert env.render() is None
    with pytest.raises(UserInputError, match="render_mode"):
        KitchenEnv("pick_up_carrot", image_size=32, render_mode="human")


# --- the expert --------------------------------------------------------------------------------


@pytest.mark.parametrize("task", [*TASKS, "training"])
def test_expert_succeeds_on_every_task(task):
    env = KitchenEnv(task, image_size=32)
    results = [run_expert(env, seed=s) for s in range(4)]
    assert all(r.metadata["success"] and r.metadata["score"] == 1.0 for r in results), [
        r.metadata["variant"] for r in results
    ]
    for r in results:
        segs = r.metadata["segments"]
        assert segs[0][1] == 0 and segs[-1][2] == r.num_steps
        assert all(a[2] == b[1] for a, b in zip(segs, segs[1:]))
        assert np.abs(r.actions[:, :3]).max() <= 0.03 and len(r.images) == r.num_steps + 1
        assert set(np.unique(r.actions[:, 3])) <= {0.0, 1.0}


def test_rule_annotator_agrees_with_the_expert_segmentation():
    env = KitchenEnv("training", image_size=16, render=False)
    ann = RuleAnnotator()
    f1, acc = [], []
    for s in range(20):
        t = run_expert(env, seed=s)
        steps = ann.annotate(t)
        f1.append(boundary_f1([x.start for x in steps], [g[1] for g in t.metadata["segments"]]))
        acc.append(name_accuracy(steps, t.metadata["segments"]))
    assert np.mean(f1) > 0.95 and np.mean(acc) > 0.95, (np.mean(f1), np.mean(acc))  # measured: 1.00 and 1.00


def test_initial_conditions_follow_app_c1():
    env = KitchenEnv("pick_up_carrot", image_size=16, render=False)
    variants = {}
    for s in range(8):
        env.reset(seed=s)
        variants.setdefault(env.trial.variant, []).append(np.array(env.trial.layout.objects["carrot"]))
    assert set(variants) == {"below", "front", "front_left", "front_right"}
    assert all(np.linalg.norm(p - [0.25, 0.0]) < 0.02 for p in variants["below"])
    assert all(p[0] > 0.35 and abs(p[1]) < 0.02 for p in variants["front"])
    assert all(p[1] > 0.1 for p in variants["front_left"]) and all(p[1] < -0.1 for p in variants["front_right"])
    env = KitchenEnv("pick_up_carrot_multilingual", image_size=16, render=False)
    langs = set()
    for s in range(3):
        env.reset(seed=s)
        langs.add(env.trial.instruction)
        assert set(env.trial.layout.objects) == {"carrot", "banana", "eggplant"}
    assert langs == {"recoger la zanahoria", "拿起胡萝卜", "गाजर उठाओ"}
    env = KitchenEnv("item_above_picture", image_size=16, render=False)
    seen = set()
    for s in range(4):
        env.reset(seed=s)
        lay, target = env.trial.layout, env.trial.target
        card = np.array(lay.cards["Ash Ketchum"])
        above = np.array(lay.objects[target])
        assert above[0] - card[0] == pytest.approx(0.09) and abs(above[1] - card[1]) < 1e-9
        seen.add((target, card[1] > 0))
    assert len(seen) == 4  # target carrot/eggplant, picture left/right


def test_generate_demonstrations_writes_and_resumes(tmp_path):
    paths = generate_demonstrations(
        ["pick_up_carrot"], n=3, seed=0, out_dir=tmp_path, image_size=16, shard_size=2, progress=False
    )
    assert [p.name for p in paths] == ["pick_up_carrot-000000-000001.parquet", "pick_up_carrot-000002-000002.parquet"]
    from vlm2vla_lab.data.trajectories import load_trajectories

    trajs = load_trajectories(tmp_path)
    assert [t.metadata["seed"] for t in trajs] == [0, 1, 2]
    mtime = paths[0].stat().st_mtime_ns
    again = generate_demonstrations(
        ["pick_up_carrot"], n=3, seed=0, out_dir=tmp_path, image_size=16, shard_size=2, progress=False
    )
    assert again == paths and paths[0].stat().st_mtime_ns == mtime  # finished shards are not redone
    longer = generate_demonstrations(
        ["pick_up_carrot"], n=5, seed=0, out_dir=tmp_path, image_size=16, shard_size=2, progress=False
    )
    clean = generate_demonstrations(
        ["pick_up_carrot"], n=5, seed=0, out_dir=tmp_path / "clean", image_size=16, shard_size=2, progress=False
    )
    assert (
        [p.name for p in longer]
        == [p.name for p in clean]
        == [
            "pick_up_carrot-000000-000001.parquet",
            "pick_up_carrot-000002-000003.parquet",
            "pick_up_carrot-000004-000004.parquet",
        ]
    )
    assert all(
        a.read_bytes() == b.read_bytes() for a, b in zip(longer, clean)
    )  # extended: the partial shard rewritten whole
    assert sorted(p.name for p in tmp_path.glob("*.parquet")) == [
        p.name for p in longer
    ]  # the old partial shard is gone
    assert [t.metadata["seed"] for t in load_trajectories(tmp_path)] == [0, 1, 2, 3, 4]
    with pytest.raises(SettingsMismatch, match="more than n=3"):
        generate_demonstrations(
            ["pick_up_carrot"], n=3, seed=0, out_dir=tmp_path, image_size=16, shard_size=2, progress=False
        )
    with pytest.raises(SettingsMismatch, match="image_size: 16 there, 32 now"):
        generate_demonstrations(
            ["pick_up_carrot"], n=5, seed=0, out_dir=tmp_path, image_size=32, shard_size=2, progress=False
        )
    (tmp_path / "demos.json").unlink()  # a folder from before demos.json: taken over when its shards fit
    assert (
        generate_demonstrations(
            ["pick_up_carrot"], n=5, seed=0, out_dir=tmp_path, image_size=16, shard_size=2, progress=False
        )
        == longer
    )
    assert (tmp_path / "demos.json").exists()


# --- rubrics (App. C.1), hand-built episodes ----------------------------------------------------


def ep(task, **kw):
    return Episode(task, "", **kw)


@pytest.mark.parametrize(
    "task, episode, plan, expected",
    [
        ("pick_up_carrot", ep("pick_up_carrot"), None, 0.0),
        ("pick_up_carrot", ep("pick_up_carrot", contacted={"carrot"}), None, 0.5),
        ("pick_up_carrot", ep("pick_up_carrot", contacted={"carrot"}, lifted={"carrot"}), None, 1.0),
        ("pick_up_carrot", ep("pick_up_carrot", contacted={"banana"}), "pick up the carrot", 0.0),
        ("carrot_on_plate", ep("carrot_on_plate"), None, 0.0),
        ("carrot_on_plate", ep("carrot_on_plate", contacted={"carrot"}, lifted={"carrot"}), None, 0.5),
        (
            "carrot_on_plate",
            ep("carrot_on_plate", contacted={"carrot"}, placed_in={"carrot": "yellow plate"}),
            None,
            1.0,
        ),
        ("carrot_on_plate", ep("carrot_on_plate", placed_in={"carrot": "pan"}, contacted={"carrot"}), None, 0.5),
        # non-planning: contact eggplant, eggplant in pan, toward fish, contact fish, lift fish
        ("eggplant_in_pan_then_fish", ep("e"), None, 0.0),
        ("eggplant_in_pan_then_fish", ep("e", contacted={"eggplant"}), None, 0.2),
        ("eggplant_in_pan_then_fish", ep("e", contacted={"eggplant"}, placed_in={"eggplant": "pan"}), None, 0.4),
        (
            "eggplant_in_pan_then_fish",
            ep("e", contacted={"eggplant"}, placed_in={"eggplant": "pan"}, approached={"fish"}),
            None,
            0.6,
        ),
        (
            "eggplant_in_pan_then_fish",
            ep("e", contacted={"eggplant", "fish"}, placed_in={"eggplant": "pan"}, approached={"fish"}),
            None,
            0.8,
        ),
        (
            "eggplant_in_pan_then_fish",
            ep(
                "e",
                contacted={"eggplant", "fish"},
                placed_in={"eggplant": "pan"},
                approached={"fish"},
                lifted={"eggplant", "fish"},
            ),
            None,
            1.0,
        ),
        ("eggplant_in_pan_then_fish", ep("e", contacted={"fish"}, lifted={"fish"}), None, 0.0),  # milestones in order
        # planning: plan with eggplant, pan and fish; then contact eggplant, in pan, contact fish, lift fish
        ("eggplant_in_pan_then_fish", ep("e", contacted={"eggplant"}), "['Move to the Fish', 'Grasp the Fish']", 0.0),
        ("eggplant_in_pan_then_fish", ep("e"), "['Grasp the Aubergine', 'Move to the Pan', 'Lift the Fish']", 0.2),
        ("eggplant_in_pan_then_fish", ep("e", contacted={"eggplant"}), "grasp the purple thing, pan, fish", 0.4),
        (
            "eggplant_in_pan_then_fish",
            ep("e", contacted={"eggplant"}, placed_in={"eggplant": "pan"}),
            "eggplant pan fish",
            0.6,
        ),
        (
            "eggplant_in_pan_then_fish",
            ep("e", contacted={"eggplant", "fish"}, placed_in={"eggplant": "pan"}),
            "eggplant pan fish",
            0.8,
        ),
        (
            "eggplant_in_pan_then_fish",
            ep("e", contacted={"eggplant", "fish"}, placed_in={"eggplant": "pan"}, lifted={"fish"}),
            "eggplant pan fish",
            1.0,
        ),
        # multilingual: planning needs 'carrot' (or a synonym) in the plan *and* contact for the half point
        ("pick_up_carrot_multilingual", ep("m"), None, 0.0),
        ("pick_up_carrot_multilingual", ep("m", contacted={"carrot"}), None, 0.5),
        (
            "pick_up_carrot_multilingual",
            ep("m", contacted={"carrot"}),
            "['Move to the Banana', 'Grasp the Banana']",
            0.0,
        ),
        ("pick_up_carrot_multilingual", ep("m", contacted={"carrot"}), "['Move to the Gajar', 'Grasp the Gajar']", 0.5),
        ("pick_up_carrot_multilingual", ep("m"), "['Move to the Carrot']", 0.0),
        ("pick_up_carrot_multilingual", ep("m", contacted={"carrot"}, lifted={"carrot"}), "['Grasp the Banana']", 1.0),
        # item above the picture: the target varies per trial
        ("item_above_picture", ep("i", target="eggplant", contacted={"carrot"}, lifted={"carrot"}), None, 0.0),
        ("item_above_picture", ep("i", target="eggplant", contacted={"eggplant"}), None, 0.5),
        ("item_above_picture", ep("i", target="eggplant", contacted={"eggplant"}), "['Move to the Carrot']", 0.0),
        (
            "item_above_picture",
            ep("i", target="eggplant", contacted={"eggplant"}),
            "['Move to the Purple Object']",
            0.5,
        ),
        ("item_above_picture", ep("i", target="eggplant", contacted={"eggplant"}, lifted={"eggplant"}), None, 1.0),
    ],
)
def test_rubrics(task, episode, plan, expected):
    assert TASKS[task].score(episode, plan_text=plan) == pytest.approx(expected)


@pytest.mark.parametrize("task", ["pick_up_carrot", "carrot_on_plate"])
def test_in_distribution_rubrics_ignore_the_plan(task):
    # App. C.1 gives these two tasks one rubric for every policy
    for e in (
        ep(task),
        ep(task, contacted={"carrot"}),
        ep(task, contacted={"carrot"}, lifted={"carrot"}, placed_in={"carrot": "yellow plate"}),
    ):
        assert TASKS[task].score(e, plan_text="['Grasp the Banana']") == TASKS[task].score(e)


def test_training_rubric():
    t = get_task("training")
    assert t.score(Episode("training", "put the spoon in the pot", target="spoon", placed_in={"spoon": "pot"})) == 1.0
    assert (
        t.score(Episode("training", "put the spoon in the pot", target="spoon", lifted={"spoon"}, contacted={"spoon"}))
        == 0.5
    )
    assert t.score(Episode("training", "pick up the spoon", target="spoon", lifted={"spoon"})) == 1.0


def test_full_success_flags():
    t = TASKS["eggplant_in_pan_then_fish"]
    assert t.success(ep("e", placed_in={"eggplant": "pan"}, lifted={"fish"}))
    assert not t.success(ep("e", lifted={"fish"}))
    assert TASKS["pick_up_carrot"].success(ep("p", lifted={"carrot"}))
    assert not TASKS["carrot_on_plate"].success(ep("c", lifted={"carrot"}))


def test_decomposition_keywords_follow_app_c3():
    assert mentions("Grasp the AUBERGINE", "eggplant") and mentions("the purple one", "eggplant")
    assert mentions("gajar uthao", "carrot") and mentions("Orange object", "carrot")
    assert not mentions("carrots", "fish") and not mentions("", "pan") and not mentions(None, "pan")
    assert not mentions("panda", "pan")  # whole words


def test_closed_fingers_pressing_on_an_object_do_not_pick_it_up():
    env = KitchenEnv("pick_up_carrot", image_size=16, render=False)
    obs, info = env.reset(seed=1)
    carrot = info["objects"]["carrot"]
    for _ in range(15):  # come down on the carrot with the gripper already closed
        obs, *_, info = env.step([*np.clip(np.r_[carrot[:2], 0.02] - obs["ee_pos"], -0.02, 0.02), 0.0])
    for _ in range(4):
        obs, *_, info = env.step([0, 0, 0.03, 0.0])
    assert "carrot" in env.episode.contacted and info["grasped"] is None
    assert TASKS["pick_up_carrot"].score(env.episode) == 0.5


def test_moving_toward_the_fish_counts_only_after_the_eggplant_is_released():
    env = KitchenEnv("eggplant_in_pan_then_fish", image_size=16, render=False)
    full = run_expert(env, seed=0)
    release = next(e for n, _, e in full.metadata["segments"] if n == "Release the Eggplant")
    env = KitchenEnv("eggplant_in_pan_then_fish", image_size=16, render=False, max_steps=release)
    run_expert(env, seed=0)
    assert env.episode.placed_in == {"eggplant": "pan"} and "fish" not in env.episode.approached
    assert TASKS["eggplant_in_pan_then_fish"].score(env.episode) == pytest.approx(0.4)


def test_the_gymnasium_specs_follow_its_conventions():
    """Each spec's max_episode_steps is the task's own limit, and info['success'] is full success
    (False at reset, True on the step that terminates an expert's episode)."""
    import gymnasium as gym

    from vlm2vla_lab.sim import ENV_IDS, get_task

    for name, env_id in ENV_IDS.items():
        assert gym.spec(env_id).max_episode_steps == get_task(name).max_steps, name
    env = gym.make(ENV_IDS["pick_up_carrot"], image_size=32, render_mode=None)
    _, info = env.reset(seed=0)
    assert info["success"] is False
    traj = run_expert(env.unwrapped, seed=0)
    assert traj.metadata["success"] and env.unwrapped._observe()[1]["success"] is True


def test_every_image_size_default_is_the_cameras():
    """One default image size (sim.IMAGE_SIZE, what the policies see) across the env, the expert's
    demonstrations, the closed loop, the diagnostic, transfer, the recipes and the CLI."""
    import inspect

    import typer

    from vlm2vla_lab import cli
    from vlm2vla_lab.evaluation import closed_loop, diagnose, transfer
    from vlm2vla_lab.sim import IMAGE_SIZE, generate_demonstrations
    from vlm2vla_lab.training import recipes

    assert IMAGE_SIZE == 64
    found = {}
    for module in (closed_loop, diagnose, transfer, recipes):
        for name, fn in vars(module).items():
            if inspect.isfunction(fn) and fn.__module__ == module.__name__:
                p = inspect.signature(fn).parameters.get("image_size")
                if p is not None and p.default is not inspect.Parameter.empty:
                    found[f"{module.__name__}.{name}"] = p.default
    for fn in (KitchenEnv.__init__, make_env, generate_demonstrations):
        found[fn.__qualname__] = inspect.signature(fn).parameters["image_size"].default
    found["PolicyRecipe.image_size"] = recipes.PolicyRecipe.image_size
    for name, command in typer.main.get_command(cli.app).commands.items():
        for param in command.params:
            if param.name == "image_size":
                found[f"vlm2vla-lab {name}"] = param.default
    assert len(found) >= 15 and {k: v for k, v in found.items() if v != IMAGE_SIZE} == {}
