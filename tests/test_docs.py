"""The README and the guides in docs/ say what the code does: their examples run and their commands parse."""

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _code_blocks(text: str, lang: str | None = None) -> list[str]:
    return [body for tag, body in re.findall(r"```(\w*)\n(.*?)```", text, re.S) if lang is None or tag == lang]


def _documented_commands() -> list[tuple[str, str]]:
    """Every ``vlm2vla-lab ...`` or ``-m vlm2vla_lab.cli ...`` line in a code block (continuations
    joined), and every inline ```vlm2vla-lab ...``` in the README, the guides and the notebooks'
    text (an example ending in '...' is left out)."""
    import json

    texts = [(path.name, path.read_text()) for path in DOCS]
    for nb in sorted((ROOT / "notebooks").glob("[0-9][0-9]*.ipynb")):
        cells = json.loads(nb.read_text())["cells"]
        texts.append((nb.name, "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")))
    found = []
    for where, text in texts:
        for block in _code_blocks(text):
            for line in block.replace("\\\n", " ").splitlines():
                line = line.split("  #", 1)[0].strip()
                m = re.search(r"(?:^vlm2vla-lab|-m vlm2vla_lab\.cli)\s+(.*)$", line)
                if m:
                    found.append((where, m.group(1)))
        prose = re.sub(r"```.*?```", "", text, flags=re.S)
        for args in re.findall(r"`vlm2vla-lab ([^`]+)`", prose):
            if not args.rstrip().endswith("..."):
                found.append((where, args))
    return found


def test_the_docs_name_commands_at_all():
    names = {args.split()[0] for _, args in _documented_commands()}
    assert {"demos", "samples", "relabel", "sft", "finetune", "figures"} <= names


@pytest.mark.parametrize("where, args", _documented_commands())
def test_every_documented_command_parses_against_the_cli(where, args):
    """Each documented subcommand exists and takes the options and arguments written (parsed, not run)."""
    import typer

    from vlm2vla_lab.cli import app

    group = typer.main.get_command(app)
    words = shlex.split(args)
    command = group.commands.get(words[0])
    assert command is not None, (
        f"{where}: `vlm2vla-lab {words[0]}` is not a subcommand (there are {sorted(group.commands)})"
    )
    if len(words) == 1:  # the subcommand named in prose (`vlm2vla-lab ladder`): that it exists is the claim
        return
    try:
        command.make_context(words[0], words[1:])
    except (
        Exception
    ) as exc:  # click's UsageError (typer vendors click): an unknown option, a missing argument, a bad value
        message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
        pytest.fail(f"{where}: `vlm2vla-lab {args}` does not parse: {message}")


def test_the_command_check_fails_on_a_misspelt_option_or_a_missing_argument():
    for bad in ("finetune dlan/ --methd lora", "relabel only_one_argument", "plot figures", "plot"):
        with pytest.raises((pytest.fail.Exception, AssertionError)):
            test_every_documented_command_parses_against_the_cli("here", bad)


def test_the_readme_python_example_gives_what_its_comments_say():
    block = next(b for b in _code_blocks((ROOT / "README.md").read_text(), "python") if "PEPPER_RAW" in b)
    lines = block.splitlines()
    env: dict = {}
    checked = 0
    for i, line in enumerate(lines):
        if line.startswith("# '"):  # the value of the line above
            expected = line[2:].strip().strip("'")
            target = lines[i - 1].split("=")[0].strip()
            assert str(env[target]) == expected
            checked += 1
        elif "  # '" in line:  # an expression and the start of its value
            expr, comment = line.split("  # ", 1)
            value = eval(expr.strip(), env)
            prefix = comment.strip().strip("'").removesuffix("...").rstrip(", ")
            assert str(value).startswith(prefix), (str(value)[:80], prefix)
            checked += 1
        else:
            exec(line, env)
    assert checked == 2


def test_the_retention_table_recipe_of_real_vqa_md_runs_on_the_paper_table():
    import pandas as pd

    from vlm2vla_lab.evaluation.vqa import retention_table

    guide = (ROOT / "docs" / "real_vqa.md").read_text()
    assert 'retention_table(scores, base="Gemma-3-12B-IT")' in guide and 'index_col="model"' in guide
    scores = pd.read_csv(ROOT / "data_samples" / "paper_table1.csv", index_col="model")
    table = retention_table(scores, base="Gemma-3-12B-IT")  # with its 'params' column, as the guide says
    assert table.dropped == ["params"] and "MMMU" in table.scores.columns and len(table.scores.columns) == 12
    markdown = table.to_markdown()
    assert "VLM2VLA" in markdown and "**" in markdown
    benchmarks = [c for c in scores.columns if c != "params"]
    by_hand = (scores.loc["VLM2VLA", benchmarks] / scores.loc["Gemma-3-12B-IT", benchmarks]).min()
    assert table.min_retention("VLM2VLA") == pytest.approx(by_hand) == pytest.approx(0.852, abs=5e-4)


def test_the_bridge_readers_of_real_data_md_expand_the_home_folder(tmp_path, monkeypatch, small_trajectories):
    """docs/real_data.md writes ``bridge_folders("~/data/bridge_raw")``: '~' must mean the home folder."""
    from vlm2vla_lab.data.trajectories import bridge_folders, read_bridge_trajectory, write_bridge_trajectory

    monkeypatch.setenv("HOME", str(tmp_path))
    write_bridge_trajectory(small_trajectories[0], tmp_path / "data" / "bridge_raw" / "t0")
    folders = bridge_folders("~/data/bridge_raw")
    assert [f.trajectory_id for f in folders] == ["t0"]
    traj = folders[0].load()
    assert traj.instruction == small_trajectories[0].instruction
    assert read_bridge_trajectory("~/data/bridge_raw/t0").num_steps == small_trajectories[0].num_steps
    with pytest.raises(FileNotFoundError, match="not a folder"):
        bridge_folders("~/data/bridge_raw_typo")


def test_every_committed_data_file_belongs_to_a_figure_or_a_listed_table():
    page = (ROOT / "docs" / "results.md").read_text()
    images = set(re.findall(r'<img src="\.\./figures/([^".]+)\.\w+"', page))
    listed = set(
        re.findall(r"`([\w.]+\.(?:csv|json|jsonl))`", page.split("## Figure gallery", 1)[1].split("\n## ", 1)[0])
    )
    for path in sorted((ROOT / "figures" / "data").iterdir()):
        assert path.stem in images or path.name in listed, (
            f"figures/data/{path.name}: neither beside a gallery image nor in the list of tables of docs/results.md"
        )
    for name in listed:
        assert (ROOT / "figures" / "data" / name).exists(), (
            f"docs/results.md lists {name}, which figures/data/ does not hold"
        )
    for stem in images:
        assert any((ROOT / "figures" / "data" / f"{stem}{ext}").exists() for ext in (".csv", ".json")), (
            f"{stem}: no data file beside it"
        )


def test_a_score_column_with_text_in_it_is_named_not_dropped():
    import pandas as pd

    from vlm2vla_lab.evaluation.vqa import retention_table

    scores = pd.DataFrame({"MMMU": [50.0, "45,2"], "params": ["4b", "4b"]}, index=["base", "vla"])
    with pytest.raises(ValueError, match=r"'MMMU' mixes numbers and text: \{'vla': '45,2'\}"):
        retention_table(scores, base="base")


def test_the_readme_is_a_front_door():
    """About 150 lines: the idea, the pipeline, the two commands, the reading order, the results, the
    module map and the guides; the timings, the results in depth and the history live in docs/."""
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) < 170
    headings = re.findall(r"^## (.+)$", readme, re.M)
    assert headings[:5] == ["Quick start", "Reading order", "Results", "The library", "Guides"]
    for stage in ("core", "data", "sim", "models", "training", "policy", "evaluation", "teaching"):
        assert f"| `{stage}` |" in readme  # the module map names every stage
    for module in ("sim.expert", "data.relabel", "data.sft", "training.finetune", "policy.policies", "models.world"):
        assert module in readme  # the pipeline diagram names the module of each box


def test_the_readme_results_are_the_committed_suite():
    """The README's table is ``tables.headline_table`` of the figures' data, row for row."""
    import pandas as pd

    from vlm2vla_lab.evaluation.tables import headline_table

    readme = (ROOT / "README.md").read_text()
    block = readme.split("## Results", 1)[1].split("\n\n| policy", 1)[1]
    lines = ("| policy" + block).split("\n\n", 1)[0].strip().splitlines()
    shown = [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    data = ROOT / "figures" / "data"
    points = pd.read_csv(data / "05_retention_vs_success.csv")
    table = headline_table(pd.read_csv(data / "fig6_success_rates.csv"), points, policies=[r[0] for r in shown])
    assert shown == table.astype(str).values.tolist()
    assert set(points.policy) <= {r[0] for r in shown}  # every policy with a retention is in the table
    assert {"expert", "random"} <= {r[0] for r in shown}


def _links(text: str) -> list[str]:
    found = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text) + re.findall(r'(?:src|href)="([^"#]+)"', text)
    return [f for f in found if not re.match(r"\w+://|mailto:", f)]


@pytest.mark.parametrize("page", DOCS, ids=lambda p: p.name)
def test_every_link_of_the_docs_points_to_a_file_in_the_repository(page):
    missing = [f for f in _links(page.read_text()) if not (page.parent / f).exists()]
    assert missing == []


def test_the_docs_refer_to_no_file_outside_the_repository_and_to_no_issue():
    texts = {p.name: p.read_text() for p in DOCS}
    for name, text in texts.items():
        assert "DESIGN.md" not in text, name
        assert not re.search(r"\bissues?\b", text, re.I), (name, re.search(r".{40}\bissues?\b.{40}", text, re.I | re.S))


@pytest.mark.parametrize("page", DOCS, ids=lambda p: p.name)
def test_every_module_the_docs_name_exists(page):
    """``vlm2vla_lab.a.b`` in any guide is a module of the package, or a name defined in one."""
    from test_architecture import resolves

    names = sorted(set(re.findall(r"vlm2vla_lab(?:\.\w+)+(?![\w<])", page.read_text())))
    assert [n for n in names if not resolves(n)] == []


def test_the_vision_page_reads_its_numbers_from_the_committed_rows():
    """docs/vision.md's headline numbers are those of figures/data's sweep, search and gate rows."""
    import pandas as pd

    page = (ROOT / "docs" / "vision.md").read_text()
    data = ROOT / "figures" / "data"
    sweep = pd.read_csv(data / "vision_rendering_sweep.csv")
    approach = (
        sweep[(sweep["approach"] == 0.5) & (sweep["image_size"] == 64)].groupby("rendering")["near_error_cm"].mean()
    )
    assert approach.idxmin() == "classic"  # the rule keeps today's rendering
    assert f"**{approach['classic']:.2f}**" in page and f"| {approach['shadows']:.2f} (" in page
    from vlm2vla_lab.pretraining.tower_search import search_summary

    search = pd.read_csv(data / "vision_tower_search.csv")
    walk = search[(search["rendering"] == "shadows") & (search["approach"] == 0.0)]
    stem = walk[walk["tower"] == "stem 32-64-128, 2 layers"]
    learned = stem[stem["error_cm"] < 15]["near_error_cm"]
    assert f"{learned.mean():.2f} ({len(learned)} of {len(stem)} runs learned)" in page
    cnn = walk[(walk["tower"] == "pixel CNN") & (walk["probe_seed"] == 7000)]["near_error_cm"].iloc[0]
    ratio = stem[stem["probe_seed"] == 7000]["near_error_cm"].mean() / cnn
    assert f"{ratio:.1f} times" in page and ratio > 1.25  # the stride-2 stem missed gate 2
    # the searched tower on the approach states, with classic frames: the summary's ratio is on the page
    approach = search[(search["rendering"] == "classic") & (search["approach"] == 0.5)]
    summary = search_summary(approach).set_index("tower")
    best = summary.loc["max-pool stem 32-64-128, 2 layers, projector init"]
    assert best["runs"] >= 6 and set(approach["probe_seed"]) == {7000, 200000}
    assert f"**{best['near_error_cm']:.2f}** ({best['near_error_sd']:.2f})" in page
    assert f"{best['ratio_to_cnn']:.2f} times the CNN's" in page
    assert bool(best["passes"]) == (best["ratio_to_cnn"] <= 1.25)
    gate = pd.read_csv(data / "vision_stage1_gate.csv")
    gate["fit_episodes"] = gate["fit_episodes"].fillna(0).astype(int)  # rows from before the option: 0
    towers = gate[gate["tower"] != "shipped base"]
    both = towers.groupby(["tower", "approach", "fit_episodes"])["passes"].agg(["all", "size"])
    held = both[both["all"] & (both["size"] >= 2)].reset_index()
    # gate 4 asks for both seeds on both state sets: only the 15,000-step stage 1 with the reader
    # fitted on 4,500 more episodes has that, and the page says so with its four cells
    pairs = held.groupby(["tower", "fit_episodes"])["approach"].nunique()
    assert list(pairs[pairs == 2].index) == [("micro_base_reach_v15000x48000", 4500)]
    assert "**Gate 4 holds, in all four of its cells, with stage 1 for 15,000 steps.**" in page
    from vlm2vla_lab.pretraining.pretrain import PRESETS

    nxt = PRESETS["reach_long"]  # the next base is the recipe whose stage 1 passed
    assert f"micro_base_reach_v{nxt.vision_steps}x{nxt.vision_scenes}" == pairs[pairs == 2].index[0][0]
    text = " ".join(page.split())
    longer = towers[(towers["tower"] == "micro_base_reach_v15000x48000") & (towers["fit_episodes"] == 4500)]
    assert len(longer) == 4 and (longer["n_fit"] == 21420).all() and longer["passes"].astype(bool).all()
    for approach, states in ((0.5, "on approach states"), (0.0, "on the plain walk")):
        cells = longer[longer["approach"] == approach].sort_values("seed")
        near = " and ".join(f"{v:.2f}" for v in cells["near_error_cm"])
        within = " and ".join(f"{v:.0%}" for v in cells["near_within_capture"])
        assert f"{near} cm near the goal {states} ({within} within" in text or (
            f"{near} cm on the plain walk ({within})" in text
        ), (near, within)
    # the 10,000-step stage 1 missed by one cell, and the page names it
    gated = towers[(towers["tower"] == "micro_base_reach_v10000x48000") & (towers["fit_episodes"] == 4500)]
    missed = gated[~gated["passes"].astype(bool)]
    assert len(gated) == 4 and len(missed) == 1
    assert (
        f"missed by {missed.iloc[0]['near_error_cm'] - 2.0:.2f} cm in one cell" in text
        and f"approach states, {missed.iloc[0]['near_error_cm']:.2f} cm" in text
    )
    for _, row in gate.iterrows():  # every stage-1 row, and the shipped base's, is in section 3's tables
        cell = f"{row['error_cm']:.2f} / {row['near_error_cm']:.2f} / {row['near_within_capture']:.2f}"
        assert cell in page.replace("**", ""), cell
    assert "reader fitted on 21,420 states" in text and (gated["n_fit"] == 21420).all()
    fewer = towers[(towers["tower"] == "micro_base_reach_v10000x48000") & (towers["fit_episodes"] == 0)]
    fewer = fewer.groupby("approach")["near_error_cm"].mean()
    assert f"same reader missed even the 10,000-step tokens ({fewer[0.5]:.2f} and {fewer[0.0]:.2f} cm)" in text
    heads = pd.read_csv(data / "vision_stage1_head_reader.csv")
    for _, row in heads.iterrows():
        cell = f"{row['error_cm']:.2f} / {row['near_error_cm']:.2f} / {row['near_within_capture']:.2f}"
        assert cell in page.replace("**", ""), cell


def test_the_base_bars_shipped_row_is_the_data():
    """docs/vision.md's numbers for the shipped base on MiniBench with pointing are
    figures/data/vision_base_bar.csv's (``experiments/base_bar.py micro``)."""
    import pandas as pd

    bar = pd.read_csv(ROOT / "figures" / "data" / "vision_base_bar.csv").set_index(["scope", "name"])["accuracy"]
    text = " ".join((ROOT / "docs" / "vision.md").read_text().split())
    points = bar[("family", "point")], bar[("family", "point_gripper")]
    assert max(points) == 0.0 and "(no point within 0.05)" in text
    assert (
        f"{bar[('overall', 'overall')]:.3f} overall, pointing {bar[('category', 'pointing')]:.2f} (no point within "
        f"0.05), 'nearest' {bar[('family', 'nearest')]:.2f}, spatial {bar[('category', 'spatial')]:.2f}, "
        f"pictures {bar[('category', 'pictures')]:.2f}" in text
    )
    assert bar[("overall", "overall")] < 0.85 and bar[("category", "spatial")] < 0.75  # 'misses every line'


def _api_faults(source: str) -> list[str]:
    """What a Python block gets wrong about the package's API, parsed rather than run: an imported
    name that ``vlm2vla_lab`` does not define, an attribute of one of its modules or classes that is
    not there, and a call whose arguments its signature refuses (a missing or unknown keyword)."""
    import ast
    import importlib
    import inspect

    tree = ast.parse(source)
    bound: dict = {}
    faults = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "vlm2vla_lab":
                    try:
                        module = importlib.import_module(alias.name)
                    except ImportError:
                        faults.append(f"import {alias.name}: no such module")
                        continue
                    bound[alias.asname or alias.name.split(".")[0]] = (
                        module if alias.asname else importlib.import_module("vlm2vla_lab")
                    )
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "vlm2vla_lab":
            try:
                module = importlib.import_module(node.module)
            except ImportError:
                faults.append(f"from {node.module} import ...: no such module")
                continue
            for alias in node.names:
                if hasattr(module, alias.name):
                    bound[alias.asname or alias.name] = getattr(module, alias.name)
                    continue
                try:
                    bound[alias.asname or alias.name] = importlib.import_module(f"{node.module}.{alias.name}")
                except ImportError:
                    faults.append(f"from {node.module} import {alias.name}: {node.module} has no {alias.name}")

    def resolve(expr):
        """The object ``expr`` (a name or a dotted attribute of one) names in the package, or None."""
        if isinstance(expr, ast.Name):
            return bound.get(expr.id)
        if isinstance(expr, ast.Attribute):
            owner = resolve(expr.value)
            if owner is None:
                return None
            if not hasattr(owner, expr.attr):
                faults.append(f"{ast.unparse(expr)}: {getattr(owner, '__name__', owner)} has no {expr.attr}")
                return None
            return getattr(owner, expr.attr)
        return None

    seen = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            func = resolve(node.func)
            seen.add(id(node.func))
            if func is None or not callable(func) or any(isinstance(a, ast.Starred) for a in node.args):
                continue
            if any(k.arg is None for k in node.keywords):  # **kwargs: not checkable
                continue
            try:
                signature = inspect.signature(func)
            except (TypeError, ValueError):
                continue
            try:
                signature.bind(*node.args, **{k.arg: k.value for k in node.keywords})
            except TypeError as exc:
                faults.append(f"{ast.unparse(node)[:80]}: {exc}")
        elif isinstance(node, ast.Attribute) and id(node) not in seen and isinstance(node.value, ast.Name):
            resolve(node)
    return faults


def _python_blocks(page) -> str:
    """A page's Python blocks joined in order (a later block may use what an earlier one defined)."""
    return "\n".join(_code_blocks(page.read_text(), "python"))


@pytest.mark.parametrize("page", [p for p in DOCS if "```python" in p.read_text()], ids=lambda p: p.name)
def test_every_python_block_of_the_docs_uses_the_api_as_it_is(page):
    """Each block parses; what it imports from the package exists; the attributes it takes of the
    package's modules and classes exist; its calls bind to their signatures (blocks that need a real
    checkpoint, a GPU or a long run are checked this way; the README's is also run, above)."""
    assert _api_faults(_python_blocks(page)) == []


def test_the_api_check_refuses_a_moved_function_a_wrong_import_and_an_unknown_keyword():
    faults = _api_faults(
        "from vlm2vla_lab.evaluation import closed_loop\n"
        "from vlm2vla_lab.data.relabel import annotator_prompt\n"
        "from vlm2vla_lab.evaluation.vqa import retention_table\n"
        "closed_loop.fisher_comparisons(episodes, 'a', ['b'])\n"
        "retention_table(scores, baseline='x')\n"
        "retention_table()\n"
    )
    assert len(faults) == 4, faults
    assert any("closed_loop.fisher_comparisons" in f for f in faults)
    assert any("has no annotator_prompt" in f for f in faults)
    assert any("baseline" in f for f in faults)
    assert _api_faults("from vlm2vla_lab.evaluation import tables\ntables.fisher_comparisons(e, 'a', ['b'])\n") == []


def _blocks_that_run() -> list[tuple[str, str]]:
    """(page, code) of every Python block whose page says, just before it, that it runs in the tests."""
    found = []
    for page in DOCS:
        for code in re.findall(r"this block runs in the tests\)?:\s*\n\n```python\n(.*?)```", page.read_text(), re.S):
            found.append((page.name, code))
    return found


def test_the_fast_python_blocks_of_the_docs_run_from_the_repository_root(monkeypatch):
    """Blocks marked as running (fast, offline, on shipped files) execute as written, from the
    repository root, and their last expression gives a non-empty result; the README's block is run
    by its own test above, line by line against its comments."""
    import ast

    monkeypatch.chdir(ROOT)
    blocks = _blocks_that_run()
    assert len(blocks) >= 1
    for where, code in blocks:
        tree = ast.parse(code)
        last = tree.body.pop() if isinstance(tree.body[-1], ast.Expr) else None
        env: dict = {}
        exec(compile(tree, where, "exec"), env)
        if last is not None:
            value = eval(compile(ast.Expression(last.value), where, "eval"), env)
            assert value is not None and len(value) > 0, where


def test_the_readmes_perception_numbers_are_the_probes_rows():
    """The README's frozen-token and pixel-CNN errors are figures/data/05_vision_probe.csv's (the probe's
    held-out states), and its capture radius is the library's measured one."""
    import pandas as pd

    from vlm2vla_lab.pretraining.vision_probe import CAPTURE_RADIUS_CM

    readme = (ROOT / "README.md").read_text()
    probe = pd.read_csv(ROOT / "figures" / "data" / "05_vision_probe.csv")
    rows = probe[probe["quantity"] == "carrot - gripper (x, y)"].set_index("reader")["error_cm"]
    tokens, cnn = rows["frozen image tokens, transformer"], rows["pixels, small CNN"]
    text = " ".join(readme.split())
    assert f"tokens place the carrot {tokens:.1f} cm off" in text
    assert f"same pixels gets within {cnn:.1f} cm" in text
    assert f"measured {CAPTURE_RADIUS_CM:.1f} cm capture radius" in text
    results = " ".join((ROOT / "docs" / "results.md").read_text().split())
    share = probe[probe["quantity"] == "carrot - gripper (x, y)"].set_index("reader")["within_capture"]
    assert f"and {tokens:.1f} cm (two transformer layers), {share['frozen image tokens, transformer']:.0%}" in results
    assert f"64 px pixels: {cnn:.1f} cm ({share['pixels, small CNN']:.0%} within)" in results


def test_the_readmes_retention_and_transfer_sentences_are_the_data():
    """'keeps 86%' is the table's VLM2VLA retention; '90 of 90 ... 1 of 90' are the transfer ladder's
    'decomposes from its own answer' and 'acts' rows for VLM2VLA on the multilingual task."""
    import pandas as pd

    text = " ".join((ROOT / "README.md").read_text().split())
    points = pd.read_csv(ROOT / "figures" / "data" / "05_retention_vs_success.csv").set_index("policy")
    kept = points.loc["VLM2VLA (constrained)", "retention"].iloc[0]
    assert f"LoRA with actions as language keeps {kept:.0%} of the base's MiniBench score" in text
    ladder = pd.read_csv(ROOT / "figures" / "data" / "05_transfer_ladder.csv")
    rows = ladder[(ladder["task"] == "pick_up_carrot_multilingual") & (ladder["policy"] == "VLM2VLA (constrained)")]
    rows = rows.set_index("stage")
    own, acts = rows.loc["decomposes from its own answer"], rows.loc["acts"]
    assert f"names the carrot in {own.successes} of {own.n} multilingual subtask lists" in text
    assert f"but acts on {acts.successes} of {acts.n}" in text


def test_the_docs_count_the_text_category_as_minibench_holds_it():
    """`text` is 40 items, 24 of them number comparisons ('larger', 'magnitude'), 16 direction facts."""
    from collections import Counter

    from vlm2vla_lab.pretraining.minibench import load_benchmark

    bench = load_benchmark()
    families = Counter(f for c, f in zip(bench["category"], bench["family"]) if c == "text")
    numbers, total = families["larger"] + families["magnitude"], sum(families.values())
    phrase = f"its {total} items: {numbers} number comparisons and {families['direction']} direction facts"
    for name in ("results.md", "history.md"):
        assert phrase in " ".join((ROOT / "docs" / name).read_text().split()), name
    assert f"of its {numbers} number comparisons right" in " ".join((ROOT / "docs" / "results.md").read_text().split())


def test_the_policy_diagnostics_current_findings_are_the_shipped_table():
    """docs/policy_diagnostic.md is the reference with a short section of current findings: its table is
    figures/data/05_policy_diagnostic.csv row by row, and its probe numbers are 05_vision_probe.csv's;
    the dated experiments are in docs/history.md."""
    import pandas as pd

    page = (ROOT / "docs" / "policy_diagnostic.md").read_text()
    findings = page[page.index("## Current findings") :]
    table = pd.read_csv(ROOT / "figures" / "data" / "05_policy_diagnostic.csv")
    for _, r in table.iterrows():
        n = int(r.episodes)
        rungs = ("policy", "oracle subtasks", "oracle subtasks + plans", "all stages oracle", "expert")
        cells = [f"{round(r[f'success: {k}'] * n)}/{n}" for k in rungs]
        assert f"| {r.task} | {' | '.join(cells)} | {r.chunk_error_cm:.1f} | {r.limiting} |" in findings, r.task
    probe = pd.read_csv(ROOT / "figures" / "data" / "05_vision_probe.csv")
    rows = probe[probe["quantity"] == "carrot - gripper (x, y)"].set_index("reader")["error_cm"]
    text = " ".join(findings.split())
    assert f"place the carrot {rows['frozen image tokens, transformer']:.1f} cm from where it is" in text
    assert f"a small CNN on the same pixels: {rows['pixels, small CNN']:.1f} cm" in text
    assert (
        "## Two limits in series" not in page
        and "### Two limits in series" in (ROOT / "docs" / "history.md").read_text()
    )
