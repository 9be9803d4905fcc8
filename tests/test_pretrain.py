"""Pretraining: batches match the processor, a tiny run learns, interrupted runs resume exactly."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from tiny import TINY_SETTINGS as TINY

from vlm2vla_lab.core.storage import read_jsonl
from vlm2vla_lab.models.loader import chat_prompt, load
from vlm2vla_lab.models.world import corpus_items
from vlm2vla_lab.pretraining.pretrain import PRESETS, QADataset, pretrain, read_metrics


def test_batches_are_what_the_processor_makes():
    from PIL import Image

    model, processor = load("micro")
    items = corpus_items(2, image_size=64)
    data = QADataset(items, processor)
    batch = data.batch([0, 1])
    ref = processor(
        text=[chat_prompt(processor, items[0]["question"], 1)],
        images=[[Image.fromarray(items[0]["image"])]],
        return_tensors="pt",
    )
    n = ref["input_ids"].shape[1]
    assert torch.equal(ref["input_ids"][0], batch["input_ids"][0, :n])
    assert torch.allclose(ref["pixel_values"][0], batch["pixel_values"][0], atol=1e-6)
    assert torch.equal(ref["token_type_ids"][0], batch["token_type_ids"][0, :n])
    target = batch["labels"][0][batch["labels"][0] != -100]
    assert processor.tokenizer.decode(target) == items[0]["answer"] + "<end_of_turn>"  # only the answer is learned


def _cfg(tmp_path, **kw):
    base = dataclasses.replace(PRESETS["quick"], out_root=str(tmp_path), micro=TINY, lr=3e-3, vision_lr=1e-3)
    return dataclasses.replace(base, **kw)


def test_a_tiny_pretraining_learns(tmp_path):
    cfg = _cfg(
        tmp_path, steps=80, n_scenes=40, batch_size=16, eval_every=80, checkpoint_every=80, log_every=10, eval_items=70
    )
    run = pretrain(cfg, seed=0, progress=False)
    train, ev = read_metrics(run)
    assert train.loss.iloc[-1] < 0.5 * train.loss.iloc[0], train.loss.tolist()
    assert ev.accuracy.iloc[0] == 0.0  # an untrained model answers nothing exactly
    assert ev.accuracy.iloc[-1] > 0.1, ev.accuracy.tolist()  # measured: about 0.2 after 80 steps
    assert json.loads((run / "config.json").read_text())["seed"] == 0
    model, processor = load(run / "final")
    assert type(model).__name__ == "Gemma3ForConditionalGeneration"


def test_interrupted_pretraining_resumes_exactly(tmp_path):
    cfg = dict(steps=12, checkpoint_every=4, eval_every=100, log_every=3)
    whole = pretrain(_cfg(tmp_path / "a", **cfg), seed=1, progress=False)
    pieces = _cfg(tmp_path / "b", **cfg)
    pretrain(pieces, seed=1, progress=False, stop_at=6)  # stopped half-way (checkpointed at step 6)
    assert not (tmp_path / "b" / "quick_s1" / "final").exists()
    resumed = pretrain(pieces, seed=1, progress=False)
    a, _ = read_metrics(whole)
    b, _ = read_metrics(resumed)
    assert b.step.tolist() == a.step.tolist() == [3, 6, 9, 12]  # nothing lost, nothing repeated
    assert np.allclose(b.loss, a.loss, rtol=1e-5)  # same batches, optimiser state and schedule
    sa, sb = load(whole / "final")[0].state_dict(), load(resumed / "final")[0].state_dict()
    assert all(torch.allclose(sa[k], sb[k], atol=1e-6) for k in sa)


def test_same_seed_same_run(tmp_path):
    a = pretrain(_cfg(tmp_path / "a", steps=6, eval_every=100, log_every=3), seed=2, progress=False)
    b = pretrain(_cfg(tmp_path / "b", steps=6, eval_every=100, log_every=3), seed=2, progress=False)
    assert read_metrics(a)[0].loss.tolist() == read_metrics(b)[0].loss.tolist()


def test_token_targets_mark_each_visible_object_and_its_colour():
    from vlm2vla_lab.models.world import render_scenes, token_targets
    from vlm2vla_lab.pretraining.pretrain import VisionTargets
    from vlm2vla_lab.sim.env import SEGMENT_CLASSES
    from vlm2vla_lab.sim.scene import COLOUR_RGBA

    n_cls = len(SEGMENT_CLASSES) - 1
    for sc in render_scenes(range(6), 64, labels=True):
        t = token_targets(sc, 4)
        assert t.shape == (16, n_cls + len(COLOUR_RGBA)) and set(np.unique(t)) <= {0.0, 1.0}
        for obj in sc.layout.objects:
            c = SEGMENT_CLASSES.index(obj)
            if (sc.labels == c).sum() >= 8:  # clearly visible
                cells = t[:, c - 1] > 0
                assert cells.any(), obj
                assert t[cells, n_cls + list(COLOUR_RGBA).index(sc.layout.colours[obj])].all()
        assert t[:, SEGMENT_CLASSES.index("gripper") - 1].any()  # the hand is always in view
    with pytest.raises(ValueError, match="labels=True"):
        token_targets(render_scenes([0], 32)[0], 4)
    assert VisionTargets(render_scenes(range(3), 64, labels=True), 4).targets.shape[:2] == (3, 16)


def test_vision_stage_learns_the_dense_targets():
    from vlm2vla_lab.models.micro import MicroConfig, build_micro
    from vlm2vla_lab.models.world import BENCH_SEED_OFFSET, render_scenes
    from vlm2vla_lab.pretraining.pretrain import VisionTargets, pretrain_vision, vision_head, vision_metrics

    _, proc = load("micro-untrained")
    model, _ = build_micro(proc.tokenizer, MicroConfig(**TINY), 0)
    train = VisionTargets(render_scenes(range(80), 64, labels=True), 4)
    held = VisionTargets(render_scenes(range(BENCH_SEED_OFFSET, BENCH_SEED_OFFSET + 30), 64, labels=True), 4)
    torch.manual_seed(0)
    before = vision_metrics(model, vision_head(model), held)
    log = []
    head = pretrain_vision(
        model, train, 150, batch_size=32, lr=3e-3, heldout=held, eval_every=150, log=log.append, progress=False
    )
    after = vision_metrics(model, head, held)
    losses = [r["loss"] for r in log if r["event"] == "vision_train"]
    assert losses[-1] < 0.5 * losses[0], losses
    # the best image-blind predictor: each target's base rate in the training set
    rate = train.targets.reshape(-1, train.targets.shape[-1]).mean(0).clip(1e-6, 1 - 1e-6)
    y = held.targets.reshape(-1, held.targets.shape[-1])
    blind = float(-(y * np.log(rate) + (1 - y) * np.log(1 - rate)).mean())
    assert after["loss"] < 0.9 * blind < before["loss"], (blind, before, after)


def test_fine_targets_say_where_in_the_cell_each_class_is():
    from vlm2vla_lab.models.world import fine_token_targets, render_scenes, token_targets
    from vlm2vla_lab.pretraining.pretrain import VisionTargets
    from vlm2vla_lab.sim.env import SEGMENT_CLASSES

    n_cls = len(SEGMENT_CLASSES) - 1
    scenes = render_scenes(range(4), 64, labels=True)
    for sc in scenes:
        fine = fine_token_targets(sc, 4, 4).reshape(16, 16, n_cls)  # token, sub-cell, class
        coarse = token_targets(sc, 4)[:, :n_cls] > 0
        assert (fine.any(1) <= coarse).all()  # a class is in a sub-cell only where it is in the cell
        g = SEGMENT_CLASSES.index("gripper")
        rows, cols = np.nonzero(sc.labels == g)
        # the gripper's lowest-rightmost pixel block: its token and sub-cell (4 px each) must be on
        r, c = rows[np.argmax(rows * 64 + cols)], cols[np.argmax(rows * 64 + cols)]
        if ((sc.labels[r // 4 * 4 : r // 4 * 4 + 4, c // 4 * 4 : c // 4 * 4 + 4]) == g).sum() >= 2:
            assert fine[(r // 16) * 4 + c // 16, (r % 16 // 4) * 4 + c % 16 // 4, g - 1] == 1
    data = VisionTargets(scenes, 4, sub=4)
    assert data.targets.shape == (4, 16, data.n_coarse + 16 * n_cls)
    assert np.array_equal(data.targets[:, :, : data.n_coarse], VisionTargets(scenes, 4).targets)
    with pytest.raises(ValueError, match="labels=True"):
        fine_token_targets(render_scenes([0], 32)[0], 4, 4)


def test_sincos_positions_start_every_patch_apart():
    from vlm2vla_lab.models.micro import MicroConfig, build_micro
    from vlm2vla_lab.pretraining.pretrain import init_vision_positions, sincos2d_positions

    table = sincos2d_positions(8, 128)
    assert table.shape == (64, 128)
    d = np.linalg.norm(table[:, None] - table[None], axis=2)
    assert d[~np.eye(64, dtype=bool)].min() > 0.5  # no two patches share a position
    # neighbours along a row are closer than patches four columns apart (the table is smooth in x and y)
    assert d[0, 1] < d[0, 4] and d[0, 8] < d[0, 32]
    _, proc = load("micro-untrained")
    model, _ = build_micro(proc.tokenizer, MicroConfig(**TINY), 0)
    weight = model.model.vision_tower.embeddings.position_embedding.weight
    before = weight.detach().clone()
    init_vision_positions(model, "random")
    assert torch.equal(weight, before)
    init_vision_positions(model, "sincos2d")
    side = int(weight.shape[0] ** 0.5)
    assert torch.allclose(weight, torch.from_numpy(sincos2d_positions(side, weight.shape[1]))) and weight.requires_grad
    with pytest.raises(ValueError, match="unknown vision_position_init"):
        init_vision_positions(model, "learned")
    with pytest.raises(ValueError, match="divisible by 4"):
        sincos2d_positions(4, 6)


def test_vision_loss_weighs_coarse_and_fine_targets_apart():
    from vlm2vla_lab.pretraining.pretrain import vision_loss

    bce = torch.nn.functional.binary_cross_entropy_with_logits
    logits, targets = torch.randn(2, 16, 30), (torch.rand(2, 16, 30) > 0.5).float()
    assert torch.allclose(
        vision_loss(logits[..., :10], targets[..., :10], 10), bce(logits[..., :10], targets[..., :10])
    )
    assert torch.allclose(
        vision_loss(logits, targets, 10),
        bce(logits[..., :10], targets[..., :10]) + bce(logits[..., 10:], targets[..., 10:]),
    )


def test_curriculum_pools_sample_only_the_phase_families():
    from vlm2vla_lab.pretraining.pretrain import phase_pools

    _, processor = load("micro-untrained")
    data = QADataset(corpus_items(30, image_size=16), processor)
    cfg = dataclasses.replace(
        PRESETS["quick"], phases=((10, ("presence",)), (20, ("presence", "left_of"))), family_weights={"presence": 3.0}
    )
    pools = phase_pools(cfg, data)
    assert [u for u, _ in pools] == [10, 20, float("inf")]
    fam = np.array(data.family)
    assert set(fam[pools[0][1][0]]) == {"presence"} and set(fam[pools[1][1][0]]) == {"presence", "left_of"}
    idx, p = pools[2][1]
    assert (
        len(idx) == len(data)
        and np.isclose(p.sum(), 1)
        and np.isclose(p[fam == "presence"][0], 3 * p[fam != "presence"][0])
    )
    with pytest.raises(ValueError, match="no pretraining items"):
        phase_pools(dataclasses.replace(cfg, phases=((5, ("colour_of_the_sky",)),)), data)


def test_staged_pretraining_logs_stage_one_and_resumes_exactly(tmp_path):
    cfg = dict(
        steps=8,
        checkpoint_every=4,
        eval_every=100,
        log_every=4,
        vision_steps=4,
        vision_batch_size=8,
        phases=((4, ("presence",)),),
        freeze_vision_steps=8,
    )
    whole = pretrain(_cfg(tmp_path / "a", **cfg), seed=3, progress=False)
    pieces = _cfg(tmp_path / "b", **cfg)
    pretrain(pieces, seed=3, progress=False, stop_at=4)
    resumed = pretrain(pieces, seed=3, progress=False)
    events = [json.loads(line)["event"] for line in (whole / "metrics.jsonl").read_text().splitlines()]
    assert "vision_eval" in events and events.index("vision_eval") < events.index("train")
    assert (whole / "vision_stage.pt").exists()
    a, b = read_metrics(whole)[0], read_metrics(resumed)[0]
    assert np.allclose(a.loss, b.loss, rtol=1e-5) and a.vision_frozen.all()


def test_stage_one_on_its_own_continuous_scenes_with_fine_targets(tmp_path):
    from vlm2vla_lab.pretraining.pretrain import sincos2d_positions

    cfg = dict(
        steps=4,
        checkpoint_every=4,
        eval_every=100,
        log_every=4,
        vision_steps=3,
        vision_batch_size=4,
        freeze_vision_steps=4,
        vision_position_init="sincos2d",
        vision_sub_cells=4,
        vision_scenes=12,
        vision_jitter=0.05,
    )
    run = pretrain(_cfg(tmp_path, **cfg), seed=1, progress=False)
    state = torch.load(run / "vision_stage.pt", weights_only=False)
    pos = state["model"]["model.vision_tower.embeddings.position_embedding.weight"]
    start = torch.from_numpy(sincos2d_positions(int(pos.shape[0] ** 0.5), pos.shape[1]))
    assert 0 < float((pos - start).abs().max()) < 0.1  # started from the table, then trained a little
    from vlm2vla_lab.sim.env import SEGMENT_CLASSES
    from vlm2vla_lab.sim.scene import COLOUR_RGBA

    n_coarse = len(SEGMENT_CLASSES) - 1 + len(COLOUR_RGBA)
    assert state["head"]["weight"].shape[0] == n_coarse + 16 * (
        len(SEGMENT_CLASSES) - 1
    )  # the head predicts the fine targets too
    assert (run / "final" / "config.json").exists()


def test_question_scenes_keep_their_cells_and_vision_scenes_cover_the_counter():
    from vlm2vla_lab.models.world import RandomScene

    def offsets(jitter):
        task, rng, out = RandomScene(jitter), np.random.default_rng(0), []
        for t in range(300):
            lay = task.sample(rng, t).layout
            above = [(cx + 0.09, cy) for cx, cy in lay.cards.values()]  # an object may lie above a card, off the cells
            for x, y in lay.objects.values():
                if any(abs(x - ax) < 1e-3 and abs(y - ay) < 1e-3 for ax, ay in above):
                    continue
                out.append((abs(x - round((x - 0.27) / 0.1) * 0.1 - 0.27), abs(y - round(y / 0.1) * 0.1)))
        return np.array(out)

    assert offsets(0.012).max() <= 0.0121
    wide = offsets(0.05)
    assert (
        0.0121 < wide.max() <= 0.0501 and np.mean(wide > 0.025) > 0.3
    )  # anywhere between the cells, not only near them
    # the default reproduces the question scenes exactly (MiniBench is generated from them)
    a, b = RandomScene().sample(np.random.default_rng(5), 0), RandomScene(0.012).sample(np.random.default_rng(5), 0)
    assert a.layout == b.layout


def test_scenes_near_an_object_hold_the_gripper_low_beside_one_and_leave_the_rest_unchanged():
    from vlm2vla_lab.models.world import RandomScene, position_targets, render_scenes

    box = RandomScene.WORKSPACE_BOX

    def layouts(near, n=400):
        task, rng = RandomScene(0.05, box, near), np.random.default_rng(0)
        return [task.sample(rng, t).layout for t in range(n)]

    plain, half, every = layouts(0.0), layouts(0.5), layouts(1.0)
    # the objects, cards and colours are drawn first, so each scene keeps them; only the gripper moves
    assert all(a.objects == b.objects and a.cards == b.cards for a, b in zip(plain[:1], every[:1]))
    assert plain == layouts(0.0) and plain[0] == RandomScene(0.05, box).sample(np.random.default_rng(0), 0).layout

    def beside(lay):  # within the near disc of an object, low over the counter
        ee = np.array(lay.ee_start)
        d = min(np.hypot(ee[0] - x, ee[1] - y) for x, y in lay.objects.values())
        return d <= RandomScene.NEAR_RADIUS + 1e-9 and RandomScene.NEAR_HEIGHT[0] <= ee[2] <= RandomScene.NEAR_HEIGHT[1]

    assert all(beside(lay) for lay in every)
    assert np.mean([beside(lay) for lay in plain]) < 0.2  # anywhere in the reach: seldom beside an object
    assert 0.4 < np.mean([beside(lay) for lay in half]) < 0.7
    with pytest.raises(ValueError, match="share of scenes"):
        RandomScene(near=1.5)
    # rendered, a scene near an object records where the objects and the gripper settled: the targets are true
    from vlm2vla_lab.sim.env import KitchenEnv

    env = KitchenEnv(RandomScene(0.05, box, 1.0), image_size=16)
    for sc in render_scenes(range(6), 16, jitter=0.05, ee_box=box, near=1.0):
        obs, info = env.reset(seed=sc.seed)
        pos, present = position_targets(sc)
        assert np.allclose(pos[-1], np.asarray(obs["ee_pos"]) * 100, atol=0.01)
        for name, xy in sc.layout.objects.items():
            assert np.allclose(xy, info["objects"][name][:2], atol=1e-4)
    env.close()


def test_reach_preset_is_the_grasp_recipe_with_half_its_stage_one_scenes_near_an_object():
    grasp, reach = PRESETS["grasp"], PRESETS["reach"]
    changed = {k for k in dataclasses.asdict(grasp) if getattr(grasp, k) != getattr(reach, k)}
    assert changed == {"name", "vision_near"} and reach.vision_near == 0.5 and grasp.vision_near == 0.0
    # the next base: the same recipe with the stage 1 that passed gate 4 (three times the steps on
    # twice the scenes)
    long = PRESETS["reach_long"]
    changed = {k for k in dataclasses.asdict(reach) if getattr(reach, k) != getattr(long, k)}
    assert changed == {"name", "vision_steps", "vision_scenes"}
    assert (long.vision_steps, long.vision_scenes) == (3 * reach.vision_steps, 2 * reach.vision_scenes)


def test_tune_steps_extend_a_finished_run_with_the_tower_training(tmp_path):
    import dataclasses

    cfg = dict(steps=6, checkpoint_every=3, eval_every=100, log_every=3, freeze_vision_steps=6)
    whole = pretrain(_cfg(tmp_path / "a", **cfg, tune_steps=3), seed=4, progress=False)
    first = _cfg(tmp_path / "b", **cfg)
    pretrain(first, seed=4, progress=False)  # a finished 6-step run ...
    extended = pretrain(dataclasses.replace(first, tune_steps=3), seed=4, progress=False)  # ... continued by stage 3
    a, b = read_metrics(whole)[0], read_metrics(extended)[0]
    assert a.step.tolist() == b.step.tolist() == [3, 6, 9] and np.allclose(a.loss, b.loss, rtol=1e-5)
    assert a.vision_frozen.tolist() == [True, True, False]
    assert np.allclose(a.lr.iloc[-1], 0.1 * first.lr)  # stage 3 runs at the schedule's final rate


def test_extra_text_items_never_hold_a_minibench_number_question():
    from vlm2vla_lab.models.world import SKILL_FAMILIES, render_scenes, text_items
    from vlm2vla_lab.pretraining.minibench import load_benchmark
    from vlm2vla_lab.pretraining.pretrain import pretraining_items

    bench = load_benchmark()
    held_out = {q for q, f in zip(bench["question"], bench["family"]) if f in SKILL_FAMILIES}
    assert len(held_out) >= 20
    scenes = render_scenes(range(40), 16)
    extra = text_items(3000, scenes, seed=1)
    assert len(extra) == 3000 and {it["family"] for it in extra} == {
        "larger",
        "magnitude",
        "direction",
        "name",
        "instruction",
    }
    assert any(it["question"] in held_out for it in extra)  # without the filter the pool does hit the benchmark
    clean = text_items(3000, scenes, seed=1, exclude=held_out)
    assert len(clean) == 3000 and not any(it["question"] in held_out for it in clean)
    assert [it["question"] for it in clean] == [
        it["question"] for it in text_items(3000, scenes, seed=1, exclude=held_out)
    ]
    assert clean[41]["scene_seed"] == 1 and clean[41]["image"] is scenes[1].image
    cfg = dataclasses.replace(PRESETS["quick"], n_scenes=40, text_items=500)
    items = pretraining_items(cfg, scenes, 16)
    plain = corpus_items(40, image_size=16, scenes=scenes)
    assert (
        len(items)
        == len([it for it in plain if it["question"] not in held_out or it["family"] not in SKILL_FAMILIES]) + 500
    )
    assert not any(it["family"] in SKILL_FAMILIES and it["question"] in held_out for it in items)
    with pytest.raises(ValueError, match="at least one scene"):
        text_items(5, [])


def test_localise_preset_is_the_shipped_recipe_with_the_probed_tower():
    from vlm2vla_lab.models.micro import MicroConfig, build_micro
    from vlm2vla_lab.pretraining.pretrain import init_vision_positions

    paper, loc = PRESETS["paper"], PRESETS["localise"]
    changed = {k for k in dataclasses.asdict(paper) if getattr(paper, k) != getattr(loc, k)}
    assert changed == {"name", "micro", "vision_position_init", "vision_sub_cells", "vision_scenes", "vision_jitter"}
    _, proc = load("micro-untrained")
    model, _ = build_micro(proc.tokenizer, MicroConfig(**loc.micro), 0)
    assert model.model.vision_tower.embeddings.position_embedding.weight.shape[0] == 256
    init_vision_positions(model, loc.vision_position_init)
    with torch.no_grad():
        tokens = model.model.get_image_features(torch.zeros(1, 3, 64, 64)).pooler_output
    assert tokens.shape[1] == model.config.mm_tokens_per_image == 16


def test_pool_preset_is_the_stem_recipe_with_the_searched_tower():
    from vlm2vla_lab.models.micro import MicroConfig, build_micro

    stem, pool = PRESETS["stem"], PRESETS["pool"]
    changed = {k for k in dataclasses.asdict(stem) if getattr(stem, k) != getattr(pool, k)}
    assert changed == {"name", "micro"}
    assert {k: v for k, v in pool.micro.items() if stem.micro.get(k) != v} == {
        "stem_downsample": "maxpool",
        "projector_init_std": 128**-0.5,
    }
    _, proc = load("micro-untrained")
    model, _ = build_micro(proc.tokenizer, MicroConfig(**pool.micro), 0)
    assert float(model.model.multi_modal_projector.mm_input_projection_weight.abs().mean()) > 0.05


def test_the_cli_offers_every_pretraining_preset():
    from vlm2vla_lab.cli import PRETRAIN_PRESETS

    assert set(PRETRAIN_PRESETS) == set(PRESETS)  # the CLI keeps its list static so that --help stays fast


def test_position_targets_say_where_each_object_and_the_gripper_are():
    from vlm2vla_lab.models.world import POSITION_TARGETS, RandomScene, position_targets, render_scenes

    scenes = render_scenes(range(10), 16, ee_box=RandomScene.WORKSPACE_BOX)
    for sc in scenes:
        pos, present = position_targets(sc)
        assert pos.shape == (len(POSITION_TARGETS), 3) and present[-1]
        assert set(np.array(POSITION_TARGETS)[present][:-1]) == set(sc.layout.objects)
        for name, (x, y) in sc.layout.objects.items():
            assert np.allclose(pos[POSITION_TARGETS.index(name), :2], (x * 100, y * 100), atol=1e-4)
        assert np.allclose(pos[-1], np.array(sc.layout.ee_start) * 100, atol=1e-4)
        assert not pos[~present].any()
    # the workspace box reaches down to the counter, the question scenes' box does not
    low = [sc.layout.ee_start[2] for sc in render_scenes(range(40), 16, ee_box=RandomScene.WORKSPACE_BOX)]
    assert min(low) < 0.05 <= min(sc.layout.ee_start[2] for sc in render_scenes(range(40), 16))


def test_stage_one_with_position_targets_learns_where_things_are():
    from vlm2vla_lab.models.micro import MicroConfig, build_micro
    from vlm2vla_lab.models.world import BENCH_SEED_OFFSET, RandomScene, render_scenes
    from vlm2vla_lab.pretraining.pretrain import VisionTargets, position_metrics, pretrain_vision

    _, proc = load("micro-untrained")
    model, _ = build_micro(proc.tokenizer, MicroConfig(**TINY, stem_channels=(8, 16, 32)), 0)
    box = RandomScene.WORKSPACE_BOX
    train = VisionTargets(render_scenes(range(300), 64, labels=True, jitter=0.05, ee_box=box), 4, positions=True)
    held = VisionTargets(
        render_scenes(range(BENCH_SEED_OFFSET, BENCH_SEED_OFFSET + 40), 64, labels=True, jitter=0.05, ee_box=box),
        4,
        positions=True,
    )
    torch.manual_seed(0)
    log = []
    head, pos_head = pretrain_vision(
        model, train, 300, 32, 3e-3, heldout=held, eval_every=300, log=log.append, progress=False, position_weight=1.0
    )
    after = position_metrics(model, pos_head, held)
    # always answering the training mean
    g = np.linalg.norm(held.positions[:, -1] - train.positions[:, -1].mean(0), axis=1).mean()
    assert after["gripper_cm"] < 0.85 * g, (after, g)  # 0.77 when written
    assert {"carrot_cm", "gripper_cm"} <= set(log[-1])
    without = VisionTargets(render_scenes(range(3), 64, labels=True), 4)
    with pytest.raises(ValueError, match="positions=True"):
        pretrain_vision(model, without, 1, position_weight=1.0, progress=False)


def test_stem_preset_is_the_shipped_recipe_with_the_localising_tower_and_data():
    from vlm2vla_lab.models.micro import MicroConfig, build_micro

    paper, stem = PRESETS["paper"], PRESETS["stem"]
    changed = {k for k in dataclasses.asdict(paper) if getattr(paper, k) != getattr(stem, k)}
    assert changed == {
        "name",
        "micro",
        "vision_position_init",
        "vision_scenes",
        "vision_jitter",
        "vision_position_weight",
        "vision_stage_lr",
        "pointing",
        "web_items",
    }
    _, proc = load("micro-untrained")
    model, _ = build_micro(proc.tokenizer, MicroConfig(**stem.micro), 0)
    with torch.no_grad():
        tokens = model.model.get_image_features(torch.zeros(1, 3, 64, 64)).pooler_output
    assert tokens.shape[1] == model.config.mm_tokens_per_image == 16


def test_stage_one_cut_off_goes_on_from_its_checkpoint(tmp_path):
    from vlm2vla_lab.models.micro import MicroConfig, build_micro
    from vlm2vla_lab.models.world import RandomScene, render_scenes
    from vlm2vla_lab.pretraining.pretrain import VisionTargets, pretrain_vision

    _, proc = load("micro-untrained")
    box = RandomScene.WORKSPACE_BOX
    train = VisionTargets(render_scenes(range(24), 64, labels=True, ee_box=box), 4, positions=True)

    def run(stop_at=None, ckpt=None):
        torch.manual_seed(0)
        model, _ = build_micro(proc.tokenizer, MicroConfig(**TINY, stem_channels=(8, 16, 32)), 0)
        kw = dict(batch_size=8, lr=3e-3, progress=False, position_weight=1.0, checkpoint=ckpt, checkpoint_every=3)
        return model, pretrain_vision(model, train, 8, stop_at=stop_at, **kw)

    whole, (head, pos_head) = run()
    ckpt = tmp_path / "stage1.pt"
    _, cut = run(stop_at=5, ckpt=ckpt)
    assert cut is None and torch.load(ckpt, weights_only=False)["step"] == 5
    resumed, (head2, pos_head2) = run(ckpt=ckpt)  # a fresh model, as after a kill: it loads the checkpoint
    for a, b in [(whole, resumed), (head, head2), (pos_head, pos_head2)]:
        sa, sb = a.state_dict(), b.state_dict()
        assert all(torch.allclose(sa[k], sb[k], atol=1e-6) for k in sa)
    fresh, _ = run(stop_at=0)
    assert not torch.allclose(  # the tower did train: the comparison above can fail
        fresh.state_dict()["model.multi_modal_projector.mm_input_projection_weight"],
        whole.state_dict()["model.multi_modal_projector.mm_input_projection_weight"],
    )


def test_a_run_cut_off_in_stage_one_resumes_it_and_logs_each_step_once(tmp_path):
    from vlm2vla_lab.pretraining.pretrain import VISION_CHECKPOINT, initial_model, pretrain_config, vision_stage

    cfg = _cfg(
        tmp_path / "run",
        steps=2,
        checkpoint_every=2,
        eval_every=100,
        log_every=2,
        vision_steps=4,
        vision_batch_size=4,
        vision_scenes=12,
        freeze_vision_steps=2,
    )
    cfg = pretrain_config(cfg)
    out = tmp_path / "run" / "piece"
    out.mkdir(parents=True)

    model, _ = initial_model(cfg, 0)
    assert vision_stage(cfg, model, None, 0, out, progress=False, stop_at=2) is False
    assert (out / VISION_CHECKPOINT).exists() and not (out / "vision_stage.pt").exists()
    # a kill after step 2 logged more than the checkpoint holds: those lines are dropped and logged again
    with open(out / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"event": "vision_train", "step": 3, "loss": 9.0}) + "\n")
    model, _ = initial_model(cfg, 0)
    assert vision_stage(cfg, model, None, 0, out, progress=False) is True
    assert (out / "vision_stage.pt").exists() and not (out / VISION_CHECKPOINT).exists()
    evals = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in evals if r["event"] == "vision_eval"]
    assert steps == [1, 2, 3, 4] and 9.0 not in [r.get("loss") for r in evals]


def test_grasp_preset_is_the_pool_recipe_with_pytorchs_stem_init_and_a_longer_stage_one():
    pool, grasp = PRESETS["pool"], PRESETS["grasp"]
    changed = {k for k in dataclasses.asdict(pool) if getattr(pool, k) != getattr(grasp, k)}
    assert changed == {"name", "micro", "vision_steps"} and grasp.vision_steps == 5000
    assert {k: v for k, v in grasp.micro.items() if pool.micro.get(k) != v} == {"stem_init": "pytorch"}


def test_a_run_started_from_a_finished_stage_one_goes_on_as_if_it_had_run_it(tmp_path):
    """pretrain(stage1=...) takes a finished stage 1 of the same settings (its name aside) instead of
    repeating it: the language stage then gives the same losses as the run that made it; a stage 1
    of other settings, or one not finished, is refused before anything is written."""
    from vlm2vla_lab.core.errors import SettingsMismatch, UserInputError

    cfg = dict(steps=4, checkpoint_every=4, eval_every=100, log_every=2, vision_steps=4, vision_batch_size=8)
    whole = pretrain(_cfg(tmp_path / "a", **cfg), seed=3, progress=False)
    started = pretrain(_cfg(tmp_path / "b", name="renamed", **cfg), seed=3, progress=False, stage1=whole)
    a, b = read_metrics(whole)[0], read_metrics(started)[0]
    assert np.allclose(a.loss, b.loss, rtol=1e-5) and a.step.tolist() == b.step.tolist()
    vision = [r for r in read_jsonl(started / "metrics.jsonl") if r["event"].startswith("vision_")]
    assert vision == [r for r in read_jsonl(whole / "metrics.jsonl") if r["event"].startswith("vision_")]
    with pytest.raises(SettingsMismatch, match="vision_steps"):
        pretrain(_cfg(tmp_path / "c", **{**cfg, "vision_steps": 6}), seed=3, progress=False, stage1=whole)
    with pytest.raises(SettingsMismatch, match="seed"):
        pretrain(_cfg(tmp_path / "d", **cfg), seed=4, progress=False, stage1=whole)
    with pytest.raises(UserInputError, match="not a finished stage-1 run"):
        pretrain(_cfg(tmp_path / "e", **cfg), seed=3, progress=False, stage1=tmp_path / "a")
    assert not (tmp_path / "c" / "quick_s3" / "vision_stage.pt").exists()
