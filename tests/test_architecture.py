"""The package's shape: stages import only the stages below them, no private name crosses a module,
and docs/architecture.md names only modules that exist."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "vlm2vla_lab"

#: The pipeline's stages, lowest first: a module may import its own stage and those before it.
STAGES = ("core", "data", "sim", "models", "pretraining", "training", "policy", "evaluation", "teaching")
TOP = len(STAGES)  # cli, __main__ and the package's __init__ sit above every stage


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path, root: Path = ROOT) -> list[tuple[int, str, list[str]]]:
    """(line, imported module, names) of every import in ``path``, at any depth (lazy ones too),
    relative imports resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    here = module_name(path, root).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append((node.lineno, target, [a.name for a in node.names]))
    return found


def stage_of(module: str) -> int:
    parts = module.split(".")
    if parts[0] != "vlm2vla_lab":
        raise ValueError(module)
    if len(parts) == 1 or parts[1] not in STAGES:
        return TOP
    return STAGES.index(parts[1])


MODULES = sorted(PKG.rglob("*.py"))


def test_the_package_is_made_of_the_stages_only():
    top = sorted(p.name for p in PKG.iterdir() if p.suffix == ".py")
    folders = sorted(p.name for p in PKG.iterdir() if p.is_dir() and not p.name.startswith("__"))
    assert top == ["__init__.py", "__main__.py", "cli.py"]
    assert folders == sorted(STAGES)


def upward_imports(paths, root: Path = ROOT) -> list[str]:
    """'file:line (stage) imports module' for every import in ``paths`` of a higher stage's module."""
    upward = []
    for path in paths:
        mine = stage_of(module_name(path, root))
        for line, target, names in imports(path, root):
            if not target.startswith("vlm2vla_lab"):
                continue
            targets = [target]
            if (
                target == "vlm2vla_lab" or target.count(".") == 1
            ):  # `from vlm2vla_lab.data import relabel`: names may be modules
                targets += [
                    f"{target}.{n}"
                    for n in names
                    if (PKG / Path(*f"{target}.{n}".split(".")[1:])).with_suffix(".py").exists()
                ]
            for t in targets:
                if t != "vlm2vla_lab" and stage_of(t) > mine:
                    upward.append(
                        f"{path.relative_to(root)}:{line} ({STAGES[mine] if mine < TOP else 'top'}) imports {t}"
                    )
    return upward


def test_no_stage_imports_a_higher_one():
    assert upward_imports(MODULES) == []


def test_the_import_check_sees_an_upward_import(tmp_path):
    """The check itself: a data module that imported the policy stage, even lazily, would be caught."""
    source = (PKG / "data" / "relabel.py").read_text(
        encoding="utf-8"
    ) + "\n\ndef _probe():\n    from ..policy import policies\n"
    copy = tmp_path / "vlm2vla_lab" / "data" / "relabel.py"
    copy.parent.mkdir(parents=True)
    copy.write_text(source, encoding="utf-8")
    found = upward_imports([copy], root=tmp_path)
    line = len(source.splitlines())  # the planted import is the last line
    where = f"vlm2vla_lab/data/relabel.py:{line} (data) imports"
    assert found == [f"{where} vlm2vla_lab.policy", f"{where} vlm2vla_lab.policy.policies"]


def test_no_private_name_is_imported_from_another_module():
    private = []
    for path in [
        *MODULES,
        *sorted((ROOT / "tests").glob("*.py")),
        *sorted((ROOT / "benchmarks").glob("*.py")),
        *sorted((ROOT / "experiments").glob("*.py")),
    ]:
        for line, target, names in imports(path):
            if target.startswith("vlm2vla_lab"):
                private += [
                    f"{path.relative_to(ROOT)}:{line} {target}.{n}"
                    for n in names
                    if n.startswith("_") and not n.startswith("__")
                ]
    assert private == []


ARCHITECTURE = ROOT / "docs" / "architecture.md"


def documented_modules(text: str) -> set[str]:
    """Every ``vlm2vla_lab.x.y`` and every ``stage/module.py`` that the page names."""
    dotted = set(re.findall(r"vlm2vla_lab(?:\.\w+)+", text))
    paths = {
        "vlm2vla_lab." + m.group(1).replace("/", ".").removesuffix(".py")
        for m in re.finditer(r"`((?:%s)/[\w/]+\.py)`" % "|".join(STAGES), text)
    }
    return dotted | paths


def resolves(dotted: str) -> bool:
    """A module or package of the package, or a name defined in one."""
    import importlib

    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            module = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        obj = module
        for attr in parts[cut:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def test_the_architecture_page_names_only_what_exists():
    names = documented_modules(ARCHITECTURE.read_text(encoding="utf-8"))
    assert len(names) >= 30  # it maps the package, not two modules
    missing = sorted(n for n in names if not resolves(n))
    assert missing == []


def test_the_architecture_page_names_every_module():
    names = documented_modules(ARCHITECTURE.read_text(encoding="utf-8"))
    modules = {module_name(p) for p in MODULES if p.name != "__init__.py" and p.parent.name in STAGES + ("lmms_tasks",)}
    assert sorted(m for m in modules if m not in names) == []


@pytest.mark.parametrize("bad", ["vlm2vla_lab.models.nowhere", "vlm2vla_lab.policy.policies.NoSuchPolicy"])
def test_the_page_check_catches_a_wrong_name(bad):
    assert not resolves(bad)


def test_the_old_flat_modules_are_gone_and_the_history_table_says_where_each_name_went():
    """docs/history.md's table: each old flat module is no attribute of the package any more, its
    module now exists, and every name the table sends elsewhere is defined where it says."""
    import importlib
    import re

    import vlm2vla_lab

    page = (PKG.parent / "docs" / "history.md").read_text()
    rows = re.findall(r"^\| `(\w+)` \| `(vlm2vla_lab[\w.]+)` \| (.*) \|$", page, re.M)
    assert len(rows) == 26
    checked = 0
    for old, new, elsewhere in rows:
        assert not (PKG / f"{old}.py").exists()
        with pytest.raises(AttributeError):
            getattr(vlm2vla_lab, old)
        importlib.import_module(new)
        for part in elsewhere.split("; "):
            if part == "none":
                continue
            names, home = part.split(": ", 1)
            home = re.match(r"`([\w.]+)`", home).group(1)
            for name in re.findall(r"`(\w+)`", names):
                try:  # a module that defines the name, or (a renamed name) the new name itself
                    assert hasattr(importlib.import_module(home), name), (old, name, home)
                except ModuleNotFoundError:
                    assert resolves(home), (old, name, home)
                checked += 1
    assert checked >= 50


def test_the_packages_messages_and_help_name_modules_and_names_where_they_are():
    """Every ``module.name`` that a string of the package writes (error messages, CLI help, docstrings),
    where ``module`` is one of its modules' short names or an old flat module's, names something that
    module defines (or a submodule): no message sends a user to a name that moved."""
    import ast
    import importlib
    import re

    modules: dict = {}
    for path in PKG.rglob("*.py"):
        parts = path.relative_to(PKG).with_suffix("").parts
        parts = parts[:-1] if parts[-1] == "__init__" else parts
        if parts:
            modules.setdefault(parts[-1], []).append("vlm2vla_lab." + ".".join(parts))
    heads = set(modules) | {"train", "evaluate"}  # the old flat modules without a namesake now
    files = {"json", "jsonl", "pt", "csv", "parquet", "html", "md", "yaml", "txt", "png", "gif", "py", "ipynb", "tmp"}

    def defines(module: str, name: str) -> bool:
        try:
            m = importlib.import_module(module)
        except ImportError:
            return False
        if hasattr(m, name):
            return True
        try:
            importlib.import_module(f"{module}.{name}")
            return True
        except ImportError:
            return False

    wrong = []
    for path in sorted(PKG.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.Constant) and isinstance(node.value, str)):
                continue
            for head, name in re.findall(r"(?<![\w.])([a-z_]+)\.([A-Za-z_]\w*)\b", node.value):
                if head in heads and name not in files and not name.endswith("_"):
                    if not any(defines(m, name) for m in modules.get(head, [])):
                        wrong.append(f"{path.relative_to(PKG)}:{node.lineno}: {head}.{name}")
    assert wrong == []
